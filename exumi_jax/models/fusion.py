"""Masked fusion transformer: history tactile tokens + action tokens + RGB token -> conditioning
for every future tactile token.

Inputs (D = width):
- history latent tokens ``(B, T_h * N, d)`` (T_h = 4 frames of N patches of d values) with the
  frame offset of each drawn history frame (``(B, T_h)`` camera frames relative to the current
  frame): the temporal embedding is looked up from the *actual* offsets, not a slot index;
- action features ``(B, A, 10)``;
- an RGB embedding ``(B, D)``;
- future frame offsets ``(B, T_f)``.

Training masks a random subset of history and action tokens (the ratio is drawn per batch,
as in MAE / MAR); a masked token becomes a learned mask embedding. An input switched off by an
ablation flag becomes a learned *null* embedding (never zeros: a black tactile frame is a
real-looking input). The encoder runs over ``[rgb, history, actions]``; the decoder runs over
the encoder output plus one query per future token and returns ``(B, T_f * N, D)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from einops import rearrange
from flax import nnx

from exumi_jax.batch import ACTION_DIM, FUTURE_FRAMES, HISTORY_FRAMES
from exumi_jax.models import prng
from exumi_jax.models.layers import BlockStack, Mlp, TransformerBlock

__all__ = ["FusionConfig", "FusionTransformer"]


@dataclass
class FusionConfig:
    """Attributes: width, depth (encoder), decoder_depth, heads, patch_size (latent pixels per
    token side), max_mask_ratio (upper end of the per-batch ratio), max_offset (camera frames
    covered by the temporal embedding table, each side of the current frame)."""

    width: int = 128
    depth: int = 4
    decoder_depth: int = 2
    heads: int = 4
    patch_size: int = 1
    max_mask_ratio: float = 0.5
    max_offset: int = 64
    remat: bool = False
    # with remat: keep the projections' and MLPs' outputs, recompute norms and attention only
    # (layers.BlockStack): fewer FLOPs for more memory
    remat_save_dots: bool = False
    # each future query starts from the encoder's output at the same patch of the current frame
    # plus the mean of the action outputs and, per future frame, a projection of all of them in
    # order (each narrowed to action_skip_dim values): without it the queries reach the actions
    # only through attention diluted over every history token, and barely react to shuffled
    # actions. The mean keeps a short path; the ordered part keeps the actions' order
    query_skip: bool = True
    action_skip_dim: int = 16


def _init(shape, rngs: nnx.Rngs) -> nnx.Param:
    return nnx.Param(0.02 * prng.normal(rngs.params(), shape))


class FusionTransformer(nnx.Module):
    def __init__(
        self,
        token_dim: int,
        tokens_per_frame: int,
        num_actions: int,
        cfg: FusionConfig,
        future_frames: int = FUTURE_FRAMES,
        *,
        rngs: nnx.Rngs,
        dtype=None,
    ):
        d = cfg.width
        self.cfg = cfg
        self.n = tokens_per_frame
        self.tok_in = nnx.Linear(token_dim, d, rngs=rngs, dtype=dtype)
        self.act_in = Mlp(ACTION_DIM, d, d, rngs=rngs, dtype=dtype)
        self.spatial = _init((tokens_per_frame, d), rngs)
        self.temporal = _init((2 * cfg.max_offset + 1, d), rngs)
        self.action_pos = _init((num_actions, d), rngs)
        self.type_emb = _init((4, d), rngs)  # rgb, history, action, future query
        self.mask_token = _init((d,), rngs)
        self.null_history = _init((d,), rngs)
        self.null_action = _init((d,), rngs)
        self.query = _init((d,), rngs)

        def block(r: nnx.Rngs) -> TransformerBlock:
            return TransformerBlock(d, cfg.heads, rngs=r, dtype=dtype)

        stack = {"rngs": rngs, "remat": cfg.remat, "save_dots": cfg.remat_save_dots}
        self.encoder = BlockStack(block, cfg.depth, **stack)
        self.decoder = BlockStack(block, cfg.decoder_depth, **stack)
        self.enc_norm = nnx.LayerNorm(d, rngs=rngs, dtype=dtype)
        self.out_norm = nnx.LayerNorm(d, rngs=rngs, dtype=dtype)
        if cfg.query_skip:
            self.skip_current = nnx.Linear(d, d, rngs=rngs, dtype=dtype)
            k = cfg.action_skip_dim
            self.skip_action_tokens = nnx.Linear(d, k, rngs=rngs, dtype=dtype)
            self.skip_actions = nnx.Linear(
                num_actions * k, future_frames * d, rngs=rngs, dtype=dtype
            )
            self.skip_actions_mean = nnx.Linear(d, d, rngs=rngs, dtype=dtype)

    def _time(self, offsets: jax.Array) -> jax.Array:
        """``(B, T)`` frame offsets -> ``(B, T, D)`` learned temporal embeddings."""
        idx = jnp.clip(offsets.astype(jnp.int32) + self.cfg.max_offset, 0, 2 * self.cfg.max_offset)
        return self.temporal[...][idx]

    def _mask(self, key: jax.Array | None, b: int, length: int) -> jax.Array:
        """``(B, L)`` bool: True = masked. One ratio per batch, uniform in [0, max_mask_ratio]."""
        if key is None or self.cfg.max_mask_ratio <= 0:
            return jnp.zeros((b, length), bool)
        k1, k2 = jax.random.split(key)
        ratio = prng.uniform(k1, (), maxval=self.cfg.max_mask_ratio)
        return prng.uniform(k2, (b, length)) < ratio

    def encode(
        self,
        history: jax.Array,
        history_offsets: jax.Array,
        actions: jax.Array,
        rgb: jax.Array,
        use_history: bool = True,
        use_action: bool = True,
        mask_key: jax.Array | None = None,
        drop_action: jax.Array | None = None,
    ) -> jax.Array:
        """Encoder tokens ``(B, 1 + T_h N + A, D)``. ``drop_action`` ``(B,)`` bool: samples
        whose action tokens are the null action embedding (condition dropout)."""
        b, th = history_offsets.shape
        d = self.cfg.width
        if use_history:
            h = self.tok_in(history)
        else:
            h = jnp.broadcast_to(self.null_history[...], (b, th * self.n, d))
        h = (
            h.reshape(b, th, self.n, d)
            + self.spatial[...][None, None]
            + self._time(history_offsets)[:, :, None]
        )
        h = h.reshape(b, th * self.n, d) + self.type_emb[...][1]
        a = (
            self.act_in(actions)
            if use_action
            else jnp.broadcast_to(self.null_action[...], actions.shape[:2] + (d,))
        )
        if drop_action is not None and use_action:
            a = jnp.where(drop_action[:, None, None], self.null_action[...], a)
        a = a + self.action_pos[...][None] + self.type_emb[...][2]
        if mask_key is not None:
            kh, ka = jax.random.split(mask_key)
            mh = self._mask(kh, b, h.shape[1])
            ma = self._mask(ka, b, a.shape[1])
            h = jnp.where(mh[..., None], self.mask_token[...] + self.type_emb[...][1], h)
            a = jnp.where(ma[..., None], self.mask_token[...] + self.type_emb[...][2], a)
        r = (rgb + self.type_emb[...][0])[:, None, :]
        x = jnp.concatenate([r, h, a], axis=1)
        return self.enc_norm(self.encoder(x))

    def decode(
        self, enc: jax.Array, future_offsets: jax.Array, history_frames: int = HISTORY_FRAMES
    ) -> jax.Array:
        """Conditioning ``(B, T_f N, D)`` for every future token, from the encoder tokens
        ``[rgb, history (history_frames N), actions]``."""
        b, tf = future_offsets.shape
        q = self.query[...] + self.spatial[...][None, None] + self._time(future_offsets)[:, :, None]
        if self.cfg.query_skip:
            n, start = self.n, 1 + (history_frames - 1) * self.n
            current = self.skip_current(enc[:, start : start + n])  # (B, N, D)
            act = enc[:, 1 + history_frames * n :]  # (B, A, D)
            narrow = self.skip_action_tokens(act)  # (B, A, k)
            ordered = self.skip_actions(rearrange(narrow, "b a k -> b (a k)"))
            pooled = self.skip_actions_mean(jnp.mean(act, axis=1))  # (B, D)
            actions = rearrange(ordered, "b (t d) -> b t 1 d", t=tf) + pooled[:, None, None]
            q = q + current[:, None] + actions
        q = q.reshape(b, tf * self.n, -1) + self.type_emb[...][3]
        x = jnp.concatenate([enc, q], axis=1)
        # only the queries' outputs are used: the last layer computes no others (the encoder
        # tokens' queries, attention outputs and MLP there)
        return self.out_norm(self.decoder(x, tail=q.shape[1]))

    def pooled(self, enc: jax.Array, history_tokens: int) -> jax.Array:
        """Mean of the encoder outputs over the history tokens: ``(B, D)``."""
        return jnp.mean(enc[:, 1 : 1 + history_tokens], axis=1)
