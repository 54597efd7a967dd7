"""The dataset config shared by the training entry points, and the built-in default dataset.

With ``data.path`` unset, the synthetic default is generated once into a cache directory
keyed by the generator settings and version, and reused afterwards. Generation writes into a
hidden temporary sibling that is renamed into place when complete, so an interrupted run never
leaves a half-written cache entry behind (and the next one removes a killed run's sibling).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from exumi_jax.cache import cache_root
from exumi_jax.sim.synthetic import GENERATOR_VERSION, SyntheticConfig, generate_dataset
from exumi_jax.status import status

__all__ = ["DataConfig", "resolve_dataset", "default_cache_dir"]


def default_cache_dir() -> str:
    return str(cache_root())


@dataclass
class DataConfig:
    """Where the training data comes from.

    Attributes:
      path: an existing dataset (``.zarr`` directory or ``.zarr.zip``); empty = the synthetic
        default described by ``synthetic``, generated once into ``cache_dir``.
      cache_dir: where generated defaults are kept (``$EXUMI_CACHE`` or ``~/.cache/exumi_jax``).
      synthetic: the generator settings of the default.
    """

    path: str = ""
    cache_dir: str = ""
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)


def _cache_key(cfg: SyntheticConfig) -> str:
    blob = json.dumps({"v": GENERATOR_VERSION, **asdict(cfg)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def resolve_dataset(cfg: DataConfig, progress: bool = True) -> Path:
    """The dataset path to train on: ``cfg.path``, or the cached (generated if needed) default."""
    if cfg.path:
        path = Path(cfg.path).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"data.path {path} does not exist")
        return path
    root = Path(cfg.cache_dir or default_cache_dir()).expanduser()
    syn = cfg.synthetic
    path = root / f"synthetic_{syn.mode}_{syn.resolution}px_{syn.episodes}ep_{_cache_key(syn)}.zarr"
    if path.exists():
        return path
    root.mkdir(parents=True, exist_ok=True)
    try:  # written to a hidden sibling and renamed into place (data/replace.py)
        # once per generator setting, minutes at the default size: say so before it starts
        with status(f"generating the default dataset ({syn.episodes} episodes) into {path}"):
            # a process per CPU where there are episodes enough to repay starting them
            workers = min(os.cpu_count() or 1, max(1, syn.episodes // 16))
            generate_dataset(path, syn, progress=progress, workers=workers)
    except FileExistsError:
        if not path.exists():
            raise
        # another process finished the same default first: keep theirs
    return path
