"""Random 8-frame chunk reads of tactile_combined + camera0_rgb at 224 x 224.

Compares, on one core, the same frames read
  - from our zarr store (Blosc-LZ4, one chunk per frame),
  - from the same layout with other codecs (none, Blosc-zstd),
  - from JPEG-XL level 99 (what UMI datasets use),
  - from an uncompressed in-memory numpy array (the ceiling: a memcpy).
A "frame" is one tactile + one RGB image. Run: python benchmarks/store_read.py [--episodes 4]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numcodecs
import numpy as np
import zarr
from imagecodecs.numcodecs import Jpegxl

from exumi_jax.data.store import open_dataset
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset

KEYS = ("tactile_combined", "camera0_rgb")


def bench(read, starts, seconds: float) -> float:
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for s in starts[n % len(starts) :][:64]:
            read(s)
            n += 1
    return n * 8 / (time.perf_counter() - t0)


def copy_with(src: Path, dst: Path, compressor) -> None:
    root = zarr.open_group(str(src), mode="r")
    out = zarr.open_group(str(dst), mode="w")
    g = out.create_group("data")
    for key in KEYS:
        arr = root["data"][key][:]
        g.create_dataset(key, data=arr, chunks=(1,) + arr.shape[1:], compressor=compressor)


def disk_bytes(path: Path, key: str) -> int:
    return sum(
        f.stat().st_size for f in (path / "data" / key).iterdir() if not f.name.startswith(".")
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args()
    numcodecs.blosc.set_nthreads(1)  # one core
    tmp = Path(tempfile.mkdtemp())
    try:
        src = tmp / "play.zarr"
        t = time.perf_counter()
        generate_dataset(
            src,
            SyntheticConfig(episodes=args.episodes, resolution=224, episode_seconds=6.0),
            progress=True,
        )
        print(f"generated {src.name} in {time.perf_counter() - t:.1f} s")
        ds = open_dataset(src)
        n = ds.num_frames
        rng = np.random.default_rng(0)
        # random chunk starts that stay inside one episode
        eps = rng.integers(0, ds.num_episodes, 4096)
        starts = [(int(e), int(rng.integers(0, ds.episode_length(int(e)) - 8))) for e in eps]
        gstarts = [ds.episode_bounds(e)[0] + s for e, s in starts]
        raw_bytes = {k: ds.array(k).nbytes for k in KEYS}
        results = {}
        # ceiling: in-memory numpy
        mem = {k: ds.array(k)[:n] for k in KEYS}
        results["numpy in memory"] = (
            bench(lambda s: [mem[k][s : s + 8].copy() for k in KEYS], gstarts, args.seconds),
            1.0,
        )
        # ours
        results["zarr blosc-lz4 (ours)"] = (
            bench(lambda es: ds.frames(es[0], es[1], es[1] + 8, KEYS), starts, args.seconds),
            sum(raw_bytes.values()) / sum(disk_bytes(src, k) for k in KEYS),
        )
        for name, comp in [
            ("zarr uncompressed", None),
            ("zarr blosc-zstd-3", numcodecs.Blosc("zstd", 3, numcodecs.Blosc.SHUFFLE)),
            ("zarr jpeg-xl-99 (UMI)", Jpegxl(level=99, numthreads=1)),
        ]:
            dst = tmp / name.split()[1]
            copy_with(src, dst, comp)
            arrs = {k: zarr.open_group(str(dst), mode="r")["data"][k] for k in KEYS}
            ratio = sum(raw_bytes.values()) / sum(disk_bytes(dst, k) for k in KEYS)
            secs = args.seconds if "jpeg" not in name else min(args.seconds, 2.0)
            results[name] = (
                bench(lambda s, a=arrs: [a[k][s : s + 8] for k in KEYS], gstarts, secs),
                ratio,
            )
        ceiling = results["numpy in memory"][0]
        ours = results["zarr blosc-lz4 (ours)"][0]
        print(f"\n{n} frames of {'+'.join(KEYS)} at 224x224, random 8-frame chunks, 1 core")
        print(
            f"{'reader':26s} {'frames/s':>10s} {'vs numpy':>9s} {'vs ours':>8s} {'compression':>12s}"
        )
        for name, (fps, ratio) in results.items():
            print(f"{name:26s} {fps:10.0f} {fps / ceiling:9.3f} {fps / ours:8.2f} {ratio:11.1f}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
