"""Keeps freed memory in the process instead of handing it back to the OS at once (glibc).

The env step and the learner's update allocate tensors of a few MB to a few tens of MB, many
times a second. By default glibc serves those from fresh ``mmap`` regions or trims them off
the heap when freed, so the next step touches new pages and pays a page fault for each 4 KiB,
which on a virtual machine can cost more than the arithmetic. Raising the mmap threshold to
its maximum (32 MiB) and the trim threshold to 1 GiB keeps those pages mapped for reuse.
Measured on the 2-core CI-class VM (A/B, alternating runs): a 16-agent ``MAMECSLoss`` update at
batch 1024 about 25% faster, the 1024 x 16 env step 10-20% faster.

Only the entry points call it (training, evaluation, the benchmarks, the test session), never
an import: the setting is process-wide. ``MAMECS_TUNE_MALLOC=0`` leaves glibc's defaults.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's upper limit on 64-bit systems
TRIM_THRESHOLD = 1 << 30


def tune_malloc() -> bool:
    """Applies the thresholds above; returns whether they were applied (glibc on Linux only)."""
    if os.environ.get("MAMECS_TUNE_MALLOC", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
