"""Where a train step's XLA temporaries go: the buffers live at the step's memory peak.

    python benchmarks/xla_memory.py --model paper
    python benchmarks/xla_memory.py --model paper --set fusion.remat_save_dots=true --top 40

Compiles the batch-1 step of ``benchmarks/train_step.py`` (nothing is run) with an XLA dump,
reads XLA's buffer assignment and the schedule's live ranges, and prints:

- the temporaries block XLA allocates (``memory_analysis().temp_size_in_bytes``) beside the most
  bytes live at any one instruction: their difference is lost to packing the buffers into that
  block. Each element of a tuple counts on its own (a loop's carry: the fusion stacks' gradient
  accumulators), and a slice of the block that aliased values share (a loop's carry, its body's
  parameter and result) counts once, and ``(phi)`` values count (without either, the live peak
  reads far too low and packing looks lossy);
- the bytes live at that peak and at the instruction where the block's top is first reached,
  per part of the model (the ``jax.named_scope`` of ``TPP.loss``) and per kind: forward values
  kept for the backward pass, activations recomputed under ``jax.checkpoint``, backward-pass
  buffers, and the rest (gradient accumulators and the copies XLA makes of them, the optimizer);
- the largest buffers live at the peak, with the jax operation that made each and its range in
  the schedule;
- the layout at the block's top: the buffers live there by offset in the block, each with the
  free space below it (what long-lived buffers placed under short-lived ones cost).

The parameters, EMA and Adam moments are the step's arguments (donated, updated in place): they
are not temporaries and are printed apart.
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

# the named scopes of TPP.loss, in the order the forward pass meets them
PARTS = (
    "vae_encode_history",
    "vae_encode_future",
    "vae_reconstruction",
    "fusion_encoder",
    "fusion_decoder",
    "diffusion_head",
    "decode_prediction",
)


def kind_of(op_name: str) -> str:
    """The kind of buffer an HLO value is, from its jax ``op_name``."""
    if "rematted_computation" in op_name:
        return "recomputed (checkpoint)"
    if "/transpose(" in op_name:
        return "backward"
    if "/jvp(" in op_name:
        return "forward, kept for backward"
    return "other (grad buffers, copies, optimizer)"


def part_of(op_name: str) -> str:
    """The named scope of ``TPP.loss`` an op is in (``jvp(fusion_decoder)/...``), or ``-``."""
    found = re.search(r"[/(](" + "|".join(PARTS) + r")[/)]", "/" + op_name)
    return found.group(1) if found else "-"


def _key(name: str) -> str:
    """``name{index}``: one HLO value, each element of a tuple (a loop's carry) on its own."""
    return name if "{" in name else name + "{}"


def _read_dump(dump: Path) -> tuple[list, dict, list, dict]:
    """``(temp values, live ranges, schedule, op names)`` of the dumped train step."""

    def one(pattern: str) -> Path:
        found = glob.glob(str(dump / f"*jit_train_step.{pattern}"))
        if not found:
            sys.exit(f"no {pattern} in the XLA dump {dump} (an XLA without these dumps?)")
        return Path(sorted(found)[-1])

    values, in_temp = [], False
    for line in one("cpu_after_optimizations-buffer-assignment.txt").open():
        if line.startswith("allocation"):
            in_temp = "preallocated-temp" in line
        elif in_temp:
            m = re.match(
                r"\s*value: <\d+ (\S+)(?: \(phi\))? @\d+> \(size=(\d+),offset=(\d+)\): (\S+)",
                line,
            )
            if m:
                values.append((_key(m.group(1)), int(m.group(2)), int(m.group(3)), m.group(4)))
    ranges, schedule, section = {}, [], None
    for line in one("cpu_after_optimizations-live-range.txt").open():
        s = line.strip()
        if s.startswith("InstructionSequence"):
            section = "seq"
        elif s.startswith("BufferLiveRange"):
            section = "ranges"
        elif section == "seq" and (m := re.match(r"(\d+):(\S+)", s)):
            schedule.append(m.group(2))
        elif section == "ranges" and (m := re.match(r"(\S+?)(\{[^}]*\})?:(\d+)-(\d+)", s)):
            ranges.setdefault(
                _key(m.group(1) + (m.group(2) or "")), (int(m.group(3)), int(m.group(4)))
            )
    op_names = {}
    for line in one("cpu_after_optimizations.txt").open():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*?op_name=\"([^\"]*)\"", line)
        if m:
            op_names[m.group(1)] = m.group(2)
    return values, ranges, schedule, op_names


def analyse(dump: Path, top: int, min_mb: float = 20.0) -> None:
    values, ranges, schedule, op_names = _read_dump(dump)
    # one entry per HLO value (a value may be listed once per aliasing position)
    buffers = {}
    for name, size, offset, shape in values:
        if name in ranges:
            old = buffers.get(name)
            if old is None or size > old[0]:
                buffers[name] = (size, offset, shape)
    n = len(schedule) + 1
    # bytes in use per position: each slice of the block once, however many values share it
    # (a loop's carry, its body's parameter and result alias one slice) at the same time
    spans = collections.defaultdict(list)
    for name, (size, offset, _) in buffers.items():
        spans[(offset, size)].append(ranges[name])
    live = [0] * (n + 1)
    top_of_block = [0] * (n + 1)
    for (offset, size), rs in spans.items():
        merged: list[list[int]] = []
        for a, b in sorted(rs):
            if merged and a <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        for a, b in merged:
            for t in range(a, min(b, n) + 1):
                live[t] += size
                top_of_block[t] = max(top_of_block[t], offset + size)
    t_peak = max(range(n), key=live.__getitem__)
    t_top = max(range(n), key=top_of_block.__getitem__)
    gb = 1e9
    print(
        f"most bytes live at one instruction: {live[t_peak] / gb:.2f} GB "
        f"(schedule position {t_peak} of {n - 1}); the temporaries block's top "
        f"{top_of_block[t_top] / gb:.2f} GB is first reached at {t_top}, with "
        f"{live[t_top] / gb:.2f} GB live there"
    )

    def live_at(t: int) -> list[str]:
        return [nm for nm in buffers if ranges[nm][0] <= t <= ranges[nm][1]]

    for label, t in (("the live peak", t_peak), ("the block's top", t_top)):
        table = collections.defaultdict(float)
        for nm in live_at(t):
            op = op_names.get(nm.split("{")[0], "")
            table[(part_of(op), kind_of(op))] += buffers[nm][0]
        print(f"\nlive at {label} ({t}), GB by part of the model and kind:")
        for (part, kind), size in sorted(table.items(), key=lambda kv: -kv[1]):
            if size >= 1e6:
                print(f"  {size / gb:6.3f}  {part:20s} {kind}")
    here = sorted(live_at(t_peak), key=lambda nm: -buffers[nm][0])
    print(f"\nthe {top} largest buffers live at the peak:")
    for nm in here[:top]:
        size, _, shape = buffers[nm]
        a, b = ranges[nm]
        op = op_names.get(nm.split("{")[0], "(no jax op: a copy or constant XLA made)")
        op = op.removeprefix("jit(train_step)/")
        print(f"  {size / 1e6:7.1f} MB  {a:5d}-{b:5d}  {shape:28s} {op}")
    # where the block's top comes from: the buffers live there by offset, with the free space
    # below each (a big gap under long-lived buffers is what packing loses)
    print(f"\nlayout at the block's top ({t_top}): buffers >= {min_mb:g} MB by offset")
    end = 0
    for nm in sorted(live_at(t_top), key=lambda nm: buffers[nm][1]):
        size, offset, shape = buffers[nm]
        if size >= min_mb * 1e6:
            a, b = ranges[nm]
            op = op_names.get(nm.split("{")[0], "(a copy or constant XLA made)").removeprefix(
                "jit(train_step)/"
            )
            gap = max(0, offset - end) / 1e6
            print(f"  {offset / gb:6.3f} GB +{size / 1e6:6.1f} MB (free below: {gap:6.1f} MB) "
                  f"{a:5d}-{b:5d}  {shape:26s} {op[:70]}")  # fmt: skip
        end = max(end, offset + size)
    # the profile over the schedule, 24 bins: max live GB per bin
    bins = 24
    width = max(1, -(-n // bins))  # ceil: exactly `bins` bins
    prof = [max(live[i : i + width]) / gb for i in range(0, n, width)]
    print("\nlive GB over the schedule (max per 1/24): " + " ".join(f"{x:.2f}" for x in prof))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="paper")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--mu-dtype", default=None, choices=["float32", "bfloat16"],
                    help="default: configs/trainer/MODEL.yaml's, else float32")  # fmt: skip
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override the model config, e.g. fusion.remat_save_dots=true")  # fmt: skip
    ap.add_argument("--top", type=int, default=25, help="largest live buffers to list")
    ap.add_argument("--min-mb", type=float, default=20.0,
                    help="smallest buffer shown in the layout at the block's top")  # fmt: skip
    ap.add_argument("--dump", default=None, help="keep the XLA dump in this folder")
    args = ap.parse_args()
    dump = Path(args.dump or tempfile.mkdtemp(prefix="exumi_xla_memory_"))
    # before jax starts its backend: dump only the train step
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + f" --xla_dump_to={dump} --xla_dump_hlo_module_re=.*train_step.*"
    )
    from train_step import setup, trainer_mu_dtype

    args.mu_dtype = args.mu_dtype or trainer_mu_dtype(args.model)

    step, shapes, _, batch, n_params, _ = setup(
        args.model, args.batch, args.dtype, args.mu_dtype, args.set
    )
    mem = step.lower(shapes, batch).compile().memory_analysis()
    print(
        f"model={args.model} batch={args.batch} {args.dtype}, Adam mu {args.mu_dtype}"
        + (f", overrides {' '.join(args.set)}" if args.set else "")
        + f": {n_params / 1e6:.1f} M parameters; step arguments {mem.argument_size_in_bytes / 1e9:.2f}"
        f" GB (params, EMA, Adam moments, batch; {mem.alias_size_in_bytes / 1e9:.2f} GB updated in"
        f" place), XLA temporaries {mem.temp_size_in_bytes / 1e9:.2f} GB"
    )
    analyse(dump, args.top, args.min_mb)
    if args.dump is None:
        import shutil

        shutil.rmtree(dump, ignore_errors=True)


if __name__ == "__main__":
    main()
