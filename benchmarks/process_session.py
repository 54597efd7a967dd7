"""Session processing throughput and peak memory against session length.

Builds synthetic raw sessions of 2, 4 and 8 demos of 10 s (GoPro 320 x 240 at 30 fps, two
640 x 480 tactile streams at 30 fps, AR at 72 Hz), processes each in a fresh process at the
paper's 224 x 224 and prints frames/s and peak RSS: the RSS must not grow with the number of
demos (streams are decoded chunk by chunk, one demo in memory at a time).
Run: python benchmarks/process_session.py [--demos 2 4 8] [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = """
import json, resource, sys, time
from exumi_jax.data.raw.session import ProcessConfig, process_session
t = time.perf_counter()
rep = process_session(sys.argv[1], sys.argv[2], ProcessConfig(progress=False))
dt = time.perf_counter() - t
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"seconds": dt, "frames": rep["usable_frames"], "rss_mb": rss}))
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--demos", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--seconds", type=int, default=10)
    args = ap.parse_args()
    from exumi_jax.sim.synthetic_session import SessionConfig, make_session

    tmp = Path(tempfile.mkdtemp())
    print(f"demos of {args.seconds} s; tactile 640 x 480 x 2 at 30 fps -> 224 x 224")
    for n in args.demos:
        root = tmp / f"s{n}"
        t0 = time.perf_counter()
        make_session(root, SessionConfig(demos=n, demo_seconds=args.seconds))
        gen = time.perf_counter() - t0
        # latency fit is part of processing; run it once first so the timing is the demos'
        subprocess.run([sys.executable, "-c", CHILD, str(root), str(tmp / f"warm{n}.zarr")],
                       check=True, capture_output=True)  # fmt: skip
        r = subprocess.run(
            [sys.executable, "-c", CHILD, str(root), str(tmp / f"d{n}.zarr")],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
        m = json.loads(r.stdout.strip().splitlines()[-1])
        print(
            f"  {n} demos: {m['frames']:5d} frames in {m['seconds']:5.1f} s = "
            f"{m['frames'] / m['seconds']:5.1f} frames/s, peak RSS {m['rss_mb']:5.0f} MB "
            f"(fixture {gen:.0f} s)"
        )


if __name__ == "__main__":
    main()
