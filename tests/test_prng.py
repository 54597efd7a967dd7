"""exumi_jax.models.prng draws the same values as jax.random (it only compiles faster)."""

import jax
import numpy as np
import pytest
from flax import nnx

from exumi_jax.models import prng

# one rank-4 and one rank-5 shape: jax.random's own draws of them are the slow compiles
SHAPES = [(), (7,), (5, 3), (2, 3, 5), (3, 3, 5, 7), (2, 3, 1, 5, 3)]


@pytest.mark.parametrize("partitionable", [True, False])
def test_flat_draws_equal_jax_random_bit_for_bit(partitionable):
    old = jax.config.jax_threefry_partitionable
    jax.config.update("jax_threefry_partitionable", partitionable)
    try:
        key = jax.random.key(11)
        for shape in SHAPES:
            np.testing.assert_array_equal(prng.normal(key, shape), jax.random.normal(key, shape))
            assert prng.normal(key, shape).shape == shape
        for shape in SHAPES[:5:2]:
            np.testing.assert_array_equal(
                prng.uniform(key, shape, minval=-2.0, maxval=3.0),
                jax.random.uniform(key, shape, minval=-2.0, maxval=3.0),
            )
        for shape in [(3, 3, 5, 7), (1, 1, 4, 6)]:  # conv kernels
            np.testing.assert_array_equal(
                prng.conv_kernel_init(key, shape), nnx.initializers.lecun_normal()(key, shape)
            )
    finally:
        jax.config.update("jax_threefry_partitionable", old)


def test_conv_kernel_init_keeps_nnx_conv_defaults():
    a = nnx.Conv(5, 7, (3, 3), rngs=nnx.Rngs(3))
    b = nnx.Conv(5, 7, (3, 3), kernel_init=prng.conv_kernel_init, rngs=nnx.Rngs(3))
    np.testing.assert_array_equal(a.kernel.value, b.kernel.value)
    np.testing.assert_array_equal(a.bias.value, b.bias.value)
