"""BYOL on tactile frames: shapes, tactile-safe augmentations, a falling loss through the shared
train step, and a target network that is an EMA of the online one (never trained by Adam)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from exumi_jax.engine.state import OptimConfig, init_state, make_optimizer
from exumi_jax.engine.step import ModelBinder, make_train_step
from exumi_jax.models.byol import BYOL, BYOLConfig, augment, target_update

CFG = BYOLConfig(channels=[4, 8], feature_dim=12, hidden_dim=16, projection_dim=10)


def _frames(rng, b=3, t=4, h=13, w=11):
    """Dark frames with one bright disc each (a 'contact') at a random place."""
    yy, xx = np.mgrid[:h, :w]
    out = np.zeros((b, t, h, w, 3), np.float32)
    for i in range(b):
        for j in range(t):
            cy, cx = rng.uniform(3, h - 3), rng.uniform(3, w - 3)
            out[i, j, ..., 2] = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 4.0)
            out[i, j, ..., 0] = 0.4
    return out


def test_encode_tactile_shapes_and_ignores_actions():
    model = BYOL(CFG, rngs=nnx.Rngs(0))
    hist = jnp.asarray(_frames(np.random.default_rng(0)))
    z = model.encode_tactile(hist)
    assert z.shape == (3, 12) and np.isfinite(np.asarray(z)).all()
    np.testing.assert_array_equal(z, model.encode_tactile(hist, actions=jnp.ones((3, 22, 10))))
    # the mean over the frames: a history of one frame repeated gives that frame's feature
    one = jnp.repeat(hist[:, :1], 4, axis=1)
    single = model.online.encoder(hist[:, 0])
    np.testing.assert_allclose(model.encode_tactile(one), single, rtol=1e-5, atol=1e-6)


def test_augmentations_keep_the_contact_in_place():
    x = jnp.asarray(_frames(np.random.default_rng(1), b=6, t=1)[:, 0])
    y = augment(x, jax.random.key(0), CFG)
    assert y.shape == x.shape and float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    assert not np.allclose(y, x)  # it does change the frame
    np.testing.assert_array_equal(y, augment(x, jax.random.key(0), CFG))  # seeded
    # the contact's centre of mass (darker channel) stays where it was: nothing is translated
    h, w = x.shape[1:3]
    yy, xx = np.mgrid[:h, :w]
    for a, b in zip(np.asarray(x[..., 2]), np.asarray(y[..., 2]), strict=True):
        ca = np.array([(a * yy).sum(), (a * xx).sum()]) / a.sum()
        cb = np.array([(b * yy).sum(), (b * xx).sum()]) / b.sum()
        assert np.abs(ca - cb).max() < 0.5


def _train(steps, decay=CFG.target_decay, seed=0):
    model = BYOL(CFG, rngs=nnx.Rngs(seed))
    graphdef, template, rest = nnx.split(model, nnx.Param, ...)
    params0 = nnx.to_pure_dict(template)
    tx = make_optimizer(
        OptimConfig(lr=3e-3, warmup_steps=2, max_steps=steps), params0, model.frozen_modules
    )
    graphdef, rest, state = init_state(model, tx, seed)
    step = make_train_step(
        ModelBinder(graphdef, template, rest),
        tx,
        0.9,
        post_update=lambda p: target_update(p, decay),
    )
    batch = {"tactile_history": jnp.asarray(_frames(np.random.default_rng(seed), b=8))}
    losses, states = [], []
    for _ in range(steps):
        states.append(jax.tree.map(np.asarray, state["params"]))
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
    return losses, states, jax.tree.map(np.asarray, state["params"])


def test_loss_falls_and_the_target_is_an_ema_of_the_online_branch():
    losses, states, final = _train(40)
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5]), losses
    # one step: the online branch moved by Adam, the target exactly by the EMA of the new online
    before, after = states[-1], final
    want = jax.tree.map(
        lambda t, o: CFG.target_decay * t + (1 - CFG.target_decay) * o,
        before["target"],
        after["online"],
    )
    for got, exp in zip(jax.tree.leaves(after["target"]), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(got, exp, rtol=1e-6, atol=1e-7)
    moved = [np.abs(a - b).max() for a, b in zip(jax.tree.leaves(after["online"]),
             jax.tree.leaves(before["online"]), strict=True)]  # fmt: skip
    assert max(moved) > 0
    # the optimizer alone never moves the target: with decay 1 - 0 it stays at its init
    _, first, last = _train(3, decay=1.0)
    for a, b in zip(jax.tree.leaves(first[0]["target"]), jax.tree.leaves(last["target"]),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(a, b)


def test_the_target_starts_as_a_copy_of_the_online_branch():
    model = BYOL(CFG, rngs=nnx.Rngs(3))
    on = nnx.to_pure_dict(nnx.state(model.online, nnx.Param))
    tg = nnx.to_pure_dict(nnx.state(model.target, nnx.Param))
    for a, b in zip(jax.tree.leaves(on), jax.tree.leaves(tg), strict=True):
        np.testing.assert_array_equal(a, b)


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="target_decay"):
        BYOLConfig(target_decay=1.0)


def _run_cfg(data, run_dir, **top):
    from helpers import TINY_MODEL

    from exumi_jax.cli import to_dataclass
    from exumi_jax.pretraining.config import PretrainConfig

    trainer = {"max_steps": 6, "batch_size": 4, "eval_every": 6, "checkpoint_every": 6,
               "log_every": 3, "warmup_steps": 2, "eval_batches": 2}  # fmt: skip
    return to_dataclass(
        {"method": "byol", "data": {"path": str(data)}, "model": TINY_MODEL, "trainer": trainer,
         "byol": {"channels": [4, 8], "feature_dim": 12, "hidden_dim": 16, "projection_dim": 10},
         "run_dir": str(run_dir), "wandb": "disabled", **top},
        PretrainConfig,
    )  # fmt: skip


def test_method_byol_trains_through_the_pretraining_loop(tiny_dataset, tmp_path):
    import json

    from exumi_jax.cli import ConfigError
    from exumi_jax.engine.errors import ResumeMismatch
    from exumi_jax.pretraining import load_run
    from exumi_jax.pretraining.methods import get_method
    from exumi_jax.pretraining.model import model_with_params
    from exumi_jax.pretraining.trainer import run

    cfg = _run_cfg(tiny_dataset, tmp_path / "b")
    res = run(cfg, progress=False, return_state=True)
    ev = res["eval"]
    assert set(ev) == {"val/byol_loss", "val/feature_std", "val/chunks"}, ev
    assert 0.0 <= ev["val/byol_loss"] <= 4.0 and ev["val/feature_std"] > 0
    assert "val BYOL loss" in get_method("byol").summary(ev)
    rows = [json.loads(x) for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "train/loss" in r] == [3, 6]
    assert not (tmp_path / "b" / "panels").exists()  # nothing to draw: BYOL predicts no frames
    # the checkpoint's target is the EMA of the online branch, not a copy and not Adam's
    params = res["state"]["params"]
    online, target = jax.tree.leaves(params["online"]), jax.tree.leaves(params["target"])
    assert any(not np.allclose(a, b) for a, b in zip(online, target, strict=True))
    # load_run gives the BYOL model with the EMA weights, behind TPP's encode_tactile
    model, _, loaded = load_run(tmp_path / "b")
    assert isinstance(model, BYOL) and loaded.method == "byol"
    hist = jax.random.uniform(jax.random.key(1), (2, 4, 16, 16, 3))
    want = model_with_params(cfg, res["state"]["ema"]).encode_tactile(hist)
    np.testing.assert_array_equal(model.encode_tactile(hist), want)
    # the same run_dir cannot resume as another method
    with pytest.raises(ResumeMismatch, match='method: "byol" -> "tpp"'):
        run(_run_cfg(tiny_dataset, tmp_path / "b", method="tpp"), progress=False)
    with pytest.raises(ConfigError, match="method=byol sees single tactile frames"):
        _run_cfg(tiny_dataset, tmp_path / "c", ablation={"name": "no_action", "use_action": False})
    with pytest.raises(ConfigError, match="method must be one of"):
        _run_cfg(tiny_dataset, tmp_path / "c", method="simclr")


def test_keypoint_readout_finds_where_a_contact_is():
    """``spatial_keypoints`` returns the grid position of a peaked map; a FrameEncoder with
    keypoints tells a blob from its mirror image, which mean pooling barely does."""
    from exumi_jax.models.byol import FrameEncoder
    from exumi_jax.models.layers import feature_grid, spatial_keypoints

    grid = feature_grid(3, 5)  # x across 5 columns, y down 3 rows, row-major
    assert grid.shape == (15, 2)
    logits = jnp.full((1, 15, 2), -1e9).at[0, 7, 0].set(0.0).at[0, 14, 1].set(0.0)
    np.testing.assert_allclose(
        spatial_keypoints(logits, grid)[0], [0.0, 0.0, 0.8, 2 / 3], atol=1e-6
    )

    img = np.zeros((2, 31, 31, 3), np.float32)
    img[0, 13:18, 5:10] = 1.0
    img[1, 13:18, 21:26] = 1.0  # the same blob, mirrored left-right
    gaps = {}
    for k in (0, 4):
        cfg = BYOLConfig(channels=[4, 8], feature_dim=6, keypoints=k)
        f = FrameEncoder(cfg, rngs=nnx.Rngs(0))(jnp.asarray(img))
        assert f.shape == (2, 6)
        gaps[k] = float(jnp.linalg.norm(f[0] - f[1]) / jnp.linalg.norm(f[0]))
    assert gaps[4] > 3 * gaps[0], gaps
