"""The mission's true obstacles beside the flight: what `--virtual-sensor` reads and what a collision touches.

The planner only knows what the readings showed it; these are the obstacles as the mission drew them, a
moving one where it is at the obstacles' time (the flight machine's `obstacle_time`).
"""

from __future__ import annotations

from companion.world import geometry
from companion.world.geometry import RangeScan
from companion.world.mission import Mission


class TrueObstacles:
    def __init__(self, mission: Mission):
        self.scene = mission.scene()
        self.sensor = mission.sensor
        self.radius_m = mission.vehicle.radius
        self.in_contact = False

    def scan(self, pos: tuple[float, float], obstacle_t_s: float) -> RangeScan:
        """A virtual sensor's reading at pos, cast with bearings from north (yaw 0): a scan in the mission frame,
        never turned by the vehicle's yaw (ArduPilot turns its nose along the path in GUIDED; PX4 keeps its
        heading)."""
        s = self.sensor
        return geometry.cast_scan(self.scene.near(pos, s.range, obstacle_t_s), pos, 0.0, s.sectors, s.range,
                                  s.min_range)

    def touched(self, pos: tuple[float, float], obstacle_t_s: float, slack_m: float = 0.0) -> str | None:
        """The obstacle the vehicle at pos begins to touch (None: no new touch; a touch lasts until it leaves)."""
        d, shape = self.scene.nearest(pos, obstacle_t_s)
        touching = shape is not None and d < self.radius_m + slack_m
        new = touching and not self.in_contact
        self.in_contact = touching
        return shape.name if new else None
