"""One run owns its ``run_dir``: :class:`RunDirLock`.

``run_dir/.lock`` (JSON: pid, host, start time) is created with ``O_CREAT | O_EXCL`` before
anything in ``run_dir`` is written and removed when the run ends. A second run fails at once
with :class:`~exumi_jax.engine.errors.RunDirLocked`. A lock left by a process that is no longer
running on this host is taken over (with a printed line); one from another host cannot be
checked and is refused with how to remove it. While held, the lock file is also ``flock``-ed,
so two runs taking over the same stale lock cannot both win.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from collections.abc import Mapping
from pathlib import Path

from exumi_jax.engine.errors import RunDirLocked

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None

__all__ = ["RunDirLock", "LOCK_NAME"]

LOCK_NAME = ".lock"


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
