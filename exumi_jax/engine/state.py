"""Train state as a plain pytree, the optimizer, and EMA.

The state is ``{"step", "params", "opt_state", "ema", "rng"}``: params and EMA are pure dicts
of the nnx parameter state (what orbax saves), ``rng`` the raw key data of the run's base key.
Per-step randomness is ``fold_in(base_key, step)``, so a resumed run draws exactly the keys the
uninterrupted run would.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import optax
from flax import nnx

__all__ = [
    "frozen",
    "OptimConfig",
    "lr_schedule",
    "make_optimizer",
    "init_state",
    "new_state",
    "state_shapes",
    "param_labels",
    "ema_update",
    "step_key",
    "set_running_stats",
    "scale_by_adam_stored_mu",
]


@dataclass
class OptimConfig:
    """AdamW with linear warmup + cosine decay and global-norm clipping.

    These defaults are the pretraining defaults: :class:`~exumi_jax.pretraining.config.TrainerConfig`
    extends this class (``trainer.lr`` etc. on the command line), so each value lives here only.
    """

    _where: ClassVar[str] = ""  # key prefix in error messages ("trainer." in TrainerConfig)

    lr: float = 1e-3
    warmup_steps: int = 50
    max_steps: int = 1000
    weight_decay: float = 0.05
    grad_clip: float = 1.0
    train_vae: bool = True
    adam_mu_dtype: str = "float32"  # Adam's first moment; "bfloat16" saves 2 bytes per parameter

    def __post_init__(self) -> None:
        w, p = self._where, []
        if self.adam_mu_dtype not in ("float32", "bfloat16"):
            p.append(f"{w}adam_mu_dtype must be float32 or bfloat16, got {self.adam_mu_dtype!r}")
        if not self.lr > 0:
            p.append(f"{w}lr must be > 0, got {self.lr}")
        for key in ("warmup_steps", "max_steps"):
            if getattr(self, key) < 0:
                p.append(f"{w}{key} must be >= 0, got {getattr(self, key)}")
        if self.weight_decay < 0:
            p.append(f"{w}weight_decay must be >= 0, got {self.weight_decay}")
        if not self.grad_clip > 0:
            p.append(f"{w}grad_clip must be > 0, got {self.grad_clip}")
        if p:
            raise ValueError("; ".join(p))


RUNNING = "running"  # the top-level module of statistics set by the train step, not by Adam


def frozen(model: Any) -> tuple[str, ...]:
    """The model's top-level modules that its train step, not the optimizer, sets (its
    ``frozen_modules``, e.g. BYOL's target network)."""
    return tuple(getattr(model, "frozen_modules", ()))


def param_labels(params: Any, train_vae: bool = True, frozen_modules: tuple[str, ...] = ()) -> Any:
    """``"train"`` or ``"frozen"`` per parameter (same tree as params): the running statistics
    are always frozen (``set_running_stats`` writes them), the VAE when ``train_vae`` is off,
    and the top-level modules named in ``frozen_modules`` (a model's own, e.g. BYOL's target,
    which its train step sets)."""

    def label(path, _):
        first = path[0]
        name = getattr(first, "key", getattr(first, "name", str(first)))
        frozen = name in (RUNNING, *frozen_modules) or (name == "vae" and not train_vae)
        return "frozen" if frozen else "train"

    return jax.tree_util.tree_map_with_path(label, params)


def lr_schedule(cfg: OptimConfig) -> optax.Schedule:
    """Linear warmup to ``lr`` then cosine decay to 5 % of it at ``max_steps``."""
    return optax.warmup_cosine_decay_schedule(
        0.0,
        cfg.lr,
        max(cfg.warmup_steps, 1),
        max(cfg.max_steps, cfg.warmup_steps + 1),
        end_value=cfg.lr * 0.05,
    )


def make_optimizer(
    cfg: OptimConfig, params: Any, frozen_modules: tuple[str, ...] = ()
) -> optax.GradientTransformation:
    """Clipped AdamW on the trainable parameters; frozen ones (see :func:`param_labels`) get
    exactly zero updates (a frozen VAE's weights stay bit-identical, and the clip sees only
    trainable gradients)."""
    if cfg.adam_mu_dtype == "bfloat16":  # optax.adamw's chain, Adam's first moment in bf16
        adam = optax.chain(
            scale_by_adam_stored_mu(jnp.bfloat16),
            optax.add_decayed_weights(cfg.weight_decay),
            optax.scale_by_learning_rate(lr_schedule(cfg)),
        )
    else:
        adam = optax.adamw(lr_schedule(cfg), weight_decay=cfg.weight_decay)
    adamw = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), adam)
    return optax.multi_transform(
        {"train": adamw, "frozen": optax.set_to_zero()},
        param_labels(params, cfg.train_vae, frozen_modules),
    )


def scale_by_adam_stored_mu(
    mu_dtype, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8
) -> optax.GradientTransformation:
    """``optax.scale_by_adam(b1, b2, eps, mu_dtype=mu_dtype)`` (the same state, so the same
    checkpoints), except that the step's update uses the first moment as stored, rounded to
    ``mu_dtype``, where optax uses it before rounding (the next step sees the rounded one in
    both).

    Why: optax's form gives the new first moment two consumers of different dtypes (the
    rounded copy kept and the f32 update). XLA:CPU then computes it in both, materialises the
    clipped gradient for them and copies the old moment for the later one; its scheduler ran
    those for all parameters ~1,000 instructions before the updates, and the paper step's
    temporaries grew 1.54 -> 2.39 GB (``benchmarks/xla_memory.py --mu-dtype bfloat16``),
    more than a bf16 moment saves. Here each parameter's update is one chain."""

    def init_fn(params):
        return optax.ScaleByAdamState(
            count=jnp.zeros([], jnp.int32),
            mu=optax.tree.zeros_like(params, dtype=mu_dtype),
            nu=optax.tree.zeros_like(params),
        )

    def update_fn(updates, state, params=None):
        del params
        count = optax.safe_increment(state.count)
        c1 = 1.0 - b1 ** count.astype(jnp.float32)
        c2 = 1.0 - b2 ** count.astype(jnp.float32)

        def one(g, m, v):
            m = (b1 * m.astype(g.dtype) + (1.0 - b1) * g).astype(mu_dtype)
            v = b2 * v + (1.0 - b2) * jnp.square(g)
            u = (m.astype(g.dtype) / c1) / (jnp.sqrt(v / c2) + eps)
            return u, m, v

        out = jax.tree.map(one, updates, state.mu, state.nu)
        pick = [jax.tree.map(lambda _, o, i=i: o[i], updates, out) for i in range(3)]
        return pick[0], optax.ScaleByAdamState(count=count, mu=pick[1], nu=pick[2])

    return optax.GradientTransformation(init_fn, update_fn)


def set_running_stats(params: dict, metrics: dict) -> tuple[dict, dict]:
    """Write each ``running/<name>`` metric into ``params["running"][name]``; returns the new
    params and the metrics without those entries."""
    prefix = RUNNING + "/"
    new = {k[len(prefix) :]: v for k, v in metrics.items() if k.startswith(prefix)}
    if not new:
        return params, metrics
    if RUNNING not in params or set(new) != set(params[RUNNING]):
        raise KeyError(f"running statistics {sorted(new)} do not match the model's")
    params = dict(
        params, **{RUNNING: {k: new[k].astype(v.dtype) for k, v in params[RUNNING].items()}}
    )
    return params, {k: v for k, v in metrics.items() if not k.startswith(prefix)}


def new_state(params: Any, tx: optax.GradientTransformation, seed: int) -> dict:
    """The train state at step 0 for the pure parameter dict ``params`` (the EMA a copy)."""
    return {
        "step": jnp.zeros((), jnp.int32),
        "params": params,
        "opt_state": tx.init(params),
        "ema": jax.tree.map(jnp.copy, params),
        "rng": jax.random.key_data(jax.random.key(seed)),
    }


def init_state(
    model: nnx.Module, tx: optax.GradientTransformation, seed: int
) -> tuple[nnx.GraphDef, Any, dict]:
    """``(graphdef, non-param state, train state)`` for a freshly built model."""
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    return graphdef, rest, new_state(nnx.to_pure_dict(params), tx, seed)


def state_shapes(params: Any, tx: optax.GradientTransformation, sharding: Any = None) -> dict:
    """The train state's ``jax.ShapeDtypeStruct`` s (with ``sharding``), allocating nothing:
    what a step is compiled for, and an orbax restore's target."""
    shapes = jax.eval_shape(lambda p: new_state(p, tx, 0), params)
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding), shapes)


def ema_update(ema: Any, params: Any, decay: float, step: jax.Array | int | None = None) -> Any:
    """EMA of the weights. With ``step``, the decay warms up as ``min(decay, (1 + s) / (10 + s))``
    so that a short run's EMA is not dominated by the initial weights."""
    if step is not None:
        decay = jnp.minimum(decay, (1.0 + step) / (10.0 + step))
    # e + (1 - d) (p - e), not d e + (1 - d) p: the same average, but exactly e where p == e,
    # so a frozen parameter's EMA stays bit-identical to it (d e + (1 - d) e may round)
    return jax.tree.map(lambda e, p: e + (1.0 - decay) * (p - e), ema, params)


def step_key(state: dict) -> jax.Array:
    return jax.random.fold_in(jax.random.wrap_key_data(state["rng"]), state["step"])
