"""Mission items: what each MAV_CMD of a QGroundControl plan or a Mission Planner file means, and the route it makes.

A file's simple items (`Item`, their MISSION_ITEM fields) become our mission document's route (`route`): the
waypoints as {lat, lon}, each waypoint's altitude above home (`altitudes`), and what the vehicle does on the
way to and at each waypoint (`tasks`: companion/world/mission.py's `WaypointTask`, flown by
companion/flight/navigator.py). The companion flies its own path round obstacles in offboard, so it does with
each item what the autopilot's own mission would, in the multicopter's terms, as PX4 and ArduCopter read it:
PX4:src/modules/mavlink/mavlink_mission.cpp (parse_mavlink_mission_item: what each param is) and
src/modules/navigator/mission_block.cpp (is_mission_item_reached_or_completed: holds and delays); ArduCopter:
ArduCopter/mode_auto.cpp (do_nav_wp, do_loiter_time, do_circle, do_nav_delay, do_yaw, do_change_speed, do_roi)
and libraries/AP_Mission/AP_Mission.cpp (the DO and CONDITION items between two NAV items run once the first
is done, in order, a condition holding back those after it; DO_JUMP's repeat count). The table of every item,
its source and what the companion does is in docs/missions.md.

Conventions both autopilots share, and ArduPilot's own (AP:ArduCopter/mode_auto.cpp, loc_from_cmd):
- latitude and longitude 0 (a plan's null) mean "here": where the vehicle is when the item starts, the previous
  waypoint (the start before any);
- an altitude of 0 (or null) means "keep the altitude": the previous waypoint's (the take-off's before any);
- frames: MAV_FRAME_GLOBAL (0, 5) is AMSL, taken about home's altitude; GLOBAL_RELATIVE_ALT (3, 6) is above
  home; GLOBAL_TERRAIN_ALT (10, 11) is refused: without terrain data the companion cannot hold a height above
  terrain, and flying it as relative could fly into a hillside.
Anything the companion does not fly is refused in one line naming the item, where it is and what to do instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.world import geodesy
from companion.world.mission import MissionError

C = mavlink  # MAV_CMD_* and MAV_FRAME_* by their pymavlink names
AMSL_FRAMES = (C.MAV_FRAME_GLOBAL, C.MAV_FRAME_GLOBAL_INT)
RELATIVE_FRAMES = (C.MAV_FRAME_GLOBAL_RELATIVE_ALT, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
TERRAIN_FRAMES = (C.MAV_FRAME_GLOBAL_TERRAIN_ALT, C.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)

MAX_WAYPOINTS = 10_000  # what a file may unroll to (DO_JUMP, NAV_LOITER_TURNS): the model's 10,000-waypoint missions
MAX_ITEMS_RUN = 100_000  # items read while unrolling jumps: a jump loop with no waypoint in it stops here
# a NAV_LOITER_TURNS circle is flown as chords a little longer than the speed profile's CORNER_WINDOW_M (1.5 m,
# companion/planner/profile.py), over which it measures a turn: so that each window holds one vertex, whose turn
# (chord / radius) gives the profile's corner radius close to the circle's (1.5 / 1.65 of it), and the vehicle
# goes round at about the speed the radius allows, sqrt(a r), a the profile's share of vehicle.max_acceleration.
# Shorter chords put two vertices in a window (half the radius: slower); longer ones, one sharper vertex
CIRCLE_CHORD_M = 1.65
CIRCLE_CHORDS = (8, 720)  # chords per turn, at least and at most
SAME_POINT_M = 0.01

# The items that only make the autopilot act (a gripper, a camera, ...): recorded with their parameters as a
# command for the autopilot when the mission reaches them (AP:ArduCopter/mode_auto.cpp start_command's DO block;
# PX4:src/modules/navigator/mission_block.cpp issue_command)
DEVICE_COMMANDS = frozenset((
    C.MAV_CMD_DO_GRIPPER, C.MAV_CMD_DO_WINCH, C.MAV_CMD_DO_SET_SERVO, C.MAV_CMD_DO_REPEAT_SERVO,
    C.MAV_CMD_DO_SET_RELAY, C.MAV_CMD_DO_REPEAT_RELAY, C.MAV_CMD_DO_DIGICAM_CONTROL, C.MAV_CMD_DO_DIGICAM_CONFIGURE,
    C.MAV_CMD_DO_MOUNT_CONTROL, C.MAV_CMD_DO_MOUNT_CONFIGURE, C.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
    C.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, C.MAV_CMD_DO_PARACHUTE, C.MAV_CMD_DO_AUX_FUNCTION,
    C.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, C.MAV_CMD_DO_SET_ACTUATOR, C.MAV_CMD_IMAGE_START_CAPTURE,
    C.MAV_CMD_IMAGE_STOP_CAPTURE, C.MAV_CMD_VIDEO_START_CAPTURE, C.MAV_CMD_VIDEO_STOP_CAPTURE,
    C.MAV_CMD_DO_CONTROL_VIDEO, C.MAV_CMD_DO_TRIGGER_CONTROL, C.MAV_CMD_SET_CAMERA_MODE, C.MAV_CMD_SET_CAMERA_ZOOM,
    C.MAV_CMD_SET_CAMERA_FOCUS, C.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, C.MAV_CMD_DO_FENCE_ENABLE,
    C.MAV_CMD_DO_SPRAYER, C.MAV_CMD_DO_SEND_SCRIPT_MESSAGE,
))
# where the vehicle goes next (each a waypoint of ours); the rest change nothing of the route
POSITIONAL = frozenset((C.MAV_CMD_NAV_WAYPOINT, C.MAV_CMD_NAV_SPLINE_WAYPOINT, C.MAV_CMD_NAV_LOITER_UNLIM,
                        C.MAV_CMD_NAV_LOITER_TIME, C.MAV_CMD_NAV_LOITER_TURNS, C.MAV_CMD_NAV_LOITER_TO_ALT,
                        C.MAV_CMD_NAV_TAKEOFF, C.MAV_CMD_NAV_LAND))
FLOWN = "NAV_WAYPOINT, NAV_SPLINE_WAYPOINT, the NAV_LOITERs, NAV_DELAY, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH, "\
    "CONDITION_DELAY/DISTANCE/YAW, DO_SET_ROI, DO_CHANGE_SPEED, DO_JUMP and the device DO items"


def command_name(command: int) -> str:
    """MAV_CMD_NAV_LOITER_TIME (19): the name pymavlink gives the number, or MAV_CMD 99999 for one it does not."""
    known = mavlink.enums["MAV_CMD"].get(command)
    if known is None or known.name.endswith("_ENUM_END"):
        return f"MAV_CMD {command}"
    return f"{known.name} ({command})"


@dataclass(frozen=True)
class Item:
    """One simple mission item: where it is in its file, and its MISSION_ITEM fields."""

    path: str  # "$.mission.items[3]" or "line 4"
    text: bool  # from a .waypoints file: fields are columns, not JSON keys
    command: int
    frame: int
    params: tuple[float | None, ...]  # param1-4, x (lat), y (lon), z (alt); None where the file has null
    seq: int | None = None  # what a DO_JUMP names it by: a plan's doJumpId, a .waypoints line's INDEX

    def at(self, what: str) -> str:
        if self.text:
            return f"{self.path} column {dict(frame=3, command=4, params=5, lat=9, alt=11)[what]} ({what})"
        return self.path + {"frame": ".frame", "command": ".command", "params": ".params",
                            "lat": ".params[4]", "alt": ".params[6]"}[what]

    @property
    def has_position(self) -> bool:
        """Latitude and longitude given (0, 0 and null are "here", as ArduPilot's loc_from_cmd reads them)."""
        lat, lon = self.params[4], self.params[5]
        return lat is not None and lon is not None and (lat != 0 or lon != 0)

    def param(self, k: int) -> float:
        """param k+1, 0 where the file has null."""
        return self.params[k] or 0.0


@dataclass
class Route:
    """What a file's items make: our document's waypoints, their altitudes and tasks, and what was said."""

    waypoints: list[dict[str, float]] = field(default_factory=list)  # {lat, lon}
    altitudes: list[float] = field(default_factory=list)  # m above home, one per waypoint
    tasks: list[dict[str, Any]] = field(default_factory=list)  # WaypointTask documents, one per waypoint
    sources: list[Item] = field(default_factory=list)  # the item each waypoint came from
    takeoff: tuple[float, Item] | None = None  # the take-off's altitude above home, and its item
    notes: list[str] = field(default_factory=list)
    ended: Item | None = None  # the NAV_LAND, NAV_RETURN_TO_LAUNCH or NAV_LOITER_UNLIM the mission ends with

    def has_tasks(self) -> bool:
        return any(t.get("hold") or t.get("acceptance") or t.get("land_and_take_off") or t["leg"] or t["reached"]
                   for t in self.tasks)


class _Reader:
    """Reads items in order as the autopilot runs them (DO_JUMP followed), building the route."""

    def __init__(self, home: dict[str, float], source: str):
        self.home, self.source = home, source
        self.ref = geodesy.Reference(home["lat"], home["lon"])
        self.route = Route()
        self.leg: list[dict[str, Any]] = []  # the DO and CONDITION items read since the last waypoint
        self.after_s = 0.0  # CONDITION_DELAYs read since the last waypoint: they hold back what follows
        self.within_m: float | None = None  # a CONDITION_DISTANCE read since the last waypoint
        self.spline_said = False
        self.yaw_said = False

    # -- where and how high ---------------------------------------------------------------------------

    def here(self) -> dict[str, float]:
        """Where the vehicle is when an item starts: the last waypoint, or the start (home) before any."""
        r = self.route
        return dict(r.waypoints[-1]) if r.waypoints else {"lat": self.home["lat"], "lon": self.home["lon"]}

    def position(self, item: Item) -> dict[str, float]:
        if not item.has_position:
            return self.here()
        lat, lon = item.params[4], item.params[5]
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise MissionError(self.source, item.at("lat"), "latitude must be in [-90, 90] and longitude in "
                               "[-180, 180]", [lat, lon])
        return {"lat": lat, "lon": lon}

    def altitude(self, item: Item) -> float:
        """The item's altitude above home; 0 or null keeps the previous (AP:ArduCopter/mode_auto.cpp, loc_from_cmd)."""
        self.check_frame(item)
        z = item.params[6]
        if not z:
            r = self.route
            if r.altitudes:
                return r.altitudes[-1]
            if r.takeoff is not None:
                return r.takeoff[0]
            raise MissionError(self.source, item.at("alt"), f"{command_name(item.command)} has no altitude (0 "
                               "keeps the previous one, and there is none): give it one, or give the take-off one",
                               z)
        return z - self.home["alt"] if item.frame in AMSL_FRAMES else z

    def check_frame(self, item: Item) -> None:
        if item.frame in TERRAIN_FRAMES:
            raise MissionError(self.source, item.at("frame"), "altitude above terrain (MAV_FRAME_GLOBAL_TERRAIN_ALT) "
                               "is not supported: the companion has no terrain data; give the item a relative "
                               "or AMSL altitude", item.frame)
        if item.frame not in AMSL_FRAMES + RELATIVE_FRAMES:
            raise MissionError(self.source, item.at("frame"), "must be MAV_FRAME_GLOBAL (0) or "
                               "MAV_FRAME_GLOBAL_RELATIVE_ALT (3) (or their _INT forms, 5 and 6)", item.frame)

    # -- what the route gains -------------------------------------------------------------------------

    def waypoint(self, point: dict[str, float], altitude_m: float, item: Item, hold_s: float = 0.0,
                 acceptance_m: float | None = None) -> None:
        r = self.route
        if len(r.waypoints) >= MAX_WAYPOINTS:
            raise MissionError(self.source, item.path, f"the mission unrolls to more than {MAX_WAYPOINTS:,} "
                               "waypoints (its jumps and circles): repeat fewer times", has_value=False)
        task: dict[str, Any] = {"source": item.path, "leg": self.leg, "reached": []}
        if hold_s:
            task["hold"] = hold_s
        if acceptance_m:
            task["acceptance"] = acceptance_m
        r.waypoints.append(point)
        r.altitudes.append(altitude_m)
        r.tasks.append(task)
        r.sources.append(item)
        self.leg, self.after_s, self.within_m = [], 0.0, None

    def hold(self, seconds: float, item: Item) -> None:
        """NAV_DELAY: the vehicle holds where it is (a waypoint here when there is none yet: the start)."""
        if not self.route.waypoints or self.leg:
            self.waypoint(self.here(), self.altitude(_no_position(item)), item)
        task = self.route.tasks[-1]
        task["hold"] = task.get("hold", 0.0) + seconds

    def action(self, kind: str, item: Item, **fields: Any) -> None:
        """A DO or CONDITION item's effect, held back by the conditions read before it on this leg."""
        act: dict[str, Any] = {"kind": kind, "source": item.path, **fields}
        if self.after_s:
            act["after"] = self.after_s
        if self.within_m is not None:
            act["within"] = self.within_m
        self.leg.append(act)

    def finish(self) -> Route:
        """The items after the last waypoint take effect once it is reached (before the landing); a mission of a
        take-off and DO items alone (a payload drop, a parachute test) is one waypoint where it took off."""
        r = self.route
        if not r.waypoints and r.takeoff is not None:
            self.waypoint(self.here(), r.takeoff[0], r.takeoff[1])
        if self.leg and r.tasks:
            r.tasks[-1]["reached"] = self.leg
        self.leg = []
        return r

    # -- one item ---------------------------------------------------------------------------------------

    def read(self, item: Item) -> None:
        """One item, as the module docstring and docs/missions.md say. The jumps are `run`'s."""
        c, r, p = item.command, self.route, item.param
        if r.ended is not None and c == C.MAV_CMD_NAV_TAKEOFF and r.ended.command == C.MAV_CMD_NAV_LAND:
            self.relaunch(item)
            return
        if r.ended is not None:
            again = " (a NAV_TAKEOFF right after it takes off again; no item between them)" \
                if r.ended.command == C.MAV_CMD_NAV_LAND else ""
            raise MissionError(self.source, item.path, f"an item after {command_name(r.ended.command)} at "
                               f"{r.ended.path}: the mission ends there{again}", has_value=False)
        if c == C.MAV_CMD_NAV_WAYPOINT:
            # PX4: param1 time_inside, param2 acceptance_radius (mavlink_mission.cpp); ArduCopter: param1 the
            # delay at the waypoint (mode_auto.cpp do_nav_wp, loiter_time_max), param2 unused (WPNAV_RADIUS)
            self.waypoint(self.position(item), self.altitude(item), item, _seconds(self, item, 0),
                          p(1) if p(1) > 0 else None)
            if item.params[3] and not self.yaw_said:  # null (QGC's default) and 0 (Mission Planner's) ask for none
                self.yaw_said = True
                r.notes.append(f"{item.path}: NAV_WAYPOINT param4, the heading at the waypoint ({p(3):g} deg), is "
                               "ignored, as ArduCopter ignores it (PX4 turns to it): give a CONDITION_YAW after it")
        elif c == C.MAV_CMD_NAV_SPLINE_WAYPOINT:
            # ArduCopter only (PX4 refuses it): a curve through the point (mode_auto.cpp do_spline_wp); the
            # companion's own path goes through it, round what it senses
            if not self.spline_said:
                self.spline_said = True
                r.notes.append(f"{item.path}: NAV_SPLINE_WAYPOINT is flown through the point without a stop, "
                               "on the companion's own path round obstacles, not on ArduCopter's spline curve")
            self.waypoint(self.position(item), self.altitude(item), item, _seconds(self, item, 0))
        elif c == C.MAV_CMD_NAV_LOITER_TIME:
            # param1 s at the point (PX4 time_inside; ArduCopter do_loiter_time loiter_time_max); a copter
            # loiters on the point, whatever param3's radius (ArduCopter do_loiter_unlimited)
            self.waypoint(self.position(item), self.altitude(item), item, _seconds(self, item, 0))
        elif c == C.MAV_CMD_NAV_LOITER_UNLIM:
            # both autopilots fly to the point and hover there for good (ArduCopter do_loiter_unlimited,
            # verify_loiter_unlimited never completes; PX4 NAV_CMD_LOITER_UNLIMITED): the mission ends holding
            # there (Mission.finish), unless the waypoint before is that very point at that altitude
            point, altitude = self.position(item), self.altitude(item)
            if not r.waypoints or self.leg or _metres(self.ref, r.waypoints[-1], point) > SAME_POINT_M \
                    or abs(r.altitudes[-1] - altitude) > SAME_POINT_M:
                self.waypoint(point, altitude, item)
            r.ended = item
            r.notes.append(f"{item.path}: NAV_LOITER_UNLIM: the mission ends holding there for good; the companion "
                           "ends handing the vehicle the autopilot's hold there (an --on-finish given says otherwise)")
        elif c == C.MAV_CMD_NAV_LOITER_TO_ALT:
            # to the point, then climb or descend there to the altitude (ArduCopter do_loiter_to_alt; PX4
            # NAV_CMD_LOITER_TO_ALT): a waypoint at the new altitude
            self.waypoint(self.position(item), self.altitude(item), item)
        elif c == C.MAV_CMD_NAV_LOITER_TURNS:
            self.circle(item)
        elif c == C.MAV_CMD_NAV_DELAY:
            # param1 s (-1: param2-4 are the hour, minute and second UTC to wait for) (ArduCopter do_nav_delay;
            # PX4 NAV_CMD_DELAY, mission_block.cpp)
            if p(0) < 0:
                raise MissionError(self.source, item.at("params"), "NAV_DELAY until a time of day (param1 -1, "
                                   "param2-4 the UTC hour, minute and second) is not supported: the vehicle's "
                                   "clock gives the companion no time of day; give param1 the delay in seconds",
                                   list(item.params[:4]))
            self.hold(p(0), item)
        elif c == C.MAV_CMD_NAV_TAKEOFF:
            self.takeoff(item)
        elif c == C.MAV_CMD_NAV_LAND:
            if item.has_position:  # fly there at the altitude flown, then land (ArduCopter do_land)
                self.check_frame(item)
                point = self.position(item)
                if not r.waypoints or _metres(self.ref, r.waypoints[-1], point) > SAME_POINT_M:
                    self.waypoint(point, self.altitude(_no_altitude(item)), item)
            r.ended = item
        elif c == C.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            # back to home round what is known, at the altitude flown, and land (the companion's return)
            self.waypoint({"lat": self.home["lat"], "lon": self.home["lon"]},
                          self.altitude(_no_altitude(item, C.MAV_FRAME_GLOBAL_RELATIVE_ALT)), item)
            r.ended = item
        elif c == C.MAV_CMD_CONDITION_DELAY:
            self.after_s += _seconds(self, item, 0)  # AP_Mission: the DO items after it wait (do_wait_delay)
        elif c == C.MAV_CMD_CONDITION_DISTANCE:
            if p(0) <= 0:
                raise MissionError(self.source, item.at("params"), "CONDITION_DISTANCE needs param1, the distance "
                                   "to the next waypoint in m, above 0", item.params[0])
            self.within_m = p(0)  # the DO items after it wait until the next waypoint is this near
        elif c == C.MAV_CMD_CONDITION_YAW:
            # param1 deg, param2 deg/s, param3 direction, param4 1 = relative (ArduCopter do_yaw; PX4 has none)
            self.action("heading", item, heading=p(0), relative=p(3) != 0)
        elif c in (C.MAV_CMD_DO_SET_ROI, C.MAV_CMD_DO_SET_ROI_LOCATION, C.MAV_CMD_DO_SET_ROI_NONE):
            self.roi(item)
        elif c == C.MAV_CMD_DO_CHANGE_SPEED:
            self.speed(item)
        elif c == C.MAV_CMD_DO_LAND_START:
            r.notes.append(f"{item.path}: DO_LAND_START ignored (a marker for the autopilot's own landing; the "
                           "companion lands at the mission's end)")
        elif c in DEVICE_COMMANDS:
            self.action("command", item, command=c, params=[p(k) for k in range(7)])
        else:
            raise MissionError(self.source, item.at("command"), f"{command_name(c)} is not supported; the "
                               f"companion flies {FLOWN}: leave it out or replace it by one of these", c)

    def takeoff(self, item: Item) -> None:
        r = self.route
        if r.waypoints:
            raise MissionError(self.source, item.path, "a NAV_TAKEOFF after the first waypoint: the companion takes "
                               "off once, before the route; move it first", has_value=False)
        self.check_frame(item)
        if item.params[6] is not None and item.params[6] != 0:
            r.takeoff = (self.altitude(item), item)
        if item.has_position and _metres(self.ref, self.home, self.position(item)) > 1.0:
            r.notes.append(f"{item.path}: the take-off's position is ignored: the vehicle climbs where it stands")

    def relaunch(self, item: Item) -> None:
        """A NAV_TAKEOFF right after a NAV_LAND: the mission lands at the landing's waypoint and takes off again
        there to the take-off's altitude, then flies on. ArduCopter disarms on touchdown unless MIS_OPTIONS bit 2
        is set, then takes off again at a NAV_TAKEOFF (AP:libraries/AP_Mission/AP_Mission.cpp
        continue_after_land_check_for_takeoff; mode_auto.cpp verify_land); PX4 stays armed, landed mid-mission,
        and flies the take-off (PX4:src/modules/commander/Commander.cpp handleAutoDisarm). The companion lands
        with the autopilot's LAND, which disarms on both, and arms and takes off again as at the start."""
        r = self.route
        land = r.ended
        if not r.waypoints:  # a landing where it took off: a waypoint there to land at
            self.waypoint(self.here(), self.altitude(_no_position(land)), land)
        self.check_frame(item)
        if not item.params[6]:
            raise MissionError(self.source, item.at("alt"), "a NAV_TAKEOFF after a NAV_LAND needs its altitude (the "
                               "take-off's, above home)", item.params[6])
        r.tasks[-1]["land_and_take_off"] = self.altitude(item)
        r.ended = None
        if self.leg:  # the items between the waypoint and the landing: once there, before it lands
            r.tasks[-1]["reached"] = r.tasks[-1]["reached"] + self.leg
            self.leg, self.after_s, self.within_m = [], 0.0, None
        if item.has_position and _metres(self.ref, r.waypoints[-1], self.position(item)) > 1.0:
            r.notes.append(f"{item.path}: the take-off's position is ignored: the vehicle climbs where it landed")

    def circle(self, item: Item) -> None:
        """NAV_LOITER_TURNS: param1 turns, param3 radius m (negative: counter-clockwise), about the position;
        flown as chords of that circle (CIRCLE_CHORD_M), avoided like any leg: from the circle's point nearest the
        vehicle, the turns round, and on from there; each point on the way round is flown through (no hold, the
        altitude the same: Mission.flies_through), counted within half a chord, so the vehicle goes round at about
        the speed the radius allows
        (AP:ArduCopter/mode_auto.cpp do_circle, circle_movetoedge_start; PX4 accepts no LOITER_TURNS for a
        multicopter, PX4:src/modules/mavlink/mavlink_mission.cpp)."""
        turns, radius = item.param(0), item.param(2)
        if turns < 0 or radius == 0:
            raise MissionError(self.source, item.at("params"), "NAV_LOITER_TURNS needs param1, the turns (0 or "
                               "more), and param3, the radius in m (negative: counter-clockwise)",
                               list(item.params[:4]))
        centre = self.ref.project(*_ll(self.position(item)))
        altitude = self.altitude(item)
        x, y = self.ref.project(*_ll(self.here()))
        r = abs(radius)
        start = math.atan2(y - centre[1], x - centre[0]) if math.dist((x, y), centre) > SAME_POINT_M else 0.0
        chords = min(max(math.floor(2.0 * math.pi * r / CIRCLE_CHORD_M), CIRCLE_CHORDS[0]), CIRCLE_CHORDS[1])
        n = math.ceil(turns * chords - 1e-9)
        if n > MAX_WAYPOINTS:
            raise MissionError(self.source, item.at("params"), f"{turns:g} turns make {n:,} waypoints, more than the "
                               f"{MAX_WAYPOINTS:,} a mission may have", turns)
        sign = 1.0 if radius > 0 else -1.0  # clockwise seen from above: the bearing grows
        step = 2.0 * math.pi * turns / max(n, 1)
        through_m = r * math.sin(step / 2.0)  # half a chord: each point on the way round counts from there on
        for k in range(n + 1):
            bearing = start + sign * step * k
            lat, lon = self.ref.reproject(centre[0] + r * math.cos(bearing), centre[1] + r * math.sin(bearing))
            self.waypoint({"lat": lat, "lon": lon}, altitude, item, acceptance_m=through_m if 0 < k < n else None)

    def roi(self, item: Item) -> None:
        """DO_SET_ROI_LOCATION, or DO_SET_ROI with a location: the nose points at it from here on; DO_SET_ROI_NONE
        or DO_SET_ROI without one clears it. ArduCopter reads DO_SET_ROI's location whatever param1 says, no
        location clearing it (mode_auto.cpp do_roi, autoyaw.cpp set_roi); PX4 takes param1 MAV_ROI_LOCATION (3) or
        MAV_ROI_NONE (0) (mavlink_mission.cpp)."""
        c = item.command
        if c == C.MAV_CMD_DO_SET_ROI_NONE or not item.has_position:
            if c == C.MAV_CMD_DO_SET_ROI and item.param(0) not in (C.MAV_ROI_NONE, C.MAV_ROI_LOCATION):
                raise MissionError(self.source, item.at("params"), f"DO_SET_ROI mode {item.param(0):g} (the next "
                                   "waypoint, a waypoint index or a target) is not supported: give the ROI's "
                                   "location (DO_SET_ROI_LOCATION)", item.params[0])
            self.action("roi", item, at=None)
            return
        self.action("roi", item, at=self.position(item))

    def speed(self, item: Item) -> None:
        """DO_CHANGE_SPEED: param1 the speed's kind (0 air, 1 ground, 2 climb, 3 descent), param2 m/s (-1 no change,
        -2 back to the default: MAVLink's common.xml) (AP:ArduCopter/mode_auto.cpp do_change_speed; PX4 takes it,
        PX4:src/modules/mavlink/mavlink_mission.cpp)."""
        kind, speed = int(item.param(0)), item.param(1)
        if kind in (2, 3):
            self.route.notes.append(f"{item.path}: DO_CHANGE_SPEED of the {'climb' if kind == 2 else 'descent'} "
                                    "rate ignored: the companion climbs and descends at the vehicle's limit")
            return
        if speed > 0:
            self.action("speed", item, speed=speed)
        elif speed == -2:
            self.action("speed", item, speed=None)


def _seconds(reader: _Reader, item: Item, k: int) -> float:
    value = item.param(k)
    if value < 0:
        raise MissionError(reader.source, item.at("params"), f"param{k + 1} is a time in seconds, 0 or more",
                           item.params[k])
    return value


def _no_position(item: Item) -> Item:
    return Item(item.path, item.text, item.command, C.MAV_FRAME_GLOBAL_RELATIVE_ALT, (0.0,) * 7, item.seq)


def _no_altitude(item: Item, frame: int | None = None) -> Item:
    """The item with its altitude dropped (kept as flown): a landing or a return flies at the altitude it has."""
    p = item.params
    return Item(item.path, item.text, item.command, item.frame if frame is None else frame,
                (*p[:6], None), item.seq)


def _ll(point: dict[str, float]) -> tuple[float, float]:
    return point["lat"], point["lon"]


def _metres(ref: geodesy.Reference, a: dict[str, float], b: dict[str, float]) -> float:
    return math.dist(ref.project(*_ll(a)), ref.project(*_ll(b)))


def route(items: list[Item], home: dict[str, float], source: str) -> Route:
    """The route of a file's items, read as the autopilot runs them: each DO_JUMP followed its repeat count of
    times (param1 the item's sequence number, param2 the repeats: AP:libraries/AP_Mission/AP_Mission.cpp
    get_next_cmd, jump tracking; PX4:src/modules/navigator/mission.cpp, do_jump_repeat_count), so the loop is
    unrolled into waypoints; a jump that repeats for ever (-1) is refused at its place."""
    reader = _Reader(home, source)
    by_seq = {it.seq: k for k, it in enumerate(items) if it.seq is not None}
    left: dict[int, int] = {}  # each jump's repeats still to do
    k = run = 0
    while k < len(items):
        item = items[k]
        run += 1
        if run > MAX_ITEMS_RUN:
            raise MissionError(source, item.path, f"the mission's jumps run more than {MAX_ITEMS_RUN:,} items: "
                               "a loop with no waypoint in it, or too many repeats", has_value=False)
        if item.command != C.MAV_CMD_DO_JUMP:
            reader.read(item)
            k += 1
            continue
        if reader.route.ended is not None:
            reader.read(item)  # refused: after the end
        target, repeats = int(item.param(0)), int(item.param(1))
        if repeats < 0:
            raise MissionError(source, item.at("params"), "DO_JUMP repeating for ever (param2 -1) never ends the "
                               "mission: give it a repeat count", item.params[1])
        if target not in by_seq:
            raise MissionError(source, item.at("params"), f"DO_JUMP to item {target}, which the mission does not "
                               "have (param1 is the item's sequence number)", item.params[0])
        left.setdefault(k, repeats)
        if left[k] > 0:
            left[k] -= 1
            k = by_seq[target]
        else:
            k += 1
    return reader.finish()
