"""Speed and error of every area method, and of the 2-d tree against brute force.

    python experiments/bench_geometry.py            # the full table (about two minutes)
    python experiments/bench_geometry.py --quick    # smaller sizes, for a smoke run

Discs are the simulator's: radius 0.04, centers uniform in the unit map, clipped to it.
Errors are against ``union_area``, the exact reference. Every ratio is from this run.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import shapely
import torch
from machine import cpu_model
from shapely.geometry import Point
from shapely.geometry import box as shapely_box

from mamecs.allocator import tune_malloc
from mamecs.envs.coverage import DEFAULT_RESOLUTION, CoverageRaster
from mamecs.envs.geometry import union_area, union_area_simpson
from mamecs.envs.kdtree import KDTree2D

RADIUS = 0.04


def best_time(fn, repeats: int) -> tuple[float, object]:
    """Fastest of ``repeats`` calls, in seconds, and the last result."""
    best, out = math.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def shapely_union(centers: np.ndarray, quad_segs: int = 64) -> float:
    discs = [Point(x, y).buffer(RADIUS, quad_segs=quad_segs) for x, y in centers]
    return shapely.union_all(discs).intersection(shapely_box(0, 0, 1, 1)).area


def raster_union(centers: np.ndarray, resolution: int, per_stamp: int = 16) -> float:
    """Stamps the discs 16 at a time, as 16 agents would over n / 16 steps."""
    raster = CoverageRaster(1, resolution)
    pts = torch.as_tensor(centers, dtype=torch.float32)
    for s in range(0, len(pts), per_stamp):
        chunk = pts[s : s + per_stamp][None]
        raster.stamp(chunk, torch.ones(chunk.shape[:2], dtype=torch.bool), RADIUS)
    return float(raster.covered_area)


def area_table(sizes: list[int], repeats: int) -> None:
    rng = np.random.default_rng(0)
    print(f"\n## Union area of n discs (r = {RADIUS}), best of {repeats}")
    head = (
        "| n | exact ms | Simpson ms | Simpson err | shapely ms | shapely err "
        f"| raster G={DEFAULT_RESOLUTION} ms | raster err | Simpson/exact | shapely/exact |"
    )
    print(head)
    print("|---" * 10 + "|")
    for n in sizes:
        centers = rng.uniform(0, 1, (n, 2))
        t_exact, exact = best_time(lambda c=centers: union_area(c, RADIUS), repeats)
        t_simpson, simpson = best_time(
            lambda c=centers: union_area_simpson(c, RADIUS, eps=1e-6), max(1, repeats // 3)
        )
        t_shapely, poly = best_time(lambda c=centers: shapely_union(c), repeats)
        t_raster, raster = best_time(lambda c=centers: raster_union(c, DEFAULT_RESOLUTION), repeats)
        print(
            f"| {n} | {t_exact * 1e3:.2f} | {t_simpson * 1e3:.1f} | {simpson - exact:.1e} "
            f"| {t_shapely * 1e3:.1f} | {poly - exact:.1e} | {t_raster * 1e3:.1f} "
            f"| {raster - exact:.1e} | {t_simpson / t_exact:.1f}x | {t_shapely / t_exact:.1f}x |"
        )


def resolution_table(resolutions: list[int], seeds: int) -> None:
    """Exploration-rate error of the raster on 16-agent, 60-step random walks (960 discs)."""
    print(f"\n## Raster resolution: exploration-rate error over {seeds} random walks of 960 discs")
    print(
        "| G | max error (pp) | mean error (pp) | stamp 1024 envs x 16 discs, torch (ms) "
        "| numba (ms) |"
    )
    print("|---|---|---|---|---|")
    walks = []
    for seed in range(seeds):
        gen = torch.Generator().manual_seed(seed)
        pos = torch.rand(16, 2, generator=gen) * 0.9 + 0.05
        steps = [pos]
        for _ in range(59):
            angle = torch.rand(16, generator=gen) * 2 * math.pi
            pos = (pos + 1.5 * RADIUS * torch.stack([angle.cos(), angle.sin()], -1)).clamp(0, 1)
            steps.append(pos)
        walks.append(torch.stack(steps))
    exact = [union_area(w.reshape(-1, 2).double().numpy(), RADIUS) for w in walks]
    active = torch.ones(1, 16, dtype=torch.bool)
    for g in resolutions:
        errors = []
        for walk, area in zip(walks, exact, strict=True):
            raster = CoverageRaster(1, g)
            for step in walk:
                raster.stamp(step[None], active, RADIUS)
            errors.append(abs(float(raster.exploration_rate) - area) * 100)
        centers = torch.rand(1024, 16, 2)
        every = torch.ones(1024, 16, dtype=torch.bool)
        stamp_ms = []
        for backend in ("torch", "numba"):  # the two implementations of CoverageRaster.stamp
            big = CoverageRaster(1024, g, backend=backend)
            big.stamp(centers, every, RADIUS)
            t_stamp, _ = best_time(lambda b=big, c=centers, a=every: b.stamp(c, a, RADIUS), 3)
            stamp_ms.append(f"{t_stamp * 1e3:.1f}")
        print(f"| {g} | {max(errors):.4f} | {np.mean(errors):.4f} | {' | '.join(stamp_ms)} |")


def tree_table(sizes: list[int], repeats: int) -> None:
    """16 queries (the agents of one env) with the reward's query half-width 2r."""
    rng = np.random.default_rng(1)
    half = 2 * RADIUS
    print(f"\n## Range queries: 16 squares of half-width 2r, best of {repeats}")
    print(
        "| points | KDTree2D build ms | KDTree2D 16 queries ms | brute force 16 queries ms "
        "| brute/tree | brute force 1024 envs x 16 queries ms |"
    )
    print("|---|---|---|---|---|---|")
    for n in sizes:
        pts = rng.uniform(0, 1, (n, 2))
        queries = rng.uniform(0, 1, (16, 2))
        t_build, tree = best_time(lambda p=pts: KDTree2D(p), repeats)

        def tree_queries(t=tree, q=queries):
            return [t.range_query(x - half, y - half, x + half, y + half) for x, y in q]

        t_tree, found = best_time(tree_queries, repeats)
        p_t, q_t = (
            torch.as_tensor(pts, dtype=torch.float32),
            torch.as_tensor(queries, dtype=torch.float32),
        )

        def brute(p=p_t, q=q_t):
            return torch.cdist(q, p, p=math.inf) <= half

        t_brute, mask = best_time(brute, repeats)
        assert [sorted(f) for f in found] == [
            sorted(torch.nonzero(m).flatten().tolist()) for m in mask
        ]
        p_b = p_t.expand(1024, n, 2)
        q_b = q_t.expand(1024, 16, 2)
        t_batched, _ = best_time(
            lambda q=q_b, p=p_b: torch.cdist(q, p, p=math.inf) <= half, max(1, repeats // 2)
        )
        print(
            f"| {n} | {t_build * 1e3:.2f} | {t_tree * 1e3:.3f} | {t_brute * 1e3:.3f} "
            f"| {t_brute / t_tree:.2f} | {t_batched * 1e3:.1f} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, one repeat")
    args = parser.parse_args()
    tune_malloc()
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores, "
        f"torch {torch.__version__} with {torch.get_num_threads()} threads, "
        f"numpy {np.__version__}, shapely {shapely.__version__}"
    )
    if args.quick:
        area_table([10, 100], repeats=1)
        resolution_table([64, 128], seeds=2)
        tree_table([1000], repeats=1)
    else:
        area_table([10, 100, 1000, 4000], repeats=5)
        resolution_table([128, 192, 224, 256, 384], seeds=20)
        tree_table([1000, 4000], repeats=5)


if __name__ == "__main__":
    main()
