"""The ablation sweep: one run per (ablation, seed) through the real training loop, finished
runs skipped, interrupted ones resumed, and the paper-style table."""

import csv
import json
import multiprocessing
from pathlib import Path

import pytest
from helpers import TINY_MODEL, sweep_worker_stand_in

from exumi_jax.cli import ConfigError, to_dataclass
from exumi_jax.pretraining.trainer import run
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset
from exumi_jax.studies.sweep import (
    SweepConfig,
    core_groups,
    last_eval,
    run_probes,
    run_sweep,
)
from exumi_jax.studies.sweep_table import (
    summarize,
    table_markdown,
    write_probe_results,
    write_results,
)


def sweep_cfg(out, data, **kw) -> SweepConfig:
    trainer = {
        "max_steps": 2,
        "batch_size": 4,
        "eval_every": 2,
        "checkpoint_every": 1,
        "warmup_steps": 1,
        "eval_batches": 1,
        "eval_sample_steps": 2,
        "log_every": 1,
    }
    return to_dataclass(
        {
            "out": str(out),
            "data": {"path": str(data)},
            "model": TINY_MODEL,
            "trainer": trainer,
            "progress": False,
            **kw,
        },
        SweepConfig,
    )


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep_data") / "tiny.zarr"
    generate_dataset(
        out, SyntheticConfig(episodes=5, seed=1, resolution=16, episode_seconds=3.0), progress=False
    )
    return out


def test_sweep_trains_each_run_once_and_writes_the_table(tmp_path, data):
    calls = []

    def counting_run(cfg, progress=True):
        name = cfg.ablation.name if cfg.method == "tpp" else cfg.method
        calls.append((name, cfg.trainer.seed))
        return run(cfg, progress=progress)

    # two seeds of one ablation: the second compiles nothing new (the other ablations' rows
    # and switches are checked on stand-in runs below)
    cfg = sweep_cfg(tmp_path / "sw", data, ablations=["full"], seeds=[3, 4])
    rows = run_sweep(cfg, train=counting_run)
    assert calls == [("full", 3), ("full", 4)]
    assert [(r["ablation"], r["seed"], r["steps"]) for r in rows] == [
        ("full", 3, 2),
        ("full", 4, 2),
    ]
    for r in rows:  # from the run's own metrics.jsonl
        ev = last_eval(r["run_dir"])
        assert r["val_mse"] == ev["val/mse"] and r["wall_s"] > 0
    assert rows[0]["val_mse_persistence"] == rows[1]["val_mse_persistence"]
    paths = write_results(rows, cfg.out)
    with paths["csv"].open() as f:
        got = list(csv.DictReader(f))
    assert {"ablation", "seed", "val_mse", "val_mse_shuffled_actions", "steps", "wall_s",
            "run_dir"} <= set(got[0])  # fmt: skip
    assert [(g["ablation"], g["seed"]) for g in got] == [("full", "3"), ("full", "4")]
    table = paths["table"].read_text()
    assert table.count("\n| ✓ | ✓ | ✓ |") == 1 and " +- " in table  # mean +- std of 2 seeds
    assert "*persistence*" in table and "*mean frame*" in table
    assert paths["plot"].stat().st_size > 0
    # a rerun trains nothing and gives the same rows
    calls.clear()
    assert run_sweep(cfg, train=counting_run) == rows and calls == []
    # the BYOL baseline and the probes on the same out: full is finished, BYOL trains; the
    # probe table has TPP, BYOL and the random-init floor, and a rerun probes nothing again
    more = sweep_cfg(tmp_path / "sw", data, ablations=["full"], seeds=[3], baselines=["byol"],
                     probes=True, probe_train_chunks=24,
                     byol={"channels": [4, 8], "feature_dim": 12, "hidden_dim": 16})  # fmt: skip
    calls.clear()
    assert run_sweep(more, train=counting_run) == rows[:1]
    assert (
        calls == [("byol", 3)] and last_eval(tmp_path / "sw" / "runs" / "byol_seed3")["step"] == 2
    )
    probes = run_probes(more)
    assert [(p["encoder"], p["method"]) for p in probes] == [
        ("full", "tpp"), ("byol", "byol"), ("random", "random"), ("pixels", "pixels")
    ]  # fmt: skip
    assert (
        probes[1]["feature_dim"] == 12 and probes[0]["feature_dim"] == TINY_MODEL["fusion"]["width"]
    )
    assert len({p["val_chunks"] for p in probes}) == 1  # the same validation chunks for all
    table = write_probe_results(probes, more.out)["probe_table"].read_text()
    assert all(f"| {name} |" in table for name in ("full", "byol", "random", "pixels"))
    assert "*train mean / majority class*" in table
    assert run_probes(more, probe=lambda cfg: pytest.fail(f"probed {cfg.encoder} again")) == probes


def _fake_train(fail_on=None):
    """A stand-in for ``run`` that writes one eval row at max_steps (or is interrupted)."""
    import json

    seen = []

    def train(cfg, progress=True):
        seen.append(cfg.ablation.name)
        if cfg.ablation.name == fail_on:
            raise KeyboardInterrupt
        d = Path(cfg.run_dir)
        d.mkdir(parents=True, exist_ok=True)
        mse = {"full": 0.5, "no_action": 0.7, "no_history": 1.2}[cfg.ablation.name]
        mse += 0.01 * cfg.trainer.seed
        row = {"step": cfg.trainer.max_steps, "val/mse": mse, "val/mse_shuffled_actions": 0.9,
               "val/mse_persistence": 1.0, "val/mse_mean_frame": 2.0, "val/chunks": 8,
               "val/mse_per_step": [0.1, 0.2, 0.3, 0.4],
               "val/mse_persistence_per_step": [0.2, 0.3, 0.4, 0.5]}  # fmt: skip
        (d / "metrics.jsonl").write_text(json.dumps(row) + "\n")

    return train, seen


def test_an_interrupted_sweep_resumes_where_it_stopped(tmp_path, data):
    cfg = sweep_cfg(tmp_path / "sw", data, ablations=["full", "no_action"], seeds=[0, 1])
    train, seen = _fake_train(fail_on="no_action")
    with pytest.raises(KeyboardInterrupt):
        run_sweep(cfg, train=train)
    assert seen == ["full", "full", "no_action"]
    train, seen = _fake_train()
    rows = run_sweep(cfg, train=train)
    assert seen == ["no_action", "no_action"]  # the finished runs are not rerun
    assert [(r["ablation"], r["seed"]) for r in rows] == [
        ("full", 0), ("full", 1), ("no_action", 0), ("no_action", 1)
    ]  # fmt: skip


def test_table_marks_best_spread_and_rows_that_do_not_beat_persistence(tmp_path, data):
    cfg = sweep_cfg(tmp_path / "sw", data, ablations=["full", "no_history"], seeds=[0, 1])
    train, _ = _fake_train()
    rows = run_sweep(cfg, train=train)
    s = {x["ablation"]: x for x in summarize(rows)}
    assert s["full"]["mse"] == pytest.approx(0.505) and s["full"]["std"] == pytest.approx(
        0.00707107, rel=1e-5
    )
    table = table_markdown(rows)
    lines = table.splitlines()
    full = next(ln for ln in lines if ln.startswith("| ✓ | ✓ | ✓ |"))
    nohist = next(ln for ln in lines if ln.startswith("| ✗ |"))
    assert "**0.50500 +- 0.00707**" in full and "does not beat persistence" not in full
    assert "does not beat persistence" in nohist and "**" not in nohist
    assert "0.2000 0.3000 0.4000 0.5000" in table  # persistence's own per-step curve


def test_bad_sweep_configs_are_refused(tmp_path, data):
    with pytest.raises(ConfigError, match="unknown ablation 'no_touch'"):
        sweep_cfg(tmp_path, data, ablations=["full", "no_touch"])
    with pytest.raises(ConfigError, match="seeds must be distinct"):
        sweep_cfg(tmp_path, data, seeds=[1, 1])
    with pytest.raises(ConfigError, match="baselines can be"):
        sweep_cfg(tmp_path, data, baselines=["simclr"])
    with pytest.raises(ConfigError, match="parallel must be >= 1"):
        sweep_cfg(tmp_path, data, parallel=0)


def test_parallel_runs_get_disjoint_core_groups():
    assert core_groups(2, [0, 1]) == [[0], [1]]
    assert core_groups(2, [4, 5, 6, 7, 9]) == [[4, 5, 6], [7, 9]]
    assert core_groups(1, [3, 1]) == [[1, 3]]
    with pytest.raises(ValueError, match="parallel=3, but this process may run on 2 core"):
        core_groups(3, [0, 1])


def test_parallel_sweep_trains_in_pinned_single_threaded_workers(tmp_path, data):
    # the real training runs in workers exactly as serially (tested above); here the
    # machinery: spawned workers, one core each, the one-core XLA flags, logs, failures named
    cfg = sweep_cfg(tmp_path / "sw", data, ablations=["full", "no_action", "no_history"],
                    seeds=[0, 1], parallel=2)  # fmt: skip
    (tmp_path / "sw" / "runs").mkdir(parents=True)
    (tmp_path / "sw" / "runs" / "fail_no_history").touch()
    with pytest.raises(RuntimeError, match=r"2 of 6 runs failed: .*no_history seed 0 .*train.log"):
        run_sweep(cfg, train=sweep_worker_stand_in)
    runs = tmp_path / "sw" / "runs"
    seen = {}
    for d in sorted(runs.glob("*_seed*")):
        w = json.loads((d / "worker.json").read_text())
        seen[d.name] = (w["pid"], tuple(w["cores"]))
        assert "--xla_cpu_multi_thread_eigen=false" in w["xla_flags"]
        assert f"stand-in training {d.name}" in (d / "train.log").read_text()
        assert json.loads((d / "sweep.json").read_text())["wall_s"] > 0
    assert len(seen) == 6 and len({p for p, _ in seen.values()}) == 2  # two workers
    assert sorted({c for _, c in seen.values()}) == [(0,), (1,)]  # one core each
    assert "planted failure" in (runs / "no_history_seed1" / "train.log").read_text()
    # the finished runs are kept: after the fix, a rerun trains only the two that failed
    (runs / "fail_no_history").unlink()
    rows = run_sweep(cfg, train=sweep_worker_stand_in)
    assert [(r["ablation"], r["seed"]) for r in rows] == [
        (a, s) for a in ("full", "no_action", "no_history") for s in (0, 1)
    ]
    pids = {d.name: json.loads((d / "worker.json").read_text())["pid"] for d in runs.glob("*_s*")}
    assert {k: v for k, v in pids.items() if "no_history" not in k} == {
        k: p for k, (p, _) in seen.items() if "no_history" not in k
    }
    assert pids["no_history_seed0"] != seen["no_history_seed0"][0]  # a new worker trained it

    # Ctrl-C: the sweep stops (no queued run starts) and leaves no worker behind
    cfg.ablations = ["no_rgb", "full", "no_action", "no_history"]
    cfg.seeds = [5, 6, 7]
    with pytest.raises(KeyboardInterrupt):
        run_sweep(cfg, train=sweep_worker_stand_in)
    assert multiprocessing.active_children() == []
    assert len(list(runs.glob("*_seed[567]"))) < 12
