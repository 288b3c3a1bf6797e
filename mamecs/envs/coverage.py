"""The simulator's fast path for area: a batched coverage raster in torch.

Each environment keeps a G x G grid of cells over the map; a cell is covered once the center
of the cell has been inside some disc. Stamping the discs of every agent in every
environment is two gathers and one scatter-add over a fixed stencil of cells around each disc,
with no Python loop over environments or agents, and the covered count is kept as a running
total instead of being re-summed over the grid. The error of this raster against the exact
``geometry.union_area`` is measured in ``tests/envs/test_coverage.py`` and
``experiments/bench_geometry.py``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

DEFAULT_RESOLUTION = 256
_PADDING = 255  # cell value outside the map: never seen, never fresh
_MAX_CLAIMS = _PADDING - 1  # discs that may claim one cell in one stamp


class CoverageRaster:
    """Coverage grids for a batch of environments over the box (xmin, ymin, xmax, ymax).

    State: ``cells`` [B, P*P] uint8 over the G x G map grid framed by a border of padding
    cells (P = G + 2 * pad): 0 for an uncovered map cell, 1..254 for a covered one, 255 for
    the padding, so a disc near the wall needs no bounds test. ``covered_cells`` [B] int64 is the
    running count of covered map cells. Discs must be centered inside the box and no larger
    than ``max_radius``.
    """

    def __init__(
        self,
        num_envs: int,
        resolution: int = DEFAULT_RESOLUTION,
        box: Sequence[float] = (0.0, 0.0, 1.0, 1.0),
        max_radius: float = 0.05,
        device: torch.device | str = "cpu",
    ) -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs!r}")
        if int(resolution) < 2:
            raise ValueError(f"resolution must be >= 2, got {resolution!r}")
        xmin, ymin, xmax, ymax = (float(v) for v in box)
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(f"box must have xmin < xmax and ymin < ymax, got {tuple(box)!r}")
        if not (max_radius > 0 and math.isfinite(max_radius)):
            raise ValueError(f"max_radius must be finite and > 0, got {max_radius!r}")
        self.num_envs = int(num_envs)
        self.resolution = g = int(resolution)
        self.box = (xmin, ymin, xmax, ymax)
        self.max_radius = float(max_radius)
        self.device = torch.device(device)
        self.cell_width = (xmax - xmin) / g
        self.cell_height = (ymax - ymin) / g
        self.cell_area = self.cell_width * self.cell_height
        self.map_area = (xmax - xmin) * (ymax - ymin)
        self.pad = (
            max(math.ceil(max_radius / self.cell_width), math.ceil(max_radius / self.cell_height))
            + 2
        )
        self._side = g + 2 * self.pad
        blank = torch.full(
            (self._side, self._side), _PADDING, dtype=torch.uint8, device=self.device
        )
        blank[self.pad : self.pad + g, self.pad : self.pad + g] = 0
        self._blank = blank.reshape(1, -1)
        self.cells = self._blank.repeat(self.num_envs, 1)
        self.covered_cells = torch.zeros(self.num_envs, dtype=torch.int64, device=self.device)
        self._stencils: dict[float, tuple[torch.Tensor, torch.Tensor]] = {}

    # ------------------------------------------------------------------ queries
    @property
    def covered_area(self) -> torch.Tensor:
        """Covered area per environment, [B]."""
        return self.covered_cells.to(torch.float32) * self.cell_area

    @property
    def exploration_rate(self) -> torch.Tensor:
        """Covered fraction of the map per environment, [B]."""
        return self.covered_cells.to(torch.float32) * (self.cell_area / self.map_area)

    def grid(self, env: int = 0) -> torch.Tensor:
        """The covered cells of one environment as a [G, G] bool image, row = y, column = x."""
        p, g = self.pad, self.resolution
        return self.cells[env].view(self._side, self._side)[p : p + g, p : p + g] > 0

    def known_at(self, points: torch.Tensor) -> torch.Tensor:
        """Whether each point [B, M, 2] lies in a covered cell or outside the map, [B, M]."""
        g = self.resolution
        col = ((points[..., 0] - self.box[0]) / self.cell_width).floor()
        row = ((points[..., 1] - self.box[1]) / self.cell_height).floor()
        in_map = (col >= 0) & (col < g) & (row >= 0) & (row < g)
        col = col.clamp(0, g - 1).long() + self.pad
        row = row.clamp(0, g - 1).long() + self.pad
        value = self.cells.gather(1, row * self._side + col)
        return ~in_map | (value > 0)

    # ------------------------------------------------------------------ updates
    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Clears the environments where ``mask`` [B] is True (all when None)."""
        if mask is None:
            self.cells.copy_(self._blank.expand_as(self.cells))
            self.covered_cells.zero_()
            return
        mask = mask.to(device=self.device, dtype=torch.bool).reshape(self.num_envs)
        self.cells.copy_(torch.where(mask[:, None], self._blank, self.cells))
        self.covered_cells.masked_fill_(mask, 0)

    def stamp(
        self, centers: torch.Tensor, active: torch.Tensor, radius: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Covers the discs of radius ``radius`` at ``centers`` [B, N, 2] where ``active`` [B, N].

        Returns, per disc, ``(new_area, seen_area)`` [B, N]: the area it covers for the first
        time, and the area of it that was covered before this call (S_inter). A new cell
        claimed by k discs in the same call gives each 1/k of its area, so the discs' new areas
        add up exactly to the growth of the covered area.
        """
        b, n = centers.shape[:2]
        if n > _MAX_CLAIMS:
            raise ValueError(f"at most {_MAX_CLAIMS} discs per environment, got {n}")
        flat, inside = self._disc_cells(centers, active, radius)  # [B, N*W]
        before = self.cells.gather(1, flat)
        seen = inside & (before > 0) & (before != _PADDING)
        fresh = inside & (before == 0)
        # A fresh cell gets +1 from each disc that claims it, so afterwards it holds k.
        self.cells.scatter_add_(1, flat, fresh.view(torch.uint8))
        claims = self.cells.gather(1, flat)
        # Cells outside every disc may still be uncovered (0 claims): clamp before dividing.
        share = fresh.view(torch.uint8).to(torch.float32) / claims.to(torch.float32).clamp_(min=1)
        self.covered_cells += share.sum(1).round().to(torch.int64)
        new_area = share.view(b, n, -1).sum(-1).to(centers.dtype) * self.cell_area
        seen_area = _count(seen.view(b, n, -1)).to(centers.dtype) * self.cell_area
        return new_area, seen_area

    def seen_area(self, centers: torch.Tensor, active: torch.Tensor, radius: float) -> torch.Tensor:
        """Area of each disc [B, N] already covered, without covering anything."""
        b, n = centers.shape[:2]
        flat, inside = self._disc_cells(centers, active, radius)
        before = self.cells.gather(1, flat)
        seen = inside & (before > 0) & (before != _PADDING)
        return _count(seen.view(b, n, -1)).to(centers.dtype) * self.cell_area

    # ------------------------------------------------------------------ internals
    def _stencil(self, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The cells a disc centered anywhere in cell (0, 0) can reach.

        Returns their flat offsets [W] and the terms [4, W] of the inside test, written so
        that one matrix product gives |cell center - disc center|^2 - r^2 for every pair.
        """
        key = float(radius)
        if key not in self._stencils:
            if not (0 < key <= self.max_radius):
                raise ValueError(
                    f"radius must be in (0, max_radius={self.max_radius}], got {radius!r}"
                )
            rx, ry = key / self.cell_width, key / self.cell_height
            kx, ky = math.ceil(rx) + 1, math.ceil(ry) + 1
            dy, dx = torch.meshgrid(
                torch.arange(-ky, ky + 1), torch.arange(-kx, kx + 1), indexing="ij"
            )
            # Nearest point of the center's cell [0, 1]^2 to the offset cell's center.
            gap_x = ((dx + 0.5).clamp(0, 1) - (dx + 0.5)) / rx
            gap_y = ((dy + 0.5).clamp(0, 1) - (dy + 0.5)) / ry
            reach = gap_x**2 + gap_y**2 <= 1.0
            dx, dy = dx[reach], dy[reach]
            ax = (dx.double() + 0.5) * self.cell_width  # cell centers, from the cell's corner
            ay = (dy.double() + 0.5) * self.cell_height
            terms = torch.stack([-2 * ax, -2 * ay, torch.ones_like(ax), ax * ax + ay * ay])
            self._stencils[key] = (
                (dy * self._side + dx).to(self.device),
                terms.to(self.device, torch.float32),
            )
        return self._stencils[key]

    def _disc_cells(
        self, centers: torch.Tensor, active: torch.Tensor, radius: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat cell indices [B, N*W] around each disc and whether the cell's center is inside."""
        if centers.dim() != 3 or centers.shape[-1] != 2:
            raise ValueError(f"centers must have shape [B, N, 2], got {tuple(centers.shape)}")
        offsets, terms = self._stencil(radius)
        b, n = centers.shape[:2]
        g = self.resolution
        ux = (centers[..., 0] - self.box[0]) / self.cell_width  # position in cell units
        uy = (centers[..., 1] - self.box[1]) / self.cell_height
        col = ux.floor().clamp(-1, g)  # clamped so a stray center can never index out of bounds
        row = uy.floor().clamp(-1, g)
        px = ((ux - col) * self.cell_width).to(torch.float32)  # offset within its cell
        py = ((uy - row) * self.cell_height).to(torch.float32)
        far = torch.where(active, 0.0, 1e30)  # an inactive disc is outside every cell
        features = torch.stack(
            [px, py, px * px + py * py - radius * radius + far, torch.ones_like(px)], -1
        )
        inside = (features.view(-1, 4) @ terms).view(b, -1) <= 0.0
        base = (row.long() + self.pad) * self._side + col.long() + self.pad  # [B, N]
        flat = (base[..., None] + offsets).view(b, -1)
        return flat, inside


def _count(mask: torch.Tensor) -> torch.Tensor:
    """Number of True entries along the last dimension (summing bytes: no int64 copy)."""
    return mask.view(torch.uint8).sum(-1, dtype=torch.int32)
