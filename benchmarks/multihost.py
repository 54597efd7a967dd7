"""The cost of the multi-process path: the same tiny pretraining run as 1 process x 2 CPU devices
and as 2 processes x 1 device (gloo collectives over localhost), on the default data.

    python benchmarks/multihost.py [--steps 60] [--batch 16] [--model tiny]

Both split the global batch over two devices on the same two cores, so the difference is what
the multi-controller runtime costs: the gradient all-reduce through gloo instead of in-process,
the global-array assembly and the gathered evaluation. Reports the median samples/s of the
logged steps after the first 10 (compilation excluded) and the ratio, and checks that the two
runs trained the same model: the largest relative difference of their train losses.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _cmd(run_dir: Path, args: argparse.Namespace, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "experiments.pretrain", f"model={args.model}",
        f"trainer.max_steps={args.steps}", f"trainer.batch_size={args.batch}",
        f"trainer.eval_every={args.steps}", f"trainer.checkpoint_every={args.steps}",
        "trainer.log_every=5", "trainer.eval_batches=2", f"run_dir={run_dir}",
        "wandb=disabled", *extra,
    ]  # fmt: skip


def _rows(run_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]


def _samples_per_s(run_dir: Path) -> float:
    rates = [r["samples_per_s"] for r in _rows(run_dir) if "samples_per_s" in r and r["step"] > 10]
    return float(np.median(rates))


def _losses(run_dir: Path) -> np.ndarray:
    return np.array([r["train/loss"] for r in _rows(run_dir) if "train/loss" in r])


def _env(**kw: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    return dict(env, PYTHONPATH=str(ROOT), **kw)


def one_process(tmp: Path, args: argparse.Namespace) -> tuple[float, float]:
    run_dir = tmp / "one"
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    t0 = time.perf_counter()
    subprocess.run(_cmd(run_dir, args, "trainer.num_devices=2"), env=_env(XLA_FLAGS=flags),
                   check=True, capture_output=True)  # fmt: skip
    return _samples_per_s(run_dir), time.perf_counter() - t0


def two_processes(tmp: Path, args: argparse.Namespace) -> tuple[float, float]:
    run_dir = tmp / "two"
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    procs = [
        subprocess.Popen(
            _cmd(run_dir, args, "distributed=true"),
            env=_env(
                JAX_COORDINATOR_ADDRESS=f"localhost:{port}",
                JAX_NUM_PROCESSES="2",
                JAX_PROCESS_ID=str(i),
            ),  # fmt: skip
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        for i in range(2)
    ]
    for i, p in enumerate(procs):
        _, err = p.communicate()
        if p.returncode:
            raise RuntimeError(f"process {i} failed:\n{err.decode()[-3000:]}")
    return _samples_per_s(run_dir), time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="tiny")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch", type=int, default=16)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="exumi_multihost_"))
    try:
        a, wa = one_process(tmp, args)
        b, wb = two_processes(tmp, args)
        la, lb = _losses(tmp / "one"), _losses(tmp / "two")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(
        f"model={args.model} global batch {args.batch}, {args.steps} steps, {os.cpu_count()} cores"
    )
    print(
        f"  1 process  x 2 devices: {a:7.2f} samples/s ({args.batch / a:.3f} s/step), run {wa:.0f} s"
    )
    print(
        f"  2 processes x 1 device: {b:7.2f} samples/s ({args.batch / b:.3f} s/step), run {wb:.0f} s"
    )
    print(f"  multi-process / single-process throughput: {b / a:.2f}x")
    diff = np.max(np.abs(lb - la) / np.abs(la)) if la.shape == lb.shape else float("nan")
    print(f"  train losses at {len(la)} logged steps: largest relative difference {diff:.2e}")


if __name__ == "__main__":
    main()
