"""Helpers shared by several test files (not a test file): the tiny TPP shapes of the tests
that train, a dataset folder made read-only with a digest of its bytes, and the simulated
tasks' env maker and episode runner."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import stat
import time
from collections.abc import Iterator
from pathlib import Path

# a TPP of 16 x 16 frames that compiles and steps in seconds on 2 cores
TINY_MODEL = {
    "name": "tiny",
    "resolution": 16,
    "rgb_resolution": 16,
    "vae": {"base_channels": 4, "channel_mult": [1, 2, 2], "latent_channels": 3},
    "fusion": {"width": 24, "depth": 1, "decoder_depth": 1, "heads": 2},
    "diffusion": {"width": 32, "depth": 2, "sample_steps": 2},
    "rgb_width": 4,
}


def tree_digest(path: Path) -> str:
    """sha256 over every file's relative name and bytes under ``path``."""
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(path)).encode() + f.read_bytes())
    return h.hexdigest()


@contextlib.contextmanager
def read_only(path: Path) -> Iterator[Path]:
    """``path`` and everything under it without write permission for the block (``chmod
    a-w``), given back afterwards so pytest can clean up."""
    nodes = [path, *path.rglob("*")]
    for p in nodes:
        p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    try:
        yield path
    finally:
        for p in nodes:
            p.chmod(p.stat().st_mode | stat.S_IWUSR)


def tiny_train_data(out: Path) -> Path:
    """The 5-episode, 16 px synthetic play set the pretraining tests train on."""
    from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset

    generate_dataset(
        out, SyntheticConfig(episodes=5, seed=1, resolution=16, episode_seconds=3.0), progress=False
    )
    return out


def sweep_worker_stand_in(cfg, progress: bool = True) -> None:
    """A picklable stand-in for ``pretrain.run`` in a sweep's spawned workers: writes one eval
    row at ``max_steps`` and ``worker.json`` (pid, cores, XLA_FLAGS); fails on purpose for
    the ``no_history`` runs while ``runs/fail_no_history`` exists, and is interrupted in the
    ``no_rgb`` runs. The first run of each
    worker waits (up to a minute) until two workers have started, so both take part."""
    d = Path(cfg.run_dir)
    print(f"stand-in training {d.name}", flush=True)
    d.mkdir(parents=True, exist_ok=True)
    (d.parent / f"worker_{os.getpid()}").touch()
    deadline = time.monotonic() + 60
    while len(list(d.parent.glob("worker_*"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    worker = {"pid": os.getpid(), "cores": sorted(os.sched_getaffinity(0)),
              "xla_flags": os.environ.get("XLA_FLAGS", "")}  # fmt: skip
    (d / "worker.json").write_text(json.dumps(worker))
    if cfg.ablation.name == "no_history" and (d.parent / "fail_no_history").exists():
        raise RuntimeError("planted failure")
    if cfg.ablation.name == "no_rgb":
        raise KeyboardInterrupt  # as Ctrl-C in the terminal would
    row = {"step": cfg.trainer.max_steps, "val/mse": 0.5 + 0.01 * cfg.trainer.seed,
           "val/mse_shuffled_actions": 0.9, "val/mse_persistence": 1.0,
           "val/mse_mean_frame": 2.0, "val/chunks": 8}  # fmt: skip
    (d / "metrics.jsonl").write_text(json.dumps(row) + "\n")


def run_notebook(name: str, params: dict, cwd: Path | None = None):
    """Execute ``notebooks/<name>.ipynb`` end to end in a fresh ipykernel, with ``params``
    injected after its ``parameters`` cell (as papermill does); returns the executed notebook.
    A cell that raises fails the caller with the cell's traceback (nbclient's
    ``CellExecutionError``)."""
    import nbformat
    from nbclient import NotebookClient

    root = Path(__file__).resolve().parents[1]
    nb = nbformat.read(root / "notebooks" / f"{name}.ipynb", as_version=4)
    tagged = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1, f"{name}: {len(tagged)} cells tagged 'parameters', want 1"
    cell = nbformat.v4.new_code_cell("\n".join(f"{k} = {v!r}" for k, v in params.items()))
    cell.metadata["tags"] = ["injected-parameters"]
    nb.cells.insert(tagged[0] + 1, cell)
    client = NotebookClient(
        nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(cwd or root)}}
    )
    client.execute()
    return nb


def notebook_outputs(nb) -> tuple[str, int]:
    """``(all text output joined, number of PNG images)`` of an executed notebook."""
    text, images = [], 0
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            if "text" in out:
                text.append(out["text"])
            data = out.get("data", {})
            text += [data[k] for k in ("text/plain", "text/markdown") if k in data]
            images += "image/png" in data
    return "\n".join(text), images


def physics_env(cls, cfg):
    """A task env of class ``cls`` (a :class:`~exumi_jax.sim.tasks.physics_env.PhysicsTaskEnv`,
    e.g. ``TASKS[name][0]``), reset once; with the ``scene.py`` camera where MuJoCo cannot
    render (no OpenGL)."""
    env = cls(cfg)
    try:
        env.reset(0)
    except Exception as e:
        print(f"MuJoCo cannot render here ({e}); testing with camera='scene'")
        env = cls(cfg, camera="scene")
    return env


def run_episode(env, controller, seed: int, **hidden) -> dict:
    """One episode of ``controller`` from ``env.reset(seed, **hidden)``; its final ``info``."""
    env.reset(seed, **hidden)
    controller.reset(seed)
    done, info = False, env.info()
    while not done:
        _, done, info = env.step(controller(None))
    return info
