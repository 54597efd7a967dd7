"""The batch contract (exumi_jax.batch) is what the pipeline makes and what TPP reads."""

import numpy as np

from exumi_jax import batch
from exumi_jax.data.pipeline import chunk_dataset
from exumi_jax.models.tpp import TPP


def test_pipeline_samples_follow_the_contract(tiny_dataset):
    ds = chunk_dataset(tiny_dataset, seed=0, resolution=16, rgb_resolution=8, samples_per_epoch=3)
    sample = ds[1]
    assert set(TPP.batch_keys) <= set(sample)
    assert TPP.batch_keys == batch.TPP_KEYS
    assert sample[batch.TACTILE_HISTORY].shape == (batch.HISTORY_FRAMES, 16, 16, 3)
    assert sample[batch.TACTILE_FUTURE].shape == (batch.FUTURE_FRAMES, 16, 16, 3)
    assert sample[batch.ACTIONS].shape[1:] == (batch.ACTION_DIM,)
    assert sample[batch.RGB].shape == (8, 8, 3)
    idx = sample[batch.FRAME_INDICES]
    assert idx.shape == (batch.CHUNK_FRAMES,) and idx.dtype == np.int32
    # the current frame is the last history frame, and the future follows it
    assert np.all(np.diff(idx) > 0)
    assert idx[batch.CURRENT] == idx[: batch.HISTORY_FRAMES].max() < idx[batch.HISTORY_FRAMES]
    for key in (batch.TACTILE_HISTORY, batch.TACTILE_FUTURE, batch.RGB):
        assert (
            sample[key].dtype == np.float32 and 0.0 <= sample[key].min() <= sample[key].max() <= 1.0
        )
