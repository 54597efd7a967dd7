"""TPP loader throughput on synthetic play (dense contact) and task (sparse) data at 224 x 224.

Reports batches/s and samples/s with 0, 1 and 2 worker processes and the acceptance rate of
rejection sampling. Run: python benchmarks/loader.py [--episodes 4] [--batch 8]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from exumi_jax.data.pipeline import make_loader, pipeline_info
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset


def measure(path: Path, batch: int, workers: int, seconds: float) -> tuple[float, float]:
    it = iter(make_loader(path, batch, seed=0, num_workers=workers, shard_index=0, shard_count=1))
    next(it)  # start-up (workers, store open) is not throughput
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        next(it)
        n += 1
    dt = time.perf_counter() - t0
    if hasattr(it, "close"):
        it.close()
    return n / dt, n * batch / dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=6.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    try:
        for mode in ("play", "task"):
            path = tmp / f"{mode}.zarr"
            generate_dataset(
                path,
                SyntheticConfig(
                    episodes=args.episodes, mode=mode, resolution=224, episode_seconds=8.0
                ),
                progress=False,
            )
            info = pipeline_info(path)
            print(
                f"\n{mode}: {info['candidates']} candidate chunks, acceptance rate {info['acceptance_rate']:.1%}"
                f" (expected draws per sample {1 / max(info['acceptance_rate'], 1e-9):.1f})"
            )
            print(
                f"{'workers':>8s} {'batches/s':>10s} {'samples/s':>10s}   batch {args.batch}, 224x224"
            )
            for workers in (0, 1, 2):
                bps, sps = measure(path, args.batch, workers, args.seconds)
                print(f"{workers:8d} {bps:10.2f} {sps:10.1f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
