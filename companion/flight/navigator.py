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
from companion.planner.profile import TRACKING_LAG_S, Limits, SpeedProfile
from companion.world.geometry import RangeScan
from companion.world.mission import ARDUCOPTER_RALLY_LIMIT_M, Mission

PROGRESS_M = 2.0  # nearer the waypoint by this much, or a cell this wide not flown over, is progress
PLAN_PERIOD_S = 0.1  # the planner steps on every reading and at least this often (vehicle s)
FLYING_MODES = (PlannerMode.APF, PlannerMode.ASTAR)  # the planner's modes that move the vehicle (the others hold it)


@dataclass(frozen=True)
class Steer:
    """A setpoint in the mission frame: where, the planner's mode (or HOLD), the feed-forward velocity, the yaw."""

    target: tuple[float, float]
    mode: str
    velocity: tuple[float, float]
    yaw_rad: float | None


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
            self.read(t, self.truth.scan(pos, obstacle_t_s), False, pos)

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
        out = self.planner.step(t, pos, yaw)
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

    def steer(self, pos: tuple[float, float], velocity: tuple[float, float], out: PlannerOutput,
              flavour: str) -> Steer:
        """The setpoint for this position along the plan's speed profile."""
        ref = self.profile.reference(pos, velocity, self.options.feed_forward, self.last_speed,
                                     TRACKING_LAG_S[flavour])
        moving = out.mode in FLYING_MODES
        self.last_speed = ref.speed_m_s if moving else None
        yaw = ref.heading_rad if self.options.yaw_along_path and ref.speed_m_s > 0.5 else None
        return Steer(ref.position, out.mode.value if moving else "HOLD", ref.velocity, yaw)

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
        distance left to the waypoint (the committed path, the A* path, then the straight line) not shortened
        by PROGRESS_M below its best, and no new ground flown over (a PROGRESS_M cell not flown over on this
        leg). A detour round a trap is progress; hovering or going round in circles is not."""
        if wp >= len(self.planner.waypoints):
            return None
        d = self.planner.remaining_m(pos)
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
