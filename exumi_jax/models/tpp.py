"""TPP: Tactile Predictive Pretraining.

Predict the 4 future tactile frames from 4 history frames, the action sequence and the current
RGB frame: VAE latents -> masked fusion transformer -> per-token latent diffusion head.

Batch (from :mod:`exumi_jax.data.pipeline`; images in [0, 1]):
  ``tactile_history (B, 4, H, W, 3)``, ``tactile_future (B, 4, H, W, 3)``, ``actions (B, A, 10)``,
  ``rgb (B, H', W', 3)``, ``frame_indices (B, 8)`` (history then future frame of the episode).

Losses (weights in :class:`TPPConfig`):
  - ``diffusion``: epsilon MSE on the future latent tokens (posterior means) at a random noise
    level;
  - ``recon``: pixel MSE between decoded predictions and the true future frames. The prediction
    is the *one-step clean-latent estimate* ``x0 = (x_t - sqrt(1 - ab) eps) / sqrt(ab)`` at the
    sampled noise level (clipped), weighted per sample by ``ab`` so that hopeless high-noise
    estimates do not dominate; it back-propagates into the head, the transformer, and the VAE
    decoder, and costs one decoder pass instead of a full sampler run;
    (``recon_frames`` random future frames per step, 0 = all 4: at 224 x 224 the decoder
    dominates the step);
  - ``vae_recon`` + ``kl``: the VAE's own reconstruction (of ``vae_recon_frames`` random history
    frames per step) and its KL term over the 4 history frames. The future frames are encoded
    without gradient: they are only diffusion targets.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
from einops import rearrange
from flax import nnx

from exumi_jax.models.diffusion import CosineSchedule, DenoiserMLP, DiffusionConfig, ddim_sample
from exumi_jax.models.fusion import FusionConfig, FusionTransformer
from exumi_jax.models.layers import scan_frames
from exumi_jax.models.vae import VAE, VAEConfig, kl_divergence

__all__ = ["TPPArchitecture", "TPPConfig", "TPP", "RGBEncoder"]


@dataclass
class TPPArchitecture:
    """Shapes and loss weights: what ``configs/model/*.yaml`` sets (its Hydra schema,
    ``training.config.ModelConfig``, adds only a name and a VAE weights file)."""

    resolution: int = 64
    rgb_resolution: int = 64
    vae: VAEConfig = field(default_factory=VAEConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    rgb_width: int = 32
    diffusion_weight: float = 1.0
    recon_weight: float = 1.0
    vae_recon_weight: float = 1.0
    kl_weight: float = 1e-4
    x0_clip: float = 6.0
    vae_recon_frames: int = 2  # history frames per sample the VAE reconstructs per step; 0 = all 4
    recon_frames: int = 0  # future frames per sample in the pixel loss per step; 0 = all 4

    def __post_init__(self) -> None:
        f = self.vae.downsample * self.fusion.patch_size
        if self.resolution % f:
            raise ValueError(
                f"resolution {self.resolution} must be divisible by VAE downsample x patch = {f}"
            )


@dataclass
class TPPConfig(TPPArchitecture):
    """The architecture plus the action count, the ablation switches and whether the VAE
    trains."""

    num_actions: int = 22
    use_history: bool = True
    use_action: bool = True
    use_rgb: bool = True
    train_vae: bool = True


class RGBEncoder(nnx.Module):
    """Small CNN trained from scratch: ``(B, H, W, 3)`` in [0, 1] -> ``(B, D)``."""

    def __init__(self, width: int, out: int, *, rngs: nnx.Rngs, dtype=None):
        chans = [width, 2 * width, 4 * width, 4 * width]
        convs, c = [], 3
        for co in chans:
            convs.append(nnx.Conv(c, co, (3, 3), strides=(2, 2), rngs=rngs, dtype=dtype))
            c = co
        self.convs = nnx.List(convs)
        self.proj = nnx.Linear(c, out, rngs=rngs, dtype=dtype)

    def __call__(self, x):
        h = x * 2.0 - 1.0
        for conv in self.convs:
            h = jax.nn.gelu(conv(h))
        return self.proj(jnp.mean(h, axis=(1, 2)))


class TPP(nnx.Module):
    def __init__(self, cfg: TPPConfig, *, rngs: nnx.Rngs, dtype=None):
        self.cfg = cfg
        p = cfg.fusion.patch_size
        self.latent_side = cfg.resolution // cfg.vae.downsample
        self.grid = self.latent_side // p
        self.tokens_per_frame = self.grid * self.grid
        self.token_dim = p * p * cfg.vae.latent_channels
        d = cfg.fusion.width
        self.vae = VAE(cfg.vae, rngs=rngs, dtype=dtype)
        self.rgb = RGBEncoder(cfg.rgb_width, d, rngs=rngs, dtype=dtype)
        self.null_rgb = nnx.Param(0.02 * jax.random.normal(rngs.params(), (d,)))
        self.fusion = FusionTransformer(
            self.token_dim,
            self.tokens_per_frame,
            cfg.num_actions,
            cfg.fusion,
            rngs=rngs,
            dtype=dtype,
        )
        self.head = DenoiserMLP(self.token_dim, d, cfg.diffusion, rngs=rngs, dtype=dtype)
        self.schedule = CosineSchedule(cfg.diffusion.train_steps)

    # ------------------------------------------------------------------ tokens
    def to_tokens(self, z: jax.Array) -> jax.Array:
        """Latents ``(B, T, h, w, c)`` -> tokens ``(B, T * N, p * p * c)``."""
        p = self.cfg.fusion.patch_size
        return rearrange(z, "b t (gh p1) (gw p2) c -> b (t gh gw) (p1 p2 c)", p1=p, p2=p)

    def from_tokens(self, tok: jax.Array, frames: int) -> jax.Array:
        p = self.cfg.fusion.patch_size
        return rearrange(
            tok,
            "b (t gh gw) (p1 p2 c) -> b t (gh p1) (gw p2) c",
            t=frames,
            gh=self.grid,
            gw=self.grid,
            p1=p,
            p2=p,
        )

    def _encode_frames(self, frames: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(B, T, H, W, 3)`` -> ``(mean, logvar)`` each ``(B, T, h, w, C)``."""
        return scan_frames(self.vae.encode, frames, self.cfg.vae.remat)

    def _decode_frames(self, z: jax.Array) -> jax.Array:
        """``(B, T, h, w, C)`` -> ``(B, T, H, W, 3)``."""
        return scan_frames(self.vae.decode, z, self.cfg.vae.remat)

    @staticmethod
    def offsets(frame_indices: jax.Array) -> tuple[jax.Array, jax.Array]:
        """History and future frame offsets ``(B, 4)`` each, relative to the current frame."""
        current = frame_indices[:, 3:4]
        return frame_indices[:, :4] - current, frame_indices[:, 4:] - current

    def _condition(self, hist_tokens, batch, mask_key=None) -> jax.Array:
        cfg = self.cfg
        h_off, f_off = self.offsets(batch["frame_indices"])
        b = hist_tokens.shape[0]
        rgb = (
            self.rgb(batch["rgb"])
            if cfg.use_rgb
            else jnp.broadcast_to(self.null_rgb[...], (b, cfg.fusion.width))
        )
        enc = self.fusion.encode(
            hist_tokens, h_off, batch["actions"], rgb, cfg.use_history, cfg.use_action, mask_key
        )
        return self.fusion.decode(enc, f_off)

    # ------------------------------------------------------------------ training
    def loss(
        self, batch: dict[str, jax.Array], key: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Total loss and its parts (see the module docstring)."""
        cfg = self.cfg
        k_mask, k_t, k_noise, k_z, k_pick, k_rec = jax.random.split(key, 6)
        hist, fut = batch["tactile_history"], batch["tactile_future"]
        # history latents carry gradients (conditioning + the VAE's own losses); the future
        # latents are diffusion targets only, so they are encoded without a backward pass
        mean_h, logvar_h = self._encode_frames(hist)
        mean_f, _ = jax.lax.stop_gradient(self._encode_frames(fut))
        # the VAE's own reconstruction on a random subset of the history frames: the decoder at
        # full resolution is the most expensive part of the step; over steps every frame is seen
        nv = cfg.vae_recon_frames if 0 < cfg.vae_recon_frames < 4 else 4
        pick = jax.random.permutation(k_pick, 4)[:nv]
        z_h = VAE.sample(mean_h[:, pick], logvar_h[:, pick], jax.random.fold_in(k_z, 1))
        vae_recon = jnp.mean(jnp.square(self._decode_frames(z_h) - hist[:, pick]))
        kl = kl_divergence(
            rearrange(mean_h, "b t h w c -> (b t) h w c"),
            rearrange(logvar_h, "b t h w c -> (b t) h w c"),
        )
        # the target is the posterior *mean*: the jointly trained VAE starts with a posterior std
        # near 1, and a sampled target would be mostly the VAE's own noise
        x0 = self.to_tokens(mean_f)
        cond = self._condition(self.to_tokens(mean_h), batch, k_mask)
        b = x0.shape[0]
        t = jax.random.randint(k_t, (b,), 0, cfg.diffusion.train_steps)
        noise = jax.random.normal(k_noise, x0.shape)
        x_t = self.schedule.q_sample(x0, t, noise)
        eps = self.head(x_t, t, cond)
        diffusion = jnp.mean(jnp.square(eps - noise))
        x0_hat = jnp.clip(self.schedule.predict_x0(x_t, t, eps), -cfg.x0_clip, cfg.x0_clip)
        nr = cfg.recon_frames if 0 < cfg.recon_frames < 4 else 4
        fr = jax.random.permutation(k_rec, 4)[:nr]
        pred = self._decode_frames(self.from_tokens(x0_hat, 4)[:, fr])
        per_sample = jnp.mean(jnp.square(pred - fut[:, fr]), axis=(1, 2, 3, 4))
        w = self.schedule.ab(t)
        recon = jnp.sum(w * per_sample) / jnp.maximum(jnp.sum(w), 1e-6)
        total = (
            cfg.diffusion_weight * diffusion
            + cfg.recon_weight * recon
            + cfg.vae_recon_weight * vae_recon
            + cfg.kl_weight * kl
        )
        return total, {
            "loss": total,
            "diffusion": diffusion,
            "recon": recon,
            "vae_recon": vae_recon,
            "kl": kl,
        }

    # ------------------------------------------------------------------ inference
    def predict(
        self, batch: dict[str, jax.Array], key: jax.Array, steps: int | None = None
    ) -> jax.Array:
        """Future tactile frames ``(B, 4, H, W, 3)`` in [0, 1] by DDIM in ``steps`` steps."""
        mean, _ = self._encode_frames(batch["tactile_history"])
        cond = self._condition(self.to_tokens(mean), batch)
        shape = (mean.shape[0], 4 * self.tokens_per_frame, self.token_dim)
        steps = steps or self.cfg.diffusion.sample_steps
        tokens = ddim_sample(
            lambda x, t: self.head(x, t, cond),
            self.schedule,
            shape,
            key,
            steps,
            clip=self.cfg.x0_clip,
        )
        return jnp.clip(self._decode_frames(self.from_tokens(tokens, 4)), 0.0, 1.0)

    def encode_tactile(
        self,
        tactile_history: jax.Array,
        actions: jax.Array | None = None,
        frame_indices: jax.Array | None = None,
    ) -> jax.Array:
        """Frozen-encoder features ``(B, D)``: VAE encoder + fusion encoder over the history,
        mean-pooled over the history tokens. Without ``actions`` the null action embedding is
        used; without ``frame_indices`` the history is taken as consecutive frames."""
        b = tactile_history.shape[0]
        mean, _ = self._encode_frames(tactile_history)
        if frame_indices is None:
            frame_indices = jnp.broadcast_to(jnp.arange(8) - 3, (b, 8))
        h_off, _ = self.offsets(frame_indices)
        use_action = actions is not None
        if actions is None:
            actions = jnp.zeros((b, self.cfg.num_actions, 10))
        rgb = jnp.broadcast_to(self.null_rgb[...], (b, self.cfg.fusion.width))
        enc = self.fusion.encode(
            self.to_tokens(mean), h_off, actions, rgb, self.cfg.use_history, use_action
        )
        return self.fusion.pooled(enc, 4 * self.tokens_per_frame)
