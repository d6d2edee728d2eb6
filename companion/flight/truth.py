"""The mission's true obstacles beside the flight: what `--virtual-sensor` reads and what a collision touches.

The planner only knows what the readings showed it; these are the obstacles as the mission drew them, a
moving one where it is at the obstacles' time (the flight machine's `obstacle_time`), each standing from the
ground to its height: the vehicle at an altitude senses what reaches it and clears what is lower by the 3D
distance (`geometry.distance_3d`), as the built-in sim does.
"""

from __future__ import annotations

import math

from companion.world import geometry
from companion.world.geometry import RangeScan, Shape
from companion.world.mission import Mission

LOW_REACH_M = 100.0  # an obstacle lower than the vehicle further than this away counts for no clearance


class TrueObstacles:
    def __init__(self, mission: Mission):
        self.scene = mission.scene(any_height=True)
        self.altitude_m = float(mission.altitude)  # where none is given: the mission's take-off altitude
        self.sensor = mission.sensor
        self.radius_m = mission.vehicle.radius
        self.in_contact = False
        # the least distance from the vehicle's centre to an obstacle over every position checked (`touched`)
        self.min_clearance_m = math.inf

    def scan(self, pos: tuple[float, float], obstacle_t_s: float, altitude_m: float | None = None) -> RangeScan:
        """A virtual sensor's reading at pos and altitude_m (m above take-off), cast with bearings from north
        (yaw 0): a scan in the mission frame, never turned by the vehicle's yaw (ArduPilot turns its nose along
        the path in GUIDED; PX4 keeps its heading). A horizontal sensor sees only what reaches its altitude."""
        s = self.sensor
        at = self.altitude_m if altitude_m is None else altitude_m
        return geometry.cast_scan(geometry.standing_at(self.scene.near(pos, s.range, obstacle_t_s), at), pos, 0.0,
                                  s.sectors, s.range, s.min_range)

    def touched(self, pos: tuple[float, float], obstacle_t_s: float, slack_m: float = 0.0,
                altitude_m: float | None = None) -> str | None:
        """The obstacle the vehicle at pos and altitude_m begins to touch (None: no new touch; a touch lasts until
        it leaves)."""
        d, shape = self.nearest(pos, obstacle_t_s, self.altitude_m if altitude_m is None else altitude_m)
        self.min_clearance_m = min(self.min_clearance_m, d)
        touching = shape is not None and d < self.radius_m + slack_m
        new = touching and not self.in_contact
        self.in_contact = touching
        return shape.name if new else None

    def nearest(self, pos: tuple[float, float], obstacle_t_s: float, altitude_m: float) -> tuple[float, Shape | None]:
        """The 3D distance from the vehicle's centre to the nearest obstacle, and that obstacle: among those that
        reach its altitude the horizontal one; a lower one is only nearer if it lies within that distance."""
        d, shape = self.scene.nearest(pos, obstacle_t_s, where=lambda s: s.top_m is None or s.top_m >= altitude_m)
        for low in self.scene.near(pos, min(d, LOW_REACH_M), obstacle_t_s):
            if low.top_m is not None and low.top_m < altitude_m:
                d_low = geometry.distance_3d(low, pos, altitude_m)
                if d_low < d:
                    d, shape = d_low, low
        return d, shape
