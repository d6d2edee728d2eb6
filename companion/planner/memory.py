"""ObstacleMemory: what the vehicle knows of the world, built from range readings and known obstacles.

Two grids over the mission bounds, both tiled (`OccupancyGrid`): only the tiles round what was sensed or
known take memory, so a kilometre world costs what the vehicle saw, not its area:
- `hits`: cells where an obstacle was sensed (or a known obstacle lies); the APF repels from
  their centres.
- `inflated`: the cells the vehicle's centre must not enter: every hit grown by the vehicle
  radius + safety margin + half a cell diagonal. The half diagonal makes the grid conservative:
  every point of a free cell is at least radius + margin from what was sensed, not just its centre.

A* plans on `inflated`, so it plans on what has been sensed, never on the truth.

Forgetting (`forget=True`, the default): a sensed cell holds evidence, a hit/miss count clamped as
costmap_2d and OctoMap clamp their log-odds, kept in two more grids of the same tiling (int8 `evidence`,
and where in its cell the point that marked it lay, so its disc can be stamped again exactly):
- a return in a cell adds HIT = 2, up to MAX_EVIDENCE = 6; a new cell starts at 2;
- a scan that sees through the point that marked a cell takes MISS = 1 off, at most once a scan. Seen
  through: the sector whose centre bearing is nearest the point's has a reading (a range, or nothing up
  to max range; a NaN sector tells nothing); the point lies within the span of that sector's rays (the
  sim casts three, the outer ones a third of the increment off the centre; a real sensor's cone is
  wider), or within half a cell of its centre ray near the vehicle where that span is narrower than a
  cell; and it lies at least a cell short of the sector's return (the return is the nearest of the
  sector's rays, placed on its centre bearing: every ray is free up to it, and the cell holding the
  return must not be emptied by its own sector) and no nearer than the sensor's min range;
- at 0 the cell is cleared: out of `hits`, and `inflated` rebuilt round it (known inflation | the discs
  of the remaining sensed hits), `version` bumped and the cells that became free recorded.
So a return seen once (a false one) is gone after 2 scans that see through it; a cell seen for a long
time is at most 6, so an obstacle that has moved away is forgotten after 6 scans that see through it
(0.6 s at the sensor's 10 Hz); and a cell seen every scan only ever gains: it stays while it is hit at
least once for every two scans that see through it. What grazing rays along a wall do clear are the
points a return short of the wall placed in front of it (the nearest of a sector's rays, put on its
centre bearing): over the 10 shipped missions with obstacles, offline, 846 of the 851 points cleared lay
5-42 cm clear of the true surface (5 lay on it), and each wall stays held by the returns of every
scan. Known cells (`known` shapes, the area outside a fence) hold no evidence and are never cleared.
With forget=False nothing is ever cleared (static worlds), as before.

An isolated return (none in the sectors either side of it) is not trusted alone: it is marked only when the scan
before had an isolated return within CONFIRM_CELLS cells of it (`_confirmed`). A false return lies alone in free
space and the next one lands elsewhere; an obstacle's edge is seen by its neighbouring sectors, and one seen by a
single sector is seen again a scan later (0.1 s at 10 Hz): the recorded flights of tests/data replay unchanged
(`replay --check`, tests/test_replay.py).

Per leg (`set_known`): the known shapes are those reaching the leg's altitude band (Mission.shapes), so a leg
at another altitude swaps the known layer and keeps every sensed cell: a horizontal range sensor says that an
obstacle reaches the altitude it was seen at, not how tall it is, so its height is never taken as known.

A return the known map already explains adds nothing. A sector reports the nearest of its rays and the
memory places it at the sector's centre bearing, up to r * tan(increment / 2) beside the real point
(0.44 m at 10 m with 72 sectors): marked, such a return grows a known obstacle by that much, and a path
planned round the known obstacle's inflation is "blocked by a new reading" that is only the known
obstacle seen again (full-map A* with every obstacle known replanned 2-6 times a random mission). So each
sector's range is compared with what the same sensor model would read off the known shapes alone: within
half a cell of it, the return is the known obstacle's and is not marked. Anything nearer than the known map
predicts (an unknown obstacle in front) or farther (a known shape that is not there) is marked as before.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import ModuleType

import numpy as np

from companion.planner import apf
from companion.planner.hybrid_kernels import hybrid_kernel
from companion.world.geometry import OccupancyGrid, RangeScan, Shape, ShapeIndex, Vec, cast_scan

HIT = 2  # evidence a return adds to its cell
MISS = 1  # evidence a scan that sees through a cell takes away
MAX_EVIDENCE = 6  # the clamp: how many scans that see through a long-seen cell clear it
CLEAR_SCANS = -(-MAX_EVIDENCE // MISS)  # scans that see through any sensed cell clear it
CONFIRM_CELLS = 2.0  # an isolated return is marked once the scan before had one within this many cells of it


class ObstacleMemory:
    def __init__(self, bounds: tuple[Sequence[float], Sequence[float]], cell_size: float, inflation_m: float,
                 known: Sequence[Shape] = (), forget: bool = True):
        self.hits = OccupancyGrid.empty(bounds, cell_size)
        self.inflated = self.hits.like(bool)
        self.grow_m = inflation_m + cell_size * math.sqrt(2.0) / 2.0
        self.forget = forget
        self.version = 0  # bumped whenever a cell becomes occupied or free: a cue to re-check a plan
        self.scans = 0  # scans added: a count of readings, for waiting on them to clear a cell
        # (version, inflated cells it changed), kept only once a reader asked (watch_changes) and only until it
        # has read them (changed_cells): a flight of hours without D* Lite keeps none
        self._changes: list[tuple[int, np.ndarray]] | None = None
        self._known = ShapeIndex(known) if known else None
        self._known_shapes = list(known)  # what `set_known` compares a leg's known map with
        self.explained = 0  # returns not marked: the known map explains them (see the module docstring)
        self.unconfirmed = 0  # isolated returns not marked: no return of the scan before lay near them
        self._isolated_before = np.zeros((0, 2))  # the isolated returns of the scan before, world points
        # sensed cells only (known ones hold none: they are never cleared); tiles only where something was sensed
        self.evidence = self.hits.like(np.int8)
        self._marked_at = self.hits.like((np.float32, (2,)))  # the marking point, from its cell's low corner
        # per evidence tile, its sensed cells (i, j in the tile) and their marking points (x, y): what every
        # scan near it reads; rebuilt when a cell is added to or cleared from the tile
        self._sensed: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self.hits.rasterise(known, cell_size / 2.0)
        self.inflated.rasterise(known, self.grow_m)
        # what the known shapes alone inflate: a cleared cell's window is rebuilt from it
        self._known_inflated = self.inflated.like(bool)
        self._known_inflated.tiles = {k: t.copy() for k, t in self.inflated.tiles.items()}
        if known:
            self.version += 1

    @property
    def cell_size(self) -> float:
        return self.hits.cell_size

    def set_known(self, known: Sequence[Shape]) -> bool:
        """Another leg's known map (the known obstacles reaching its altitude band, Mission.shapes): the known
        cells are rasterised again, the sensed ones kept; returns whether `inflated` changed (then `version` is
        bumped and the changed cells recorded, as for a reading).

        A sensed cell keeps its place on every leg: a horizontal range sensor's return at altitude h says only
        that the obstacle reaches h, a lower bound of its top, so no leg higher up may fly through it on that
        evidence; a scan at the new altitude that sees through it forgets it as any scan does (forget=True). A
        sensed cell under a known one of the old map is taken for the known obstacle (its returns were
        explained by it) and goes with it."""
        known = list(known)
        if known == self._known_shapes:
            return False
        old_known = self.hits.like(bool)
        old_known.rasterise(self._known_shapes, self.cell_size / 2.0)
        n, c, (x0, y0) = self.hits.tile, self.cell_size, self.hits.origin
        sensed = [np.argwhere(t & ~old_known.tiles[k]) + (k[0] * n, k[1] * n) if k in old_known.tiles
                  else np.argwhere(t) + (k[0] * n, k[1] * n) for k, t in self.hits.tiles.items()]
        cells = np.concatenate(sensed) if sensed else np.zeros((0, 2), dtype=np.int64)
        before = dict(self.inflated.tiles)
        self.hits.tiles, self.inflated.tiles = {}, {}  # the grids themselves stay: the strategies hold them
        self.hits.rasterise(known, c / 2.0)
        self.inflated.rasterise(known, self.grow_m)
        self._known_inflated = self.inflated.like(bool)
        self._known_inflated.tiles = {k: t.copy() for k, t in self.inflated.tiles.items()}
        if len(cells):
            ci, cj = cells[:, 0], cells[:, 1]
            self.hits.put(ci, cj, True)
            points = np.column_stack([x0 + (ci + 0.5) * c, y0 + (cj + 0.5) * c])  # the cell's centre, or ...
            marked = self.evidence.lookup(ci, cj) > 0
            if marked.any():  # ... the point that marked it, where the memory keeps one (forgetting)
                off = self._marked_at.lookup(ci[marked], cj[marked]).astype(float)
                points[marked] = np.column_stack([x0 + ci[marked] * c + off[:, 0], y0 + cj[marked] * c + off[:, 1]])
            self.inflated.stamp_discs(points, self.grow_m)
        self._known, self._known_shapes = (ShapeIndex(known) if known else None), known
        diff = []
        for k in set(before) | set(self.inflated.tiles):
            old, new = before.get(k), self.inflated.tiles.get(k)
            if old is None and new is None:
                continue
            changed = (old if new is None else new) if old is None or new is None else old != new
            diff.append(np.argwhere(changed) + (k[0] * n, k[1] * n))
        diff = np.concatenate(diff) if diff else np.zeros((0, 2), dtype=np.int64)
        if not len(diff):
            return False
        self.version += 1
        self._note_change(diff)
        return True

    def add_scan(self, position: Sequence[float], yaw_rad: float, scan: RangeScan) -> int:
        """Mark what a scan taken at `position` saw (and, forgetting, clear what it saw through); returns
        how many hit cells are new."""
        self.scans += 1
        points = scan.hit_points(position, yaw_rad, self._confirmed(position, yaw_rad, scan,
                                                                    self._unexplained(position, yaw_rad, scan)))
        if self.forget and self.evidence.tiles:
            self._see_through(position, yaw_rad, scan, points)
        if len(points) == 0:
            return 0
        kernel = hybrid_kernel()
        if kernel is not None:
            marks = self._mark_returns(kernel, points)
        else:
            marks = self.hits.mark_points(points)
            if self.forget:
                self._add_evidence(points, marks)
        new_points = points[marks]
        if len(new_points):
            w = self.inflated.window_around(new_points.min(axis=0) - self.grow_m,
                                            new_points.max(axis=0) + self.grow_m)
            before = self.inflated.window(w).copy()
            after = self._stamp_discs(w, before, new_points)
            self.version += 1
            diff = np.argwhere(before != after) + (w[0], w[1])
            self._note_change(diff)
        return len(new_points)

    def _stamp_discs(self, w: tuple[int, int, int, int], before: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Stamp the inflation discs of new hit points into `inflated` (window w holds them all, `before` its
        cells until now); returns the window's cells after."""
        kernel = hybrid_kernel()
        if kernel is None:
            self.inflated.stamp_discs(points, self.grow_m)
            return self.inflated.window(w)
        grid = self.inflated
        after = kernel.stamp_discs(before.copy(), w[0], w[1], *grid.shape, *grid.origin, grid.cell_size,
                                   np.ascontiguousarray(points, dtype=float), self.grow_m)
        grid._or_block(w, after)
        return after

    def _mark_returns(self, kernel: ModuleType, points: np.ndarray) -> np.ndarray:
        """`hits.mark_points` and `_add_evidence` in one compiled call (`_hybrid_numba.mark_returns`) on the
        tiles under the points' box, stacked; returns the marks."""
        hits, ev, at, n = self.hits, self.evidence, self._marked_at, self.hits.tile
        pts = np.ascontiguousarray(points, dtype=float)
        (i0, j0), (i1, j1) = hits.cell_of(pts.min(axis=0)), hits.cell_of(pts.max(axis=0))
        ti0, tj0 = i0 // n, j0 // n
        shape = (i1 // n - ti0 + 1, j1 // n - tj0 + 1, n, n)
        hs, es = np.zeros(shape, dtype=bool), np.zeros(shape, dtype=np.int8)
        for a in range(shape[0]):
            for b in range(shape[1]):
                if (t := hits.tiles.get((ti0 + a, tj0 + b))) is not None:
                    hs[a, b] = t
                if (t := ev.tiles.get((ti0 + a, tj0 + b))) is not None:
                    es[a, b] = t
        marks, hit_changed, ev_changed, new_in, new_i, new_j, off = kernel.mark_returns(
            hs, es, pts, *hits.origin, self.cell_size, *hits.shape, ti0, tj0, n, HIT, MAX_EVIDENCE, self.forget)
        for a, b in np.argwhere(hit_changed).tolist():
            t = hits.tiles.get((ti0 + a, tj0 + b))
            if t is None:
                t = hits.tiles[ti0 + a, tj0 + b] = hits._new_tile()
            t[:] = hs[a, b]
        for a, b in np.argwhere(new_in).tolist():  # a new cell: the tile's sensed cells changed
            key = (ti0 + a, tj0 + b)
            self._sensed.pop(key, None)
            if key not in ev.tiles:
                ev.tiles[key], at.tiles[key] = ev._new_tile(), at._new_tile()
        for a, b in np.argwhere(ev_changed).tolist():
            ev.tiles[ti0 + a, tj0 + b][:] = es[a, b]
        for i, j, (dx, dy) in zip(new_i.tolist(), new_j.tolist(), off.tolist(), strict=True):
            at.tiles[i // n, j // n][i % n, j % n] = (dx, dy)
        return marks

    def _cell_ids(self, points: np.ndarray) -> list[tuple[int, int] | None]:
        """The cell (i, j) of each point, None outside the grid."""
        (x0, y0), c = self.hits.origin, self.cell_size
        nx, ny = self.hits.shape
        ci = np.floor((points[:, 0] - x0) / c).astype(np.int64).tolist()
        cj = np.floor((points[:, 1] - y0) / c).astype(np.int64).tolist()
        return [(i, j) if 0 <= i < nx and 0 <= j < ny else None for i, j in zip(ci, cj, strict=True)]

    def _add_evidence(self, points: np.ndarray, marks: np.ndarray) -> None:
        """HIT for every sensed cell a return of this scan lies in (once a scan); a new cell keeps where its
        marking point lay. A return in a known cell (in `hits`, no evidence, not new) adds nothing.
        A loop over plain ints: a scan has at most 72 returns, fewer than pay for numpy's calls."""
        ev, at, n, c = self.evidence.tiles, self._marked_at.tiles, self.hits.tile, self.cell_size
        (x0, y0) = self.hits.origin
        seen: set[tuple[int, int]] = set()
        pts = points.tolist()
        for k, (cell, new) in enumerate(zip(self._cell_ids(points), marks.tolist(), strict=True)):
            if cell is None or cell in seen:
                continue
            seen.add(cell)
            i, j = cell
            key, a, b = (i // n, j // n), i % n, j % n
            t = ev.get(key)
            if new:  # mark_points marked the first point of a free cell: this one
                self._sensed.pop(key, None)
                if t is None:
                    t = ev[key] = self.evidence._new_tile()
                    at[key] = self._marked_at._new_tile()
                t[a, b] = HIT
                at[key][a, b] = (pts[k][0] - x0 - i * c, pts[k][1] - y0 - j * c)
            elif t is not None and t[a, b] > 0:
                t[a, b] = min(int(t[a, b]) + HIT, MAX_EVIDENCE)

    def _see_through(self, position: Sequence[float], yaw_rad: float, scan: RangeScan,
                     points: np.ndarray) -> None:
        """MISS for every sensed cell this scan sees through (see the module docstring); clear those at 0.

        Asks only the sensed cells in the tiles within range, a tile at a time (their evidence and marking
        points are read and written where they lie): no such tile round the vehicle (open space, most steps
        of a kilometre world) costs a few dict lookups."""
        px, py = float(position[0]), float(position[1])
        reach = scan.max_m
        n, ev, at = self.evidence.tile, self.evidence.tiles, self._marked_at.tiles
        i0, j0, i1, j1 = self.evidence.window_around((px - reach, py - reach), (px + reach, py + reach))
        c, (x0, y0) = self.cell_size, self.hits.origin
        parts, dxs, dys = [], [], []
        for ti in range(i0 // n, (i1 - 1) // n + 1):
            for tj in range(j0 // n, (j1 - 1) // n + 1):
                t = ev.get((ti, tj))
                if t is None:
                    continue
                sensed = self._sensed.get((ti, tj))
                if sensed is None:  # the tile's sensed cells changed since last asked: gather them again
                    li, lj = np.nonzero(t)
                    off = at[ti, tj][li, lj].astype(float)
                    sensed = self._sensed[ti, tj] = (li, lj, x0 + (li + ti * n) * c + off[:, 0],
                                                     y0 + (lj + tj * n) * c + off[:, 1])
                li, lj, xs, ys = sensed
                if len(li):
                    parts.append((t, li, lj, ti * n, tj * n))
                    dxs.append(xs - px)
                    dys.append(ys - py)
        if not parts:
            return
        dx, dy = (np.concatenate(dxs), np.concatenate(dys)) if len(parts) > 1 else (dxs[0], dys[0])
        kernel = hybrid_kernel()
        if kernel is not None:
            self._see_through_compiled(kernel, parts, dx, dy, yaw_rad, scan, points)
            return
        missed = self._see_through_reference(dx, dy, yaw_rad, scan)
        if not missed.any():
            return
        seen = {cell for cell in self._cell_ids(points) if cell is not None}  # seen this scan, not seen through
        gone_i, gone_j = [], []
        start = 0
        for t, li, lj, oi, oj in parts:
            m = missed[start:start + len(li)]
            start += len(li)
            if not m.any():
                continue
            a, b = li[m], lj[m]
            if seen:
                keep = [(x + oi, y + oj) not in seen for x, y in zip(a.tolist(), b.tolist(), strict=True)]
                a, b = a[keep], b[keep]
            t[a, b] -= MISS
            z = t[a, b] <= 0
            if z.any():
                t[a[z], b[z]] = 0
                gone_i.append(a[z] + oi)
                gone_j.append(b[z] + oj)
        if gone_i:
            self._clear(np.concatenate(gone_i), np.concatenate(gone_j))

    def _see_through_compiled(self, kernel: ModuleType, parts: list, dx: np.ndarray, dy: np.ndarray, yaw_rad: float,
                              scan: RangeScan, points: np.ndarray) -> None:
        """`_see_through`'s test and evidence update in one compiled call (`_hybrid_numba.see_through_apply`)
        over the gathered tiles, stacked (one tile: written in place)."""
        tiles = [t for t, *_ in parts]
        stack = tiles[0][None] if len(tiles) == 1 else np.stack(tiles)
        if len(parts) == 1:
            part = np.zeros(len(dx), dtype=np.int64)
            li, lj = np.ascontiguousarray(parts[0][1]), np.ascontiguousarray(parts[0][2])
        else:
            part = np.repeat(np.arange(len(parts)), [len(p[1]) for p in parts])
            li, lj = np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts])
        offsets = np.array([(p[3], p[4]) for p in parts], dtype=np.int64)
        inc, (nx, ny) = scan.increment_rad, self.hits.shape
        gone_i, gone_j, touched = kernel.see_through_apply(
            stack, part, li, lj, offsets, dx, dy, np.arctan2(dy, dx), np.asarray(scan.ranges_m, dtype=float),
            yaw_rad + scan.angle_offset_rad, inc, max(round(2.0 * math.pi / inc), 1), scan.max_m, scan.min_m,
            self.cell_size, math.tan(inc / 3.0), np.asarray(points, dtype=float).reshape(-1, 2), *self.hits.origin,
            nx, ny, MISS)
        if len(tiles) > 1:
            for k in np.flatnonzero(touched).tolist():
                tiles[k][:] = stack[k]
        if len(gone_i):
            self._clear(gone_i, gone_j)

    def _see_through_reference(self, dx: np.ndarray, dy: np.ndarray, yaw_rad: float, scan: RangeScan) -> np.ndarray:
        """The sensed cells at offsets dx, dy from the vehicle that the scan sees through (a bool each): the
        numpy reference of the compiled `_hybrid_numba.see_through`."""
        c, inc, nr = self.cell_size, scan.increment_rad, len(scan.ranges_m)
        k = np.rint((np.arctan2(dy, dx) - (yaw_rad + scan.angle_offset_rad)) / inc).astype(np.int64)
        k %= max(round(2.0 * math.pi / inc), 1)
        k[k >= nr] = nr  # the NaN appended below
        ranges = np.append(np.asarray(scan.ranges_m, dtype=float), math.nan)
        # how far each sector's centre ray is free, less a cell: inf is nothing up to max range; NaN (no reading)
        # stays NaN, and every comparison with it is False
        free_to = np.where(np.isinf(ranges), scan.max_m, np.minimum(ranges, scan.max_m)) - c
        theta = yaw_rad + scan.angle_offset_rad + inc * np.arange(nr + 1)
        cos, sin = np.cos(theta)[k], np.sin(theta)[k]
        # seen through: short of the return by a cell, beyond the min range, and inside the span of the
        # sector's rays (the sim casts 3, the outer ones a third of the increment off the centre; a real
        # sensor's cone is wider) or, near the vehicle where that span is narrow, within half a cell of its
        # centre ray
        along = dx * cos + dy * sin
        across = np.abs(dy * cos - dx * sin)
        missed = ((along <= free_to[k]) & (dx * dx + dy * dy >= scan.min_m * scan.min_m)
                  & ((across <= c / 2.0) | (across <= along * math.tan(inc / 3.0))))
        return missed

    def _clear(self, ci: np.ndarray, cj: np.ndarray) -> None:
        """Take sensed cells out of `hits` and rebuild `inflated` where their discs reached: the known
        inflation there OR the discs of the sensed hits that remain (stamped round their own marking points,
        as add_scan stamped them). Nothing outside the window changes: no disc of a cleared cell reaches it."""
        c, g = self.cell_size, self.grow_m
        n, hits = self.evidence.tile, self.hits.tiles
        # `hits.put(ci, cj, False)` for the few cells of one scan, a cell at a time (their evidence is 0 already):
        # put's grouping by tile costs more numpy calls than there are cells
        for i, j in zip(ci.tolist(), cj.tolist(), strict=True):
            if (t := hits.get((i // n, j // n))) is not None:
                t[i % n, j % n] = False
            self._sensed.pop((i // n, j // n), None)
        lo = (self.hits.origin[0] + ci.min() * c - g, self.hits.origin[1] + cj.min() * c - g)
        hi = (self.hits.origin[0] + (ci.max() + 1) * c + g, self.hits.origin[1] + (cj.max() + 1) * c + g)
        w = self.inflated.window_around(lo, hi)
        before = self.inflated.window(w).copy()
        self.inflated._assign_block(w, self._known_inflated.window(w))
        around = self.evidence.window_around((lo[0] - g - c, lo[1] - g - c), (hi[0] + g + c, hi[1] + g + c))
        ii, jj = np.nonzero(self.evidence.window(around))
        if len(ii):
            # every sensed cell's tile has its marking points' tile: read them off the same window
            off = self._marked_at.window(around)[ii, jj].astype(float)
            ii, jj = ii + around[0], jj + around[1]
            pts = np.column_stack([self.hits.origin[0] + ii * c + off[:, 0], self.hits.origin[1] + jj * c + off[:, 1]])
            kernel = hybrid_kernel()
            if kernel is None:
                self.inflated.stamp_discs(pts, g, within=w)
            else:
                cw = self.inflated.clip(w)
                if cw[2] > cw[0] and cw[3] > cw[1]:
                    self.inflated._or_block(cw, kernel.discs_within(*cw, *self.hits.origin, c, pts, g))
        for grid in (self.evidence, self.hits, self.inflated):
            _drop_empty(grid, w)
        for key, _ in self._marked_at._tiles_over(self._marked_at.clip(w)):  # an offset of (0, 0) is a place
            if key not in self.evidence.tiles:
                self._marked_at.tiles.pop(key, None)
        self.version += 1
        diff = np.argwhere(before != self.inflated.window(w)) + (w[0], w[1])
        self._note_change(diff)

    def _unexplained(self, position: Sequence[float], yaw_rad: float, scan: RangeScan) -> np.ndarray | None:
        """A bool per sector: its return is not what the known shapes alone would give (None: all are not)."""
        if self._known is None or not self._known.near(position, scan.max_m):
            return None
        r = np.asarray(scan.ranges_m, dtype=float)
        expected = np.asarray(cast_scan(self._known, position, yaw_rad, len(r), scan.max_m, scan.min_m,
                                        angle_offset_rad=scan.angle_offset_rad).ranges_m)
        both = np.isfinite(r) & np.isfinite(expected)  # nothing in range either way: no return to mark
        explained = both & (np.abs(np.where(both, r, 0.0) - np.where(both, expected, 0.0)) <= self.cell_size / 2.0)
        self.explained += int(explained.sum())
        return ~explained

    def _confirmed(self, position: Sequence[float], yaw_rad: float, scan: RangeScan,
                   only: np.ndarray | None) -> np.ndarray | None:
        """`only` (a bool per sector, None: all) less the isolated returns no return of the scan before confirms.

        Isolated: a return whose neighbour sectors (either side) have none. A false return (a sensor's spurious
        echo at a random range) lies alone in free space; an obstacle's edge is seen in the sectors beside it, and
        one seen in a single sector is seen again in the next scan, its point within CONFIRM_CELLS cells of this
        one (the sector's centre-bearing placement moves with the vehicle). Marked at once, each false return cut
        the committed path back and replanned (2 % false returns on 72 sectors: ~14 a second, the flight never
        ended); held for a scan, one is marked only when the next lands near it by chance."""
        r = np.asarray(scan.ranges_m, dtype=float)
        ret = np.isfinite(r) & (r >= scan.min_m) & (r <= scan.max_m)
        if ret.sum() == 0:
            self._isolated_before = np.zeros((0, 2))
            return only
        left, right = np.roll(ret, 1), np.roll(ret, -1)
        if abs(len(r) * scan.increment_rad - 2.0 * math.pi) > 1e-6:  # not a full circle: no neighbour past the ends
            left[0] = right[-1] = False
        isolated = ret & ~left & ~right
        if only is not None:
            isolated &= only
        if not isolated.any():
            self._isolated_before = np.zeros((0, 2))
            return only
        pts = scan.hit_points(position, yaw_rad, isolated)
        before, self._isolated_before = self._isolated_before, pts
        near = np.zeros(len(pts), dtype=bool)
        if len(before):
            d2 = ((pts[:, None, :] - before[None, :, :]) ** 2).sum(axis=2)
            near = (d2 <= (CONFIRM_CELLS * self.cell_size) ** 2).any(axis=1)
        keep = np.ones(len(r), dtype=bool) if only is None else only.copy()
        unconfirmed = np.flatnonzero(isolated)[~near]
        keep[unconfirmed] = False
        self.unconfirmed += len(unconfirmed)
        return keep

    def watch_changes(self) -> int:
        """Keep the cells each change touches from now on, for `changed_cells`; returns the version now."""
        if self._changes is None:
            self._changes = []
        return self.version

    def changed_cells(self, since_version: int) -> np.ndarray:
        """The cells of `inflated` that changed after `since_version` (shape (n, 2), i and j), since
        `watch_changes`: what an incremental planner (D* Lite) must be told about. Read each one's new state from
        the grid. The changes up to `since_version` are dropped: their one reader has had them."""
        if self._changes is None:
            raise RuntimeError("changed_cells before watch_changes: no change was kept")
        self._changes = [(v, cells) for v, cells in self._changes if v > since_version]
        parts = [cells for _, cells in self._changes]
        return np.concatenate(parts) if parts else np.zeros((0, 2), dtype=int)

    def _note_change(self, cells: np.ndarray) -> None:
        if self._changes is not None:
            self._changes.append((self.version, cells))

    def obstacle_points(self, p: Sequence[float], radius_m: float) -> np.ndarray:
        """Centres of the hit cells within radius_m of p, shape (n, 2): the APF's obstacle points."""
        w = self.hits.window_around((p[0] - radius_m, p[1] - radius_m), (p[0] + radius_m, p[1] + radius_m))
        if not self.hits.any_in(w):
            return np.zeros((0, 2))
        block = self.hits.window(w)
        if not block.any():
            return np.zeros((0, 2))
        xs, ys = self.hits.centers(w)
        pts = np.column_stack([xs[block], ys[block]])
        return pts[np.hypot(pts[:, 0] - p[0], pts[:, 1] - p[1]) < radius_m]

    def is_free(self, p: Sequence[float]) -> bool:
        return self.inflated.is_free(p)

    def segment_free(self, a: Sequence[float], b: Sequence[float]) -> bool:
        return self.inflated.segment_free(a, b)

    def polyline_free(self, points: Sequence[Vec]) -> bool:
        """Is every segment of the polyline free (`segment_free` of each)? One compiled call over the dense
        window of the points' box when the kernel is there (as `path.shortcut` reads it)."""
        kernel = hybrid_kernel()
        if kernel is None or len(points) < 3:
            return all(self.segment_free(a, b) for a, b in zip(points, points[1:], strict=False))
        grid = self.inflated
        pts = np.asarray(points, dtype=np.float64)
        lo, hi = grid.cell_of(pts.min(axis=0)), grid.cell_of(pts.max(axis=0))
        w = grid.clip((lo[0] - 1, lo[1] - 1, hi[0] + 2, hi[1] + 2))
        occ = np.require(grid.window(w), requirements=["C", "W"])  # one array type: one compiled specialisation
        return kernel.polyline_free(occ, w[0], w[1], *grid.shape, *grid.origin, grid.cell_size,
                                    np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]))

    def same_obstacle(self, seed: Sequence[float], lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
        """The inflated cells connected (8-way) to the one at `seed`, within the box lo..hi: a mask over
        that window of `inflated` (see `window_around`). Grown one ring a pass, as a flood fill would; each
        pass works on the component's bounding box and one ring round it, not the whole window, so a
        small obstacle in a long window costs what the obstacle covers."""
        w = self.inflated.window_around(lo, hi)
        occ = self.inflated.window(w)
        comp = np.zeros(occ.shape, dtype=bool)
        i, j = self.inflated.cell_of(seed)
        if not (w[0] <= i < w[2] and w[1] <= j < w[3]) or not occ[i - w[0], j - w[1]]:
            return comp
        i, j = i - w[0], j - w[1]
        comp[i, j] = True
        a0, b0, a1, b1 = i, j, i + 1, j + 1  # the component's bounding box so far (ends exclusive)
        nx, ny = occ.shape
        while True:
            a0, b0, a1, b1 = max(a0 - 1, 0), max(b0 - 1, 0), min(a1 + 1, nx), min(b1 + 1, ny)
            sub = comp[a0:a1, b0:b1]
            grown = sub.copy()
            grown[1:, :] |= sub[:-1, :]
            grown[:-1, :] |= sub[1:, :]
            grown[:, 1:] |= grown[:, :-1].copy()
            grown[:, :-1] |= grown[:, 1:].copy()
            grown &= occ[a0:a1, b0:b1]
            if np.array_equal(grown, sub):
                return comp
            comp[a0:a1, b0:b1] = grown
            rows, cols = np.flatnonzero(grown.any(axis=1)), np.flatnonzero(grown.any(axis=0))
            a0, a1, b0, b1 = a0 + rows[0], a0 + rows[-1] + 1, b0 + cols[0], b0 + cols[-1] + 1  # tight again


def repulsion(memory: ObstacleMemory, p: Sequence[float], gain: float, danger_distance: float) -> np.ndarray:
    """The APF's repulsion at p of the memory's hit cells within danger_distance: `apf.repulsion` over
    `obstacle_points`, or one compiled pass over their window when the kernel is there (the same floats)."""
    kernel = hybrid_kernel()
    if kernel is None:
        return apf.repulsion(p, memory.obstacle_points(p, danger_distance), gain, danger_distance)
    r, hits = danger_distance, memory.hits
    w = hits.window_around((p[0] - r, p[1] - r), (p[0] + r, p[1] + r))
    if not hits.any_in(w):
        return np.zeros(2)
    block = np.require(hits.window(w), requirements=["C", "W"])  # one array type: one compiled specialisation
    return np.array(kernel.repulsion(block, w[0], w[1], *hits.origin, hits.cell_size, float(p[0]),
                                     float(p[1]), r, gain, danger_distance))


def _drop_empty(grid: OccupancyGrid, w: Sequence[int]) -> None:
    """Free the tiles under a window that hold nothing any more: a missing tile is what `has_tiles_in` and
    `segment_free` skip quickly."""
    for key, _ in grid._tiles_over(grid.clip(w)):
        t = grid.tiles.get(key)
        if t is not None and not t.any():
            del grid.tiles[key]
