"""One run owns its ``run_dir``: the lock, the resume checks and the metrics file.

- :class:`RunDirLock`: ``run_dir/.lock`` (JSON: pid, host, start time), created with
  ``O_CREAT | O_EXCL`` before anything in ``run_dir`` is written and removed when the run ends.
  A second run fails at once with :class:`RunDirLocked`. A lock left by a process that is no
  longer running on this host is taken over (with a printed line); one from another host cannot
  be checked and is refused with how to remove it. While held, the lock file is also ``flock``-ed,
  so two runs taking over the same stale lock cannot both win.
- :func:`check_resume`: the saved config (checkpoint meta, or ``config.json``) against the new
  one. Model or ablation changes are refused always (the state would not fit); data, pipeline,
  ``trainer.seed`` and ``trainer.batch_size`` changes unless ``resume=force``; other trainer
  changes are allowed and returned as a note. :class:`ResumeMismatch` lists the keys.
- :func:`trim_metrics` (resume from step S: drop rows after S, which the resumed run logs
  again) and :func:`set_aside_metrics` (fresh start: keep an old ``metrics.jsonl`` under
  another name).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from exumi_jax.cli import ConfigError

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None

__all__ = [
    "RunDirError",
    "RunDirLocked",
    "ResumeMismatch",
    "NoUsableCheckpoint",
    "RunDirLock",
    "Change",
    "config_changes",
    "check_resume",
    "trim_metrics",
    "set_aside_metrics",
    "LOCK_NAME",
]

LOCK_NAME = ".lock"


class RunDirError(Exception):
    """A run directory cannot be used as asked; the message says why and what to do."""


class RunDirLocked(RunDirError, FileExistsError):
    """Another run holds ``run_dir/.lock``."""


class ResumeMismatch(RunDirError, ConfigError):
    """The new config does not fit the run being resumed."""


class NoUsableCheckpoint(RunDirError, FileNotFoundError):
    """``run_dir/checkpoints`` has checkpoints but none of them restores."""


# ------------------------------------------------------------------------------------ lock


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def _proc_stat(pid: int) -> tuple[str, int] | None:
    """``(state, start time in clock ticks after boot)`` of ``pid`` from /proc, or None."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # the name in parentheses may hold spaces
    return fields[0], int(fields[19])


def _pid_running(pid: int, proc_start: int | None = None) -> bool:
    """Whether ``pid`` is a running (not zombie) process on this host; with ``proc_start``,
    also that it is the same process (a reused pid has another start time)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        pass
    stat = _proc_stat(pid)
    if stat is not None:
        state, start = stat
        if state in ("Z", "X"):
            return False
        if proc_start is not None and start != proc_start:
            return False
    return True


def _try_flock(fd: int) -> bool:
    """Exclusive non-blocking flock; False when another open file holds it. A filesystem
    without flock support counts as success (the pid check alone decides then)."""
    if fcntl is None:  # pragma: no cover
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError:
        return True
    return True


def _same_file(fd: int, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _read_fd(fd: int) -> bytes:
    os.lseek(fd, 0, os.SEEK_SET)
    chunks = []
    while chunk := os.read(fd, 65536):
        chunks.append(chunk)
    return b"".join(chunks)


class RunDirLock:
    """``run_dir/.lock``, held from :meth:`acquire` to :meth:`release` (or as a context
    manager). The file holds ``{"pid", "host", "started", "started_unix", "proc_start",
    "boot_id", "argv"}``."""

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self.host = socket.gethostname()
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def _record(self) -> bytes:
        now = time.time()
        stat = _proc_stat(os.getpid())
        rec = {
            "pid": os.getpid(),
            "host": self.host,
            "started": time.strftime("%Y-%m-%d %H:%M:%S %z", time.localtime(now)),
            "started_unix": now,
            "proc_start": stat[1] if stat else None,
            "boot_id": _boot_id(),
            "argv": " ".join(sys.argv)[:500],
        }
        return (json.dumps(rec) + "\n").encode()

    def _write(self, fd: int) -> None:
        data = self._record()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
        os.fsync(fd)

    def read(self, attempts: int = 20) -> dict | None:
        """The holder's record; None when there is no lock file. A file that stays unreadable
        (another run is just writing it, or it was left half-written) gives ``{}``."""
        for i in range(attempts):
            try:
                text = self.path.read_text()
            except FileNotFoundError:
                return None
            with contextlib.suppress(ValueError):
                rec = json.loads(text)
                if isinstance(rec, dict) and "pid" in rec:
                    return rec
            if i + 1 < attempts:
                time.sleep(0.05)
        return {}

    def _describe(self, rec: Mapping) -> str:
        return (
            f"pid {rec.get('pid', '?')} on host {rec.get('host', '?')} "
            f"since {rec.get('started', '?')}"
        )

    def _stale(self, rec: Mapping) -> bool:
        """Whether ``rec`` (a same-host lock) belongs to a process that is no longer running."""
        boot = _boot_id()
        if rec.get("boot_id") and boot and rec["boot_id"] != boot:
            return True  # the machine rebooted since
        try:
            pid = int(rec["pid"])
        except (KeyError, TypeError, ValueError):
            return False
        return not _pid_running(pid, rec.get("proc_start"))

    def acquire(self) -> RunDirLock:
        """Take the lock or raise :class:`RunDirLocked`."""
        if self._fd is not None:
            return self
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
        for _ in range(5):
            try:
                fd = os.open(self.path, flags, 0o644)
            except FileExistsError:
                pass
            else:
                _try_flock(fd)
                self._write(fd)
                self._fd = fd
                return self
            rec = self.read()
            if rec is None:
                continue  # released meanwhile: try again
            if not rec:
                raise RunDirLocked(
                    f"run_dir {self.run_dir} has an unreadable lock file {self.path}; if no run "
                    f"is using {self.run_dir}, delete {self.path} and start again"
                )
            if rec.get("host") != self.host:
                raise RunDirLocked(
                    f"run_dir {self.run_dir} is locked by {self._describe(rec)}, which cannot be "
                    f"checked from host {self.host}; if that run is no longer running, delete "
                    f"{self.path} and start again"
                )
            if not self._stale(rec):
                raise self._in_use(rec)
            if self._take_over(rec):
                return self
        raise RunDirLocked(
            f"run_dir {self.run_dir}: could not take {self.path} (other runs keep changing it)"
        )

    def _in_use(self, rec: Mapping) -> RunDirLocked:
        return RunDirLocked(
            f"run_dir {self.run_dir} is in use by another run: {self._describe(rec)} "
            f"(lock file {self.path}); wait for it to end or use another run_dir"
        )

    def _take_over(self, rec: Mapping) -> bool:
        """Replace the stale lock ``rec``; False when the file changed meanwhile (retry)."""
        try:
            fd = os.open(self.path, os.O_RDWR | getattr(os, "O_CLOEXEC", 0))
        except FileNotFoundError:
            return False
        try:
            if not _try_flock(fd):  # a running process still has it open and locked
                raise RunDirLocked(
                    f"run_dir {self.run_dir} is in use: the lock of {self._describe(rec)} is "
                    f"still held open by a running process (lock file {self.path})"
                )
            if not _same_file(fd, self.path):
                os.close(fd)
                return False
            try:
                now = json.loads(_read_fd(fd))
            except ValueError:
                now = None
            if now != rec:  # another run took it over first
                os.close(fd)
                return False
            print(
                f"run_dir {self.run_dir}: taking over the stale lock of {self._describe(rec)} "
                f"(that process is no longer running)",
                flush=True,
            )
            self._write(fd)
        except BaseException:
            with contextlib.suppress(OSError):
                os.close(fd)
            raise
        self._fd = fd
        return True

    def release(self) -> None:
        """Remove the lock file (if it is still ours) and close it."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            if _same_file(fd, self.path):
                self.path.unlink()
        finally:
            os.close(fd)

    def __enter__(self) -> RunDirLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


# ------------------------------------------------------------------------------------ resume

# keys no resume check looks at: where the run lives and how it reports
IGNORED = ("run_dir", "wandb", "distributed", "resume")
# changes that never fit the saved state (parameter shapes, optimizer tree, inputs)
STRUCTURAL = (
    "method", "model", "ablation", "byol", "trainer.train_vae",
    # a policy run (exumi_jax/training/policy_train.py)
    "task", "tactile", "policy", "encoder_checkpoint",
)  # fmt: skip
# ... except these: memory/compute choices and the initialisation (the restore overwrites it)
STRUCTURAL_EXCEPT = (
    "model.vae_weights",
    "model.vae.remat",
    "model.fusion.remat",
    "model.diffusion.remat",
)
# changes that fit the state but make it another experiment: need resume=force
DATA = ("data", "pipeline", "data_path", "trainer.seed", "trainer.batch_size", "demos", "max_demos",
        "env")  # fmt: skip


def _under(key: str, prefixes: Iterable[str]) -> bool:
    return any(key == p or key.startswith(p + ".") for p in prefixes)


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return str(v)
    return json.dumps(v)


@dataclass(frozen=True)
class Change:
    """One differing config key: ``kind`` is ``structural``, ``data`` or ``other``."""

    key: str
    old: Any
    new: Any
    kind: str

    def __str__(self) -> str:
        return f"{self.key}: {_fmt(self.old)} -> {_fmt(self.new)}"


def _kind(key: str) -> str:
    if _under(key, STRUCTURAL) and not _under(key, STRUCTURAL_EXCEPT):
        return "structural"
    if _under(key, DATA):
        return "data"
    return "other"


def _resolved(path: str) -> str:
    return str(Path(path).expanduser().resolve()) if path else ""


def config_changes(
    old: Mapping[str, Any],
    new: Mapping[str, Any],
    old_data_path: str | None = None,
    new_data_path: str | None = None,
) -> list[Change]:
    """The differing leaves of two config trees (``asdict`` of :class:`PretrainConfig`, JSON
    form), as dotted keys. ``data.path`` counts as changed only when it names another
    directory; the resolved dataset paths (``*_data_path``, when both are given) are compared
    too, as ``data_path``. Keys present on one side only are ignored (another code version)."""
    a, b = _flatten(old), _flatten(new)
    changes = []
    for key in sorted(a.keys() & b.keys()):
        if _under(key, IGNORED) or a[key] == b[key]:
            continue
        if key == "data.path" and a[key] and b[key] and _resolved(a[key]) == _resolved(b[key]):
            continue
        changes.append(Change(key, a[key], b[key], _kind(key)))
    if old_data_path and new_data_path:
        o, n = _resolved(old_data_path), _resolved(new_data_path)
        if o != n and not any(c.key == "data.path" for c in changes):
            changes.append(Change("data_path", o, n, "data"))
    return changes


def check_resume(
    run_dir: str | Path,
    step: int | None,
    old: Mapping[str, Any],
    new: Mapping[str, Any],
    force: bool = False,
    old_data_path: str | None = None,
    new_data_path: str | None = None,
) -> str | None:
    """Refuse a resume whose config does not fit (:class:`ResumeMismatch`); otherwise the
    one-line note on what changed (None when nothing did)."""
    changes = config_changes(old, new, old_data_path, new_data_path)
    where = f"run_dir {run_dir}" + (f" (checkpoint {step})" if step is not None else "")
    structural = [c for c in changes if c.kind == "structural"]
    data = [c for c in changes if c.kind == "data"]
    other = [c for c in changes if c.kind == "other"]
    if structural:
        more = f"; also {', '.join(map(str, data))}" if data else ""
        raise ResumeMismatch(
            f"{where} was trained with another model: {', '.join(map(str, structural))}{more}; "
            f"a resume cannot change the model or ablation: use a new run_dir"
        )
    if data and not force:
        raise ResumeMismatch(
            f"{where} was trained on other data or settings: {', '.join(map(str, data))}; "
            f"use a new run_dir, or resume=force to continue this run on them"
        )
    notes = []
    if data:
        notes.append(f"resume=force: continuing with {', '.join(map(str, data))}")
    if other:
        notes.append(f"changed on resume: {', '.join(map(str, other))}")
    return "; ".join(notes) or None


# ------------------------------------------------------------------------------------ metrics


def trim_metrics(run_dir: str | Path, step: int) -> int:
    """Drop the rows of ``run_dir/metrics.jsonl`` after ``step`` (and unreadable lines, e.g. a
    half-written last one); returns how many were dropped. The file is replaced atomically."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return 0
    keep, dropped = [], 0
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
            ok = int(row["step"]) <= step
        except (ValueError, KeyError, TypeError):
            ok = False
        if ok:
            keep.append(line + "\n")
        else:
            dropped += 1
    if dropped:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text("".join(keep))
        os.replace(tmp, path)
    return dropped


def set_aside_metrics(run_dir: str | Path) -> Path | None:
    """On a fresh start, rename an existing ``metrics.jsonl`` to ``metrics.<its mtime>.jsonl``
    (never overwriting); returns the new path, or None when there was none."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(path.stat().st_mtime))
    dest = path.with_name(f"metrics.{stamp}.jsonl")
    n = 1
    while dest.exists():
        dest = path.with_name(f"metrics.{stamp}-{n}.jsonl")
        n += 1
    os.replace(path, dest)
    return dest
