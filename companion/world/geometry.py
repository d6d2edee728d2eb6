"""Geometry shared by the planner and the sim: shapes, distances, rays, occupancy grids, range scans.

Frame: local, metres, x north, y east (NED without z). A bearing is measured from north toward
east (clockwise seen from above), so a direction is (cos bearing, sin bearing): the same
convention as MAVLink's MAV_FRAME_BODY_FRD angles once the vehicle's yaw is added.

Pure: no I/O, no clocks. Scalar queries for the sim's physics, vectorised ones (numpy) for grids.
"""

from __future__ import annotations

import bisect
import functools
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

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

    def rays(self, origin: Sequence[float], bearings: np.ndarray,
             directions: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """ray() for many bearings at once (numpy): the range sensor casts hundreds a scan. `directions`:
        their cosines and sines, if the caller has them (one scan asks several shapes)."""
        ox, oy = origin[0] - self.center[0], origin[1] - self.center[1]
        c = ox * ox + oy * oy - self.radius * self.radius
        if c <= 0.0:
            return np.zeros(np.shape(bearings))
        cos, sin = directions if directions is not None else (np.cos(bearings), np.sin(bearings))
        b = ox * cos + oy * sin
        disc = b * b - c
        with np.errstate(invalid="ignore"):
            t = -b - np.sqrt(disc)
        return np.where((disc >= 0.0) & (t >= 0.0), t, np.inf)

    @property
    def bbox(self) -> tuple[Vec, Vec]:
        (x, y), r = self.center, self.radius
        return (x - r, y - r), (x + r, y + r)

    def translated(self, dx: float, dy: float) -> Circle:
        return Circle((self.center[0] + dx, self.center[1] + dy), self.radius, self.name, self.top_m)


@dataclass(frozen=True)
class Polygon:
    points: tuple[Vec, ...]
    name: str = "polygon"
    top_m: float | None = None
    _edges: np.ndarray = field(init=False, repr=False, compare=False)

    _edge_list: tuple[tuple[float, float, float, float], ...] = field(init=False, repr=False, compare=False)
    _edge_vectors: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False, compare=False)  # (ex, ey)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        object.__setattr__(self, "_edges", np.stack([pts, np.roll(pts, -1, axis=0)], axis=1))
        object.__setattr__(self, "_edge_vectors", (self._edges[:, 1, 0] - self._edges[:, 0, 0],
                                                   self._edges[:, 1, 1] - self._edges[:, 0, 1]))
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

    def rays(self, origin: Sequence[float], bearings: np.ndarray,
             directions: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """ray() for many bearings at once (numpy), rays x edges in one go. `directions`: their cosines
        and sines, if the caller has them (one scan asks several shapes)."""
        if self.contains(origin):
            return np.zeros(np.shape(bearings))
        cos, sin = directions if directions is not None else (np.cos(bearings), np.sin(bearings))
        dx, dy = cos[:, None], sin[:, None]
        x0, y0 = self._edges[:, 0, 0] - origin[0], self._edges[:, 0, 1] - origin[1]
        ex, ey = self._edge_vectors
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

    def translated(self, dx: float, dy: float) -> Polygon:
        return Polygon(tuple((x + dx, y + dy) for x, y in self.points), self.name, self.top_m)


Shape = Circle | Polygon


def standing_at(shapes: Iterable[Shape], altitude_m: float) -> list[Shape]:
    """The shapes that reach up to altitude_m (an obstacle below the vehicle is no obstacle)."""
    return [s for s in shapes if s.top_m is None or s.top_m >= altitude_m]


# ---------------------------------------------------------------------------------------------
# A spatial index: which shapes are near a point, without asking every shape


class ShapeIndex(Sequence[Shape]):
    """The shapes of a world in a uniform bucket grid over their bounding boxes.

    A range scan, a collision check or a clearance asks only the shapes whose box meets the query's box,
    so its cost grows with what is near, not with the world (a 2 km world of 200 obstacles: a handful
    a scan instead of 200). A uniform grid, not an R-tree: the obstacles of a mission are of one
    scale, a query is a box a sensor range wide, and a bucket lookup is a dict get (shapely's STRtree
    would be a compiled dependency for no better answer). Answers equal asking every shape in turn:
    candidates come back in the shapes' order, so ties go to the same shape as before.

    It is a sequence of its shapes, so anything that takes a list of shapes takes an index.
    """

    def __init__(self, shapes: Iterable[Shape], bucket_m: float | None = None, max_buckets_per_shape: int = 4096):
        self.shapes: tuple[Shape, ...] = tuple(shapes)
        self.boxes = tuple((b[0][0], b[0][1], b[1][0], b[1][1]) for b in (s.bbox for s in self.shapes))
        if bucket_m is None:  # about one obstacle a bucket, never finer than 4 m
            sides = sorted(max(x1 - x0, y1 - y0) for x0, y0, x1, y1 in self.boxes)
            bucket_m = max(sides[len(sides) // 2] if sides else 0.0, 4.0)
        self.bucket_m = float(bucket_m)
        self.buckets: dict[tuple[int, int], list[int]] = {}
        self.big: list[int] = []  # shapes over more buckets than max_buckets_per_shape: asked every time
        for k, (x0, y0, x1, y1) in enumerate(self.boxes):
            bi0, bj0, bi1, bj1 = self._bucket_range(x0, y0, x1, y1)
            if (bi1 - bi0 + 1) * (bj1 - bj0 + 1) > max_buckets_per_shape:
                self.big.append(k)
                continue
            for bi in range(bi0, bi1 + 1):
                for bj in range(bj0, bj1 + 1):
                    self.buckets.setdefault((bi, bj), []).append(k)
        if self.boxes:
            self.extent = (min(b[0] for b in self.boxes), min(b[1] for b in self.boxes),
                           max(b[2] for b in self.boxes), max(b[3] for b in self.boxes))
        else:
            self.extent = (0.0, 0.0, 0.0, 0.0)

    def __len__(self) -> int:
        return len(self.shapes)

    def __getitem__(self, k):  # type: ignore[override]
        return self.shapes[k]

    def __iter__(self):
        return iter(self.shapes)

    def _bucket_range(self, x0: float, y0: float, x1: float, y1: float) -> tuple[int, int, int, int]:
        b = self.bucket_m
        return math.floor(x0 / b), math.floor(y0 / b), math.floor(x1 / b), math.floor(y1 / b)

    def candidates(self, lo: Sequence[float], hi: Sequence[float]) -> list[int]:
        """Indices, in order, of the shapes whose bounding box meets the box lo..hi (edges count)."""
        qx0, qy0, qx1, qy1 = float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])
        bi0, bj0, bi1, bj1 = self._bucket_range(qx0, qy0, qx1, qy1)
        if (bi1 - bi0 + 1) * (bj1 - bj0 + 1) > len(self.buckets):  # a query wider than the world: ask all
            found: Iterable[int] = range(len(self.shapes))
        elif bi0 == bi1 and bj0 == bj1 and not self.big:  # the common case: one bucket, already in order
            found = self.buckets.get((bi0, bj0), ())
        else:
            ids = set(self.big)
            for bi in range(bi0, bi1 + 1):
                for bj in range(bj0, bj1 + 1):
                    ids.update(self.buckets.get((bi, bj), ()))
            found = sorted(ids)
        boxes = self.boxes
        return [k for k in found
                if boxes[k][0] <= qx1 and boxes[k][2] >= qx0 and boxes[k][1] <= qy1 and boxes[k][3] >= qy0]

    def near(self, p: Sequence[float], radius_m: float) -> list[Shape]:
        """The shapes, in order, whose bounding box is within radius_m of p on both axes: every shape
        nearer than radius_m is among them."""
        px, py = float(p[0]), float(p[1])
        return [self.shapes[k] for k in self.candidates((px - radius_m, py - radius_m), (px + radius_m, py + radius_m))]

    def nearest(self, p: Sequence[float], where: Callable[[Shape], bool] | None = None) -> tuple[float, Shape | None]:
        """As `nearest()` over every shape (of those `where` accepts): asks boxes of doubling size round p.

        A shape outside a box of half-width r is farther than r, so once the best found is within r it is
        the best of all, and the first of the shapes in order at that distance, as the brute force gives.
        """
        px, py = float(p[0]), float(p[1])
        x0, y0, x1, y1 = self.extent
        reach = max(abs(px - x0), abs(px - x1), abs(py - y0), abs(py - y1))  # a box this wide holds all
        asked: dict[int, float] = {}
        r = self.bucket_m
        while True:
            best, which = math.inf, None
            for k in self.candidates((px - r, py - r), (px + r, py + r)):
                if k not in asked:
                    s = self.shapes[k]
                    asked[k] = s.distance(p) if where is None or where(s) else math.inf
                if asked[k] < best:
                    best, which = asked[k], self.shapes[k]
            if best <= r or r >= reach:
                return best, which
            r *= 2.0


def nearest(shapes: Iterable[Shape], p: Sequence[float]) -> tuple[float, Shape | None]:
    """Signed distance from p to the nearest shape and that shape (inf, None without shapes)."""
    if isinstance(shapes, ShapeIndex):
        return shapes.nearest(p)
    best, which = math.inf, None
    for s in shapes:
        d = s.distance(p)
        if d < best:
            best, which = d, s
    return best, which


# ---------------------------------------------------------------------------------------------
# Moving obstacles: a shape, where it stands at t = 0, and a motion that translates it


@dataclass(frozen=True)
class Motion:
    """Where a moving obstacle is at time t: its offset (north, east, m) from where it stands at t = 0.

    Either a constant velocity (m/s), or back and forth along a polyline at a constant speed: the obstacle's
    reference point starts at path[0] at t = 0, rides to the path's end, turns round at once and rides back to
    path[0], and again (a period of 2 x length / speed). Only a translation: a moving shape never turns. The
    time origin is the caller's (the sim's start, the first step offline); t < 0 runs the motion backwards.
    """

    velocity: Vec | None = None
    path: tuple[Vec, ...] = ()
    speed: float = 0.0
    _along: tuple[float, ...] = field(init=False, repr=False, compare=False)  # arc length at each path point

    def __post_init__(self) -> None:
        if (self.velocity is None) == (not self.path):
            raise ValueError("a motion is either a velocity or a path, not both or neither")
        along = [0.0]
        for a, b in zip(self.path, self.path[1:], strict=False):
            if a == b:  # a segment of zero length has no direction to ride
                raise ValueError(f"path points {len(along) - 1} and {len(along)} are the same point {list(a)}")
            along.append(along[-1] + math.hypot(b[0] - a[0], b[1] - a[1]))
        if self.path and (len(self.path) < 2 or not self.speed > 0.0):
            raise ValueError("a path motion needs at least two points and a speed above 0")
        object.__setattr__(self, "_along", tuple(along))

    @property
    def period_s(self) -> float:
        """Time to ride the path there and back (inf for a constant velocity: it never comes back)."""
        return 2.0 * self._along[-1] / self.speed if self.path else math.inf

    def _distance_along(self, t_s: float) -> float:
        length = self._along[-1]
        s = (self.speed * t_s) % (2.0 * length)
        return 2.0 * length - s if s > length else s  # on the way back past the end

    def offset(self, t_s: float) -> Vec:
        """The offset at one time (plain floats: the sim asks it 400 times a second)."""
        if self.velocity is not None:
            return self.velocity[0] * t_s, self.velocity[1] * t_s
        s, along = self._distance_along(t_s), self._along
        k = min(max(bisect.bisect_right(along, s), 1), len(along) - 1)  # s lies on segment k-1 .. k
        f = (s - along[k - 1]) / (along[k] - along[k - 1])
        (x0, y0), (xa, ya), (xb, yb) = self.path[0], self.path[k - 1], self.path[k]
        return xa + f * (xb - xa) - x0, ya + f * (yb - ya) - y0

    def offsets(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """offset() for many times at once (numpy): a track's clearance asks one per sample."""
        ts = np.asarray(ts, dtype=float)
        if self.velocity is not None:
            return self.velocity[0] * ts, self.velocity[1] * ts
        length = self._along[-1]
        s = np.mod(self.speed * ts, 2.0 * length)
        s = np.where(s > length, 2.0 * length - s, s)
        pts = np.asarray(self.path, dtype=float)
        return np.interp(s, self._along, pts[:, 0]) - pts[0, 0], np.interp(s, self._along, pts[:, 1]) - pts[0, 1]


@dataclass(frozen=True)
class MovingShape:
    """An obstacle that moves: `shape` is where it stands at t = 0, `motion` translates it."""

    shape: Shape
    motion: Motion

    @property
    def name(self) -> str:
        return self.shape.name

    def at(self, t_s: float) -> Shape:
        """The shape where it is at t_s."""
        return self.shape.translated(*self.motion.offset(t_s))

    def bbox_at(self, t_s: float) -> tuple[Vec, Vec]:
        dx, dy = self.motion.offset(t_s)
        (x0, y0), (x1, y1) = self.shape.bbox
        return (x0 + dx, y0 + dy), (x1 + dx, y1 + dy)

    def distances_at(self, ts: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Signed distance from each point (xs[k], ys[k]) to the shape where it is at ts[k]: the points
        move back by the offset instead of the shape moving (one shape, no copies)."""
        dx, dy = self.motion.offsets(ts)
        return self.shape.distances(np.asarray(xs, dtype=float) - dx, np.asarray(ys, dtype=float) - dy)


class Scene:
    """A world's obstacles at any time: the standing ones in a ShapeIndex, the moving ones (a few, whose boxes
    change every step, so no index would stay valid) asked in turn. Queries take the time; with no moving
    obstacles they are the index's own answers."""

    def __init__(self, shapes: Iterable[Shape], moving: Iterable[MovingShape] = ()):
        self.index = shapes if isinstance(shapes, ShapeIndex) else ShapeIndex(shapes)
        self.moving: tuple[MovingShape, ...] = tuple(moving)

    def at(self, t_s: float) -> list[Shape]:
        """Every obstacle where it is at t_s: the standing ones, then the moving ones."""
        return [*self.index.shapes, *(m.at(t_s) for m in self.moving)]

    def near(self, p: Sequence[float], radius_m: float, t_s: float) -> list[Shape]:
        """As ShapeIndex.near at t_s: every shape nearer than radius_m is among them (moving ones where they are)."""
        found = self.index.near(p, radius_m)
        px, py = float(p[0]), float(p[1])
        for m in self.moving:
            (x0, y0), (x1, y1) = m.bbox_at(t_s)
            if x0 - radius_m <= px <= x1 + radius_m and y0 - radius_m <= py <= y1 + radius_m:
                found.append(m.at(t_s))
        return found

    def nearest(self, p: Sequence[float], t_s: float,
                where: Callable[[Shape], bool] | None = None) -> tuple[float, Shape | None]:
        """Signed distance from p to the nearest shape at t_s (of those `where` accepts), and that shape."""
        best, which = self.index.nearest(p, where)
        for m in self.moving:
            s = m.at(t_s)
            if where is None or where(s):
                d = s.distance(p)
                if d < best:
                    best, which = d, s
        return best, which

    def min_clearance(self, track: Sequence[Sequence[float]]) -> float:
        """Smallest signed distance from a track of (t_s, x, y) samples to any shape, each moving one where it
        was at the sample's time (inf without shapes)."""
        arr = np.asarray(track, dtype=float).reshape(-1, 3)
        best = min_clearance(self.index, arr[:, 1:])
        for m in self.moving:
            if len(arr):
                best = min(best, float(np.min(m.distances_at(arr[:, 0], arr[:, 1], arr[:, 2]))))
        return best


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

    def hit_points(self, position: Sequence[float], yaw_rad: float, only: np.ndarray | None = None) -> np.ndarray:
        """World (x north, y east) points of the sectors that saw something, shape (n, 2); `only`, a bool per
        sector, leaves out the sectors it is False for."""
        r = np.asarray(self.ranges_m, dtype=float)
        ok = np.isfinite(r) & (r >= self.min_m) & (r <= self.max_m)
        if only is not None:
            ok &= only
        if not ok.any():  # the common scan in open space: nothing seen, nothing to build
            return np.zeros((0, 2))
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


@functools.lru_cache(maxsize=16)
def _scan_rays(yaw_rad: float, sectors: int, rays_per_sector: int) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """The bearings of a scan's rays and their cosines and sines, read-only: the same for every scan at one
    yaw (offline, every scan), and for every shape a scan asks."""
    inc = 2.0 * math.pi / sectors
    offsets = [inc * ((k + 0.5) / rays_per_sector - 0.5) for k in range(rays_per_sector)]
    bearings = (yaw_rad + inc * np.arange(sectors)[:, None] + np.asarray(offsets)[None, :]).ravel()
    out = bearings, np.cos(bearings), np.sin(bearings)
    for a in out:
        a.flags.writeable = False
    return out[0], (out[1], out[2])


def cast_scan(shapes: Sequence[Shape] | ShapeIndex, position: Sequence[float], yaw_rad: float, sectors: int,
              max_range: float, min_range: float = 0.0, rays_per_sector: int = 3,
              angle_offset_rad: float = 0.0) -> RangeScan:
    """The range sensor model: each sector reports the nearest of a few rays across its width."""
    inc = 2.0 * math.pi / sectors
    # only the shapes within range cast: an index hands over the few near ones without asking the rest
    pool = shapes.near(position, max_range) if isinstance(shapes, ShapeIndex) else shapes
    near = [s for s in pool if s.distance(position) <= max_range]
    if not near:  # open space, most steps of a kilometre world: nothing to cast against
        return RangeScan((math.inf,) * sectors, inc, max_range, min_range, angle_offset_rad)
    # All sectors' rays at once (numpy): the same answer as cast_ray per ray, ~100x faster.
    bearings, directions = _scan_rays(float(yaw_rad + angle_offset_rad), int(sectors), int(rays_per_sector))
    d = np.full(bearings.shape, np.inf)
    for s in near:
        d = np.minimum(d, s.rays(position, bearings, directions))
    d = d.reshape(sectors, rays_per_sector).min(axis=1)
    ranges = tuple(np.where(d <= max_range, d, math.inf).tolist())
    return RangeScan(ranges, inc, max_range, min_range, angle_offset_rad)


# ---------------------------------------------------------------------------------------------
# Occupancy grids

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


def path_length(points: Sequence[Sequence[float]]) -> float:
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(points, points[1:], strict=False)))


def min_clearance(shapes: Iterable[Shape], points: Iterable[Sequence[float]]) -> float:
    """Smallest signed distance from any point of a track to any shape (inf without shapes).

    Each shape is asked only about the points whose distance to its box could beat the best so far,
    so a long track past many shapes costs what is near it: the same minimum as asking every pair.
    """
    pts = np.asarray(list(points), dtype=float).reshape(-1, 2)
    shapes = list(shapes)
    if not shapes or len(pts) == 0:
        return math.inf
    xs, ys = pts[:, 0], pts[:, 1]
    best = math.inf
    for s in shapes:
        (x0, y0), (x1, y1) = s.bbox
        r = best + 1e-9  # a hair more: rounding must not drop a point that ties
        m = (xs >= x0 - r) & (xs <= x1 + r) & (ys >= y0 - r) & (ys <= y1 + r)
        if m.any():
            best = min(best, float(np.min(s.distances(xs[m], ys[m]))))
    return best
