"""Training: train state, jitted steps, checkpoints, the pretraining loop, loading a run.

``from exumi_jax.training import load_run`` (see :mod:`exumi_jax.training.model`).
"""

__all__ = ["load_run"]


def __getattr__(name: str):
    # lazy: importing one training module must not import them all
    if name == "load_run":
        from exumi_jax.training.model import load_run

        return load_run
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
