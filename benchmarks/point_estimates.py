"""Which point estimate of a trained TPP's future frames scores best? On the run's fixed
validation chunks: DDIM from the noise's mean in 1, 2, 4 and 10 steps (``val/mse`` uses
``trainer.eval_point_steps``), one random sample, and the mean of 2, 4 and 8 samples, each
beside persistence.

    python benchmarks/point_estimates.py runs/pretrain_tpp_tiny_full
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from exumi_jax.data.pipeline import ChunkSource
from exumi_jax.engine.step import ModelBinder, make_predict
from exumi_jax.pretraining import load_run
from exumi_jax.pretraining.evaluation import persistence
from exumi_jax.sim.default_dataset import resolve_dataset


def main(run_dir: str, samples: int = 8, sample_steps: int = 4) -> dict[str, float]:
    model, _, cfg = load_run(run_dir)
    pipe = replace(
        cfg.pipeline, resolution=cfg.model.resolution, rgb_resolution=cfg.model.rgb_resolution
    )
    source = ChunkSource(resolve_dataset(cfg.data, progress=False), pipe, cfg.trainer.seed)
    graphdef, template, rest = nnx.split(model, nnx.Param, ...)
    bind, params = ModelBinder(graphdef, template, rest), nnx.to_pure_dict(template)
    point = {steps: make_predict(bind, steps, temperature=0.0) for steps in (1, 2, 4, 10)}
    sample = make_predict(bind, sample_steps)
    key = jax.random.key(0)
    sums: dict[str, float] = {}
    n, t0 = 0, time.perf_counter()
    for host in source.loader("val", min(cfg.trainer.batch_size, 16)):
        batch = {k: jnp.asarray(host[k]) for k in model.batch_keys}
        true = np.asarray(host["tactile_future"], np.float64)
        keep = np.asarray(host.get("valid", np.ones(len(true), bool)), bool)

        def se(pred, true=true, keep=keep):
            return float(np.square(np.asarray(pred) - true)[keep].mean(axis=(1, 2, 3, 4)).sum())

        errors = {"persistence": se(persistence(np.asarray(host["tactile_history"])))}
        for steps in point:
            errors[f"point, {steps} DDIM steps"] = se(point[steps](params, batch, key))
        draws = [
            np.asarray(sample(params, batch, jax.random.fold_in(key, j))) for j in range(samples)
        ]
        errors["one sample"] = se(draws[0])
        for k in (2, 4, 8):
            if k <= samples:
                errors[f"mean of {k} samples"] = se(np.mean(draws[:k], axis=0))
        for name, v in errors.items():
            sums[name] = sums.get(name, 0.0) + v
        n += int(keep.sum())
    print(f"{run_dir}: {n} validation chunks ({time.perf_counter() - t0:.0f} s)")
    for name, v in sums.items():
        print(f"{name:24s} {v / n:.5f}  {v / sums['persistence']:.3f}x persistence")
    return {name: v / n for name, v in sums.items()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--sample-steps", type=int, default=4, help="DDIM steps of a sample")
    args = parser.parse_args()
    main(args.run_dir, args.samples, args.sample_steps)
