"""The guard: while the autopilot flies its own mission (ArduPilot's AUTO, PX4's Mission mode), when to take the
vehicle over round an obstacle and when, and at which item, to hand it back. Pure: handed time, the mission item
the vehicle flies to (MISSION_CURRENT), its position and speed and the obstacle memory; no clock, no socket.

What it is fed: the vehicle's mission as its items (`mission_steps`: each item's seq on the vehicle and the point
it flies to in the mission frame, none for an item that goes nowhere: a DO or CONDITION item), the mission those
items make (companion/world/load.py `held_mission`: the world, the vehicle's limits, the planner's settings) and,
each step, the obstacle memory the planner keeps (companion/planner/memory.py: every reading in, the known map),
so that what the guard sees blocked and what the planner flies round are the same cells.

What it answers, each `step`:
- the path the vehicle will fly (`predicted_path`): from where it is straight to the current item's point, then
  the mission's next legs; an autopilot flies straight legs between its waypoints (ArduCopter's
  AC_WPNav, PX4's FlightTaskAuto), and straight from where it is to the current item when it resumes;
- whether that path is blocked within the watch distance (`watch_m`): the braking distance v^2 / 2a (v the
  vehicle's speed, at least the speed the autopilot flies its mission at: the mission's max_speed, or the
  autopilot's own WPNAV_SPEED / MPC_XY_CRUISE when it says a faster one, since it flies its legs at that and
  not at ours; a 70 % of max_acceleration, as the speed profile plans,
  companion/planner/profile.py ACCEL_SHARE), plus the planner's lookahead, plus what the vehicle flies while the
  mode switch is asked for and taken (REACTION_S): by what (a known obstacle by name, or the sensed cell nearest
  the block) and where (the first point of the path in the inflated memory, its distance along the path);
- when it is: `TakeOver`, with the rejoin point: the first point of the mission's route past the blocked
  stretch, free in the inflated memory (so clear of what was sensed by radius + safety margin) and a planner step
  on. The memory grows as the vehicle goes round, so while the companion flies the rejoin point is found again
  from the same block each step: a sensed box's far side moves it on past the box;
- when the vehicle has reached the rejoin point (or is level with it or past it on the route) and the path it
  would fly from there in the mission is clear within the watch distance: `HandBack`, at the item the mission
  resumes at: the current item, while its point is still ahead; once the vehicle has passed an item's point
  (within the planner's acceptance radius), the item right after it, a DO item included, never one further on;
- nothing, when nothing blocks: no takeover in open space, however near an obstacle beside the path is.

What a hand-back sends, and why (the shell's to send; the guard names the seq):
- ArduPilot: MISSION_SET_CURRENT (seq) while still in GUIDED, then MAV_CMD_DO_SET_MODE to AUTO. Leaving AUTO
  stops the mission (ArduCopter/mode_auto.cpp ModeAuto::exit: mission.stop()); a stopped mission's
  set_current_cmd(seq) (libraries/AP_Mission/AP_Mission.cpp) loads the first NAV command at or after seq and
  the first DO command on the way, and re-entering AUTO calls start_or_resume: with MIS_RESTART = 0 (the
  default) resume() restarts the loaded DO command, if any, and so the NAV command after it, flying straight
  from where the vehicle is. With MIS_RESTART = 1 it calls start() and the mission begins again at item 1: the
  guard's hand-back needs MIS_RESTART = 0, which the shell must read before the first takeover.
- PX4: MISSION_SET_CURRENT (seq) in OFFBOARD, then MAV_CMD_DO_SET_MODE to AUTO.MISSION. On re-entry
  MissionBase::on_activation (src/modules/navigator/mission_base.cpp) keeps the current seq (it restarts at the
  first item only when the mission changed or the vehicle disarmed meanwhile), replays the cached DO items
  before it (speed, camera, gimbal) and flies to the current item from where the vehicle is; it steps back to
  the previous position item only when the camera was triggering.
So setting the item before the mode switch is what makes both resume where the guard says; an item the vehicle
has not passed is never skipped, because a DO item the autopilot did not run (a servo, a gripper) is not replayed
by either (PX4 replays only its cached kinds; ArduPilot runs DO commands only on the way to a NAV command).

What the prediction does not follow (each step starts again from MISSION_CURRENT, so a wrong guess lasts until
the vehicle shows where it flies): a DO_JUMP (the path runs on past it, not back to its target), a NAV_LOITER_TURNS
circle (taken as its centre), a spline leg (taken as straight).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.planner.config import TUNING
from companion.planner.memory import ObstacleMemory
from companion.planner.profile import ACCEL_SHARE, REACTION_S
from companion.world import geodesy, qgc
from companion.world.geometry import ShapeIndex, Vec
from companion.world.mission import Mission

# a NAV command is one below MAV_CMD_NAV_LAST (AP_Mission::is_nav_cmd; PX4's mission items likewise): it moves
# the vehicle or holds it; the rest (DO_*, CONDITION_*) are run on the way
NAV_LAST = mavlink.MAV_CMD_NAV_LAST
RTL = mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
SAMPLES_PER_CELL = 4  # the path is read at a quarter cell: an inflated obstacle is many cells across


@dataclass(frozen=True)
class MissionStep:
    """One item of the vehicle's mission: its seq on the vehicle, its command, and the point it flies to (mission
    frame, x north / y east, m); None for an item that goes nowhere (a DO or CONDITION item)."""

    seq: int
    command: int
    point: Vec | None


def mission_steps(items: Sequence[qgc.Item], mission: Mission, first_seq: int = 0) -> list[MissionStep]:
    """The vehicle's mission items (as downloaded, companion/commands/mission_link.py: ArduPilot's from seq 1, its
    seq 0 being home, so first_seq 1; PX4's from 0) as steps in the mission's frame, about its home. A NAV item
    without a position (latitude and longitude 0 or null: "here", as ArduPilot's loc_from_cmd reads it; a
    take-off, a delay, a land where it is) flies to where the item before it did; a return flies to the start."""
    if mission.home is None:
        raise ValueError("a vehicle's mission is placed about its home: the mission needs one")
    ref = geodesy.Reference(mission.home.lat, mission.home.lon)
    here: Vec = (float(mission.start[0]), float(mission.start[1]))
    steps = []
    for k, item in enumerate(items):
        point: Vec | None = None
        if item.command < NAV_LAST:
            lat, lon = item.params[4], item.params[5]
            if item.command == RTL:
                here = (float(mission.start[0]), float(mission.start[1]))
            elif lat and lon:
                here = ref.project(lat, lon)
            point = here
        steps.append(MissionStep(first_seq + k, item.command, point))
    return steps


@dataclass(frozen=True)
class PathPoint:
    """A vertex of the predicted path: where, the seq of the item whose leg ends there, and how far along the path
    from the vehicle (m)."""

    at: Vec
    seq: int
    s_m: float


@dataclass(frozen=True)
class Blocked:
    """Where the predicted path first enters the inflated memory: the point, its distance along the path, the item
    whose leg it lies on, and what blocks it."""

    at: Vec
    distance_m: float
    seq: int
    by: str


@dataclass(frozen=True)
class TakeOver:
    """Take the vehicle (GUIDED / OFFBOARD): the path ahead is blocked within `watch_m`; fly round to `rejoin`."""

    t_s: float
    blocked: Blocked
    rejoin: Vec
    rejoin_seq: int  # the item whose leg the rejoin point lies on
    watch_m: float
    vehicle_at: Vec = (0.0, 0.0)  # where the vehicle was when the guard took over


@dataclass(frozen=True)
class HandBack:
    """Give the vehicle back to its mission: set the current item to `seq`, then AUTO / Mission mode."""

    t_s: float
    seq: int
    at: Vec  # where the vehicle is
    rejoin: Vec  # the rejoin point it reached, as the memory put it last (past what was sensed on the way round)


Decision = TakeOver | HandBack | None


@dataclass
class _Avoidance:
    """A takeover under way: the block it was for, the route from where it began, the rejoin point on it (and how
    far along), and the first item not yet passed (its index in the steps)."""

    blocked: Blocked
    route: list[PathPoint]
    rejoin: Vec
    rejoin_s_m: float
    rejoin_seq: int
    resume: int


class AutoGuard:
    """The guard's decisions over one mission (see the module docstring); `step` is the one entry point."""

    def __init__(self, mission: Mission, steps: Sequence[MissionStep], auto_speed_m_s: float | None = None):
        if not any(s.point is not None for s in steps):
            raise ValueError("the mission has no item that flies anywhere")
        self.mission, self.steps = mission, list(steps)
        v = mission.vehicle
        # the fastest the autopilot flies a leg of its mission: ours, or its own when it says a faster one
        self.cruise_m_s = max(v.max_speed, auto_speed_m_s or 0.0)
        self.accel_m_s2 = v.max_acceleration * ACCEL_SHARE
        self.lookahead_m = mission.planner.lookahead
        self.acceptance_m = TUNING.acceptance_m(mission.planner.step)  # the planner's: it flies the takeover
        self._known = ShapeIndex(mission.shapes(known_only=True))
        self._index = {s.seq: k for k, s in enumerate(self.steps)}
        self.avoiding: _Avoidance | None = None
        self.takeovers: list[TakeOver] = []
        self.handbacks: list[HandBack] = []

    # -- the figures -------------------------------------------------------------------------------------------

    def braking_m(self, speed_m_s: float = 0.0) -> float:
        """v^2 / 2a at the vehicle's speed, at least the mission's cruise (an autopilot may fly faster than now)."""
        v = max(speed_m_s, self.cruise_m_s)
        return v * v / (2.0 * self.accel_m_s2)

    def watch_m(self, speed_m_s: float = 0.0) -> float:
        """How far ahead a block makes the guard take over: braking, the planner's lookahead, and the reaction."""
        v = max(speed_m_s, self.cruise_m_s)
        return self.braking_m(speed_m_s) + self.lookahead_m + v * REACTION_S

    def sensor_short_by_m(self) -> float:
        """How much nearer than the watch distance (plus the inflation) the sensor's range ends (0: it does not):
        an obstacle is first seen that much too late for the takeover to begin at the watch distance."""
        return max(0.0, self.watch_m() + self.mission.inflation_m - self.mission.sensor.range)

    def speed_sensed_in_time_m_s(self) -> float:
        """The fastest mission speed at which the sensor's range covers the watch distance plus the inflation:
        the positive root of v^2 / 2a + v t_r = range - inflation - lookahead (0: not even hovering)."""
        room = self.mission.sensor.range - self.mission.inflation_m - self.lookahead_m
        if room <= 0:
            return 0.0
        a, t_r = self.accel_m_s2, REACTION_S
        return a * (math.sqrt(t_r * t_r + 2.0 * room / a) - t_r)

    # -- the one entry point -----------------------------------------------------------------------------------

    def step(self, t_s: float, current_seq: int, position: Sequence[float], velocity: Sequence[float],
             memory: ObstacleMemory) -> Decision:
        """One look: the vehicle at `position` (mission frame, m) flying at `velocity` (m/s) to item
        `current_seq` in its mission (in AUTO) or under the companion (after a TakeOver); what to do now."""
        pos = (float(position[0]), float(position[1]))
        speed = math.hypot(float(velocity[0]), float(velocity[1]))
        if self.avoiding is None:
            return self._watch(t_s, current_seq, pos, speed, memory)
        return self._avoid(t_s, pos, speed, memory)

    def predicted_path(self, position: Sequence[float], current_seq: int, length_m: float = math.inf,
                       ) -> list[PathPoint]:
        """The path the vehicle flies in its mission from `position`, heading for item `current_seq`: straight to
        that item's point (or the next item's that has one), then on along the legs, up to length_m."""
        return self._route(self._first_index(current_seq), (float(position[0]), float(position[1])), length_m)

    @property
    def resume_seq(self) -> int | None:
        """During a takeover: the item the mission would resume at now (None: no takeover)."""
        return None if self.avoiding is None else self.steps[self.avoiding.resume].seq

    def blocked_ahead(self, position: Sequence[float], velocity: Sequence[float],
                      memory: ObstacleMemory) -> Blocked | None:
        """During a takeover: what blocks the path the mission would fly if it resumed from here now."""
        if self.avoiding is None:
            return None
        pos = (float(position[0]), float(position[1]))
        return self._first_block(self._route(self.avoiding.resume, pos), memory,
                                 self.watch_m(math.hypot(float(velocity[0]), float(velocity[1]))))

    def avoidance_route(self) -> list[Vec]:
        """During a takeover: the points the planner flies to, the mission's from the first item not passed on."""
        if self.avoiding is None:
            return []
        return [s.point for s in self.steps[self.avoiding.resume:] if s.point is not None]

    # -- watching the vehicle fly its mission ------------------------------------------------------------------

    def _watch(self, t_s: float, current_seq: int, pos: Vec, speed: float, memory: ObstacleMemory) -> Decision:
        watch = self.watch_m(speed)
        route = self._route(self._first_index(current_seq), pos)
        blocked = self._first_block(route, memory, watch)
        if blocked is None:
            return None
        rejoin, rejoin_s, rejoin_seq = self._rejoin(route, blocked.distance_m, memory)
        # the mission resumes no later than the current item, a DO item the autopilot has not run yet included
        resume = self._index.get(current_seq, self._first_index(current_seq))
        self.avoiding = _Avoidance(blocked, route, rejoin, rejoin_s, rejoin_seq, resume)
        decision = TakeOver(t_s, blocked, rejoin, rejoin_seq, watch, pos)
        self.takeovers.append(decision)
        return decision

    # -- under the companion -----------------------------------------------------------------------------------

    def _avoid(self, t_s: float, pos: Vec, speed: float, memory: ObstacleMemory) -> Decision:
        a = self.avoiding
        self._pass_items(a, pos)
        # what was sensed since may reach further along the route: the rejoin point moves on past it
        a.rejoin, a.rejoin_s_m, a.rejoin_seq = self._rejoin(a.route, a.blocked.distance_m, memory)
        if not self._reached(a, pos):
            return None
        route = self._route(a.resume, pos)
        blocked = self._first_block(route, memory, self.watch_m(speed))
        if blocked is not None:  # another block ahead of the rejoin point: go on round it, from here
            rejoin, rejoin_s, rejoin_seq = self._rejoin(route, blocked.distance_m, memory)
            self.avoiding = _Avoidance(blocked, route, rejoin, rejoin_s, rejoin_seq, a.resume)
            return None
        self.avoiding = None
        decision = HandBack(t_s, self.steps[a.resume].seq, pos, a.rejoin)
        self.handbacks.append(decision)
        return decision

    def _pass_items(self, a: _Avoidance, pos: Vec) -> None:
        """The items whose point the vehicle has come within the acceptance radius of are passed: the mission
        resumes at the item after the last of them (a DO item after it included)."""
        k = a.resume
        while k < len(self.steps):
            point = self.steps[k].point
            if point is None:
                k += 1
                continue
            if math.dist(pos, point) > self.acceptance_m:
                return
            a.resume = k = k + 1
        a.resume = min(a.resume, len(self.steps) - 1)

    def _reached(self, a: _Avoidance, pos: Vec) -> bool:
        """At the rejoin point, or level with it or past it on the route (the planner rounds the obstacle and
        comes back to the route slowly: APF's pull is toward the waypoint, not the leg). Off the leg is no
        matter: the path the autopilot flies from there, straight to the item it resumes at, is checked after."""
        return math.dist(pos, a.rejoin) <= self.acceptance_m or _project(a.route, pos)[0] >= a.rejoin_s_m

    # -- the path and what blocks it ---------------------------------------------------------------------------

    def _first_index(self, current_seq: int) -> int:
        """The index of the step the vehicle flies to: the current item, or the first with a point after it."""
        k = self._index.get(current_seq, 0 if current_seq < self.steps[0].seq else len(self.steps) - 1)
        while k < len(self.steps) - 1 and self.steps[k].point is None:
            k += 1
        return k

    def _route(self, index: int, pos: Vec, length_m: float = math.inf) -> list[PathPoint]:
        """From pos along the mission from step `index` on, cut at length_m."""
        first = next((s for s in self.steps[index:] if s.point is not None), self.steps[index])
        out = [PathPoint(pos, first.seq, 0.0)]
        for s in self.steps[index:]:
            if s.point is None or s.point == out[-1].at:
                continue
            a, d = out[-1], math.dist(out[-1].at, s.point)
            if a.s_m + d >= length_m:
                f = (length_m - a.s_m) / d
                out.append(PathPoint(_lerp(a.at, s.point, f), s.seq, length_m))
                break
            out.append(PathPoint(s.point, s.seq, a.s_m + d))
        return out

    def _first_block(self, route: list[PathPoint], memory: ObstacleMemory, within_m: float) -> Blocked | None:
        """The first point of the route, within within_m along it, that the inflated memory holds."""
        spacing = memory.cell_size / SAMPLES_PER_CELL
        for a, b in zip(route, route[1:], strict=False):
            if a.s_m > within_m:
                return None
            end = min(b.s_m, within_m)
            if memory.segment_free(a.at, _along(a, b, end)):
                continue
            for s in _samples(a.s_m, end, spacing):
                p = _along(a, b, s)
                if not memory.is_free(p):
                    return Blocked(p, s, b.seq, self._what(p, memory))
        if len(route) == 1 and not memory.is_free(route[0].at):  # standing at the last point, inside the memory
            return Blocked(route[0].at, 0.0, route[0].seq, self._what(route[0].at, memory))
        return None

    def _rejoin(self, route: list[PathPoint], blocked_s: float, memory: ObstacleMemory) -> tuple[Vec, float, int]:
        """The first free point of the route past the blocked stretch that begins blocked_s along it, a planner
        step on (room for the planner's reference, as its hybrid's local goal has): the point, how far along,
        and the seq of its leg. The route's last point when the route ends inside the stretch."""
        spacing = memory.cell_size / SAMPLES_PER_CELL
        free_from: float | None = None
        for a, b in zip(route, route[1:], strict=False):
            if b.s_m < blocked_s:
                continue
            for s in _samples(max(a.s_m, blocked_s), b.s_m, spacing):
                if not memory.is_free(_along(a, b, s)):
                    free_from = None
                    continue
                if free_from is None:
                    free_from = s
                if s >= free_from + self.mission.planner.step:
                    return _along(a, b, s), s, b.seq
        last = route[-1]
        return last.at, last.s_m, last.seq

    def _what(self, p: Vec, memory: ObstacleMemory) -> str:
        """What blocks at p: a known obstacle by its name, else the sensed cell nearest p."""
        reach = memory.grow_m + memory.cell_size  # the path is read at a quarter cell
        # (near() gives the shapes whose box is near: the outside of a fence is near everything, and blocks only
        # within reach of its edge)
        near = [shape for shape in self._known.near(p, reach) if shape.distance(p) <= reach]
        if near:
            return min(near, key=lambda shape: shape.distance(p)).name
        hits = memory.obstacle_points(p, memory.grow_m + memory.cell_size)
        if len(hits) == 0:
            return "the edge of the flyable area" if not memory.inflated.contains(p) else "a sensed obstacle"
        x, y = min(hits.tolist(), key=lambda h: math.dist(h, p))
        return f"an obstacle sensed at ({x:.1f}, {y:.1f})"


def _samples(s0: float, s1: float, spacing: float) -> list[float]:
    n = max(1, math.ceil((s1 - s0) / spacing))
    return [s0 + (s1 - s0) * k / n for k in range(n + 1)]


def _lerp(a: Vec, b: Vec, f: float) -> Vec:
    return a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f


def _along(a: PathPoint, b: PathPoint, s_m: float) -> Vec:
    """The point s_m along the path on the segment a-b."""
    d = b.s_m - a.s_m
    return b.at if d <= 0.0 else _lerp(a.at, b.at, min(max((s_m - a.s_m) / d, 0.0), 1.0))


def _project(route: list[PathPoint], p: Vec) -> tuple[float, float]:
    """How far along the route the point nearest p is, and how far p is from it."""
    best = (0.0, math.dist(p, route[0].at))
    for a, b in zip(route, route[1:], strict=False):
        d = b.s_m - a.s_m
        if d <= 0.0:
            continue
        f = ((p[0] - a.at[0]) * (b.at[0] - a.at[0]) + (p[1] - a.at[1]) * (b.at[1] - a.at[1])) / (d * d)
        f = min(max(f, 0.0), 1.0)
        off = math.dist(p, _lerp(a.at, b.at, f))
        if off < best[1]:
            best = (a.s_m + f * d, off)
    return best
