"""Pictures of the exploration task: one RGB frame of one environment of an ``ExplorationEnv``.

Drawn with matplotlib's Agg canvas on a private ``Figure`` (never pyplot's global state), so it
runs headless, in worker processes and in tests, with no display and no OpenGL.

A frame shows, in map coordinates ([0, map_size]^2, y up):

* the explored area (the coverage raster, which includes the obstacles' footprints) in a
  light colour over the darker unexplored map;
* each slot's trajectory: the recorded positions of its active steps as a thin line, broken
  wherever the slot was empty or passed from one agent to the next;
* the active agents as filled discs of ``body_radius`` with the outline of their exploration
  disc of ``exploration_radius`` and their episode id as a label;
* the active obstacles as dark discs of ``obstacle_radius``;
* a title with the step, the exploration rate and the collision count.

Colours follow the agent's slot, so a trajectory and the agent now at its head match.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from mamecs.envs.exploration import ExplorationEnv

UNEXPLORED_RGB = (0.62, 0.64, 0.68)  # slate grey: clearly darker than the explored colour
EXPLORED_RGB = (0.97, 0.95, 0.86)  # light cream
OBSTACLE_RGB = (0.13, 0.13, 0.15)
# Figure size is fixed in inches and the dpi follows ``size``, so every element (fonts, line
# widths) scales with the image and a frame looks the same at any resolution.
_FIGURE_INCHES = 5.12
# Axes rectangle in figure fractions: square (the figure is square), room above for the title.
_AXES_RECT = (0.045, 0.02, 0.91, 0.91)
# A recorded step longer than the speed cap allows, by this factor, is a different agent.
_JUMP_TOLERANCE = 1.05

# Raster cell value (0 unexplored, 1 explored) -> RGB uint8.
_PALETTE = np.array([UNEXPLORED_RGB, EXPLORED_RGB]) * 255.0
_PALETTE = (_PALETTE + 0.5).astype(np.uint8)


def slot_colors(n: int) -> np.ndarray:
    """``n`` distinct RGBA colours, one per agent slot: tab20's dark shades first, then light."""
    tab20 = colormaps["tab20"].colors
    order = list(range(0, 20, 2)) + list(range(1, 20, 2))
    return np.array([(*tab20[order[i % 20]], 1.0) for i in range(n)])


def pixel_of(point: Sequence[float], size: int, map_size: float = 1.0) -> tuple[int, int]:
    """The (row, column) of the pixel of a ``size`` frame that shows the map point (x, y)."""
    left, bottom, width, height = (v * size for v in _AXES_RECT)
    x, y = point
    col = int(np.floor(left + x / map_size * width))
    row = int(np.floor(size - (bottom + y / map_size * height)))  # row 0 is the top
    return min(max(row, 0), size - 1), min(max(col, 0), size - 1)


def trajectory_segments(
    path: np.ndarray, path_active: np.ndarray, max_step: float
) -> tuple[np.ndarray, np.ndarray]:
    """The line segments of every slot's trajectory.

    Args:
        path: recorded positions [T, N, 2] of steps 0..T-1.
        path_active: whether the slot held an agent at each recorded step, [T, N].
        max_step: the longest distance an agent can move in one step.

    Returns:
        ``(segments, slots)``: [K, 2, 2] start and end points and [K] the slot of each.

    A segment joins two consecutive recorded positions of one slot when it was active at both.
    A gap (the slot stood empty) breaks the line; so does a move longer than ``max_step``,
    because a slot freed by a departure can be re-filled by an arrival in the same step (at an
    arrival point, far away), which leaves no gap in ``path_active``.
    """
    if path.shape[0] < 2:
        return np.zeros((0, 2, 2)), np.zeros(0, dtype=np.int64)
    start, end = path[:-1], path[1:]  # [T-1, N, 2]
    jump = np.linalg.norm(end - start, axis=-1) > max_step * _JUMP_TOLERANCE
    keep = path_active[:-1] & path_active[1:] & ~jump  # [T-1, N]
    segments = np.stack([start, end], axis=-2)[keep]  # [K, 2, 2]
    slots = np.broadcast_to(np.arange(path.shape[1]), keep.shape)[keep]
    return segments, slots


def render_state(env: ExplorationEnv, env_index: int = 0, size: int = 512) -> np.ndarray:
    """An RGB image [size, size, 3] uint8 of environment ``env_index`` of ``env``.

    Raises:
        IndexError: ``env_index`` is not in ``[0, env.num_envs)``.
        ValueError: ``size`` is not an int >= 16.
    """
    num_envs = int(env.batch_size[0])
    if not isinstance(env_index, int | np.integer) or not 0 <= env_index < num_envs:
        raise IndexError(f"env_index={env_index!r} out of range for an env with {num_envs} envs")
    if not isinstance(size, int | np.integer) or size < 16:
        raise ValueError(f"size must be an int >= 16 (pixels), got {size!r}")
    b, size = int(env_index), int(size)
    cfg = env.config
    side = float(cfg.map_size)

    # One host copy per tensor; everything below is numpy.
    explored = env.raster.covered_grid(b).cpu().numpy()
    t = min(int(env.step_count[b]), cfg.max_steps)
    path = env.path[b, : t + 1].cpu().numpy()
    path_active = env.path_active[b, : t + 1].cpu().numpy()
    active = env.active[b].cpu().numpy()
    pos = env.pos[b].cpu().numpy()[active]
    ids = env.agent_id[b].cpu().numpy()[active]
    slots = np.flatnonzero(active)
    obstacles = env.obstacles[b].cpu().numpy()[env.obstacle_active[b].cpu().numpy()]
    rate = float(env.raster.exploration_rate[b])
    collisions = float(env.collisions[b])

    dpi = size / _FIGURE_INCHES
    fig = Figure(figsize=(_FIGURE_INCHES, _FIGURE_INCHES), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    # Everything but the raster is drawn on a transparent canvas and laid over it afterwards
    # (see _composite): letting matplotlib resample the raster would cost more than the rest.
    fig.patch.set_alpha(0.0)
    ax = fig.add_axes(_AXES_RECT)
    ax.patch.set_alpha(0.0)
    ax.set_xlim(0.0, side)
    ax.set_ylim(0.0, side)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.suptitle(
        f"step {t}/{cfg.max_steps}   explored {100.0 * rate:.1f}%   collisions {collisions:g}",
        y=0.985,
        fontsize=12,
    )

    colors = slot_colors(env.n_agents)
    segments, seg_slots = trajectory_segments(
        path, path_active, cfg.max_step_length * cfg.exploration_radius
    )
    if len(segments):
        ax.add_collection(
            LineCollection(segments, colors=colors[seg_slots], linewidths=0.9, zorder=1)
        )

    def discs(centers: np.ndarray, radius: float, **style) -> None:
        """Circles of ``radius`` in map units (EllipseCollection with units="xy": one artist)."""
        n = len(centers)
        ax.add_collection(
            EllipseCollection(
                np.full(n, 2.0 * radius),
                np.full(n, 2.0 * radius),
                np.zeros(n),
                units="xy",
                offsets=centers,
                offset_transform=ax.transData,
                **style,
            )
        )

    if len(obstacles):
        discs(obstacles, cfg.obstacle_radius, facecolors=OBSTACLE_RGB, edgecolors="none", zorder=2)
    if len(pos):
        discs(
            pos,
            cfg.exploration_radius,
            facecolors="none",
            edgecolors=colors[slots],
            linewidths=0.8,
            linestyles="--",
            zorder=3,
        )
        discs(
            pos,
            cfg.body_radius,
            facecolors=colors[slots],
            edgecolors="black",
            linewidths=0.5,
            zorder=4,
        )
        for (x, y), agent in zip(pos, ids, strict=True):
            ax.text(
                x,
                y,
                str(agent),
                ha="center",
                va="center",
                fontsize=6.5,
                color="white",
                fontweight="bold",
                zorder=5,
            )

    canvas.draw()
    overlay = np.asarray(canvas.buffer_rgba())
    if overlay.shape[:2] != (size, size):  # the dpi is chosen so that this cannot happen
        raise RuntimeError(f"rendered {overlay.shape[:2]}, expected {(size, size)}")
    return _composite(overlay, explored, ax.get_window_extent().bounds)


def _composite(overlay: np.ndarray, explored: np.ndarray, bounds: Sequence[float]) -> np.ndarray:
    """The raster under the transparent ``overlay`` [H, W, 4], on a white page, as RGB [H, W, 3].

    Each pixel whose center lies in the axes box ``bounds`` (x0, y0, width, height, in pixels
    from the bottom left) takes the colour of the raster cell under that center (nearest
    sampling, as ``imshow(interpolation="nearest")`` would). Agg's RGBA is straight alpha.
    """
    height, width = overlay.shape[:2]
    x0, y0, w, h = bounds
    rows, cols = explored.shape
    x = np.arange(width) + 0.5
    y = height - (np.arange(height) + 0.5)  # buffer row 0 is the top of the image
    col = np.floor((x - x0) / w * cols).astype(np.int64)
    row = np.floor((y - y0) / h * rows).astype(np.int64)
    in_x = np.flatnonzero((col >= 0) & (col < cols))
    in_y = np.flatnonzero((row >= 0) & (row < rows))
    background = np.full((height, width, 3), 255, dtype=np.uint8)
    cells = explored[row[in_y][:, None], col[in_x][None, :]]
    background[in_y[0] : in_y[-1] + 1, in_x[0] : in_x[-1] + 1] = _PALETTE[cells.astype(np.uint8)]
    alpha = overlay[..., 3:].astype(np.float32) * (1.0 / 255.0)
    blended = overlay[..., :3] * alpha + background * (1.0 - alpha)
    return (blended + 0.5).astype(np.uint8)
