"""Compile time of random draws: jax.random on the real shape vs exumi_jax.models.prng (drawn
flat, the same values), and the time to build the tiny TPP (its initialisers).

    python benchmarks/prng_compile.py

XLA:CPU compiles the partitionable threefry of a rank-3+ shape far slower than the same number
of values in one dimension; this prints both, their ratio, and checks the values are equal.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import yaml
from flax import nnx

from exumi_jax.cli import CONFIG_DIR, to_dataclass
from exumi_jax.models import prng
from exumi_jax.models.tpp import TPP
from exumi_jax.pretraining.config import PretrainConfig, tpp_config

SHAPES = [(3, 3, 8, 16), (3, 3, 16, 16), (16, 4, 8, 8, 3), (72, 16)]


def compile_s(fn, *args) -> float:
    t0 = time.perf_counter()
    jax.jit(fn).lower(*args).compile()
    return time.perf_counter() - t0


def main() -> None:
    key = jax.random.key(0)
    print(f"jax {jax.__version__}, threefry partitionable {jax.config.jax_threefry_partitionable}")
    print(f"{'shape':>18} {'jax.random s':>13} {'prng s':>8} {'ratio':>6}  same values")
    for shape in SHAPES:
        x = jnp.zeros(shape)
        a = compile_s(lambda k, x: x + jax.random.normal(k, x.shape), key, x)
        b = compile_s(lambda k, x: x + prng.normal(k, x.shape), key, x)
        same = np.array_equal(jax.random.normal(key, shape), prng.normal(key, shape))
        print(f"{str(shape):>18} {a:13.2f} {b:8.2f} {a / b:6.1f}  {same}")
    kernel = (3, 3, 8, 16)
    lecun = nnx.initializers.lecun_normal()
    a = compile_s(lambda k: lecun(k, kernel), key)
    b = compile_s(lambda k: prng.conv_kernel_init(k, kernel), key)
    print(f"conv kernel init {kernel}: lecun_normal {a:.2f} s, prng.conv_kernel_init {b:.2f} s, "
          f"{a / b:.1f}x, {math.prod(kernel)} values")  # fmt: skip
    model = yaml.safe_load((CONFIG_DIR / "model" / "tiny.yaml").read_text())
    cfg = to_dataclass({"model": model}, PretrainConfig)
    t0 = time.perf_counter()
    jax.block_until_ready(nnx.state(TPP(tpp_config(cfg), rngs=nnx.Rngs(0))))
    print(f"build model=tiny TPP (eager initialisers, cold): {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
