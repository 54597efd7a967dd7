"""One run owns its run_dir: the lock, resume checks, corrupt checkpoints, metrics.jsonl, and
config values checked at binding.

One short run (checkpoints at steps 2 and 4 of 8, metrics rows 1-4) is made once; each test
works on a copy. Compiled programs go to a persistent XLA cache (``$EXUMI_TEST_XLA_CACHE`` to
reuse one across sessions, else the suite's, which the other test files fill too), so the later
runs build the model and the train step from it (seconds instead of a minute).
"""

import json
import os
import shutil
import socket
import subprocess
import time
from dataclasses import asdict
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import TINY_MODEL, read_only, tree_digest
from hydra import compose, initialize_config_dir

from exumi_jax.cli import ConfigError, to_dataclass
from exumi_jax.engine.errors import NoUsableCheckpoint, ResumeMismatch, RunDirLocked
from exumi_jax.engine.resume import check_resume
from exumi_jax.pretraining.config import RESUME_KEYS, PretrainConfig
from exumi_jax.pretraining.trainer import run
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset

ROOT = Path(__file__).resolve().parents[1]
CACHE_OPTIONS = {
    "jax_compilation_cache_dir": None,
    "jax_persistent_cache_min_compile_time_secs": 0.0,
    "jax_persistent_cache_min_entry_size_bytes": 0,
}


@pytest.fixture(scope="module", autouse=True)
def xla_cache(tmp_path_factory):
    from jax._src import compilation_cache

    old = {k: getattr(jax.config, k) for k in CACHE_OPTIONS}
    where = (
        os.environ.get("EXUMI_TEST_XLA_CACHE")
        or os.environ.get("JAX_COMPILATION_CACHE_DIR")  # the suite's (conftest.py): shared
        or str(tmp_path_factory.mktemp("xla"))
    )
    new = dict(CACHE_OPTIONS, jax_compilation_cache_dir=where)
    for k, v in new.items():
        jax.config.update(k, v)
    compilation_cache.reset_cache()
    yield
    for k, v in old.items():
        jax.config.update(k, v)
    compilation_cache.reset_cache()


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("rundir_data") / "tiny.zarr"
    generate_dataset(
        out, SyntheticConfig(episodes=5, seed=1, resolution=16, episode_seconds=3.0), progress=False
    )
    return out


def make_cfg(data, run_dir, model=None, resume="auto", **trainer):
    t = {
        "max_steps": 8,
        "batch_size": 4,
        "eval_every": 1000,
        "checkpoint_every": 2,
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
            "model": model or TINY_MODEL,
            "trainer": t,
            "run_dir": str(run_dir),
            "wandb": "disabled",
            "resume": resume,
        },
        PretrainConfig,
    )


@pytest.fixture(scope="module")
def base_run(data, tmp_path_factory):
    """Stopped at step 4 of 8: checkpoints 2 and 4, metrics rows 1-4."""
    run_dir = tmp_path_factory.mktemp("base") / "run"
    run(make_cfg(data, run_dir), progress=False, stop_at=4)
    assert sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir()) == [2, 4]
    return run_dir


@pytest.fixture
def run_dir(base_run, tmp_path):
    dest = tmp_path / "run"
    shutil.copytree(base_run, dest)
    return dest


def rows(run_dir, name="metrics.jsonl"):
    return [json.loads(x) for x in (Path(run_dir) / name).read_text().splitlines()]


def snapshot(root):
    return {
        str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(Path(root).rglob("*"))
        if p.is_file()
    }


def write_lock(run_dir, pid, host=None):
    rec = {"pid": pid, "host": host or socket.gethostname(), "started": "2026-01-01 00:00:00"}
    (run_dir / ".lock").write_text(json.dumps(rec))


def steps_of(run_dir):
    return sorted(int(p.name) for p in (Path(run_dir) / "checkpoints").iterdir())


# ------------------------------------------------------------------------------------ lock


def test_live_lock_refuses_at_once_and_touches_nothing(run_dir, data, tmp_path):
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        for pid in (os.getpid(), sleeper.pid):
            write_lock(run_dir, pid)
            before = snapshot(run_dir)
            cfg = make_cfg(data, run_dir)
            cfg.data.path, cfg.data.cache_dir = "", str(tmp_path / "cache")  # would generate
            t0 = time.perf_counter()
            with pytest.raises(RunDirLocked) as err:
                run(cfg, progress=False)
            assert time.perf_counter() - t0 < 5
            msg = str(err.value)
            assert "\n" not in msg and f"run_dir {run_dir} is in use by another run" in msg
            assert f"pid {pid} on host {socket.gethostname()} since 2026-01-01 00:00:00" in msg
            assert snapshot(run_dir) == before  # the lock file included
            assert not (tmp_path / "cache").exists()  # no data was made
    finally:
        sleeper.kill()
        sleeper.wait()


def test_lock_from_another_host_is_refused_with_how_to_remove_it(run_dir, data):
    write_lock(run_dir, 1, host="elsewhere-node-7")
    before = snapshot(run_dir)
    with pytest.raises(RunDirLocked, match="cannot be checked from host") as err:
        run(make_cfg(data, run_dir), progress=False)
    assert "pid 1 on host elsewhere-node-7" in str(err.value)
    assert f"if that run is no longer running, delete {run_dir / '.lock'}" in str(err.value)
    assert snapshot(run_dir) == before


def test_stale_lock_is_taken_over_and_released(run_dir, data, capsys):
    gone = subprocess.Popen(["true"])
    gone.wait()  # exited and reaped: its pid runs nothing
    write_lock(run_dir, gone.pid)
    result = run(make_cfg(data, run_dir), progress=False, stop_at=4)
    out = capsys.readouterr().out
    assert f"taking over the stale lock of pid {gone.pid} on host" in out
    assert "resumed from" in out and result["step"] == 4
    assert not (run_dir / ".lock").exists()


# ------------------------------------------------------------------------------------ resume checks


def test_resume_with_another_model_width_is_refused(run_dir, data):
    wider = {**TINY_MODEL, "fusion": {**TINY_MODEL["fusion"], "width": 32}}
    for resume in ("auto", "force"):
        with pytest.raises(ResumeMismatch, match=r"model\.fusion\.width: 24 -> 32") as err:
            run(make_cfg(data, run_dir, model=wider, resume=resume), progress=False)
        assert "\n" not in str(err.value) and "(checkpoint 4)" in str(err.value)
    assert steps_of(run_dir) == [2, 4]
    assert not (run_dir / ".lock").exists()  # released on the error too


def test_resume_with_another_data_path_needs_force(run_dir, data, tmp_path, capsys):
    other = tmp_path / "other.zarr"
    shutil.copytree(data, other)
    with pytest.raises(ResumeMismatch, match="resume=force") as err:
        run(make_cfg(data=other, run_dir=run_dir), progress=False)
    assert f'data.path: "{data}" -> "{other}"' in str(err.value)
    assert steps_of(run_dir) == [2, 4]
    capsys.readouterr()
    result = run(make_cfg(other, run_dir, resume="force", max_steps=10), progress=False, stop_at=4)
    out = capsys.readouterr().out
    assert f'resume=force: continuing with data.path: "{data}" -> "{other}"' in out
    assert "changed on resume: trainer.max_steps: 8 -> 10" in out
    assert result["step"] == 4 and result["data_path"] == str(other.resolve())
    assert json.loads((run_dir / "config.json").read_text())["data"]["path"] == str(other)


def test_check_resume_sorts_changes_into_refused_forced_and_noted():
    old = to_dataclass({"model": TINY_MODEL}, PretrainConfig)
    base = json.loads(json.dumps(asdict(old)))
    new = json.loads(json.dumps(base))
    new["trainer"]["eval_every"] = 5
    new["model"]["fusion"]["remat"] = True  # memory only: allowed
    new["run_dir"] = "elsewhere"  # never compared
    assert check_resume("R", 4, base, new, RESUME_KEYS) == (
        "changed on resume: model.fusion.remat: false -> true, trainer.eval_every: 500 -> 5"
    )
    for key, msg in (
        (("trainer", "seed"), "trainer.seed: 0 -> 1"),
        (("trainer", "batch_size"), "trainer.batch_size: 16 -> 1"),
        (("pipeline", "tactile_stride"), "pipeline.tactile_stride: 3 -> 1"),
    ):
        new2 = json.loads(json.dumps(base))
        new2[key[0]][key[1]] = 1
        with pytest.raises(ResumeMismatch, match=msg):
            check_resume("R", 4, base, new2, RESUME_KEYS)
        assert msg in check_resume("R", 4, base, new2, RESUME_KEYS, force=True)
    new3 = json.loads(json.dumps(base))
    new3["ablation"]["use_action"] = False
    with pytest.raises(ResumeMismatch, match="ablation.use_action: true -> false"):
        check_resume("R", 4, base, new3, RESUME_KEYS, force=True)
    with pytest.raises(ResumeMismatch, match='data_path: "/d/a.zarr" -> "/d/b.zarr"'):
        check_resume("R", 4, {}, {}, RESUME_KEYS, False, "/d/a.zarr", "/d/b.zarr")


# ------------------------------------------------------------------------------------ checkpoints


def _truncate_largest(step_dir):
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file()]
    big = max(files, key=lambda p: p.stat().st_size)
    os.truncate(big, big.stat().st_size // 2)
    return big.relative_to(step_dir), big.stat().st_size


def test_corrupt_latest_checkpoint_falls_back_and_is_kept_aside(run_dir, data, capsys):
    rel, size = _truncate_largest(run_dir / "checkpoints" / "4")
    result = run(make_cfg(data, run_dir), progress=False, stop_at=6)
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if "does not restore" in x)
    assert f"checkpoint {run_dir.resolve()}/checkpoints/4 does not restore (" in line
    assert line.endswith("; trying checkpoint 2")
    assert f"resumed from {run_dir.resolve()}/checkpoints/2" in out
    aside = run_dir / "checkpoints_corrupt" / "4"
    assert f"moved the corrupt checkpoint 4 aside to {aside.resolve()}" in out
    assert (aside / rel).stat().st_size == size  # kept as it was
    assert result["step"] == 6 and steps_of(run_dir) == [2, 4, 6]  # 4 saved again
    assert [r["step"] for r in rows(run_dir)] == [1, 2, 3, 4, 5, 6]


def test_no_restorable_checkpoint_is_a_clear_error(run_dir, data):
    for step in (2, 4):
        _truncate_largest(run_dir / "checkpoints" / str(step))
    with pytest.raises(NoUsableCheckpoint, match=r"no checkpoint in .* restores \(4: .*; 2: "):
        run(make_cfg(data, run_dir), progress=False)
    assert steps_of(run_dir) == [2, 4] and not (run_dir / "checkpoints_corrupt").exists()


# ------------------------------------------------------------------------------------ metrics


def test_resume_after_an_interruption_logs_no_step_twice(run_dir, data, capsys):
    before = rows(run_dir)
    # the interrupted run logged steps 3 and 4 and died before checkpoint 4 was written
    shutil.rmtree(run_dir / "checkpoints" / "4")
    run(make_cfg(data, run_dir), progress=False, stop_at=4)
    assert "dropped 2 rows after step 2" in capsys.readouterr().out
    after = rows(run_dir)
    assert [r["step"] for r in after] == [1, 2, 3, 4]
    np.testing.assert_allclose(
        [r["train/loss"] for r in after], [r["train/loss"] for r in before], rtol=1e-6
    )


def test_fresh_start_keeps_the_old_metrics_file(run_dir, data, capsys):
    shutil.rmtree(run_dir / "checkpoints")
    old = (run_dir / "metrics.jsonl").read_text()
    run(make_cfg(data, run_dir), progress=False, stop_at=0)
    kept = list(run_dir.glob("metrics.*.jsonl"))
    assert len(kept) == 1 and kept[0].read_text() == old
    assert f"the previous metrics.jsonl is kept as {kept[0]}" in capsys.readouterr().out
    assert not (run_dir / "metrics.jsonl").exists()


# ------------------------------------------------------------------------------------ binding


def test_bad_values_fail_when_the_config_is_bound(tmp_path):
    import experiments.pretrain  # noqa: F401  registers the schema

    cache = tmp_path / "cache"
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        for override, msg in (
            ("wandb.mode=offlne", "wandb.mode must be offline, online or disabled, got 'offlne'"),
            ("resume=maybe", "resume must be auto or force, got 'maybe'"),
            ("trainer.keep_checkpoints=0", "trainer.keep_checkpoints must be >= 1, got 0"),
            ("trainer.ema_decay=1.5", r"trainer.ema_decay must be in \[0, 1\), got 1.5"),
            ("model.fusion.heads=3", "model.fusion.width 32 must be divisible by"),
        ):
            cfg = compose("pretrain", overrides=[override, f"data.cache_dir={cache}"])
            with pytest.raises(ConfigError, match=msg):
                to_dataclass(cfg, PretrainConfig)
        with pytest.raises(Exception, match="Available options in 'wandb'"):  # Hydra's own
            compose("pretrain", overrides=["wandb=offlne"])
        ok = to_dataclass(compose("pretrain", overrides=["resume=force"]), PretrainConfig)
        assert ok.resume == "force" and ok.wandb.mode == "offline"
    assert not cache.exists()


def test_a_one_episode_dataset_trains_without_validation(tmp_path, capsys):
    one = tmp_path / "one.zarr"
    generate_dataset(
        one, SyntheticConfig(episodes=1, seed=1, resolution=16, episode_seconds=3.0), progress=False
    )
    # stopped at 2 of the 8 steps the other tests train: the same compiled train step
    res = run(make_cfg(one, tmp_path / "run"), progress=False, stop_at=2)
    assert res["step"] == 2 and res["eval"] == {}
    assert "1 episode(s), no validation split" in capsys.readouterr().out
    assert all("val/mse" not in r for r in rows(tmp_path / "run"))


class _StartupDone(Exception):
    """Raised where the model would be built: the data start-up is over."""


def test_startup_reads_a_read_only_dataset_once_per_split(tmp_path, monkeypatch, caplog):
    """``run()``'s data start-up on a dataset made read-only: the store is opened once, each
    split's chunk index is built once (the action statistics build theirs only on a cache
    miss), the second start-up says it reused the cache, and the dataset stays byte-identical.
    """
    import logging

    from exumi_jax.data import pipeline, stats
    from exumi_jax.pretraining import trainer as pretrain

    path = tmp_path / "ro.zarr"
    generate_dataset(
        path,
        SyntheticConfig(episodes=5, seed=2, resolution=16, episode_seconds=2.0),
        progress=False,
    )

    calls: dict[str, int] = {}

    def counting(module, name, key):
        real = getattr(module, name)
        if isinstance(real, type):

            class Counting(real):
                def __init__(self, *a, **k):
                    calls[key] = calls.get(key, 0) + 1
                    super().__init__(*a, **k)

            monkeypatch.setattr(module, name, Counting)
        else:

            def wrapper(*a, **k):
                calls[key] = calls.get(key, 0) + 1
                return real(*a, **k)

            monkeypatch.setattr(module, name, wrapper)

    counting(pipeline, "open_dataset", "open")
    counting(pipeline, "ChunkIndex", "split index")
    counting(stats, "ChunkIndex", "stats index")

    def stop(*a, **k):
        raise _StartupDone

    monkeypatch.setattr(pretrain, "build_model", stop)
    monkeypatch.setenv("EXUMI_CACHE", str(tmp_path / "cache"))
    before = tree_digest(path)
    seen = []
    with read_only(path):
        for i in range(2):
            calls.clear()
            caplog.clear()
            with caplog.at_level(logging.INFO, logger="exumi_jax.data.stats"):
                with pytest.raises(_StartupDone):
                    run(make_cfg(path, tmp_path / f"run{i}"), progress=False)
            seen.append((dict(calls), caplog.text))
    (first, log1), (second, log2) = seen
    assert first == {"open": 1, "split index": 2, "stats index": 1}
    assert "computed and cached" in log1
    assert second == {"open": 1, "split index": 2}
    assert "tactile activity reused from the cache" in log2
    assert "action statistics reused from the cache" in log2
    assert tree_digest(path) == before


# ------------------------------------------------------------------------------------ signals


def test_sigterm_finishes_the_pending_checkpoint_and_releases_the_lock(
    run_dir, data, monkeypatch, capsys
):
    """What a cluster scheduler sends: the run ends as on Ctrl-C (the checkpoint being written
    is completed, the lock removed) and the rerun resumes from that checkpoint."""
    import signal

    from exumi_jax.cli import Terminated
    from exumi_jax.engine.checkpoint import Checkpointer

    unhandled = []
    previous = signal.signal(signal.SIGTERM, lambda *a: unhandled.append(a))  # not the default
    save = Checkpointer.save

    def save_then_sigterm(self, step, *args):
        save(self, step, *args)  # asynchronous: still being written when the signal comes
        if step == 6:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(Checkpointer, "save", save_then_sigterm)
    try:
        with pytest.raises(Terminated):
            run(make_cfg(data, run_dir), progress=False)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert not unhandled, "SIGTERM reached the previous handler: the run did not handle it"
    assert not (run_dir / ".lock").exists()
    ckpts = run_dir / "checkpoints"
    assert steps_of(run_dir) == [2, 4, 6]
    assert not [p for p in ckpts.rglob("*") if "tmp" in p.name], "a half-written checkpoint"
    monkeypatch.setattr(Checkpointer, "save", save)
    capsys.readouterr()
    result = run(make_cfg(data, run_dir), progress=False)
    assert f"resumed from {ckpts.resolve()}/6" in capsys.readouterr().out
    assert result["step"] == 8


# ------------------------------------------------------------------------------------ evaluation


def test_evaluation_scores_the_ema_parameters_not_the_raw_ones(data, tmp_path):
    from exumi_jax.engine import loop
    from exumi_jax.engine.step import ModelBinder, make_mesh
    from exumi_jax.pretraining.trainer import pretrain_job

    cfg = make_cfg(data, tmp_path / "run", max_steps=4, eval_every=4, ema_decay=0.5, lr=2e-2)
    job = pretrain_job(cfg)
    result = loop.train(job, progress=False, return_state=True)
    state = result["state"]
    model = job.make_model()
    bind, _ = ModelBinder.of(model)
    val = job.make_data(1).val_loader
    key = jax.random.fold_in(jax.random.wrap_key_data(jax.numpy.asarray(state["rng"])), 0x5EED)

    def scores(params):
        metrics, _ = loop.evaluate(
            job.make_evaluator(bind), params, val, make_mesh(None), key,
            cfg.trainer.eval_batches, model.batch_keys,
        )  # fmt: skip
        return metrics

    logged, ema, raw = result["eval"], scores(state["ema"]), scores(state["params"])
    scalar = [k for k, v in ema.items() if isinstance(v, float)]
    apart = {k for k in scalar if abs(ema[k] - raw[k]) > 2e-4 * max(abs(raw[k]), 1e-9)}
    assert apart, f"EMA and raw parameters must score apart for this check: {ema} vs {raw}"
    for k in apart:
        assert logged[k] == pytest.approx(ema[k], rel=1e-5), k
