"""`Planner`: one mission's planner, the algorithm its `planner.algorithm` names, stepped with time.

It is pure and deterministic: it is handed time, the vehicle's position and the range readings, and hands
back the next position target (`PlannerOutput`). Each step the scan goes into the obstacle memory, the
committed path is cut back if a new reading blocks it, and the reference walks on (`path.py`), each of its
steps the algorithm's (`Strategy.advance`: APF alone, the hybrid, full-map A* or D* Lite). In flight the
committed path reaches up to `horizon` metres ahead of the vehicle, the braking distance at cruise speed and
some; offline (an ideal vehicle that reaches each target) it advances one step a call. A waypoint counts
once the vehicle itself is within `acceptance_m` of it, and at its altitude (`at_altitude`, the navigator's to
say): the reference waits there until then, unless the waypoint is flown through (`Mission.flies_through`: no
hold, not the last, no altitude change at it): then the reference walks on to the next waypoint at once, so the
committed path carries on round the turn and the speed profile brakes only as much as the turn needs, and the
waypoint counts once the vehicle is within `acceptance_m` of it or has flown past it on the committed path
(`passing`; ArduCopter's fly-through waypoint, AP:ArduCopter/mode_auto.cpp set_next_wp; PX4's acceptance
radius, PX4:src/modules/navigator/mission_block.cpp). Each leg plans on the known obstacles that reach the altitudes it
flies through (Mission.leg_band, `_known_for_leg`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

from companion.planner import hybrid_kernels
from companion.planner.apf import TrapDetector
from companion.planner.apf_alone import ApfAlone
from companion.planner.config import TUNING, Tuning
from companion.planner.dstar_replanner import DStarReplanner
from companion.planner.full_map_astar import FullMapAStar
from companion.planner.hybrid import Hybrid
from companion.planner.memory import ObstacleMemory
from companion.planner.output import Event, PlannerMode, PlannerOutput, PlannerStats, fmt_point
from companion.planner.path import ReferenceWalk
from companion.planner.profile import ACCEL_SHARE, REACTION_S, project
from companion.planner.strategy import Strategy
from companion.world.geometry import RangeScan, Vec, path_length
from companion.world.mission import Mission

STRATEGIES: dict[str, type[Strategy]] = {"apf": ApfAlone, "hybrid": Hybrid, "astar": FullMapAStar,
                                         "dstar": DStarReplanner}


class Planner:
    """Drives one algorithm ('hybrid', 'apf', 'astar' or 'dstar') for a mission; see the module docstring."""

    def __init__(self, mission: Mission, known_map: bool = False, lookahead_m: float | None = None,
                 max_advances: int | None = None, give_up_steps: int | None = None,
                 acceptance_m: float | None = None, keep_scanned: bool = False, tuning: Tuning = TUNING):
        cfg = mission.planner
        self.mission, self.cfg = mission, cfg
        given = {"give_up_steps": give_up_steps, "max_advances": max_advances}
        self.tuning = dataclasses.replace(tuning, **{k: v for k, v in given.items() if v is not None})
        self.algorithm = cfg.algorithm
        kind = STRATEGIES[self.algorithm]
        self.waypoints: list[Vec] = [tuple(map(float, w)) for w in mission.waypoints]
        # the full-map A* baseline plans on the whole known map: that is what it is compared as
        self.known_only = not (known_map or kind.plans_on_the_known_map)
        known = mission.shapes(known_only=self.known_only, band=mission.leg_band(0))
        self.memory = ObstacleMemory(mission.world.bounds, cfg.cell_size, mission.inflation_m, known, cfg.forget)
        if lookahead_m is None:  # offline: the ideal vehicle is always at the reference, one step a call
            horizon = cfg.step
        else:  # in flight: at least the braking distance at cruise speed, after reacting, and some steps
            v, a = mission.vehicle.max_speed, mission.vehicle.max_acceleration * ACCEL_SHARE  # as profile.py
            horizon = max(lookahead_m, v * v / (2.0 * a) + v * REACTION_S + self.tuning.horizon_steps * cfg.step)
        self.walk = ReferenceWalk(horizon)
        self.replan_horizon = horizon + self.tuning.replan_steps * cfg.step
        # a waypoint counts only once the vehicle itself is this near it
        self.acceptance_m = self.tuning.acceptance_m(cfg.step) if acceptance_m is None else acceptance_m
        self.stats = PlannerStats()
        # the vehicle is at the leg's altitude (the navigator says, in flight; the ideal vehicle always is): a
        # waypoint counts only then, so it is reached at its altitude
        self.at_altitude = True
        self.keep_scanned = keep_scanned  # may be set until the first A* run (a shell that plots does)
        t = self.tuning
        self.traps = TrapDetector(cfg.step, t.trap_window, t.trap_progress_ratio, t.trap_stall_ratio)
        self.mode = kind.start_mode
        self.wp = 0  # the waypoint the reference flies to (`reached`: the waypoints the vehicle has reached)
        # which waypoints are flown through without a stop (the mission's; a route handed in flight stops at each)
        self.through: list[bool] = [mission.flies_through(k) for k in range(len(self.waypoints))]
        self.passing: list[int] = []  # flown-through waypoints the reference has passed and the vehicle not yet
        # how near a flown-through waypoint the vehicle must come (the navigator's per-item radius), m
        self.acceptance_for: Callable[[int], float] | None = None
        self.t_s = 0.0  # the time of the step in hand (for what the strategies' calls say)
        self.route: list[Vec] = []  # the planned grid path the reference follows in A* mode
        self.route_i = 0  # the reference's index on it
        self.replan_why: str | None = None  # why the route must be planned again before it is followed
        self.vehicle: Vec | None = None  # the vehicle's position at this step
        self.blocked_at: int | None = None  # memory.scans when no path was first found: holding since then
        self.coasting = False  # in `coast`: the memory queries of an APF step are known to be empty/free
        self.events: list[Event] = []  # this step's
        self._memory_version = self.memory.version
        hybrid_kernels.warm_up()  # the step's kernels compiled or loaded now, not at the first scan
        self.strategy = kind(self)

    @property
    def ref(self) -> Vec | None:
        """The reference point: the end of the committed path."""
        return self.walk.ref

    @ref.setter
    def ref(self, p: Vec) -> None:
        self.walk.ref = p

    @property
    def horizon(self) -> float:
        return self.walk.horizon_m

    # -- the one entry point -------------------------------------------------------------------

    def step(self, t_s: float, position: Sequence[float], yaw_rad: float = 0.0,
             scan: RangeScan | None = None) -> PlannerOutput:
        """Take the vehicle's position (x north, y east, m) and a scan taken there; return the target."""
        self.events = []
        pos = (float(position[0]), float(position[1]))
        if scan is not None:
            self.memory.add_scan(pos, yaw_rad, scan)
        self._take_step(t_s, pos)
        ahead = self.walk.ahead(pos)
        return PlannerOutput(self.ref, self.mode, self.reached, tuple(self.events), ahead,
                             self.walk.stops_ahead(ahead))

    @property
    def reached(self) -> int:
        """The waypoints the vehicle has reached (`wp` less those the reference flew through ahead of it)."""
        return self.wp - len(self.passing)

    def _take_step(self, t_s: float, pos: Vec) -> None:
        """One step's work after the scan is in the memory: `step` and `coast` share it."""
        walk = self.walk
        self.t_s = t_s
        walk.paused = False
        if walk.ref is None:
            walk.restart(pos)
            self.trace()
        self._pass_waypoints(t_s, pos)  # before the trim, which forgets the points flown past
        walk.trim(pos)
        self.vehicle = pos  # where a replan can start if the reference's pocket closes (see Strategy.plan_to)
        if self.memory.version != self._memory_version:
            self._memory_version = self.memory.version
            self._cut_back_if_blocked(t_s, pos)
            self.strategy.on_reading(t_s)
        if walk.awaiting_vehicle and self.at_altitude and math.dist(pos, walk.ref) <= self.acceptance_m:
            walk.awaiting_vehicle = False
            if self.wp < len(self.waypoints) and math.dist(walk.ref, self.goal) < 1e-9:
                self._reach_waypoint(t_s)
        walk.walk_on(pos, lambda: self._advance(t_s), self.tuning.max_advances)

    def _pass_waypoints(self, t_s: float, pos: Vec) -> None:
        """The flown-through waypoints the vehicle has now passed: within their acceptance radius, or beyond them
        on the committed path (the vehicle's nearest point on it is past theirs)."""
        while self.passing:
            k = self.passing[0]
            point = self.waypoints[k]
            radius = self.acceptance_m if self.acceptance_for is None else self.acceptance_for(k)
            committed = self.walk.committed
            i, _ = project(committed, pos)
            if point not in committed:
                self._fly_to_passed(t_s)  # the reference restarted short of it (from the vehicle): fly to it again
                return
            if math.dist(pos, point) > radius and point in committed[i + 1:]:
                return
            self.passing.pop(0)
            self.say(t_s, f"waypoint {k + 1}/{len(self.waypoints)} reached at {fmt_point(point)}, flown through")

    def _fly_to_passed(self, t_s: float) -> None:
        """The committed path no longer goes through the first waypoint flown through ahead of the vehicle: the
        reference flies to it again, as the leg to it (what it planned beyond it is dropped)."""
        self.wp, self.passing = self.passing[0], []
        self.route, self.replan_why = [], None
        if self.mode is PlannerMode.DONE:
            self.mode = self.strategy.start_mode
        self.strategy.watch.reset()
        self.traps.reset()
        self._known_for_leg(t_s)
        self.say(t_s, f"the path no longer passes waypoint {self.wp + 1}: flying to it again")

    def _advance(self, t_s: float) -> bool:
        """One step of the reference, the algorithm's; False when it cannot move now or the plan is over."""
        if self.done or not self.strategy.advance(t_s):
            return False
        self.trace()
        return True

    # -- open space: many steps at once (the offline runner's ideal vehicle) ----------------------

    def open_steps(self, position: Sequence[float], max_steps: int) -> int:
        """How many of the next `step` calls (up to max_steps) are sure to be pure attraction, one straight
        step toward the waypoint each, if the vehicle is at the reference at every call and senses nothing new.

        That holds while: APF mode, offline (one step a call: the horizon is one step) and the vehicle at the
        reference; nothing remembered within the APF's influence radius of the stretch (no repulsion), no
        inflated cell on it and all of it in bounds (each step free); the waypoint further than the stretch
        (no arrival); the progress watch and the trap detector unable to fire on it. Whether the vehicle
        would sense something there is the caller's to know (it has the truth); then `coast` takes them.
        """
        pos = (float(position[0]), float(position[1]))
        if (max_steps < 1 or self.mode is not PlannerMode.APF or self.walk.awaiting_vehicle or self.passing
                or self.ref != pos
                or self.horizon > self.cfg.step + 1e-9 or self.memory.version != self._memory_version):
            return 0
        step, goal = self.cfg.step, self.goal
        d = math.dist(pos, goal)
        eps = 1e-6  # the points are the one-step loop's floats; this only keeps the bounds off them
        k = min(max_steps, int((d - eps) // step), self.strategy.watch.limit - self.strategy.watch.since)
        if k < 1:
            return 0
        hits, inflated = self.memory.hits, self.memory.inflated
        reach, cell = self.cfg.danger_distance, self.memory.cell_size  # a cell more: segment_free's rounding
        # a forgetting memory clears what an empty scan sees through: no sensed cell within the sensor's range
        # of the stretch either, or the steps taken one by one would forget what the coasted ones keep
        sees = self.mission.sensor.range + cell if self.memory.forget else 0.0
        evidence = self.memory.evidence
        ux, uy = (goal[0] - pos[0]) / d, (goal[1] - pos[1]) / d

        def clear(n: int) -> bool:  # the box of the stretch of n steps: no hit within reach, no inflated cell
            end = (pos[0] + ux * n * step, pos[1] + uy * n * step)
            lo = (min(pos[0], end[0]) - eps, min(pos[1], end[1]) - eps)
            hi = (max(pos[0], end[0]) + eps, max(pos[1], end[1]) + eps)
            return (inflated.contains(lo) and inflated.contains(hi)
                    and not hits.any_in(hits.window_around((lo[0] - reach, lo[1] - reach),
                                                           (hi[0] + reach, hi[1] + reach)))
                    and not (sees and evidence.any_in(evidence.window_around((lo[0] - sees, lo[1] - sees),
                                                                             (hi[0] + sees, hi[1] + sees))))
                    and not inflated.any_in(inflated.window_around((lo[0] - cell, lo[1] - cell),
                                                                   (hi[0] + cell, hi[1] + cell))))

        # the whole stretch is the common answer in open space; near what was sensed two steps decide a
        # refusal, and only between those is the stretch halved down to what is clear
        if not clear(k):
            if k <= 2 or not clear(2):
                return 0
            n = k // 2
            while n > 2 and not clear(n):
                n //= 2
            k = max(n, 2)
        return self.traps.quiet_steps(pos, goal, step, k)

    def coast(self, times: Sequence[float]) -> list[Vec]:
        """The `step` calls at these times for a vehicle at the reference each time that senses nothing
        (at most `open_steps` of them): the same work and state as those calls, less the memory queries
        whose answer `open_steps` proved (no obstacle points, every step free). Returns the targets."""
        out = []
        self.coasting = True
        try:
            for t in times:
                self.events = []
                self.memory.scans += 1  # the empty scan this step stands for (scans count readings)
                self._take_step(t, self.ref)
                # open_steps proved these: a plain APF step that moved, nothing said
                assert self.mode is PlannerMode.APF and not self.events and self.ref != (out[-1] if out else None)
                out.append(self.ref)
        finally:
            self.coasting = False
        return out

    def path_ahead(self, pos: Sequence[float]) -> tuple[Vec, ...]:
        """The committed path from the vehicle's nearest point on it to the reference."""
        return self.walk.ahead(pos)

    def remaining_m(self, pos: Sequence[float]) -> float:
        """The planned distance left to the waypoint: the committed path, the rest of an A* path, then
        the straight line from where the plan ends."""
        if self.wp >= len(self.waypoints):
            return 0.0
        ahead = self.path_ahead(pos)
        rest = self.route[self.route_i:] if self.mode is PlannerMode.ASTAR and self.route else [ahead[-1]]
        return (path_length(ahead) + path_length(rest) + math.dist(rest[-1], self.goal))

    def extend(self, waypoints: Sequence[Sequence[float]]) -> None:
        """More waypoints after the last (a return to the start), flown with everything sensed so far."""
        self.waypoints.extend((float(w[0]), float(w[1])) for w in waypoints)
        self.through.extend(False for _ in waypoints)
        self.walk.committed = [self.ref]  # the vehicle is at the reference: no turn back on the path behind it
        if self.mode is PlannerMode.DONE:
            self.mode = self.strategy.start_mode
        self.route = []
        self.strategy.watch.reset()
        self.traps.reset()

    def retarget(self, position: Sequence[float], waypoints: Sequence[Sequence[float]]) -> None:
        """A new route from where the vehicle is, on everything sensed so far (the guard's takeover from the
        autopilot's own mission, companion/flight/guard.py): the reference restarts at the vehicle."""
        self.waypoints = [(float(w[0]), float(w[1])) for w in waypoints]
        self.through, self.passing = [False] * len(self.waypoints), []
        self.wp = 0
        self.walk.restart((float(position[0]), float(position[1])))
        self.walk.awaiting_vehicle = False
        self.mode = self.strategy.start_mode
        self.route, self.route_i, self.replan_why, self.blocked_at = [], 0, None, None
        self.strategy.local_goal = None
        self.strategy.watch.reset()
        self.traps.reset()

    @property
    def done(self) -> bool:
        return self.mode in (PlannerMode.DONE, PlannerMode.FAILED)

    @property
    def goal(self) -> Vec:
        return self.waypoints[min(self.wp, len(self.waypoints) - 1)]

    # -- what the strategies call ------------------------------------------------------------------

    def arrive_at_waypoint(self) -> None:
        """The reference is at the waypoint: it waits there until the vehicle is too, or, at one flown through,
        goes on to the next leg now (the walk pauses for this call: the offline vehicle, one step a call, takes
        the same steps as at a stop), the waypoint counted once the vehicle passes it (`_pass_waypoints`)."""
        self.ref = self.goal
        self.route = []
        if self.wp < len(self.through) and self.through[self.wp]:
            self.passing.append(self.wp)
            self.walk.paused = True
            self._next_leg(self.t_s)
            return
        self.walk.awaiting_vehicle = True

    def set_mode(self, mode: PlannerMode, t_s: float, why: str) -> None:
        if mode is not self.mode:
            self.stats.mode_switches += 1
            self.mode = mode
            self.say(t_s, why)

    def say(self, t_s: float, text: str) -> None:
        self.events.append((t_s, text))

    def fail(self, t_s: float, why: str) -> None:
        self.mode = PlannerMode.FAILED
        self.stats.failure = why
        self.say(t_s, f"planner failed: {why}")

    # -- bookkeeping ---------------------------------------------------------------------------

    def _cut_back_if_blocked(self, t_s: float, pos: Vec) -> None:
        """A new reading blocks the committed path: cut back, the reference at the last free point before it."""
        a = self.walk.cut_back_if_blocked(self.memory, pos)
        if a is None:
            return
        if self.passing and self.waypoints[self.passing[0]] not in self.walk.committed:
            self._fly_to_passed(t_s)  # cut back before a waypoint the reference flew through
        if self.mode is PlannerMode.DONE:  # the vehicle has not reached the last waypoint after all
            self.mode = self.strategy.start_mode
        if self.mode is PlannerMode.ASTAR:
            self.replan_why = "the path ahead is blocked by a new reading"
        self.traps.reset()
        self.say(t_s, f"a new reading blocks the path ahead: cut back to {fmt_point(a)}")
        self.trace()

    def _reach_waypoint(self, t_s: float) -> None:
        self.say(t_s, f"waypoint {self.wp + 1}/{len(self.waypoints)} reached at {fmt_point(self.ref)}")
        self._next_leg(t_s)

    def _next_leg(self, t_s: float) -> None:
        """The reference flies to the next waypoint (DONE after the last)."""
        self.wp += 1
        self.strategy.watch.reset()
        self.traps.reset()
        self._known_for_leg(t_s)
        if self.wp >= len(self.waypoints):
            self.mode = PlannerMode.DONE
        elif self.mode is PlannerMode.ASTAR and self.strategy.start_mode is PlannerMode.APF:
            self.set_mode(PlannerMode.APF, t_s, "waypoint reached: APF again")  # the hybrid, on a leg round

    def _known_for_leg(self, t_s: float) -> None:
        """The known map of the leg to waypoint `wp`: what reaches the altitude band that leg flies through
        (Mission.leg_band; a one-altitude mission keeps one map). Sensed cells stay (ObstacleMemory.set_known)."""
        if self.wp < len(self.waypoints) and self.memory.set_known(
                self.mission.shapes(known_only=self.known_only, band=self.mission.leg_band(self.wp))):
            lo, hi = self.mission.leg_band(self.wp)
            band = f"{lo:g} m" if lo == hi else f"{lo:g}-{hi:g} m"
            self.say(t_s, f"the leg to waypoint {self.wp + 1} flies at {band}: its known map changes")

    def trace(self) -> None:
        """The reference, where it is now and in its mode, into the trace (the planned path a plot draws)."""
        self.stats.trace.append((self.ref[0], self.ref[1], self.mode.value))
