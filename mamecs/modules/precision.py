"""The arithmetic of a critic's forward: float32, or bfloat16 mixed precision.

Under ``bfloat16`` a critic runs its layers under ``torch.autocast``: matrix products take
bfloat16 inputs and accumulate in float32, while the parameters (and so the optimiser's
state) stay float32. Its outputs are float32 all the same: the Q head and the attention
softmax run in float32 on the bfloat16 features, since the policy gradient works with
differences of Q between actions, which bfloat16's 8-bit significand would round away
(Q near 50 would move in steps of 0.25).

On a CPU with AMX tiles (Intel Sapphire Rapids and later) a bfloat16 product runs on the
tile unit, about 4x the float32 rate at the critic's sizes, so the update is faster
(``experiments/bench_train.py`` measures both). Elsewhere on a CPU bfloat16 would be
emulated and slower, so ``auto`` picks it only on such a CPU, and float32 on every other
device.
"""

from __future__ import annotations

import contextlib
import functools

import torch

PRECISIONS = ("auto", "float32", "bfloat16")


@functools.cache
def cpu_has_amx() -> bool:
    """Whether this CPU multiplies bfloat16 matrices natively (AMX tiles)."""
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)  # torch's own CPUID check
    return bool(probe is not None and probe())


def check_precision(precision: str) -> str:
    """``precision`` itself, if it is one of ``PRECISIONS``; else a ValueError naming it."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return precision


def resolve_precision(precision: str, device: torch.device) -> str:
    """``"float32"`` or ``"bfloat16"``: what ``precision`` means on ``device``."""
    if check_precision(precision) != "auto":
        return precision
    return "bfloat16" if device.type == "cpu" and cpu_has_amx() else "float32"


def autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """The context a forward at ``precision`` runs in on ``device``; nothing for float32,
    so that a caller's own autocast region is left as it is."""
    if resolve_precision(precision, device) == "float32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def float32(device: torch.device) -> contextlib.AbstractContextManager:
    """A region computed in float32 inside an autocast one (its inputs must be float32)."""
    return torch.autocast(device.type, enabled=False)
