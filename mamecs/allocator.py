"""Memory placement for the hot path: glibc's thresholds, and huge pages for the raster.

``tune_malloc`` keeps freed memory in the process instead of handing it back to the OS at once.

The env step and the learner's update allocate tensors of a few MB to a few tens of MB, many
times a second. By default glibc serves those from fresh ``mmap`` regions or trims them off
the heap when freed, so the next step touches new pages and pays a page fault for each 4 KiB,
which on a virtual machine can cost more than the arithmetic. Raising the mmap threshold to
its maximum (32 MiB) and the trim threshold to 1 GiB keeps those pages mapped for reuse.
Measured on the 2-core CI-class VM (A/B, alternating runs): a 16-agent ``MAMECSLoss`` update at
batch 1024 about 25% faster, the 1024 x 16 env step 10-20% faster.

Only the entry points call it (training, evaluation, the benchmarks, the test session), never
an import: the setting is process-wide. ``MAMECS_TUNE_MALLOC=0`` leaves glibc's defaults.

``zeros_on_huge_pages`` allocates a large buffer that is read at scattered places every step
(the coverage raster, tens of MB at 1024 environments) on 2 MiB pages where the kernel allows
them (Linux transparent huge pages in ``madvise`` or ``always`` mode), so that those reads do
not each miss the TLB. Measured at 1024 x 16 on the 2-core VM with the compiled step, 4
alternating runs with torch's switch for huge pages on every large buffer
(``THP_MEM_ALLOC_ENABLE``) off and on: 31-33 ms per step against 25 ms; with this function for
the raster alone, 26-27 ms. Elsewhere it is plain ``torch.zeros``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys

import torch

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's upper limit on 64-bit systems
TRIM_THRESHOLD = 1 << 30
HUGE_PAGE = 2 << 20
_MADV_HUGEPAGE = 14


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


def zeros_on_huge_pages(numel: int, device: torch.device) -> torch.Tensor:
    """A zeroed uint8 tensor [numel], on transparent huge pages where possible (CPU, Linux)."""
    if device.type != "cpu" or numel < 2 * HUGE_PAGE or not sys.platform.startswith("linux"):
        return torch.zeros(numel, dtype=torch.uint8, device=device)
    # The advice only applies to pages not touched yet: those of a fresh mapping, which glibc
    # makes for a buffer this large (above its mmap threshold, 32 MiB after tune_malloc);
    # a smaller one from the heap may stay on 4 KiB pages. The spare page aligns the start.
    buffer = torch.empty(numel + HUGE_PAGE, dtype=torch.uint8)
    offset = -buffer.data_ptr() % HUGE_PAGE
    tensor = buffer[offset : offset + numel]
    madvise = _madvise()
    if madvise is not None:  # without it: 4 KiB pages, the same result
        madvise(tensor.data_ptr(), numel - numel % HUGE_PAGE, _MADV_HUGEPAGE)
    return tensor.zero_()


@functools.cache
def _madvise():
    name = ctypes.util.find_library("c")
    try:
        madvise = ctypes.CDLL(name).madvise
    except (OSError, AttributeError, TypeError):
        return None
    madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    madvise.restype = ctypes.c_int
    return madvise
