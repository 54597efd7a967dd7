"""Building blocks shared by the TPP modules (flax.nnx): MLP, transformer block, AdaLN block,
sinusoidal embeddings. Shapes: tokens ``(B, L, D)``; conditioning vectors ``(B, D)`` or
``(B, L, D)``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

__all__ = ["apply_block", "Mlp", "TransformerBlock", "AdaLNBlock", "timestep_embedding", "modulate"]


def apply_block(block: nnx.Module, *args, remat: bool = False):
    """``block(*args)``, optionally rematerialised (activations recomputed in the backward pass
    instead of stored: the paper-size VAE at 224 x 224 otherwise keeps tens of GB alive)."""
    if remat:
        return nnx.remat(lambda b, *a: b(*a))(block, *args)
    return block(*args)


def timestep_embedding(t: jax.Array, dim: int, max_period: float = 10_000.0) -> jax.Array:
    """Sinusoidal embedding ``(..., dim)`` of (possibly fractional) timesteps ``t (...)``."""
    half = dim // 2
    freqs = jnp.exp(-jnp.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[..., None] * freqs
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros(emb.shape[:-1] + (1,))], axis=-1)
    return emb


def modulate(x: jax.Array, shift: jax.Array, scale: jax.Array) -> jax.Array:
    return x * (1.0 + scale) + shift


class Mlp(nnx.Module):
    """Two-layer GELU MLP ``(..., d_in) -> (..., d_out)``."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int, *, rngs: nnx.Rngs, dtype=None):
        self.fc1 = nnx.Linear(d_in, d_hidden, rngs=rngs, dtype=dtype)
        self.fc2 = nnx.Linear(d_hidden, d_out, rngs=rngs, dtype=dtype)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.fc2(jax.nn.gelu(self.fc1(x)))


class TransformerBlock(nnx.Module):
    """Pre-norm self-attention + MLP block on ``(B, L, D)`` tokens."""

    def __init__(
        self, width: int, heads: int, *, rngs: nnx.Rngs, mlp_ratio: float = 4.0, dtype=None
    ):
        self.norm1 = nnx.LayerNorm(width, rngs=rngs, dtype=dtype)
        self.attn = nnx.MultiHeadAttention(
            num_heads=heads, in_features=width, decode=False, rngs=rngs, dtype=dtype
        )
        self.norm2 = nnx.LayerNorm(width, rngs=rngs, dtype=dtype)
        self.mlp = Mlp(width, int(width * mlp_ratio), width, rngs=rngs, dtype=dtype)

    def __call__(self, x: jax.Array) -> jax.Array:
        h = self.norm1(x)
        x = x + self.attn(h, h, h)
        return x + self.mlp(self.norm2(x))


class AdaLNBlock(nnx.Module):
    """Residual MLP block whose LayerNorm is modulated by a condition (MAR's per-token head).

    ``x (..., W)``, ``c (..., W)``; the gate starts at zero so each block starts as identity.
    """

    def __init__(self, width: int, *, rngs: nnx.Rngs, dtype=None):
        self.norm = nnx.LayerNorm(width, use_scale=False, use_bias=False, rngs=rngs, dtype=dtype)
        self.mlp = Mlp(width, width, width, rngs=rngs, dtype=dtype)
        self.ada = nnx.Linear(
            width,
            3 * width,
            rngs=rngs,
            dtype=dtype,
            kernel_init=nnx.initializers.zeros,
            bias_init=nnx.initializers.zeros,
        )

    def __call__(self, x: jax.Array, c: jax.Array) -> jax.Array:
        shift, scale, gate = jnp.split(self.ada(jax.nn.silu(c)), 3, axis=-1)
        return x + gate * self.mlp(modulate(self.norm(x), shift, scale))
