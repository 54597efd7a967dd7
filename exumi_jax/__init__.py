"""exumi_jax: tactile robot learning with the exUMI hand-held gripper."""

from exumi_jax.xla_flags import apply_cpu_defaults

__version__ = "0.1.0"

apply_cpu_defaults()
