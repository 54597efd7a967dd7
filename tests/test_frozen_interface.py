"""The frozen encoder is queried the way it was trained: a policy's tactile history (one frame
per control step) reaches TPP at the frame offsets of the encoder's own data, and the feature the
policy sees is exactly ``encode_tactile`` on that history with those offsets."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from helpers import TINY_MODEL

from exumi_jax.cli import to_dataclass
from exumi_jax.models.policy import DiffusionPolicy, PolicyConfig, ViTConfig
from exumi_jax.policy import trainer as policy_trainer
from exumi_jax.pretraining.config import PretrainConfig
from exumi_jax.pretraining.model import build_model

B, TO = 2, 2


@pytest.fixture(scope="module")
def tpp():
    return build_model(to_dataclass({"model": TINY_MODEL}, PretrainConfig))


def _policy(encoder, dim, step):
    cfg = PolicyConfig(
        image_size=16, vit=ViTConfig(patch_size=8, width=16, depth=1, heads=2), tactile="frozen",
        tactile_dim=dim, width=24, depth=1, heads=2, train_steps=20, sample_steps=4,
        tactile_frame_step=step,
    )  # fmt: skip
    return DiffusionPolicy(cfg, encoder, rngs=nnx.Rngs(0))


def test_the_policy_sees_encode_tactile_at_the_encoders_frame_offsets(tpp):
    hist = jax.random.uniform(jax.random.key(1), (B, TO, 4, 16, 16, 3))
    obs = {
        "obs_rgb": jax.random.uniform(jax.random.key(2), (B, TO, 16, 16, 3)),
        "obs_proprio": jnp.zeros((B, TO, 10)),
        "obs_tactile": hist,
    }
    flat = hist.reshape(B * TO, 4, 16, 16, 3)
    dim = int(tpp.encode_tactile(flat[:1]).shape[-1])
    policy = _policy(tpp, dim, step=3)
    seen = np.asarray(policy.encode_obs(obs)).reshape(B, TO, -1)[..., -dim:]
    at_offsets = jnp.broadcast_to(jnp.array([-9, -6, -3, 0, 3, 6, 9, 12]), (B * TO, 8))
    want = np.asarray(tpp.encode_tactile(flat, frame_indices=at_offsets)).reshape(B, TO, dim)
    np.testing.assert_allclose(seen, want, rtol=1e-5, atol=1e-6)
    consecutive = np.asarray(tpp.encode_tactile(flat)).reshape(B, TO, dim)
    assert np.abs(consecutive - want).max() > 1e-4  # the offsets reach the feature
    legacy = _policy(tpp, dim, step=0)  # runs of earlier versions: the encoder's default
    np.testing.assert_allclose(
        np.asarray(legacy.encode_obs(obs)).reshape(B, TO, -1)[..., -dim:], consecutive,
        rtol=1e-5, atol=1e-6,
    )  # fmt: skip


def test_the_frame_step_comes_from_the_encoders_data_rate(monkeypatch):
    cfg = to_dataclass({"model": TINY_MODEL}, PretrainConfig)
    monkeypatch.setattr(policy_trainer, "run_meta", lambda run_dir: {"frame_rate": 30.0})
    assert policy_trainer.encoder_frame_step("R", cfg, control_hz=10.0) == 3
    assert policy_trainer.encoder_frame_step("R", cfg, control_hz=30.0) == 1
    monkeypatch.setattr(policy_trainer, "run_meta", lambda run_dir: {})  # an older run
    assert policy_trainer.encoder_frame_step("R", cfg, 10.0) == cfg.pipeline.tactile_stride == 3


@pytest.mark.parametrize("rate", [0.0, 0.5])
def test_condition_dropout_is_what_trains_the_null_embeddings(rate):
    """In a ``full`` model the null action and RGB embeddings (what ``encode_tactile`` uses
    without actions or RGB) get gradient only through condition dropout."""
    from test_conditioning import make_batch, open_head

    cfg = to_dataclass({"model": {**TINY_MODEL, "condition_dropout": rate}}, PretrainConfig)
    model = build_model(cfg)
    open_head(model)  # its zero-initialised output would block every gradient to the condition
    batch = make_batch(cfg, seed=0, b=8)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    def loss(p):
        return nnx.merge(graphdef, p, rest).loss(batch, jax.random.key(3))[0]

    grads = nnx.to_pure_dict(jax.grad(loss)(params))
    null = {
        "null_action": np.abs(np.asarray(grads["fusion"]["null_action"])).max(),
        "null_rgb": np.abs(np.asarray(grads["null_rgb"])).max(),
    }
    if rate == 0.0:
        assert null == {"null_action": 0.0, "null_rgb": 0.0}
    else:
        assert min(null.values()) > 0.0, null
