"""The mission model: one declaration gives parsing, validation, defaults and the JSON Schema.

Coordinates are a local frame in metres: x north, y east (the paper's numbers can be used as
they are). Altitudes are metres above the take-off point (positive up); NED z is -altitude.

Every tunable is declared here once, with its default, range and unit in its description,
and `missions/schema/mission.schema.json` is generated from this module (`companion schema`).

The model only: `parse_mission` validates a decoded document; reading files, whatever their format
(ours, QGroundControl's .plan, Mission Planner's .waypoints), is companion/world/load.py's.

Limits on what a document may ask for, so that a hostile or mistyped one is refused in one line instead
of exhausting memory, time or the stack later (each is checked here, at parsing; the file's own size and
kind are load.py's):
- JSON nested at most 64 deep (MAX_DEPTH);
- coordinates: |x|, |y| <= 1e6 m (MAX_COORDINATE_M, 1000 km: a local frame is flat-earth, and a
  float keeps millimetres there);
- the grid: at most 1e10 cells over the world's bounds (MAX_GRID_CELLS: a 10 km x 10 km world at
  0.5 m cells is 4e8, a 100 km x 100 km one at 1 m is 1e10); the grid itself is the planner's
  (tiled, so only what is visited costs memory);
- cell size and step at least 0.01 m; gains, distances and margins within the ranges declared on
  their fields (a gain of 1e308 overflows the potential field to NaN).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, WithJsonSchema, field_validator, model_validator

from companion.world import geodesy, geometry

MAX_DEPTH = 64  # of JSON arrays and objects; a mission needs 5
MAX_COORDINATE_M = 1e6
MAX_GRID_CELLS = 1e10
MIN_CELL_M = 0.01  # the floor of cell_size and step
MAX_ALTITUDE_M = 500.0  # above take-off: the most a mission's altitude, and each waypoint's, may ask for

# A finite float: NaN and infinities are refused with the field's JSON path.
Finite = Annotated[float, Field(allow_inf_nan=False)]
Coordinate = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_COORDINATE_M, le=MAX_COORDINATE_M)]
# A point of the mission frame, [x north, y east] metres. In a file it may also be {"lat": .., "lon": ..}
# (WGS-84 degrees) when the mission has a `home`: the loader converts it first (`_to_local`), so the model
# only ever holds metres; the schema says both.
_LATLON_SCHEMA = {"type": "object", "additionalProperties": False, "required": ["lat", "lon"],
                  "properties": {"lat": {"type": "number", "minimum": -90, "maximum": 90},
                                 "lon": {"type": "number", "minimum": -180, "maximum": 180}},
                  "description": "WGS-84 degrees, converted about the mission's home"}
Point = Annotated[tuple[Coordinate, Coordinate], WithJsonSchema({"anyOf": [
    {"type": "array", "prefixItems": [{"type": "number"}, {"type": "number"}], "minItems": 2, "maxItems": 2,
     "description": "[x north, y east], m"}, _LATLON_SCHEMA]})]


class MissionWarning(UserWarning):
    """Something a mission file asks for that the companion does differently (it says what it does instead)."""


class MissionError(Exception):
    """A mission that cannot fly: names the file, the field (JSON path) and the value."""

    def __init__(self, source: str, path: str, message: str, value: Any = None, has_value: bool = True):
        self.source, self.path, self.message, self.value = source, path, message, value
        self.has_value = has_value
        where = f"{source}: {path}" if path else source
        shown = f" (got {_show(value)})" if has_value else ""
        super().__init__(f"{where}: {message}{shown}")


def _show(value: Any) -> str:
    text = json.dumps(value) if _jsonable(value) else repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _jsonable(value: Any) -> bool:
    try:
        json.dumps(value, allow_nan=False)
        return True
    except (TypeError, ValueError):
        return False


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


MAX_OBSTACLE_SPEED_M_S = 30.0  # a moving obstacle no faster than the fastest vehicle the model allows
MOTION_TIME = ("time t = 0 is the lift-off, when the vehicle first rises 0.5 m above its take-off point (vehicle "
               "time, simulated seconds; it stands where declared until then); offline (companion plan) the vehicle "
               "stands at the start at t = 0 and step n is at n x step / max_speed")


class ObstacleMotion(_Strict):
    """How an obstacle moves (a translation, it never turns): a constant velocity, or back and forth on a path."""

    velocity: tuple[Finite, Finite] | None = Field(
        None, description="constant velocity [v north, v east], m/s (0 < speed <= 30): the obstacle stands as declared "
        f"at t = 0 and moves on for ever; {MOTION_TIME}")
    path: list[Point] | None = Field(
        None, min_length=2, description="back and forth: the obstacle's reference point (a circle's centre, a box's "
        "centre, a polygon's first point) starts at path[0], which must be where the obstacle is declared, rides the "
        "polyline to its end at `speed`, turns round and rides back, and again; [x north, y east], m; "
        f"{MOTION_TIME}")
    speed: Finite | None = Field(None, gt=0, le=MAX_OBSTACLE_SPEED_M_S,
                                 description="along the path, m/s (required with a path, not with a velocity)")

    @field_validator("velocity")
    @classmethod
    def _moves(cls, v: tuple[float, float] | None) -> tuple[float, float] | None:
        if v is not None:
            speed = math.hypot(*v)
            if speed == 0.0:
                raise ValueError("velocity is zero: leave out `motion` for an obstacle that stands still")
            if speed > MAX_OBSTACLE_SPEED_M_S:
                raise ValueError(f"velocity is {speed:g} m/s, faster than the {MAX_OBSTACLE_SPEED_M_S:g} m/s allowed")
        return v

    @field_validator("path")
    @classmethod
    def _segments(cls, path: list[Point] | None) -> list[Point] | None:
        for i, (a, b) in enumerate(zip(path or [], (path or [])[1:], strict=False)):
            if a == b:  # a segment of zero length has no direction to ride
                raise ValueError(f"points {i} and {i + 1} are the same point {list(a)}")
        return path

    @model_validator(mode="after")
    def _one_kind(self) -> ObstacleMotion:
        if (self.velocity is None) == (self.path is None):
            raise ValueError('give either "velocity": [v north, v east] or "path": [[x, y], ...] with "speed", '
                             "not both or neither")
        if self.velocity is not None and self.speed is not None:
            raise ValueError("speed goes with a path; a velocity is its own speed")
        if self.path is not None and self.speed is None:
            raise ValueError("speed: required with a path (m/s along it)")
        return self

    def to_geometry(self) -> geometry.Motion:
        if self.velocity is not None:
            return geometry.Motion(velocity=(float(self.velocity[0]), float(self.velocity[1])))
        return geometry.Motion(path=tuple((float(x), float(y)) for x, y in self.path), speed=float(self.speed))


class _ObstacleBase(_Strict):
    height: Finite | None = Field(None, description="top of the obstacle, m above take-off; none: infinitely tall")
    known: bool = Field(False, description="known before take-off (a mapped building, a no-fly zone); a moving "
                        "obstacle cannot be")
    name: str | None = Field(None, description="a name for messages and plots")
    motion: ObstacleMotion | None = Field(None, description="none: it stands still; else how it moves (translated, "
                                          "never turned)")

    @property
    def reference_point(self) -> tuple[float, float]:
        """The point a motion's path carries (the subclass's: a centre or a first point)."""
        raise NotImplementedError


class BoxObstacle(_ObstacleBase):
    type: Literal["box"]
    min: Point = Field(description="south-west corner [x north, y east], m")
    max: Point = Field(description="north-east corner [x north, y east], m")

    @model_validator(mode="after")
    def _ordered(self) -> BoxObstacle:
        for axis in (0, 1):
            if self.min[axis] >= self.max[axis]:
                raise ValueError(f"box min {list(self.min)} must be below max {list(self.max)} on both axes")
        return self

    @property
    def reference_point(self) -> tuple[float, float]:
        return (self.min[0] + self.max[0]) / 2.0, (self.min[1] + self.max[1]) / 2.0


class CircleObstacle(_ObstacleBase):
    type: Literal["circle"]
    center: Point = Field(description="[x north, y east], m")
    radius: Finite = Field(gt=0, le=MAX_COORDINATE_M, description="m")

    @property
    def reference_point(self) -> tuple[float, float]:
        return self.center


class PolygonObstacle(_ObstacleBase):
    type: Literal["polygon"]
    points: list[Point] = Field(min_length=3, description="vertices [x north, y east], m, in order")

    @field_validator("points")
    @classmethod
    def _has_area(cls, points: list[Point]) -> list[Point]:
        for i, (a, b) in enumerate(zip(points, points[1:] + points[:1], strict=True)):
            if a == b:  # a zero-length edge: its distance has no direction (a division by zero)
                raise ValueError(f"points {i} and {(i + 1) % len(points)} are the same point {list(a)}")
        if abs(geometry.polygon_area(points)) < 1e-9:
            raise ValueError("polygon has no area (its points are on one line)")
        return points

    @property
    def reference_point(self) -> tuple[float, float]:
        return self.points[0]


Obstacle = Annotated[BoxObstacle | CircleObstacle | PolygonObstacle, Field(discriminator="type")]


class FenceCircle(_Strict):
    type: Literal["circle"]
    center: Point = Field(description="[x north, y east], m")
    radius: Finite = Field(gt=0, description="m")


class FencePolygon(_Strict):
    type: Literal["polygon"]
    points: list[Point] = Field(min_length=3, description="vertices [x north, y east], m, in order")

    @field_validator("points")
    @classmethod
    def _has_area(cls, points: list[Point]) -> list[Point]:
        return PolygonObstacle._has_area(points)


Fence = Annotated[FenceCircle | FencePolygon, Field(discriminator="type")]


class World(_Strict):
    bounds: tuple[Point, Point] | None = Field(
        None, description="[[x_min, y_min], [x_max, y_max]], m: the flyable area (default: the fence's bounding box; "
        "required without a fence)")
    obstacles: list[Obstacle] = Field(default_factory=list)
    fence: Fence | None = Field(
        None, description="an inclusion geofence (a QGroundControl plan's): the vehicle stays inside it; what lies "
        "between it and the bounds is a known obstacle (a no-fly zone)")
    exclusions: list[Fence] = Field(
        default_factory=list, description="exclusion geofences (a plan's no-fly zones): the planner keeps out of each "
        "as out of a known obstacle as tall as the sky; the built-in sim's geofence is breached inside one")

    @model_validator(mode="after")
    def _bounds_from_fence(self) -> World:
        if self.bounds is not None:
            return self
        if self.fence is None:
            raise ValueError("bounds: required without a fence (give [[x_min, y_min], [x_max, y_max]] or a fence)")
        return self.model_copy(update={"bounds": fence_shape(self.fence).bbox})

    @field_validator("bounds")
    @classmethod
    def _ordered(cls, bounds: tuple[Point, Point]) -> tuple[Point, Point]:
        (x0, y0), (x1, y1) = bounds
        if x0 >= x1 or y0 >= y1:
            raise ValueError(f"bounds are inverted or empty: min {[x0, y0]} must be below max {[x1, y1]}")
        return bounds


Algorithm = Literal["hybrid", "astar", "apf", "dstar"]
ALGORITHMS: tuple[str, ...] = get_args(Algorithm)  # the command lines' --algorithm choices


class PlannerConfig(_Strict):
    algorithm: Algorithm = Field(
        "hybrid", description="hybrid (APF + local A*), astar (full map, known obstacles), apf, or dstar (D* Lite "
        "to the waypoint on the sensed map, unknown cells free, repaired when new readings block its path)"
    )
    step: Finite = Field(0.5, ge=MIN_CELL_M, le=10, description="APF step length l, m (paper: 0.5)")
    attraction_gain: Finite = Field(2.0, gt=0, le=1e3, description="k_att, the paper's gravity coefficient (paper: 2)")
    repulsion_gain: Finite = Field(
        50.0, ge=0, le=1e6, description="k_rep (not given by the paper; ours), force units m^3 per obstacle cell"
    )
    danger_distance: Finite = Field(
        3.0, gt=0, le=100, description="d_0: obstacle cells nearer than this repel, m (not given by the paper; ours)"
    )
    cell_size: Finite = Field(0.5, ge=MIN_CELL_M, le=10, description="occupancy grid cell, m")
    safety_margin: Finite = Field(1.0, ge=0, le=100, description="clearance kept beyond the vehicle radius, m "
                                  "(room for a real position controller's overshoot)")
    lookahead: Finite = Field(
        8.0, gt=0, le=1e3, description="in flight, how far ahead of the vehicle the planner commits its path, m; at "
        "least the braking distance at max_speed, after a reaction time, plus two steps (offline: one step)"
    )
    # fresh stays the default: logs recorded without this field must replay as they flew, and on u-trap the
    # repaired search (its local goal kept) switches sides once, a longer path (flight 244 m vs 214 m)
    local_replan: Literal["fresh", "repair"] = Field(
        "fresh", description="hybrid: when a new reading blocks the local path, a fresh A* from a newly picked local "
        "goal (fresh), or keep the local goal and repair a D* Lite search kept for it (repair)"
    )
    astar_margin: Finite = Field(
        10.0, gt=0, le=1e3, description="local A* window: bounding box of start and local goal grown by this, m"
    )
    vertical_margin: Finite = Field(
        2.0, ge=0, le=100, description="on each leg the planner avoids what reaches up to this far below the lowest "
        "altitude the leg flies through, m (an obstacle lower than that is flown over)")
    forget: bool = Field(
        True, description="clear a sensed cell that later readings see through (hit/miss evidence: a return seen "
        "once is gone after 2 scans that see through it, any after 6); known obstacles are never cleared. false: "
        "every return stays for good (a static world), as before"
    )


class SensorConfig(_Strict):
    range: Finite = Field(15.0, gt=0, le=600, description="maximum range, m")
    min_range: Finite = Field(0.2, ge=0, le=600, description="minimum range, m")
    sectors: int = Field(72, ge=1, le=72, description="sectors over 360 degrees (OBSTACLE_DISTANCE has 72)")
    rate_hz: Finite = Field(10.0, gt=0, le=100, description="OBSTACLE_DISTANCE rate, Hz")


class VehicleConfig(_Strict):
    radius: Finite = Field(0.5, gt=0, le=10, description="collision radius, m")
    max_speed: Finite = Field(5.0, gt=0, le=30, description="horizontal speed limit, m/s")
    max_acceleration: Finite = Field(3.0, gt=0, le=30, description="acceleration limit, m/s^2")
    max_climb_rate: Finite = Field(2.0, gt=0, le=10, description="vertical speed limit, m/s")


class LinkFaults(_Strict):
    """One direction of the link (a radio's loss, in bursts or not, and its delay), per datagram, vehicle time."""

    loss: Finite = Field(0.0, ge=0, le=1, description="probability a datagram is lost, each on its own")
    burst_enter: Finite = Field(0.0, ge=0, le=1, description="Gilbert-Elliott: probability per datagram that the "
                                "link turns bad (0: no bursts)")
    burst_exit: Finite = Field(0.5, gt=0, le=1, description="Gilbert-Elliott: probability per datagram that a bad "
                               "link recovers (mean burst 1/burst_exit datagrams)")
    burst_loss: Finite = Field(1.0, ge=0, le=1, description="probability a datagram is lost while the link is bad")
    latency: Finite = Field(0.0, ge=0, le=10, description="delay of every datagram, s of vehicle time")
    jitter: Finite = Field(0.0, ge=0, le=10, description="extra delay, uniform in [0, jitter], s (reorders)")


class FaultWindow(_Strict):
    at: Finite = Field(ge=0, description="start, s of simulated time since the sim started")
    duration: Finite = Field(gt=0, le=3600, description="s")


class PositionJump(_Strict):
    at: Finite = Field(ge=0, description="s of simulated time since the sim started")
    offset: tuple[Finite, Finite, Finite] = Field(description="[north, east, down] the position estimate jumps by, m")


class Faults(_Strict):
    """Faults the built-in sim injects (a test mission's `faults` block, or `companion sim`/`fly` flags)."""

    seed: int = Field(0, description="seed of every random draw: the same seed, the same losses and noise")
    uplink: LinkFaults = Field(default_factory=LinkFaults, description="companion -> vehicle")
    downlink: LinkFaults = Field(default_factory=LinkFaults, description="vehicle -> companion")
    blackouts: list[FaultWindow] = Field(default_factory=list, description="nothing passes either way")
    sensor_dropouts: list[FaultWindow] = Field(default_factory=list, description="no OBSTACLE_DISTANCE")
    sensor_noise: Finite = Field(0.0, ge=0, le=10, description="standard deviation added to every range, m")
    false_returns: Finite = Field(0.0, ge=0, le=1, description="probability per sector and scan of a return "
                                  "from nothing, at a uniform range")
    position_jumps: list[PositionJump] = Field(default_factory=list, description="GPS glitches: "
                                               "LOCAL_POSITION_NED (and the setpoints' frame) shift by offset")
    reboots: list[FaultWindow] = Field(default_factory=list, description="the autopilot restarts at `at`: silent "
                                       "for `duration`, then back disarmed with a new boot time")


class Home(_Strict):
    lat: Finite = Field(ge=-90, le=90, description="latitude, degrees (WGS-84)")
    lon: Finite = Field(ge=-180, le=180, description="longitude, degrees (WGS-84)")
    alt: Finite = Field(0.0, description="altitude of the mission frame's origin, m above mean sea level (what a "
                        ".plan's AMSL altitudes are taken from)")


class RallyPoint(_Strict):
    """Where a return may go instead of home (a plan's rallyPoints, a Mission Planner .rally line)."""

    at: Point = Field(description="[x north, y east], m")
    altitude: Finite = Field(gt=0, le=500, description="m above take-off (the home a plan's rally altitudes are "
                             "relative to)")


# ArduCopter's RALLY_LIMIT_KM default (AP:libraries/AP_Rally/AP_Rally.cpp var_info, 0.3 km on Copter): a rally
# point further than this from the vehicle is not used; PX4 has no limit (PX4:src/modules/navigator/rtl.cpp)
ARDUCOPTER_RALLY_LIMIT_M = 300.0


class _ItemAction(_Strict):
    """What a DO or CONDITION item of a QGC plan or Mission Planner file does once the mission reaches it
    (companion/world/items.py reads them; companion/flight/navigator.py does them)."""

    source: str = Field("", description="where the item is in its file, for messages")
    after: Finite = Field(0.0, ge=0, le=86400, description="s into the leg before it takes effect (the "
                          "CONDITION_DELAYs before it on its leg)")
    within: Finite | None = Field(None, gt=0, le=MAX_COORDINATE_M, description="takes effect only once the vehicle is "
                                  "this near the leg's waypoint, m (a CONDITION_DISTANCE before it)")


class SpeedChange(_ItemAction):
    kind: Literal["speed"]
    speed: Finite | None = Field(None, gt=0, description="the cruise speed from here on, m/s, at most "
                                 "vehicle.max_speed (DO_CHANGE_SPEED); null: vehicle.max_speed again")


class HeadingChange(_ItemAction):
    kind: Literal["heading"]
    heading: Finite = Field(description="the nose's heading, degrees clockwise from north, any turn (640 is 280) "
                            "(CONDITION_YAW), held until the next leg starts")
    relative: bool = Field(False, description="heading is a turn from the heading the vehicle has then")


class RegionOfInterest(_ItemAction):
    kind: Literal["roi"]
    at: Point | None = Field(None, description="the nose points at it from here on (DO_SET_ROI_LOCATION); null: no "
                             "more (DO_SET_ROI_NONE)")


class DeviceCommand(_ItemAction):
    kind: Literal["command"]
    command: int = Field(ge=0, le=65535, description="the MAV_CMD for the autopilot (a gripper, servo, relay, "
                         "camera, mount, parachute, ...)")
    params: list[Finite] = Field(min_length=7, max_length=7, description="its param1-7 as the file gives them")


ItemAction = Annotated[SpeedChange | HeadingChange | RegionOfInterest | DeviceCommand, Field(discriminator="kind")]


class WaypointTask(_Strict):
    """What the vehicle does on the way to one waypoint and at it."""

    source: str = Field("", description="where the waypoint is in its file, for messages")
    hold: Finite = Field(0.0, ge=0, le=86400, description="s the vehicle holds at the waypoint once there "
                         "(NAV_WAYPOINT's hold, NAV_LOITER_TIME, NAV_DELAY)")
    acceptance: Finite | None = Field(None, gt=0, le=1000, description="the waypoint is reached this near it, m, "
                                      "never nearer than the planner's own radius (NAV_WAYPOINT param2); none: the "
                                      "planner's")
    leg: list[ItemAction] = Field(default_factory=list, description="take effect in order on the way to it, from "
                                  "when the leg starts (the items between the previous waypoint and this one); "
                                  "those still waiting for a condition when it is reached are dropped")
    stop: bool = Field(False, description="the vehicle stops at it even with no hold (ArduCopter stops at a "
                       "waypoint whose next NAV item is not a waypoint or a loiter: a land, a circle, a climb); "
                       "false: flown through when it may be (Mission.flies_through)")
    land_and_take_off: Finite | None = Field(
        None, gt=0, le=500, description="land at the waypoint once reached (after its hold) and take off again to "
        "this altitude above take-off, m, then fly on (a NAV_LAND then a NAV_TAKEOFF mid-mission); none: no landing")
    reached: list[ItemAction] = Field(default_factory=list, description="take effect once it is reached (the items "
                                      "after the last waypoint)")


@dataclass(frozen=True)
class VerticalLimits:
    """How fast an autopilot climbs and descends between waypoints, m/s, and its vertical accelerations, m/s^2."""

    up_m_s: float
    down_m_s: float
    accel_up_m_s2: float
    accel_down_m_s2: float


# The autopilots' defaults. PX4: MPC_Z_VEL_MAX_UP 3, MPC_Z_VEL_MAX_DN 1.5
# (PX4:src/modules/mc_pos_control/multicopter_position_control_limits_params.c), MPC_ACC_UP_MAX 4, MPC_ACC_DOWN_MAX 3
# (PX4:src/modules/mc_pos_control/multicopter_altitude_mode_params.c). ArduCopter: WPNAV_SPEED_UP 250 cm/s,
# WPNAV_SPEED_DN 150 cm/s, WPNAV_ACCEL_Z 100 cm/s/s (AP:libraries/AC_WPNav/AC_WPNav.cpp, WPNAV_WP_SPEED_UP,
# WPNAV_WP_SPEED_DOWN, WPNAV_WP_ACCEL_Z_DEFAULT)
AUTOPILOT_VERTICAL_LIMITS = {"px4": VerticalLimits(3.0, 1.5, 4.0, 3.0), "ardupilot": VerticalLimits(2.5, 1.5, 1.0, 1.0)}


class Mission(_Strict):
    name: str = Field(min_length=1)
    description: str = Field("", description="free text, shown by plots and reports")
    home: Home | None = Field(
        None, description="where the mission frame's origin is on the map: with it every point may be given as "
        "{lat, lon} too, and the flight places the mission where it is on the map, whatever the vehicle's home")
    start: Point = Field(description="take-off point [x north, y east], m")
    waypoints: list[Point] = Field(min_length=1, description="visited in order, [x north, y east], m")
    altitude: Finite = Field(10.0, gt=0, le=500, description="flight altitude above take-off, m")
    altitudes: list[Finite] | None = Field(
        None, description="each waypoint's altitude above take-off, m, in the order of `waypoints` (none: every "
        "waypoint at `altitude`)")
    world: World
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    sensor: SensorConfig = Field(default_factory=SensorConfig)
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    faults: Faults | None = Field(None, description="faults the built-in sim injects (for tests); none by default")
    rally_points: list[RallyPoint] = Field(default_factory=list, description="where a return may go instead of "
                                           "home: the nearest one (see Mission.nearest_rally)")
    finish: Literal["hold"] | None = Field(
        None, description="how the mission's own items end it: hold (a NAV_LOITER_UNLIM last: the vehicle holds "
        "there for good, and the companion ends handing it the autopilot's hold); none: as `fly --on-finish` says "
        "(it lands by default). An --on-finish given on the command line wins")
    tasks: list[WaypointTask] | None = Field(
        None, description="what the vehicle does on the way to and at each waypoint, in the order of `waypoints` "
        "(holds, speed and heading changes, commands for the autopilot: a QGC plan's or Mission Planner file's items); "
        "none: it flies through each")

    @model_validator(mode="after")
    def _a_task_per_waypoint(self) -> Mission:
        if self.tasks is not None and len(self.tasks) != len(self.waypoints):
            raise ValueError(f"tasks: {len(self.tasks)} given for {len(self.waypoints)} waypoints (one each)")
        return self

    def task(self, waypoint: int) -> WaypointTask:
        """What the vehicle does on the way to waypoint `waypoint` (0-based) and at it."""
        return self.tasks[waypoint] if self.tasks is not None and waypoint < len(self.tasks) else WaypointTask()

    def flies_through(self, k: int) -> bool:
        """Whether waypoint k is flown through without a stop, the next leg started inside its acceptance radius
        with the speed carried round the turn: every waypoint but the last, unless its task holds there or asks
        for a stop, or the altitude changes into it or out of it (each leg is planned on what reaches its own
        altitude band, so the vehicle is at k's altitude before the next leg's map applies). As the autopilots
        do: ArduCopter flies through a waypoint with no hold whose next NAV item is a waypoint, a spline or a
        loiter (AP:ArduCopter/mode_auto.cpp set_next_wp; AP:libraries/AC_WPNav/AC_WPNav.cpp, the fast
        waypoint), PX4 switches to the next item inside the acceptance radius
        (PX4:src/modules/navigator/mission_block.cpp is_mission_item_reached_or_completed)."""
        if not 0 <= k < len(self.waypoints) - 1:
            return False
        task = self.task(k)
        if task.hold > 0 or task.stop or task.land_and_take_off is not None:
            return False
        before = float(self.altitude) if k == 0 else self.altitude_of(k - 1)
        return before == self.altitude_of(k) == self.altitude_of(k + 1)

    def altitude_of(self, i: int) -> float:
        """Waypoint i's altitude above take-off, m (`altitude` for every one without `altitudes`; an index past
        the last waypoint, a return added in flight, keeps the last one's)."""
        if self.altitudes is None:
            return float(self.altitude)
        return float(self.altitudes[min(i, len(self.altitudes) - 1)])

    def leg_band(self, i: int) -> tuple[float, float]:
        """The altitudes the vehicle flies through on the leg to waypoint i, m (low, high): from the one before
        (the take-off altitude `altitude` for the first leg) to waypoint i's."""
        before = float(self.altitude) if i == 0 else self.altitude_of(i - 1)
        if i > 0 and (relaunch := self.task(i - 1).land_and_take_off) is not None:
            before = float(relaunch)  # landed at the waypoint before: the leg starts at the take-off's altitude
        return min(before, self.altitude_of(i)), max(before, self.altitude_of(i))

    def vertical_limits(self, autopilot: str) -> VerticalLimits:
        """The vertical limits a leg climbs and descends with on this autopilot ('px4' or 'ardupilot'; another
        gets PX4's): its defaults (AUTOPILOT_VERTICAL_LIMITS), no speed above the mission's max_climb_rate (the
        built-in sim's parameters default to the same)."""
        d = AUTOPILOT_VERTICAL_LIMITS.get(autopilot, AUTOPILOT_VERTICAL_LIMITS["px4"])
        v = self.vehicle.max_climb_rate
        return VerticalLimits(min(v, d.up_m_s), min(v, d.down_m_s), d.accel_up_m_s2, d.accel_down_m_s2)

    @property
    def inflation_m(self) -> float:
        """How far the planner keeps the vehicle's centre from an obstacle: radius + margin."""
        return self.vehicle.radius + self.planner.safety_margin

    def all_shapes(self) -> list[geometry.Shape]:
        """Every obstacle as a geometry shape, whatever its height (the sim's true world); after the mission's
        obstacles, in order, the exclusion zones and then the area outside the fence (known, infinitely tall)."""
        shapes = [to_shape(o, i) for i, o in enumerate(self.world.obstacles)]
        shapes += [exclusion_shape(z, k) for k, z in enumerate(self.world.exclusions)]
        if self.world.fence is not None:
            shapes.append(outside_fence(self.world.fence, self.world.bounds))
        return shapes

    def _fence_count(self) -> int:
        """How many of all_shapes() are geofences (the last ones): the exclusion zones and the outside."""
        return len(self.world.exclusions) + (self.world.fence is not None)

    def known_flags(self) -> list[bool]:
        """For each of all_shapes(), in order: known before take-off (the fences always are)."""
        return [o.known for o in self.world.obstacles] + [True] * self._fence_count()

    def motions(self) -> list[geometry.Motion | None]:
        """For each of all_shapes(), in order: how it moves (None: it stands still, as the fences do)."""
        return [o.motion.to_geometry() if o.motion else None for o in self.world.obstacles] + \
            [None] * self._fence_count()

    def shapes(self, known_only: bool = False, band: tuple[float, float] | None = None) -> list[geometry.Shape]:
        """The obstacles that stand still and reach the altitude band a leg flies through (all, or only the known
        ones): the planner's map of that leg. An obstacle counts when its top is at least the band's low edge less
        the planner's vertical_margin (band, m above take-off, (low, high): `leg_band(i)`; none: `altitude`, the
        only band of a one-altitude mission). The moving ones are `moving_shapes()`; `scene()` has both."""
        floor_m = (float(self.altitude) if band is None else band[0]) - self.planner.vertical_margin
        known = [k or not known_only for k in self.known_flags()]
        return [s for s, k, m in zip(self.all_shapes(), known, self.motions(), strict=True)
                if k and m is None and s in geometry.standing_at([s], floor_m)]

    def moving_shapes(self, any_height: bool = False) -> list[geometry.MovingShape]:
        """The moving obstacles (never known before take-off), each where it stands at t = 0, with its motion;
        those reaching the flight altitude, or all of them with any_height."""
        return [geometry.MovingShape(s, m) for s, m in zip(self.all_shapes(), self.motions(), strict=True)
                if m is not None and (any_height or s in geometry.standing_at([s], self.altitude))]

    def scene(self, any_height: bool = False, fences: bool = True, altitude_m: float | None = None) -> geometry.Scene:
        """The true world at any time: the obstacles reaching altitude_m (none: the take-off altitude `altitude`;
        every one with any_height, as the sim needs: its vehicle climbs past the low ones), the moving ones where
        they are at t. Without fences, only what is physically there: the geofences are no walls (the sim checks
        them as a fence, `geofence_breach`)."""
        count = None if fences else len(self.world.obstacles)  # the fences are the last of all_shapes()
        pairs = list(zip(self.all_shapes(), self.motions(), strict=True))[:count]
        at = float(self.altitude) if altitude_m is None else altitude_m
        reaching = [any_height or s in geometry.standing_at([s], at) for s, _ in pairs]
        standing = [s for (s, m), r in zip(pairs, reaching, strict=True) if m is None and r]
        moving = [geometry.MovingShape(s, m) for (s, m), r in zip(pairs, reaching, strict=True) if m is not None and r]
        return geometry.Scene(standing, moving)

    def geofence_breach(self, point: tuple[float, float], margin_m: float = 0.0) -> str | None:
        """Why a point of the mission frame breaches the geofence by more than margin_m, or None: outside the
        inclusion fence (without one, the world bounds, which `convert` writes as a plan's inclusion polygon) or
        inside an exclusion zone. The autopilots' test, at margin 0: ArduPilot breaches outside any inclusion
        area or inside any exclusion (AP:libraries/AC_Fence/AC_PolyFence_loader.cpp:breached), PX4 passes inside
        every inclusion and outside every exclusion (PX4:src/modules/navigator/geofence.cpp:
        checkPointAgainstPolygonCircle)."""
        x, y = float(point[0]), float(point[1])
        inclusion, what, exclusions = self._geofence
        if (d := inclusion.distance((x, y))) > margin_m:
            return f"x={x:.6g} y={y:.6g} is {d:.2f} m outside the geofence ({what})"
        for k, (zone, shape) in enumerate(zip(self.world.exclusions, exclusions, strict=True)):
            if (d := shape.distance((x, y))) < -margin_m:
                return f"x={x:.6g} y={y:.6g} is {-d:.2f} m inside exclusion zone {k} ({zone.type})"
        return None

    def geofence_slack_m(self, point: tuple[float, float], margin_m: float = 0.0) -> float:
        """How far a point of the mission frame can move, any way, before it breaches the geofence by more than
        margin_m (negative: it does now). Distances to shapes change no faster than the point moves, so a
        test at 400 Hz can skip the tests within this distance of the last one and miss no breach."""
        inclusion, _, exclusions = self._geofence
        slack = margin_m - inclusion.distance(point)
        for shape in exclusions:
            slack = min(slack, shape.distance(point) + margin_m)
        return slack

    @property
    def _geofence(self) -> tuple[geometry.Shape, str, list[geometry.Shape]]:
        """The inclusion fence's shape and name, and the exclusion zones' shapes, built once for this world: the
        sim tests its vehicle against them at every physics step (400 Hz), and a polygon costs ~25 us to build,
        five times its distance test (paper-fig6 at --speedup max flew at 16x with them built per test, 21x
        before fences). Kept beside the world they were built from, so a copy with another world (model_copy
        copies the instance's dict) builds its own."""
        cached = self.__dict__.get("_geofence_of")
        if cached is not None and cached[0] is self.world:
            return cached[1]
        if self.world.fence is not None:
            inclusion, what = fence_shape(self.world.fence), f"the fence {self.world.fence.type}"
        else:
            (x0, y0), (x1, y1) = self.world.bounds
            inclusion, what = geometry.Polygon(((x0, y0), (x1, y0), (x1, y1), (x0, y1)), "the bounds"), \
                f"the world bounds {[[x0, y0], [x1, y1]]}"
        built = inclusion, what, [fence_shape(zone) for zone in self.world.exclusions]
        self.__dict__["_geofence_of"] = (self.world, built)  # as functools.cached_property keeps its value
        return built

    def nearest_rally(self, point: tuple[float, float], limit_m: float = math.inf,
                      home_too: bool = True) -> RallyPoint | None:
        """The rally point a return from `point` goes to, None for home (the start), as ArduPilot's RTL picks it
        (AP:libraries/AP_Rally/AP_Rally.cpp:calc_best_rally_or_home_location, find_nearest_rally_point): the
        nearest rally point inside the geofence (AP:ArduCopter/AP_Rally.cpp:is_valid), if it is within limit_m
        (RALLY_LIMIT_KM: ARDUCOPTER_RALLY_LIMIT_M on ArduCopter, none on PX4) and, with home_too (RALLY_INCL_HOME
        1, the default; PX4 RTL_TYPE 0 likewise), nearer than home."""
        valid = [r for r in self.rally_points if self.geofence_breach(r.at) is None]
        if not valid:
            return None
        best = min(valid, key=lambda r: math.dist(point, r.at))
        distance_m = math.dist(point, best.at)
        if distance_m > limit_m or (home_too and distance_m >= math.dist(point, self.start)):
            return None
        return best

    @property
    def has_moving(self) -> bool:
        return any(o.motion is not None for o in self.world.obstacles)

    def with_known_map(self) -> Mission:
        """The same mission with every standing obstacle known before take-off (--known-map); a moving one stays
        unknown (a map holds it where it was, not where it is)."""
        world = self.world.model_copy(update={"obstacles": [o.model_copy(update={"known": o.motion is None})
                                                            for o in self.world.obstacles]})
        return self.model_copy(update={"world": world})

    def with_algorithm(self, algorithm: str) -> Mission:
        return self.model_copy(update={"planner": self.planner.model_copy(update={"algorithm": algorithm})})


FENCE_NAME = "outside the fence"
FENCE_SAGITTA_M = 0.1  # a circular fence is drawn as the polygon inside it that cuts no deeper than this


def fence_shape(fence: FenceCircle | FencePolygon, name: str = "the fence") -> geometry.Shape:
    if isinstance(fence, FenceCircle):
        return geometry.Circle(fence.center, fence.radius, name)
    return geometry.Polygon(tuple(fence.points), name)


def exclusion_shape(zone: FenceCircle | FencePolygon, index: int) -> geometry.Shape:
    """An exclusion zone as the planner's known obstacle, as tall as the sky."""
    return fence_shape(zone, f"exclusion zone {index} ({zone.type})")


def outside_fence(fence: FenceCircle | FencePolygon, bounds: tuple[Point, Point]) -> geometry.Polygon:
    """The area between the bounds and the fence, as one polygon: the bounds' outline, then the fence's
    joined to it by a cut from its northernmost vertex (there and back, so the even-odd rule the shapes use
    sees the fence as a hole). Points inside the fence are nearer its edge than any other, so distances
    from the flyable area are right. A circle becomes the polygon inscribed in it (flyable area the smaller)."""
    if isinstance(fence, FenceCircle):
        (cx, cy), r = fence.center, fence.radius
        n = min(720, max(16, math.ceil(math.pi / math.acos(max(1.0 - FENCE_SAGITTA_M / r, -1.0)))))
        ring = [(cx + r * math.cos(2 * math.pi * k / n), cy + r * math.sin(2 * math.pi * k / n)) for k in range(n)]
    else:
        ring = [(float(x), float(y)) for x, y in fence.points]
    k = max(range(len(ring)), key=lambda i: ring[i][0])
    ring = ring[k:] + ring[:k]  # from the northernmost vertex
    (x0, y0), (x1, y1) = bounds
    v = ring[0]
    cut = (x1, v[1])  # straight north of it, on the bounds' northern edge
    outline = [v, cut, (x1, y1), (x0, y1), (x0, y0), (x1, y0), cut, v, *ring[1:]]
    points = [p for i, p in enumerate(outline) if p != outline[i - 1]]  # no edge of zero length
    return geometry.Polygon(tuple(points), FENCE_NAME)


def to_shape(obstacle: Obstacle, index: int) -> geometry.Shape:
    label = obstacle.name or f"obstacle {index} ({obstacle.type})"
    if isinstance(obstacle, CircleObstacle):
        return geometry.Circle(obstacle.center, obstacle.radius, label, obstacle.height)
    if isinstance(obstacle, BoxObstacle):
        (x0, y0), (x1, y1) = obstacle.min, obstacle.max
        return geometry.Polygon(((x0, y0), (x1, y0), (x1, y1), (x0, y1)), label, obstacle.height)
    return geometry.Polygon(tuple(obstacle.points), label, obstacle.height)


def _json_path(loc: tuple[Any, ...]) -> str:
    path = "$"
    for part in loc:
        if isinstance(part, int):
            path += f"[{part}]"
        elif part in ("box", "circle", "polygon"):  # pydantic's discriminator tag, not a JSON key
            continue
        else:
            path += f".{part}"
    return path


def _first_error(source: str, err: ValidationError, loc: tuple[Any, ...] = ()) -> MissionError:
    e = err.errors(include_url=False)[0]
    message = e["msg"].removeprefix("Value error, ")
    if e["type"] == "missing":
        return MissionError(source, _json_path(loc + e["loc"]), "required field is missing", has_value=False)
    if e["type"] == "extra_forbidden":
        message = "unknown field (check its spelling)"
    if e["type"] == "union_tag_invalid":
        message = "unknown obstacle type; expected 'box', 'circle' or 'polygon'"
    return MissionError(source, _json_path(loc + e["loc"]), message, e.get("input"))


def _check_size(source: str, mission: Mission) -> None:
    """A world the grid can cover: at most MAX_GRID_CELLS cells of cell_size over the bounds."""
    (x0, y0), (x1, y1) = mission.world.bounds
    c = mission.planner.cell_size
    cells = ((x1 - x0) / c) * ((y1 - y0) / c)
    if cells > MAX_GRID_CELLS:
        raise MissionError(source, "$.world.bounds",
                           f"a world of {x1 - x0:g} m x {y1 - y0:g} m at cell_size {c:g} m is {cells:.3g} grid cells, "
                           f"more than the {MAX_GRID_CELLS:.0e} allowed (10 km x 10 km at 0.5 m is 4e8)",
                           [[x0, y0], [x1, y1]])


def _check_altitudes(source: str, mission: Mission) -> None:
    """One altitude per waypoint, each above take-off and at most MAX_ALTITUDE_M (as `altitude` is)."""
    if mission.altitudes is None:
        return
    if len(mission.altitudes) != len(mission.waypoints):
        raise MissionError(source, "$.altitudes", f"{len(mission.altitudes)} altitudes for {len(mission.waypoints)} "
                           "waypoints: give one for each waypoint, in the order of `waypoints`", mission.altitudes)
    for i, alt in enumerate(mission.altitudes):
        if not 0.0 < alt <= MAX_ALTITUDE_M:
            raise MissionError(source, f"$.altitudes[{i}]", f"a waypoint's altitude must be above take-off and at most "
                               f"{MAX_ALTITUDE_M:g} m", alt)


def _check_motion(source: str, mission: Mission) -> None:
    """A moving obstacle is not known before take-off, and its path starts where it is declared."""
    for i, o in enumerate(mission.world.obstacles):
        if o.motion is None:
            continue
        path = f"$.world.obstacles[{i}]"
        if o.known:
            raise MissionError(source, f"{path}.known", "a moving obstacle cannot be known before take-off (a map "
                               "holds it where it was, not where it is)", True)
        if o.motion.path is not None:
            (px, py), (rx, ry) = o.motion.path[0], o.reference_point
            if math.hypot(px - rx, py - ry) > 1e-6:
                what = {"circle": "its centre", "box": "its centre", "polygon": "its first point"}[o.type]
                raise MissionError(source, f"{path}.motion.path[0]", f"a path starts at the obstacle's reference "
                                   f"point, {what} [{rx:g}, {ry:g}]", [px, py])


def _check_placement(source: str, mission: Mission) -> None:
    """Start, waypoints and rally points inside the bounds and outside every inflated obstacle that reaches their
    altitude (less the planner's vertical_margin: `shapes`). A waypoint ends one leg and starts the next, so the
    lower of the two legs' bands counts (one over a roof, followed by a descent below it, would start that leg
    inside the building's inflated area); the start, the first leg's.

    The first offending point in file order is reported (the start, then each waypoint), and for it the
    first obstacle in file order. Each point asks only the obstacles near it (geometry.ShapeIndex, a bucket
    grid over their boxes), so 10,000 waypoints among 10,000 obstacles take about a second, not the
    W x O distance queries (minutes) of asking every obstacle for every point.
    """
    (x0, y0), (x1, y1) = mission.world.bounds
    infl = mission.inflation_m
    for moving in mission.moving_shapes():  # a waypoint may lie on a moving obstacle's way (it passes), the start not
        shape = moving.at(0.0)
        if (d := shape.distance(mission.start)) < infl:
            raise MissionError(source, "$.start", f"point is {max(d, 0.0):.2f} m from {shape.name} where it is at "
                               f"t = 0, inside its inflated area (vehicle radius + safety margin = {infl:.2f} m)",
                               list(mission.start))
    indexes: dict[float, geometry.ShapeIndex] = {}  # by altitude: a waypoint is checked at its own

    def index(altitude_m: float) -> geometry.ShapeIndex:
        if altitude_m not in indexes:
            indexes[altitude_m] = geometry.ShapeIndex(mission.shapes(band=(altitude_m, altitude_m)))
        return indexes[altitude_m]

    def lowest(i: int) -> float:  # the lowest altitude the legs to and from waypoint i fly through
        return min(mission.leg_band(k)[0] for k in (i, i + 1) if k < len(mission.waypoints))

    rally = [(f"$.rally_points[{k}].at", r.at, float(r.altitude)) for k, r in enumerate(mission.rally_points)]
    for path, p, alt in [("$.start", mission.start, mission.leg_band(0)[0]),
                         *((f"$.waypoints[{i}]", w, lowest(i)) for i, w in enumerate(mission.waypoints)),
                         *rally]:
        if not (x0 <= p[0] <= x1 and y0 <= p[1] <= y1):
            raise MissionError(source, path, f"point is outside the world bounds {[[x0, y0], [x1, y1]]}", list(p))
        for shape in index(alt).near(p, infl):
            d = shape.distance(p)
            if d < infl:
                raise MissionError(
                    source, path,
                    f"point is {max(d, 0.0):.2f} m from {shape.name}, inside its inflated area "
                    f"(vehicle radius + safety margin = {infl:.2f} m)"
                    + ("" if mission.altitudes is None else f" on a leg that flies down to {alt:g} m"), list(p))


MAX_FROM_HOME_M = 20_000.0  # one flat mission frame: PX4's projection is exact from home, the planner's map is not


def _to_local(data: Any, source: str) -> Any:
    """The document with every {lat, lon} point replaced by [x north, y east] metres about its `home`.

    PX4's projection (companion/world/geodesy.py), so the mission frame is the vehicle's local frame shifted
    to home. Raises MissionError naming the point's JSON path."""
    if not isinstance(data, dict) or "home" not in data:
        ref = None
    else:
        try:
            home = Home.model_validate(data["home"])
        except ValidationError as err:
            raise _first_error(source, err, ("home",)) from None
        ref = geodesy.Reference(home.lat, home.lon)

    def walk(node: Any, path: str) -> Any:
        if isinstance(node, dict):
            if node and set(node) <= {"lat", "lon"} and path != "$.home":
                return list(point(node, path))
            return {k: v if path == "$" and k == "home" else walk(v, f"{path}.{k}") for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v, f"{path}[{i}]") for i, v in enumerate(node)]
        return node

    def point(node: dict[str, Any], path: str) -> tuple[float, float]:
        lat, lon = node.get("lat"), node.get("lon")
        for name, value, limit in (("lat", lat, 90.0), ("lon", lon, 180.0)):
            if name not in node:
                raise MissionError(source, f"{path}.{name}", "required field is missing", has_value=False)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not -limit <= value <= limit:
                raise MissionError(source, f"{path}.{name}", f"must be a number of degrees in [{-limit:g}, {limit:g}]",
                                   value)
        if ref is None:
            raise MissionError(source, path, 'a {lat, lon} point needs the mission\'s home ("home": {"lat": .., '
                               '"lon": .., "alt": ..}), the origin it is converted about', node)
        x, y = ref.project(lat, lon)
        if math.hypot(x, y) > MAX_FROM_HOME_M:
            raise MissionError(source, path, f"point is {math.hypot(x, y) / 1e3:.1f} km from home; one mission "
                               f"stays within {MAX_FROM_HOME_M / 1e3:g} km of it", node)
        return x, y

    return walk(data, "$")


def parse_mission(data: Any, source: str = "<mission>") -> Mission:
    """Validate a decoded JSON document; raises MissionError on the first problem."""
    if (depth := _depth(data)) > MAX_DEPTH:  # first: the conversion below walks the document recursively
        raise MissionError(source, "", f"JSON nested {depth} deep, more than the {MAX_DEPTH} allowed", has_value=False)
    data = _to_local(data, source)
    try:
        mission = Mission.model_validate(data)
    except ValidationError as err:
        raise _first_error(source, err) from None
    _check_size(source, mission)
    _check_altitudes(source, mission)
    _check_motion(source, mission)
    _check_placement(source, mission)
    return mission


def _depth(data: Any) -> int:
    """How deep arrays and objects nest (iterative: a document nested 100,000 deep must not overflow the stack);
    stops counting a little past MAX_DEPTH."""
    deepest, stack = 0, [(data, 1)]
    while stack:
        item, d = stack.pop()
        if isinstance(item, dict):
            item = list(item.values())
        if isinstance(item, list):
            deepest = max(deepest, d)
            if d > MAX_DEPTH:
                return d
            stack.extend((x, d + 1) for x in item if isinstance(x, (list, dict)))
    return deepest


def json_schema() -> dict[str, Any]:
    """The JSON Schema of a mission file, generated from the model the loader uses."""
    schema = Mission.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = "https://github.com/companion/companion/missions/schema/mission.schema.json"
    return schema


def tunables_table() -> str:
    """A Markdown table of every optional mission field, its default and meaning
    (`companion schema --table`, in docs/missions.md)."""
    rows = ["| field | default | meaning |", "|---|---|---|"]
    sections = [("", Mission), ("planner.", PlannerConfig), ("sensor.", SensorConfig), ("vehicle.", VehicleConfig)]
    for prefix, model in sections:
        for name, f in model.model_fields.items():
            data = ("planner", "sensor", "vehicle", "faults", "rally_points", "tasks")  # sections and data, no tunables
            if f.is_required() or name in data or prefix == "" and name == "name":
                continue
            default = f.get_default(call_default_factory=True)
            rows.append(f"| `{prefix}{name}` | `{json.dumps(default)}` | {f.description or ''} |")
    return "\n".join(rows) + "\n"


def mission_dict(mission: Mission) -> dict[str, Any]:
    return mission.model_dump(mode="json", exclude_none=True)

