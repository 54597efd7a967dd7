"""Does TPP learn? On data whose future is a deterministic function of the history and the
actions (a disc that the actions press into the pad), train a tiny model for ``--steps`` steps and
print its point-prediction MSE beside persistence and shuffled actions (issue #13).

    python benchmarks/tpp_disc.py --steps 300 --recon-weight 1000

Issue #13 asks for this as a test: at the default ``recon_weight`` 1 the model ties with
persistence after 300 steps; at 1000 it measured 0.49x persistence, shuffled actions 2.6x worse.
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from exumi_jax.models.diffusion import DiffusionConfig
from exumi_jax.models.fusion import FusionConfig
from exumi_jax.models.tpp import TPP, TPPConfig
from exumi_jax.models.vae import VAEConfig
from exumi_jax.training.evaluation import evaluate_predictions
from exumi_jax.training.state import OptimConfig, init_state, make_optimizer
from exumi_jax.training.step import ModelBinder, make_predict, make_train_step

RES, A = 16, 8  # 16 x 16 tactile frames; 8 action steps, 2 per frame over the 4 future frames
STEPS = 300


def disc_batch(rng: np.random.Generator, b: int) -> dict[str, np.ndarray]:
    """A pad pressed by a disc of radius 4 px at a random place. History: 4 frames at a
    random pressure; the actions (dim 2: pressing, per action step) press or release, and the
    4 future frames show the disc at the pressure the actions reached: a deterministic function
    of the last history frame and the actions."""
    yy, xx = np.mgrid[0:RES, 0:RES].astype(np.float32)
    centre = rng.uniform(5, RES - 5, size=(b, 2)).astype(np.float32)
    d = np.sqrt(
        (xx[None] - centre[:, 0, None, None]) ** 2 + (yy[None] - centre[:, 1, None, None]) ** 2
    )
    disc = np.clip(4.5 - d, 0.0, 1.0)  # (b, H, W)

    def frame(pressure):  # (b,) in [0, 1] -> (b, H, W, 3)
        contact = pressure[:, None, None] * disc
        return np.stack([0.5 + 0.0 * contact, contact, 0.5 * contact], axis=-1)

    p0 = rng.uniform(0.2, 0.8, size=b).astype(np.float32)
    press = rng.uniform(-0.1, 0.1, size=(b, A)).astype(np.float32)  # per action step
    pressure = np.clip(p0[:, None] + np.cumsum(press, axis=1), 0.0, 1.0)  # (b, A)
    hist = np.stack([frame(p0)] * 4, axis=1)
    fut = np.stack([frame(pressure[:, 2 * k + 1]) for k in range(4)], axis=1)
    actions = np.zeros((b, A, 10), np.float32)
    actions[..., 2] = press / 0.058  # unit variance, as the pipeline's normaliser gives
    return {
        "tactile_history": hist.astype(np.float32),
        "tactile_future": fut.astype(np.float32),
        "actions": actions,
        "rgb": np.zeros((b, 8, 8, 3), np.float32),
        "frame_indices": np.tile(np.arange(8, dtype=np.int32), (b, 1)),
    }


def main(steps: int = STEPS, recon_weight: float = 1.0) -> dict:
    cfg = TPPConfig(
        resolution=RES,
        rgb_resolution=8,
        num_actions=A,
        vae=VAEConfig(base_channels=8, channel_mult=[1, 2], latent_channels=4),
        fusion=FusionConfig(width=32, depth=2, decoder_depth=1, heads=2, patch_size=2),
        diffusion=DiffusionConfig(width=64, depth=2, sample_steps=8),
        rgb_width=4,
        use_rgb=False,
        recon_weight=recon_weight,
    )
    model = TPP(cfg, rngs=nnx.Rngs(0))
    _, template, _ = nnx.split(model, nnx.Param, ...)
    tx = make_optimizer(
        OptimConfig(lr=2e-3, warmup_steps=20, max_steps=steps, weight_decay=0.0),
        nnx.to_pure_dict(template),
    )
    graphdef, rest, state = init_state(model, tx, 0)
    bind = ModelBinder(graphdef, template, rest)
    step = make_train_step(bind, tx, 0.99)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        state, metrics = step(state, {k: jnp.asarray(v) for k, v in disc_batch(rng, 16).items()})
    print(f"final train loss {float(metrics['loss']):.4f}")

    val_rng = np.random.default_rng(123)  # held-out draws
    val = [disc_batch(val_rng, 32) for _ in range(4)]
    pairs = ((v, {k: jnp.asarray(x) for k, x in v.items()}) for v in val)
    row, _ = evaluate_predictions(
        make_predict(bind, 8, 0.0),
        state["ema"],
        pairs,
        jax.random.key(1),
        None,
        make_predict(bind, 8),
    )
    pers, mse, shuf = row["val/mse_persistence"], row["val/mse"], row["val/mse_shuffled_actions"]
    print(
        f"{steps} steps: val/mse {mse:.5f}  persistence {pers:.5f} ({mse / pers:.2f}x)  "
        f"shuffled actions {shuf:.5f} ({shuf / mse:.2f}x val/mse)  one sample "
        f"{row['val/mse_sample']:.5f}"
    )
    return row


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=STEPS)
    parser.add_argument("--recon-weight", type=float, default=1.0, help="model.recon_weight")
    args = parser.parse_args()
    main(args.steps, args.recon_weight)
