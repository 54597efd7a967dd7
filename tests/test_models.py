"""TPP modules: shapes with odd sizes, ablation switches, offsets, gradients, frozen VAE."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from exumi_jax.engine.state import OptimConfig, init_state, make_optimizer
from exumi_jax.engine.step import ModelBinder
from exumi_jax.models.diffusion import CosineSchedule, DiffusionConfig, ddim_sample
from exumi_jax.models.fusion import FusionConfig
from exumi_jax.models.tpp import TPP
from exumi_jax.models.tpp_config import TPPConfig
from exumi_jax.models.vae import VAE, VAEConfig, kl_divergence, upsample_conv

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


@pytest.mark.parametrize("shape", [(5, 7, 3, 11), (1, 1, 2, 3)])
def test_upsample_conv_is_the_conv_of_the_nearest_upsampled_map(shape):
    """The decoder's phase-split upsampling conv equals conv(nearest 2x upsample) in value and in
    both gradients, with the same parameters (odd sizes and a 1 x 1 map catch border errors)."""
    h, w, c_in, c_out = shape
    conv = nnx.Conv(c_in, c_out, (3, 3), rngs=nnx.Rngs(0))
    conv.bias[...] = jax.random.normal(jax.random.key(2), (c_out,))
    x = jax.random.normal(jax.random.key(1), (2, h, w, c_in))
    graphdef, params = nnx.split(conv)

    def reference(p, x):
        up = jax.image.resize(x, (2, 2 * h, 2 * w, c_in), "nearest")
        return nnx.merge(graphdef, p)(up)

    def ours(p, x):
        return upsample_conv(nnx.merge(graphdef, p), x)

    np.testing.assert_allclose(ours(params, x), reference(params, x), atol=2e-6)
    assert ours(params, x).shape == (2, 2 * h, 2 * w, c_out)
    # a loss that weighs every output pixel differently
    grads = [
        jax.grad(lambda p, x, f=f: jnp.sum(jnp.sin(f(p, x))), argnums=(0, 1))(params, x)
        for f in (ours, reference)
    ]
    for a, b in zip(*map(jax.tree.leaves, grads), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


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

    def v_fn(x, t):  # the same field in the v parametrisation
        return sched.velocity(x0, t, eps_fn(x, t))

    for temperature in (1.0, 0.0):
        out = ddim_sample(
            v_fn, sched, x0.shape, jax.random.key(1), 5, temperature=temperature, prediction="v"
        )
        np.testing.assert_allclose(out, x0, atol=1e-4)
    x0_hat, eps = sched.split(jnp.ones((2, 3, 4)), jnp.array([10, 900]), jnp.zeros((2, 3, 4)), "v")
    ab = sched.alpha_bar[jnp.array([10, 900])][:, None, None]
    np.testing.assert_allclose(x0_hat, jnp.sqrt(ab) * jnp.ones((2, 3, 4)), rtol=1e-6)


def _cond(m, batch):
    mean, _ = m._encode_frames(batch["tactile_history"])
    return m._condition(m.to_tokens(mean), batch)


def _open_head(m: TPP, seed: int = 0) -> TPP:
    """Random values for the head's zero-initialised layers (output, AdaLN modulations).

    At initialisation the head's output layer is zero: its noise estimate is 0 whatever the
    condition, so ``predict`` ignores every input and an invariance check on it proves
    nothing. Training opens that path after a few steps; this does it directly."""
    state = nnx.state(m.head, nnx.Param)
    leaves, treedef = jax.tree.flatten(nnx.to_pure_dict(state))
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    leaves = [
        0.1 * jax.random.normal(k, x.shape, x.dtype) if not np.any(np.asarray(x)) else x
        for k, x in zip(keys, leaves, strict=True)
    ]
    nnx.replace_by_pure_dict(state, jax.tree.unflatten(treedef, leaves))
    nnx.update(m.head, state)
    return m


@pytest.mark.parametrize(
    "flag, key",
    [("use_action", "actions"), ("use_rgb", "rgb"), ("use_history", "tactile_history")],
)
def test_switched_off_inputs_do_not_reach_the_output(flag, key):
    off = _open_head(TPP(tiny_cfg(**{flag: False}), rngs=nnx.Rngs(0)))
    on = _open_head(TPP(tiny_cfg(), rngs=nnx.Rngs(0)))
    a, b = make_batch(seed=1), make_batch(seed=1)
    b[key] = make_batch(seed=2)[key]
    if key == "rgb":  # a flat colour: the RGB encoder pools globally, two noise images look alike
        b[key] = jnp.broadcast_to(b[key][:, :1, :1], b[key].shape)
    np.testing.assert_array_equal(_cond(off, a), _cond(off, b))
    assert not np.allclose(_cond(on, a), _cond(on, b))
    # the prediction too, the history-off model included: its predict still encodes the
    # history frames (for the latent shape) but nothing of them reaches the condition
    # (3 DDIM steps: with 2, the first step's clipped x0 leaves the condition almost no say)
    pa = off.predict(a, jax.random.key(3), steps=3)
    pb = off.predict(b, jax.random.key(3), steps=3)
    np.testing.assert_array_equal(pa, pb)
    qa = on.predict(a, jax.random.key(3), steps=3)
    qb = on.predict(b, jax.random.key(3), steps=3)
    # not vacuous: the full model's prediction moves (measured max 9.5e-4 for rgb, 0.45 actions)
    assert float(jnp.max(jnp.abs(qa - qb))) > 1e-4


def test_null_embeddings_are_learned_not_zeros():
    m = TPP(tiny_cfg(use_action=False), rngs=nnx.Rngs(0))
    assert float(jnp.abs(m.fusion.null_action[...]).sum()) > 0
    assert isinstance(m.fusion.null_action, nnx.Param) and isinstance(m.null_rgb, nnx.Param)


def test_temporal_embedding_follows_the_drawn_frame_offsets(model):
    a = make_batch(seed=4)
    b = dict(a, frame_indices=jnp.asarray(np.tile([1, 3, 5, 6, 9, 12, 15, 18], (3, 1))))
    # same images, actions and rgb: only which history frames were drawn differs
    assert not np.allclose(_cond(model, a), _cond(model, b))


def _trained(cfg, train_vae=True, updates=2, weight_decay=0.05):
    """Params before and after ``updates`` AdamW steps (the first warmup step has lr 0)."""
    model = TPP(cfg, rngs=nnx.Rngs(0))
    graphdef, template, rest = nnx.split(model, nnx.Param, ...)
    optim = OptimConfig(
        lr=1e-2, warmup_steps=1, max_steps=10, train_vae=train_vae, weight_decay=weight_decay
    )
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


@pytest.fixture(scope="module")
def trained3():
    """``_trained(tiny_cfg(), updates=3)``, compiled once for the tests that read it."""
    return _trained(tiny_cfg(), updates=3)


def test_reconstruction_loss_trains_transformer_head_and_decoder(trained3):
    """The reference computes this term under no-grad; ours must reach every part."""
    # three updates: zero-initialised output and AdaLN layers open the path from the condition
    bind, _, params, batch = trained3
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


def test_null_embeddings_are_trained_when_their_input_is_off():
    """Every input off: the null embeddings stand in for all of them and must learn. Without
    weight decay a parameter changes only if it gets a gradient. Four updates: the first has
    lr 0, and the zero-initialised head passes no gradient to the condition until its output
    and then its AdaLN layers have moved."""
    cfg = tiny_cfg(use_history=False, use_action=False, use_rgb=False)
    _, before, after, _ = _trained(cfg, updates=4, weight_decay=0.0)
    for part, name in (("fusion", "null_history"), ("fusion", "null_action"), (None, "null_rgb")):
        x, y = (t[part][name] if part else t[name] for t in (before, after))
        assert not np.array_equal(x, y), f"{name} got no gradient"
    # ... while the encoders of the switched-off inputs get none
    for x, y in (
        (before["fusion"]["tok_in"], after["fusion"]["tok_in"]),
        (before["fusion"]["act_in"], after["fusion"]["act_in"]),
        (before["rgb"], after["rgb"]),
    ):
        assert _unchanged(x, y)


def test_bfloat16_compute_option_computes_in_bfloat16():
    """Mixed precision: float32 parameters, bfloat16 compute in every convolution, dense,
    attention and layer-norm module; the result is close to float32 but not the same."""
    m16 = TPP(tiny_cfg(), rngs=nnx.Rngs(0), dtype=jnp.bfloat16)
    m32 = TPP(tiny_cfg(), rngs=nnx.Rngs(0))
    kinds = (nnx.Conv, nnx.Linear, nnx.LinearGeneral, nnx.MultiHeadAttention, nnx.LayerNorm)
    mods = [(path, m) for path, m in nnx.iter_modules(m16) if isinstance(m, kinds)]
    assert len(mods) > 30
    for path, m in mods:
        assert m.dtype == jnp.bfloat16, path
    for x, y in zip(
        jax.tree.leaves(nnx.state(m16, nnx.Param)),
        jax.tree.leaves(nnx.state(m32, nnx.Param)),
        strict=True,
    ):
        assert x.dtype == jnp.float32
        np.testing.assert_array_equal(x, y)
    # the same float32 inputs: only the compute precision differs
    batch = make_batch()
    c16, c32 = _cond(m16, batch), _cond(m32, batch)
    assert c16.dtype == jnp.bfloat16 and c32.dtype == jnp.float32
    err = np.abs(np.asarray(c16, np.float32) - np.asarray(c32))
    # layer-normed values of scale 1: bf16 keeps 8 bits (measured max 0.022, mean 0.0045)
    assert 1e-4 < float(err.mean()) < 0.02 and float(err.max()) < 0.15
    z16, _ = m16.vae.encode(batch["tactile_history"][:, 0])
    z32, _ = m32.vae.encode(batch["tactile_history"][:, 0])
    assert z16.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(z16, np.float32), z32, atol=0.1)
    assert not np.array_equal(np.asarray(z16, np.float32), z32)


def test_bfloat16_loss_runs():
    model = TPP(tiny_cfg(), rngs=nnx.Rngs(0), dtype=jnp.bfloat16)
    batch = {
        k: (v.astype(jnp.bfloat16) if v.dtype == jnp.float32 else v)
        for k, v in make_batch().items()
    }
    loss, _ = nnx.jit(lambda m, b, k: m.loss(b, k))(model, batch, jax.random.key(0))
    assert np.isfinite(float(loss))
    # parameters stay float32 (mixed precision): only the compute is bfloat16
    assert model.head.inp.kernel[...].dtype == jnp.float32


def test_running_target_stats_are_set_by_the_train_step_not_by_adam(trained3):
    """The running RMS of the target: Adam (with weight decay) leaves it alone, the train step
    writes the loss's bias-corrected EMA into it, and it scales what the head generates."""
    from exumi_jax.engine.state import set_running_stats
    from exumi_jax.engine.step import make_train_step

    cfg = tiny_cfg()
    bind, before, after, batch = trained3
    assert _unchanged(before["running"], after["running"])  # no gradient update, no decay
    assert float(bind(before).target_scale()) == 1.0  # nothing seen yet
    # one train step: weight (1 - m), sq = (1 - m) * mean square -> the scale is the batch RMS
    model = TPP(cfg, rngs=nnx.Rngs(0))
    graphdef, template, rest = nnx.split(model, nnx.Param, ...)
    tx = make_optimizer(OptimConfig(warmup_steps=1), nnx.to_pure_dict(template))
    _, _, state = init_state(model, tx, seed=0)
    step = make_train_step(ModelBinder(graphdef, template, rest), tx, 0.9)
    m = model
    mean_h, _ = m._encode_frames(batch["tactile_history"])
    mean_f, _ = m._encode_frames(batch["tactile_future"])
    rms = float(jnp.sqrt(jnp.mean(jnp.square(mean_f - mean_h[:, 3:4]))))
    state, metrics = step(state, batch)
    assert "running/sq" not in metrics and float(metrics["target_rms"]) == 1.0
    scale = float(ModelBinder(graphdef, template, rest)(state["params"]).target_scale())
    assert scale == pytest.approx(rms, rel=1e-4)
    with pytest.raises(KeyError, match="running statistics"):
        set_running_stats({"running": {"sq": jnp.zeros(())}}, {"running/other": jnp.ones(())})


def test_zero_change_is_exactly_persistence_and_absolute_target_is_not():
    """With the pixel residual a zero latent change decodes to the current frame whatever the
    VAE; the absolute target decodes through the VAE (its reconstruction error included)."""
    batch = make_batch(seed=5)
    cur = batch["tactile_history"][:, 3:4]
    for target, residual in (("delta", True), ("absolute", False)):
        m = TPP(tiny_cfg(target=target, pixel_residual=residual), rngs=nnx.Rngs(2))
        z = m._encode_frames(batch["tactile_history"])[0][:, 3:4]
        out = m.decode_prediction(jnp.repeat(z, 4, axis=1), z, cur)
        same = np.allclose(out, jnp.repeat(cur, 4, axis=1), atol=1e-5)
        assert same == residual
    with pytest.raises(ValueError, match="pixel_residual needs target 'delta'"):
        tiny_cfg(target="absolute", pixel_residual=True)


def test_vae_warmup_trains_only_the_vae_until_its_last_step():
    """Below ``vae_warmup_steps`` only the VAE's own terms have a gradient; from that step on the
    head gets one too (the zero-initialised head: its output layer is the first to move)."""
    model = TPP(tiny_cfg(vae_warmup_steps=3), rngs=nnx.Rngs(0))
    graphdef, template, rest = nnx.split(model, nnx.Param, ...)
    bind = ModelBinder(graphdef, template, rest)
    params, batch = nnx.to_pure_dict(template), make_batch()
    grad = jax.jit(lambda p, s: jax.grad(lambda q: bind(q).loss(batch, jax.random.key(0), s)[0])(p))
    for step, joint in ((0, False), (2, False), (3, True)):
        g = grad(params, jnp.asarray(step))
        assert _norm(g["vae"]) > 0
        assert (_norm(g["head"]) > 0) == joint, step
    with pytest.raises(ValueError, match="vae_warmup_steps must be >= 0"):
        tiny_cfg(vae_warmup_steps=-1)


def test_vae_remat_changes_neither_the_values_nor_the_gradients():
    """``vae.remat`` (per-frame remat with a tied backward pass, layers.scan_frames) is a
    memory schedule, not a different model: the history encoding and the pixel-residual
    prediction (both decodes in one call) and their gradients match the plain call."""
    batch = make_batch(seed=7)
    hist = batch["tactile_history"]
    out = []
    for remat in (False, True):
        cfg = tiny_cfg()
        cfg.vae.remat = remat
        graphdef, params, rest = nnx.split(TPP(cfg, rngs=nnx.Rngs(4)), nnx.Param, ...)

        def f(p, graphdef=graphdef, rest=rest):
            m = nnx.merge(graphdef, p, rest)
            mean, logvar = m._encode_frames(hist)
            z_cur = mean[:, 3:4]
            pred = m.decode_prediction(mean[:, 1:3] + 0.1, z_cur, hist[:, 3:4])
            value = jnp.sum(jnp.sin(pred)) + jnp.sum(mean**2) + jnp.sum(jnp.cos(logvar))
            return value, pred

        out.append(jax.jit(jax.value_and_grad(f, has_aux=True))(params))
    ((va, pa), ga), ((vb, pb), gb) = out
    assert pb.shape == (3, 2, 20, 20, 3)
    np.testing.assert_allclose(va, vb, rtol=1e-5)
    np.testing.assert_allclose(pa, pb, rtol=1e-5, atol=1e-5)
    leaves_a, leaves_b = jax.tree.leaves(ga["vae"]), jax.tree.leaves(gb["vae"])
    assert len(leaves_a) == len(leaves_b)
    # atol: float32 rounding of large sums in another order, on the scale of the largest
    # gradient; the decoder's output bias cancels in D(z_future) - D(z_current), so its exact
    # gradient is zero and what both compute is that rounding noise
    scale = max(np.abs(u).max() for u in leaves_a)
    for u, v in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-3, atol=3e-5 * scale)
    assert all(np.abs(v).max() > 1e-3 * scale for v in jax.tree.leaves(gb["vae"]["encoder"]))
