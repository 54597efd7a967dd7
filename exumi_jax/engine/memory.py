"""Give freed host memory back to the OS after compilation.

Compiling the paper-size step allocates a GB or more of small compiler objects on the C heap; after
they are freed, glibc keeps the pages, and the step's own buffers (allocated afterwards, large,
mostly ``mmap``-ed) do not reuse them, so the peak RSS is the sum of both. ``malloc_trim`` after
the first step returns those pages, lowering the peak RSS by about the compiler's heap. A no-op where the C library has no ``malloc_trim`` (macOS, musl).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc

__all__ = ["release_host_memory", "rss_gb"]


def release_host_memory(clear_jax_caches: bool = False) -> bool:
    """Collect Python garbage and trim the C heap; True when ``malloc_trim`` ran.

    ``clear_jax_caches`` also drops every compiled JAX program: right after an eager model
    init that is the hundreds of small per-shape initialiser programs (paper size: 0.3 GB),
    but it would also drop a compiled train step, so use it before compiling one."""
    if clear_jax_caches:
        import jax

        jax.clear_caches()
    gc.collect()
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        trim = libc.malloc_trim
    except (OSError, AttributeError, TypeError):
        return False
    trim.argtypes = [ctypes.c_size_t]
    trim(0)
    return True


def rss_gb() -> tuple[float, float]:
    """``(current, peak)`` resident set size of this process in GB (Linux ``/proc``; NaN
    elsewhere)."""
    vals = {"VmRSS": float("nan"), "VmHWM": float("nan")}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                key = line.split(":")[0]
                if key in vals:
                    vals[key] = int(line.split()[1]) / 1e6
    except OSError:
        pass
    return vals["VmRSS"], vals["VmHWM"]
