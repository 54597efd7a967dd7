"""Check a dataset for damage.

    python -m experiments.check_dataset path=data/play.zarr [validate=full]

``validate=open`` (default) checks the structure (metadata files parse, required arrays and at
least one episode there, no empty episode, every chunk file present and as long as its header
says, schema shapes and dtypes, ``episode_ends``) and the low-dimensional values (finite,
plausible ranges, timestamps); ``validate=full`` reads every frame (decodes every chunk, NaN /
inf, timestamps, tactile activity). Prints a report listing every problem, one line each naming
the file, array, chunk, episode, key or frame at fault, and exits 1 when there is any.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

from exumi_jax.cli import hydra_entry_point
from exumi_jax.data.check import check_dataset, format_dataset_report


@dataclass
class CheckDatasetConfig:
    path: str = "???"
    validate: str = "open"  # open: structure + low-dim values; full: read everything
    pixel_threshold: float = 10.0
    share_threshold: float = 0.01
    progress: bool = True

    def __post_init__(self) -> None:
        if self.validate not in ("open", "full"):
            raise ValueError(f"validate must be open or full, got {self.validate!r}")


def run(cfg: CheckDatasetConfig):
    report = check_dataset(
        cfg.path, cfg.validate == "full", cfg.pixel_threshold, cfg.share_threshold, cfg.progress
    )
    print(format_dataset_report(report))
    if not report.ok:
        sys.exit(1)
    return report


main = hydra_entry_point("check_dataset", CheckDatasetConfig, run)

if __name__ == "__main__":
    main()
