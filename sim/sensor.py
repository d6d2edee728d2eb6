"""The sim's world: true obstacles, a 360-degree range sensor and the collision check.

Both use companion.world.geometry (the planner's module), so the sensor model and the obstacle
shapes exist once. Frames: the world is the mission frame (x north, y east, metres); the
vehicle flies in local NED relative to its spawn point, so world = spawn + (north, east).
Every query takes t_s, the sim's clock (simulated seconds since it started): a moving obstacle
is where its motion puts it at the flight's obstacle time then (geometry.ObstacleClock: 0 until the vehicle
lifts off, which the autopilot tells `clock` each physics step; geometry.Scene; the standing ones stay in one
index).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from companion.world import geometry
from companion.world.mission import Mission

COLLISION_SKIP_M = 1.0  # the most the 400 Hz collision test is skipped for after a clear one (see TrueWorld.collision)

if TYPE_CHECKING:
    from .faults import SensorFaults


@dataclass(frozen=True)
class Contact:
    obstacle: str
    point: tuple[float, float]  # mission frame (x north, y east), the vehicle's centre
    distance_m: float  # signed distance from the centre to the obstacle's boundary


class TrueWorld:
    def __init__(self, mission: Mission,
                 to_world: Callable[[float, float], tuple[float, float]] | None = None) -> None:
        """to_world: local NED (north, east) -> mission frame, when it is not spawn + (north, east): a vehicle
        whose home is elsewhere on the map than the mission's (geodesy.Shift, see Autopilot)."""
        self.mission = mission
        # what is physically there, the moving ones where they stand at t = 0: a geofence (the area outside the
        # inclusion fence, an exclusion zone) is no wall, the autopilot checks it (Autopilot.outside_fence)
        self.shapes = mission.all_shapes()[:len(mission.world.obstacles)]
        self._to_world = to_world
        self.spawn = to_world(0.0, 0.0) if to_world else (float(mission.start[0]), float(mission.start[1]))
        self.radius_m = mission.vehicle.radius
        s = mission.sensor
        self.sectors, self.range_m, self.min_range_m, self.rate_hz = s.sectors, s.range, s.min_range, s.rate_hz
        # A bucket grid over the standing obstacles' boxes: the 400 Hz collision check and each scan ask only
        # the shapes near the vehicle, so a kilometre world costs what is near, not how many there are; the few
        # moving ones are asked where they are.
        self.scene = mission.scene(any_height=True, fences=False)
        self._clear: tuple[tuple[float, float], float] | None = None  # see `collision`: (where, slack m)
        self.clock = geometry.ObstacleClock()  # the moving obstacles' time (a new one at each arming: Autopilot)

    def to_world(self, north_m: float, east_m: float) -> tuple[float, float]:
        if self._to_world is not None:
            return self._to_world(north_m, east_m)
        return self.spawn[0] + north_m, self.spawn[1] + east_m

    def collision(self, north_m: float, east_m: float, altitude_m: float, t_s: float) -> Contact | None:
        """The obstacle the vehicle touches at this position and altitude at t_s, if any (a moving one that runs
        into a hovering vehicle too): the vehicle a ball of its radius, an obstacle a prism from the ground to its
        top (`geometry.distance_3d`). Flying over one clears it by more than the radius; a descent onto its roof
        touches."""
        p = self.to_world(north_m, east_m)
        clear = self._clear
        if clear is not None and math.dist(p, clear[0]) < clear[1]:
            return None  # no standing obstacle can be reached from the last test's point within its slack
        t_s = self.clock.time(t_s)
        for shape in self.scene.near(p, self.radius_m, t_s):  # boxes within the radius: a cheap test first
            d = geometry.distance_3d(shape, p, altitude_m)
            if d <= self.radius_m:
                self._clear = None
                return Contact(shape.name, p, shape.distance(p))
        if not self.scene.moving:
            # the slack: how far the vehicle can go, any way and at any altitude, and touch nothing. The
            # horizontal signed distance is never more than distance_3d, and a distance changes no faster
            # than the point moves: the 400 Hz test is skipped within it, and no contact is missed
            near = self.scene.near(p, self.radius_m + COLLISION_SKIP_M, t_s)
            slack = min((shape.distance(p) for shape in near), default=math.inf) - self.radius_m
            self._clear = (p, min(slack, COLLISION_SKIP_M)) if slack > 0.0 else None
        return None

    def scan(self, north_m: float, east_m: float, altitude_m: float, yaw_rad: float,
             t_s: float) -> geometry.RangeScan:
        """What the range sensor sees at t_s: obstacles lower than the vehicle are not seen."""
        p = self.to_world(north_m, east_m)
        standing = geometry.standing_at(self.scene.near(p, self.range_m, self.clock.time(t_s)), altitude_m)
        return geometry.cast_scan(standing, p, yaw_rad, self.sectors, self.range_m, self.min_range_m)

    def sensed(self, t_s: float, north_m: float, east_m: float, altitude_m: float, yaw_rad: float,
               faults: SensorFaults | None = None) -> geometry.RangeScan | None:
        """What the sensor reports at t_s: the scan through its faults (None: a dropout, no reading)."""
        scan = self.scan(north_m, east_m, altitude_m, yaw_rad, t_s)
        return scan if faults is None else faults.scan(t_s, scan)

    def clearance_m(self, north_m: float, east_m: float, altitude_m: float, t_s: float) -> float:
        """Distance from the vehicle's disc to the nearest obstacle reaching its altitude at t_s (inf without any)."""
        d, _ = self.scene.nearest(self.to_world(north_m, east_m), self.clock.time(t_s),
                                  where=lambda s: bool(geometry.standing_at([s], altitude_m)))
        return d - self.radius_m if math.isfinite(d) else math.inf
