"""Shared fixtures: the real 9DTact calibration and tiny synthetic datasets."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

# One persistent XLA compilation cache for the session (and the subprocesses it starts): the
# training tests build the same tiny train step in several runs, each of which would otherwise
# compile it again (tens of seconds on 2 cores). Set before jax is imported.
_XLA_CACHE = tempfile.mkdtemp(prefix="exumi_test_xla_")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _XLA_CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from exumi_jax.assets import SENSOR_LEFT  # noqa: E402
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset  # noqa: E402

# derived statistics (and generated defaults) go to a cache folder: keep the tests' own, so the
# suite never reads or fills the user's ~/.cache/exumi_jax (subprocesses inherit it)
os.environ["EXUMI_CACHE"] = _STATS_CACHE = tempfile.mkdtemp(prefix="exumi_test_cache_")
for _tmp in (_XLA_CACHE, _STATS_CACHE):
    atexit.register(shutil.rmtree, _tmp, ignore_errors=True)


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
