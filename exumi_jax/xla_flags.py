"""XLA:CPU defaults for training on a workstation CPU, added to ``XLA_FLAGS`` on import.

Chosen for ``model=paper`` on a 2-core CPU (``benchmarks/train_step.py`` and
``benchmarks/xla_memory.py`` measure them; see ``docs/performance.md``):

- ``xla_cpu_enable_concurrency_optimized_scheduler=false``: XLA:CPU's default scheduler orders
  operations for concurrency, which keeps rematerialised activations alive as long as stored
  ones, so ``jax.checkpoint`` saved no memory at all; the memory-minimising scheduler lets the
  per-frame VAE checkpoints work. Since the VAE's and the transformer stacks' remat fix their
  backward pass's order by data dependencies (``models/layers.py``), it matters less, but it
  still lowers the paper step's temporaries.
- ``xla_cpu_experimental_ynn_fusion_type=`` (empty: no YNNPACK fusions): YNNPACK runs a 3 x 3
  convolution's weight gradient slower than Eigen (``benchmarks/xla_cpu_kernels.py``; forward
  and input gradient are equal), so a VAE ResBlock's forward + backward is faster without it.

Flags already in ``XLA_FLAGS`` win, and nothing is added when ``EXUMI_XLA_DEFAULTS=0`` or for a
jaxlib other than the pinned minor version (unknown XLA flags abort the process). XLA reads the
variable when the first backend starts, so this must run before the first computation, which
importing ``exumi_jax`` does.
"""

from __future__ import annotations

import os
from importlib import metadata

__all__ = ["CPU_DEFAULTS", "ONE_CORE", "apply_cpu_defaults", "add_flags", "pinned_jaxlib"]

CPU_DEFAULTS = {
    "xla_cpu_enable_concurrency_optimized_scheduler": "false",
    "xla_cpu_experimental_ynn_fusion_type": "",
}
# for a process pinned to one core beside others (``experiments.sweep parallel=2``): Eigen's
# multi-threaded kernels only add synchronisation there, so two such tiny-TPP processes train
# faster together than one process on both cores
ONE_CORE = {"xla_cpu_multi_thread_eigen": "false"}
_JAXLIB_MINOR = "0.10."


def apply_cpu_defaults(environ: dict | None = None) -> list[str]:
    """Add the missing :data:`CPU_DEFAULTS` to ``XLA_FLAGS``; returns the flags it added."""
    env = os.environ if environ is None else environ
    if env.get("EXUMI_XLA_DEFAULTS", "1") == "0" or not pinned_jaxlib():
        return []
    return add_flags(CPU_DEFAULTS, env)


def pinned_jaxlib() -> bool:
    """Whether the installed jaxlib is the pinned minor version, whose XLA knows these flags."""
    try:
        return metadata.version("jaxlib").startswith(_JAXLIB_MINOR)
    except metadata.PackageNotFoundError:
        return False


def add_flags(flags: dict[str, str], environ: dict | None = None) -> list[str]:
    """Add those of ``flags`` that ``XLA_FLAGS`` does not set yet; returns the flags it added.
    Only takes effect before the first computation of the process."""
    env = os.environ if environ is None else environ
    current = env.get("XLA_FLAGS", "")
    added = [f"--{name}={value}" for name, value in flags.items() if f"--{name}=" not in current]
    if added:
        env["XLA_FLAGS"] = " ".join([current, *added]).strip()
    return added
