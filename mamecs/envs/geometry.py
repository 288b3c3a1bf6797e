"""Area geometry of discs: the exact reference, the paper's Simpson method, and the reward's F.

Everything MAMECS reports is an area: the information gain, the repeated-coverage term
F(S_inter) and the exploration rate (paper §3.5-3.6). ``union_area`` is the exact reference
(Green's theorem over the arcs and box edges of the union's boundary); ``union_area_simpson``
is the paper's adaptive Simpson integration, kept to be measured against it; ``lens_area`` and
``repeated_coverage_reward`` are batched torch functions used by the simulator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

Box = tuple[float, float, float, float]
UNIT_BOX: Box = (0.0, 0.0, 1.0, 1.0)
TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------- validation
def _as_discs(centers, radius) -> tuple[np.ndarray, np.ndarray]:
    """Checked float64 copies: centers [n, 2], radii [n]."""
    c = np.asarray(centers, dtype=np.float64)
    if c.size == 0:
        c = c.reshape(0, 2)
    if c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(f"centers must have shape [n, 2], got {tuple(c.shape)}")
    if not np.isfinite(c).all():
        raise ValueError("centers must be finite (got NaN or inf)")
    r = np.asarray(radius, dtype=np.float64)
    if r.ndim == 0:
        r = np.full(len(c), float(r))
    elif r.shape != (len(c),):
        raise ValueError(f"radius must be a scalar or have shape [{len(c)}], got {tuple(r.shape)}")
    if not np.isfinite(r).all() or (r <= 0).any():
        bad = r[~(np.isfinite(r) & (r > 0))]
        raise ValueError(f"radius must be finite and > 0, got {bad[:3].tolist()}")
    return c, r


def _as_box(box: Sequence[float] | None) -> Box | None:
    if box is None:
        return None
    if len(box) != 4:
        raise ValueError(f"box must be (xmin, ymin, xmax, ymax), got {box!r}")
    xmin, ymin, xmax, ymax = (float(v) for v in box)
    if not all(math.isfinite(v) for v in (xmin, ymin, xmax, ymax)):
        raise ValueError(f"box must be finite, got {box!r}")
    if not (xmin < xmax and ymin < ymax):
        raise ValueError(f"box must have xmin < xmax and ymin < ymax, got {box!r}")
    return xmin, ymin, xmax, ymax


def _distinct(c: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drops exact duplicates: two identical discs would each hide the other entirely."""
    if len(c) < 2:
        return c, r
    rows = np.unique(np.column_stack([c, r]), axis=0)
    return rows[:, :2], rows[:, 2]


def _overlapping_pairs(c: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j), each pair once, of discs whose interiors overlap.

    Discs are binned in a grid of cells as wide as the largest diameter, so only discs in the
    same or neighbouring cells are compared: near-linear for spread-out discs.
    """
    n = len(c)
    if n < 2:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    low = c.min(axis=0)
    # Wider cells only cost more candidates; they keep the cell keys inside int64.
    cell = max(2.0 * float(r.max()), float((c.max(axis=0) - low).max()) / 1e6)
    ix, iy = np.floor((c - low) / cell).astype(np.int64).T
    rows = int(iy.max()) + 2  # a spare row, so that iy - 1 and iy + 1 never alias a cell
    key = ix * rows + iy
    order = np.argsort(key, kind="stable")
    key = key[order]
    starts, stops = [np.arange(1, n + 1)], [np.searchsorted(key, key, side="right")]
    for step in (1, rows - 1, rows, rows + 1):  # the cells above, and the column to the right
        starts.append(np.searchsorted(key, key + step, side="left"))
        stops.append(np.searchsorted(key, key + step, side="right"))
    start, stop = np.concatenate(starts), np.concatenate(stops)
    count = stop - start
    first = np.repeat(np.tile(np.arange(n), len(starts)), count)
    second = np.repeat(start - np.cumsum(count) + count, count) + np.arange(count.sum())
    i, j = order[first], order[second]
    d2 = ((c[i] - c[j]) ** 2).sum(axis=1)
    keep = d2 < (r[i] + r[j]) ** 2
    return i[keep], j[keep]


def _uncovered_pieces(
    group: np.ndarray, start: np.ndarray, end: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each group g, the pieces of [lo[g], hi[g]] that no interval [start, end] of g covers.

    One sort over all groups at once: the coverage count is the running sum of +1 at every
    start and -1 at every end, and a piece is uncovered where that count is zero.
    Returns (group, a, b) of the uncovered pieces.
    """
    n_groups = len(lo)
    g_all = np.concatenate([group, group, np.arange(n_groups), np.arange(n_groups)])
    pos = np.concatenate([start, end, lo, hi])
    delta = np.concatenate(
        [np.ones(len(start)), -np.ones(len(end)), np.zeros(n_groups), np.zeros(n_groups)]
    )
    # Sort by group, then position. Ties at one position may come in any order: the count
    # is only wrong on zero-length pieces, which are dropped.
    order = np.argsort(pos)
    order = order[np.argsort(g_all[order], kind="stable")]
    g_all, pos, delta = g_all[order], pos[order], delta[order]
    count = np.cumsum(delta)
    piece = (g_all[:-1] == g_all[1:]) & (np.abs(count[:-1]) < 0.5) & (pos[1:] > pos[:-1])
    return g_all[:-1][piece], pos[:-1][piece], pos[1:][piece]


def _angular_intervals(
    owner: np.ndarray, middle: np.ndarray, half_width: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angular intervals [middle - w, middle + w] as pieces of [0, 2pi), split at 0."""
    half_width = np.minimum(half_width, math.pi)
    start = np.mod(middle - half_width, TWO_PI)
    end = start + 2.0 * half_width
    wraps = end > TWO_PI
    owner = np.concatenate([owner, owner[wraps]])
    new_start = np.concatenate([start, np.zeros(wraps.sum())])
    new_end = np.concatenate([np.minimum(end, TWO_PI), end[wraps] - TWO_PI])
    return owner, new_start, new_end


def _half_angle(sin_part: np.ndarray, cos_part: np.ndarray) -> np.ndarray:
    """atan2 where arccos would lose half the digits near tangency.

    Each half-width below is written as atan2(sqrt(...), ...) from the same quantities that
    place the matching chord or intersection point, so that the pieces of the boundary meet
    exactly even for tangent discs and discs tangent to the box.
    """
    return np.arctan2(np.sqrt(np.clip(sin_part, 0.0, None)), cos_part)


def _hidden_arcs(c: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arcs of each circle that lie inside another disc, as angular intervals."""
    i, j = _overlapping_pairs(c, r)
    d = np.hypot(c[j, 0] - c[i, 0], c[j, 1] - c[i, 1])  # hypot: no underflow for tiny d
    owners, middles, widths = [], [], []
    for a, b in ((i, j), (j, i)):
        ra, rb = r[a], r[b]
        # The triangle (d, ra, rb): cos w = (d^2 + ra^2 - rb^2) / (2 d ra) and
        # (2 d ra sin w)^2 = Heron's product; both sides are divided by d so that nearly
        # coincident circles keep their digits.
        with np.errstate(divide="ignore", invalid="ignore"):
            heron = (ra + rb - d) * (ra + rb + d) * ((d + (rb - ra)) / d) * ((d + (ra - rb)) / d)
            width = _half_angle(heron, d + (ra - rb) * (ra + rb) / d)
        width = np.where(d <= rb - ra, math.pi, width)  # circle a lies in disc b
        width = np.where(d <= ra - rb, 0.0, width)  # disc b lies in disc a
        owners.append(a)
        middles.append(np.arctan2(c[b, 1] - c[a, 1], c[b, 0] - c[a, 0]))
        widths.append(width)
    return np.concatenate(owners), np.concatenate(middles), np.concatenate(widths)


# Box sides, counter-clockwise: bottom, right, top, left. For each: the outward normal's
# angle, and which coordinate the side runs along.
_SIDE_NORMAL = np.array([1.5 * math.pi, 0.0, 0.5 * math.pi, math.pi])
_SIDE_ALONG = np.array([0, 1, 0, 1])


def _side_distances(c: np.ndarray, box: Box) -> np.ndarray:
    """Signed distance from each center to each side along its outward normal, [4, n]."""
    xmin, ymin, xmax, ymax = box
    return np.stack([c[:, 1] - ymin, xmax - c[:, 0], ymax - c[:, 1], c[:, 0] - xmin])


def _arcs_outside_box(
    c: np.ndarray, r: np.ndarray, box: Box
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arcs of each circle that lie beyond a side of the box, as angular intervals."""
    dist = _side_distances(c, box)
    width = _half_angle(r**2 - dist**2, dist)  # [4, n]: 0 when clear of the side, pi beyond it
    side, owner = np.nonzero(width > 0.0)
    return owner, _SIDE_NORMAL[side], width[side, owner]


def _edge_coverage(c: np.ndarray, r: np.ndarray, box: Box) -> np.ndarray:
    """Length of each box side (bottom, right, top, left) that lies inside the union."""
    xmin, ymin, xmax, ymax = box
    lo = np.array([xmin, ymin, xmin, ymin])
    hi = np.array([xmax, ymax, xmax, ymax])
    half2 = r[None, :] ** 2 - _side_distances(c, box) ** 2
    side, disc = np.nonzero(half2 > 0.0)
    half = np.sqrt(half2[side, disc])
    mid = c[disc, _SIDE_ALONG[side]]
    start = np.clip(mid - half, lo[side], hi[side])
    end = np.clip(mid + half, lo[side], hi[side])
    g, a, b = _uncovered_pieces(side, start, end, lo, hi)
    uncovered = np.bincount(g, weights=b - a, minlength=4)
    return (hi - lo) - uncovered


# --------------------------------------------------------------------------- exact area
def union_area(centers, radius, box: Sequence[float] | None = UNIT_BOX) -> float:
    """Exact area of the union of discs, intersected with an axis-aligned box.

    Args:
        centers: disc centers, [n, 2].
        radius: one radius for all discs, or one per disc [n]; each > 0.
        box: (xmin, ymin, xmax, ymax) to clip the union to, or None for no clipping.

    The boundary of (union ∩ box) is made of arcs of circles that no other disc covers and
    that lie inside the box, and of the box edges' stretches inside the union. Green's theorem
    turns the area into a sum over those pieces, each integrated in closed form, so the result
    is exact up to rounding. Every other area method in MAMECS is checked against this one.
    """
    c, r = _as_discs(centers, radius)
    box = _as_box(box)
    if len(c) == 0:
        return 0.0
    # Green's theorem sums terms like x*dy; centring the coordinates keeps them small.
    origin = (
        c.mean(axis=0)
        if box is None
        else np.array([(box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0])
    )
    c = c - origin
    if box is not None:
        box = (box[0] - origin[0], box[1] - origin[1], box[2] - origin[0], box[3] - origin[1])
    c, r = _distinct(c, r)  # after the shift, which may round nearby centers together

    owners, middles, widths = _hidden_arcs(c, r)
    if box is not None:
        bo, bm, bw = _arcs_outside_box(c, r, box)
        owners = np.concatenate([owners, bo])
        middles = np.concatenate([middles, bm])
        widths = np.concatenate([widths, bw])
    owners, start, end = _angular_intervals(owners, middles, widths)
    n = len(c)
    k, a, b = _uncovered_pieces(owners, start, end, np.zeros(n), np.full(n, TWO_PI))
    # 1/2 ∮ (x dy - y dx) over the arc theta in [a, b] of circle (cx, cy, r), counter-clockwise.
    rk, cx, cy = r[k], c[k, 0], c[k, 1]
    area = 0.5 * np.sum(
        rk * rk * (b - a) + rk * cx * (np.sin(b) - np.sin(a)) - rk * cy * (np.cos(b) - np.cos(a))
    )
    if box is not None:
        xmin, ymin, xmax, ymax = box
        bottom, right, top, left = _edge_coverage(c, r, box)
        # The same integral along the edges, walked counter-clockwise around the box.
        area += 0.5 * (-ymin * bottom + xmax * right + ymax * top - xmin * left)
    return float(area)


# --------------------------------------------------------------------------- Simpson
def _chord_union_length(
    xs: np.ndarray, c: np.ndarray, r: np.ndarray, ylim: tuple[float, float]
) -> np.ndarray:
    """f(x): total length of the union of the discs' chords on the vertical line at each x."""
    dx = xs[:, None] - c[None, :, 0]
    half2 = r[None, :] ** 2 - dx**2
    active = half2 > 0.0
    half = np.sqrt(np.where(active, half2, 0.0))
    lo = np.clip(c[None, :, 1] - half, *ylim)
    hi = np.clip(c[None, :, 1] + half, *ylim)
    lo = np.where(active, lo, ylim[0])
    hi = np.where(active, hi, ylim[0])
    order = np.argsort(lo, axis=1)
    lo = np.take_along_axis(lo, order, axis=1)
    hi = np.take_along_axis(hi, order, axis=1)
    reach = np.maximum.accumulate(hi, axis=1)
    before = np.concatenate([np.full((len(xs), 1), ylim[0]), reach[:, :-1]], axis=1)
    return np.clip(hi - np.maximum(lo, before), 0.0, None).sum(axis=1)


def _chord_union_length_chunked(
    xs: np.ndarray, c: np.ndarray, r: np.ndarray, ylim: tuple[float, float]
) -> np.ndarray:
    """``_chord_union_length`` over sorted chunks of x, each against the discs it can meet."""
    out = np.empty(len(xs))
    order = np.argsort(xs)
    left, right = c[:, 0] - r, c[:, 0] + r
    chunk = 256
    for s in range(0, len(xs), chunk):
        idx = order[s : s + chunk]
        near = (right > xs[idx[0]]) & (left < xs[idx[-1]])
        if near.any():
            out[idx] = _chord_union_length(xs[idx], c[near], r[near], ylim)
        else:
            out[idx] = 0.0
    return out


def union_area_simpson(
    centers,
    radius,
    box: Sequence[float] | None = UNIT_BOX,
    eps: float = 1e-6,
    min_depth: int = 4,
    max_depth: int = 40,
) -> float:
    """The paper's union area (§3.6): screening, then adaptive Simpson on the chord length.

    Screening as the paper describes it: coincident circles are kept once (and, more
    generally, a circle inside another is dropped), and a circle that meets no other adds its
    whole area. The rest is integrated over x with adaptive Simpson, f(x) being the total
    length of the union of chords at x. The x-axis is first cut at every circle's extent and
    every intersection point, where f has a kink. ``eps`` is the absolute tolerance on the
    area, shared over the pieces in proportion to their width. A piece that ends at a circle's
    leftmost or rightmost point is halved at least ``min_depth`` times before Simpson's error
    estimate is trusted: there f grows like a square root, and a single coarse estimate can
    agree with itself by chance. Elsewhere f is smooth and the estimate is trusted at once.
    The refinement is breadth-first and batched (every open interval is evaluated in one
    call), but it is the same algorithm.
    """
    c, r = _as_discs(centers, radius)
    box = _as_box(box)
    if not (eps > 0 and math.isfinite(eps)):
        raise ValueError(f"eps must be finite and > 0, got {eps!r}")
    c, r = _distinct(c, r)
    if box is not None:
        xmin, ymin, xmax, ymax = box
        keep = (c[:, 0] + r > xmin) & (c[:, 0] - r < xmax) & (c[:, 1] + r > ymin)
        keep &= c[:, 1] - r < ymax
        c, r = c[keep], r[keep]
    if len(c) == 0:
        return 0.0

    i, j = _overlapping_pairs(c, r)
    d = np.hypot(c[j, 0] - c[i, 0], c[j, 1] - c[i, 1])
    nested = np.zeros(len(c), dtype=bool)
    nested[i[d <= r[j] - r[i]]] = True
    nested[j[d <= r[i] - r[j]]] = True
    lonely = np.ones(len(c), dtype=bool)
    lonely[i] = lonely[j] = False
    if box is not None:
        lonely &= (c[:, 0] - r >= xmin) & (c[:, 0] + r <= xmax)
        lonely &= (c[:, 1] - r >= ymin) & (c[:, 1] + r <= ymax)
    total = float(np.sum(math.pi * r[lonely & ~nested] ** 2))
    keep = ~(lonely | nested)
    crossing = keep[i] & keep[j]
    i, j, d = i[crossing], j[crossing], d[crossing]
    c_all, r_all = c, r
    c, r = c[keep], r[keep]
    if len(c) == 0:
        return total

    # Cut points: extents of each circle, intersections of each crossing pair and of each
    # circle with the box's horizontal sides; f is smooth between two cuts.
    cuts = [c[:, 0] - r, c[:, 0] + r]
    if len(i):
        ra, rb = r_all[i], r_all[j]
        along = (d**2 + ra**2 - rb**2) / (2.0 * d)
        across = np.sqrt(np.clip(ra**2 - along**2, 0.0, None))
        unit = (c_all[j] - c_all[i]) / d[:, None]
        base = c_all[i] + along[:, None] * unit
        cuts += [base[:, 0] - across * unit[:, 1], base[:, 0] + across * unit[:, 1]]
    ylim = (-math.inf, math.inf)
    if box is not None:
        ylim = (ymin, ymax)
        for level in (ymin, ymax):
            h2 = r**2 - (c[:, 1] - level) ** 2
            hit = h2 > 0
            cuts += [c[hit, 0] - np.sqrt(h2[hit]), c[hit, 0] + np.sqrt(h2[hit])]
    else:
        ylim = (float((c[:, 1] - r).min()), float((c[:, 1] + r).max()))
    xs = np.unique(np.concatenate(cuts))
    if box is not None:
        xs = np.unique(np.clip(xs, xmin, xmax))
    a, b = xs[:-1], xs[1:]
    keep_iv = b > a
    a, b = a[keep_iv], b[keep_iv]

    def f(x: np.ndarray) -> np.ndarray:
        return _chord_union_length_chunked(x, c, r, ylim)

    tol = eps * (b - a) / (b - a).sum()
    extremes = np.concatenate([c[:, 0] - r, c[:, 0] + r])
    if box is not None:
        extremes = np.clip(extremes, xmin, xmax)
    forced = np.where(np.isin(a, extremes) | np.isin(b, extremes), min_depth, 0)
    m = 0.5 * (a + b)
    fa, fm, fb = np.split(f(np.concatenate([a, m, b])), 3)
    whole = (b - a) / 6.0 * (fa + 4.0 * fm + fb)
    for depth in range(max_depth + 1):
        if len(a) == 0:
            break
        lm, rm = 0.5 * (a + m), 0.5 * (m + b)
        flm, frm = np.split(f(np.concatenate([lm, rm])), 2)
        left = (m - a) / 6.0 * (fa + 4.0 * flm + fm)
        right = (b - m) / 6.0 * (fm + 4.0 * frm + fb)
        delta = left + right - whole
        done = ((np.abs(delta) <= 15.0 * tol) & (forced <= 0)) | (depth == max_depth)
        total += float(np.sum((left + right + delta / 15.0)[done]))
        go = ~done
        # Children: [a, m] with midpoint lm and [m, b] with midpoint rm, each with half the tol.
        a, m, b = (
            np.concatenate([a[go], m[go]]),
            np.concatenate([lm[go], rm[go]]),
            np.concatenate([m[go], b[go]]),
        )
        fa, fm, fb = (
            np.concatenate([fa[go], fm[go]]),
            np.concatenate([flm[go], frm[go]]),
            np.concatenate([fm[go], fb[go]]),
        )
        whole = np.concatenate([left[go], right[go]])
        tol = np.concatenate([tol[go], tol[go]]) / 2.0
        forced = np.concatenate([forced[go], forced[go]]) - 1
    return total


# --------------------------------------------------------------------------- batched torch
def lens_area(d: torch.Tensor, r1, r2) -> torch.Tensor:
    """Area of the intersection of two discs of radii r1, r2 whose centers are d apart.

    Batched and broadcasting over d, r1, r2 (tensors or floats); differentiable, NaN-free at
    the tangent, nested and coincident cases.
    """
    d = torch.as_tensor(d)
    if not d.is_floating_point():
        d = d.to(torch.get_default_dtype())
    r1 = torch.as_tensor(r1, dtype=d.dtype, device=d.device)
    r2 = torch.as_tensor(r2, dtype=d.dtype, device=d.device)
    d, r1, r2 = torch.broadcast_tensors(d, r1, r2)
    small = torch.minimum(r1, r2)
    separate = d >= r1 + r2
    nested = d <= (r1 - r2).abs()
    partial = ~(separate | nested)
    # Evaluate the partial-overlap formula on safe values only, so gradients stay finite.
    ds = torch.where(partial, d, (r1 + r2) * 0.5 + (r1 - r2).abs() * 0.5)
    ds = torch.clamp(ds, min=torch.finfo(d.dtype).tiny)
    c1 = ((ds**2 + r1**2 - r2**2) / (2 * ds * r1)).clamp(-1.0, 1.0)
    c2 = ((ds**2 + r2**2 - r1**2) / (2 * ds * r2)).clamp(-1.0, 1.0)
    kite = (-ds + r1 + r2) * (ds + r1 - r2) * (ds - r1 + r2) * (ds + r1 + r2)
    overlap = r1**2 * torch.acos(c1) + r2**2 * torch.acos(c2) - 0.5 * kite.clamp(min=0).sqrt()
    return torch.where(
        partial, overlap, torch.where(nested, math.pi * small**2, torch.zeros_like(d))
    )


def repeated_coverage_reward(
    s_inter: torch.Tensor, r: float, r1: float = 2.0, r2: float = 3.0, r3: float = -3.0
) -> torch.Tensor:
    """The paper's F(S_inter) (§3.5): the reward for how much of a new disc was seen before.

    Linear from r1 at 0 up to r2 at S2 = (pi - 2) r^2, the overlap of a disc with its two
    neighbours in the appendix's better arrangement; then a parabola down to r3 at
    S3 = pi r^2, a disc seen entirely before. Continuous at S2; S_inter is clamped to
    [0, S3], so rounding just outside that range gives the end values.
    """
    if not (r > 0 and math.isfinite(r)):
        raise ValueError(f"r must be finite and > 0, got {r!r}")
    s2 = (math.pi - 2.0) * r * r
    s3 = math.pi * r * r
    s = torch.as_tensor(s_inter)
    if not s.is_floating_point():
        s = s.to(torch.get_default_dtype())
    s = s.clamp(0.0, s3)
    rising = (r2 - r1) / s2 * s + r1
    falling = (r2 - r3) / (s2 - s3) ** 2 * (s - s3) ** 2 + r3
    return torch.where(s < s2, rising, falling)


def appendix_coverage_ratios() -> tuple[float, float]:
    """Closed forms of the appendix theorem's two arrangements of 4 circles in their square.

    Tangent circles cover pi/4. In the better arrangement each circle passes through the
    center of the four (cos(alpha) = 1/sqrt(2) in the paper's proof), and the ratio is
    (4 + 2 (pi - 2) cos^2 alpha) / (1 + 2 cos alpha)^2 = (2 + pi) / (3 + 2 sqrt 2).
    """
    return math.pi / 4.0, (2.0 + math.pi) / (3.0 + 2.0 * math.sqrt(2.0))
