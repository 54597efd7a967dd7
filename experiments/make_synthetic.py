"""Generate a synthetic exUMI dataset.

    python -m experiments.make_synthetic out=DIR episodes=N seed=S mode=play|task resolution=R

Writes a UMI-style zarr replay buffer at ``out`` and prints a summary. Every key of
:class:`exumi_jax.sim.synthetic.SyntheticConfig` can be set the same way.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from exumi_jax.cli import hydra_entry_point
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset


@dataclass
class MakeSyntheticConfig(SyntheticConfig):
    """:class:`SyntheticConfig` plus where to write: ``out`` (a new ``.zarr`` directory)."""

    out: str = "data/synthetic_play.zarr"
    overwrite: bool = False
    progress: bool = True
    # processes simulating episodes (the same bytes for any number); 0 = one per CPU
    workers: int = 0


def run(cfg: MakeSyntheticConfig) -> dict:
    gen = SyntheticConfig(**{k: getattr(cfg, k) for k in SyntheticConfig.__dataclass_fields__})
    workers = cfg.workers or os.cpu_count() or 1
    summary = generate_dataset(
        cfg.out, gen, overwrite=cfg.overwrite, progress=cfg.progress, workers=workers
    )
    print(f"wrote {summary['path']}")
    print(f"  mode          {summary['mode']}")
    print(f"  episodes      {summary['episodes']}")
    print(
        f"  frames        {summary['frames']}  ({summary['frames'] / gen.fps:.1f} s at {gen.fps:g} Hz)"
    )
    print(
        f"  resolution    {summary['resolution']} x {summary['resolution']} tactile, {gen.rgb_side} x {gen.rgb_side} rgb"
    )
    print(f"  active frames {summary['active_share']:.1%}")
    print(f"  slip frames   {summary['slip_share']:.1%}")
    print("  objects       " + ", ".join(f"{k} {v}" for k, v in summary["objects"].items()))
    return summary


main = hydra_entry_point("make_synthetic", MakeSyntheticConfig, run, code=2)

if __name__ == "__main__":
    main()
