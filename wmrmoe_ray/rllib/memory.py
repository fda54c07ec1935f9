"""Keep the planner's working memory in the env runner process (Linux / glibc only).

One GMM-CCEM decision allocates and frees some tens of MiB of tensors (candidates, latent rollouts,
EM statistics). glibc serves allocations above its mmap threshold with fresh ``mmap`` pages and
returns them, and trims the heap's free top, on every ``free``: the runner's resident memory then
swings by that amount with every plan, and steps up when the planner takes over from the prefill
(`wmrmoe bench soak`). :func:`keep_freed_memory` raises both thresholds, so that memory freed
after the planner's warm-up stays with the process and is reused by the next plan: the runner's
footprint is reached at its start instead of growing later, and a real leak shows as growth.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD = -1  # glibc mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's maximum on 64-bit
TRIM_THRESHOLD = 1024 * 1024 * 1024


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds in this process; False where that is not possible
    (not Linux, another C library), which changes nothing else."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
