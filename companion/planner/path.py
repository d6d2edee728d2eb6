"""The committed path and the reference point that walks it, and the shaping of a grid path into steps.

The reference walks ahead of the vehicle, one step of the planner at a time, up to `horizon` metres of path
ahead of it; the points it walked that the vehicle has not yet flown past are the committed path
(`PlannerOutput.path`, which `profile.py` turns into a speed and a setpoint). The committed path is only
ever walked in free space of the obstacle memory; when a new reading blocks it, it is cut back to the last
free point before the block (the vehicle brakes for that end). At a waypoint the reference waits for the
vehicle (or, at one flown through, walks on: planner.py). Where APF met an obstacle ahead and A* took over,
the committed path has a stop, unless the vehicle was far enough behind for the A* leg to start further back
(`back_off`: then the vehicle turns onto it without one).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from companion.planner.astar import compiled
from companion.planner.memory import ObstacleMemory
from companion.planner.profile import project
from companion.world.geometry import OccupancyGrid, Vec, path_length


class ReferenceWalk:
    """The reference point, the committed path it walked ([behind the vehicle, ..., ref]) and its stops."""

    def __init__(self, horizon_m: float):
        self.horizon_m = horizon_m
        self.ref: Vec | None = None
        self.committed: list[Vec] = []
        self.stops: list[Vec] = []  # committed points where APF met an obstacle ahead and A* took over
        self.awaiting_vehicle = False  # the reference waits at a waypoint for the vehicle
        self.paused = False  # the reference passed a flown-through waypoint: it walks on at the next call

    def restart(self, at: Vec) -> None:
        """A committed path of one point, the reference there: no turn back on the path behind it."""
        self.ref = at
        self.committed, self.stops = [at], []

    def ahead(self, pos: Sequence[float]) -> tuple[Vec, ...]:
        """The committed path from the vehicle's nearest point on it to the reference."""
        i, foot = project(self.committed, pos)
        return (foot, *self.committed[i + 1:])

    def stops_ahead(self, ahead: tuple[Vec, ...]) -> tuple[Vec, ...]:
        return tuple(p for p in self.stops if p in ahead[1:])

    def ahead_m(self, pos: Vec) -> float:
        return path_length(self.ahead(pos)) if len(self.committed) > 1 else math.dist(pos, self.ref)

    def has_room(self, pos: Vec) -> bool:
        """Is less than the horizon committed ahead of the vehicle?"""
        return self.ahead_m(pos) < self.horizon_m - 1e-9

    def trim(self, pos: Vec) -> None:
        """Forget the committed points the vehicle has flown past."""
        i, _ = project(self.committed, pos)
        if i > 0:
            del self.committed[:i]
            self.stops = [p for p in self.stops if p in self.committed[1:]]

    def walk_on(self, pos: Vec, step: Callable[[], bool], max_steps: int) -> None:
        """Walk the reference on, one `step` at a time (False: it cannot move now), each step committed, while
        it does not wait for the vehicle and less than the horizon is committed ahead of it; at most max_steps."""
        for _ in range(max_steps):
            if self.awaiting_vehicle or self.paused or not self.has_room(pos) or not step():
                return
            if self.ref != self.committed[-1]:
                self.committed.append(self.ref)

    def stop_here(self) -> None:
        self.stops.append(self.ref)

    def back_off(self, pos: Vec, room_m: float, min_ahead_m: float) -> bool:
        """Cut the committed path back by room_m, the reference there, if more than room_m + min_ahead_m of it lies
        ahead of the vehicle at pos (False, nothing changed, if not)."""
        ahead = list(self.ahead(pos))
        keep = path_length(ahead) - room_m
        if len(ahead) < 2 or keep <= min_ahead_m:
            return False
        i, _ = project(self.committed, pos)
        kept, walked = [ahead[0]], 0.0
        for a, b in zip(ahead, ahead[1:], strict=False):
            d = math.dist(a, b)
            if d > 0.0 and walked + d >= keep:
                u = (keep - walked) / d
                kept.append((a[0] + (b[0] - a[0]) * u, a[1] + (b[1] - a[1]) * u))
                break
            walked += d
            kept.append(b)
        self.committed = [*self.committed[:i + 1], *kept]
        self.stops = [p for p in self.stops if p in self.committed[1:]]
        self.ref = kept[-1]
        return True

    def cut_back_if_blocked(self, memory: ObstacleMemory, pos: Vec) -> Vec | None:
        """A new reading blocks the committed path: cut it back to the last free point before the block, the
        reference there (it waits for the vehicle no longer). Returns that point; None when nothing blocks it.

        A segment that starts inside the inflated memory is a way out of it (a replan from a point a new
        reading covered), not a block; the first segment from a free point into it is.
        """
        i, foot = project(self.committed, pos)
        ahead = [foot, *self.committed[i + 1:]]
        for k in range(len(ahead) - 1):
            a, b = ahead[k], ahead[k + 1]
            if memory.is_free(a) and not memory.segment_free(a, b):
                self.committed = [*self.committed[:i + 1], *ahead[:k + 1]]
                self.ref = a
                self.awaiting_vehicle = False
                return a
        return None


def shortcut(points: list[Vec], grid: OccupancyGrid) -> list[Vec]:
    """Line-of-sight smoothing: from each anchor, skip ahead while the straight segment stays free.

    With the compiled kernel the whole loop is one call over the grid (the same traversal as
    `grid.segment_free`, float for float); without it, the same loop in Python.
    """
    kernel = compiled()
    if kernel is not None and len(points) > 2:
        pts = np.asarray(points, dtype=np.float64)
        # the dense window of the points' box and a ring round it: every cell a segment between them reads
        lo, hi = grid.cell_of(pts.min(axis=0)), grid.cell_of(pts.max(axis=0))
        w = grid.clip((lo[0] - 1, lo[1] - 1, hi[0] + 2, hi[1] + 2))
        keep = kernel.shortcut(np.ascontiguousarray(grid.window(w)), w[0], w[1], *grid.shape,
                               grid.origin[0], grid.origin[1], grid.cell_size,
                               np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]))
        return [points[k] for k in keep.tolist()]
    segment_free = grid.segment_free
    out = [points[0]]
    anchor = 0
    k = 1
    while k < len(points):
        if k + 1 < len(points) and segment_free(points[anchor], points[k + 1]):
            k += 1
            continue
        out.append(points[k])
        anchor = k
        k += 1
    return out


def resample(points: list[Vec], step: float) -> list[Vec]:
    """The polyline's vertices plus even subdivisions of each segment, no two points over `step` apart."""
    out = [points[0]]
    for a, b in zip(points, points[1:], strict=False):
        n = math.ceil(math.dist(a, b) / step - 1e-9)
        out.extend((a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n) for k in range(1, n + 1))
    return out if len(out) > 1 else [out[0], out[0]]  # a path is at least "from here to here"
