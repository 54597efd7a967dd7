"""The fixed validation set: the same chunks for every training seed, the configured count,
held-out episodes, the same batches in the same order with no chunk dropped, clear errors."""

from collections import Counter

import numpy as np
import pytest

from exumi_jax.cli import ConfigError, to_dataclass
from exumi_jax.data.chunks import ChunkConfig, ChunkIndex, spread_order
from exumi_jax.data.pipeline import ChunkSource, PipelineConfig
from exumi_jax.data.store import open_dataset
from exumi_jax.pretraining.config import PretrainConfig
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset

STRIDE = 3
CFG = dict(tactile_stride=STRIDE, val_every=4, val_chunks=10)


@pytest.fixture(scope="module")
def play(tmp_path_factory):
    out = tmp_path_factory.mktemp("val") / "play.zarr"
    generate_dataset(
        out, SyntheticConfig(episodes=8, seed=3, resolution=16, episode_seconds=2.0), progress=False
    )
    return out


def _source(path, seed, tmp_path, **kw):
    return ChunkSource(path, PipelineConfig(**{**CFG, **kw}), seed, tmp_path / "cache")


def _key(chunks):
    return [(e, s, tuple(f.tolist())) for e, s, f in chunks]


def _all(loader):
    it = iter(loader)
    out = list(it)
    if hasattr(it, "close"):
        it.close()
    return out


def test_val_set_does_not_depend_on_the_training_seed(play, tmp_path):
    a, b = _source(play, 0, tmp_path), _source(play, 5, tmp_path)
    for split in ("train", "val"):
        np.testing.assert_array_equal(a.splits[split], b.splits[split])
    assert _key(a.val_chunks()) == _key(b.val_chunks())
    # the samples themselves too: frames, images, actions (the normalizer comes from the split
    # seed as well), in the same order
    va, vb = list(a.dataset("val")), list(b.dataset("val"))
    assert len(va) == len(vb) == 10
    for x, y, (e, s, f) in zip(va, vb, a.val_chunks(), strict=True):
        assert all(np.array_equal(x[k], y[k]) for k in x), (e, s)
        assert (int(x["episode"]), int(x["start"])) == (e, s)
        np.testing.assert_array_equal(x["frame_indices"], f)
    # the train samples are still drawn from the training seed
    ta, tb = ([s["frame_indices"] for s in src.dataset("train")][:8] for src in (a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(ta, tb, strict=True))
    # the split seed, not the training seed, chooses the held-out episodes
    others = [_source(play, 0, tmp_path, split_seed=k).splits["val"] for k in (1, 2, 3)]
    assert any(not np.array_equal(v, a.splits["val"]) for v in others)


def test_val_set_has_the_configured_count_evenly_spread(play, tmp_path):
    src = _source(play, 0, tmp_path, augment=True, jitter=0.5)
    chunks = src.val_chunks()
    assert len(chunks) == 10 and src.info("val")["samples_per_epoch"] == 10
    per_episode = Counter(e for e, _, _ in chunks)
    assert sorted(per_episode) == src.splits["val"].tolist() and set(per_episode.values()) == {5}
    index = src.sampler("val").index
    ds = open_dataset(play)
    span = 7 * STRIDE + 1
    for e in per_episode:
        starts = [s for ep, s, _ in chunks if ep == e]
        accepted = index.start[(index.episode == e) & index.active]
        assert len(set(starts)) == 5 and set(starts) <= set(accepted.tolist())
        # evenly spaced among the accepted chunks: the picks' ranks differ by n/k (+-1)
        ranks = np.searchsorted(accepted, sorted(starts))
        assert np.ptp(np.diff(ranks)) <= 1 and ranks[0] <= len(accepted) // 5
    for sample, (e, s, f) in zip(src.dataset("val"), chunks, strict=True):
        assert s + span <= ds.episode_length(e)
        assert f[3] == s + 3 * STRIDE and np.all(np.diff(f[:4]) > 0) and s <= f[0]
        np.testing.assert_array_equal(f[4:], s + STRIDE * np.arange(4, 8))
        assert index.returned_active(e, f)
        # no augmentation on val: the RGB frame is the stored one, as it is
        rgb = ds.take(e, [f[3]], keys=["camera0_rgb"])["camera0_rgb"][0]
        np.testing.assert_allclose(sample["rgb"], rgb / 255.0, atol=1e-6)
    # more than the val episodes hold: every accepted chunk, once
    every = _source(play, 0, tmp_path, val_chunks=10_000).val_chunks()
    assert len(every) == index.num_active and len(set(_key(every))) == len(every)
    # 0: the non-overlapping chunks, one span apart
    flat = _source(play, 0, tmp_path, val_chunks=0).val_chunks()
    assert sorted((e, s) for e, s, _ in flat) == index.fixed_chunks()


def test_batch_neighbours_are_other_episodes_or_far_apart(play, tmp_path):
    """The shuffled-actions baseline swaps each chunk's actions with its batch neighbour's: the
    val order must not put chunks a few frames apart side by side."""
    chunks = _source(play, 0, tmp_path).val_chunks()
    episodes = [e for e, _, _ in chunks]
    assert all(a != b for a, b in zip(episodes, episodes[1:], strict=False))
    one = _source(play, 0, tmp_path, val_every=8, val_chunks=12).val_chunks()  # one episode
    assert len({e for e, _, _ in one}) == 1 and len(one) == 12
    starts = np.array([s for _, s, _ in one])
    gap = np.sort(np.diff(np.sort(starts))).min()  # the closest two picks
    assert np.abs(np.diff(starts)).min() >= 4 * gap  # neighbours: 5 picks apart (12 -> step 5)
    assert sorted(spread_order([(0, i) for i in range(7)])) == [(0, i) for i in range(7)]


def test_shares_fill_up_from_episodes_that_hold_more():
    cfg = ChunkConfig(tactile_stride=1, val_chunks=9)
    lengths = np.array([30, 30, 30])
    active = np.zeros(90, bool)
    active[0:30] = True  # episode 0: every chunk of its 23 is active
    active[30 + 12] = True  # episode 1: only the chunks over frame 12 (starts 5..12: 8)
    active[60 + 29] = True  # episode 2: only the last chunk (start 22)
    index = ChunkIndex(lengths, np.arange(3), active, np.cumsum(lengths), cfg)
    got = index.spaced_chunks(9)
    assert Counter(e for e, _ in got) == {0: 4, 1: 4, 2: 1}  # 1 + 4 + 4: episode 2 has 1
    # by hand: floor((i + 0.5) n / k) of the accepted starts, k = 4
    assert [s for e, s in got if e == 0] == [2, 8, 14, 20]  # n = 23: 2.875, 8.6, 14.4, 20.1
    assert [s for e, s in got if e == 1] == [6, 8, 10, 12]  # n = 8: starts 5 + (1, 3, 5, 7)
    assert [s for e, s in got if e == 2] == [22]
    assert sum(1 for _ in index.spaced_chunks(10**6)) == index.num_active == 23 + 8 + 1


def test_train_and_val_episodes_are_disjoint(play, tmp_path):
    src = _source(play, 2, tmp_path)
    train, val = set(src.splits["train"].tolist()), set(src.splits["val"].tolist())
    assert not train & val and train | val == set(range(8)) and len(val) == 2
    assert {e for e, _, _ in src.val_chunks()} <= val
    drawn = {int(s["episode"]) for s in src.dataset("train")}
    assert drawn <= train and len(drawn) == len(train)


def test_val_loader_same_batches_every_time_last_one_padded(play, tmp_path):
    src = _source(play, 0, tmp_path)
    first = _all(src.loader("val", 4, shard_index=0, shard_count=1))
    again = _all(src.loader("val", 4, shard_index=0, shard_count=1))
    assert len(first) == 3  # 10 chunks: 4 + 4 + 2, the last batch padded to 4
    for x, y in zip(first, again, strict=True):
        assert all(np.array_equal(x[k], y[k]) for k in x)
    assert [b["valid"].tolist() for b in first] == [[True] * 4] * 2 + [[True] * 2 + [False] * 2]
    assert all(b["tactile_future"].shape[0] == 4 for b in first)

    def rows(batches):
        return [
            (int(e), int(s), tuple(f.tolist()))
            for b in batches
            for e, s, f, ok in zip(
                b["episode"], b["start"], b["frame_indices"], b["valid"], strict=True
            )
            if ok
        ]

    assert rows(first) == _key(src.val_chunks())  # every chunk once, in order, none dropped
    # two processes: the same number of whole batches each, together every chunk once
    shards = [_all(src.loader("val", 2, shard_index=k, shard_count=2)) for k in (0, 1)]
    assert len(shards[0]) == len(shards[1]) == 3
    together = rows(shards[0]) + rows(shards[1])
    assert sorted(together) == sorted(_key(src.val_chunks()))


def test_bad_values_name_the_field():
    for key, value in (
        ("split_seed", -1),
        ("val_chunks", -3),
        ("val_chunks", 2.5),
        ("split_seed", True),
    ):
        with pytest.raises(ValueError, match=f"{key} must be an integer >= 0, got"):
            PipelineConfig(**{key: value})
    with pytest.raises(ConfigError, match="val_chunks must be an integer >= 0, got -1"):
        to_dataclass({"pipeline": {"val_chunks": -1}}, PretrainConfig)
    with pytest.raises(ConfigError, match="split_seed"):
        to_dataclass({"pipeline": {"split_seed": "zero"}}, PretrainConfig)
