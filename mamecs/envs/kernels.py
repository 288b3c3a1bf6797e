"""Compiled CPU kernels of the simulator's hot path (numba), loops over environments.

On a CPU, a step written as whole-tensor torch ops makes a temporary of every intermediate
(each several MB at 1024 environments) and spends its time moving them through memory. These
kernels compute the same quantities with one pass per environment and no batch-sized
temporaries, the environments split across threads. Each kernel is the counterpart of torch
code that stays the reference, and the code used on other devices;
``tests/envs/test_kernels.py`` checks each pair on the same inputs:

* ``stamp_discs`` <-> ``CoverageRaster.stamp``: the same covered cells, counts and seen
  areas, and new areas equal up to the order of a float64 sum;
* ``known_around`` <-> ``CoverageRaster.known_around``: equal;
* ``advance_bodies`` <-> ``ExplorationEnv._action_force``, ``_contact_force``, ``_integrate``,
  ``_collisions`` and ``_advance``'s move of the trail;
* ``observe`` <-> ``ExplorationEnv._observe``.

A step runs none of these: ``step_kernel.step_envs`` takes each environment through the
whole step with their per-environment parts (``_move_env``, ``_stamp_env``,
``_observe_env``). ``stamp_discs`` and ``observe`` still serve the reset and the raster's
own stamps; ``advance_bodies``, the physics alone, is there so that the tests can pin it
against torch's without the rest of a step.

The compiled raster keeps one bit per cell (``CoverageRaster``'s compiled layout), the torch
one a byte; the arithmetic follows the torch code's order and precision (float64 for the
raster's inside test, float32 for the bodies), so the covered cells agree exactly. Physics
agrees to float32 rounding only: torch's vectorised ``norm`` and ``softplus`` round
differently from libm, and the stiff contact forces amplify those differences over an
episode, so the two backends' trajectories part while their statistics agree.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
import torch
from llvmlite import ir
from numba import njit, prange
from numba.core import cgutils, types
from numba.extending import intrinsic

_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)
_ONE = np.uint64(1)
WORD_BITS = 64  # cells per word of the compiled raster
STAMP_CHUNKS = 64  # the stamp's environments are split in this many chunks, at most
OBSERVE_CHUNKS = 64  # and the observation's, each chunk with its own scratch
# A squared distance this much (relatively) beyond a threshold's square is beyond it after
# the square root and float32 rounding too (their relative error is below 1e-7).
_SLACK = 1.0001
BACKENDS = ("auto", "torch", "numba")


class RasterGrid(NamedTuple):
    """What the compiled stamp needs of a ``CoverageRaster`` for discs of one radius; the
    names are ``CoverageRaster._disc_rows``'s."""

    g: int  # cells per side
    pad: int  # blank rows above and below the map
    n_rows: int  # rows a disc may cross
    row_words: int  # words per row of the compiled (bit) raster
    row_y: np.ndarray  # [G + 2 pad] float64, cell-center heights (inf off the map)
    first_shift: float  # a disc's first row is ceil(y * inv_ch + first_shift)
    inv_ch: float
    col_shift: float  # its center's column is x * inv_cw - col_shift
    inv_cw: float
    cell_width: float
    xmin: float
    r2: float  # the radius squared
    hair: float  # in cells: moves a run's computed ends outward


def resolve_backend(backend: str, device: torch.device) -> str:
    """``"numba"`` or ``"torch"``: what ``backend`` means on ``device`` (auto: numba on a CPU)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "numba" if device.type == "cpu" else "torch"
    if backend == "numba" and device.type != "cpu":
        raise ValueError(f"backend='numba' runs on the CPU only, got device {device}")
    return backend


def set_threads(threads: int) -> None:
    """Uses ``threads`` threads in the kernels (numba's pool, apart from torch's)."""
    start_threads()  # numba's first set_num_threads would start the pool itself
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))


_pool_started = False


def start_threads() -> None:
    """Starts numba's thread pool now, leaving torch's thread count as it was.

    Where numba's threading layer is OpenMP, it shares the OpenMP runtime with torch, and
    starting its pool (its first parallel launch, or its first ``set_num_threads``) sets
    that runtime's thread count to one per core: a ``torch.set_num_threads`` made before
    it was silently undone (measured: 1 became 2 at the first env reset). ``set_threads``
    and ``CoverageRaster`` (when it picks the numba backend) call this first, so the order
    of a program's thread settings and its first env step does not matter.
    """
    global _pool_started
    if _pool_started:
        return
    threads = torch.get_num_threads()
    _touch(np.zeros(1))
    torch.set_num_threads(threads)
    _pool_started = True


@njit(parallel=True, cache=True)
def _touch(x):
    """The smallest parallel kernel: launching it starts the pool."""
    for i in prange(x.shape[0]):
        x[i] = 0.0


@intrinsic
def _prefetch(typingctx, array, index):
    """Asks the CPU to fetch the cache line of ``array[index]`` (1-D) ahead of its use.

    A hint only (LLVM's ``llvm.prefetch``): it never faults, changes no value, and makes
    nothing wait. The raster is tens of MB at 1024 environments and each environment's
    reads are scattered over it, so the kernels fetch the next environment's lines while
    they work on this one's instead of stalling on every miss.
    """

    def codegen(context, builder, signature, args):
        array_type = signature.args[0]
        view = context.make_array(array_type)(context, builder, args[0])
        pointer = cgutils.get_item_pointer(
            context, builder, array_type, view, [args[1]], wraparound=False
        )
        i8_pointer, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        hint = cgutils.get_or_insert_function(
            builder.module,
            ir.FunctionType(ir.VoidType(), [i8_pointer, i32, i32, i32]),
            "llvm.prefetch.p0",
        )
        # read, keep in all cache levels, data (not instruction) cache
        flags = [ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)]
        builder.call(hint, [builder.bitcast(pointer, i8_pointer), *flags])
        return context.get_dummy_value()

    return types.void(array, index), codegen


@intrinsic
def _popcount(typingctx, word):
    """The number of set bits of a uint64 (LLVM's ``ctpop``: one instruction on x86-64)."""

    def codegen(context, builder, signature, args):
        count = builder.module.declare_intrinsic("llvm.ctpop", [ir.IntType(64)])
        return builder.call(count, [args[0]])

    return types.uint64(types.uint64), codegen


@intrinsic
def _lowest_bit(typingctx, word):
    """The index of the lowest set bit of a nonzero uint64 (LLVM's ``cttz``)."""

    def codegen(context, builder, signature, args):
        i64, i1 = ir.IntType(64), ir.IntType(1)
        count = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(i64, [i64, i1]), "llvm.cttz.i64"
        )
        return builder.call(count, [args[0], ir.Constant(i1, 1)])  # 1: zero is not an input

    return types.uint64(types.uint64), codegen


@njit(inline="always", boundscheck=False, cache=True)
def _disc_runs(x, y, first, column, grid, run_lo, run_hi):
    """First and last column of the cells of the disc at (x, y) in each of its candidate
    rows ``first`` .. ``first + n_rows - 1``, into ``run_lo`` and ``run_hi`` [n_rows]; (1, 0)
    for a row with none.

    ``CoverageRaster._disc_rows`` row by row: the ends from the circle's equation, moved out
    by a hair, then in by one where the end cell's center fails the inside test. The loop has
    no branch (its choices are selects), so the compiler vectorises it: its square roots
    would otherwise take a good part of a stamp.
    """
    r2, cw, xmin, hair, inv_cw = grid.r2, grid.cell_width, grid.xmin, grid.hair, grid.inv_cw
    last_column = grid.g - 1.0
    for k in range(run_lo.shape[0]):
        row_y = grid.row_y[first + k]
        dy2 = (row_y - y) * (row_y - y)  # infinite on the padding rows
        half = math.sqrt(max(r2 - dy2, 0.0)) * inv_cw
        lo = np.ceil((column - hair) - half)
        t = (lo + 0.5) * cw + xmin - x
        lo = lo + 1.0 if t * t + dy2 - r2 > 0.0 else lo
        neg_hi = np.ceil((-column - hair) - half)
        t = (-neg_hi + 0.5) * cw + xmin - x
        neg_hi = neg_hi + 1.0 if t * t + dy2 - r2 > 0.0 else neg_hi
        # Clamped to the grid as floats, so that no far-off center overflows an int.
        lo, hi = max(lo, 0.0), min(-neg_hi, last_column)
        empty = not (dy2 <= r2 and lo <= hi)
        run_lo[k] = 1 if empty else np.int64(lo)
        run_hi[k] = 0 if empty else np.int64(hi)


@njit(inline="always", boundscheck=False, cache=True)
def _bits(first, last):
    """A word with bits first..last set (0 <= first <= last <= 63)."""
    return (_ALL << np.uint64(first)) & (_ALL >> np.uint64(63 - last))


@njit(inline="always", boundscheck=False, cache=True)
def _first_row(x, y, grid):
    """A disc's first candidate row (the raster's padded rows) and its center's column in
    cell-center units, as ``CoverageRaster._disc_rows``; row -1 for a center that is not
    a number."""
    if not (math.isfinite(x) and math.isfinite(y)):
        return -1, 0.0  # the caller rejects these; never index with one
    first = int(min(max(np.ceil(y * grid.inv_ch + grid.first_shift), 0.0), grid.g + grid.pad))
    return first, x * grid.inv_cw - grid.col_shift


@njit(inline="always", boundscheck=False, cache=True)
def _prefetch_discs(env, centers, active, grid):
    """Prefetches the lines of ``env`` under the ``active`` discs' rows: what
    ``stamp_discs`` will read for this environment."""
    for d in range(active.shape[0]):
        if active[d]:
            first, column = _first_row(np.float64(centers[d, 0]), np.float64(centers[d, 1]), grid)
            if first >= 0:
                word = int(min(max(column, 0.0), grid.g - 1.0)) >> 6
                for r in range(first, first + grid.n_rows, 2):  # two rows a line, as a rule
                    _prefetch(env, r * grid.row_words + word)


class StampScratch(NamedTuple):
    """One chunk of environments' scratch for ``_stamp_env``: zero bitmaps and counts, left
    zero by every stamp, and the list of claims of the environment in hand."""

    claimed: np.ndarray  # [words] uint64: this call's fresh cells of the environment
    again: np.ndarray  # [words] uint64: those claimed more than once
    claims: np.ndarray  # [words * 64] uint16: claims per cell, for the 1/k shares
    claim_disc: np.ndarray  # [n * n_rows * width] int64: every (disc, word, fresh bits)
    claim_word: np.ndarray
    claim_bits: np.ndarray  # uint64
    run_lo: np.ndarray  # [n_rows] int64: a disc's runs, one per candidate row
    run_hi: np.ndarray


@njit(inline="always", boundscheck=False, cache=True)
def _stamp_scratch(chunk, scratch, claims, n, grid):
    """Chunk ``chunk``'s ``StampScratch`` for ``n`` discs per environment, from the caller's
    zero ``scratch`` [chunks, 2 * words] and ``claims`` [chunks, words * 64]."""
    words = scratch.shape[1] // 2
    width = (int(2.0 * math.sqrt(grid.r2) * grid.inv_cw) + 3) // 64 + 2  # words a run touches
    size = n * grid.n_rows * width
    return StampScratch(
        scratch[chunk, :words],
        scratch[chunk, words:],
        claims[chunk],
        np.empty(size, np.int64),
        np.empty(size, np.int64),
        np.empty(size, np.uint64),
        np.empty(grid.n_rows, np.int64),
        np.empty(grid.n_rows, np.int64),
    )


@njit(parallel=True, boundscheck=False, cache=True)
def stamp_discs(bits, covered, centers, active, grid, new_cells, seen_cells, scratch, claims):
    """``CoverageRaster.stamp`` on the compiled raster ``bits`` [B, words] uint64 (a bit per
    cell); writes the cells each disc [B, N] covers first (a cell claimed by k discs counts
    1/k to each) and had seen, and adds the fresh cells to ``covered`` [B].

    ``grid``: the raster's constants for this radius (``RasterGrid``). ``scratch``
    [STAMP_CHUNKS, 2 * words] uint64 and ``claims`` [STAMP_CHUNKS, words * 64] uint16 are
    zero and left zero: one row per chunk of environments, kept by the caller so that no
    call zeroes megabytes.
    """
    b, n = active.shape
    chunks = min(b, STAMP_CHUNKS)
    for chunk in prange(chunks):
        work = _stamp_scratch(chunk, scratch, claims, n, grid)
        last = (chunk + 1) * b // chunks - 1
        for e in range(chunk * b // chunks, last + 1):
            if e < last:
                _prefetch_discs(bits[e + 1], centers[e + 1], active[e + 1], grid)
            covered[e] += _stamp_env(
                bits[e], centers[e], active[e], grid, new_cells[e], seen_cells[e], work
            )


@njit(boundscheck=False, cache=True)
def _stamp_env(env, centers, active, grid, new_cells, seen_cells, work):
    """``stamp_discs`` for one environment: its raster ``env`` [words], discs ``centers``
    [N, 2] where ``active`` [N], into ``new_cells`` and ``seen_cells`` [N]; returns how many
    cells it covered first.

    Each disc row is one run of cells, a word or two of the raster. The discs' fresh
    cells (inside and not covered before this call) are gathered in a scratch bitmap and
    only then added to the raster, so that every disc sees the coverage from before the
    call, as the torch stamp does. A second bitmap marks the cells claimed twice or more;
    only those are counted, cell by cell, from the list of claims, for their 1/k shares.
    """
    n_rows, row_words = grid.n_rows, grid.row_words
    claimed, again = work.claimed, work.again
    claim_disc, claim_word, claim_bits = work.claim_disc, work.claim_word, work.claim_bits
    run_lo, run_hi = work.run_lo, work.run_hi
    n_claims = 0
    shared = False
    for d in range(active.shape[0]):
        new_cells[d] = 0.0
        seen_cells[d] = 0.0
        x, y = np.float64(centers[d, 0]), np.float64(centers[d, 1])
        first, column = _first_row(x, y, grid)
        if not active[d] or first < 0:
            continue
        inside = 0
        fresh = np.uint64(0)
        _disc_runs(x, y, first, column, grid, run_lo, run_hi)
        for k in range(n_rows):
            lo, hi = run_lo[k], run_hi[k]
            if hi < lo:
                continue
            inside += hi - lo + 1
            for w in range(lo >> 6, (hi >> 6) + 1):
                i = (first + k) * row_words + w
                new = _bits(max(lo - 64 * w, 0), min(hi - 64 * w, 63)) & ~env[i]
                if new == 0:
                    continue
                seen = claimed[i]
                if new & seen:
                    again[i] |= new & seen
                    shared = True
                claimed[i] = seen | new
                fresh += _popcount(new)
                claim_disc[n_claims], claim_word[n_claims] = d, i
                claim_bits[n_claims] = new
                n_claims += 1
        new_cells[d] = np.float64(fresh)
        seen_cells[d] = np.float64(inside) - np.float64(fresh)
    if shared:
        _share_claims(
            claim_disc[:n_claims],
            claim_word[:n_claims],
            claim_bits[:n_claims],
            again,
            work.claims,
            new_cells,
        )
    total = np.uint64(0)
    for c in range(n_claims):
        i = claim_word[c]
        fresh = claimed[i]  # 0 once this word is added, for its later claims
        total += _popcount(fresh)
        env[i] |= fresh
        claimed[i] = 0
        again[i] = 0
    return np.int64(total)


@njit(boundscheck=False, cache=True)
def _cover_discs(env, centers, count, grid, run_lo, run_hi):
    """Covers the first ``count`` discs of ``centers`` [M, 2] in one environment's raster
    ``env``, without the stamp's shares (nobody is credited); returns the cells covered
    first. ``run_lo`` and ``run_hi`` [grid.n_rows] are scratch."""
    total = 0
    for d in range(count):
        x, y = np.float64(centers[d, 0]), np.float64(centers[d, 1])
        first, column = _first_row(x, y, grid)
        if first < 0:
            continue
        _disc_runs(x, y, first, column, grid, run_lo, run_hi)
        for k in range(grid.n_rows):
            lo, hi = run_lo[k], run_hi[k]
            if hi < lo:
                continue
            for w in range(lo >> 6, (hi >> 6) + 1):
                i = (first + k) * grid.row_words + w
                new = _bits(max(lo - 64 * w, 0), min(hi - 64 * w, 63)) & ~env[i]
                total += _popcount(new)
                env[i] |= new
    return np.int64(total)


@njit(inline="always", boundscheck=False, cache=True)
def _share_claims(disc, word, fresh, again, claims, new_cells):
    """Takes from each disc [N] of one environment the surplus 1 - 1/k of every fresh cell
    that k >= 2 discs claimed (the bits of ``again``), from the stamp's list of claims
    (disc, word, fresh bits); ``claims`` [cells] uint16 is zero scratch, left zero."""
    for stage in range(3):  # count the claims, share them, clear the counts
        for c in range(disc.shape[0]):
            i = word[c]
            shared = fresh[c] & again[i]
            surplus = 0.0
            while shared != 0:
                cell = i * 64 + np.int64(_lowest_bit(shared))
                shared &= shared - _ONE
                if stage == 0:
                    claims[cell] += 1
                elif stage == 1:
                    surplus += 1.0 - 1.0 / np.float64(claims[cell])
                else:
                    claims[cell] = 0
            new_cells[disc[c]] -= surplus


@njit(inline="always", boundscheck=False, cache=True)
def _cell(center, offset, origin, width, g):
    """The grid index along one axis of the point ``center + offset`` (float32 arithmetic,
    as ``CoverageRaster.known_around``), or -1 off the map (or not a number)."""
    index = np.floor((center + offset - origin) / width)
    return int(index) if 0 <= index < g else -1


@njit(inline="always", boundscheck=False, cache=True)
def _patch(env, cx, cy, offsets, x0, y0, fcw, fch, g, pad, row_words, cols, out, at):
    """Writes into ``out[at : at + P * P]`` 1 where the patch point is known (covered or off
    the map), else 0; ``cols`` [P] is scratch."""
    p = offsets.shape[0]
    for j in range(p):
        cols[j] = _cell(cx, offsets[j], x0, fcw, g)
    for i in range(p):
        row = _cell(cy, offsets[i], y0, fch, g)
        base = (row + pad) * row_words
        for j in range(p):
            c = cols[j]
            known = row < 0 or c < 0 or (env[base + (c >> 6)] >> np.uint64(c & 63)) & _ONE
            out[at + i * p + j] = 1 if known else 0


@njit(inline="always", boundscheck=False, cache=True)
def _prefetch_patch(env, cy, offsets, y0, fch, g, pad, row_words):
    """Prefetches the lines of ``env`` that ``_patch`` will read around height cy: a whole
    row is half a line."""
    for i in range(offsets.shape[0]):
        row = _cell(cy, offsets[i], y0, fch, g)
        if row >= 0:
            _prefetch(env, (row + pad) * row_words)


@njit(parallel=True, boundscheck=False, cache=True)
def known_around(bits, centers, offsets, xmin, ymin, cw, ch, g, pad, row_words, out):
    """``CoverageRaster.known_around`` into ``out`` [B, N, P * P] uint8: whether the point
    ``center + (offsets[j], offsets[i])`` lies in a covered cell or off the map."""
    b, n = centers.shape[:2]
    x0, y0, fcw, fch = np.float32(xmin), np.float32(ymin), np.float32(cw), np.float32(ch)
    for e in prange(b):
        cols = np.empty(offsets.shape[0], np.int64)
        for a in range(n):
            _patch(
                bits[e],
                centers[e, a, 0],
                centers[e, a, 1],
                offsets,
                x0,
                y0,
                fcw,
                fch,
                g,
                pad,
                row_words,
                cols,
                out[e, a],
                0,
            )


@njit(inline="always", boundscheck=False, cache=True)
def _push(dx, dy, dist_min, strength, margin, cutoff):
    """MPE's soft contact force on a body at offset (dx, dy) from another, as in
    ``ExplorationEnv._contact_force``: strength * margin * softplus(z) / d with
    z = -(d - d_min) / margin, and 0 where z < -cutoff."""
    # Most pairs are far: a squared distance beyond the cutoff's reach (with a slack far
    # above float32 rounding) answers 0 before the square root.
    d2 = np.float64(dx) * dx + np.float64(dy) * dy
    reach = np.float64(dist_min) + np.float64(cutoff) * np.float64(margin)
    if d2 > reach * reach * _SLACK:
        return np.float32(0.0), np.float32(0.0)
    dist = max(np.float32(math.sqrt(d2)), np.float32(1e-9))
    z = -(dist - dist_min) / margin
    # torch's softplus, log1p(exp(z)) below its threshold 20; below -15, log1p(y) = y within
    # float32 rounding, and below -104 exp(z) is below float32's smallest number.
    if z < -cutoff or z < np.float32(-104.0):
        return np.float32(0.0), np.float32(0.0)
    if z > np.float32(20.0):
        soft = z
    elif z < np.float32(-15.0):
        soft = np.float32(math.exp(z))
    else:
        soft = np.float32(math.log1p(math.exp(z)))
    scale = strength * (margin * soft) / dist
    return scale * dx, scale * dy


@njit(inline="always", boundscheck=False, cache=True)
def _pushes(x, y, bodies, present, skip, gap, strength, margin, cutoff):
    """The summed contact force on a body at (x, y) from the ``present`` [M] ``bodies``
    [M, 2] other than index ``skip``, summed in index order as torch's ``.sum``."""
    sx, sy = np.float32(0.0), np.float32(0.0)
    for j in range(bodies.shape[0]):
        if present[j] and j != skip:
            px, py = _push(x - bodies[j, 0], y - bodies[j, 1], gap, strength, margin, cutoff)
            sx += px
            sy += py
    return sx, sy


@njit(inline="always", boundscheck=False, cache=True)
def _touching(x, y, bodies, present, skip, gap):
    """How many of the ``present`` bodies other than ``skip`` are closer than ``gap``."""
    count = 0
    for j in range(bodies.shape[0]):
        if present[j] and j != skip:
            dx, dy = x - bodies[j, 0], y - bodies[j, 1]
            d2 = np.float64(dx) * dx + np.float64(dy) * dy
            if d2 <= np.float64(gap) * gap * _SLACK:  # else surely apart: no square root
                count += np.float32(math.sqrt(d2)) < gap
    return np.float32(count)


class Physics(NamedTuple):
    """The physics' constants, each a float32 rounded from the float64 value that torch
    would round (``ExplorationEnv._physics``)."""

    strength: np.float32  # the contact force; 0 turns contacts off
    margin: np.float32
    cutoff: np.float32  # in margins beyond touching
    agent_gap: np.float32  # bodies touch at these distances
    obstacle_gap: np.float32
    keep: np.float32  # 1 - damping
    mass: np.float32
    dt: np.float32
    max_speed: np.float32
    low: np.float32  # the walls
    high: np.float32


@njit(parallel=True, boundscheck=False, cache=True)
def advance_bodies(
    pos,
    vel,
    trail,
    active,
    actions,
    moves,
    action_force,
    obstacles,
    obstacle_active,
    physics,
    wall_hit,
    agent_hits,
    obstacle_hits,
):
    """``ExplorationEnv``'s physics in place on ``pos``, ``vel`` [B, N, 2] float32: contact
    forces (when ``physics.strength`` > 0; zero past ``cutoff`` margins beyond touching),
    integration with the speed cap and walls, then the collision counts [B, N] at the new
    positions (as ``_contact_force``, ``_integrate`` and ``_collisions``). ``trail``
    [B, N, k, 2] moves up one place and takes each slot's position from before the move,
    as ``ExplorationEnv._advance``'s concatenation does.

    The actions' force: discrete ``actions`` [B, N] index the rows of ``moves`` [K, 2] (the
    directions times the force scale; an index out of range is clamped, as in
    ``_action_force``), or with ``moves`` empty, ``action_force`` [B, N, 2] holds it.
    """
    n = active.shape[1]
    for e in prange(active.shape[0]):
        force = np.empty((n, 2), np.float32)  # _move_env zeroes it
        _move_env(
            e,
            pos,
            vel,
            trail,
            active,
            actions,
            moves,
            action_force,
            obstacles,
            obstacle_active,
            physics,
            wall_hit[e],
            agent_hits[e],
            obstacle_hits[e],
            force,
        )


@njit(boundscheck=False, cache=True)
def _move_env(
    e,
    pos,
    vel,
    trail,
    active,
    actions,
    moves,
    action_force,
    obstacles,
    obstacle_active,
    physics,
    wall_hit,
    agent_hits,
    obstacle_hits,
    force,
):
    """``advance_bodies`` for environment ``e`` (the inputs whole, the hit counts [N] its
    own); ``force`` [N, 2] float32 is scratch."""
    f32, ph = np.float32, physics
    n, length, n_moves = active.shape[1], trail.shape[2], moves.shape[0]
    for i in range(n):
        for t in range(length - 1):
            trail[e, i, t, 0], trail[e, i, t, 1] = trail[e, i, t + 1, 0], trail[e, i, t + 1, 1]
        trail[e, i, length - 1, 0], trail[e, i, length - 1, 1] = pos[e, i, 0], pos[e, i, 1]
    force[:] = 0.0
    if ph.strength > 0:
        for i in range(n):
            if active[e, i]:
                x, y = pos[e, i, 0], pos[e, i, 1]
                sx, sy = _pushes(
                    x, y, pos[e], active[e], i, ph.agent_gap, ph.strength, ph.margin, ph.cutoff
                )
                ox, oy = _pushes(
                    x,
                    y,
                    obstacles[e],
                    obstacle_active[e],
                    -1,
                    ph.obstacle_gap,
                    ph.strength,
                    ph.margin,
                    ph.cutoff,
                )
                force[i, 0], force[i, 1] = sx + ox, sy + oy
    for i in range(n):
        wall_hit[i] = 0.0
        if not active[e, i]:
            vel[e, i, 0] = 0.0
            vel[e, i, 1] = 0.0
            continue
        if n_moves > 0:
            move = min(max(actions[e, i], 0), n_moves - 1)
            ax, ay = moves[move, 0], moves[move, 1]
        else:
            ax, ay = action_force[e, i, 0], action_force[e, i, 1]
        vx = vel[e, i, 0] * ph.keep + (ax + force[i, 0]) / ph.mass * ph.dt
        vy = vel[e, i, 1] * ph.keep + (ay + force[i, 1]) / ph.mass * ph.dt
        speed = f32(math.sqrt(np.float64(vx) * vx + np.float64(vy) * vy))
        cap = ph.max_speed / max(speed, ph.max_speed)
        vx, vy = vx * cap, vy * cap
        mx, my = pos[e, i, 0] + vx * ph.dt, pos[e, i, 1] + vy * ph.dt
        low, high = ph.low, ph.high
        out_x, out_y = (mx <= low) or (mx >= high), (my <= low) or (my >= high)
        pos[e, i, 0] = min(max(mx, low), high)
        pos[e, i, 1] = min(max(my, low), high)
        vel[e, i, 0] = f32(0.0) if out_x else vx
        vel[e, i, 1] = f32(0.0) if out_y else vy
        wall_hit[i] = 1.0 if (out_x or out_y) else 0.0
    for i in range(n):
        agent_hits[i] = 0.0
        obstacle_hits[i] = 0.0
        if active[e, i]:
            x, y = pos[e, i, 0], pos[e, i, 1]
            agent_hits[i] = _touching(x, y, pos[e], active[e], i, ph.agent_gap)
            obstacle_hits[i] = _touching(
                x, y, obstacles[e], obstacle_active[e], -1, ph.obstacle_gap
            )


@njit(inline="always", boundscheck=False, cache=True)
def _distance(dx, dy):
    """float32 of the exact length of (dx, dy), as the torch code's rounding in float32."""
    return np.float32(math.sqrt(np.float64(dx) * dx + np.float64(dy) * dy))


@njit(inline="always", boundscheck=False, cache=True)
def _keep_nearest(d, j, kept, k, order, dists):
    """Offers entity j at distance d to the list ``order`` / ``dists`` of the ``kept`` <= k
    nearest so far, nearest first; returns the new length. Offered in slot order, equal
    distances stay in slot order (as ``ExplorationEnv._nearest``'s stable sort)."""
    if kept == k and d >= dists[k - 1]:
        return kept
    at = kept if kept < k else k - 1  # a full list drops its farthest
    kept = min(kept + 1, k)
    while at > 0 and dists[at - 1] > d:
        dists[at], order[at] = dists[at - 1], order[at - 1]
        at -= 1
    dists[at], order[at] = d, j
    return kept


class View(NamedTuple):
    """What an agent observes, and of which raster (``ExplorationEnv._view``)."""

    scale: np.float32  # the map size
    max_speed: np.float32
    lifetime: int
    max_steps: int
    visual_range: np.float32
    k_agents: int
    k_obstacles: int
    x0: np.float32  # the raster's origin and cell sizes, in float32 as known_around's
    y0: np.float32
    cell_width: np.float32
    cell_height: np.float32
    g: int
    pad: int
    row_words: int


class ObserveScratch(NamedTuple):
    """One chunk of environments' scratch for ``_observe_env``."""

    members: np.ndarray  # [N] int64: the environment's active agents, in slot order
    pair: np.ndarray  # [N, N] float32: their distances, indexed by rank in members
    present: np.ndarray  # [O] int64: its active obstacles, in slot order
    # The agents or obstacles in range of one agent (one spare place: each candidate is
    # written before it is counted).
    near_j: np.ndarray
    near_d: np.ndarray
    order: np.ndarray  # the nearest k so far
    dists: np.ndarray
    cols: np.ndarray  # [P] int64: the patch's columns
    patch: np.ndarray  # [P * P] uint8


@njit(inline="always", boundscheck=False, cache=True)
def _observe_scratch(n, n_obstacles, view, p):
    k = max(view.k_agents, view.k_obstacles, 1)
    return ObserveScratch(
        np.empty(n, np.int64),
        np.empty((n, n), np.float32),
        np.empty(n_obstacles, np.int64),
        np.empty(max(n, n_obstacles) + 1, np.int64),
        np.empty(max(n, n_obstacles) + 1, np.float32),
        np.empty(k, np.int64),
        np.empty(k, np.float32),
        np.empty(p, np.int64),
        np.empty(p * p, np.uint8),
    )


@njit(inline="always", boundscheck=False, cache=True)
def _prefetch_patches(env, pos, active, offsets, view):
    """Prefetches the raster lines of ``env`` under the patches of the ``active`` agents."""
    for i in range(active.shape[0]):
        if active[i]:
            _prefetch_patch(
                env,
                pos[i, 1],
                offsets,
                view.y0,
                view.cell_height,
                view.g,
                view.pad,
                view.row_words,
            )


@njit(parallel=True, boundscheck=False, cache=True)
def observe(
    pos, vel, age, step_count, trail, active, obstacles, obstacle_active, bits, offsets, view, out
):
    """``ExplorationEnv._observe`` into ``out`` [B, N, D] float32: own state, trail, the k
    nearest agents and obstacles in range, the known-map patch; zeros for empty slots.
    ``view``: a ``View``. The scratch lives per chunk of environments (``OBSERVE_CHUNKS``),
    not per environment."""
    b, n = active.shape
    chunks = min(b, OBSERVE_CHUNKS)
    for chunk in prange(chunks):
        work = _observe_scratch(n, obstacles.shape[1], view, offsets.shape[0])
        last = (chunk + 1) * b // chunks - 1
        for e in range(chunk * b // chunks, last + 1):
            if e < last:
                _prefetch_patches(bits[e + 1], pos[e + 1], active[e + 1], offsets, view)
            _observe_env(
                e,
                pos,
                vel,
                age,
                step_count,
                trail,
                active,
                obstacles,
                obstacle_active,
                bits[e],
                offsets,
                view,
                out[e],
                work,
            )


@njit(inline="always", boundscheck=False, cache=True)
def _observe_env(
    e,
    pos,
    vel,
    age,
    step_count,
    trail,
    active,
    obstacles,
    obstacle_active,
    env,
    offsets,
    view,
    out,
    work,
):
    """``observe`` for environment ``e`` (the state whole, its raster ``env`` and its rows
    ``out`` [N, D]). Its active agents and obstacles are listed once and the distance of
    each pair of active agents is computed once, for both of its agents."""
    f32, v = np.float32, view
    n, n_obstacles, length = active.shape[1], obstacles.shape[1], trail.shape[2]
    scale, max_speed, visual_range = v.scale, v.max_speed, v.visual_range
    k_agents, k_obstacles = v.k_agents, v.k_obstacles
    members, pair, present = work.members, work.pair, work.present
    near_j, near_d, order, dists = work.near_j, work.near_d, work.order, work.dists
    patch_cells = work.patch.shape[0]
    m = 0
    for j in range(n):
        if active[e, j]:
            members[m] = j
            m += 1
    for a in range(m):
        i = members[a]
        for c in range(a + 1, m):
            j = members[c]
            # The offset j - i negated is i - j exactly: one distance serves both.
            d = _distance(pos[e, j, 0] - pos[e, i, 0], pos[e, j, 1] - pos[e, i, 1])
            pair[a, c], pair[c, a] = d, d
    n_present = 0
    for j in range(n_obstacles):
        if obstacle_active[e, j]:
            present[n_present] = j
            n_present += 1
    rank = -1
    for i in range(n):
        row = out[i]
        if not active[e, i]:
            row[:] = 0.0
            continue
        rank += 1
        px, py = pos[e, i, 0], pos[e, i, 1]
        row[0], row[1] = px / scale, py / scale
        row[2], row[3] = vel[e, i, 0] / max_speed, vel[e, i, 1] / max_speed
        row[4] = f32(v.lifetime - age[e, i]) / f32(v.lifetime)
        row[5] = f32(v.max_steps - step_count[e]) / f32(v.max_steps)
        at = 6
        for t in range(length):
            row[at] = (trail[e, i, t, 0] - px) / scale
            row[at + 1] = (trail[e, i, t, 1] - py) / scale
            at += 2
        # The candidates in range are gathered first without a branch (one that would
        # often be mispredicted), then offered to the nearest-k list.
        kept = 0
        n_near = 0
        for c in range(m if k_agents > 0 else 0):
            d = pair[rank, c]
            near_j[n_near], near_d[n_near] = members[c], d
            n_near += (c != rank) & (d <= visual_range)
        for c in range(n_near):
            kept = _keep_nearest(near_d[c], near_j[c], kept, k_agents, order, dists)
        for slot in range(k_agents):
            if slot < kept:
                j = order[slot]
                row[at] = (pos[e, j, 0] - px) / visual_range
                row[at + 1] = (pos[e, j, 1] - py) / visual_range
                row[at + 2] = (vel[e, j, 0] - vel[e, i, 0]) / max_speed
                row[at + 3] = (vel[e, j, 1] - vel[e, i, 1]) / max_speed
                row[at + 4] = 1.0
            else:
                row[at : at + 5] = 0.0
            at += 5
        kept = 0
        n_near = 0
        for c in range(n_present if k_obstacles > 0 else 0):
            j = present[c]
            d = _distance(obstacles[e, j, 0] - px, obstacles[e, j, 1] - py)
            near_j[n_near], near_d[n_near] = j, d
            n_near += d <= visual_range
        for c in range(n_near):
            kept = _keep_nearest(near_d[c], near_j[c], kept, k_obstacles, order, dists)
        for slot in range(k_obstacles):
            if slot < kept:
                j = order[slot]
                row[at] = (obstacles[e, j, 0] - px) / visual_range
                row[at + 1] = (obstacles[e, j, 1] - py) / visual_range
                row[at + 2] = 1.0
            else:
                row[at : at + 3] = 0.0
            at += 3
        _patch(
            env,
            px,
            py,
            offsets,
            v.x0,
            v.y0,
            v.cell_width,
            v.cell_height,
            v.g,
            v.pad,
            v.row_words,
            work.cols,
            work.patch,
            0,
        )
        for c in range(patch_cells):
            row[at + c] = work.patch[c]
