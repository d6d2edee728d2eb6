"""Occupancy grids: sparse tiled grids over the world bounds, rasterised shapes, windows for A*."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
import numpy.typing as npt

from companion.world.geometry.shapes import Shape, Vec

TILE = 64  # cells a side of one tile of an occupancy grid: 4 KiB of bools, 32 m at 0.5 m cells

Window = tuple[int, int, int, int]  # cells i0, j0, i1, j1 (the ends exclusive)


class OccupancyGrid:
    """A boolean grid over the world bounds; cell (i, j) covers x in [x0 + i*c, x0 + (i+1)*c).

    Boolean unless a `dtype` is given: the obstacle memory keeps per-cell evidence (int8) and the point
    that marked a cell (two float32s) in grids of the same tiling, so they cost what was sensed too. A
    zero (or a missing tile) is free; `window`, `lookup` and `put` hand and take values of the dtype.

    Stored sparse, as TILE x TILE tiles in a dict: a tile is allocated when a cell in it is first set,
    and a missing tile reads as free. Memory grows with what was marked, not with the bounds: a
    10 km x 10 km world at 0.5 m cells (400 M cells) costs only the tiles round what was sensed.

    `window(w)` hands a dense bool array of one window (what A* searches), `lookup` many cells at
    once; `occupied` gives numpy-style indexing (`[i, j]`, `[i0:i1, j0:j1]`, `[ci, cj]` arrays, `.any()`)
    over the whole grid for callers and tests that think of it as one array.
    """

    def __init__(self, origin: Sequence[float], cell_size: float, shape: tuple[int, int], tile: int = TILE,
                 dtype: npt.DTypeLike = bool):
        self.origin: Vec = (float(origin[0]), float(origin[1]))
        self.cell_size = float(cell_size)
        self.shape: tuple[int, int] = (int(shape[0]), int(shape[1]))
        self.tile = int(tile)
        self.dtype = np.dtype(dtype)
        self.tiles: dict[tuple[int, int], np.ndarray] = {}

    @classmethod
    def empty(cls, bounds: tuple[Sequence[float], Sequence[float]], cell_size: float,
              tile: int = TILE, dtype: npt.DTypeLike = bool) -> OccupancyGrid:
        (x0, y0), (x1, y1) = bounds
        nx = max(1, int(math.ceil((x1 - x0) / cell_size - 1e-9)))
        ny = max(1, int(math.ceil((y1 - y0) / cell_size - 1e-9)))
        return cls((x0, y0), cell_size, (nx, ny), tile, dtype)

    def like(self, dtype: npt.DTypeLike) -> OccupancyGrid:
        """An empty grid over the same cells and tiling, of another dtype."""
        return OccupancyGrid(self.origin, self.cell_size, self.shape, self.tile, dtype)

    def _new_tile(self) -> np.ndarray:
        return np.zeros((self.tile, self.tile), dtype=self.dtype)

    @classmethod
    def from_array(cls, origin: Sequence[float], cell_size: float, occupied: np.ndarray,
                   tile: int = TILE) -> OccupancyGrid:
        """A tiled grid holding a dense bool array's cells."""
        grid = cls(origin, cell_size, np.shape(occupied), tile)
        grid._or_block((0, 0, *grid.shape), np.asarray(occupied, dtype=bool))
        return grid

    # -- storage ---------------------------------------------------------------------------------

    @property
    def occupied(self) -> _Cells:
        """numpy-style indexing over all cells (reads of a slice are copies or read-only views)."""
        return _Cells(self)

    @property
    def nbytes(self) -> int:
        """Bytes held by the allocated tiles."""
        return len(self.tiles) * self.tile * self.tile * self.dtype.itemsize

    def any(self) -> bool:
        return any(t.any() for t in self.tiles.values())

    def get(self, cell: Sequence[int]) -> bool:
        """Is this cell occupied (IndexError outside the grid, as numpy would)."""
        i, j = self._check(int(cell[0]), int(cell[1]))
        t = self.tiles.get((i // self.tile, j // self.tile))
        return t is not None and bool(t[i % self.tile, j % self.tile])

    def set(self, cell: Sequence[int], value: bool = True) -> bool:
        """Mark (or clear) one cell; True when that changed it."""
        i, j = self._check(int(cell[0]), int(cell[1]))
        key, n = (i // self.tile, j // self.tile), self.tile
        t = self.tiles.get(key)
        if t is None:
            if not value:
                return False
            t = self.tiles[key] = self._new_tile()
        old = bool(t[i % n, j % n])
        t[i % n, j % n] = bool(value)
        return old != bool(value)

    def _check(self, i: int, j: int) -> tuple[int, int]:
        nx, ny = self.shape
        if not (-nx <= i < nx and -ny <= j < ny):
            raise IndexError(f"cell {(i, j)} is outside a grid of {self.shape}")
        return i % nx, j % ny  # negative counts from the end, as numpy's

    def clip(self, w: Sequence[int]) -> Window:
        """A window clamped to the grid."""
        return max(int(w[0]), 0), max(int(w[1]), 0), min(int(w[2]), self.shape[0]), min(int(w[3]), self.shape[1])

    def _tiles_over(self, w: Window):
        """(tile key, the window's part in that tile) for every tile the window meets, allocated or not."""
        n = self.tile
        i0, j0, i1, j1 = w
        for ti in range(i0 // n, (i1 - 1) // n + 1):
            for tj in range(j0 // n, (j1 - 1) // n + 1):
                yield (ti, tj), (max(i0, ti * n), max(j0, tj * n), min(i1, (ti + 1) * n), min(j1, (tj + 1) * n))

    def _allocated_over(self, w: Window):
        """(tile, the window's part in it) for the allocated tiles the window meets."""
        n = self.tile
        i0, j0, i1, j1 = w
        span = ((i1 - 1) // n - i0 // n + 1) * ((j1 - 1) // n - j0 // n + 1)
        if span <= len(self.tiles):
            for key, part in self._tiles_over(w):
                t = self.tiles.get(key)
                if t is not None:
                    yield t, key, part
        else:  # a window over more tiles than are allocated: walk the allocated ones instead
            for (ti, tj), t in self.tiles.items():
                part = (max(i0, ti * n), max(j0, tj * n), min(i1, (ti + 1) * n), min(j1, (tj + 1) * n))
                if part[0] < part[2] and part[1] < part[3]:
                    yield t, (ti, tj), part

    def any_in(self, w: Sequence[int]) -> bool:
        """Is any cell of the window occupied (cheap when its tiles are not allocated)."""
        i0, j0, i1, j1 = self.clip(w)
        if i1 <= i0 or j1 <= j0 or not self.tiles:
            return False
        n = self.tile
        for t, (ti, tj), (a0, b0, a1, b1) in self._allocated_over((i0, j0, i1, j1)):
            if t[a0 - ti * n:a1 - ti * n, b0 - tj * n:b1 - tj * n].any():
                return True
        return False

    def window(self, w: Sequence[int] | None = None) -> np.ndarray:
        """The cells of a window (i0, j0, i1, j1 exclusive, clamped to the grid) as a dense bool array.

        A read-only view of a tile when the window lies in one, else a fresh array of the window built from
        the allocated tiles it meets: its cost is the window's, never the world's. Write through `set`,
        `rasterise` or `stamp_discs`, not into this array.
        """
        i0, j0, i1, j1 = self.clip(w if w is not None else (0, 0, *self.shape))
        if i1 <= i0 or j1 <= j0:
            return np.zeros((max(i1 - i0, 0), max(j1 - j0, 0)), dtype=self.dtype)
        n = self.tile
        if i0 // n == (i1 - 1) // n and j0 // n == (j1 - 1) // n and (i0 // n, j0 // n) in self.tiles:
            ti, tj = i0 // n, j0 // n
            view = self.tiles[ti, tj][i0 - ti * n:i1 - ti * n, j0 - tj * n:j1 - tj * n]
            view.flags.writeable = False
            return view
        out = np.zeros((i1 - i0, j1 - j0), dtype=self.dtype)
        for t, (ti, tj), (a0, b0, a1, b1) in self._allocated_over((i0, j0, i1, j1)):
            out[a0 - i0:a1 - i0, b0 - j0:b1 - j0] = t[a0 - ti * n:a1 - ti * n, b0 - tj * n:b1 - tj * n]
        return out

    def lookup(self, ci: np.ndarray, cj: np.ndarray) -> np.ndarray:
        """occupied[ci, cj] for arrays of cells (IndexError outside the grid)."""
        ci, cj = np.broadcast_arrays(np.asarray(ci, dtype=np.int64), np.asarray(cj, dtype=np.int64))
        nx, ny = self.shape
        if ci.size and (ci.min() < -nx or ci.max() >= nx or cj.min() < -ny or cj.max() >= ny):
            raise IndexError(f"cells outside a grid of {self.shape}")
        ci, cj = ci % nx, cj % ny
        out = np.zeros(ci.shape, dtype=self.dtype)
        if not self.tiles or ci.size == 0:
            return out
        n = self.tile
        ti, tj = ci // n, cj // n
        keys = ti * ((ny - 1) // n + 1) + tj
        for k in np.unique(keys):
            t = self.tiles.get((int(k) // ((ny - 1) // n + 1), int(k) % ((ny - 1) // n + 1)))
            if t is not None:
                m = keys == k
                out[m] = t[ci[m] % n, cj[m] % n]
        return out

    def put(self, ci: np.ndarray, cj: np.ndarray, values: np.ndarray | float) -> None:
        """grid[ci, cj] = values for arrays of cells inside the grid, allocating the tiles written to
        (a zero written to a missing tile allocates nothing: it reads as zero already)."""
        ci, cj = np.asarray(ci, dtype=np.int64).ravel(), np.asarray(cj, dtype=np.int64).ravel()
        vals = np.broadcast_to(np.asarray(values, dtype=self.dtype.base), ci.shape + self.dtype.shape)
        n, nty = self.tile, (self.shape[1] - 1) // self.tile + 1
        keys = (ci // n) * nty + cj // n
        for k in np.unique(keys).tolist():
            m = keys == k
            key = (k // nty, k % nty)
            t = self.tiles.get(key)
            if t is None:
                if not vals[m].any():
                    continue
                t = self.tiles[key] = self._new_tile()
            t[ci[m] % n, cj[m] % n] = vals[m]

    def has_tiles_in(self, w: Sequence[int]) -> bool:
        """Is any tile under the window allocated: a dict lookup a tile, no cell read (a quick 'nothing here')."""
        i0, j0, i1, j1 = self.clip(w)
        return i1 > i0 and j1 > j0 and any(key in self.tiles for key, _ in self._tiles_over((i0, j0, i1, j1)))

    def _or_block(self, w: Window, mask: np.ndarray) -> int:
        """OR a mask shaped like window w into the grid, allocating only the tiles it marks; returns the
        cells newly marked."""
        n = self.tile
        i0, j0 = w[0], w[1]
        newly = 0
        for key, (a0, b0, a1, b1) in self._tiles_over(w):
            part = mask[a0 - i0:a1 - i0, b0 - j0:b1 - j0]
            if not part.any():
                continue
            t = self.tiles.get(key)
            if t is None:
                t = self.tiles[key] = self._new_tile()
            block = t[a0 - key[0] * n:a1 - key[0] * n, b0 - key[1] * n:b1 - key[1] * n]
            newly += int(np.count_nonzero(part & ~block))
            block |= part
        return newly

    def _assign_block(self, w: Window, values: np.ndarray | bool) -> None:
        """Set a window to values (a bool or an array shaped like it)."""
        i0, j0, i1, j1 = w
        vals = np.broadcast_to(np.asarray(values, dtype=bool), (i1 - i0, j1 - j0))
        n = self.tile
        for key, (a0, b0, a1, b1) in self._tiles_over(w):
            part = vals[a0 - i0:a1 - i0, b0 - j0:b1 - j0]
            t = self.tiles.get(key)
            if t is None:
                if not part.any():
                    continue
                t = self.tiles[key] = self._new_tile()
            t[a0 - key[0] * n:a1 - key[0] * n, b0 - key[1] * n:b1 - key[1] * n] = part

    # -- cells and points ------------------------------------------------------------------------

    def cell_of(self, p: Sequence[float]) -> tuple[int, int]:
        """The cell holding p, clamped to the grid."""
        i = int(math.floor((p[0] - self.origin[0]) / self.cell_size))
        j = int(math.floor((p[1] - self.origin[1]) / self.cell_size))
        return min(max(i, 0), self.shape[0] - 1), min(max(j, 0), self.shape[1] - 1)

    def center_of(self, cell: Sequence[int]) -> Vec:
        return (self.origin[0] + (cell[0] + 0.5) * self.cell_size,
                self.origin[1] + (cell[1] + 0.5) * self.cell_size)

    def centers(self, window: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """x and y of the cell centres (of a window i0, j0, i1, j1 exclusive), each shaped like the cells."""
        i0, j0, i1, j1 = window or (0, 0, *self.shape)
        xs = self.origin[0] + (np.arange(i0, i1) + 0.5) * self.cell_size
        ys = self.origin[1] + (np.arange(j0, j1) + 0.5) * self.cell_size
        return np.meshgrid(xs, ys, indexing="ij")

    def window_around(self, lo: Sequence[float], hi: Sequence[float]) -> tuple[int, int, int, int]:
        """Cell window (i0, j0, i1, j1 exclusive) covering the box lo..hi, clamped to the grid."""
        i0, j0 = self.cell_of(lo)
        i1, j1 = self.cell_of(hi)
        return i0, j0, i1 + 1, j1 + 1

    def mark_points(self, points: np.ndarray) -> np.ndarray:
        """Mark the cells holding these points (those inside the grid); a mask over the points of the
        ones that marked a cell: the first point in each cell that was free."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        nx, ny = self.shape
        (x0, y0), c = self.origin, self.cell_size
        inside = ((pts[:, 0] >= x0) & (pts[:, 0] < x0 + nx * c) & (pts[:, 1] >= y0) & (pts[:, 1] < y0 + ny * c))
        ci = np.minimum(np.maximum(np.floor((pts[:, 0] - x0) / c).astype(np.int64), 0), nx - 1)
        cj = np.minimum(np.maximum(np.floor((pts[:, 1] - y0) / c).astype(np.int64), 0), ny - 1)
        marks = np.zeros(len(pts), dtype=bool)
        tiles, n = self.tiles, self.tile
        ci_l, cj_l = ci.tolist(), cj.tolist()
        for k in np.flatnonzero(inside).tolist():  # a scan has at most 72 points: plain ints beat numpy here
            i, j = ci_l[k], cj_l[k]
            t = tiles.get((i // n, j // n))
            if t is None:
                t = tiles[i // n, j // n] = self._new_tile()
            if not t[i % n, j % n]:
                t[i % n, j % n] = True
                marks[k] = True
        return marks

    def rasterise(self, shapes: Iterable[Shape], inflation_m: float) -> None:
        """Mark every cell whose centre is within inflation_m of a shape (or inside it)."""
        for s in shapes:
            (bx0, by0), (bx1, by1) = s.bbox
            pad = inflation_m + self.cell_size
            w = self.window_around((bx0 - pad, by0 - pad), (bx1 + pad, by1 + pad))
            for _, part in self._tiles_over(w):  # a tile at a time: a long wall never needs its whole box at once
                xs, ys = self.centers(part)
                self._or_block(part, s.distances(xs, ys) <= inflation_m)

    def stamp_discs(self, points: np.ndarray, radius_m: float, within: Window | None = None) -> int:
        """Mark the cells whose centre lies within radius_m of any point; returns cells newly marked.

        `within`: only the cells of that window, every point's disc at once (one array of centres x points,
        the same test per cell and point): what a rebuild of one window asks, for the many points round it."""
        newly = 0
        (x0, y0), c = self.origin, self.cell_size
        if within is not None:
            w = self.clip(within)
            pts = np.asarray(points, dtype=float).reshape(-1, 2)
            if w[2] <= w[0] or w[3] <= w[1] or len(pts) == 0:
                return 0
            xs = x0 + (np.arange(w[0], w[2]) + 0.5) * c
            ys = y0 + (np.arange(w[1], w[3]) + 0.5) * c
            near = np.hypot(xs[:, None, None] - pts[None, None, :, 0], ys[None, :, None] - pts[None, None, :, 1])
            return self._or_block(w, (near <= radius_m).any(axis=2))
        for px, py in np.asarray(points, dtype=float).reshape(-1, 2).tolist():
            w = self.window_around((px - radius_m, py - radius_m), (px + radius_m, py + radius_m))
            xs = x0 + (np.arange(w[0], w[2]) + 0.5) * c  # the cell centres, as centers() has them
            ys = y0 + (np.arange(w[1], w[3]) + 0.5) * c
            newly += self._or_block(w, np.hypot(xs[:, None] - px, ys[None, :] - py) <= radius_m)
        return newly

    def is_free(self, p: Sequence[float]) -> bool:
        if not self.contains(p):
            return False
        return not self.get(self.cell_of(p))

    def contains(self, p: Sequence[float]) -> bool:
        return (self.origin[0] <= p[0] < self.origin[0] + self.shape[0] * self.cell_size
                and self.origin[1] <= p[1] < self.origin[1] + self.shape[1] * self.cell_size)

    def segment_free(self, a: Sequence[float], b: Sequence[float]) -> bool:
        """No occupied cell, and no cell outside the grid, is touched by the segment a-b."""
        if not (self.contains(a) and self.contains(b)):
            return False
        tiles, n = self.tiles, self.tile
        (ia, ja), (ib, jb) = self.cell_of(a), self.cell_of(b)
        if not any((ti, tj) in tiles for ti in range((min(ia, ib) - 1) // n, (max(ia, ib) + 1) // n + 1)
                   for tj in range((min(ja, jb) - 1) // n, (max(ja, jb) + 1) // n + 1)):
            return True  # nothing marked in the tiles under the segment's box of cells (and a cell round it)
        for i, j in self.cells_on_segment(a, b):
            t = tiles.get((i // n, j // n))
            if t is not None and t[i % n, j % n]:
                return False
        return True

    def cells_on_segment(self, a: Sequence[float], b: Sequence[float]) -> list[tuple[int, int]]:
        """Every cell the segment passes through (grid traversal, Amanatides & Woo); where it
        crosses a cell corner exactly, both side cells count too, so the test is conservative.

        The cells are kept inside the box of the two end cells: a segment that ends exactly on a cell corner
        can step past its end cell by a rounding error, and the cells past it are not the segment's (the
        compiled kernel reads only a window round that box, so it must not wander out of it either)."""
        c = self.cell_size
        x0, y0 = (a[0] - self.origin[0]) / c, (a[1] - self.origin[1]) / c
        x1, y1 = (b[0] - self.origin[0]) / c, (b[1] - self.origin[1]) / c
        i, j = self.cell_of(a)
        i_end, j_end = self.cell_of(b)
        dx, dy = x1 - x0, y1 - y0
        si, sj = (1 if dx > 0 else -1), (1 if dy > 0 else -1)
        t_dx = abs(1.0 / dx) if dx else math.inf
        t_dy = abs(1.0 / dy) if dy else math.inf
        t_x = ((i + (si > 0)) - x0) / dx if dx else math.inf  # t at the next vertical cell line
        t_y = ((j + (sj > 0)) - y0) / dy if dy else math.inf
        box = (min(i, i_end), max(i, i_end), min(j, j_end), max(j, j_end))
        cells = [(i, j)]
        for _ in range(abs(i_end - i) + abs(j_end - j)):
            if abs(t_x - t_y) < 1e-12:  # through a corner: touch both neighbours
                cells += [_in_box(i + si, j, box), _in_box(i, j + sj, box)]
                i, j, t_x, t_y = i + si, j + sj, t_x + t_dx, t_y + t_dy
            elif t_x < t_y:
                i, t_x = i + si, t_x + t_dx
            else:
                j, t_y = j + sj, t_y + t_dy
            cells.append(_in_box(i, j, box))
            if (i, j) == (i_end, j_end):
                break
        # a segment along a cell line, its ends a rounding error either side of it: points along it fall in
        # either row (or column), so both count
        (i0, j0) = self.cell_of(a)
        if abs(dy) < 1e-9 and j0 != j_end:
            cells += [(ci, jj) for ci, _ in list(cells) for jj in (j0, j_end)]
        if abs(dx) < 1e-9 and i0 != i_end:
            cells += [(ii, cj) for _, cj in list(cells) for ii in (i0, i_end)]
        return cells


def _in_box(i: int, j: int, box: tuple[int, int, int, int]) -> tuple[int, int]:
    """(i, j) moved into box = (i_lo, i_hi, j_lo, j_hi), inclusive."""
    return min(max(i, box[0]), box[1]), min(max(j, box[2]), box[3])


class _Cells:
    """numpy-style indexing over an OccupancyGrid's cells: `[i, j]`, `[i0:i1, j0:j1]` (a dense copy or a
    read-only view), `[ci, cj]` with arrays, assignment to a cell or a slice, `.any()`, `np.asarray()`."""

    ndim = 2
    dtype = np.dtype(bool)

    def __init__(self, grid: OccupancyGrid):
        self.grid = grid
        self.shape = grid.shape

    def _slices(self, key) -> Window | None:
        if not (isinstance(key, tuple) and len(key) == 2 and all(isinstance(k, slice) for k in key)):
            return None
        (a0, a1, sa), (b0, b1, sb) = (k.indices(n) for k, n in zip(key, self.shape, strict=True))
        if sa != 1 or sb != 1:
            raise IndexError("a grid slice has no step")
        return a0, b0, max(a1, a0), max(b1, b0)

    def __getitem__(self, key):
        w = self._slices(key)
        if w is not None:
            return self.grid.window(w)
        i, j = key
        if np.ndim(i) == 0 and np.ndim(j) == 0:
            return self.grid.get((i, j))
        return self.grid.lookup(i, j)

    def __setitem__(self, key, value) -> None:
        w = self._slices(key)
        if w is not None:
            self.grid._assign_block(w, value)
            return
        i, j = key
        if np.ndim(i) == 0 and np.ndim(j) == 0:
            self.grid.set((i, j), bool(value))
            return
        for ci, cj, v in zip(*np.broadcast_arrays(np.asarray(i), np.asarray(j), np.asarray(value, dtype=bool)),
                             strict=True):
            self.grid.set((int(ci), int(cj)), bool(v))

    def any(self) -> bool:
        return self.grid.any()

    def copy(self) -> np.ndarray:
        return np.array(self.grid.window())

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = np.array(self.grid.window())
        return out if dtype is None else out.astype(dtype)
