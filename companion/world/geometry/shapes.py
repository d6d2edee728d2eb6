"""Shapes of the world: circles and polygons with signed distances and rays, one point or arrays of them;
how long a track is and how near it passes them."""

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


def distance_3d(shape: Shape, p: tuple[float, float], altitude_m: float) -> float:
    """Distance from a point at altitude_m above take-off to an obstacle standing from the ground to its top
    (m; negative inside it, then the horizontal depth): beside it, the horizontal distance; above its roof, the
    distance to the nearest point of the roof or of its top edge."""
    d = shape.distance(p)
    if shape.top_m is None or altitude_m <= shape.top_m:
        return d
    return math.hypot(max(d, 0.0), altitude_m - shape.top_m)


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
