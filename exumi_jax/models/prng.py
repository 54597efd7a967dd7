"""Random draws and the conv kernel initialiser, drawn flat and reshaped.

XLA:CPU (jaxlib 0.10) compiles the default (partitionable) threefry of a rank-3+ shape 7-15x
slower than that of the same number of values in one dimension: 2.8 s against 0.4 s for a
``(16, 4, 8, 8, 3)`` normal inside a jitted function, 2-6 s against 0.3 s for each eager
initialiser of a ``(3, 3, C, C')`` conv kernel (``benchmarks/prng_compile.py``); building the
tiny TPP spent 35 of its 37 s compiling them. Threefry draws a shape from the flat counter of
its elements, so ``draw(key, (n,)).reshape(shape)`` gives exactly the values of
``draw(key, shape)`` (tests/test_prng.py checks it bit for bit, in both threefry modes): the
same numbers, compiled in a fraction of the time, on every backend.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

__all__ = ["normal", "uniform", "conv_kernel_init"]

_LECUN = nnx.initializers.lecun_normal()  # nnx.Conv's default kernel_init


def normal(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
    """``jax.random.normal(key, shape, dtype)``, the same values."""
    shape = tuple(shape)
    return jax.random.normal(key, (math.prod(shape),), dtype).reshape(shape)


def uniform(
    key: jax.Array, shape: Sequence[int], dtype=jnp.float32, minval=0.0, maxval=1.0
) -> jax.Array:
    """``jax.random.uniform(key, shape, dtype, minval, maxval)``, the same values."""
    shape = tuple(shape)
    flat = jax.random.uniform(key, (math.prod(shape),), dtype, minval, maxval)
    return flat.reshape(shape)


def conv_kernel_init(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
    """``lecun_normal`` of a conv kernel ``(*window, C_in, C_out)``, the same values as
    ``nnx.Conv``'s default: its fan-in (window x C_in) is that of the ``(window x C_in, C_out)``
    matrix it is drawn as."""
    shape = tuple(shape)
    return _LECUN(key, (math.prod(shape[:-1]), shape[-1]), dtype).reshape(shape)
