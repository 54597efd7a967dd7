"""exumi_jax: tactile robot learning with the exUMI hand-held gripper."""

__version__ = "0.1.0"
