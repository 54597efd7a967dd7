"""What simple learners reach on the default play data's fixed validation set.

Persistence is the do-nothing baseline; these say how much of the future a model *could*
predict from the same inputs: ridge regressions of the change from the current frame (on 8 x 8
downsampled history frames and/or the flattened action sequence), and a one-hidden-layer MLP on
the flattened actions trained with Adam for as many steps as a short TPP run. Each is scored with
its actions shuffled across the validation chunks as well: if that does not hurt, the actions
are not used.

    python benchmarks/simple_baselines.py                  # 32 px default data, ~1 minute
    python benchmarks/simple_baselines.py --resolution 64  # the first command's data
"""

import argparse
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax

from exumi_jax.data.pipeline import ChunkSource, PipelineConfig
from exumi_jax.sim.default_dataset import DataConfig, resolve_dataset
from exumi_jax.sim.synthetic import SyntheticConfig


def collect(source: ChunkSource, split: str, batches: int, batch_size: int = 16):
    """``(history, future, actions)`` of ``batches`` loader batches, padding rows dropped."""
    hist, fut, act = [], [], []
    for i, b in enumerate(source.loader(split, batch_size)):
        if i >= batches:
            break
        keep = b["valid"] if "valid" in b else np.ones(len(b["actions"]), bool)
        hist.append(b["tactile_history"][keep])
        fut.append(b["tactile_future"][keep])
        act.append(b["actions"][keep])
    return [np.concatenate(x) for x in (hist, fut, act)]


def downsample(frames: np.ndarray, side: int = 8) -> np.ndarray:
    """``(N, T, H, W, 3)`` -> ``(N, T * side * side * 3)`` by area averaging."""
    n = frames.shape[0]
    flat = frames.reshape(-1, *frames.shape[2:])
    small = np.stack([cv2.resize(f, (side, side), interpolation=cv2.INTER_AREA) for f in flat])
    return small.reshape(n, -1)


def features(hist: np.ndarray, actions: np.ndarray, use_history: bool, use_actions: bool):
    parts = [np.ones((len(hist), 1), np.float32)]
    if use_history:
        parts.append(downsample(hist))
    if use_actions:
        parts.append(actions.reshape(len(actions), -1))
    return np.concatenate(parts, axis=1)


def mlp_on_actions(train, steps: int, batch: int, hidden: int = 64, lr: float = 1e-3):
    """Change = MLP(flattened actions), zero-initialised output (starts at persistence)."""
    hist, fut, act = train
    a_dim, out = act[0].size, fut[0].size
    params = {
        "w1": jax.random.normal(jax.random.key(0), (a_dim, hidden)) / np.sqrt(a_dim),
        "b1": jnp.zeros(hidden),
        "w2": jnp.zeros((hidden, out)),
        "b2": jnp.zeros(out),
    }

    def apply(p, a, h):
        y = jax.nn.gelu(a.reshape(len(a), -1) @ p["w1"] + p["b1"]) @ p["w2"] + p["b2"]
        return h[:, 3:4] + y.reshape((len(a),) + fut.shape[1:])

    tx = optax.adam(lr)
    opt = tx.init(params)

    @jax.jit
    def step(p, o, a, h, f):
        g = jax.grad(lambda p: jnp.mean(jnp.square(apply(p, a, h) - f)))(p)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o

    for s in range(steps):
        i = (s * batch) % (len(act) - batch + 1)
        params, opt = step(params, opt, act[i : i + batch], hist[i : i + batch], fut[i : i + batch])
    return lambda a, h: np.asarray(apply(params, a, h))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--resolution", type=int, default=32)
    p.add_argument("--train-batches", type=int, default=200, help="16-chunk train batches")
    p.add_argument("--ridge", type=float, default=10.0, help="ridge penalty")
    a = p.parse_args()
    t0 = time.time()
    # the built-in default data (configs/data/synthetic.yaml) at the chosen resolution
    world = SyntheticConfig(episodes=48, seed=0, mode="play", episode_seconds=8.0)
    world.resolution = a.resolution
    data = DataConfig(synthetic=world)
    source = ChunkSource(
        str(resolve_dataset(data)),
        PipelineConfig(resolution=a.resolution, rgb_resolution=a.resolution),
        seed=0,
    )
    train = collect(source, "train", a.train_batches)
    hv, fv, av = collect(source, "val", 10**9)
    shuffled = av[np.roll(np.arange(len(av)), 1)]  # the val chunks alternate episodes
    cur_t, cur_v = train[0][:, 3:4], hv[:, 3:4]
    pers = float(np.mean(np.square(cur_v - fv)))
    print(f"{len(train[0])} train chunks, {len(hv)} val chunks at {a.resolution} px")
    print(f"{'baseline':34s} {'val MSE':>9s} {'x persistence':>14s} {'shuffled actions':>17s}")
    print(f"{'persistence':34s} {pers:9.5f} {1.0:14.3f}")
    print(f"{'mean frame':34s} {np.mean(np.square(fv.mean(0) - fv)):9.5f}")

    def row(name, predict):
        m = float(np.mean(np.square(np.clip(predict(av), 0, 1) - fv)))
        s = float(np.mean(np.square(np.clip(predict(shuffled), 0, 1) - fv)))
        print(f"{name:34s} {m:9.5f} {m / pers:14.3f} {s / m:16.3f}x")

    y = (train[1] - cur_t).reshape(len(cur_t), -1)
    for name, uh, ua in (("ridge: history", 1, 0), ("ridge: history + actions", 1, 1),
                         ("ridge: actions", 0, 1)):  # fmt: skip
        x = features(train[0], train[2], uh, ua)
        w = np.linalg.solve(x.T @ x + a.ridge * np.eye(x.shape[1]), x.T @ y)
        row(
            name,
            lambda act, w=w, uh=uh, ua=ua: (
                cur_v + (features(hv, act, uh, ua) @ w).reshape(fv.shape)
            ),
        )
    net = mlp_on_actions(train, steps=400, batch=16)
    row("MLP on actions (400 x 16 chunks)", lambda act: net(act, hv))
    print(f"({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
