"""Moving obstacles: a shape, where it stands at t = 0, a motion that translates it, and the clock they count in."""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.world.geometry.index import ShapeIndex
from companion.world.geometry.shapes import Shape, Vec, min_clearance


@dataclass(frozen=True)
class Motion:
    """Where a moving obstacle is at time t: its offset (north, east, m) from where it stands at t = 0.

    Either a constant velocity (m/s), or back and forth along a polyline at a constant speed: the obstacle's
    reference point starts at path[0] at t = 0, rides to the path's end, turns round at once and rides back to
    path[0], and again (a period of 2 x length / speed). Only a translation: a moving shape never turns. The
    time origin is the caller's (the lift-off in flight: ObstacleClock; the first step offline); t < 0 runs the
    motion backwards.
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


LIFT_OFF_M = 0.5  # metres above the take-off point: the vehicle has left the ground (ObstacleClock)


@dataclass
class ObstacleClock:
    """The time a flight's moving obstacles count in: t = 0 is the lift-off, when the vehicle first rises
    LIFT_OFF_M above its take-off point; until then they stand where the mission declares them.

    Why the lift-off and not the autopilot's boot: the time between a sim's start (or a SITL's boot) and the
    take-off is discovery and arming, which run on the wall clock, so an encounter counted from the boot would
    meet the vehicle at a different point of its motion on every run (and on every machine); counted from the
    lift-off it is the same encounter each time, and the one the mission's author drew. The sim and the
    companion each keep one, fed with the altitudes they see (the sim's physics steps, the companion's
    positions); the crossing is interpolated between two samples, so they agree to well under a millisecond.
    A companion that joins a vehicle already in the air counts from its first position.
    """

    lift_off_m: float = LIFT_OFF_M
    origin_s: float | None = None  # the lift-off, in the feeder's time line
    _below: tuple[float, float] | None = field(default=None, repr=False)  # the newest (t, altitude) under it

    def observe(self, t_s: float, altitude_m: float) -> None:
        if self.origin_s is not None or not math.isfinite(altitude_m):
            return  # counting already; or no altitude to go by (a NaN must not start the clock)
        if altitude_m < self.lift_off_m:
            self._below = (t_s, altitude_m)
        elif self._below is None:
            self.origin_s = t_s
        else:
            t0, a0 = self._below
            self.origin_s = t0 + (t_s - t0) * (self.lift_off_m - a0) / (altitude_m - a0)

    def time(self, t_s: float) -> float:
        """The obstacles' time at t_s of the feeder's time line (0 before the lift-off)."""
        return 0.0 if self.origin_s is None else max(0.0, t_s - self.origin_s)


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
