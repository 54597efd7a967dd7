"""Pretraining: loss falls, the trained model uses its inputs, resume equality (parameters, EMA,
optimizer state, eval), CLI, checkpoints (multi-device equality: test_data_parallel.py)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import pytest
from flax import nnx
from helpers import TINY_MODEL, notebook_outputs, run_notebook, tiny_train_data

from exumi_jax.cli import to_dataclass
from exumi_jax.data.pipeline import chunk_dataset
from exumi_jax.engine.logger import MetricsLogger
from exumi_jax.engine.step import ModelBinder
from exumi_jax.models.tpp import TPP
from exumi_jax.pretraining import load_run
from exumi_jax.pretraining.config import PretrainConfig
from exumi_jax.pretraining.model import build_model, model_with_params
from exumi_jax.pretraining.trainer import run

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_train_data(tmp_path_factory.mktemp("train") / "tiny.zarr")


def make_cfg(data, run_dir, **trainer):
    t = {
        # 8 steps with these settings, as tests/test_run_dir.py trains: one compiled train step
        # for both files (the learning-rate schedule is part of the compiled program)
        "max_steps": 8,
        "batch_size": 4,
        "eval_every": 1000,
        "checkpoint_every": 1000,
        "log_every": 1,
        "lr": 2e-3,
        "warmup_steps": 2,
        "ema_decay": 0.9,
        "eval_batches": 1,
        "eval_sample_steps": 2,
        **trainer,
    }
    return to_dataclass(
        {
            "data": {"path": str(data)},
            "model": TINY_MODEL,
            "trainer": t,
            "run_dir": str(run_dir),
            "wandb": "disabled",
        },
        PretrainConfig,
    )


def rows(run_dir):
    return [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def final_state(run_dir):
    """``(step, train state)`` of the newest checkpoint: params, opt_state, ema, step, rng."""
    with ocp.CheckpointManager(Path(run_dir).resolve() / "checkpoints") as mngr:
        step = mngr.latest_step()
        state = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))[
            "state"
        ]
    return step, state


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    """150 steps on the tiny data set, shared by the loss-falls and the conditioning tests."""
    run_dir = tmp_path_factory.mktemp("fall")
    cfg = make_cfg(data, run_dir, max_steps=150, log_every=10, warmup_steps=10)
    return cfg, run(cfg, progress=False), run_dir


def test_loss_falls_on_tiny_synthetic_data(trained):
    _, result, run_dir = trained
    train = [r for r in rows(run_dir) if "train/loss" in r]
    assert [r["step"] for r in train] == list(range(10, 151, 10))

    def ratio(key):  # the last five logged values against the first two
        v = [r[key] for r in train]
        return np.mean(v[-5:]) / np.mean(v[:2])

    # measured (seed 1 data, 150 steps, v prediction on the running-RMS-scaled latent change,
    # recon_weight 1, GroupNorm groups of >= 4 channels, so this 4-channel VAE level has one):
    # recon 0.80, vae_recon 0.65 (0.60 / 0.38 with one channel per group). Whether TPP *learns*
    # is checked on the disc (tests/test_disc_check.py): this model is too small to show it.
    # The v loss hardly falls in 150 steps of this tiny model: its target's scale is re-estimated as the VAE trains, and outputting v = 0 already
    # scores its variance; with eps it fell to 0.64 but the point predictions were 4x worse
    assert ratio("train/recon") < 0.9
    assert ratio("train/vae_recon") < 0.8
    # the median: a single logged step can spike (measured 3.4 among 0.50-0.99 with
    # model.recon_weight=1000), as the pixel loss moves the VAE and the latent-change target
    assert np.median([r["train/diffusion"] for r in train][-5:]) < 1.2
    assert all(0 < r["train/target_rms"] < 10 for r in train)
    # the eval row of the final step is the returned one; both are finite pixel MSEs
    ev = result["eval"]
    evals = [r for r in rows(run_dir) if "val/mse" in r]
    assert [r["step"] for r in evals] == [150] and all(evals[0][k] == v for k, v in ev.items())
    assert np.isfinite(ev["val/mse"]) and np.isfinite(ev["val/mse_shuffled_actions"])
    # the baselines ride along on the same chunks (issue "TPP must learn": the model does not
    # beat persistence yet, so this only checks they are there and sane)
    assert 0 < ev["val/mse_persistence"] < 1 and 0 < ev["val/mse_mean_frame"] < 1
    assert np.isfinite(ev["val/mse_sample"])
    assert len(ev["val/mse_per_step"]) == 4 and ev["val/chunks"] >= 1
    assert np.mean(ev["val/mse_per_step"]) == pytest.approx(ev["val/mse"], rel=1e-6)
    # shuffling the actions changes the val predictions (with a fixed DDIM key): equal values
    # would mean the actions never reach the head (measured difference 7.5e-8: after 150 steps
    # this model predicts almost no change, 0.999x persistence)
    assert ev["val/mse"] != ev["val/mse_shuffled_actions"]
    assert list((run_dir / "panels").glob("*.png"))


def _val_batch(data, n=4):
    ds = chunk_dataset(str(data), "val", seed=0, resolution=16, rgb_resolution=16)
    assert len(ds) >= n
    return {k: jnp.asarray(np.stack([ds[i][k] for i in range(n)])) for k in TPP.batch_keys}


def test_trained_model_uses_actions_history_and_rgb(trained, data):
    """After training, the prediction and the diffusion loss depend on each input: an input
    that does not reach the head (e.g. a condition lost on the way) gives exactly zero change
    and zero gradient. No comparison with persistence: this tiny model does not beat it yet."""
    cfg, _, run_dir = trained
    _, state = final_state(run_dir)
    graphdef, template, rest = nnx.split(build_model(cfg), nnx.Param, ...)
    bind = ModelBinder(graphdef, template, rest)
    init, ema = nnx.to_pure_dict(template), state["ema"]
    batch = _val_batch(data)
    predict = jax.jit(lambda p, b: bind(p).predict(b, jax.random.key(0), 2))
    pred = np.asarray(predict(ema, batch))
    point = jax.jit(lambda p, b: bind(p).predict(b, jax.random.key(0), 2, 0.0))
    current = np.repeat(np.asarray(batch["tactile_history"])[:, 3:4], 4, axis=1)
    # untrained, the head outputs exactly 0, the point prediction is a zero latent change, and
    # the pixel residual makes that exactly persistence (whatever the untrained VAE decodes);
    # trained, it predicts a change
    np.testing.assert_allclose(np.asarray(point(init, batch)), np.clip(current, 0, 1), atol=1e-6)
    assert np.mean(np.abs(np.asarray(point(ema, batch)) - current)) > 1e-4
    # another sample's input, same DDIM noise: an input that is not used changes exactly
    # nothing. The model predicts the change from the current frame, small after 150 steps, so
    # the margins are small (on the MuJoCo play data: actions 1.6e-5, history 0.073, rgb 2.6e-7)
    changes = {}
    for key in ("actions", "tactile_history", "rgb"):
        other = np.asarray(predict(ema, dict(batch, **{key: jnp.roll(batch[key], 1, axis=0)})))
        changes[key] = float(np.mean(np.abs(other - pred)))
    print("mean |change| of the prediction:", changes)
    for key, margin in (("actions", 5e-6), ("tactile_history", 1e-3), ("rgb", 0.0)):
        change = changes[key]
        assert change > margin, f"another sample's {key} changes the prediction by {change:.2e}"

    # gradient of the diffusion loss (the head's own loss) with respect to each input
    # (measured norms: actions 6.3e-3, history 1.5e-2, rgb 1.3e-4)
    def diffusion(inputs):
        return bind(ema).loss(dict(batch, **inputs), jax.random.key(3))[1]["diffusion"]

    keys = ("actions", "tactile_history", "rgb")
    grads = jax.jit(jax.grad(diffusion))({k: batch[k] for k in keys})
    for key in keys:
        norm = float(optax.global_norm(grads[key]))
        print(f"|d diffusion / d {key}| = {norm:.2e}")
        assert norm > 2e-5, f"|d diffusion / d {key}| = {norm:.2e}"


@pytest.fixture(scope="module")
def eight_steps(data, tmp_path_factory):
    """``(run dir, result with the final state)`` of 8 steps in one go: the straight run of the
    resume test and the run that load_run and the encoder export read."""
    run_dir = tmp_path_factory.mktemp("eight") / "a"
    return run_dir, run(make_cfg(data, run_dir), progress=False, return_state=True)


def test_resume_continues_exactly(data, eight_steps, tmp_path):
    """8 steps in one go == 3 steps, stop, resume, 5 steps: the train losses, the eval row, and
    the final parameters, EMA, optimizer state, step and RNG."""
    a_dir = eight_steps[0]
    run(make_cfg(data, tmp_path / "b"), progress=False, stop_at=3)
    assert final_state(tmp_path / "b")[0] == 3
    run(make_cfg(data, tmp_path / "b"), progress=False)
    la = [(r["step"], r["train/loss"]) for r in rows(a_dir) if "train/loss" in r]
    lb = [(r["step"], r["train/loss"]) for r in rows(tmp_path / "b") if "train/loss" in r]
    assert [s for s, _ in la] == [1, 2, 3, 4, 5, 6, 7, 8] == [s for s, _ in lb]
    np.testing.assert_allclose([v for _, v in la], [v for _, v in lb], rtol=1e-6)
    # the eval at the end uses the EMA weights: it only matches if the EMA was restored
    ea = [r for r in rows(a_dir) if "val/mse" in r]
    eb = [r for r in rows(tmp_path / "b") if "val/mse" in r]
    assert [r["step"] for r in ea] == [8] == [r["step"] for r in eb]
    for key in ("val/mse", "val/mse_shuffled_actions"):
        np.testing.assert_allclose(ea[0][key], eb[0][key], rtol=1e-6, err_msg=key)
    sa, a = final_state(a_dir)
    sb, b = final_state(tmp_path / "b")
    assert sa == sb == 8 and int(a["step"]) == int(b["step"]) == 8
    np.testing.assert_array_equal(a["rng"], b["rng"])
    for part in ("params", "ema", "opt_state"):
        xs, ys = jax.tree.leaves(a[part]), jax.tree.leaves(b[part])
        assert len(xs) == len(ys) > 0, part
        for x, y in zip(xs, ys, strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7, err_msg=part)
    # not vacuous: the EMA lags the parameters, and Adam's moments have moved
    ema, params = jax.tree.leaves(a["ema"]), jax.tree.leaves(a["params"])
    assert not all(np.allclose(x, y) for x, y in zip(ema, params, strict=True))
    assert float(optax.global_norm(a["opt_state"])) > 0


def test_tpp_predictions_and_the_predictions_notebook(data, eight_steps, tmp_path):
    """``tpp_predictions`` reads the run's validation chunks and predicts them; the notebook
    (``notebooks/03_tpp_predictions.ipynb``) draws them (``pytest -k notebook`` runs it)."""
    from exumi_jax.studies.analysis import tpp_predictions

    run_dir = eight_steps[0]
    p = tpp_predictions(run_dir, batches=1, batch_size=5)
    b = len(p.true)
    assert 0 < b <= 5 and p.step == 8
    assert (
        p.history.shape == (b, 4, 16, 16, 3)
        and p.pred.shape == p.pred_shuffled.shape == p.true.shape
    )
    pers = np.mean(np.square(p.history[:, -1:] - p.true), axis=(0, 2, 3, 4))
    np.testing.assert_allclose(p.per_step["persistence"], pers, rtol=1e-6)
    np.testing.assert_allclose(
        p.per_step["model"], np.mean(np.square(p.pred - p.true), axis=(0, 2, 3, 4)), rtol=1e-6
    )
    assert np.isfinite(p.pred).all() and 0 <= p.pred.min() and p.pred.max() <= 1
    nb = run_notebook("03_tpp_predictions", {"run": str(run_dir), "batches": 1}, tmp_path)
    text, images = notebook_outputs(nb)
    assert "at step 8: " in text and "x persistence" in text
    assert images >= 2  # the prediction panel and the per-step curve (and curves if evaluated)


def test_load_run_gives_the_trained_ema_model(data, eight_steps, tmp_path):
    r, res = eight_steps
    cfg = make_cfg(data, r)
    model, normalizer, loaded = load_run(r)
    assert loaded == cfg
    meta = ocp.CheckpointManager(r / "checkpoints").restore(
        8, args=ocp.args.Composite(meta=ocp.args.JsonRestore())
    )["meta"]
    assert normalizer.to_dict() == meta["action_stats"]
    history = jax.random.uniform(jax.random.key(5), (3, 4, 16, 16, 3))
    want = model_with_params(cfg, res["state"]["ema"]).encode_tactile(history)
    np.testing.assert_array_equal(model.encode_tactile(history), want)
    # the EMA weights, not the raw parameters (they differ after 8 steps)
    raw = model_with_params(cfg, res["state"]["params"]).encode_tactile(history)
    assert not np.allclose(raw, want)
    with pytest.raises(FileNotFoundError, match="no checkpoint at step 7"):
        load_run(r, step=7)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_run(tmp_path / "nothing")
    # the deployment artifact of this run's encoder (issue "deployment export") reproduces it
    from exumi_jax import deploy
    from exumi_jax.export import export

    encoder = deploy.load(export(r, tmp_path / "enc", platforms=("cpu",)))
    assert isinstance(encoder, deploy.TactileEncoder)
    assert encoder.spec == {"tactile_combined": {"shape": [-1, 4, 16, 16, 3], "dtype": "uint8"}}
    frames = np.asarray(jax.random.randint(jax.random.key(6), (3, 4, 16, 16, 3), 0, 256), np.uint8)
    got = encoder({"tactile_combined": frames})
    want = model.encode_tactile(frames.astype(np.float32) / 255.0)
    assert got.shape == want.shape == (3, encoder.manifest["encoder"]["feature_dim"])
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_cli_end_to_end_and_rerun_resumes(data, tmp_path):
    run_dir = tmp_path / "cli"
    args = [
        sys.executable,
        "-m",
        "experiments.pretrain",
        "model=tiny",
        f"data.path={data}",
        "trainer=tiny",
        "trainer.max_steps=3",
        "trainer.eval_every=3",
        "trainer.batch_size=2",
        "+ablation=no_action",
        f"run_dir={run_dir}",
        "wandb=disabled",
        "model.resolution=16",
        "model.rgb_resolution=16",
    ]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "val pixel MSE" in res.stdout and "checkpoints:" in res.stdout
    # 3 steps: the point prediction is (almost) the zero change, i.e. persistence
    assert "does NOT beat persistence" in res.stdout and "its error" in res.stdout
    r = rows(run_dir)
    assert any("train/loss" in x for x in r)
    assert any("val/mse" in x and "val/mse_shuffled_actions" in x for x in r)
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["ablation"]["name"] == "no_action" and cfg["ablation"]["use_action"] is False
    again = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "resumed from" in again.stdout
    bad = subprocess.run(
        args + ["trainer.max_stepz=3"], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert bad.returncode != 0 and "max_stepz" in bad.stderr


def test_nan_fails_loudly(tmp_path):
    logger = MetricsLogger(tmp_path, "disabled")
    logger.log(1, {"train/loss": 1.0})
    with pytest.raises(FloatingPointError, match="step 2: train/loss = nan"):
        logger.log(2, {"train/loss": float("nan")})


def test_vae_weights_load_from_a_local_file(data, tmp_path):
    cfg = make_cfg(data, tmp_path / "x")
    src = build_model(cfg)
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(
        nnx.to_pure_dict(nnx.state(src.vae, nnx.Param))
    )[0]:
        flat["/".join(str(getattr(k, "key", k)) for k in path)] = np.asarray(leaf) + 0.5
    np.savez(tmp_path / "vae.npz", **flat)
    cfg.model.vae_weights = str(tmp_path / "vae.npz")
    dst = build_model(cfg)
    got = nnx.to_pure_dict(nnx.state(dst.vae, nnx.Param))
    want = nnx.to_pure_dict(nnx.state(src.vae, nnx.Param))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a, np.asarray(b) + 0.5)
    cfg.model.vae_weights = str(tmp_path / "missing.npz")
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        build_model(cfg)


def test_state_shapes_are_the_step_0_state_without_allocating_it():
    """What the loop compiles the step for (and restores into) before the state exists."""
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    from exumi_jax.engine.state import OptimConfig, make_optimizer, new_state, state_shapes
    from exumi_jax.engine.step import make_mesh

    params = {"w": jnp.ones((7, 5)), "vae": {"k": jnp.ones((3,), jnp.bfloat16)}}
    tx = make_optimizer(OptimConfig(adam_mu_dtype="bfloat16"), params)
    sharding = NamedSharding(make_mesh(1), P())
    shapes = state_shapes(params, tx, sharding)
    real = new_state(params, tx, 5)
    assert jax.tree.structure(shapes) == jax.tree.structure(real)
    for s, r in zip(jax.tree.leaves(shapes), jax.tree.leaves(real), strict=True):
        assert isinstance(s, jax.ShapeDtypeStruct)
        assert (s.shape, s.dtype, s.sharding) == (r.shape, r.dtype, sharding)


def test_adam_with_the_stored_first_moment_matches_optax():
    """f32: optax.scale_by_adam exactly; bf16: optax's state, and the update from the rounded
    first moment (within bf16 rounding of optax's)."""
    import jax.numpy as jnp
    import optax

    from exumi_jax.engine.state import scale_by_adam_stored_mu

    rng = np.random.default_rng(3)
    params = {"w": jnp.asarray(rng.normal(size=(7, 5)), jnp.float32), "b": jnp.zeros((3,))}
    for dtype in (jnp.float32, jnp.bfloat16):
        ours, ref = scale_by_adam_stored_mu(dtype), optax.scale_by_adam(mu_dtype=dtype)
        s1, s2 = ours.init(params), ref.init(params)
        assert jax.tree.structure(s1) == jax.tree.structure(s2)  # checkpoints interchange
        for _ in range(4):
            g = jax.tree.map(lambda p: jnp.asarray(rng.normal(size=p.shape), p.dtype), params)
            u1, s1 = ours.update(g, s1)
            u2, s2 = ref.update(g, s2)
            for a, b in zip(jax.tree.leaves((u1, s1)), jax.tree.leaves((u2, s2)), strict=True):
                assert a.dtype == b.dtype
                if dtype == jnp.float32:
                    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-6, atol=1e-7)
                else:
                    np.testing.assert_allclose(
                        np.asarray(a, np.float32), np.asarray(b, np.float32), rtol=1e-2, atol=1e-2
                    )
            s1 = s2  # the next step from the same state: differences do not compound
        m = jax.tree.leaves(s1.mu)[0]
        assert m.dtype == dtype


def test_adam_first_moment_in_bfloat16_and_host_memory_helpers():
    import jax.numpy as jnp
    import optax

    from exumi_jax.engine.memory import release_host_memory, rss_gb
    from exumi_jax.engine.state import OptimConfig, make_optimizer

    params = {"w": jnp.ones((3, 5)), "vae": {"k": jnp.ones((2,))}}
    tx = make_optimizer(OptimConfig(adam_mu_dtype="bfloat16", warmup_steps=1), params)
    state = tx.init(params)
    nodes = jax.tree.leaves(state, is_leaf=lambda s: hasattr(s, "mu"))
    mus = [s.mu for s in nodes if hasattr(s, "mu")]
    assert mus and all(x.dtype == jnp.bfloat16 for m in mus for x in jax.tree.leaves(m))
    grads = jax.tree.map(jnp.ones_like, params)
    for _ in range(2):
        updates, state = tx.update(grads, state, params)
        params = optax.apply_updates(params, updates)
    assert float(params["w"][0, 0]) < 1.0  # it still trains
    with pytest.raises(ValueError, match="mu_dtype"):
        OptimConfig(adam_mu_dtype="float16")
    with pytest.raises(ValueError, match="adam_mu_dtype"):
        to_dataclass({"trainer": {"adam_mu_dtype": "fp8"}}, PretrainConfig)
    assert isinstance(release_host_memory(), bool)
    now, peak = rss_gb()
    assert 0 < now <= peak
