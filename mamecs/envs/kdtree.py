"""The paper's 2-d tree over visited positions (§4.2 "Storage of Location").

Built balanced (split on the axis of largest variance, at the median), grown by insertion as
agents move, shrunk by removal as they leave, and queried with an axis-aligned rectangle,
pruning every subtree the rectangle cannot reach. It is the paper's data structure, kept as a
reference and for single-environment use: the batched simulator does not call it (see
``experiments/bench_geometry.py`` for the measurement behind that choice).
"""

from __future__ import annotations

import math

import numpy as np

_NONE = -1


class KDTree2D:
    """A 2-d tree of points with stable integer ids.

    ``KDTree2D(points)`` gives the initial points ids 0..n-1; ``insert`` returns the next id.
    Removal marks the node deleted (it still splits space) and the tree is rebuilt balanced
    once half its nodes are deleted or an insertion makes it much deeper than balanced.

    Invariant: a node splitting on ``axis`` at ``value`` has every point with coordinate
    ``<= value`` on the left and ``>= value`` on the right, so a closed query rectangle
    descends left when its low side is ``<= value`` and right when its high side is ``>=``.
    """

    def __init__(self, points=()) -> None:
        pts = np.asarray(points, dtype=np.float64)
        if pts.size == 0:
            pts = pts.reshape(0, 2)
        _check_points(pts, "points")
        self._xy: list[tuple[float, float]] = [(float(x), float(y)) for x, y in pts]
        self._alive: list[bool] = [True] * len(pts)
        self._n_alive = len(pts)
        self.last_query_visits = 0
        self._rebuild()

    # ------------------------------------------------------------------ public API
    def __len__(self) -> int:
        return self._n_alive

    def __contains__(self, point_id: int) -> bool:
        return 0 <= point_id < len(self._xy) and self._alive[point_id]

    def point(self, point_id: int) -> tuple[float, float]:
        self._check_id(point_id)
        return self._xy[point_id]

    @property
    def root(self) -> int | None:
        """Id of the root point (None when empty); it splits on ``split_axis(root)``."""
        return None if self._root == _NONE else self._root

    def split_axis(self, point_id: int) -> int:
        """The axis (0 = x, 1 = y) that the node of this point splits on."""
        self._check_id(point_id)
        return self._axis[point_id]

    @property
    def depth(self) -> int:
        """Number of nodes on the longest root-to-leaf path (0 when empty)."""
        return self._depth

    def insert(self, point) -> int:
        """Adds a point and returns its id."""
        p = np.asarray(point, dtype=np.float64)
        if p.shape != (2,):
            raise ValueError(f"point must have shape [2], got {tuple(p.shape)}")
        _check_points(p[None], "point")
        new = len(self._xy)
        self._xy.append((float(p[0]), float(p[1])))
        self._alive.append(True)
        self._n_alive += 1
        self._n_nodes += 1
        self._axis.append(0)
        self._left.append(_NONE)
        self._right.append(_NONE)
        if self._root == _NONE:
            self._root, self._depth = new, 1
            return new
        node, depth = self._root, 1
        while True:
            depth += 1
            axis = self._axis[node]
            side = self._left if p[axis] < self._xy[node][axis] else self._right
            if side[node] == _NONE:
                side[node] = new
                self._axis[new] = 1 - axis
                break
            node = side[node]
        self._depth = max(self._depth, depth)
        # Rebuild when insertions (a trajectory is spatially ordered) unbalance the tree.
        if self._depth > 3 * math.log2(self._n_nodes + 1) + 4:
            self._rebuild()
        return new

    def remove(self, point_id: int) -> None:
        """Removes a point; its id is never reused."""
        self._check_id(point_id)
        self._alive[point_id] = False
        self._n_alive -= 1
        if (self._n_nodes - self._n_alive) * 2 > self._n_nodes:
            self._rebuild()

    def range_query(self, xmin: float, ymin: float, xmax: float, ymax: float) -> list[int]:
        """Ids of the points inside the closed rectangle [xmin, xmax] x [ymin, ymax]."""
        bounds = (float(xmin), float(ymin), float(xmax), float(ymax))
        if not all(math.isfinite(v) for v in bounds):
            raise ValueError(f"query rectangle must be finite, got {bounds}")
        if xmin > xmax or ymin > ymax:
            raise ValueError(f"query rectangle needs xmin <= xmax and ymin <= ymax, got {bounds}")
        low, high = (bounds[0], bounds[1]), (bounds[2], bounds[3])
        found: list[int] = []
        stack = [self._root] if self._root != _NONE else []
        xy, alive, axis_of, left, right = self._xy, self._alive, self._axis, self._left, self._right
        visits = 0
        while stack:
            node = stack.pop()
            visits += 1
            x, y = xy[node]
            if alive[node] and low[0] <= x <= high[0] and low[1] <= y <= high[1]:
                found.append(node)
            axis = axis_of[node]
            value = xy[node][axis]
            # The pruning rule: visit a side only if the rectangle reaches its half-plane.
            if left[node] != _NONE and low[axis] <= value:
                stack.append(left[node])
            if right[node] != _NONE and high[axis] >= value:
                stack.append(right[node])
        self.last_query_visits = visits  # nodes the pruning let the last query reach
        return found

    # ------------------------------------------------------------------ internals
    def _check_id(self, point_id: int) -> None:
        if point_id not in self:
            raise KeyError(f"no point with id {point_id!r} in the tree")

    def _rebuild(self) -> None:
        """Balanced build over the live points: largest-variance axis, split at the median."""
        size = len(self._xy)
        self._axis = [0] * size
        self._left = [_NONE] * size
        self._right = [_NONE] * size
        live = np.flatnonzero(np.asarray(self._alive, dtype=bool))
        self._n_nodes = len(live)
        self._depth = 0
        self._root = _NONE
        if len(live) == 0:
            return
        xy = np.asarray(self._xy, dtype=np.float64)
        self._root = self._build(live, xy, 1)

    def _build(self, ids: np.ndarray, xy: np.ndarray, depth: int) -> int:
        self._depth = max(self._depth, depth)
        pts = xy[ids]
        axis = int(np.argmax(pts.var(axis=0))) if len(ids) > 1 else 0
        order = np.argsort(pts[:, axis], kind="stable")
        mid = len(ids) // 2
        node = int(ids[order[mid]])
        self._axis[node] = axis
        if mid > 0:
            self._left[node] = self._build(ids[order[:mid]], xy, depth + 1)
        if mid + 1 < len(ids):
            self._right[node] = self._build(ids[order[mid + 1 :]], xy, depth + 1)
        return node


def _check_points(pts: np.ndarray, name: str) -> None:
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name} must have shape [n, 2], got {tuple(pts.shape)}")
    if not np.isfinite(pts).all():
        raise ValueError(f"{name} must be finite (got NaN or inf)")
