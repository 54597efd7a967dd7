"""Import a UMI / reference-exUMI dataset, or export ours to UMI's layout.

    python -m experiments.import_zarr src=SRC.zarr[.zip] out=dataset.zarr [tactile_order=auto]
    python -m experiments.import_zarr src=ours.zarr out=umi.zarr.zip format=umi [lossless=true]

``format=exumi`` (default) imports into our store (tactile channels converted to
[grey, brighter, darker], missing timestamps synthesised from ``fps``); ``format=umi`` writes
UMI's layout (JPEG-XL images, tactile as [darker, brighter, grey], demo start/end poses).
Exits 1 with a one-line error naming the file at fault.
"""

from __future__ import annotations

from dataclasses import dataclass

from exumi_jax.cli import hydra_entry_point
from exumi_jax.data.convert import export_umi, import_dataset


@dataclass
class ImportZarrConfig:
    src: str = "???"
    out: str = "???"
    format: str = "exumi"  # exumi: import into our store; umi: export to UMI's layout
    tactile_order: str = "auto"  # auto | exumi | reference (source channel order, import)
    fps: float = 59.94  # for sources without timestamps (UMI)
    compression_level: int = 99  # JPEG-XL level of the UMI export
    lossless: bool = False
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if self.format not in ("exumi", "umi"):
            raise ValueError(f"format must be exumi or umi, got {self.format!r}")
        if self.tactile_order not in ("auto", "exumi", "reference"):
            raise ValueError(
                f"tactile_order must be auto|exumi|reference, got {self.tactile_order!r}"
            )


def run(cfg: ImportZarrConfig) -> dict:
    if cfg.format == "umi":
        res = export_umi(
            cfg.src, cfg.out, cfg.compression_level, cfg.lossless, cfg.overwrite, cfg.progress
        )
        print(
            f"exported {res['episodes']} episodes, {res['frames']} frames to {res['path']} (UMI layout)"
        )
        return res
    res = import_dataset(cfg.src, cfg.out, cfg.tactile_order, cfg.fps, cfg.overwrite, cfg.progress)
    print(f"imported {res['episodes']} episodes, {res['frames']} frames into {cfg.out}")
    for c in res["conversions"]:
        print(f"  {c}")
    if res["missing_keys"]:
        print(f"  the source has no {', '.join(res['missing_keys'])}")
    return res


main = hydra_entry_point("import_zarr", ImportZarrConfig, run)

if __name__ == "__main__":
    main()
