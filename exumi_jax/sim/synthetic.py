"""Synthetic play data: episodes simulated on the MuJoCo world, written to a dataset store.

One episode = one object on the table and a scripted play (or mostly free-space) session with
it (:mod:`exumi_jax.sim.physics.play`), simulated by MuJoCo
(:mod:`exumi_jax.sim.physics.world`). Each camera frame renders both 9DTact pads with the
physical sensor model (:mod:`exumi_jax.sim.sensor_model`) over the real reference frame from
the pads' MuJoCo contacts (:mod:`exumi_jax.sim.physics.contacts`), turns them into the
3-channel representation, combines left|right into ``tactile_combined`` ``(R, R, 3)``, and
renders the wrist camera with MuJoCo (plus the camera's pixel noise). Ground-truth labels for
probes, from MuJoCo's contacts:

| key | shape | meaning |
|---|---|---|
| ``sim_normal_force`` | (N, 2) float32 | N, left and right pad |
| ``sim_tangential_force`` | (N, 2, 2) float32 | N, per pad along its image (u, v) |
| ``sim_contact_center`` | (N, 2, 2) float32 | normalised pad image (u, v) in [0, 1]; -1 = none |
| ``sim_slip`` | (N,) bool | either pad slips (the object slides over a gel) |
| ``sim_object_id`` | (N,) int32 | index into the catalogue's ``OBJECT_KINDS`` (attrs ``object_kinds``) |
| ``sim_active`` | (N,) bool | either pad's image is active |

The pose is the gripper's actual TCP (what the tracker measures) with the tracker's jitter; the
width is the commanded opening (quantised like the encoder), as in the tasks, so an encoder
pretrained here reads the same action stream in the tasks.

The same seed gives byte-identical datasets: episode ``i`` draws its script from
``np.random.default_rng([seed, i])`` and its sensor and camera noise from
``np.random.default_rng([seed, i, 1])`` only, and MuJoCo is deterministic.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from exumi_jax import geometry
from exumi_jax.assets import SENSOR_LEFT
from exumi_jax.data import tactile
from exumi_jax.data.replace import staged_output
from exumi_jax.data.store import create_dataset
from exumi_jax.sim.physics.contacts import pad_contacts
from exumi_jax.sim.physics.drawing import drawn
from exumi_jax.sim.physics.objects import OBJECT_KINDS
from exumi_jax.sim.physics.play import PLAY_KINDS, PlayScript, sample_play_object
from exumi_jax.sim.physics.world import World
from exumi_jax.sim.scene import WristCamera
from exumi_jax.sim.sensor_model import Contact, ContactState, SensorModel

__all__ = [
    "SyntheticConfig",
    "EpisodeRenderer",
    "generate_episode",
    "generate_dataset",
    "GENERATOR_VERSION",
]

CAMERAS = ("scene", "mujoco")
GENERATOR_VERSION = "2"  # 2: MuJoCo physics
T0 = 1.7e9  # s, a plausible board-clock epoch for the first frame


@dataclass
class SyntheticConfig:
    """Generator settings (validated; Hydra's ``make_synthetic`` config binds to these).

    Attributes:
      episodes: how many episodes.
      seed: drives everything.
      mode: ``play`` (contact-rich, > 60 % active frames) or ``task`` (< 10 %).
      resolution: side of the square ``tactile_combined`` image, px (224 in the paper).
      rgb_resolution: side of ``camera0_rgb``; 0 = same as ``resolution``.
      fps: camera (= tactile) frame rate, Hz.
      episode_seconds: target length of an episode, s (it ends when the last motion ends).
      objects: object kinds to draw from (subset of
        :data:`~exumi_jax.sim.physics.play.PLAY_KINDS`).
      tactile_scale: ``scale`` of the 3-channel representation.
      pixel_threshold: grey levels for the active-pixel measure.
      share_threshold: share of active pixels (per pad) above which a frame is active.
      calibration: a 9DTact sensor directory; empty = the shipped real sensor.
      camera: the wrist camera's renderer: ``scene`` (the projective one of
        :mod:`exumi_jax.sim.scene`, drawing MuJoCo's object poses; the faster at 32 px) or
        ``mujoco`` (MuJoCo's OpenGL render of the scene).
    """

    episodes: int = 8
    seed: int = 0
    mode: str = "play"
    resolution: int = 224
    rgb_resolution: int = 0
    fps: float = 30.0
    episode_seconds: float = 8.0
    objects: list[str] = field(default_factory=lambda: list(PLAY_KINDS))
    tactile_scale: float = 7.0
    pixel_threshold: float = 10.0
    share_threshold: float = 0.01
    calibration: str = ""
    camera: str = "scene"

    def __post_init__(self) -> None:
        self.objects = list(self.objects)
        problems = []
        if self.episodes < 1:
            problems.append(f"episodes must be >= 1, got {self.episodes}")
        if self.mode not in ("play", "task"):
            problems.append(f"mode must be 'play' or 'task', got {self.mode!r}")
        if self.resolution < 8:
            problems.append(f"resolution must be >= 8 px, got {self.resolution}")
        if self.rgb_resolution < 0 or 0 < self.rgb_resolution < 8:
            problems.append(f"rgb_resolution must be 0 or >= 8 px, got {self.rgb_resolution}")
        if not 1 <= self.fps <= 240:
            problems.append(f"fps must be in [1, 240] Hz, got {self.fps}")
        if self.episode_seconds <= 0:
            problems.append(f"episode_seconds must be > 0, got {self.episode_seconds}")
        if self.camera not in CAMERAS:
            problems.append(f"camera must be one of {CAMERAS}, got {self.camera!r}")
        bad = [k for k in self.objects if k not in PLAY_KINDS]
        if bad or not self.objects:
            problems.append(
                f"objects must be a non-empty subset of {PLAY_KINDS}, got {list(self.objects)}"
            )
        if problems:
            raise ValueError("invalid synthetic config: " + "; ".join(problems))

    @property
    def rgb_side(self) -> int:
        return self.rgb_resolution or self.resolution


class EpisodeRenderer:
    """Holds the two sensor models (left: the real calibration, right: its mirror with a small
    gain difference) and the MuJoCo world, and renders episodes at the configured resolution."""

    def __init__(self, cfg: SyntheticConfig):
        self.cfg = cfg
        self.calib = tactile.load_calibration(cfg.calibration or SENSOR_LEFT)
        ch, cw = self.calib.crop_shape
        # each pad is rendered at the output height; both side by side are then squeezed to R x R
        pad_shape = (cfg.resolution, max(int(round(cfg.resolution * cw / ch)), 1))
        self.left = SensorModel(self.calib, pad_shape, mirror=False, gain=1.0)
        self.right = SensorModel(self.calib, pad_shape, mirror=True, gain=0.97)
        self.world = World()
        self.scene_camera: WristCamera | None = None  # the episode's (its table's colours)

    def active(self, gray: np.ndarray, model: SensorModel) -> bool:
        share = tactile.active_share(gray, model.reference(), self.cfg.pixel_threshold)
        return share > self.cfg.share_threshold

    def tactile(
        self, contacts: tuple[Contact | None, Contact | None], rng: np.random.Generator
    ) -> tuple[np.ndarray, tuple[ContactState, ContactState], tuple[bool, bool]]:
        """Both pads for ``(left, right)`` contacts: ``tactile_combined`` ``(R, R, 3)`` uint8,
        the two contact states and whether each pad is active."""
        reps, states, active = [], [], []
        for model, contact in ((self.left, contacts[0]), (self.right, contacts[1])):
            gray, state = model.render(contact, rng)
            reps.append(tactile.representation(gray, model.reference(), self.cfg.tactile_scale))
            states.append(state)
            active.append(self.active(gray, model))
        res = self.cfg.resolution
        return tactile.combine(reps[0], reps[1], (res, res)), tuple(states), tuple(active)

    def camera(self, width: float, rng: np.random.Generator) -> np.ndarray:
        """The wrist camera now ``(S, S, 3)`` uint8 (``cfg.camera``'s renderer; the fingers at
        the commanded ``width`` m where it draws them), with the pixel noise."""
        if self.cfg.camera == "scene":
            (obj, pos, rot), extras = drawn(self.world)
            tcp_pos, tcp_rot = self.world.tcp_pose()
            return self.scene_camera.render(
                tcp_pos, tcp_rot, width, obj, pos, rot, rng, extras=extras
            )
        return self.world.camera(self.cfg.rgb_side, rng)

    def episode(self, index: int) -> dict[str, np.ndarray]:
        """Episode ``index`` (deterministic for ``(seed, index)``), schema keys + ``sim_*``."""
        cfg = self.cfg
        rng = np.random.default_rng([cfg.seed, index])
        kind = cfg.objects[int(rng.integers(len(cfg.objects)))]
        obj = sample_play_object(rng, kind)
        script = PlayScript(
            self.world, obj, rng, fps=cfg.fps, duration=cfg.episode_seconds, mode=cfg.mode
        )
        render_rng = np.random.default_rng([cfg.seed, index, 1])  # sensor / camera noise
        if cfg.camera == "scene":
            side = (cfg.rgb_side, cfg.rgb_side)
            self.scene_camera = WristCamera(side, rng=np.random.default_rng([cfg.seed, index, 2]))
        keys = ("camera0_rgb", "tactile_combined", "pos", "rot", "width")
        out: dict[str, list] = {k: [] for k in (*keys, "fn", "ft", "cc", "slip", "active")}
        for frame in script.run():
            left, right = pad_contacts(self.world, (self.left, self.right))
            combined, _, active = self.tactile((left.contacts, right.contacts), render_rng)
            states = (left.state, right.state)  # MuJoCo's, not the gel model's re-solve
            pos, rot = self.world.tcp_pose()
            out["active"].extend(active)
            out["tactile_combined"].append(combined)
            out["camera0_rgb"].append(self.camera(frame.width, render_rng))
            out["pos"].append(pos)
            out["rot"].append(rot)
            out["width"].append(frame.width)
            out["fn"].append([s.normal_n for s in states])
            out["ft"].append([s.tangential_n for s in states])
            out["cc"].append([s.center_uv for s in states])
            out["slip"].append(states[0].slip or states[1].slip)
        n = len(out["pos"])
        rot = np.stack(out["rot"])
        quat = geometry.quat_continuity(geometry.mat_to_quat(rot))
        # measurement noise of the real system: AR tracking jitter, encoder quantisation
        pos = np.stack(out["pos"]) + render_rng.normal(0, 2e-4, size=(n, 3))
        width = np.round(np.asarray(out["width"]) / 5e-5) * 5e-5
        active = np.asarray(out["active"]).reshape(n, 2)
        return {
            "camera0_rgb": np.stack(out["camera0_rgb"]),
            "tactile_combined": np.stack(out["tactile_combined"]),
            "robot0_eef_pos": pos.astype(np.float32),
            "robot0_eef_rot_axis_angle": geometry.quat_to_rotvec(quat).astype(np.float32),
            "robot0_gripper_width": width.reshape(n, 1).astype(np.float32),
            "timestamp": T0 + 3600.0 * index + np.arange(n, dtype=np.float64) / cfg.fps,
            "sim_normal_force": np.asarray(out["fn"], np.float32),
            "sim_tangential_force": np.asarray(out["ft"], np.float32),
            "sim_contact_center": np.asarray(out["cc"], np.float32),
            "sim_slip": np.asarray(out["slip"], bool),
            "sim_object_id": np.full(n, OBJECT_KINDS.index(obj.kind), np.int32),
            "sim_active": active.any(axis=1),
        }

    def attrs(self) -> dict:
        cfg = self.cfg
        return {
            "source": "synthetic",
            "generator_version": GENERATOR_VERSION,
            "generator_config": asdict(cfg),
            "fps": cfg.fps,
            "object_kinds": list(OBJECT_KINDS),
            "tactile": {
                "representation": ["grey", "brighter", "darker"],
                "scale": cfg.tactile_scale,
                "pixel_threshold": cfg.pixel_threshold,
                "share_threshold": cfg.share_threshold,
                "layout": "left | right side by side, resized to resolution x resolution",
                "calibration_left": self.calib.to_attrs(),
                "calibration_right": "calibration_left mirrored horizontally, gain 0.97",
            },
        }


def generate_episode(cfg: SyntheticConfig, index: int = 0) -> dict[str, np.ndarray]:
    """Render one episode without writing it."""
    return EpisodeRenderer(cfg).episode(index)


def generate_dataset(
    out: str | os.PathLike,
    cfg: SyntheticConfig,
    overwrite: bool = False,
    progress: bool = True,
    workers: int = 1,
) -> dict:
    """Generate ``cfg.episodes`` episodes into a new store at ``out``; returns a summary dict.

    The store is written episode by episode (append-only) into a temporary sibling that is
    renamed to ``out`` when complete (``overwrite`` replaces only a dataset of ours; see
    :func:`~exumi_jax.data.replace.staged_output`); the summary (frames, active share, slip share,
    objects) is also stored in the dataset attributes.

    ``workers`` > 1 simulates episodes in that many processes (each episode depends on
    ``(seed, index)`` only, and they are written in index order: the same bytes as one process).
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    with staged_output(out, overwrite=overwrite) as tmp:
        return _generate(tmp, out, cfg, progress, workers)


_WORKER: EpisodeRenderer | None = None


def _worker_init(cfg: SyntheticConfig) -> None:
    global _WORKER
    _WORKER = EpisodeRenderer(cfg)


def _worker_episode(index: int) -> dict[str, np.ndarray]:
    return _WORKER.episode(index)


def _episodes(cfg: SyntheticConfig, workers: int) -> Iterator[dict[str, np.ndarray]]:
    """Episodes ``0 .. cfg.episodes - 1`` in order, simulated in ``workers`` processes (spawned:
    a forked OpenGL or XLA state is not safe to share)."""
    if workers == 1 or cfg.episodes == 1:
        renderer = EpisodeRenderer(cfg)
        for i in range(cfg.episodes):
            yield renderer.episode(i)
        return
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(min(workers, cfg.episodes), _worker_init, (cfg,)) as pool:
        yield from pool.imap(_worker_episode, range(cfg.episodes))


def _generate(tmp: Path, out: Path, cfg: SyntheticConfig, progress: bool, workers: int) -> dict:
    store = create_dataset(tmp, attrs=EpisodeRenderer(cfg).attrs())
    frames, active, slip, kinds = 0, 0, 0, []
    bar = tqdm(
        total=cfg.episodes, desc=f"synthetic {cfg.mode}", unit="episode", disable=not progress
    )
    for ep in _episodes(cfg, workers):
        store.append_episode(ep)
        frames += len(ep["timestamp"])
        active += int(ep["sim_active"].sum())
        slip += int(ep["sim_slip"].sum())
        kinds.append(OBJECT_KINDS[int(ep["sim_object_id"][0])])
        bar.update(1)
        bar.set_postfix(frames=frames, active=f"{active / frames:.0%}")
    bar.close()
    summary = {
        "path": str(out),
        "episodes": cfg.episodes,
        "frames": frames,
        "active_share": active / frames,
        "slip_share": slip / frames,
        "objects": {k: kinds.count(k) for k in OBJECT_KINDS if k in kinds},
        "mode": cfg.mode,
        "resolution": cfg.resolution,
    }
    store.set_attrs(summary={k: v for k, v in summary.items() if k != "path"})
    return summary
