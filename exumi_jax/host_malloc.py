"""glibc ``malloc`` settings for training processes, applied by re-executing the entry point.

XLA:CPU allocates a step's temporaries as one block per execution and frees it at the end of
the step. That block is far above glibc's largest ``mmap`` threshold (32 MB), so every step maps
fresh pages, the kernel zeroes them on first touch and unmaps them again; the many small
per-thread allocations around it grow and shrink the thread arenas with ``mprotect``
(``docs/results/malloc_tunables.md`` has the step times and page faults with and without).

``hugetlb=1`` asks for transparent huge pages on malloc's mappings (512 x fewer faults where
the kernel allows them, ``madvise`` mode included); the large ``trim_threshold`` and
``top_pad`` keep freed heap memory for the next step instead of returning it to the kernel.
The cost is that a process keeps its freed heap (its RSS falls less after a peak).

glibc reads ``GLIBC_TUNABLES`` only when a process starts, so an entry point calls
:func:`reexec_with_malloc_tunables` before anything else: it replaces the process by the same
command line with the variable set, once. Nothing happens off Linux/glibc (< 2.35 lacks
``hugetlb``), when the variable already names these tunables, or with
``EXUMI_MALLOC_TUNING=0``.
"""

from __future__ import annotations

import os
import platform
import sys

__all__ = ["TUNABLES", "malloc_tunables_env", "reexec_with_malloc_tunables"]

TUNABLES = {
    "glibc.malloc.hugetlb": "1",
    "glibc.malloc.trim_threshold": str(16 << 30),
    "glibc.malloc.top_pad": str(256 << 20),
}
_MARKER = "EXUMI_MALLOC_REEXEC"


def _glibc_supports_hugetlb() -> bool:
    if sys.platform != "linux":
        return False
    name, version = platform.libc_ver()
    if name != "glibc":
        return False
    try:
        major, minor = (int(x) for x in version.split(".")[:2])
    except ValueError:
        return False
    return (major, minor) >= (2, 35)


def malloc_tunables_env(environ: dict | None = None) -> dict[str, str] | None:
    """The environment to re-execute with (``GLIBC_TUNABLES`` extended by :data:`TUNABLES`),
    or None when nothing should change (see the module docstring)."""
    env = dict(os.environ if environ is None else environ)
    if env.get("EXUMI_MALLOC_TUNING", "1") == "0" or env.get(_MARKER) == "1":
        return None
    if not _glibc_supports_hugetlb():
        return None
    current = env.get("GLIBC_TUNABLES", "")
    present = {item.split("=", 1)[0] for item in current.split(":") if item}
    missing = [f"{k}={v}" for k, v in TUNABLES.items() if k not in present]
    if not missing:
        return None
    env["GLIBC_TUNABLES"] = ":".join([*(x for x in current.split(":") if x), *missing])
    env[_MARKER] = "1"
    return env


def reexec_with_malloc_tunables() -> None:
    """Replace this process by the same command line with :data:`TUNABLES` set, or return
    (no change needed or possible). Call it first in an entry point's ``__main__`` block,
    before any thread starts."""
    env = malloc_tunables_env()
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    argv = [sys.executable, *sys.orig_argv[1:]]
    try:
        os.execve(sys.executable, argv, env)
    except OSError:  # e.g. an interpreter path that cannot be executed again: run untuned
        return
