"""Geometry shared by the planner and the sim: shapes, distances, rays, occupancy grids, range scans.

Frame: local, metres, x north, y east (NED without z). A bearing is measured from north toward
east (clockwise seen from above), so a direction is (cos bearing, sin bearing): the same
convention as MAVLink's MAV_FRAME_BODY_FRD angles once the vehicle's yaw is added.

Pure: no I/O, no clocks. Scalar queries for the sim's physics, vectorised ones (numpy) for grids.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

Vec = tuple[float, float]


def polygon_area(points: Sequence[Sequence[float]]) -> float:
    """Signed area (shoelace); positive when the points run counter-clockwise in (x, y)."""
    a = 0.0
    for (x0, y0), (x1, y1) in zip(points, list(points[1:]) + [points[0]], strict=True):
        a += x0 * y1 - x1 * y0
    return a / 2.0


@dataclass(frozen=True)
class Circle:
    center: Vec
    radius: float
    name: str = "circle"
    top_m: float | None = None  # altitude of its top; None: infinitely tall

    def distance(self, p: Sequence[float]) -> float:
        """Signed distance from p to the boundary: negative inside."""
        return math.hypot(p[0] - self.center[0], p[1] - self.center[1]) - self.radius

    def distances(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        return np.hypot(xs - self.center[0], ys - self.center[1]) - self.radius

    def ray(self, origin: Sequence[float], direction: Vec) -> float:
        """Distance along a unit direction to the first boundary crossing; inf if none ahead."""
        ox, oy = origin[0] - self.center[0], origin[1] - self.center[1]
        b = ox * direction[0] + oy * direction[1]
        c = ox * ox + oy * oy - self.radius * self.radius
        if c <= 0.0:
            return 0.0  # origin inside: the sensor is blind, report contact
        disc = b * b - c
        if disc < 0.0:
            return math.inf
        t = -b - math.sqrt(disc)
        return t if t >= 0.0 else math.inf

    def rays(self, origin: Sequence[float], bearings: np.ndarray) -> np.ndarray:
        """ray() for many bearings at once (numpy): the range sensor casts hundreds a scan."""
        ox, oy = origin[0] - self.center[0], origin[1] - self.center[1]
        c = ox * ox + oy * oy - self.radius * self.radius
        if c <= 0.0:
            return np.zeros(np.shape(bearings))
        b = ox * np.cos(bearings) + oy * np.sin(bearings)
        disc = b * b - c
        with np.errstate(invalid="ignore"):
            t = -b - np.sqrt(disc)
        return np.where((disc >= 0.0) & (t >= 0.0), t, np.inf)

    @property
    def bbox(self) -> tuple[Vec, Vec]:
        (x, y), r = self.center, self.radius
        return (x - r, y - r), (x + r, y + r)


@dataclass(frozen=True)
class Polygon:
    points: tuple[Vec, ...]
    name: str = "polygon"
    top_m: float | None = None
    _edges: np.ndarray = field(init=False, repr=False, compare=False)

    _edge_list: tuple[tuple[float, float, float, float], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        object.__setattr__(self, "_edges", np.stack([pts, np.roll(pts, -1, axis=0)], axis=1))
        # plain floats for the scalar queries: the sim asks one point 400 times a second, numpy's
        # per-call overhead would cost more than the arithmetic
        object.__setattr__(self, "_edge_list", tuple((float(a[0]), float(a[1]), float(b[0]), float(b[1]))
                                                     for a, b in self._edges))

    def contains(self, p: Sequence[float]) -> bool:
        """Even-odd rule (crossing number) for one point."""
        x, y = float(p[0]), float(p[1])
        inside = False
        for x0, y0, x1, y1 in self._edge_list:
            if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
                inside = not inside
        return inside

    def _inside(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Even-odd rule (crossing number), vectorised over points."""
        inside = np.zeros(np.shape(xs), dtype=bool)
        for (x0, y0), (x1, y1) in self._edges:
            crosses = (y0 > ys) != (y1 > ys)
            with np.errstate(divide="ignore", invalid="ignore"):
                x_at = x0 + (ys - y0) * (x1 - x0) / (y1 - y0)
            inside ^= crosses & (xs < x_at)
        return inside

    def distances(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Signed distance to the boundary for arrays of points: negative inside."""
        best = np.full(np.shape(xs), np.inf)
        for (x0, y0), (x1, y1) in self._edges:
            dx, dy = x1 - x0, y1 - y0
            t = np.clip(((xs - x0) * dx + (ys - y0) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
            best = np.minimum(best, np.hypot(xs - (x0 + t * dx), ys - (y0 + t * dy)))
        return np.where(self._inside(xs, ys), -best, best)

    def distance(self, p: Sequence[float]) -> float:
        """Signed distance from one point to the boundary: negative inside."""
        x, y = float(p[0]), float(p[1])
        best = math.inf
        for x0, y0, x1, y1 in self._edge_list:
            dx, dy = x1 - x0, y1 - y0
            t = min(max(((x - x0) * dx + (y - y0) * dy) / (dx * dx + dy * dy), 0.0), 1.0)
            best = min(best, math.hypot(x - (x0 + t * dx), y - (y0 + t * dy)))
        return -best if self.contains(p) else best

    def ray(self, origin: Sequence[float], direction: Vec) -> float:
        if self.contains(origin):
            return 0.0
        best = math.inf
        ox, oy = origin[0], origin[1]
        dx, dy = direction
        for (x0, y0), (x1, y1) in self._edges:
            ex, ey = x1 - x0, y1 - y0
            denom = dx * ey - dy * ex
            if abs(denom) < 1e-12:
                continue  # parallel to this edge
            t = ((x0 - ox) * ey - (y0 - oy) * ex) / denom  # along the ray
            u = ((x0 - ox) * dy - (y0 - oy) * dx) / denom  # along the edge
            if t >= 0.0 and 0.0 <= u <= 1.0:
                best = min(best, float(t))
        return best

    def rays(self, origin: Sequence[float], bearings: np.ndarray) -> np.ndarray:
        """ray() for many bearings at once (numpy), rays x edges in one go."""
        if self.contains(origin):
            return np.zeros(np.shape(bearings))
        dx, dy = np.cos(bearings)[:, None], np.sin(bearings)[:, None]
        x0, y0 = self._edges[:, 0, 0] - origin[0], self._edges[:, 0, 1] - origin[1]
        ex = self._edges[:, 1, 0] - self._edges[:, 0, 0]
        ey = self._edges[:, 1, 1] - self._edges[:, 0, 1]
        denom = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (x0 * ey - y0 * ex) / denom
            u = (x0 * dy - y0 * dx) / denom
        hit = (np.abs(denom) >= 1e-12) & (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
        return np.where(hit, t, np.inf).min(axis=1)

    @property
    def bbox(self) -> tuple[Vec, Vec]:
        xs = [p[0] for p in self.points]
        ys = [p[1] for p in self.points]
        return (min(xs), min(ys)), (max(xs), max(ys))


Shape = Circle | Polygon


def standing_at(shapes: Iterable[Shape], altitude_m: float) -> list[Shape]:
    """The shapes that reach up to altitude_m (an obstacle below the vehicle is no obstacle)."""
    return [s for s in shapes if s.top_m is None or s.top_m >= altitude_m]


def nearest(shapes: Iterable[Shape], p: Sequence[float]) -> tuple[float, Shape | None]:
    """Signed distance from p to the nearest shape and that shape (inf, None without shapes)."""
    best, which = math.inf, None
    for s in shapes:
        d = s.distance(p)
        if d < best:
            best, which = d, s
    return best, which


def bearing_vector(bearing_rad: float) -> Vec:
    return math.cos(bearing_rad), math.sin(bearing_rad)


def cast_ray(shapes: Iterable[Shape], origin: Sequence[float], bearing_rad: float, max_range: float) -> float:
    """Range to the first shape along a bearing; inf when nothing is within max_range."""
    d = min((s.ray(origin, bearing_vector(bearing_rad)) for s in shapes), default=math.inf)
    return d if d <= max_range else math.inf


# ---------------------------------------------------------------------------------------------
# Range scans: the 360-degree sector layout of MAVLink's OBSTACLE_DISTANCE


UINT16_UNKNOWN = 65535  # OBSTACLE_DISTANCE: "no reading" for a sector


@dataclass(frozen=True)
class RangeScan:
    """One 360-degree scan in the body frame (FRD: angles clockwise from the nose).

    ranges_m[i] is the range at angle_offset_rad + i * increment_rad; inf means nothing within
    max_m, nan means no reading for that sector.
    """

    ranges_m: tuple[float, ...]
    increment_rad: float
    max_m: float
    min_m: float = 0.0
    angle_offset_rad: float = 0.0

    def sector_angles(self) -> np.ndarray:
        return self.angle_offset_rad + self.increment_rad * np.arange(len(self.ranges_m))

    def hit_points(self, position: Sequence[float], yaw_rad: float) -> np.ndarray:
        """World (x north, y east) points of the sectors that saw something, shape (n, 2)."""
        r = np.asarray(self.ranges_m, dtype=float)
        ok = np.isfinite(r) & (r >= self.min_m) & (r <= self.max_m)
        bearings = yaw_rad + self.sector_angles()[ok]
        return np.column_stack([position[0] + r[ok] * np.cos(bearings), position[1] + r[ok] * np.sin(bearings)])

    def to_obstacle_distance(self) -> dict[str, object]:
        """The fields of MAVLink OBSTACLE_DISTANCE (72 uint16 in cm; max+1 = nothing in range)."""
        max_cm = int(round(self.max_m * 100))
        out = []
        for r in self.ranges_m:
            if math.isnan(r):
                out.append(UINT16_UNKNOWN)
            elif math.isinf(r) or r > self.max_m:
                out.append(max_cm + 1)
            else:
                out.append(max(int(round(r * 100)), int(round(self.min_m * 100))))
        out += [UINT16_UNKNOWN] * (72 - len(out))
        inc_deg = math.degrees(self.increment_rad)
        return {
            "distances": out,
            "increment": int(round(inc_deg)),
            "increment_f": float(inc_deg),
            "angle_offset": float(math.degrees(self.angle_offset_rad)),
            "min_distance": int(round(self.min_m * 100)),
            "max_distance": max_cm,
        }

    @classmethod
    def from_obstacle_distance(cls, distances: Sequence[int], increment: int, min_distance: int,
                               max_distance: int, increment_f: float = 0.0,
                               angle_offset: float = 0.0) -> RangeScan:
        """Decode OBSTACLE_DISTANCE: increment_f wins over increment when set (as in PX4)."""
        inc_deg = increment_f if increment_f > 0 else float(increment)
        if inc_deg <= 0:
            raise ValueError("OBSTACLE_DISTANCE has no increment")
        n = min(len(distances), int(round(360.0 / inc_deg)))
        ranges = []
        for d in distances[:n]:
            if d == 0:  # MAVLink: 0 is valid, the obstacle practically touches the sensor
                ranges.append(min_distance / 100.0)
            elif d == UINT16_UNKNOWN or d < min_distance:
                ranges.append(math.nan)
            elif d > max_distance:
                ranges.append(math.inf)
            else:
                ranges.append(d / 100.0)
        return cls(tuple(ranges), math.radians(inc_deg), max_distance / 100.0, min_distance / 100.0,
                   math.radians(angle_offset))


def cast_scan(shapes: Sequence[Shape], position: Sequence[float], yaw_rad: float, sectors: int,
              max_range: float, min_range: float = 0.0, rays_per_sector: int = 3) -> RangeScan:
    """The range sensor model: each sector reports the nearest of a few rays across its width."""
    inc = 2.0 * math.pi / sectors
    offsets = [inc * ((k + 0.5) / rays_per_sector - 0.5) for k in range(rays_per_sector)]
    near = [s for s in shapes if s.distance(position) <= max_range]
    # All sectors' rays at once (numpy): the same answer as cast_ray per ray, ~100x faster.
    bearings = (yaw_rad + inc * np.arange(sectors)[:, None] + np.asarray(offsets)[None, :]).ravel()
    d = np.full(bearings.shape, np.inf)
    for s in near:
        d = np.minimum(d, s.rays(position, bearings))
    d = d.reshape(sectors, rays_per_sector).min(axis=1)
    ranges = tuple(float(r) if r <= max_range else math.inf for r in d)
    return RangeScan(ranges, inc, max_range, min_range)


# ---------------------------------------------------------------------------------------------
# Occupancy grids


@dataclass
class OccupancyGrid:
    """A boolean grid over the world bounds; cell (i, j) covers x in [x0 + i*c, x0 + (i+1)*c)."""

    origin: Vec
    cell_size: float
    occupied: np.ndarray  # bool, shape (nx, ny), indexed [i (x north), j (y east)]

    @classmethod
    def empty(cls, bounds: tuple[Sequence[float], Sequence[float]], cell_size: float) -> OccupancyGrid:
        (x0, y0), (x1, y1) = bounds
        nx = max(1, int(math.ceil((x1 - x0) / cell_size - 1e-9)))
        ny = max(1, int(math.ceil((y1 - y0) / cell_size - 1e-9)))
        return cls((float(x0), float(y0)), float(cell_size), np.zeros((nx, ny), dtype=bool))

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape  # type: ignore[return-value]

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

    def rasterise(self, shapes: Iterable[Shape], inflation_m: float) -> None:
        """Mark every cell whose centre is within inflation_m of a shape (or inside it)."""
        for s in shapes:
            (bx0, by0), (bx1, by1) = s.bbox
            pad = inflation_m + self.cell_size
            w = self.window_around((bx0 - pad, by0 - pad), (bx1 + pad, by1 + pad))
            xs, ys = self.centers(w)
            self.occupied[w[0]:w[2], w[1]:w[3]] |= s.distances(xs, ys) <= inflation_m

    def stamp_discs(self, points: np.ndarray, radius_m: float) -> int:
        """Mark the cells whose centre lies within radius_m of any point; returns cells newly marked."""
        newly = 0
        for px, py in np.asarray(points, dtype=float).reshape(-1, 2):
            w = self.window_around((px - radius_m, py - radius_m), (px + radius_m, py + radius_m))
            xs, ys = self.centers(w)
            disc = np.hypot(xs - px, ys - py) <= radius_m
            block = self.occupied[w[0]:w[2], w[1]:w[3]]
            newly += int(np.count_nonzero(disc & ~block))
            block |= disc
        return newly

    def is_free(self, p: Sequence[float]) -> bool:
        if not self.contains(p):
            return False
        return not self.occupied[self.cell_of(p)]

    def contains(self, p: Sequence[float]) -> bool:
        return (self.origin[0] <= p[0] < self.origin[0] + self.shape[0] * self.cell_size
                and self.origin[1] <= p[1] < self.origin[1] + self.shape[1] * self.cell_size)

    def segment_free(self, a: Sequence[float], b: Sequence[float]) -> bool:
        """No occupied cell, and no cell outside the grid, is touched by the segment a-b."""
        if not (self.contains(a) and self.contains(b)):
            return False
        return not any(self.occupied[c] for c in self.cells_on_segment(a, b))

    def cells_on_segment(self, a: Sequence[float], b: Sequence[float]) -> list[tuple[int, int]]:
        """Every cell the segment passes through (grid traversal, Amanatides & Woo); where it
        crosses a cell corner exactly, both side cells count too, so the test is conservative."""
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
        cells = [(i, j)]
        for _ in range(abs(i_end - i) + abs(j_end - j)):
            if abs(t_x - t_y) < 1e-12:  # through a corner: touch both neighbours
                cells += [self._clamp(i + si, j), self._clamp(i, j + sj)]
                i, j, t_x, t_y = i + si, j + sj, t_x + t_dx, t_y + t_dy
            elif t_x < t_y:
                i, t_x = i + si, t_x + t_dx
            else:
                j, t_y = j + sj, t_y + t_dy
            cells.append(self._clamp(i, j))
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

    def _clamp(self, i: int, j: int) -> tuple[int, int]:
        return min(max(i, 0), self.shape[0] - 1), min(max(j, 0), self.shape[1] - 1)


def path_length(points: Sequence[Sequence[float]]) -> float:
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(points, points[1:], strict=False)))


def min_clearance(shapes: Sequence[Shape], points: Iterable[Sequence[float]]) -> float:
    """Smallest signed distance from any point of a track to any shape (inf without shapes)."""
    pts = np.asarray(list(points), dtype=float).reshape(-1, 2)
    if not shapes or len(pts) == 0:
        return math.inf
    return float(min(np.min(s.distances(pts[:, 0], pts[:, 1])) for s in shapes))
