"""Two JAX processes (gloo collectives on this CPU) train as one: the same losses, eval and
checkpoints as a single process with the same global batch.

The processes run the BYOL baseline: the same training loop, data sharding, global batches,
gathered evaluation and checkpoints as TPP, and its step compiles in 30 s where TPP's takes
100 s per process here (and XLA:CPU does not cache multi-process programs). The TPP evaluator's
reduction over processes is checked in-process below; ``benchmarks/multihost.py`` trains TPP
itself in two processes against one and prints how far their losses differ."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import tiny_train_data

from exumi_jax.engine.distributed import ENV_KEYS, initialize
from exumi_jax.engine.errors import ResumeMismatch
from exumi_jax.engine.loop import _check_processes

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_train_data(tmp_path_factory.mktemp("multihost") / "tiny.zarr")


def _args(data: Path, run_dir: Path, steps: int, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "experiments.pretrain", "method=byol", "model=tiny",
        f"data.path={data}", "trainer=tiny", f"trainer.max_steps={steps}",
        "trainer.batch_size=4", "trainer.eval_every=4", "trainer.checkpoint_every=2",
        "trainer.log_every=1", "trainer.eval_batches=2", f"run_dir={run_dir}", "wandb=disabled",
        "model.resolution=16", "model.rgb_resolution=16", "byol.channels=[4,8]",
        "byol.feature_dim=12", "byol.hidden_dim=16", *extra,
    ]  # fmt: skip


def _env(**kw: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ENV_KEYS}
    return dict(env, PYTHONPATH=str(ROOT), **kw)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _group(data: Path, run_dir: Path, steps: int, n: int = 2) -> list[str]:
    """Run ``n`` processes of one job to the end; returns their outputs."""
    port = _free_port()
    procs = [
        subprocess.Popen(
            _args(data, run_dir, steps, "distributed=true"),
            cwd=run_dir.parent,
            env=_env(
                JAX_COORDINATOR_ADDRESS=f"localhost:{port}",
                JAX_NUM_PROCESSES=str(n),
                JAX_PROCESS_ID=str(i),
            ),  # fmt: skip
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(n)
    ]
    outs = []
    try:
        for p in procs:
            out, _ = p.communicate(timeout=600)
            outs.append(out)
    finally:
        for p in procs:
            p.kill()
    for i, (p, out) in enumerate(zip(procs, outs, strict=True)):
        assert p.returncode == 0, f"process {i}:\n{out[-4000:]}"
    return outs


def _rows(run_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]


def test_two_processes_train_evaluate_and_resume_as_one(data, tmp_path):
    single = tmp_path / "single"
    res = subprocess.run(_args(data, single, 4), cwd=tmp_path, env=_env(), capture_output=True,
                         text=True, timeout=600)  # fmt: skip
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]

    group = tmp_path / "group"
    _group(data, group, 2)  # 2 steps, checkpoint, stop ...
    outs = _group(data, group, 4)  # ... and resumed by a new group of two for steps 3, 4
    assert all("resumed from" in out for out in outs)

    want, got = _rows(single), _rows(group)  # process 0 alone wrote metrics.jsonl
    train = [r["step"] for r in got if "train/loss" in r]
    assert train == [1, 2, 3, 4] == [r["step"] for r in want if "train/loss" in r]
    for a, b in zip([r for r in want if "train/loss" in r], [r for r in got if "train/loss" in r],
                    strict=True):  # fmt: skip
        for k in ("train/loss", "grad_norm"):
            np.testing.assert_allclose(b[k], a[k], rtol=1e-4, err_msg=f"step {a['step']} {k}")
    # the eval gathers both processes' rows: the same chunks and metrics as one process
    ev_want = [r for r in want if "val/byol_loss" in r][-1]
    ev_got = [r for r in got if "val/byol_loss" in r][-1]
    assert ev_got["val/chunks"] == ev_want["val/chunks"] == 8  # 2 batches of the global 4
    for k in ("val/byol_loss", "val/feature_std"):
        np.testing.assert_allclose(ev_got[k], ev_want[k], rtol=1e-4, err_msg=k)


def test_a_run_resumes_only_with_the_process_count_that_wrote_it(tmp_path):
    class Written:  # the newest checkpoint's meta, as a group of two wrote it
        def latest_meta(self):
            return 4, {"processes": 2}

    with pytest.raises(ResumeMismatch, match=r"written by 2 JAX process\(es\), this run has 1"):
        _check_processes(Written(), tmp_path)

    class Old:  # checkpoints of earlier versions: one process
        def latest_meta(self):
            return 4, {}

    _check_processes(Old(), tmp_path)


def test_coordinator_settings_are_all_or_nothing():
    with pytest.raises(ValueError, match=r"JAX_NUM_PROCESSES', 'JAX_PROCESS_ID'\] are not"):
        initialize({"JAX_COORDINATOR_ADDRESS": "localhost:1234"})
    with pytest.raises(ValueError, match="JAX_PROCESS_ID 2 not in"):
        initialize(dict(zip(ENV_KEYS, ["localhost:1", "2", "2"], strict=True)))
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES / JAX_PROCESS_ID"):
        initialize(dict(zip(ENV_KEYS, ["localhost:1", "two", "0"], strict=True)))


def test_tpp_eval_sums_over_processes_equal_one_process(monkeypatch):
    # two "processes" each evaluate half of every batch; adding their sums (what
    # sum_over_processes does through the collectives) gives the one-process metrics
    from exumi_jax.pretraining import evaluation

    rng = np.random.default_rng(0)
    true = rng.random((6, 4, 5, 3, 3))
    pred = rng.random((6, 4, 5, 3, 3))
    hist = rng.random((6, 4, 5, 3, 3))

    def fill(acc, rows):
        acc.add_truth(true[rows])
        acc.add("mse", pred[rows], true[rows])
        acc.add("mse_persistence", evaluation.persistence(hist[rows]), true[rows])

    one = evaluation.ErrorAccumulator()
    fill(one, slice(None))
    halves = [evaluation.ErrorAccumulator(), evaluation.ErrorAccumulator()]
    fill(halves[0], slice(0, 3))
    fill(halves[1], slice(3, 6))
    trees = []
    monkeypatch.setattr(evaluation, "sum_over_processes", lambda t: trees.append(t) or t)
    halves[1].reduce_over_processes(["mse_persistence", "mse"])  # record process 1's sums
    monkeypatch.setattr(
        evaluation,
        "sum_over_processes",
        lambda t: jax.tree.map(lambda a, b: np.asarray(a) + np.asarray(b), t, trees[0]),
    )
    halves[0].reduce_over_processes(["mse_persistence", "mse"])
    got, want = halves[0].metrics(), one.metrics()
    assert got.keys() == want.keys() and got["val/chunks"] == 6
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-12, err_msg=k)
