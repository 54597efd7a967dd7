"""The MuJoCo world's speed: control steps per second at 10 Hz control, one process.

A play-like loop (approach, grasp, lift, carry and turn, put down, open) over a box with a
sphere and a drawer beside it. Each control step is timed in parts: the physics (50 steps of
2 ms), both pads' contacts read from MuJoCo, both 9DTact frames rendered by the sensor model
into ``tactile_combined`` at 32 and 224 px (the existing renderer,
:class:`~exumi_jax.sim.synthetic.EpisodeRenderer`), and the wrist camera by MuJoCo's
``mujoco.Renderer`` vs the existing :class:`~exumi_jax.sim.scene.WristCamera` at 64 and 224 px.

Run on one core: taskset -c 0 python benchmarks/physics_world.py [--steps 200]
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from exumi_jax.sim.physics.contacts import pad_contacts  # noqa: E402
from exumi_jax.sim.physics.drawing import drawn  # noqa: E402
from exumi_jax.sim.physics.scene import ObjectSpec  # noqa: E402
from exumi_jax.sim.physics.world import World  # noqa: E402
from exumi_jax.sim.scene import WristCamera, tcp_rotation  # noqa: E402
from exumi_jax.sim.synthetic import EpisodeRenderer, SyntheticConfig  # noqa: E402

DT = 0.1  # s, 10 Hz control
OBJECTS = [
    ObjectSpec("box", (0.015, 0.02, 0.02), mass=0.15),
    ObjectSpec("sphere", (0.02,), xy=(0.08, 0.05), mass=0.1, rgba=(0.2, 0.6, 0.3, 1)),
    ObjectSpec("knob", (0.007, 0.015), xy=(-0.12, 0.06), mass=0.3, joint_friction=5.0),
]
PERIOD = 40  # control steps of one grasp-and-place cycle


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def command(k: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The play loop's ``(tcp_pos (3,), tcp_rot (3, 3), width)`` at control step ``k``: the box
    is carried 3 cm along x and turned 0.4 rad, there and back on alternate cycles."""
    cycle, k = divmod(k, PERIOD)
    x0, x1, a0, a1 = (0.0, 0.03, 0.0, 0.4) if cycle % 2 == 0 else (0.03, 0.0, 0.4, 0.0)
    grip, opened = 0.026, 0.05
    at = np.array([x0, 0.0, 0.02])
    if k < 10:  # from above down to the box
        return at + [0.0, 0.0, 0.06 - 0.006 * k], tcp_rotation(a0, 0.0), opened
    if k < 15:  # close
        return at, tcp_rotation(a0, 0.0), opened - (opened - grip) * (k - 9) / 5
    if k < 25:  # lift
        return at + [0.0, 0.0, 0.004 * (k - 14)], tcp_rotation(a0, 0.0), grip
    if k < 35:  # carry and turn, down again
        s = (k - 24) / 10
        return (
            np.array([x0 + (x1 - x0) * s, 0.0, 0.06 - 0.04 * s]),
            tcp_rotation(a0 + (a1 - a0) * s, 0.0),
            grip,
        )
    return np.array([x1, 0.0, 0.02 + 0.008 * (k - 34)]), tcp_rotation(a1, 0.0), opened  # open, up


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200, help="control steps timed")
    args = ap.parse_args()
    world = World()
    world.reset(0, OBJECTS, tcp_pos=(0.0, 0.0, 0.08), width=0.05)
    tactile = {r: EpisodeRenderer(SyntheticConfig(resolution=r)) for r in (32, 224)}
    cameras = {s: WristCamera((s, s)) for s in (64, 224)}
    rng = np.random.default_rng(1)
    parts = ["physics", "contacts", "tactile 32", "tactile 224"]
    parts += ["mujoco camera 64", "mujoco camera 224", "scene.py camera 64", "scene.py camera 224"]
    times = {p: [] for p in parts}
    touching = 0
    for k in range(args.steps + 5):  # 5 warm-up steps (renderer contexts, caches)
        pos, rot, width = command(k)
        t = [time.perf_counter()]
        world.step(pos, rot, width, DT)
        t.append(time.perf_counter())
        pads = pad_contacts(world, (tactile[32].left, tactile[32].right))
        t.append(time.perf_counter())
        for r in (32, 224):
            tactile[r].tactile((pads[0].contacts, pads[1].contacts), rng)
            t.append(time.perf_counter())
        for s in (64, 224):
            world.camera(s)
            t.append(time.perf_counter())
        tcp_pos, tcp_rot = world.tcp_pose()
        (obj, obj_pos, obj_rot), extras = drawn(world)
        for s in (64, 224):
            cameras[s].render(
                tcp_pos, tcp_rot, world.width, obj, obj_pos, obj_rot, rng, extras=extras
            )
            t.append(time.perf_counter())
        if k >= 5:
            touching += any(p.points for p in pads)
            for p, a, b in zip(parts, t[:-1], t[1:], strict=True):
                times[p].append(b - a)
    ms = {p: 1e3 * float(np.mean(v)) for p, v in times.items()}
    print(f"CPU: {cpu_model()}; {os.cpu_count()} cores visible, affinity {os.sched_getaffinity(0)}")
    print(f"{args.steps} control steps at 10 Hz (50 physics steps each), pads touching in "
          f"{touching / args.steps:.0%}")  # fmt: skip
    for p in parts:
        print(f"  {p:22s} {ms[p]:7.2f} ms per control step")
    rows = [
        ("physics", ["physics"]),
        ("physics + pads' contacts", ["physics", "contacts"]),
        ("+ tactile 32", ["physics", "contacts", "tactile 32"]),
        ("+ tactile 224", ["physics", "contacts", "tactile 224"]),
        ("+ tactile 32 + mujoco camera 64", ["physics", "contacts", "tactile 32", "mujoco camera 64"]),
        ("+ tactile 224 + mujoco camera 224", ["physics", "contacts", "tactile 224", "mujoco camera 224"]),
        ("+ tactile 32 + scene.py camera 64", ["physics", "contacts", "tactile 32", "scene.py camera 64"]),
        ("+ tactile 224 + scene.py camera 224", ["physics", "contacts", "tactile 224", "scene.py camera 224"]),
    ]  # fmt: skip
    print("control steps / s (target >= 30 with pads and camera):")
    for name, ps in rows:
        print(f"  {name:38s} {1e3 / sum(ms[p] for p in ps):8.1f}")
    world.close()


if __name__ == "__main__":
    main()
