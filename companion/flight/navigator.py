"""Navigator: the FLY phase's steering, handed time, position and readings, answering with a setpoint or a fault.

It owns the planner, the speed profile along the planner's path, the staleness of the obstacle readings and
the progress watch. The planner runs on every reading and at least every `PLAN_PERIOD_S`; the speed profile
answers every position, so a setpoint never waits for the planner (an A* run takes from a millisecond to tens
of them): with a plan in hand, a position is answered from it and the new plan is made before the next event
(`defer`, `take_deferred`), flying from the next position on, 1/30 s later.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.flight.truth import TrueObstacles
from companion.flight.vocabulary import MachineOptions
from companion.planner import Planner, PlannerMode, PlannerOutput
from companion.planner.profile import TRACKING_LAG_S, Limits, SpeedProfile, VerticalGuidance, vertical_reference
from companion.world.geometry import RangeScan
from companion.world.mission import ARDUCOPTER_RALLY_LIMIT_M, Mission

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


class Navigator:
    def __init__(self, mission: Mission, options: MachineOptions, truth: TrueObstacles):
        self.mission, self.options, self.truth = mission, options, truth
        self.stale_after_s = math.inf if options.known_map else options.stale_after_s
        self.planner = Planner(mission, known_map=options.known_map, lookahead_m=mission.planner.lookahead)
        self.acceptance_m = self.planner.acceptance_m  # the planner config's one acceptance radius
        self.limits = Limits(mission.vehicle.max_speed, mission.vehicle.max_acceleration)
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

    def due(self, t: float) -> bool:
        return self.planned_t is None or t - self.planned_t >= PLAN_PERIOD_S

    def sense(self, t: float, pos: tuple[float, float], obstacle_t_s: float) -> None:
        """--virtual-sensor: the reading the mission's true obstacles give, when the planner is due."""
        if self.options.virtual_sensor and self.due(t):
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
        yaw = yaw_rad if self.scan_in_body else 0.0
        if self.scan is not None:  # each reading is fed once, where it was taken: fed at a position some 1/30 s
            # on (0.3 m at 5 m/s), a known obstacle's returns miss what the known map predicts by more than half
            # a cell and are marked beside it, a new obstacle that blocks a path planned round the known one
            # (qgc-box.plan flew 144.8 m where `companion plan` flies 160.1; see docs/flying.md)
            self.planner.memory.add_scan(self.scan_at or pos, yaw, self.scan)
            self.scan = None
        self.planner.at_altitude = self.one_altitude or self.altitude_m is None or abs(
            self.altitude_m - self.mission.altitude_of(self.planner.wp)) <= ALTITUDE_ACCEPTANCE_M
        out = self.planner.step(t, pos, yaw)
        self._record_altitudes(out.waypoint_index)
        self.planned_t, self.planned = t, out
        self.profile = SpeedProfile(out.path, self.limits, stops=out.stops)
        if out.mode is PlannerMode.FAILED:
            return out, f"the planner failed: {self.planner.stats.failure}"
        return out, self._stuck(t, pos, out.waypoint_index)

    def steer(self, pos: tuple[float, float], velocity: tuple[float, float], out: PlannerOutput,
              flavour: str, altitude_m: float | None = None, climb_m_s: float = 0.0) -> Steer:
        """The setpoint for this position along the plan's speed profile, and toward the leg's altitude (the
        vehicle at altitude_m, climbing at climb_m_s) with the flavour's vertical limits: a horizontal speed that
        reaches the waypoint no sooner than its altitude (3D braking)."""
        self.altitude_m = altitude_m
        vertical = self._vertical(out, flavour, altitude_m, climb_m_s)
        cap = math.inf if vertical is None else vertical.speed_cap_m_s(self.planner.remaining_m(pos))
        ref = self.profile.reference(pos, velocity, self.options.feed_forward, self.last_speed,
                                     TRACKING_LAG_S[flavour], speed_cap_m_s=cap)
        moving = out.mode in FLYING_MODES
        self.last_speed = ref.speed_m_s if moving else None
        yaw = ref.heading_rad if self.options.yaw_along_path and ref.speed_m_s > 0.5 else None
        if vertical is None:
            return Steer(ref.position, out.mode.value if moving else "HOLD", ref.velocity, yaw)
        self.altitude_target_m = vertical.altitude_m
        return Steer(ref.position, out.mode.value if moving else "HOLD", ref.velocity, yaw, vertical.altitude_m,
                     vertical.climb_m_s)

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
        return out.mode is PlannerMode.DONE and math.dist(pos, self.planner.waypoints[-1]) <= self.acceptance_m

    def return_target(self, pos: tuple[float, float], flavour: str) -> tuple[tuple[float, float], str]:
        """--on-finish return: where to, and its name. The nearest rally point as the autopilot's own RTL picks
        it (Mission.nearest_rally: inside the fence, nearer than home; ArduCopter's RALLY_LIMIT_KM, none on
        PX4), else the start."""
        limit_m = ARDUCOPTER_RALLY_LIMIT_M if flavour == "ardupilot" else math.inf
        rally = self.mission.nearest_rally(pos, limit_m=limit_m)
        if rally is None:
            return (float(self.mission.start[0]), float(self.mission.start[1])), "the start"
        return (float(rally.at[0]), float(rally.at[1])), f"rally point {self.mission.rally_points.index(rally) + 1}"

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
