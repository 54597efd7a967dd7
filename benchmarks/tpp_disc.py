"""Does TPP learn? On data whose future is a deterministic function of the history and the
actions (a disc that the actions press into the pad, ``exumi_jax.sim.disc``), train a tiny model
for ``--steps`` steps and print its point-prediction MSE beside persistence and shuffled actions.
The test suite runs the same check, shorter (``tests/test_disc_check.py``).

    python benchmarks/tpp_disc.py --steps 300 --recon-weight 1000
"""

import argparse
import time

from exumi_jax.pretraining.quick_fit import fit_and_evaluate, small_frame_config
from exumi_jax.sim.disc import DISC_ACTIONS, DISC_RESOLUTION, disc_batch


def main(steps: int, recon_weight: float, seed: int, point_steps: int | None = None) -> dict:
    t0 = time.perf_counter()
    cfg = small_frame_config(DISC_RESOLUTION, DISC_ACTIONS, recon_weight=recon_weight)
    row = fit_and_evaluate(cfg, disc_batch, steps, seed, point_steps=point_steps)
    mse, pers = row["val/mse"], row["val/mse_persistence"]
    shuf = row["val/mse_shuffled_actions"]
    print(
        f"{steps} steps ({time.perf_counter() - t0:.0f} s): val/mse {mse:.5f}  persistence "
        f"{pers:.5f} ({mse / pers:.2f}x)  shuffled actions {shuf:.5f} ({shuf / mse:.2f}x "
        f"val/mse)  one sample {row['val/mse_sample']:.5f}  final train loss "
        f"{row['train/loss']:.4f}"
    )
    return row


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--recon-weight", type=float, default=1.0, help="model.recon_weight")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--point-steps", type=int, default=None, help="DDIM steps of the point prediction (1)"
    )
    args = parser.parse_args()
    main(args.steps, args.recon_weight, args.seed, args.point_steps)
