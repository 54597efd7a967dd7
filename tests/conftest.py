"""Shared fixtures: the real 9DTact calibration and tiny synthetic datasets."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

from exumi_jax.assets import SENSOR_LEFT
from exumi_jax.data.synthetic import SyntheticConfig, generate_dataset

# derived statistics (and generated defaults) go to a cache folder: keep the tests' own, so the
# suite never reads or fills the user's ~/.cache/exumi_jax (subprocesses inherit it)
os.environ["EXUMI_CACHE"] = tempfile.mkdtemp(prefix="exumi_test_cache_")


@pytest.fixture(scope="session")
def sensor_dir() -> Path:
    return SENSOR_LEFT


@pytest.fixture(scope="session")
def tiny_cfg() -> SyntheticConfig:
    return SyntheticConfig(episodes=3, seed=3, resolution=24, episode_seconds=2.0)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, tiny_cfg) -> Path:
    out = tmp_path_factory.mktemp("data") / "tiny.zarr"
    generate_dataset(out, tiny_cfg, progress=False)
    return out
