"""The kernels behind the paper-size train step, with and without exumi_jax's XLA:CPU flags.

    python benchmarks/xla_cpu_kernels.py

Runs the same measurements twice in fresh processes: once with ``EXUMI_XLA_DEFAULTS=0`` (XLA's
own defaults) and once with :data:`exumi_jax.xla_flags.CPU_DEFAULTS`, and prints both side by
side: 3 x 3 convolution forward / input gradient / weight gradient at the VAE's 224 x 224 x 128
level, one VAE ResBlock forward + backward, the temporaries of a checkpointed ResBlock chain,
the decoder's last upsampling conv and the whole paper decoder (resize + 3 x 3 conv vs the
phase-split 2 x 2 conv of ``models.vae.upsample_conv``) and the attention core at the decoder's 1,591 tokens (flax's
einsum layout vs heads first).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _time(f, *args, n: int = 3) -> float:
    import jax

    jax.block_until_ready(f(*args))
    best = float("inf")
    for _ in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _resize_conv(conv, h):
    """The decoder's upsampling as it was: 2x nearest resize, then the 3 x 3 conv."""
    import jax

    b, hh, ww, c = h.shape
    return conv(jax.image.resize(h, (b, 2 * hh, 2 * ww, c), "nearest"))


def child() -> dict:
    import jax
    import jax.numpy as jnp
    from flax import nnx

    import exumi_jax  # noqa: F401  (applies the flags unless EXUMI_XLA_DEFAULTS=0)
    import exumi_jax.models.vae as vae_mod
    from exumi_jax.models.layers import heads_first_attention
    from exumi_jax.models.vae import VAE, ResBlock, VAEConfig, upsample_conv

    phase_conv = upsample_conv

    out: dict = {}
    x = jax.random.normal(jax.random.key(0), (1, 224, 224, 128))
    w = 0.01 * jax.random.normal(jax.random.key(1), (3, 3, 128, 128))
    dn = ("NHWC", "HWIO", "NHWC")

    def conv(x, w):
        return jax.lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=dn)

    dy = jnp.ones_like(x)
    gflop = 2 * 224 * 224 * 128 * 128 * 9 / 1e9
    fx = jax.jit(lambda x, w, dy: jax.vjp(lambda x: conv(x, w), x)[1](dy)[0])
    fw = jax.jit(lambda x, w, dy: jax.vjp(lambda w: conv(x, w), w)[1](dy)[0])
    out["conv_fwd_gflops"] = gflop / _time(jax.jit(conv), x, w)
    out["conv_dx_gflops"] = gflop / _time(fx, x, w, dy)
    out["conv_dw_gflops"] = gflop / _time(fw, x, w, dy)

    graph, params = nnx.split(ResBlock(128, 128, rngs=nnx.Rngs(0)))
    grad = jax.jit(jax.grad(lambda p, x: jnp.mean(nnx.merge(graph, p)(x) ** 2), argnums=(0, 1)))
    out["resblock_fwd_bwd_ms"] = 1e3 * _time(grad, params, x)

    def chain(p, x, remat):
        for blk in nnx.merge(graph4, p):
            x = jax.checkpoint(blk)(x) if remat else blk(x)
        return jnp.mean(x**2)

    graph4, params4 = nnx.split(nnx.List([ResBlock(64, 64, rngs=nnx.Rngs(i)) for i in range(4)]))
    small = jnp.ones((2, 96, 96, 64))
    for remat in (False, True):
        g = jax.jit(jax.grad(lambda p, x, r=remat: chain(p, x, r)))
        mem = g.lower(params4, small).compile().memory_analysis().temp_size_in_bytes
        out[f"chain_temp_mb_remat_{remat}"] = mem / 1e6

    # the decoder's last upsampling (112 -> 224, 128 channels): resize then 3 x 3 conv, or the
    # same function as one 2 x 2 conv per output phase at 112 x 112 (models.vae.upsample_conv)
    up_graph, up_params = nnx.split(nnx.Conv(128, 128, (3, 3), rngs=nnx.Rngs(0)))
    low = jax.random.normal(jax.random.key(3), (1, 112, 112, 128))
    for name, fn in (("resize_conv", _resize_conv), ("phase_conv", upsample_conv)):
        g = jax.jit(
            jax.grad(lambda p, h, f=fn: jnp.mean(f(nnx.merge(up_graph, p), h) ** 2), argnums=(0, 1))
        )
        out[f"upsample_224_{name}_fwd_bwd_ms"] = 1e3 * _time(g, up_params, low)
    # the whole paper VAE decoder (one frame, 14 x 14 x 16 -> 224 x 224 x 3) with either
    dec_graph, dec_params = nnx.split(
        VAE(
            VAEConfig(base_channels=128, channel_mult=[1, 1, 2, 2, 4], latent_channels=16),
            rngs=nnx.Rngs(0),
        ).decoder
    )
    z = jax.random.normal(jax.random.key(4), (1, 14, 14, 16))
    for name, fn in (("resize_conv", _resize_conv), ("phase_conv", vae_mod.upsample_conv)):
        vae_mod.upsample_conv = fn  # what Decoder.__call__ calls
        g = jax.jit(jax.grad(lambda p, z: jnp.mean(nnx.merge(dec_graph, p)(z) ** 2)))
        out[f"paper_decoder_{name}_fwd_bwd_ms"] = 1e3 * _time(g, dec_params, z)
    vae_mod.upsample_conv = phase_conv

    q, k, v = (jax.random.normal(jax.random.key(i), (1, 1591, 12, 64)) for i in range(3))
    for name, fn in (("flax", nnx.dot_product_attention), ("heads_first", heads_first_attention)):
        g = jax.jit(jax.grad(lambda q, k, v, f=fn: jnp.sum(f(q, k, v) ** 2), argnums=(0, 1, 2)))
        out[f"attention_{name}_fwd_bwd_ms"] = 1e3 * _time(g, q, k, v)
    out["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    return out


def main() -> None:
    if "--child" in sys.argv:
        print("RESULT " + json.dumps(child()))
        return
    rows = {}
    for label, flag in (("XLA defaults", "0"), ("exumi_jax flags", "1")):
        env = dict(os.environ, EXUMI_XLA_DEFAULTS=flag, PYTHONPATH=str(ROOT))
        env.pop("XLA_FLAGS", None)
        res = subprocess.run(
            [sys.executable, __file__, "--child"], capture_output=True, text=True, env=env
        )
        line = [s for s in res.stdout.splitlines() if s.startswith("RESULT ")]
        if not line:
            sys.exit(f"{label} run failed:\n{res.stderr[-2000:]}")
        rows[label] = json.loads(line[0][7:])
    keys = [k for k in rows["XLA defaults"] if k != "xla_flags"]
    print(f"{'':38s}" + "".join(f"{label:>18s}" for label in rows))
    for k in keys:
        print(f"{k:38s}" + "".join(f"{rows[label][k]:18.1f}" for label in rows))
    print("flags:", rows["exumi_jax flags"]["xla_flags"])


if __name__ == "__main__":
    main()
