"""Meta Quest 3 AR pose stream: message parsing, Unity -> task frame, and a UDP receiver.

Dialects seen in the field (comma separated text, one message per UDP packet):

- ``WF,x,y,z,qx,qy,qz,qw``: the AR world frame;
- ``EE,<Y|N>,x,y,z,qx,qy,qz,qw``: the controller pose, ``Y`` while recording;
- the older app: ``WorldFrame`` followed by 7 numbers, and a hand message whose first character
  is ``Y`` while recording and which names ``RHand``, followed by the wrist pose then the head
  pose (14 numbers; labels such as ``Head`` between them are ignored).

Unity is left-handed with y up; the task frame is right-handed with z up. Swapping y and z
(``Q``, a reflection) converts positions ``p' = Q p`` and rotations ``R' = Q R Q^T`` (a proper
rotation again, since det Q = -1 appears twice). ``parse_message`` never raises: anything it
cannot read gives None, for the receiver to count.
"""

from __future__ import annotations

import logging
import math
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from exumi_jax import geometry
from exumi_jax.hw.streams import StreamCounters

__all__ = [
    "QuestMessage",
    "PoseReceiver",
    "parse_message",
    "unity_to_task",
    "SWAP_YZ",
    "DEFAULT_PORT",
]

log = logging.getLogger(__name__)
SWAP_YZ = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]])
DEFAULT_PORT = 12346
_SPLIT = re.compile(r"[,;:|\s]+")


@dataclass(frozen=True)
class QuestMessage:
    """``kind``: ``"world"`` or ``"controller"``; pose in the right-handed z-up frame (m, xyzw).

    ``head_pos``/``head_quat`` are set by the older dialect only (the headset pose).
    """

    kind: str
    pos: np.ndarray
    quat: np.ndarray
    recording: bool | None = None
    head_pos: np.ndarray | None = None
    head_quat: np.ndarray | None = None


def unity_to_task(pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unity (left-handed, y up) position and xyzw quaternion -> right-handed z up."""
    r = geometry.quat_to_mat(np.asarray(quat, np.float64))
    return SWAP_YZ @ np.asarray(pos, np.float64), geometry.mat_to_quat(SWAP_YZ @ r @ SWAP_YZ.T)


def _floats(fields: list[str]) -> list[float] | None:
    try:
        vals = [float(f) for f in fields]
    except ValueError:
        return None
    return vals if all(math.isfinite(v) for v in vals) else None


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _pose(vals: list[float]) -> tuple[np.ndarray, np.ndarray] | None:
    q = np.array(vals[3:7])
    n = np.linalg.norm(q)
    if not 0.5 < n < 1.5:  # not a rotation: a corrupted packet
        return None
    return unity_to_task(np.array(vals[:3]), q / n)


def _parse_legacy(text: str) -> QuestMessage | None:
    toks = [t for t in _SPLIT.split(text) if t]
    nums = [t for t in toks if _is_number(t)]
    labels = [t for t in toks if not _is_number(t)]
    vals = _floats(nums)
    if vals is None or not labels:
        return None
    if text.startswith("WorldFrame") and len(vals) == 7:
        pose = _pose(vals)
        return None if pose is None else QuestMessage("world", *pose)
    if "RHand" in text and text[0] in "YN" and len(vals) == 14:
        wrist, head = _pose(vals[:7]), _pose(vals[7:])
        if wrist is None or head is None:
            return None
        return QuestMessage("controller", *wrist, text[0] == "Y", head[0], head[1])
    return None


def parse_message(text: str) -> QuestMessage | None:
    """Parse one message; None for garbage, truncated or non-finite input (never raises)."""
    if not isinstance(text, str):
        return None
    try:
        text = text.strip()
        parts = [p.strip() for p in text.split(",")]
        if parts[0] == "WF" and len(parts) == 8:
            kind, rec, nums = "world", None, parts[1:]
        elif parts[0] == "EE" and len(parts) == 9 and parts[1] in ("Y", "N"):
            kind, rec, nums = "controller", parts[1] == "Y", parts[2:]
        else:
            return _parse_legacy(text) if text else None
        vals = _floats(nums)
        pose = None if vals is None else _pose(vals)
        return None if pose is None else QuestMessage(kind, *pose, rec)
    except Exception:  # noqa: BLE001 - the contract is "never raises on bad input"
        return None


PoseSink = Callable[[float, np.ndarray, bool], None]


class PoseReceiver:
    """Receives AR messages on a UDP port and emits controller poses relative to the world frame.

    Each packet is timestamped on receipt with ``clock()`` (board clock, s). A controller pose
    ``T_ar_ctrl`` becomes ``T_world_ctrl = T_ar_world^-1 T_ar_ctrl`` with the latest world
    frame; ``sink(time, pose (7,) xyz + xyzw, recording)`` receives it. Nothing is fatal:
    garbage (``malformed``), poses before any world frame (``before_world``, dropped) and
    packets whose receipt time does not increase (``out_of_order``, dropped so the stream stays
    strictly increasing) are counted in ``counters``.

    The port is bound exclusively (no SO_REUSEPORT): a second receiver on the same port fails
    at start with a clear error instead of silently splitting the packets between processes.
    """

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        host: str = "0.0.0.0",
        sink: PoseSink | None = None,
        clock: Callable[[], float] = time.time,
        poll_s: float = 0.1,
    ):
        self.port, self.host, self.sink, self.clock, self.poll_s = port, host, sink, clock, poll_s
        self.counters = StreamCounters("pose")
        self.world: np.ndarray | None = None  # (4, 4) AR -> world frame
        self.latest: tuple[float, np.ndarray, bool] | None = None
        self.recording = False
        self._last_t = -math.inf
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None

    # -- packet logic (no socket: tests call it directly) ---------------------------------
    def handle(self, data: bytes | str, t: float) -> None:
        c = self.counters
        c.received += 1
        text = data.decode("utf-8", "replace") if isinstance(data, bytes) else data
        msg = parse_message(text)
        if msg is None:
            c.count("malformed", f"unparseable packet {text[:60]!r}")
            return
        if msg.kind == "world":
            self.world = geometry.invert_pose_mat(geometry.pose_to_mat(msg.pos, msg.quat))
            c.extra["world_updates"] = c.extra.get("world_updates", 0) + 1
            return
        if self.world is None:
            c.count("before_world", "controller pose before any world frame (dropped)")
            return
        if t <= self._last_t:
            c.count("out_of_order", f"receipt time {t:.6f} <= previous {self._last_t:.6f}")
            return
        self._last_t = t
        pos, quat = geometry.mat_to_pose(self.world @ geometry.pose_to_mat(msg.pos, msg.quat))
        pose = np.concatenate([pos, quat])
        self.recording = bool(msg.recording)
        self.latest = (t, pose, self.recording)
        c.written += 1
        if self.sink is not None:
            self.sink(t, pose, self.recording)

    # -- thread ------------------------------------------------------------------------
    def start(self) -> PoseReceiver:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.host, self.port))
        except OSError as err:
            sock.close()
            raise RuntimeError(
                f"cannot bind UDP {self.host}:{self.port} for the Quest pose stream ({err}); "
                "is another recorder running? pick another port with --udp-port"
            ) from err
        sock.settimeout(self.poll_s)  # never block forever: stop() must be honoured
        self._sock = sock
        self.port = sock.getsockname()[1]  # port=0 asks the OS for a free one (tests)
        self._thread = threading.Thread(target=self._run, name="quest-udp", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                data, _ = self._sock.recvfrom(4096)
            except TimeoutError:
                continue
            except OSError as err:
                if not self._stop.is_set():
                    self.counters.fault(f"socket error: {err}")
                break
            try:
                self.handle(data, self.clock())
            except Exception as err:  # noqa: BLE001 - a sink failure must not kill the stream
                self.counters.fault(f"pose sink failed: {err!r}")
                break

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()
