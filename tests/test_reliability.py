"""Nothing lost, nothing silent: overwrite safety, validation on open and on read, check_dataset."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from experiments import import_zarr, make_synthetic
from exumi_jax.data.check import check_dataset
from exumi_jax.data.replace import staged_output
from exumi_jax.data.store import (
    MissingChunkError,
    NonFiniteValueError,
    StoreError,
    create_dataset,
    open_dataset,
)
from exumi_jax.sim import synthetic
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset

REPO = Path(__file__).resolve().parents[1]


def tree_digest(path: Path) -> str:
    """sha256 over every file's relative path and bytes (a byte-identical check of a tree)."""
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        h.update(str(f.relative_to(path) if f != path else f.name).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def small_dataset(path: Path, episodes: int = 3, seed: int = 1) -> Path:
    cfg = SyntheticConfig(episodes=episodes, seed=seed, resolution=16, episode_seconds=1.0)
    generate_dataset(path, cfg, progress=False)
    return path


@pytest.fixture()
def dataset(tmp_path) -> Path:
    return small_dataset(tmp_path / "d.zarr")


# ---------------------------------------------------------------------- overwrite safety
@pytest.mark.parametrize("fmt", ["exumi", "umi"])
def test_import_into_its_own_source_is_refused_and_the_source_is_intact(dataset, fmt):
    before = tree_digest(dataset)
    cfg = import_zarr.ImportZarrConfig(
        src=str(dataset), out=str(dataset), format=fmt, overwrite=True, progress=False
    )
    with pytest.raises(StoreError, match="would overwrite the source"):
        import_zarr.run(cfg)
    inside = import_zarr.ImportZarrConfig(
        src=str(dataset),
        out=str(dataset / "data" / "x.zarr"),
        format=fmt,
        overwrite=True,
        progress=False,
    )
    with pytest.raises(StoreError, match="overlap"):
        import_zarr.run(inside)
    assert tree_digest(dataset) == before
    assert open_dataset(dataset).num_episodes == 3


def test_cli_overwrite_of_the_source_exits_nonzero_with_one_line(dataset):
    before = tree_digest(dataset)
    res = subprocess.run(
        [sys.executable, "-m", "experiments.import_zarr", f"src={dataset}", f"out={dataset}",
         "format=umi", "overwrite=true", "progress=false"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 1, res.stderr
    err = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: ") and "would overwrite the source" in err[0]
    assert "Traceback" not in res.stderr
    assert tree_digest(dataset) == before


def test_overwrite_never_deletes_a_folder_that_is_not_our_dataset(tmp_path):
    folder = tmp_path / "thesis"
    folder.mkdir()
    (folder / "chapter1.tex").write_text("irreplaceable")
    cfg = make_synthetic.MakeSyntheticConfig(
        out=str(folder),
        episodes=1,
        resolution=16,
        episode_seconds=1.0,
        overwrite=True,
        progress=False,
    )
    with pytest.raises(FileExistsError, match="not a dataset written by exumi_jax"):
        make_synthetic.run(cfg)
    assert (folder / "chapter1.tex").read_text() == "irreplaceable"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["thesis"]  # no temporary left over


def test_overwrite_replaces_our_dataset_and_a_failed_write_keeps_the_old_one(dataset, monkeypatch):
    before = tree_digest(dataset)
    calls = {"n": 0}
    real = synthetic.EpisodeRenderer.episode

    def failing(self, i):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("disk full")
        return real(self, i)

    monkeypatch.setattr(synthetic.EpisodeRenderer, "episode", failing)
    cfg = SyntheticConfig(episodes=2, seed=5, resolution=16, episode_seconds=1.0)
    with pytest.raises(RuntimeError, match="disk full"):
        generate_dataset(dataset, cfg, overwrite=True, progress=False)
    assert tree_digest(dataset) == before
    assert sorted(p.name for p in dataset.parent.iterdir()) == ["d.zarr"]
    monkeypatch.setattr(synthetic.EpisodeRenderer, "episode", real)
    generate_dataset(dataset, cfg, overwrite=True, progress=False)
    assert open_dataset(dataset).num_episodes == 2


def test_staged_output_refuses_an_existing_target_without_overwrite(dataset):
    with pytest.raises(FileExistsError, match="overwrite=true"):
        with staged_output(dataset):
            pass


# ---------------------------------------------------------------------- validation on open / read
def test_a_deleted_chunk_file_fails_the_open_naming_array_and_chunk(dataset):
    (dataset / "data" / "tactile_combined" / "7.0.0.0").unlink()
    with pytest.raises(
        MissingChunkError,
        match=r"data/tactile_combined lacks 1 chunk.*'7\.0\.0\.0'.*frame 7, episode 0",
    ):
        open_dataset(dataset)


def test_a_chunk_lost_after_the_open_is_an_error_not_zeros(dataset):
    ds = open_dataset(dataset)
    (dataset / "data" / "camera0_rgb" / "5.0.0.0").unlink()
    with pytest.raises(MissingChunkError, match=r"data/camera0_rgb chunk '5\.0\.0\.0' is missing"):
        ds.take(0, [4, 5, 6], keys=["camera0_rgb"])
    ds.take(0, [4, 6], keys=["camera0_rgb"])  # the others still read


def _put_nan(path: Path, key: str, frame: int) -> None:
    arr = zarr.open_group(str(path), mode="r+")["data"][key]
    value = arr[frame]
    value[0] = np.nan
    arr[frame] = value


def test_nan_is_an_error_naming_key_episode_and_frame(dataset):
    ds = open_dataset(dataset)
    e0, _ = ds.episode_bounds(1)
    _put_nan(dataset, "robot0_eef_pos", e0 + 4)
    ds = open_dataset(dataset)
    with pytest.raises(
        NonFiniteValueError, match=r"data/robot0_eef_pos has NaN or inf at episode 1, frame 4"
    ):
        ds.episode(1)
    with pytest.raises(NonFiniteValueError, match="episode 1, frame 4"):
        ds.take(1, [2, 4], keys=["robot0_eef_pos"])
    with pytest.raises(NonFiniteValueError, match="episode 1, frame 4"):
        ds.lowdim(["robot0_eef_pos"])
    ds.episode(0)  # other episodes read


def test_schema_shape_mismatch_is_refused_on_open(tmp_path):
    store = create_dataset(tmp_path / "d.zarr")
    rng = np.random.default_rng(0)
    n = 4
    store.append_episode({
        "camera0_rgb": rng.integers(0, 255, (n, 5, 7, 3), dtype=np.uint8),
        "tactile_combined": rng.integers(0, 255, (n, 5, 7, 3), dtype=np.uint8),
        "robot0_eef_pos": np.zeros((n, 3), np.float32),
        "robot0_eef_rot_axis_angle": np.zeros((n, 3), np.float32),
        "robot0_gripper_width": np.zeros((n, 1), np.float32),
        "timestamp": np.arange(n, dtype=np.float64),
    })  # fmt: skip
    root = zarr.open_group(str(tmp_path / "d.zarr"), mode="r+")
    del root["data/robot0_gripper_width"]
    root["data"].zeros("robot0_gripper_width", shape=(n, 2), dtype=np.float32)
    with pytest.raises(StoreError, match="robot0_gripper_width is float32\\[2\\] per frame"):
        open_dataset(tmp_path / "d.zarr")


# ---------------------------------------------------------------------- check_dataset
def test_check_dataset_reports_a_good_dataset(dataset):
    report = check_dataset(dataset, full=True, progress=False)
    assert report.ok, report.problems
    assert report.episodes == 3 and report.frames == open_dataset(dataset).num_frames
    assert 0.0 < report.active_share <= 1.0
    assert report.keys["tactile_combined"] == "uint8 (N, 16, 16, 3)"


def test_check_dataset_lists_every_problem(dataset):
    ds = open_dataset(dataset)
    e0, _ = ds.episode_bounds(2)
    _put_nan(dataset, "robot0_gripper_width", e0 + 3)
    (dataset / "data" / "tactile_combined" / "2.0.0.0").unlink()
    quick = check_dataset(dataset, progress=False)
    assert any("lacks 1 chunk" in p for p in quick.problems)
    full = check_dataset(dataset, full=True, progress=False)
    text = "\n".join(full.problems)
    assert "episode 0:" in text and "'2.0.0.0' is missing" in text
    assert "robot0_gripper_width" in text and "episode 2, frame 3" in text


def test_check_dataset_cli_exit_codes(dataset, tmp_path):
    def cli(*args):
        return subprocess.run(
            [sys.executable, "-m", "experiments.check_dataset", *args, "progress=false"],
            cwd=REPO, capture_output=True, text=True, timeout=300,
        )  # fmt: skip

    good = cli(f"path={dataset}", "validate=full")
    assert good.returncode == 0, good.stderr
    assert "ok (full read)" in good.stdout
    (dataset / "data" / "robot0_eef_pos" / "0.0").unlink()
    bad = cli(f"path={dataset}")
    assert bad.returncode == 1
    assert "data/robot0_eef_pos lacks 1 chunk" in bad.stdout
    missing = cli(f"path={tmp_path / 'nope.zarr'}")
    assert missing.returncode == 1 and "no dataset at" in missing.stdout


# ---------------------------------------------------------------------- training data
def test_nan_in_any_split_fails_at_read_and_a_repaired_dataset_trains(dataset, tmp_path):
    from exumi_jax.data.pipeline import ChunkSource, PipelineConfig

    cfg = PipelineConfig(val_every=2, tactile_stride=1)
    cache = tmp_path / "cache"
    splits = ChunkSource(dataset, cfg, seed=0, cache_dir=cache).splits
    for split in ("train", "val"):
        episode = int(splits[split][0])
        e0, _ = open_dataset(dataset).episode_bounds(episode)
        arr = zarr.open_group(str(dataset), mode="r+")["data"]["robot0_eef_pos"]
        good = arr[e0 + 6].copy()
        _put_nan(dataset, "robot0_eef_pos", e0 + 6)
        with pytest.raises(
            NonFiniteValueError,
            match=f"robot0_eef_pos has NaN or inf at episode {episode}, frame 6",
        ):
            source = ChunkSource(dataset, cfg, seed=0, cache_dir=cache)
            next(iter(source.dataset(split)))
        for f in cache.rglob("action_stats*"):  # nothing non-finite was ever cached
            stats = json.loads(f.read_text())
            assert np.isfinite(stats["mean"]).all() and np.isfinite(stats["std"]).all()
        arr[e0 + 6] = good  # repaired: the next run reads and trains
        source = ChunkSource(dataset, cfg, seed=0, cache_dir=cache)
        sample = next(iter(source.dataset(split)))
        assert np.isfinite(sample["actions"]).all()
        assert np.isfinite(source.normalizer.mean).all()


def test_rejection_checks_the_frames_returned(tmp_path):
    """On pick-and-place-like data every returned chunk has contact in a returned frame."""
    from exumi_jax.data.pipeline import ChunkSource, PipelineConfig

    path = tmp_path / "task.zarr"
    cfg = SyntheticConfig(episodes=4, seed=1, mode="task", resolution=16, episode_seconds=4.0)
    generate_dataset(path, cfg, progress=False)
    ds = open_dataset(path)
    source = ChunkSource(path, PipelineConfig(), seed=0, cache_dir=tmp_path / "cache")
    samples = list(source.dataset("train")[:200])
    for s in samples:
        e = int(s["episode"])
        force = ds.take(e, s["frame_indices"], keys=["sim_normal_force"])["sim_normal_force"]
        assert (np.asarray(force).reshape(8, -1) > 0).any(), (e, s["frame_indices"])
    # the reported acceptance rate is the rate of this rule: the share of first draws accepted
    first_accepted = np.mean([int(s["draws"]) == 1 for s in samples])
    assert abs(first_accepted - source.info("train")["acceptance_rate"]) < 0.1


def test_rejection_needs_an_active_frame_among_those_returned():
    """Only frame 10 is active; chunks whose random history *could* include it but did not are
    redrawn, and the acceptance rate is the exact rate of first draws that succeed."""
    from exumi_jax.data.chunks import ChunkConfig, ChunkIndex

    active = np.zeros(60, bool)
    active[10] = True
    index = ChunkIndex(np.array([60]), np.array([0]), active, np.array([60]), ChunkConfig())
    first_ok = 0
    for seed in range(400):
        rng = np.random.default_rng(seed)
        _, start, frames, draws = index.draw(rng)
        assert 10 in frames, (start, frames)
        first_ok += draws == 1
    # by hand: starts 0..38 (span 22); frame 10 is fixed (current or future) for starts with
    # 10 - start in {9, 12, 15, 18, 21}; it is in the 9-frame earlier pool for starts 2..10,
    # drawn (3 of 9) with probability 1 - C(8,3)/C(9,3) = 1/3
    fixed = sum((10 - s) in (9, 12, 15, 18, 21) for s in range(39))
    in_pool = sum(0 <= 10 - s < 9 for s in range(39))
    expected = (fixed + in_pool / 3) / 39
    assert index.acceptance_rate == pytest.approx(expected)
    assert abs(first_ok / 400 - expected) < 0.05
