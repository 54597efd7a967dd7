"""Data parallelism: one train step on 4 (fake CPU) devices equals the same step on one.

In its own file so that the test runner can place it beside test_training.py's runs."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from helpers import TINY_MODEL, tiny_train_data

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_train_data(tmp_path_factory.mktemp("dp") / "tiny.zarr")


def test_one_step_on_four_devices_equals_one_device(data, tmp_path):
    script = textwrap.dedent(f"""
        import numpy as np, jax, optax
        from flax import nnx
        from exumi_jax.cli import to_dataclass
        from exumi_jax.data.pipeline import chunk_dataset
        from exumi_jax.pretraining.config import PretrainConfig
        from exumi_jax.pretraining.model import build_model
        from exumi_jax.engine.state import init_state
        from exumi_jax.engine.step import ModelBinder, make_mesh, make_train_step, replicate, shard_batch
        assert len(jax.devices()) == 4
        cfg = to_dataclass({{"data": {{"path": {str(data)!r}}}, "model": {TINY_MODEL!r}}}, PretrainConfig)
        ds = chunk_dataset({str(data)!r}, seed=0, resolution=16, rgb_resolution=16, samples_per_epoch=4)
        batch = {{k: np.stack([ds[i][k] for i in range(4)]) for k in ds[0]}}
        out = []
        for n in (1, 4):
            model = build_model(cfg)
            _, template, _ = nnx.split(model, nnx.Param, ...)
            # plain SGD: updates are linear in the gradients, so parameter equality is well posed
            # (Adam's g / sqrt(v) turns a 1e-12 difference in a near-zero gradient into +-lr)
            tx = optax.sgd(1e-2)
            graphdef, rest, state = init_state(model, tx, 0)
            step = make_train_step(ModelBinder(graphdef, template, rest), tx, 0.9)
            mesh = make_mesh(n)
            state = replicate(state, mesh)
            before = jax.device_get(state["params"])
            state, m = step(state, shard_batch(batch, mesh))
            moved = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(jax.device_get(state["params"])))]
            assert sum(moved) > len(moved) // 2, "the step must actually update the parameters"
            out.append((float(m["loss"]), jax.device_get(state["params"])))
        (l1, p1), (l4, p4) = out
        assert abs(l1 - l4) < 1e-5 * max(1, abs(l1)), (l1, l4)
        for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p4)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
        print("EQUAL", l1, l4)
    """)
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", PYTHONPATH=str(ROOT)
    )
    res = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "EQUAL" in res.stdout
