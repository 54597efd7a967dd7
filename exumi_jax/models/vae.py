"""KL-regularised convolutional autoencoder for 3-channel tactile images (LDM's KL-F style).

``encode``: ``(B, H, W, 3)`` in [0, 1] -> ``(mean, logvar)`` each ``(B, H/f, W/f, C)`` with
``f = 2 ** (len(channel_mult) - 1)`` (KL-F16: 224 -> 14 x 14, C = 16). ``decode`` inverts it.
Unlike UVA's frozen VAE, this one is trained inside TPP; weights can also be loaded from a
local file (``load_vae_params``) and frozen by the optimizer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
from flax import nnx

from exumi_jax.models import prng
from exumi_jax.models.prng import conv_kernel_init

__all__ = ["VAEConfig", "VAE", "kl_divergence", "upsample_conv"]


@dataclass
class VAEConfig:
    """Attributes: base_channels; channel_mult per level (levels - 1 downsamplings);
    latent_channels; blocks per level; remat: recompute activations in the backward pass, one
    frame at a time (see ``layers.scan_frames``)."""

    base_channels: int = 32
    channel_mult: list[int] = field(default_factory=lambda: [1, 2, 2])
    latent_channels: int = 4
    blocks: int = 1
    remat: bool = False

    @property
    def downsample(self) -> int:
        return 2 ** (len(self.channel_mult) - 1)


# GroupNorm groups of at least this many channels. With one channel per group (instance norm)
# every feature map has zero spatial mean after the norm, so the decoder's last conv fixes each
# output channel's image mean at its bias (up to zero-padding border effects): a tiny or small
# VAE could not darken a whole pad, and a latent change decoded through it barely moved the
# image mean. LDM's VAE has 32 groups of >= 4 channels
MIN_GROUP_CHANNELS = 4


def _groups(c: int) -> int:
    """GroupNorm group count for ``c`` channels: at most 32 groups of at least
    ``MIN_GROUP_CHANNELS`` channels each (one group when ``c`` is smaller)."""
    for g in (32, 16, 8, 4, 2):
        if c % g == 0 and c >= g * MIN_GROUP_CHANNELS:
            return g
    return 1


class ResBlock(nnx.Module):
    def __init__(self, c_in: int, c_out: int, *, rngs: nnx.Rngs, dtype=None):
        self.n1 = nnx.GroupNorm(c_in, num_groups=_groups(c_in), rngs=rngs)
        self.c1 = nnx.Conv(
            c_in, c_out, (3, 3), kernel_init=conv_kernel_init, rngs=rngs, dtype=dtype
        )
        self.n2 = nnx.GroupNorm(c_out, num_groups=_groups(c_out), rngs=rngs)
        self.c2 = nnx.Conv(
            c_out, c_out, (3, 3), kernel_init=conv_kernel_init, rngs=rngs, dtype=dtype
        )
        self.skip = (
            nnx.Conv(c_in, c_out, (1, 1), kernel_init=conv_kernel_init, rngs=rngs, dtype=dtype)
            if c_in != c_out
            else None
        )

    def __call__(self, x):
        h = self.c1(jax.nn.silu(self.n1(x)))
        h = self.c2(jax.nn.silu(self.n2(h)))
        return h + (self.skip(x) if self.skip is not None else x)


def _levels(chans: list[int], blocks: int, stride: int, *, rngs: nnx.Rngs, dtype=None):
    """ResBlocks per level and the 3x3 conv between levels (``stride`` 2 down, 1 after an
    upsample): ``(nnx.List of levels, nnx.List of convs or None after the last, channels)``."""
    levels, between = [], []
    c = chans[0]
    for i, co in enumerate(chans):
        level = []
        for _ in range(blocks):
            level.append(ResBlock(c, co, rngs=rngs, dtype=dtype))
            c = co
        levels.append(nnx.List(level))
        last = i == len(chans) - 1
        between.append(
            None
            if last
            else nnx.Conv(
                c,
                c,
                (3, 3),
                strides=(stride, stride),
                kernel_init=conv_kernel_init,
                rngs=rngs,
                dtype=dtype,
            )
        )
    return nnx.List(levels), nnx.List(between), c


class Encoder(nnx.Module):
    def __init__(self, cfg: VAEConfig, *, rngs: nnx.Rngs, dtype=None):
        chans = [cfg.base_channels * m for m in cfg.channel_mult]
        self.stem = nnx.Conv(
            3, chans[0], (3, 3), kernel_init=conv_kernel_init, rngs=rngs, dtype=dtype
        )
        self.blocks, self.downs, c = _levels(chans, cfg.blocks, 2, rngs=rngs, dtype=dtype)
        self.mid = ResBlock(c, c, rngs=rngs, dtype=dtype)
        self.norm = nnx.GroupNorm(c, num_groups=_groups(c), rngs=rngs)
        self.out = nnx.Conv(
            c, 2 * cfg.latent_channels, (3, 3), kernel_init=conv_kernel_init, rngs=rngs, dtype=dtype
        )

    def __call__(self, x):
        h = self.stem(x)
        for level, down in zip(self.blocks, self.downs, strict=True):
            for blk in level:
                h = blk(h)
            if down is not None:
                h = down(h)
        h = self.mid(h)
        return self.out(jax.nn.silu(self.norm(h)))


# Which 3 x 3 taps land on each of the two input rows (or columns) an output phase sees after a
# 2x nearest upsampling: even output rows see input rows (i - 1, i) through taps (0, 1 + 2), odd
# rows see (i, i + 1) through taps (0 + 1, 2). (phase, window tap, kernel tap)
_PHASE_TAPS = ((1, 0, 0), (0, 1, 1)), ((1, 1, 0), (0, 0, 1))


def upsample_conv(conv: nnx.Conv, h: jax.Array) -> jax.Array:
    """``conv(nearest_upsample_2x(h))`` for a stride-1 ``SAME`` 3 x 3 ``conv``, computed at the
    input's resolution: ``(B, H, W, C_in)`` -> ``(B, 2H, 2W, C_out)``.

    Each output pixel of a 3 x 3 conv over a nearest-upsampled map sees only a 2 x 2 window of
    the input (its four phases, even / odd row x column, see different windows), whose taps are
    sums of the 3 x 3 kernel's taps. So four 2 x 2 convs (one per phase, each padded on the side
    its window reaches over), interleaved by one reshape, are the same function of the same
    parameters (up to float rounding) at 16 instead of 36 multiply-adds per output pixel and
    channel pair, without the upsampled input in memory (paper decoder: 37 -> 17 GFLOP a frame).
    """
    b, hh, ww, _ = h.shape
    kernel, bias = conv.kernel[...], conv.bias[...] if conv.bias is not None else None
    h, kernel, bias = conv.promote_dtype((h, kernel, bias), dtype=conv.dtype)
    taps = jnp.asarray(_PHASE_TAPS, kernel.dtype)
    k2 = jnp.einsum("aiy,cjx,yxdo->acijdo", taps, taps, kernel)  # (2, 2, 2, 2, C_in, C_out)

    def phase(a: int, c: int) -> jax.Array:
        # phase (a, c) of output pixel (2i + a, 2j + c) sees input rows i - 1 + a .. i + a
        # (and columns likewise): pad one pixel before for phase 0, after for phase 1
        pad = ((1 - a, a), (1 - c, c))
        return jax.lax.conv_general_dilated(
            h, k2[a, c], (1, 1), pad, dimension_numbers=("NHWC", "HWIO", "NHWC")
        )  # (B, H, W, C_out)

    # (B, H, 2, W, 2, C_out) -> (B, 2H, 2W, C_out) is a plain reshape: one interleaved copy
    rows = [jnp.stack([phase(a, 0), phase(a, 1)], axis=3) for a in (0, 1)]
    out = jnp.stack(rows, axis=2).reshape(b, 2 * hh, 2 * ww, -1)
    return out if bias is None else out + bias


class Decoder(nnx.Module):
    def __init__(self, cfg: VAEConfig, *, rngs: nnx.Rngs, dtype=None):
        chans = [cfg.base_channels * m for m in cfg.channel_mult][::-1]
        c = chans[0]
        self.stem = nnx.Conv(
            cfg.latent_channels, c, (3, 3), kernel_init=conv_kernel_init, rngs=rngs, dtype=dtype
        )
        self.mid = ResBlock(c, c, rngs=rngs, dtype=dtype)
        self.blocks, self.ups, c = _levels(chans, cfg.blocks, 1, rngs=rngs, dtype=dtype)
        self.norm = nnx.GroupNorm(c, num_groups=_groups(c), rngs=rngs)
        self.out = nnx.Conv(c, 3, (3, 3), kernel_init=conv_kernel_init, rngs=rngs, dtype=dtype)

    def __call__(self, z):
        h = self.mid(self.stem(z))
        for level, up in zip(self.blocks, self.ups, strict=True):
            for blk in level:
                h = blk(h)
            if up is not None:  # = up(2x nearest upsampling of h), 2.25x fewer FLOPs
                h = upsample_conv(up, h)
        return self.out(jax.nn.silu(self.norm(h)))


def kl_divergence(mean: jax.Array, logvar: jax.Array) -> jax.Array:
    """KL(q || N(0, I)) per sample, summed over latent dims, averaged over the batch."""
    kl = 0.5 * (jnp.square(mean) + jnp.exp(logvar) - 1.0 - logvar)
    return jnp.mean(jnp.sum(kl.reshape(kl.shape[0], -1), axis=-1))


class VAE(nnx.Module):
    """Images in [0, 1] are mapped to [-1, 1] inside; ``decode`` returns [0, 1]-scaled output
    (unclipped, so the reconstruction loss keeps gradients at the range ends)."""

    def __init__(self, cfg: VAEConfig, *, rngs: nnx.Rngs, dtype=None):
        self.cfg = cfg
        self.encoder = Encoder(cfg, rngs=rngs, dtype=dtype)
        self.decoder = Decoder(cfg, rngs=rngs, dtype=dtype)

    def encode(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        moments = self.encoder(x * 2.0 - 1.0)
        mean, logvar = jnp.split(moments, 2, axis=-1)
        return mean, jnp.clip(logvar, -30.0, 20.0)

    def decode(self, z: jax.Array) -> jax.Array:
        return (self.decoder(z) + 1.0) * 0.5

    @staticmethod
    def sample(mean: jax.Array, logvar: jax.Array, key: jax.Array) -> jax.Array:
        return mean + jnp.exp(0.5 * logvar) * prng.normal(key, mean.shape, mean.dtype)
