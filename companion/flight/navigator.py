"""Navigator: the FLY phase's steering, handed time, position and readings, answering with a setpoint or a fault.

It owns the planner, the speed profile along the planner's path, the staleness of the obstacle readings and
the progress watch. The planner runs on every reading and at least every `PLAN_PERIOD_S`; the speed profile
answers every position, so a setpoint never waits for the planner (an A* run takes from a millisecond to tens
of them): with a plan in hand, a position is answered from it and the new plan is made before the next event
(`defer`, `take_deferred`), flying from the next position on, 1/30 s later.

It also does the mission's items (`ItemRunner`: a QGC plan's or Mission Planner file's holds, loiters, delays,
speed and heading changes, companion/world/items.py), in vehicle time, as the planner reaches the waypoints.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from companion.flight.truth import TrueObstacles
from companion.flight.vocabulary import MachineOptions
from companion.planner import Planner, PlannerMode, PlannerOutput
from companion.planner.profile import TRACKING_LAG_S, Limits, SpeedProfile, VerticalGuidance, vertical_reference
from companion.world.geometry import RangeScan
from companion.world.items import command_name
from companion.world.mission import ARDUCOPTER_RALLY_LIMIT_M, DeviceCommand, ItemAction, Mission

PROGRESS_M = 2.0  # nearer the waypoint by this much, or a cell this wide not flown over, is progress
PLAN_PERIOD_S = 0.1  # the planner steps on every reading and at least this often (vehicle s)
# a waypoint counts only with the vehicle this near its altitude (issue 19 asks for 0.5 m at each waypoint; PX4's
# NAV_MC_ALT_RAD is 0.8 m, PX4:src/modules/navigator/navigator_params.c)
ALTITUDE_ACCEPTANCE_M = 0.3
FLYING_MODES = (PlannerMode.APF, PlannerMode.ASTAR)  # the planner's modes that move the vehicle (the others hold it)


@dataclass(frozen=True)
class Steer:
    """A setpoint in the mission frame: where, the planner's mode (or HOLD), the feed-forward velocity, the yaw."""

    target: tuple[float, float]
    mode: str
    velocity: tuple[float, float]
    yaw_rad: float | None
    altitude_m: float | None = None  # m above take-off (None: the mission's one altitude)
    climb_m_s: float = 0.0  # the vertical feed-forward, up positive


@dataclass
class Progress:
    """The best the flight has done toward waypoint `waypoint`: `remaining_m` of planned path left, since `t_s`."""

    waypoint: int
    remaining_m: float
    t_s: float


@dataclass(frozen=True)
class Hold:
    """The vehicle held at a waypoint (`at`, the mission frame) until `until_s`, vehicle time."""

    at: tuple[float, float]
    until_s: float


ROI_NEAR_M = 1.0  # nearer the ROI than this the bearing to it means nothing: the heading is kept


class ItemRunner:
    """The mission's tasks (companion/world/mission.py's WaypointTask), done in vehicle time as the planner
    reaches each waypoint, as the autopilots do them:
    - a hold (NAV_WAYPOINT param1, NAV_LOITER_TIME, NAV_DELAY) keeps the vehicle at the waypoint for its
      seconds from when it is reached, and only then does the next leg start (PX4:src/modules/navigator/
      mission_block.cpp is_mission_item_reached_or_completed, time_inside; AP:ArduCopter/mode_auto.cpp
      verify_nav_wp, loiter_time_max);
    - a leg's DO and CONDITION items take effect in order from when the leg starts, each once the
      CONDITION_DELAY seconds and the CONDITION_DISTANCE before it are met; those still waiting when the
      waypoint is reached are dropped, as AP:libraries/AP_Mission/AP_Mission.cpp drops the DO items of a NAV
      command that is done;
    - DO_CHANGE_SPEED is the speed profile's cruise speed from then on (at most vehicle.max_speed);
      CONDITION_YAW the nose's heading until the next leg starts (AP:ArduCopter/mode_auto.cpp do_yaw, wp_start
      resets it); DO_SET_ROI points the nose at its point until DO_SET_ROI_NONE (autoyaw.cpp, roi);
    - a device command (gripper, servo, camera, ...) is recorded as reached (`commands`): the machine sends it to
      the autopilot (requests.py DeviceRequests);
    - a landing at a waypoint to take off again (a NAV_LAND then a NAV_TAKEOFF: `land_and_take_off`) is due once
      it is reached and held (`landing_due`: the machine lands, LANDING_MIDWAY); the next leg starts when the
      vehicle is back up (`relaunched`).
    It only says what holds and what the vehicle does: the Navigator steers by it."""

    def __init__(self, mission: Mission):
        self.mission = mission
        self.reached = 0  # waypoints the planner has reached so far
        self.hold: Hold | None = None
        self.leg_t_s: float | None = None  # when the current leg starts (after the last hold)
        self.leg_started = False
        self.waiting: list[ItemAction] = []  # the leg's items not yet in effect, in order
        self.speed_m_s: float | None = None  # DO_CHANGE_SPEED's (None: vehicle.max_speed)
        self.heading_rad: float | None = None  # CONDITION_YAW's
        self.roi: tuple[float, float] | None = None  # DO_SET_ROI's point
        # a landing at a waypoint to take off again (land_and_take_off): its index and when it is due (after the
        # hold); the next leg starts only once the vehicle is back up (`relaunched`)
        self.touchdown: tuple[int, float] | None = None
        self.commands: list[tuple[float, DeviceCommand]] = []  # device commands reached, with the time
        self.events: list[tuple[float, str]] = []  # what it did, for the flight's events (taken by the Navigator)

    def start(self, t_s: float) -> None:
        self._leg(0, t_s)

    def _leg(self, k: int, t_s: float) -> None:
        """Leg k (to waypoint k) starts at t_s: its items wait for it."""
        self.leg_t_s, self.leg_started = t_s, False
        self.waiting = list(self.mission.task(k).leg)

    def holding(self, t_s: float) -> Hold | None:
        return self.hold if self.hold is not None and t_s < self.hold.until_s else None

    def update(self, t_s: float, pos: tuple[float, float], reached: int, yaw_rad: float) -> None:
        """The planner has reached `reached` waypoints by t_s, the vehicle at pos with heading yaw_rad."""
        while self.reached < min(reached, len(self.mission.waypoints)):
            self._arrive(self.reached, t_s, yaw_rad, pos)
            self.reached += 1
        self._take_due(t_s, pos, yaw_rad)

    def _take_due(self, t_s: float, pos: tuple[float, float], yaw_rad: float) -> None:
        """The leg's items whose conditions are met by t_s with the vehicle at pos, in order."""
        if self.leg_t_s is None or t_s < self.leg_t_s:
            return
        if not self.leg_started:  # a new leg starts with the default heading (the ROI stays)
            self.leg_started, self.heading_rad = True, None
        goal = self.mission.waypoints[min(self.reached, len(self.mission.waypoints) - 1)]
        while self.waiting:
            act = self.waiting[0]
            if t_s - self.leg_t_s < act.after or (act.within is not None and math.dist(pos, goal) > act.within):
                return
            self._act(self.waiting.pop(0), t_s, yaw_rad)

    def _arrive(self, k: int, t_s: float, yaw_rad: float, pos: tuple[float, float]) -> None:
        task = self.mission.task(k)
        # a leg flown in no time (a waypoint flown through onto one at the same point): what is due takes effect
        self._take_due(t_s, pos, yaw_rad)
        if self.waiting:
            self.events.append((t_s, f"waypoint {k + 1} reached before {len(self.waiting)} item(s) of its leg took "
                                     f"effect ({self.waiting[0].source} first): dropped, as the autopilot drops them"))
            self.waiting = []
        for act in task.reached:
            self._act(act, t_s, yaw_rad)
        start_s = max(t_s, self.hold.until_s) if self.hold is not None else t_s  # after a hold still running
        if task.hold > 0:
            start_s += task.hold
            at = self.mission.waypoints[k]
            self.hold = Hold((float(at[0]), float(at[1])), start_s)
            self.events.append((t_s, f"holding {task.hold:g} s at waypoint {k + 1} ({task.source})"))
        if task.land_and_take_off is not None and k + 1 < len(self.mission.waypoints):
            self.touchdown, self.leg_t_s = (k, start_s), None
            self.events.append((t_s, f"waypoint {k + 1}: landing there once reached, then taking off again to "
                                     f"{task.land_and_take_off:g} m ({task.source})"))
        elif k + 1 < len(self.mission.waypoints):
            self._leg(k + 1, start_s)

    def landing_due(self, t_s: float) -> int | None:
        """The waypoint to land at now (its hold done), None: none."""
        if self.touchdown is None or t_s < self.touchdown[1]:
            return None
        return self.touchdown[0]

    def relaunched(self, t_s: float) -> None:
        """Back up after a landing at a waypoint: the next leg starts now."""
        if self.touchdown is not None:
            k, self.touchdown = self.touchdown[0], None
            self._leg(k + 1, t_s)

    def _act(self, act: ItemAction, t_s: float, yaw_rad: float) -> None:
        said = f"{act.source}: "
        if act.kind == "speed":
            top = self.mission.vehicle.max_speed
            self.speed_m_s = None if act.speed is None else min(act.speed, top)
            said += f"cruise speed {self.speed_m_s or top:g} m/s" + (
                f" (asked {act.speed:g}, vehicle.max_speed is {top:g})" if act.speed and act.speed > top else "")
        elif act.kind == "heading":
            self.heading_rad = math.remainder(math.radians(act.heading) + (yaw_rad if act.relative else 0.0),
                                              2 * math.pi)
            self.roi = None
            said += f"heading {math.degrees(self.heading_rad) % 360:.0f} deg"
        elif act.kind == "roi":
            self.roi = None if act.at is None else (float(act.at[0]), float(act.at[1]))
            self.heading_rad = None
            said += "no region of interest" if act.at is None else f"the nose at ({act.at[0]:.1f}, {act.at[1]:.1f})"
        else:
            self.commands.append((t_s, act))
            params = ", ".join(f"{p:g}" for p in act.params)
            said += f"{command_name(act.command)} ({params}) reached: sent to the autopilot"
        self.events.append((t_s, said))

    def yaw(self, pos: tuple[float, float]) -> float | None:
        """The heading the items ask for at pos (rad from north, clockwise), None: none."""
        if self.roi is not None and math.dist(pos, self.roi) > ROI_NEAR_M:
            return math.atan2(self.roi[1] - pos[1], self.roi[0] - pos[0])
        return self.heading_rad


class Navigator:
    def __init__(self, mission: Mission, options: MachineOptions, truth: TrueObstacles):
        self.mission, self.options, self.truth = mission, options, truth
        self.stale_after_s = math.inf if options.known_map else options.stale_after_s
        self.planner = Planner(mission, known_map=options.known_map, lookahead_m=mission.planner.lookahead)
        self.acceptance_m = self.planner.acceptance_m  # the planner config's one acceptance radius
        self.planner.acceptance_for = self.waypoint_acceptance_m  # a waypoint flown through: its item's radius
        self.limits = Limits(mission.vehicle.max_speed, mission.vehicle.max_acceleration)
        self.items = ItemRunner(mission)
        self.t_s = -math.inf  # the newest time the navigator was handed
        self.scan: RangeScan | None = None  # the newest reading, not yet fed to the planner
        self.scan_t: float | None = None
        self.scan_in_body = True
        self.scan_at: tuple[float, float] | None = None  # where the vehicle was when the newest reading came
        self.planned_t: float | None = None  # the planner's last step
        self.planned: PlannerOutput | None = None
        self.profile: SpeedProfile | None = None  # the speed profile along that output's path
        self.last_speed: float | None = None  # what the last setpoint in flight asked for, m/s
        self.deferred: tuple[float, tuple[float, float]] | None = None  # a planner step left for the next event
        self.progress: Progress | None = None
        self.visited: set[tuple[int, int]] = set()
        self.returning = False  # --on-finish return: the mission is done, the planner flies back (return_name)
        self.return_name = "the start"
        # a mission with altitude steps flies each leg to its waypoint's altitude; one with one altitude keeps its
        # altitude target, as it always flew (logs recorded before altitudes replay unchanged)
        self.one_altitude = all(mission.altitude_of(i) == mission.altitude for i in range(len(mission.waypoints)))
        self.altitude_target_m = float(mission.altitude)  # what the last setpoint asked for
        self.altitude_m: float | None = None  # the vehicle's, at the last steer
        self.reached_wp = 0  # waypoints whose altitude error is recorded
        # at each waypoint reached: the vehicle's altitude less the asked, m (None: no altitude known then)
        self.altitude_errors_m: list[float | None] = []

    def read(self, t: float, scan: RangeScan, in_body: bool, at: tuple[float, float] | None) -> None:
        """An obstacle reading of the vehicle's sensors, and where the vehicle was when it came (None: not yet
        placed in the mission frame, on the ground)."""
        self.scan, self.scan_t, self.scan_in_body, self.scan_at = scan, t, in_body, at

    def start(self, t: float) -> None:
        self.progress = Progress(0, math.inf, t)
        self.items.start(t)

    def due(self, t: float) -> bool:
        return self.planned_t is None or t - self.planned_t >= PLAN_PERIOD_S

    def sense(self, t: float, pos: tuple[float, float], obstacle_t_s: float) -> None:
        """--virtual-sensor: the reading the mission's true obstacles give, when the planner is due, and at least
        every PLAN_PERIOD_S: a guard's takeover plans on every position, and read only when due it would read
        nothing (its readings went stale every 0.5 s and it held)."""
        self.t_s = max(self.t_s, t)
        if self.options.virtual_sensor and (self.due(t) or self.scan_t is None or t - self.scan_t >= PLAN_PERIOD_S):
            at = None if self.one_altitude else self.altitude_m  # one altitude: sensed there, as it always was
            self.read(t, self.truth.scan(pos, obstacle_t_s, at), False, pos)

    def stale(self, t: float) -> str | None:
        """Why the readings are too old to fly on (None: they are fresh)."""
        age = math.inf if self.scan_t is None else t - self.scan_t
        if age <= self.stale_after_s:
            return None
        self.last_speed = None
        return "none received yet" if self.scan_t is None else f"last {age:.2f} s ago"

    def defer(self, t: float, pos: tuple[float, float]) -> bool:
        """Whether the plan in hand answers this position: nothing new to plan on, or the planner step on the news
        is left for before the next event."""
        if self.scan is None and not self.due(t):
            return True
        if self.profile is not None:
            self.deferred = (t, pos)
            return True
        return False

    def take_deferred(self) -> tuple[float, tuple[float, float]]:
        due, self.deferred = self.deferred, None
        return due

    def plan(self, t: float, pos: tuple[float, float], yaw_rad: float) -> tuple[PlannerOutput, str | None]:
        """One planner step on the newest reading: its output, and the fault it shows (None: none)."""
        yaw = self.remember(pos, yaw_rad)
        self.t_s = max(self.t_s, t)
        self.planner.acceptance_m = self.waypoint_acceptance_m(self.planner.wp)
        self.planner.at_altitude = self.one_altitude or self.altitude_m is None or abs(
            self.altitude_m - self.mission.altitude_of(self.planner.wp)) <= ALTITUDE_ACCEPTANCE_M
        out = self._do_items(t, pos, yaw_rad, self.planner.step(t, pos, yaw))
        self._record_altitudes(out.waypoint_index)
        self.planned_t, self.planned = t, out
        self.profile = SpeedProfile(out.path, self.limits, stops=out.stops)
        if out.mode is PlannerMode.FAILED:
            return out, f"the planner failed: {self.planner.stats.failure}"
        return out, self._stuck(t, pos, out.waypoint_index)

    def remember(self, pos: tuple[float, float], yaw_rad: float) -> float:
        """The newest reading into the planner's memory, once (the guard reads the memory while the autopilot
        flies); returns the yaw the readings are turned by."""
        yaw = yaw_rad if self.scan_in_body else 0.0
        if self.scan is not None:  # each reading is fed once, where it was taken: fed at a position some 1/30 s
            # on (0.3 m at 5 m/s), a known obstacle's returns miss what the known map predicts by more than half
            # a cell and are marked beside it, a new obstacle that blocks a path planned round the known one
            # (qgc-box.plan flew 144.8 m where `companion plan` flies 160.1; see docs/flying.md)
            self.planner.memory.add_scan(self.scan_at or pos, yaw, self.scan)
            self.scan = None
        return yaw

    def waypoint_acceptance_m(self, k: int) -> float:
        """How near waypoint k the vehicle must come: its item's acceptance radius, never below the planner's."""
        return max(self.acceptance_m, self.mission.task(k).acceptance or 0.0)

    def _do_items(self, t: float, pos: tuple[float, float], yaw_rad: float, out: PlannerOutput) -> PlannerOutput:
        """The mission's items at this step (ItemRunner): the speed they ask for, what they did as events."""
        items = self.items
        items.update(t, pos, out.waypoint_index, yaw_rad)
        speed = items.speed_m_s or self.mission.vehicle.max_speed
        if speed != self.limits.max_speed_m_s:
            self.limits = Limits(speed, self.mission.vehicle.max_acceleration)
        if not items.events:
            return out
        events, items.events = tuple(items.events), []
        return dataclasses.replace(out, events=out.events + events)

    def steer(self, pos: tuple[float, float], velocity: tuple[float, float], out: PlannerOutput,
              flavour: str, altitude_m: float | None = None, climb_m_s: float = 0.0) -> Steer:
        """The setpoint for this position along the plan's speed profile (held where an item holds), and toward
        the leg's altitude (the vehicle at altitude_m, climbing at climb_m_s) with the flavour's vertical limits: a
        horizontal speed that reaches the waypoint no sooner than its altitude (3D braking)."""
        self.altitude_m = altitude_m
        vertical = self._vertical(out, flavour, altitude_m, climb_m_s)
        if (hold := self.items.holding(self.t_s)) is not None:
            self.last_speed = None
            return self._upright(Steer(hold.at, "HOLD", (0.0, 0.0), self.items.yaw(pos)), vertical)
        cap = math.inf if vertical is None else vertical.speed_cap_m_s(self.planner.remaining_m(pos))
        ref = self.profile.reference(pos, velocity, self.options.feed_forward, self.last_speed,
                                     TRACKING_LAG_S[flavour], speed_cap_m_s=cap)
        moving = out.mode in FLYING_MODES
        self.last_speed = ref.speed_m_s if moving else None
        yaw = ref.heading_rad if self.options.yaw_along_path and ref.speed_m_s > 0.5 else None
        yaw = item_yaw if (item_yaw := self.items.yaw(pos)) is not None else yaw
        return self._upright(Steer(ref.position, out.mode.value if moving else "HOLD", ref.velocity, yaw), vertical)

    def _upright(self, steer: Steer, vertical: VerticalGuidance | None) -> Steer:
        """The steer with the vertical guidance's altitude and climb (unchanged for a one-altitude mission)."""
        if vertical is None:
            return steer
        self.altitude_target_m = vertical.altitude_m
        return dataclasses.replace(steer, altitude_m=vertical.altitude_m, climb_m_s=vertical.climb_m_s)

    def _vertical(self, out: PlannerOutput, flavour: str, altitude_m: float | None,
                  climb_m_s: float) -> VerticalGuidance | None:
        """Toward the altitude of the waypoint the planner flies to (None: a one-altitude mission, or no altitude
        known yet)."""
        if self.one_altitude or altitude_m is None:
            return None
        target = self.mission.altitude_of(out.waypoint_index)
        return vertical_reference(altitude_m, climb_m_s, target, self.mission.vertical_limits(flavour),
                                  self.options.feed_forward)

    def _record_altitudes(self, waypoint_index: int) -> None:
        """The altitude error at each waypoint the planner has just counted (reached altitude less asked)."""
        while self.reached_wp < min(waypoint_index, len(self.mission.waypoints)):
            asked = self.mission.altitude_of(self.reached_wp)
            self.altitude_errors_m.append(None if self.altitude_m is None else self.altitude_m - asked)
            self.reached_wp += 1

    def arrived(self, out: PlannerOutput, pos: tuple[float, float]) -> bool:
        """At the last waypoint, as the planner says and within the acceptance radius."""
        last = len(self.planner.waypoints) - 1
        return (out.mode is PlannerMode.DONE and self.items.holding(self.t_s) is None
                and math.dist(pos, self.planner.waypoints[-1]) <= self.waypoint_acceptance_m(last))

    def landing_due(self, pos: tuple[float, float]) -> int | None:
        """A waypoint to land at and take off again from, reached, its hold done and the vehicle there (None:
        none): the machine lands there (LANDING_MIDWAY)."""
        k = self.items.landing_due(self.t_s)
        if k is None or math.dist(pos, self.mission.waypoints[k]) > self.waypoint_acceptance_m(k):
            return None
        return k

    def relaunch_altitude_m(self) -> float | None:
        """The altitude of the take-off after a landing at a waypoint (None: no landing under way)."""
        due = self.items.touchdown
        return None if due is None else self.mission.task(due[0]).land_and_take_off

    def resume(self, t: float) -> None:
        """In offboard again after a landing at a waypoint and the take-off: the next leg starts now, with its
        progress watch (the time on the ground is no stall) and no speed carried from before the landing."""
        self.items.relaunched(t)
        self.progress = Progress(self.planner.reached, math.inf, t)
        self.visited = set()
        self.last_speed = None
        self.planned_t = None  # plan at once from where the vehicle climbed to

    def return_target(self, pos: tuple[float, float], flavour: str) -> tuple[tuple[float, float], str]:
        """--on-finish return: where to, and its name. The nearest rally point as the autopilot's own RTL picks
        it (Mission.nearest_rally: inside the fence, nearer than home; ArduCopter's RALLY_LIMIT_KM, none on
        PX4), else the start."""
        limit_m = ARDUCOPTER_RALLY_LIMIT_M if flavour == "ardupilot" else math.inf
        rally = self.mission.nearest_rally(pos, limit_m=limit_m)
        if rally is None:
            return (float(self.mission.start[0]), float(self.mission.start[1])), "the start"
        return (float(rally.at[0]), float(rally.at[1])), f"rally point {self.mission.rally_points.index(rally) + 1}"

    def retarget(self, t: float, pos: tuple[float, float], route: list[tuple[float, float]]) -> None:
        """A guard's takeover: the planner flies `route` from where the vehicle is, on everything sensed so far;
        the plan in hand (a previous takeover's) is dropped."""
        self.planner.retarget(pos, route)
        self.planned_t = self.planned = self.profile = self.last_speed = self.deferred = None
        self.progress = Progress(0, math.inf, t)
        self.visited = set()

    def head_back(self, t: float, target: tuple[float, float], name: str) -> None:
        """--on-finish return: `target` becomes the last waypoint, flown round what the planner knows."""
        self.returning = True
        self.return_name = name
        self.planner.extend([target])
        self.progress = Progress(self.planner.wp, math.inf, t)

    def _stuck(self, t: float, pos: tuple[float, float], wp: int) -> str | None:
        """Stuck is what ends a flight early: for stall_s of vehicle time no waypoint reached, the planned
        distance left to the waypoint (the committed path, the A* path, then the straight line; and the climb or
        descent left to its altitude) not shortened
        by PROGRESS_M below its best, and no new ground flown over (a PROGRESS_M cell not flown over on this
        leg). A detour round a trap is progress; hovering or going round in circles is not."""
        if wp >= len(self.planner.waypoints):
            return None
        if self.items.holding(t) is not None:  # held by an item: no progress is asked for
            self.progress = Progress(wp, math.inf, t)
            return None
        d = self.planner.remaining_m(pos)
        if not self.one_altitude and self.altitude_m is not None:  # a climb toward the waypoint is progress too
            d += abs(self.mission.altitude_of(wp) - self.altitude_m)
        cell = (math.floor(pos[0] / PROGRESS_M), math.floor(pos[1] / PROGRESS_M))
        best = self.progress
        if wp != best.waypoint:
            self.visited = set()
        new_ground = cell not in self.visited
        self.visited.add(cell)
        if wp != best.waypoint or d < best.remaining_m - PROGRESS_M or new_ground:
            self.progress = Progress(wp, min(d, best.remaining_m) if wp == best.waypoint else d, t)
        elif t - best.t_s > self.options.stall_s:
            return (f"no progress toward waypoint {wp + 1} for {self.options.stall_s:g} s of flight "
                    f"({d:.0f} m of planned path left)")
        return None
