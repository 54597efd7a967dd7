"""The pretraining trainer (TPP, or the BYOL baseline): its config, model building and loading,
the methods' differences, the validation metrics and the training job.

``from exumi_jax.pretraining import load_run`` (see :mod:`exumi_jax.pretraining.model`).
"""

__all__ = ["load_run"]


def __getattr__(name: str):
    # lazy: importing one training module must not import them all
    if name == "load_run":
        from exumi_jax.pretraining.model import load_run

        return load_run
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
