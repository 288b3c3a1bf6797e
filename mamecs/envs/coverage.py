"""The simulator's fast path for area: a batched coverage raster in torch.

Each environment keeps a G x G grid of cells over the map; a cell is covered once the center
of the cell has been inside some disc. A disc covers, in each grid row it crosses, one
contiguous run of cells, so a stamp works row by row: the run's ends come from the circle's
equation and are then checked with the same float64 inside test a cell-by-cell rasteriser
uses, so the runs agree with it exactly. The torch layout keeps a byte per cell, read and
written as 8-byte words, a few words per disc row, instead of one index per cell; the
compiled (numba) layout keeps a bit per cell, a word or two per disc row, and is 8 times
smaller (9.5 MiB instead of 76 MiB at 1024 environments, which is what the stamp and the
observation patch spend their time reading). Every disc of every environment is
stamped at once, with no Python loop over either, and the covered count is kept as a running
total instead of being re-summed over the grid. The error of this raster against the exact
``geometry.union_area`` is measured in ``tests/envs/test_coverage.py`` and
``experiments/bench_geometry.py``.

The code keeps to what is fast in torch on a CPU: no comparisons of uint8 tensors, no mixed
dtypes in one op, no ``torch.where`` on large tensors, no bool ``index_select``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mamecs.allocator import zeros_on_huge_pages
from mamecs.envs import kernels
from mamecs.envs.kernels import resolve_backend, start_threads

DEFAULT_RESOLUTION = 256
_WORD = 8  # cells per int64 word
_MAX_CLAIMS = 254  # discs that may claim one cell in one stamp: a cell holds its claims, < 255
_SHARED = -0x0101010101010102  # 0xFEFE...FE as int64: the bits of a byte counting 2 or more
_MAX_WINDOW_WORDS = 31  # 248 cells; keeps the run-mask table (8W + 1)^2 x W words small
# The largest disc radius, in cells, whose row window fits: 2 ceil(r) + 10 <= 8 * 31.
MAX_RADIUS_CELLS = (_MAX_WINDOW_WORDS * _WORD - 10) // 2
_HAIR = 1e-6  # in cells: moves a run's computed ends outward, past any float64 rounding


@dataclass
class _Layout:
    """What stamping discs of one radius needs, whatever their centers."""

    rows: torch.Tensor  # [R] int64, 0..R-1: a disc's rows from its first
    row_words: torch.Tensor  # [R] int64, word offsets of those rows
    window_words: torch.Tensor  # [R*W] int64, word offsets of every window word of a disc
    runs: torch.Tensor  # [(8W + 1)^2, W] int64: row lo * (8W + 1) + hi + 1 has bytes lo..hi = 1
    span: int  # 8W, cells per window
    reach: int  # a run's cells lie within this many columns of the center's


@dataclass
class _DiscRows:
    """Where the discs of one stamp lie: R grid rows per disc, a window of W words per row."""

    words: torch.Tensor  # [B, N*R*W] int64, each window word's index within its env's cells
    first_word: torch.Tensor  # [B*N*R] int64, each window's first word in the flattened cells
    inside: torch.Tensor  # [B*N*R, W] int64, bytes 0/1: which cells of the window are inside
    inside_count: torch.Tensor  # [B, N] float64, cells inside each disc


class CoverageRaster:
    """Coverage grids for a batch of environments over the box (xmin, ymin, xmax, ymax).

    State, in one of two layouts, both row-major with R blank rows above and below the map so
    that every disc row, even a stray disc's, has a row to read; cells outside the map are
    never set:

    * torch backend, ``cells`` [B, (G + 2 R) * S + 8 W] uint8 with a row stride of S bytes
      (G rounded up to whole words): 0 for an uncovered cell, the number of discs that first
      covered it (>= 1) otherwise;
    * numba backend, ``bits`` [B, (G + 2 R) * S'] int64 with S' words per row (G rounded up
      to whole 64-bit words): bit c % 64 of word c // 64 of a row is cell c, set once covered.

    ``covered_grid()`` reads either as [B, G, G] bool. ``covered_cells`` [B] int64 is the
    running count of covered cells. Discs must be no larger than ``max_radius``; a disc
    reaching past the box covers only the cells inside it.

    ``backend``: ``"torch"`` computes with whole-tensor ops (any device); ``"numba"`` with the
    compiled loops of ``mamecs.envs.kernels`` (CPU only, same results); ``"auto"`` picks numba
    on a CPU. ``set_backend`` moves a raster from one to the other.
    """

    def __init__(
        self,
        num_envs: int,
        resolution: int = DEFAULT_RESOLUTION,
        box: Sequence[float] = (0.0, 0.0, 1.0, 1.0),
        max_radius: float = 0.05,
        device: torch.device | str = "cpu",
        backend: str = "auto",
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
        self.device = torch.device(device)
        self.backend = resolve_backend(backend, self.device)
        if self.backend == "numba":
            start_threads()  # before torch's thread count can be undone by a first kernel
        self.resolution = g = int(resolution)
        self.box = (xmin, ymin, xmax, ymax)
        self.max_radius = float(max_radius)
        self.cell_width = (xmax - xmin) / g
        self.cell_height = (ymax - ymin) / g
        self.cell_area = self.cell_width * self.cell_height
        self.map_area = (xmax - xmin) * (ymax - ymin)
        radius_cells = math.ceil(max(max_radius / self.cell_width, max_radius / self.cell_height))
        if radius_cells > MAX_RADIUS_CELLS:
            raise ValueError(
                f"max_radius={max_radius} spans {radius_cells} cells of a {g}-cell grid, more "
                f"than the {MAX_RADIUS_CELLS} a disc row's window holds: lower the resolution"
            )
        self.pad_rows, window_words = self._window(self.max_radius)
        self.row_stride = -(-g // _WORD) * _WORD
        self._words_per_env = (g + 2 * self.pad_rows) * self.row_stride // _WORD + window_words
        self.row_words = -(-g // kernels.WORD_BITS)  # of the compiled layout
        self.cells: torch.Tensor | None = None
        self.bits: torch.Tensor | None = None
        self._stamp_scratch: tuple[np.ndarray, np.ndarray] | None = None  # compiled stamp's
        self._allocate()
        self.covered_cells = torch.zeros(self.num_envs, dtype=torch.int64, device=self.device)
        # Cell-center heights of the padded rows, as a cell-by-cell rasteriser computes them;
        # rows off the map are infinitely far, so no disc has a run there.
        far = torch.full((self.pad_rows,), math.inf, dtype=torch.float64)
        centers = (torch.arange(g, dtype=torch.float64) + 0.5) * self.cell_height + ymin
        self._row_y = torch.cat([far, centers, far]).to(self.device)
        self._zero = torch.zeros((), dtype=torch.float64, device=self.device)
        self._signs = torch.tensor([1.0, -1.0], dtype=torch.float64, device=self.device)[
            :, None, None, None
        ]
        env = torch.arange(self.num_envs, device=self.device)
        self._env_words = env[:, None, None] * self._words_per_env  # [B, 1, 1]
        self._layouts: dict[float, _Layout] = {}

    def _allocate(self) -> None:
        """Zeroed storage of ``backend``'s layout (the other one is dropped)."""
        b, rows = self.num_envs, self.resolution + 2 * self.pad_rows
        if self.backend == "numba":
            words = rows * self.row_words
            self.cells = None
            self.bits = (
                zeros_on_huge_pages(b * words * 8, self.device).view(torch.int64).view(b, words)
            )
        else:
            row = self._words_per_env * _WORD
            self.bits = None
            self.cells = zeros_on_huge_pages(b * row, self.device).view(b, row)

    def set_backend(self, backend: str) -> None:
        """Moves the raster to ``backend``'s layout (``CoverageRaster``), keeping its coverage;
        the claim counts of the torch layout become 1 (only whether a cell is covered lasts
        beyond a stamp)."""
        backend = resolve_backend(backend, self.device)
        if backend == self.backend:
            return
        covered = self.covered_grid()
        self.backend = backend
        if backend == "numba":
            start_threads()
        self._allocate()
        self.load_grid(covered)

    def load_grid(self, covered: torch.Tensor) -> None:
        """Sets the covered cells of every environment to ``covered`` [B, G, G] bool (row = y,
        column = x), ``covered_cells`` with them: a scripted scenario's starting map."""
        b, g, pad = self.num_envs, self.resolution, self.pad_rows
        if tuple(covered.shape) != (b, g, g):
            raise ValueError(f"covered must have shape {(b, g, g)}, got {tuple(covered.shape)}")
        covered = covered.to(device=self.device, dtype=torch.bool)
        self.covered_cells.copy_(covered.sum((1, 2)))
        if self.backend == "torch":
            self.cells.zero_()
            self._map_cells().copy_(covered.to(torch.uint8))
            return
        rows = np.zeros((b, g + 2 * pad, self.row_words * kernels.WORD_BITS), dtype=np.uint8)
        rows[:, pad : pad + g, :g] = covered.numpy()
        packed = np.packbits(rows, axis=-1, bitorder="little").view(np.int64)
        self.bits.copy_(torch.from_numpy(packed.reshape(b, -1)))

    # ------------------------------------------------------------------ queries
    @property
    def covered_area(self) -> torch.Tensor:
        """Covered area per environment, [B]."""
        return self.covered_cells.to(torch.float32) * self.cell_area

    @property
    def exploration_rate(self) -> torch.Tensor:
        """Covered fraction of the map per environment, [B]."""
        return self.covered_cells.to(torch.float32) * (self.cell_area / self.map_area)

    def _map_cells(self) -> torch.Tensor:
        """The torch layout's map cells as a view, [B, G, G] uint8, row = y, column = x."""
        g, s = self.resolution, self.row_stride
        first = self.pad_rows * s
        return self.cells[:, first : first + g * s].view(self.num_envs, g, s)[..., :g]

    def covered_grid(self, env: int | None = None) -> torch.Tensor:
        """The covered cells as bool images, row = y, column = x: [B, G, G], or [G, G] for
        one ``env``. A copy, in either layout."""
        if self.backend == "torch":
            cells = self._map_cells()
            return (cells if env is None else cells[env]).to(torch.bool)
        g, pad = self.resolution, self.pad_rows
        bits = self.bits if env is None else self.bits[env : env + 1]
        rows = bits.numpy().view(np.uint8).reshape(bits.shape[0], g + 2 * pad, -1)
        cells = np.unpackbits(rows[:, pad : pad + g], axis=-1, count=g, bitorder="little")
        grid = torch.from_numpy(cells).to(torch.bool)
        return grid if env is None else grid[0]

    def known_around(self, centers: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """Whether the points of a square grid around each center lie in a covered cell or
        outside the map: ``centers`` [B, N, 2], ``offsets`` [P] the grid's steps along either
        axis; returns [B, N, P, P] with point (i, j) at ``center + (offsets[j], offsets[i])``.

        Rows and columns are found once per axis ([B, N, P]) and only combined for the lookup.
        """
        b, n = centers.shape[:2]
        g, (xmin, ymin, _, _) = self.resolution, self.box
        if self.backend == "numba" and centers.dtype == offsets.dtype == torch.float32:
            p = offsets.numel()
            out = torch.empty(b, n, p * p, dtype=torch.uint8)
            kernels.known_around(
                self.bit_words(),
                centers.detach().contiguous().numpy(),
                offsets.detach().contiguous().numpy(),
                xmin,
                ymin,
                self.cell_width,
                self.cell_height,
                g,
                self.pad_rows,
                self.row_words,
                out.numpy(),
            )
            return out.view(torch.bool).view(b, n, p, p)
        col = ((centers[..., 0:1] + offsets - xmin) / self.cell_width).floor_()  # [B, N, P]
        row = ((centers[..., 1:2] + offsets - ymin) / self.cell_height).floor_()
        col_off = (col < 0) | (col >= g)
        row_off = (row < 0) | (row >= g)
        col = col.clamp_(0, g - 1).long()
        row = (row.clamp_(0, g - 1).long() + self.pad_rows) * self.row_stride
        index = (row[..., :, None] + col[..., None, :]).view(b, -1)
        known = self.cells.gather(1, index).view(b, n, offsets.numel(), -1).to(torch.bool)
        return known.logical_or_(row_off[..., :, None] | col_off[..., None, :])

    def bit_words(self) -> np.ndarray:
        """The compiled layout's words as the uint64 array the kernels take (a view)."""
        return self.bits.numpy().view(np.uint64)

    # ------------------------------------------------------------------ updates
    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Clears the environments where ``mask`` [B] is True (all when None)."""
        state = self.cells if self.bits is None else self.bits
        if mask is None:
            state.zero_()
            self.covered_cells.zero_()
            return
        mask = mask.to(device=self.device, dtype=torch.bool).reshape(self.num_envs)
        state.masked_fill_(mask[:, None], 0)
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
        if self.backend == "numba":
            return self._stamp_compiled(centers, active, radius)
        rows = self._disc_rows(centers, active, radius)
        before = self._read(rows)  # [B*N*R, W]
        fresh = rows.inside.bitwise_and_(_zero_bytes(before))
        # A fresh cell gets +1 from each disc that claims it, so afterwards it holds k. Whole
        # words are added: a fresh byte starts at 0 and ends at k <= 254, so nothing carries.
        words = self.cells.view(torch.int64)
        words.scatter_add_(1, rows.words, fresh.view(b, -1))
        fresh_count = _count_bytes(fresh.view(b, n, -1, fresh.shape[-1]))
        surplus = self._shared_surplus(rows, before, fresh)  # overwrites before
        new_cells = fresh_count - surplus
        self.covered_cells += new_cells.sum(1).round().to(torch.int64)
        seen_cells = rows.inside_count - fresh_count
        area = self.cell_area
        return (new_cells * area).to(centers.dtype), (seen_cells * area).to(centers.dtype)

    def _stamp_compiled(
        self,
        centers: torch.Tensor,
        active: torch.Tensor,
        radius: float,
        bits: np.ndarray | None = None,
        covered: np.ndarray | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``stamp`` through ``kernels.stamp_discs``, with ``_disc_rows``'s constants, into
        the raster's state or the given ``bits`` and ``covered`` arrays."""
        self._check_discs(centers, active, radius)
        centers, active = centers.detach().contiguous(), active.detach().contiguous()
        # numpy's test of the whole array first: a few torch ops on [B, N, 2] cost more than
        # the stamp of a handful of discs, and only an active disc must be finite.
        if not np.isfinite(centers.numpy()).all():
            bad = centers[active & ~torch.isfinite(centers).all(-1)][:4].tolist()
            if bad:
                raise ValueError(f"active disc centers must be finite, got {bad}")
        b, n = centers.shape[:2]
        new_cells = np.empty((b, n))
        seen_cells = np.empty((b, n))
        kernels.stamp_discs(
            self.bit_words() if bits is None else bits,
            self.covered_cells.numpy() if covered is None else covered,
            centers.numpy(),
            active.numpy(),
            self.compiled_grid(radius),
            new_cells,
            seen_cells,
            *self.stamp_scratch(),
        )
        area = self.cell_area
        new_area = torch.from_numpy(new_cells).mul_(area).to(centers.dtype)
        return new_area, torch.from_numpy(seen_cells).mul_(area).to(centers.dtype)

    def stamp_scratch(self) -> tuple[np.ndarray, np.ndarray]:
        """The compiled stamp's zero scratch (``kernels.stamp_discs``), made once: every stamp
        leaves it zero."""
        if self._stamp_scratch is None:
            chunks, words = min(self.num_envs, kernels.STAMP_CHUNKS), self.bits.shape[1]
            self._stamp_scratch = (
                np.zeros((chunks, 2 * words), np.uint64),
                np.zeros((chunks, words * kernels.WORD_BITS), np.uint16),
            )
        return self._stamp_scratch

    def compiled_grid(self, radius: float) -> kernels.RasterGrid:
        """The compiled stamp's constants for discs of ``radius``."""
        g, pad, (xmin, ymin, _, _) = self.resolution, self.pad_rows, self.box
        cw, ch = self.cell_width, self.cell_height
        return kernels.RasterGrid(
            g=g,
            pad=pad,
            n_rows=self._window(radius)[0],
            row_words=self.row_words,
            row_y=self._row_y.numpy(),
            first_shift=pad - 1.5 - (ymin + radius) / ch,
            inv_ch=1.0 / ch,
            col_shift=xmin / cw + 0.5,
            inv_cw=1.0 / cw,
            cell_width=cw,
            xmin=xmin,
            r2=radius * radius,
            hair=_HAIR,
        )

    def seen_area(self, centers: torch.Tensor, active: torch.Tensor, radius: float) -> torch.Tensor:
        """Area of each disc [B, N] already covered, without covering anything."""
        if self.backend == "numba":  # a stamp into scratch copies: not on the hot path
            bits, covered = self.bit_words().copy(), self.covered_cells.numpy().copy()
            return self._stamp_compiled(centers, active, radius, bits, covered)[1]
        b, n = centers.shape[:2]
        rows = self._disc_rows(centers, active, radius)
        fresh = rows.inside & _zero_bytes(self._read(rows))
        seen_cells = rows.inside_count - _count_bytes(fresh.view(b, n, -1, fresh.shape[-1]))
        return (seen_cells * self.cell_area).to(centers.dtype)

    # ------------------------------------------------------------------ internals
    def _window(self, radius: float) -> tuple[int, int]:
        """Rows R a disc of this radius may cross, and words W read in each of them."""
        rx, ry = radius / self.cell_width, radius / self.cell_height
        rows = math.floor(2 * ry) + 4  # from one row below the first to one past the last
        # A run lies within ceil(rx) + 1 cells of the center's column, and the window starts
        # at a word boundary up to 7 cells before the leftmost of them.
        words = -(-(2 * math.ceil(rx) + 3 + _WORD - 1) // _WORD)
        return rows, words

    def _layout(self, radius: float) -> _Layout:
        """The constants of stamping discs of one radius (made once per radius)."""
        if radius not in self._layouts:
            n_rows, width = self._window(radius)
            row_words = torch.arange(n_rows) * (self.row_stride // _WORD)
            span = width * _WORD
            column = torch.arange(span)
            lo = torch.arange(span + 1).repeat_interleave(span + 1)[:, None]
            hi = torch.arange(-1, span).repeat(span + 1)[:, None]
            runs = ((column >= lo) & (column <= hi)).to(torch.uint8).view(torch.int64)
            self._layouts[radius] = _Layout(
                rows=torch.arange(n_rows, device=self.device),
                row_words=row_words.to(self.device),
                window_words=(row_words[:, None] + torch.arange(width)).view(-1).to(self.device),
                runs=runs.to(self.device),
                span=span,
                reach=math.ceil(radius / self.cell_width) + 1,
            )
        return self._layouts[radius]

    def _read(self, rows: _DiscRows) -> torch.Tensor:
        """A copy of every disc row's window of W words, [B*N*R, W] int64."""
        flat = self.cells.view(torch.int64).view(-1)
        width = rows.inside.shape[-1]
        windows = flat.as_strided((flat.numel() - width + 1, width), (1, 1))
        return windows.index_select(0, rows.first_word)

    def _shared_surplus(
        self, rows: _DiscRows, before: torch.Tensor, fresh: torch.Tensor
    ) -> torch.Tensor:
        """Per disc [B, N]: the cells it counted as fresh beyond its 1/k shares, sum of 1 - 1/k.

        Called right after the fresh cells were added in, when a cell holds its old value plus
        this call's claims. Only discs with a cell claimed twice or more have a surplus. On the
        CPU they are picked out first (they are few: the bodies repel); on a GPU that would be
        a host sync, so every disc is computed.
        """
        b, n = rows.inside_count.shape
        # This call's claims, byte by byte: no byte borrows, none being below its old value.
        claims = self._read(rows).sub_(before).view(b * n, -1)
        fresh = fresh.view(b * n, -1)
        if self.device.type == "cpu":
            which = torch.bitwise_and(claims, _SHARED, out=before.view_as(claims))
            which = which.any(-1).nonzero().squeeze(1)
            surplus = torch.zeros(b * n, dtype=torch.float64)
            if which.numel() == 0:
                return surplus.view(b, n)
            fresh, claims = fresh[which], claims[which]
        k = claims.view(torch.uint8).to(torch.float64).clamp_(min=1.0)
        per_disc = (fresh.view(torch.uint8).to(torch.float64) * (1.0 - 1.0 / k)).sum(-1)
        if self.device.type != "cpu":
            return per_disc.view(b, n)
        return surplus.index_copy_(0, which, per_disc).view(b, n)

    def _check_discs(self, centers: torch.Tensor, active: torch.Tensor, radius: float) -> None:
        if centers.dim() != 3 or centers.shape[-1] != 2 or centers.shape[0] != self.num_envs:
            raise ValueError(
                f"centers must have shape [{self.num_envs}, N, 2] (one row per environment), "
                f"got {tuple(centers.shape)}"
            )
        if active.shape != centers.shape[:2]:
            raise ValueError(
                f"active must have shape {tuple(centers.shape[:2])}, got {tuple(active.shape)}"
            )
        if not (0 < radius <= self.max_radius):
            raise ValueError(f"radius must be in (0, max_radius={self.max_radius}], got {radius!r}")

    def _disc_rows(self, centers: torch.Tensor, active: torch.Tensor, radius: float) -> _DiscRows:
        """Each disc's rows: the run of cells whose center is inside, and the words to touch.

        The inside test is ``(x_c - x)^2 + (y_c - y)^2 <= r^2`` in float64. A run's ends come
        from the circle's equation, moved outward by a hair, then in by one cell where the
        test says the end cell is outside.
        """
        self._check_discs(centers, active, radius)
        b, n = centers.shape[:2]
        g, pad, (xmin, ymin, _, _) = self.resolution, self.pad_rows, self.box
        cw, ch, r2 = self.cell_width, self.cell_height, radius * radius
        layout = self._layout(radius)
        xy = centers.to(torch.float64)
        x, y = xy[..., 0:1], xy[..., 1:2]  # [B, N, 1]

        # The first of the disc's R rows, counted from the top padding row. An inactive disc
        # takes R rows of the bottom padding, a stray one rows of padding or none of its own.
        first = y.mul(1.0 / ch).add_(pad - 1.5 - (ymin + radius) / ch).ceil_().clamp_(0, g + pad)
        first = first.masked_fill_(~active[..., None], g + pad).long()
        row = first + layout.rows  # [B, N, R]
        dy2 = torch.take(self._row_y, row).sub_(y).square_()
        half = torch.rsub(dy2, r2).clamp_(min=0.0).sqrt_().mul_(1.0 / cw)  # in cells

        # Both ends at once, the right one negated so that one ceil serves both:
        # ends[0] = lo, -ends[1] = hi. Outward by a hair, then in by one cell where the end
        # cell fails the inside test.
        column = x.mul(1.0 / cw).sub_(xmin / cw + 0.5)  # the center, in cell-center units
        ends = torch.sub((column * self._signs).sub_(_HAIR), half).ceil_()  # [2, B, N, R]
        col = ends * self._signs
        gap = col.add_(0.5).mul_(cw).add_(xmin).sub_(x).square_().add_(dy2).sub_(r2)
        ends += torch.heaviside(gap, self._zero)
        lo, hi = ends[0].clamp_(min=0.0), ends[1].neg().clamp_(max=g - 1.0)
        inside_count = (hi - lo).add_(1.0).clamp_(min=0.0).sum(-1)  # [B, N]

        # Each disc's window starts at the word holding its leftmost possible cell.
        span = layout.span
        start = (column + 0.5).floor_().clamp_(0, g - 1).sub_(layout.reach).clamp_(min=0.0)
        start = start.div_(_WORD).floor_()  # in words, [B, N, 1]
        lo_in = lo.sub_(start * _WORD).clamp_(0, span)
        hi_in = hi.sub_(start * _WORD).clamp_(-1, span - 1)  # lo_in > hi_in: no run
        mask_index = lo_in.mul_(span + 1).add_(hi_in).add_(1.0).long().view(-1)
        inside = layout.runs.index_select(0, mask_index)

        disc_word = first * (self.row_stride // _WORD) + start.long()  # [B, N, 1]
        return _DiscRows(
            words=(disc_word + layout.window_words).view(b, -1),
            first_word=((disc_word + self._env_words) + layout.row_words).view(-1),
            inside=inside,
            inside_count=inside_count,
        )


def _zero_bytes(words: torch.Tensor) -> torch.Tensor:
    """Words with byte 1 where the byte of ``words`` is 0, else 0 (same shape, int64)."""
    return torch.logical_not(words.view(torch.uint8)).view(torch.uint8).view(torch.int64)


def _count_bytes(fresh: torch.Tensor) -> torch.Tensor:
    """Bytes set to 1 in the window words [B, N, R, W] of 0/1 bytes, per [B, N], as float64.

    The words are added as integers: a byte lane that gathers at most 127 ones carries into
    neither the next lane nor the sign bit, so whole discs are summed at once when R*W <= 127
    and row by row (W <= 31 always) otherwise; the 8 lanes are added at the end.
    """
    b, n = fresh.shape[:2]
    if fresh.shape[-2] * fresh.shape[-1] <= 127:
        fresh = fresh.reshape(b, n, -1)
    lanes = fresh.sum(-1, keepdim=True).view(torch.uint8)  # [B, N, (R,) 8]
    return lanes.view(b, n, -1).sum(-1, dtype=torch.float64)
