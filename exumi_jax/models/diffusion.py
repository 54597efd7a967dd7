"""Latent diffusion: cosine noise schedule, epsilon prediction, DDIM sampling, and the per-token
MLP denoiser with AdaLN conditioning (as in MAR / UVA).

Tokens are ``(B, L, d)`` latent patches; the condition is ``(B, L, W)`` per token.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import nnx

from exumi_jax.models import prng
from exumi_jax.models.layers import AdaLNBlock, BlockStack, timestep_embedding

__all__ = ["DiffusionConfig", "CosineSchedule", "DenoiserMLP", "ddim_sample"]


@dataclass
class DiffusionConfig:
    """Attributes: width/depth of the per-token MLP head; train_steps of the noise schedule;
    sample_steps of DDIM at evaluation; remat: recompute the head's activations in backward."""

    width: int = 256
    depth: int = 3
    train_steps: int = 1000
    sample_steps: int = 10
    remat: bool = False
    # what the head outputs: "v" (Salimans & Ho's velocity sqrt(ab) eps - sqrt(1 - ab) x0, whose
    # clean estimate stays bounded at high noise, where the condition decides everything) or
    # "eps" (the noise, DDPM's parametrisation)
    prediction: str = "v"

    def __post_init__(self) -> None:
        if self.prediction not in ("v", "eps"):
            raise ValueError(f"diffusion.prediction must be 'v' or 'eps', got {self.prediction!r}")


class CosineSchedule:
    """Nichol & Dhariwal's cosine schedule: ``alpha_bar(t) = cos^2((t/T + s)/(1 + s) pi/2)``."""

    def __init__(self, steps: int = 1000, s: float = 0.008):
        self.steps = steps
        t = jnp.arange(steps + 1, dtype=jnp.float32) / steps
        f = jnp.cos((t + s) / (1 + s) * jnp.pi / 2) ** 2
        ab = f / f[0]
        # clip betas as in the paper (avoids a singular last step)
        betas = jnp.clip(1 - ab[1:] / ab[:-1], 0.0, 0.999)
        self.alpha_bar = jnp.cumprod(1.0 - betas)  # (T,), alpha_bar[t] for t = 0..T-1

    def ab(self, t: jax.Array) -> jax.Array:
        return self.alpha_bar[t]

    def q_sample(self, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
        """Noisy ``x_t``; ``t (B,)`` integer steps broadcast over token dims."""
        ab = self.ab(t).reshape((-1,) + (1,) * (x0.ndim - 1))
        return jnp.sqrt(ab) * x0 + jnp.sqrt(1.0 - ab) * noise

    def predict_x0(self, x_t: jax.Array, t: jax.Array, eps: jax.Array) -> jax.Array:
        """The one-step clean estimate ``(x_t - sqrt(1 - ab) eps) / sqrt(ab)``."""
        ab = self.ab(t).reshape((-1,) + (1,) * (x_t.ndim - 1))
        return (x_t - jnp.sqrt(1.0 - ab) * eps) / jnp.sqrt(ab)

    def velocity(self, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
        """The v target ``sqrt(ab) noise - sqrt(1 - ab) x0``."""
        ab = self.ab(t).reshape((-1,) + (1,) * (x0.ndim - 1))
        return jnp.sqrt(ab) * noise - jnp.sqrt(1.0 - ab) * x0

    def split(
        self, x_t: jax.Array, t: jax.Array, out: jax.Array, prediction: str
    ) -> tuple[jax.Array, jax.Array]:
        """A head's output -> ``(x0 estimate, eps estimate)`` at ``x_t``, step ``t (B,)``."""
        if prediction == "eps":
            return self.predict_x0(x_t, t, out), out
        ab = self.ab(t).reshape((-1,) + (1,) * (x_t.ndim - 1))
        a, s = jnp.sqrt(ab), jnp.sqrt(1.0 - ab)
        return a * x_t - s * out, s * x_t + a * out


class DenoiserMLP(nnx.Module):
    """Per-token epsilon predictor: ``(x_t (B, L, d), t (B,), cond (B, L, C)) -> eps (B, L, d)``."""

    def __init__(
        self, token_dim: int, cond_dim: int, cfg: DiffusionConfig, *, rngs: nnx.Rngs, dtype=None
    ):
        w = cfg.width
        self.inp = nnx.Linear(token_dim, w, rngs=rngs, dtype=dtype)
        self.cond = nnx.Linear(cond_dim, w, rngs=rngs, dtype=dtype)
        self.time = nnx.Linear(w, w, rngs=rngs, dtype=dtype)
        self.blocks = BlockStack(
            lambda r: AdaLNBlock(w, rngs=r, dtype=dtype), cfg.depth, rngs=rngs, remat=cfg.remat
        )
        self.final_norm = nnx.LayerNorm(w, use_scale=False, use_bias=False, rngs=rngs, dtype=dtype)
        self.final_ada = nnx.Linear(
            w,
            2 * w,
            rngs=rngs,
            dtype=dtype,
            kernel_init=nnx.initializers.zeros,
            bias_init=nnx.initializers.zeros,
        )
        self.out = nnx.Linear(
            w,
            token_dim,
            rngs=rngs,
            dtype=dtype,
            kernel_init=nnx.initializers.zeros,
            bias_init=nnx.initializers.zeros,
        )
        self.width = w

    def __call__(self, x_t: jax.Array, t: jax.Array, cond: jax.Array) -> jax.Array:
        temb = self.time(jax.nn.silu(timestep_embedding(t, self.width)))[:, None, :]
        c = self.cond(cond) + temb
        h = self.inp(x_t)
        h = self.blocks(h, c)
        shift, scale = jnp.split(self.final_ada(jax.nn.silu(c)), 2, axis=-1)
        return self.out(self.final_norm(h) * (1 + scale) + shift)


def ddim_sample(
    model_fn: Callable[[jax.Array, jax.Array], jax.Array],
    schedule: CosineSchedule,
    shape: tuple[int, ...],
    key: jax.Array,
    steps: int,
    clip: float | None = None,
    temperature: float = 1.0,
    prediction: str = "eps",
) -> jax.Array:
    """Deterministic DDIM (eta = 0) in ``steps`` steps, as a ``lax.scan``, from noise
    ``temperature * N(0, I)``.

    ``model_fn(x_t, t)`` with ``t (B,)`` int returns the head's output (``prediction``: "eps"
    or "v"); returns ``x_0`` of ``shape``. DDIM is an ODE that maps the noise to a sample;
    ``temperature=0`` starts it at the noise's mean, which it maps to the centre of the
    conditional distribution (exactly its mean when that is Gaussian): a point prediction,
    without the spread of a random sample. ``steps=1`` returns the model's clean estimate at
    the highest noise level, where ``x_T`` carries no information: for an MSE-trained v model
    (``x0 = -v`` there) its estimate of the conditional mean ``E[x0 | condition]``.
    """
    ts = jnp.linspace(schedule.steps - 1, 0, steps).round().astype(jnp.int32)
    t_next = jnp.concatenate([ts[1:], jnp.array([-1], jnp.int32)])
    x = temperature * prng.normal(key, shape)
    b = shape[0]

    def step(x, pair):
        t, tn = pair
        tb = jnp.full((b,), t, jnp.int32)
        x0, eps = schedule.split(x, tb, model_fn(x, tb), prediction)
        ab = schedule.alpha_bar[t]
        if clip is not None:
            x0 = jnp.clip(x0, -clip, clip)
            eps = (x - jnp.sqrt(ab) * x0) / jnp.sqrt(1 - ab)
        ab_next = jnp.where(tn >= 0, schedule.alpha_bar[jnp.maximum(tn, 0)], 1.0)
        x_next = jnp.sqrt(ab_next) * x0 + jnp.sqrt(1 - ab_next) * eps
        return x_next, None

    x, _ = jax.lax.scan(step, x, (ts, t_next))
    return x
