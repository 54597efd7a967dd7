"""grain pipeline: chunk geometry, rejection sampling, determinism, resume, sharding."""

import numpy as np
import pytest
import zarr
from helpers import read_only, tree_digest
from scipy.spatial.transform import Rotation

from exumi_jax.data.chunks import ChunkConfig, ChunkIndex, NoActiveChunksError, split_episodes
from exumi_jax.data.pipeline import (
    ChunkSource,
    PipelineConfig,
    chunk_dataset,
    make_loader,
    pipeline_info,
)
from exumi_jax.data.stats import StatsCache, frame_activity
from exumi_jax.data.store import create_dataset, open_dataset
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset

STRIDE = 3


@pytest.fixture(scope="module")
def play(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipe") / "play.zarr"
    generate_dataset(
        out, SyntheticConfig(episodes=5, seed=2, resolution=20, episode_seconds=2.5), progress=False
    )
    return out


@pytest.fixture(scope="module")
def sparse(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipe") / "task.zarr"
    generate_dataset(
        out,
        SyntheticConfig(episodes=4, seed=1, mode="task", resolution=16, episode_seconds=4.0),
        progress=False,
    )
    return out


def _active_frames(path, **kw):
    ds = open_dataset(path)
    shares = frame_activity(ds, kw.get("pixel_threshold", 10.0))
    return ds, (shares > kw.get("share_threshold", 0.01)).any(axis=1)


def _batches(loader, n):
    it = iter(loader)
    out = [next(it) for _ in range(n)]
    if hasattr(it, "close"):
        it.close()
    return out


def _same(a, b):
    return all(np.array_equal(a[k], b[k]) for k in a)


def test_sample_shapes_ranges_and_chunk_geometry(play):
    ds = open_dataset(play)
    samples = list(
        chunk_dataset(play, split="train", seed=0, tactile_stride=STRIDE, samples_per_epoch=25)
    )
    assert len(samples) == 25
    span = 7 * STRIDE + 1
    drawn = set()
    for s in samples:
        assert s["tactile_history"].shape == s["tactile_future"].shape == (4, 20, 20, 3)
        assert s["tactile_history"].dtype == np.float32
        assert 0.0 <= s["tactile_history"].min() and s["tactile_history"].max() <= 1.0
        assert s["actions"].shape == (span, 10) and s["rgb"].shape == (20, 20, 3)
        f, start, ep = s["frame_indices"], int(s["start"]), int(s["episode"])
        # inside one episode, never across its end
        assert 0 <= start and start + span <= ds.episode_length(ep)
        # history: sorted, in the first half, ending at the current frame
        hist, fut = f[:4], f[4:]
        assert np.all(np.diff(hist) > 0)
        assert hist[-1] == start + 3 * STRIDE  # the current frame
        assert start <= hist[0] and hist[2] < hist[-1]  # 3 drawn from [start, current)
        np.testing.assert_array_equal(fut, start + STRIDE * np.arange(4, 8))
        drawn.add(tuple(hist[:3] - start))
        # tactile frames are the stored frames, unaugmented
        stored = ds.take(ep, f, keys=["tactile_combined"])["tactile_combined"]
        np.testing.assert_allclose(s["tactile_history"], stored[:4] / 255.0, atol=1e-6)
        np.testing.assert_allclose(s["tactile_future"], stored[4:] / 255.0, atol=1e-6)
    assert len(drawn) > 10  # the 3 earlier history frames are drawn at random, not fixed
    with pytest.raises(TypeError, match="value_range"):  # removed: the models scale [0, 1]
        chunk_dataset(play, seed=0, value_range="symmetric")


def test_resize_to_model_resolution(play):
    s = chunk_dataset(play, seed=0, resolution=13, rgb_resolution=11, samples_per_epoch=2)[0]
    assert s["tactile_history"].shape == (4, 13, 13, 3) and s["rgb"].shape == (11, 11, 3)


def test_actions_are_relative_to_the_current_frame(play):
    ds = open_dataset(play)
    turned = 0
    for s in chunk_dataset(play, seed=0, normalize_actions=False, samples_per_epoch=32):
        act, cur = s["actions"], int(s["frame_indices"][3] - s["start"])
        e0 = ds.episode_bounds(int(s["episode"]))[0]
        rows = slice(e0 + int(s["start"]), e0 + int(s["start"]) + len(act))  # action_stride 1
        pos = ds.array("robot0_eef_pos")[rows].astype(np.float64)
        rot = Rotation.from_rotvec(ds.array("robot0_eef_rot_axis_angle")[rows].astype(np.float64))
        # by hand, every step in the current TCP frame: R_cur^T (p - p_cur) and R_cur^T R
        rel = rot[cur].inv() * rot
        np.testing.assert_allclose(act[:, :3], rot[cur].inv().apply(pos - pos[cur]), atol=2e-6)
        rot6d = rel.as_matrix()[:, :2, :].reshape(-1, 6)  # the first two rows (UMI)
        np.testing.assert_allclose(act[:, 3:9], rot6d, atol=2e-6)
        np.testing.assert_allclose(act[cur, :9], [0, 0, 0, 1, 0, 0, 0, 1, 0], atol=1e-6)
        width = ds.array("robot0_gripper_width")[rows]
        np.testing.assert_allclose(act[:, 9], width[:, 0])  # absolute width
        turned += np.abs(pos - pos[cur]).max() > 0.01 and np.rad2deg(rel.magnitude()).max() > 10
    assert turned  # a chunk that both moves and turns, so argument order matters


def test_action_stats_saved_and_applied(play):
    info = pipeline_info(play, seed=0)
    cached = list(StatsCache(open_dataset(play)).dir.glob("action_stats_seed0_*.json"))
    assert len(cached) == 1  # saved in the cache folder, never in the dataset
    assert "action_stats" not in open_dataset(play).attrs
    raw = np.stack(
        [
            s["actions"]
            for s in chunk_dataset(play, seed=0, normalize_actions=False, samples_per_epoch=40)
        ]
    )
    norm = np.stack([s["actions"] for s in chunk_dataset(play, seed=0, samples_per_epoch=40)])
    mean, std = np.asarray(info["action_stats"]["mean"]), np.asarray(info["action_stats"]["std"])
    np.testing.assert_allclose(norm, (raw - mean) / std, rtol=1e-5, atol=1e-5)
    assert np.all(mean[3:9] == 0) and np.all(std[3:9] == 1)
    # by hand: every chunk of every train episode (394 < 512 samples, so all of them), position
    # and width statistics; rot6d stays (0, 1)
    ds = open_dataset(play)
    split = split_episodes(ds.num_episodes, 0)
    by_ep = {e: _hand_actions(ds, e) for e in range(ds.num_episodes)}

    def stats(eps):
        a = np.concatenate([by_ep[e] for e in eps])
        return a.mean(0), a.std(0)

    train_mean, train_std = stats(split["train"])
    assert sum(len(by_ep[e]) for e in split["train"]) == 394 * 22
    np.testing.assert_allclose(mean[[0, 1, 2, 9]], train_mean, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(std[[0, 1, 2, 9]], train_std, rtol=1e-4, atol=1e-7)
    for eps in (range(ds.num_episodes), split["val"]):  # which differ: not all episodes', not val's
        m, sd = stats(eps)
        assert not (np.allclose(m, train_mean, rtol=0.05) and np.allclose(sd, train_std, rtol=0.05))


def _hand_actions(ds, e, stride=STRIDE):
    """Every chunk's actions ``(chunks * span, 4)`` of episode ``e``: position relative to the
    current frame (scipy, not the pipeline's geometry) and the absolute width."""
    b0, b1 = ds.episode_bounds(e)
    pos = ds.array("robot0_eef_pos")[b0:b1].astype(np.float64)
    rot = Rotation.from_rotvec(ds.array("robot0_eef_rot_axis_angle")[b0:b1].astype(np.float64))
    width = ds.array("robot0_gripper_width")[b0:b1, 0]
    span, out = 7 * stride + 1, []
    for st in range(b1 - b0 - span + 1):
        cur = st + 3 * stride
        rel = rot[cur].inv().apply(pos[st : st + span] - pos[cur])
        out.append(np.concatenate([rel, width[st : st + span, None]], 1))
    return np.concatenate(out)


def test_rejection_returns_only_active_chunks_on_sparse_data(sparse):
    _, active = _active_frames(sparse)
    ds = open_dataset(sparse)
    info = pipeline_info(sparse, seed=0)
    assert info["acceptance_rate"] < 0.6  # most task-mode chunks have no contact
    samples = list(chunk_dataset(sparse, seed=0, samples_per_epoch=40))
    assert any(int(s["draws"]) > 1 for s in samples)
    for s in samples:
        e0 = ds.episode_bounds(int(s["episode"]))[0]
        steps = e0 + int(s["start"]) + STRIDE * np.arange(8)
        assert active[steps].any()
    # without rejection, inactive chunks do come back
    plain = list(chunk_dataset(sparse, seed=0, reject_inactive=False, samples_per_epoch=40))
    assert all(int(s["draws"]) == 1 for s in plain)
    inactive = 0
    for s in plain:
        e0 = ds.episode_bounds(int(s["episode"]))[0]
        inactive += not active[e0 + int(s["start"]) + STRIDE * np.arange(8)].any()
    assert inactive > 0


def test_a_retry_draws_a_different_chunk():
    cfg = ChunkConfig(tactile_stride=1)
    active = np.zeros(40, bool)
    active[[30]] = True  # one active frame: only chunks covering frame 30 are active
    index = ChunkIndex(np.array([40]), np.array([0]), active, np.array([40]), cfg)
    for seed in range(20):
        first = int(np.random.default_rng(seed).integers(len(index)))
        ep, start, frames, draws = index.draw(np.random.default_rng(seed))
        assert index.active[np.nonzero(index.start == start)[0][0]]
        assert 30 in frames  # the one active frame is among the frames returned
        if not index.active[first]:
            assert draws > 1 and start != int(index.start[first])


def test_no_active_frame_fails_fast(tmp_path):
    store = create_dataset(tmp_path / "blank.zarr")
    n = 40
    for e in range(2):
        store.append_episode(
            {
                "camera0_rgb": np.zeros((n, 8, 8, 3), np.uint8),
                "tactile_combined": np.full((n, 8, 8, 3), [120, 0, 0], np.uint8),
                "robot0_eef_pos": np.zeros((n, 3), np.float32),
                "robot0_eef_rot_axis_angle": np.zeros((n, 3), np.float32),
                "robot0_gripper_width": np.full((n, 1), 0.05, np.float32),
                "timestamp": 10.0 * e + np.arange(n) / 30.0,
            }
        )
    with pytest.raises(
        NoActiveChunksError, match="none of .* candidate chunks has an active tactile frame"
    ):
        chunk_dataset(tmp_path / "blank.zarr")
    index = ChunkIndex(
        np.array([40]),
        np.array([0]),
        np.zeros(40, bool),
        np.array([40]),
        ChunkConfig(tactile_stride=1, max_draws=7),
    )
    with pytest.raises(NoActiveChunksError, match="in 7 draws"):
        index.draw(np.random.default_rng(0))


def test_short_episodes_skipped_and_counted(play, caplog):
    ds = open_dataset(play)
    # a stride so long that only episodes with enough frames remain
    stride = (min(ds.episode_lengths) - 1) // 7 + 1
    with caplog.at_level("WARNING"):
        info = pipeline_info(play, seed=0, tactile_stride=stride, reject_inactive=False)
    assert info["skipped_episodes"], "the shortest episode should not fit"
    assert "shorter than one chunk" in caplog.text


def test_split_by_episode_is_deterministic_and_disjoint(play):
    a, b = split_episodes(32, seed=3), split_episodes(32, seed=3)
    assert np.array_equal(a["val"], b["val"]) and len(a["val"]) == 4 and len(a["train"]) == 28
    assert len(split_episodes(32, seed=3, val_every=16)["val"]) == 2
    assert not set(a["val"]) & set(a["train"])
    assert not np.array_equal(split_episodes(32, seed=4)["val"], a["val"])
    val = list(chunk_dataset(play, split="val", seed=0))
    train_eps = set(split_episodes(5, 0)["train"].tolist())
    assert val and all(int(s["episode"]) not in train_eps for s in val)
    again = list(chunk_dataset(play, split="val", seed=0))
    assert all(_same(x, y) for x, y in zip(val, again, strict=True))


def test_same_seed_same_batches_other_seed_differs(play):
    a = _batches(make_loader(play, 3, seed=5, shard_index=0, shard_count=1), 4)
    b = _batches(make_loader(play, 3, seed=5, shard_index=0, shard_count=1), 4)
    c = _batches(make_loader(play, 3, seed=6, shard_index=0, shard_count=1), 4)
    assert all(_same(x, y) for x, y in zip(a, b, strict=True))
    assert not all(_same(x, y) for x, y in zip(a, c, strict=True))


def test_iterator_state_restores_exactly_mid_epoch(play):
    loader = make_loader(play, 2, seed=1, shard_index=0, shard_count=1, samples_per_epoch=7)
    it = iter(loader)
    for _ in range(5):  # past an epoch boundary (7 samples / 2 per batch)
        next(it)
    state = it.get_state()
    expected = [next(it) for _ in range(4)]
    fresh = iter(make_loader(play, 2, seed=1, shard_index=0, shard_count=1, samples_per_epoch=7))
    fresh.set_state(state)
    assert all(_same(x, next(fresh)) for x in expected)


@pytest.mark.parametrize("workers", [0, 1])
def test_iterator_state_in_an_orbax_checkpoint(play, tmp_path, workers):
    """Restored into an iterator that has already yielded a batch, as the training loop does
    (it takes the first batch for the step's shapes before it restores)."""
    import grain
    import orbax.checkpoint as ocp

    def loader():
        return make_loader(play, 2, seed=2, num_workers=workers, shard_index=0, shard_count=1)

    it = iter(loader())
    for _ in range(3):
        next(it)
    with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
        mngr.save(3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
        mngr.wait_until_finished()
    expected = [next(it) for _ in range(3)]
    restored = iter(loader())
    next(restored)
    with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
        mngr.restore(3, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(restored)))
    assert all(_same(x, next(restored)) for x in expected)
    for i in (it, restored):
        if hasattr(i, "close"):
            i.close()


def test_worker_count_does_not_change_batches(play):
    ref = _batches(make_loader(play, 2, seed=3, num_workers=0, shard_index=0, shard_count=1), 3)
    for workers in (1, 2):
        got = _batches(
            make_loader(play, 2, seed=3, num_workers=workers, shard_index=0, shard_count=1), 3
        )
        assert all(_same(x, y) for x, y in zip(ref, got, strict=True)), workers


def test_two_processes_read_disjoint_shards(play):
    full = _batches(make_loader(play, 4, seed=4, shard_index=0, shard_count=1), 3)
    s0 = _batches(make_loader(play, 2, seed=4, shard_index=0, shard_count=2), 3)
    s1 = _batches(make_loader(play, 2, seed=4, shard_index=1, shard_count=2), 3)
    # at step j process k holds rows 2k, 2k + 1 of the j-th global batch of 4: the two
    # processes' rows, process 0's first, are exactly the batch one process would read
    for j in range(3):
        for k in full[j]:
            np.testing.assert_array_equal(np.concatenate([s0[j][k], s1[j][k]]), full[j][k])

    def keys(batches):
        return {(int(e), tuple(f)) for b in batches
                for e, f in zip(b["episode"], b["frame_indices"], strict=True)}  # fmt: skip

    keys0, keys1 = keys(s0), keys(s1)
    assert not keys0 & keys1 and len(keys0) == len(keys1) == 6


def test_activity_cached_outside_the_dataset_and_invalidated(play, caplog):
    ds = open_dataset(play)
    cache = StatsCache(ds)
    arr = frame_activity(ds, 10.0)
    assert arr.shape == (ds.num_frames, 2)
    files = sorted(p.name for p in cache.dir.glob("activity_*.npy"))
    assert files == [f"activity_pt10_scale{ds.attrs['tactile']['scale']:g}.npy"]
    # by hand: a pixel is active when max(brighter, darker) > scale * threshold, per pad half
    tac = ds.array("tactile_combined")[:]
    diff = np.maximum(tac[..., 1], tac[..., 2])
    scale = ds.attrs["tactile"]["scale"]

    def by_hand(t):  # left and right pad: halves of the 20 px wide combined image
        act = diff > scale * t
        return np.stack([act[:, :, :10].mean(axis=(1, 2)), act[:, :, 10:].mean(axis=(1, 2))], 1)

    np.testing.assert_allclose(arr, by_hand(10.0), atol=1e-6)
    other = frame_activity(open_dataset(play), 4.0)
    np.testing.assert_allclose(other, by_hand(4.0), atol=1e-6)  # recomputed, not the old cache
    assert other.sum() > arr.sum()  # a lower threshold marks strictly more pixels here
    # a second read comes from the cache (and says so)
    with caplog.at_level("INFO", logger="exumi_jax.data.stats"):
        again = frame_activity(open_dataset(play), 4.0)
    np.testing.assert_array_equal(again, other)
    assert "reused from the cache" in caplog.text
    # the dataset itself is untouched
    assert "tactile_active_share" not in zarr.open_group(str(play), mode="r")["meta"]


def test_cache_follows_the_data(tmp_path):
    """A dataset that changes gets new statistics: the cache is keyed by its content stamps."""
    path = tmp_path / "d.zarr"
    generate_dataset(
        path,
        SyntheticConfig(episodes=2, seed=4, resolution=16, episode_seconds=1.5),
        progress=False,
    )
    before = StatsCache(open_dataset(path)).dir
    first = frame_activity(open_dataset(path), 10.0)
    arr = zarr.open_group(str(path), mode="r+")["data"]["tactile_combined"]
    frame = arr[3]
    frame[..., 1] = 255  # a strong bulge everywhere: frame 3 becomes fully active
    arr[3] = frame
    ds = open_dataset(path)
    assert StatsCache(ds).dir != before
    second = frame_activity(ds, 10.0)
    assert second[3].tolist() == [1.0, 1.0] and first[3].tolist() != [1.0, 1.0]


def test_training_reads_a_read_only_dataset_and_leaves_it_byte_identical(tmp_path):
    path = tmp_path / "ro.zarr"
    generate_dataset(
        path,
        SyntheticConfig(episodes=3, seed=6, resolution=16, episode_seconds=1.5),
        progress=False,
    )
    before = tree_digest(path)
    cache = tmp_path / "cache"
    with read_only(path):
        a = _batches(ChunkSource(path, PipelineConfig(), 0, cache).loader("train", 2), 2)
        b = _batches(ChunkSource(path, PipelineConfig(), 0, cache).loader("train", 2), 2)
        assert all(_same(x, y) for x, y in zip(a, b, strict=True))
    assert tree_digest(path) == before
    assert (cache / "stats").is_dir()


def test_chunk_source_builds_each_index_once(play, monkeypatch):
    from exumi_jax.data import pipeline

    calls = {"open": 0, "index": 0}
    real_open, real_index = pipeline.open_dataset, pipeline.ChunkIndex

    def counting_open(*a, **k):
        calls["open"] += 1
        return real_open(*a, **k)

    class CountingIndex(real_index):
        def __init__(self, *a, **k):
            calls["index"] += 1
            super().__init__(*a, **k)

    monkeypatch.setattr(pipeline, "open_dataset", counting_open)
    monkeypatch.setattr(pipeline, "ChunkIndex", CountingIndex)
    source = ChunkSource(play, PipelineConfig(), seed=0)
    for split in ("train", "val"):
        source.info(split)
        source.loader(split, 1)
    assert calls == {"open": 1, "index": 2}
