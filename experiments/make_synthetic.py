"""Generate a synthetic exUMI dataset.

    python -m experiments.make_synthetic out=DIR episodes=N seed=S mode=play|task resolution=R

Writes a UMI-style zarr replay buffer at ``out`` and prints a summary. Every key of
:class:`exumi_jax.data.synthetic.SyntheticConfig` can be set the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import hydra
from omegaconf import DictConfig

from exumi_jax.config import register_schema, run_or_exit
from exumi_jax.data.synthetic import SyntheticConfig, generate_dataset


@dataclass
class MakeSyntheticConfig(SyntheticConfig):
    """:class:`SyntheticConfig` plus where to write: ``out`` (a new ``.zarr`` directory)."""

    out: str = "data/synthetic_play.zarr"
    overwrite: bool = False
    progress: bool = True


register_schema("make_synthetic_schema", MakeSyntheticConfig)


def run(cfg: MakeSyntheticConfig) -> dict:
    gen = SyntheticConfig(**{k: getattr(cfg, k) for k in SyntheticConfig.__dataclass_fields__})
    summary = generate_dataset(cfg.out, gen, overwrite=cfg.overwrite, progress=cfg.progress)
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


@hydra.main(config_path="../configs", config_name="make_synthetic", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_or_exit(run, cfg, MakeSyntheticConfig, (FileExistsError, FileNotFoundError), code=2)


if __name__ == "__main__":
    main()
