"""Hydra config tree: every preset parses and validates; misspelt keys are errors."""

from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from exumi_jax.config import ConfigError, to_dataclass
from exumi_jax.data.default_dataset import DataConfig, resolve_dataset
from exumi_jax.data.synthetic import SyntheticConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_groups_exist_with_tiny_presets():
    for group in ("data", "model", "trainer", "ablation"):
        assert (CONFIGS / group).is_dir(), group
    for group in ("data", "model", "trainer"):
        assert (CONFIGS / group / "tiny.yaml").exists(), group


@pytest.mark.parametrize("name", sorted(p.stem for p in (CONFIGS / "data").glob("*.yaml")))
def test_data_presets_validate(name):
    cfg = to_dataclass(OmegaConf.load(CONFIGS / "data" / f"{name}.yaml"), DataConfig)
    assert isinstance(cfg.synthetic, SyntheticConfig)


def test_ablations_switch_inputs_only():
    expected = {
        "full": (True, True, True),
        "no_action": (True, False, True),
        "no_rgb": (True, True, False),
        "no_history": (False, True, True),
        "history_only": (True, False, False),
    }
    for name, flags in expected.items():
        cfg = yaml.safe_load((CONFIGS / "ablation" / f"{name}.yaml").read_text())
        assert set(cfg) == {"name", "use_history", "use_action", "use_rgb"}
        assert (cfg["use_history"], cfg["use_action"], cfg["use_rgb"]) == flags
        assert cfg["name"] == name


def test_misspelt_keys_are_errors():
    with pytest.raises(ConfigError, match="episodez"):
        to_dataclass({"synthetic": {"episodez": 3}}, DataConfig)
    with pytest.raises(ConfigError, match="resolution"):
        to_dataclass({"synthetic": {"resolution": "big"}}, DataConfig)
    with pytest.raises(ConfigError, match="mode must be"):
        to_dataclass({"synthetic": {"mode": "party"}}, DataConfig)


def test_make_synthetic_composes_and_rejects_unknown_override():
    import experiments.make_synthetic as ms  # registers the schema

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("make_synthetic", overrides=["episodes=3", "mode=task"])
        built = to_dataclass(cfg, ms.MakeSyntheticConfig)
        assert built.episodes == 3 and built.out == "data/synthetic_task.zarr"
        with pytest.raises(Exception, match="episodez"):
            compose("make_synthetic", overrides=["episodez=3"])


def test_default_dataset_generated_once_and_cached(tmp_path):
    cfg = DataConfig(
        cache_dir=str(tmp_path),
        synthetic=SyntheticConfig(episodes=1, resolution=16, episode_seconds=1.0),
    )
    first = resolve_dataset(cfg, progress=False)
    stamp = (first / "meta" / "episode_ends" / ".zarray").stat().st_mtime_ns
    second = resolve_dataset(cfg, progress=False)
    assert (
        first == second
        and (second / "meta" / "episode_ends" / ".zarray").stat().st_mtime_ns == stamp
    )
    assert [p.name for p in tmp_path.iterdir()] == [first.name]  # no partial leftovers
    other = resolve_dataset(
        DataConfig(
            cache_dir=str(tmp_path),
            synthetic=SyntheticConfig(episodes=1, resolution=16, episode_seconds=1.0, seed=1),
        ),
        progress=False,
    )
    assert other != first
    with pytest.raises(FileNotFoundError, match="does not exist"):
        resolve_dataset(DataConfig(path=str(tmp_path / "nope.zarr")))
