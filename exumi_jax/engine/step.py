"""Pure, jitted step functions: train step (donated state), eval loss and DDIM prediction.

Data parallel with ``jax.sharding``: a 1-D mesh over a ``data`` axis; parameters, optimizer
state and EMA are replicated, the batch is sharded along its leading axis. XLA inserts the
gradient all-reduce, so one step on N devices equals one step on 1 device for the same batch.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from exumi_jax.batch import TPP_KEYS
from exumi_jax.engine.distributed import global_batch
from exumi_jax.engine.state import ema_update, set_running_stats, step_key

__all__ = [
    "ModelBinder",
    "make_mesh",
    "shard_batch",
    "replicate",
    "replicated",
    "make_train_step",
    "make_predict",
]


class ModelBinder:
    """Rebuilds the nnx model from a pure parameter dict inside a traced function."""

    def __init__(self, graphdef: nnx.GraphDef, template: nnx.State, rest: nnx.State):
        self.graphdef, self.template, self.rest = graphdef, template, rest

    @classmethod
    def of(cls, model: nnx.Module) -> tuple[ModelBinder, Any]:
        """``(binder, pure parameter dict)`` of a freshly built model. The binder keeps the
        parameters' shapes only: holding the arrays would keep the initial parameters allocated
        for a whole run once a resume replaces them (paper size: 0.96 GB)."""
        graphdef, template, rest = nnx.split(model, nnx.Param, ...)
        params = nnx.to_pure_dict(template)
        shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), template)
        return cls(graphdef, shapes, rest), params

    def __call__(self, params: Any) -> nnx.Module:
        state = jax.tree.map(lambda a: a, self.template)
        nnx.replace_by_pure_dict(state, params)
        return nnx.merge(self.graphdef, state, self.rest)


def make_mesh(num_devices: int | None = None) -> Mesh:
    devices = jax.devices()[: num_devices or len(jax.devices())]
    return Mesh(np.asarray(devices), ("data",))


def replicated(mesh: Mesh) -> NamedSharding:
    """The sharding of the parameters, optimizer state and EMA: a full copy on every device."""
    return NamedSharding(mesh, P())


def replicate(tree: Any, mesh: Mesh) -> Any:
    """``tree`` replicated on every device of ``mesh`` (of every process: each passes the same
    values, as after the same seeded init or the same checkpoint)."""
    sharding = replicated(mesh)
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def one(x):
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree.map(one, tree)


def shard_batch(
    batch: dict[str, np.ndarray], mesh: Mesh, keys: Sequence[str] = TPP_KEYS
) -> dict[str, jax.Array]:
    """The model's inputs (``keys``: its ``batch_keys``) of this process's host batch, as global
    arrays sharded over the ``data`` axis (every process's rows, in process order; the local
    batch % local devices == 0); the pipeline's bookkeeping keys stay on the host."""
    n = len(mesh.local_devices)
    sharding = NamedSharding(mesh, P("data"))
    out = {}
    for k in keys:
        v = np.asarray(batch[k])
        if v.shape[0] % n:
            raise ValueError(f"batch size {v.shape[0]} is not divisible by {n} devices")
        out[k] = global_batch(v, sharding)
    return out


def _cast(batch: dict[str, jax.Array], dtype) -> dict[str, jax.Array]:
    return {
        k: (v.astype(dtype) if jnp.issubdtype(v.dtype, jnp.floating) else v)
        for k, v in batch.items()
    }


def make_train_step(
    bind: ModelBinder,
    tx: optax.GradientTransformation,
    ema_decay: float,
    compute_dtype=jnp.float32,
    post_update: Callable[[dict], dict] | None = None,
) -> Callable[[dict, dict], tuple[dict, dict]]:
    """``(state, batch) -> (state, metrics)`` under ``jax.jit`` with the state donated.
    ``post_update(params) -> params`` runs after the optimizer's update (BYOL's target EMA)."""

    def loss_fn(params, batch, key, step):
        model = bind(params)
        return model.loss(_cast(batch, compute_dtype), key, step)

    def train_step(state, batch):
        key = step_key(state)
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state["params"], batch, key, state["step"]
        )
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        params, metrics = set_running_stats(params, metrics)
        if post_update is not None:
            params = post_update(params)
        metrics = dict(metrics, grad_norm=optax.global_norm(grads))
        new = {
            "step": state["step"] + 1,
            "params": params,
            "opt_state": opt_state,
            "ema": ema_update(state["ema"], params, ema_decay, state["step"]),
            "rng": state["rng"],
        }
        return new, metrics

    return jax.jit(train_step, donate_argnums=(0,))


def make_predict(
    bind: ModelBinder, steps: int, temperature: float = 1.0
) -> Callable[[Any, dict, jax.Array], jax.Array]:
    """``(params, batch, key) -> future frames (B, 4, H, W, 3)`` with DDIM in ``steps`` steps
    from noise of ``temperature`` (0: the point prediction; in 1 step, the v head's estimate of
    the conditional mean, see ``pretraining/evaluation.py``)."""

    def predict(params, batch, key):
        return bind(params).predict(batch, key, steps, temperature)

    return jax.jit(predict)
