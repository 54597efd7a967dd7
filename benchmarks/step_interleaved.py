"""Train-step variants timed in turns in one process, on one state: differences of a few per cent.

    python benchmarks/step_interleaved.py --model paper --variant "" \\
        --variant "fusion.remat_save_dots=true" --rounds 4

Separate runs of ``train_step.py`` on a shared VM differ by 10-20 % from the machine's drift
alone, which hides a change of a few per cent.
Here each variant (model-config overrides, ``KEY=VALUE`` separated by spaces; ``""`` = as
configured) is compiled in the same process, and the variants then take turns on one training
state, in alternating order per round (A B C, C B A, ...), so that a drift hits them alike.
The variants must have the same parameters (remat and other schedule switches, not shapes):
they pass one state along. Prints each step's time and loss, and per variant the median over
the rounds after the first (the first call of each program is a warm-up) and its ratio to the
first variant.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="paper")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--mu-dtype", default=None, choices=["float32", "bfloat16"])
    ap.add_argument("--variant", action="append", default=[], metavar='"KEY=VALUE ..."',
                    help="model-config overrides of one variant; repeat, the first is the base")  # fmt: skip
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args()
    if len(args.variant) < 2:
        sys.exit('give at least two --variant (e.g. --variant "" --variant "vae.remat=false")')
    if args.rounds < 2:
        sys.exit("--rounds must be >= 2: the first round is a warm-up")

    import jax
    import train_step as ts

    from exumi_jax.engine.memory import release_host_memory, rss_gb

    mu = args.mu_dtype or ts.trainer_mu_dtype(args.model)
    compiled, make_state, batch, shapes0 = {}, None, None, None
    for i, variant in enumerate(args.variant):
        sets = variant.split()
        step, shapes, make, b, _, _ = ts.setup(args.model, args.batch, args.dtype, mu, sets)
        if i == 0:
            make_state, batch, shapes0 = make, b, shapes
        elif jax.tree.structure(shapes) != jax.tree.structure(shapes0) or any(
            (x.shape, x.dtype) != (y.shape, y.dtype)
            for x, y in zip(jax.tree.leaves(shapes), jax.tree.leaves(shapes0), strict=True)
        ):
            sys.exit(f"variant {variant!r} has other parameters than {args.variant[0]!r}")
        del make  # its parameters: only the first variant's make the state
        name = variant or "(as configured)"
        compiled[name] = step.lower(shapes0, batch).compile()
        temp = compiled[name].memory_analysis().temp_size_in_bytes / 1e9
        release_host_memory(clear_jax_caches=True)
        print(f"compiled {name}: XLA temporaries {temp:.3f} GB", flush=True)
    state = make_state()
    release_host_memory(clear_jax_caches=True)
    print(f"RSS with the state and {len(compiled)} programs: {rss_gb()[0]:.2f} GB", flush=True)
    names = list(compiled)
    times: dict[str, list[float]] = {n: [] for n in names}
    for r in range(args.rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            t0 = time.perf_counter()
            state, metrics = compiled[name](state, batch)
            jax.block_until_ready(metrics["loss"])
            times[name].append(time.perf_counter() - t0)
            print(f"round {r + 1} {name}: {times[name][-1]:.2f} s, loss {float(metrics['loss']):.6f}",
                  flush=True)  # fmt: skip
    base = statistics.median(times[names[0]][1:])
    print(f"medians over rounds 2-{args.rounds} (round 1 is a warm-up):")
    for name in names:
        med = statistics.median(times[name][1:])
        steps = " ".join(f"{x:.2f}" for x in times[name][1:])
        print(f"  {name:40s} {med:8.2f} s  {med / base:6.3f}x  ({steps})")


if __name__ == "__main__":
    main()
