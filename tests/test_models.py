"""TPP modules: shapes with odd sizes, ablation switches, offsets, gradients, frozen VAE."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from exumi_jax.models.diffusion import CosineSchedule, DiffusionConfig, ddim_sample
from exumi_jax.models.fusion import FusionConfig
from exumi_jax.models.tpp import TPP, TPPConfig
from exumi_jax.models.vae import VAE, VAEConfig, kl_divergence
from exumi_jax.training.state import OptimConfig, init_state, make_optimizer
from exumi_jax.training.step import ModelBinder

A = 11


def tiny_cfg(**kw) -> TPPConfig:
    return TPPConfig(
        resolution=20,
        rgb_resolution=17,
        num_actions=A,
        vae=VAEConfig(base_channels=4, channel_mult=[1, 2, 2], latent_channels=3),
        fusion=FusionConfig(width=24, depth=1, decoder_depth=1, heads=2),
        diffusion=DiffusionConfig(width=32, depth=2, sample_steps=3),
        rgb_width=4,
        **kw,
    )


def make_batch(b=3, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "tactile_history": jnp.asarray(rng.random((b, 4, 20, 20, 3)), jnp.float32),
        "tactile_future": jnp.asarray(rng.random((b, 4, 20, 20, 3)), jnp.float32),
        "actions": jnp.asarray(rng.normal(size=(b, A, 10)), jnp.float32),
        "rgb": jnp.asarray(rng.random((b, 17, 17, 3)), jnp.float32),
        "frame_indices": jnp.asarray(np.tile([0, 2, 4, 6, 9, 12, 15, 18], (b, 1))),
    }


@pytest.fixture(scope="module")
def model():
    return TPP(tiny_cfg(), rngs=nnx.Rngs(0))


def test_vae_shapes_odd_sizes_and_kl():
    vae = VAE(
        VAEConfig(base_channels=4, channel_mult=[1, 2, 2], latent_channels=5), rngs=nnx.Rngs(1)
    )
    x = jnp.ones((2, 28, 20, 3)) * 0.3
    mean, logvar = nnx.jit(lambda v, x: v.encode(x))(vae, x)
    assert mean.shape == (2, 7, 5, 5) and logvar.shape == mean.shape
    assert nnx.jit(lambda v, z: v.decode(z))(vae, mean).shape == (2, 28, 20, 3)
    assert float(kl_divergence(jnp.zeros((2, 3)), jnp.zeros((2, 3)))) == 0.0
    assert float(kl_divergence(mean, logvar)) >= 0.0
    z = VAE.sample(mean, logvar, jax.random.key(0))
    assert z.shape == mean.shape and not np.allclose(z, mean)


def test_tokens_round_trip(model):
    z = jnp.arange(2 * 4 * 5 * 5 * 3, dtype=jnp.float32).reshape(2, 4, 5, 5, 3)
    tok = model.to_tokens(z)
    assert tok.shape == (2, 4 * 25, 3)
    np.testing.assert_array_equal(model.from_tokens(tok, 4), z)


def test_loss_and_predict_shapes_and_range(model):
    batch = make_batch()
    loss, metrics = nnx.jit(lambda m, b, k: m.loss(b, k))(model, batch, jax.random.key(0))
    assert loss.shape == () and np.isfinite(float(loss))
    assert set(metrics) >= {"diffusion", "recon", "vae_recon", "kl"}
    pred = nnx.jit(lambda m, b, k: m.predict(b, k, steps=2))(model, batch, jax.random.key(1))
    assert pred.shape == (3, 4, 20, 20, 3)
    assert float(pred.min()) >= 0.0 and float(pred.max()) <= 1.0
    feat = model.encode_tactile(batch["tactile_history"])
    assert feat.shape == (3, 24)


def test_ddim_recovers_a_point_mass():
    """With the exact epsilon of a known x0, DDIM lands on x0."""
    sched = CosineSchedule(1000)
    x0 = jnp.full((2, 3, 4), 0.7)

    def eps_fn(x, t):
        ab = sched.alpha_bar[t][:, None, None]
        return (x - jnp.sqrt(ab) * x0) / jnp.sqrt(1 - ab)

    out = ddim_sample(eps_fn, sched, x0.shape, jax.random.key(0), steps=5)
    np.testing.assert_allclose(out, x0, atol=1e-4)


def _cond(m, batch):
    mean, _ = m._encode_frames(batch["tactile_history"])
    return m._condition(m.to_tokens(mean), batch)


@pytest.mark.parametrize(
    "flag, key",
    [("use_action", "actions"), ("use_rgb", "rgb"), ("use_history", "tactile_history")],
)
def test_switched_off_inputs_do_not_reach_the_output(flag, key):
    off = TPP(tiny_cfg(**{flag: False}), rngs=nnx.Rngs(0))
    on = TPP(tiny_cfg(), rngs=nnx.Rngs(0))
    a, b = make_batch(seed=1), make_batch(seed=1)
    b[key] = make_batch(seed=2)[key]
    np.testing.assert_array_equal(_cond(off, a), _cond(off, b))
    assert not np.allclose(_cond(on, a), _cond(on, b))
    pa = off.predict(a, jax.random.key(3), steps=2)
    pb = off.predict(b, jax.random.key(3), steps=2)
    if key != "tactile_history":
        np.testing.assert_array_equal(pa, pb)


def test_null_embeddings_are_learned_not_zeros():
    m = TPP(tiny_cfg(use_action=False), rngs=nnx.Rngs(0))
    assert float(jnp.abs(m.fusion.null_action[...]).sum()) > 0
    assert isinstance(m.fusion.null_action, nnx.Param) and isinstance(m.null_rgb, nnx.Param)


def test_temporal_embedding_follows_the_drawn_frame_offsets(model):
    a = make_batch(seed=4)
    b = dict(a, frame_indices=jnp.asarray(np.tile([1, 3, 5, 6, 9, 12, 15, 18], (3, 1))))
    # same images, actions and rgb: only which history frames were drawn differs
    assert not np.allclose(_cond(model, a), _cond(model, b))


def _trained(cfg, train_vae=True, updates=2):
    """Params before and after ``updates`` AdamW steps (the first warmup step has lr 0)."""
    model = TPP(cfg, rngs=nnx.Rngs(0))
    graphdef, template, rest = nnx.split(model, nnx.Param, ...)
    optim = OptimConfig(lr=1e-2, warmup_steps=1, max_steps=10, train_vae=train_vae)
    tx = make_optimizer(optim, nnx.to_pure_dict(template))
    _, _, state = init_state(model, tx, seed=0)
    bind = ModelBinder(graphdef, template, rest)
    batch = make_batch()

    @jax.jit
    def update(params, opt_state):
        grads = jax.grad(lambda p: bind(p).loss(batch, jax.random.key(0))[0])(params)
        upd, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, upd), opt_state

    params, opt_state = state["params"], state["opt_state"]
    for _ in range(updates):
        params, opt_state = update(params, opt_state)
    return bind, state["params"], params, batch


def _norm(tree):
    return float(optax.global_norm(tree))


def test_reconstruction_loss_trains_transformer_head_and_decoder():
    """The reference computes this term under no-grad; ours must reach every part."""
    # three updates: zero-initialised output and AdaLN layers open the path from the condition
    bind, _, params, batch = _trained(tiny_cfg(), updates=3)
    grads = jax.jit(jax.grad(lambda p: bind(p).loss(batch, jax.random.key(7))[1]["recon"]))(params)
    assert _norm(grads["fusion"]) > 0
    assert _norm(grads["head"]) > 0
    assert _norm(grads["vae"]["decoder"]) > 0


def _unchanged(a, b):
    return all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


@pytest.mark.parametrize("train_vae", [True, False])
def test_vae_learns_only_when_trainable(train_vae):
    _, before, after, _ = _trained(tiny_cfg(), train_vae=train_vae)
    assert _unchanged(before["vae"], after["vae"]) != train_vae
    assert not _unchanged(before["head"], after["head"])
    assert not _unchanged(before["fusion"], after["fusion"])


def test_bfloat16_compute_option_runs():
    model = TPP(tiny_cfg(), rngs=nnx.Rngs(0), dtype=jnp.bfloat16)
    batch = {
        k: (v.astype(jnp.bfloat16) if v.dtype == jnp.float32 else v)
        for k, v in make_batch().items()
    }
    loss, _ = nnx.jit(lambda m, b, k: m.loss(b, k))(model, batch, jax.random.key(0))
    assert np.isfinite(float(loss))
    # parameters stay float32 (mixed precision): only the compute is bfloat16
    assert model.head.inp.kernel[...].dtype == jnp.float32
