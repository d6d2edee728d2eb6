"""The paper's hybrid planner (section 3): APF as the global planner, A* as a local one.

1. Fly by APF, one fixed step along the resultant force.
2. When an obstacle is sensed within one step ahead (or APF is trapped: stall, oscillation),
   stop there, one step before it.
3. Run A* from that point to a local goal just past the obstacle: the first free point beyond
   it on the line toward the goal (fig. 7's fix: A* never runs on to a far goal).
4. Follow the A* path; once at the local goal, APF takes over again.
5. A waypoint is reached when it is less than one step away.

The same `Planner` also runs the baselines: `apf` (APF alone, which stays in its trap), `astar` (A*
over the whole known map) and `dstar` (D* Lite, `dstar.py`, to the waypoint on the sensed map with
unknown cells free, its search repaired and its path re-derived when a new reading blocks it: the
classic for unknown terrain). With `local_replan: "repair"` the hybrid's local planner keeps the local
goal of an A* leg and one D* Lite search for it, repaired when a reading blocks its path, instead of a
fresh A* each time. It is pure and deterministic: it is handed time, the
vehicle's position and the range readings, and hands back the next position target. It keeps a
reference point that walks the planned path, and the path it has walked that the vehicle has not
yet flown (`PlannerOutput.path`). In flight that committed path reaches up to `horizon` metres
ahead of the vehicle, the braking distance at cruise speed and some; `profile.py` turns it into a
speed and a setpoint. Offline (an ideal vehicle that reaches each target) it advances one step a call.

The committed path is only ever walked in free space of the obstacle memory; when a new reading
blocks it, it is cut back to the last free point before the block (the vehicle brakes for that
end) and planned again from there. A waypoint counts once the vehicle itself is within
`acceptance_m` of it: the reference waits there until then.

Hysteresis, so it neither flips modes nor sides in front of an obstacle: an A* path is kept as
long as it stays free in the memory (it is not replanned on every new reading), a replan starts
from where the reference already is (so it keeps the side it has taken), and after an A* leg the
trap detector starts afresh, so APF gets a full window of steps before a stall can be declared.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.planner.apf import TrapDetector, apf_step, attraction, repulsion
from companion.planner.astar import AStarResult, Cell, astar, compiled, warm_up
from companion.planner.dstar import DStarLite, DStarResult
from companion.planner.memory import CLEAR_SCANS, ObstacleMemory
from companion.planner.profile import ACCEL_SHARE, REACTION_S, project
from companion.world.geometry import OccupancyGrid, RangeScan, Vec, Window, path_length
from companion.world.mission import Mission

_NO_FORCE = np.zeros(2)  # repulsion's answer in open space, where no obstacle point is within reach
GLOBAL = ("astar", "dstar")  # the algorithms that plan to the waypoint itself, not to a local goal


class Mode(enum.Enum):
    APF = "APF"
    ASTAR = "A*"
    DONE = "DONE"
    FAILED = "FAILED"


@dataclass(frozen=True)
class PlannerOutput:
    target: Vec  # the position target, x north / y east, m
    mode: Mode
    waypoint_index: int  # the waypoint being flown to; len(waypoints) once all are reached
    events: tuple[str, ...] = ()
    path: tuple[Vec, ...] = ()  # the committed path from the vehicle's nearest point on it to the target
    stops: tuple[Vec, ...] = ()  # points of `path` where the vehicle stops: where APF met an obstacle ahead


@dataclass
class PlannerStats:
    astar_runs: int = 0
    cells_expanded: int = 0
    mode_switches: int = 0
    # the cells A* expanded (the grey area), a bool mask over the memory's grid; kept only when asked
    # (`Planner(keep_scanned=True)`, for a plot): `cells_expanded` is the count, always kept
    scanned: np.ndarray | None = None
    trace: list[tuple[float, float, str]] = field(default_factory=list)  # reference points and their mode
    failure: str | None = None


class Planner:
    """Drives one algorithm ('hybrid', 'apf' or 'astar') for a mission; see the module docstring."""

    def __init__(self, mission: Mission, known_map: bool = False, lookahead_m: float | None = None,
                 max_advances: int = 8, give_up_steps: int = 600, acceptance_m: float | None = None,
                 keep_scanned: bool = False):
        cfg = mission.planner
        self.mission, self.cfg = mission, cfg
        self.algorithm = cfg.algorithm
        self.waypoints: list[Vec] = [tuple(map(float, w)) for w in mission.waypoints]
        # the full-map A* baseline plans on the whole known map: that is what it is compared as
        known = mission.shapes(known_only=not (known_map or self.algorithm == "astar"))
        self.memory = ObstacleMemory(mission.world.bounds, cfg.cell_size, mission.inflation_m, known, cfg.forget)
        if lookahead_m is None:  # offline: the ideal vehicle is always at the reference, one step a call
            self.horizon = cfg.step
        else:  # in flight: at least the braking distance at cruise speed, after reacting, and two steps
            v, a = mission.vehicle.max_speed, mission.vehicle.max_acceleration * ACCEL_SHARE  # as profile.py
            self.horizon = max(lookahead_m, v * v / (2.0 * a) + v * REACTION_S + 2.0 * cfg.step)
        self.replan_horizon = self.horizon + 3 * cfg.step
        self.max_advances = max_advances
        # a waypoint counts only once the vehicle itself is this near it
        self.acceptance_m = cfg.step if acceptance_m is None else acceptance_m
        self._await_vehicle = False  # the reference waits at a waypoint for the vehicle
        self.give_up_steps = give_up_steps
        self.stats = PlannerStats()
        self.keep_scanned = keep_scanned  # may be set until the first A* run (a shell that plots does)
        if self.algorithm != "apf":
            warm_up()  # the A* kernel's JIT compile or cache load, here rather than at the first obstacle
        self.traps = TrapDetector(cfg.step)
        self.mode = Mode.ASTAR if self.algorithm in GLOBAL else Mode.APF
        self.wp = 0
        self.ref: Vec | None = None
        self._committed: list[Vec] = []  # walked by the reference, not yet flown: [behind the vehicle, ..., ref]
        self._stops: list[Vec] = []  # committed points where APF met an obstacle ahead and A* took over
        self._path: list[Vec] = []
        self._path_i = 0
        self._replan: str | None = None  # why the A* path must be planned again before it is followed
        self._vehicle: Vec | None = None  # the vehicle's position at this step
        self._local_goal: Vec | None = None
        self._best_dist = math.inf
        self._since_progress = 0
        # the hybrid after half its give-up budget without progress: A* to the waypoint itself on the sensed map
        self._escalated = False
        self._memory_version = self.memory.version
        self._events: list[str] = []
        # D* Lite (dstar, or the hybrid with local_replan "repair"): the search kept for the current goal cell,
        # the memory version it has been told about, and the cells of its last path, (n, 2)
        self._repair = self.algorithm == "hybrid" and cfg.local_replan == "repair"
        self._search: DStarLite | None = None
        self._search_version = 0
        self._search_cells: np.ndarray | None = None
        self._blocked_at: int | None = None  # memory.scans when no path was first found: holding since then
        self._open = False  # in `coast`: the memory queries of an APF step are known to be empty/free

    # -- the one entry point -------------------------------------------------------------------

    def step(self, t_s: float, position: Sequence[float], yaw_rad: float = 0.0,
             scan: RangeScan | None = None) -> PlannerOutput:
        """Take the vehicle's position (x north, y east, m) and a scan taken there; return the target."""
        self._events = []
        pos = (float(position[0]), float(position[1]))
        if scan is not None:
            self.memory.add_scan(pos, yaw_rad, scan)
        self._take_step(t_s, pos)
        ahead = self.path_ahead(pos)
        return PlannerOutput(self.ref, self.mode, self.wp, tuple(self._events), ahead,
                             tuple(p for p in self._stops if p in ahead[1:]))

    def _take_step(self, t_s: float, pos: Vec) -> None:
        """One step's work after the scan is in the memory: `step` and `coast` share it."""
        if self.ref is None:
            self.ref = pos
            self._committed = [pos]
            self._trace()
        self._trim(pos)
        self._vehicle = pos  # where a replan can start if the reference's pocket closes (see _plan)
        if self.memory.version != self._memory_version:
            self._memory_version = self.memory.version
            self._cut_back_if_blocked(t_s, pos)
            if self._replan is None and self.mode is Mode.ASTAR and self._dstar_blocked():
                self._replan = "a new reading blocks the path"
        if self._await_vehicle and math.dist(pos, self.ref) <= self.acceptance_m:
            self._await_vehicle = False
            if self.wp < len(self.waypoints) and math.dist(self.ref, self.goal) < 1e-9:
                self._reach_waypoint()
        advances = 0
        while (not self._await_vehicle and self.mode not in (Mode.DONE, Mode.FAILED) and advances < self.max_advances
               and self._ahead_m(pos) < self.horizon - 1e-9):
            if not self._advance(t_s):
                break
            advances += 1
            if self.ref != self._committed[-1]:
                self._committed.append(self.ref)
            self._trace()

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
        if (max_steps < 1 or self.mode is not Mode.APF or self._await_vehicle or self.ref != pos
                or self.horizon > self.cfg.step + 1e-9 or self.memory.version != self._memory_version):
            return 0
        step, goal = self.cfg.step, self.goal
        d = math.dist(pos, goal)
        eps = 1e-6  # the points are the one-step loop's floats; this only keeps the bounds off them
        k = min(max_steps, int((d - eps) // step), self._watch_limit() - self._since_progress)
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
        self._open = True
        try:
            for t in times:
                self._events = []
                self.memory.scans += 1  # the empty scan this step stands for (scans count readings)
                self._take_step(t, self.ref)
                # open_steps proved these: a plain APF step that moved, nothing said
                assert self.mode is Mode.APF and not self._events and self.ref != (out[-1] if out else None)
                out.append(self.ref)
        finally:
            self._open = False
        return out

    def path_ahead(self, pos: Sequence[float]) -> tuple[Vec, ...]:
        """The committed path from the vehicle's nearest point on it to the reference."""
        i, foot = project(self._committed, pos)
        return (foot, *self._committed[i + 1:])

    def remaining_m(self, pos: Sequence[float]) -> float:
        """The planned distance left to the waypoint: the committed path, the rest of an A* path, then
        the straight line from where the plan ends."""
        if self.wp >= len(self.waypoints):
            return 0.0
        ahead = self.path_ahead(pos)
        rest = self._path[self._path_i:] if self.mode is Mode.ASTAR and self._path else [ahead[-1]]
        return (path_length(ahead) + path_length(rest) + math.dist(rest[-1], self.goal))

    def _ahead_m(self, pos: Vec) -> float:
        return path_length(self.path_ahead(pos)) if len(self._committed) > 1 else math.dist(pos, self.ref)

    def _trim(self, pos: Vec) -> None:
        """Forget the committed points the vehicle has flown past."""
        i, _ = project(self._committed, pos)
        if i > 0:
            del self._committed[:i]
            self._stops = [p for p in self._stops if p in self._committed[1:]]

    def _cut_back_if_blocked(self, t_s: float, pos: Vec) -> None:
        """A new reading blocks the committed path: cut it back to the last free point before the block.

        A segment that starts inside the inflated memory is a way out of it (a replan from a point a new
        reading covered), not a block; the first segment from a free point into it is.
        """
        i, foot = project(self._committed, pos)
        ahead = [foot, *self._committed[i + 1:]]
        for k in range(len(ahead) - 1):
            a, b = ahead[k], ahead[k + 1]
            if self.memory.is_free(a) and not self.memory.segment_free(a, b):
                self._committed = [*self._committed[:i + 1], *ahead[:k + 1]]
                self.ref = a
                self._await_vehicle = False
                if self.mode is Mode.DONE:  # the vehicle has not reached the last waypoint after all
                    self.mode = Mode.ASTAR if self.algorithm in GLOBAL else Mode.APF
                if self.mode is Mode.ASTAR:
                    self._replan = "the path ahead is blocked by a new reading"
                self.traps.reset()
                self._events.append(f"t={t_s:.2f}s a new reading blocks the path ahead: cut back to {_fmt(a)}")
                self._trace()
                return

    def extend(self, waypoints: Sequence[Sequence[float]]) -> None:
        """More waypoints after the last (a return to the start), flown with everything sensed so far."""
        self.waypoints.extend((float(w[0]), float(w[1])) for w in waypoints)
        self._committed = [self.ref]  # the vehicle is at the reference: no turn back on the path behind it
        if self.mode is Mode.DONE:
            self.mode = Mode.ASTAR if self.algorithm in GLOBAL else Mode.APF
        self._path, self._best_dist, self._since_progress, self._escalated = [], math.inf, 0, False
        self.traps.reset()

    @property
    def done(self) -> bool:
        return self.mode in (Mode.DONE, Mode.FAILED)

    @property
    def goal(self) -> Vec:
        return self.waypoints[min(self.wp, len(self.waypoints) - 1)]

    # -- one step of the reference point -------------------------------------------------------

    def _advance(self, t_s: float) -> bool:
        """Move the reference point one step; False when it cannot move this call."""
        assert self.ref is not None
        if math.dist(self.ref, self.goal) < self.cfg.step and self.mode is Mode.APF:
            self._arrive_at_waypoint()
            return True
        if not self._watch_progress(t_s):
            return False
        if self.mode is Mode.ASTAR:
            return self._advance_astar(t_s)
        return self._advance_apf(t_s)

    def _advance_apf(self, t_s: float) -> bool:
        ref, goal, cfg = self.ref, self.goal, self.cfg
        f_att = attraction(ref, goal, cfg.attraction_gain)
        # coasting (open_steps proved it): nothing remembered within reach (no repulsion), the step free
        f_rep = _NO_FORCE if self._open else repulsion(
            ref, self.memory.obstacle_points(ref, cfg.danger_distance), cfg.repulsion_gain, cfg.danger_distance)
        f = f_att + f_rep
        nxt = apf_step(ref, f, cfg.step)
        ahead_free = self._open or self.memory.segment_free(ref, nxt)
        trap = self.traps.observe(ref, goal, f_att, f, ahead_free)
        if trap is None:
            self.ref = nxt
            return True
        if self.algorithm == "apf":
            if ahead_free:  # APF alone has no way out: it keeps stepping, stalled or oscillating
                self.ref = nxt
                return True
            return False
        why = "obstacle within one step ahead" if not ahead_free else f"APF trapped ({trap.value})"
        return self._switch_to_astar(t_s, why)

    def _advance_astar(self, t_s: float) -> bool:
        if not self._path and not self._plan(t_s, "A* to the waypoint" if self._escalated else
                                             "full-map A* to the waypoint"):
            return False
        if self._replan is not None:
            why, self._replan = self._replan, None
            if not self._plan(t_s, why):
                return False
        if not self._path_still_free():
            if not self._plan(t_s, "path blocked by a new reading"):
                return False
        self._path_i += 1
        self.ref = self._path[self._path_i]
        if self._path_i == len(self._path) - 1:  # at the local goal (or the waypoint)
            if self._local_goal is not None and math.dist(self._local_goal, self.goal) < 1e-9:
                self._arrive_at_waypoint()
            elif self.algorithm == "hybrid":
                self._set_mode(Mode.APF, t_s, f"past the obstacle at {_fmt(self.ref)}: APF again")
                self.traps.reset()
        return True

    # -- A* as the local planner ---------------------------------------------------------------

    def _switch_to_astar(self, t_s: float, why: str) -> bool:
        """Stop here, one step before the obstacle, and plan round it (the paper's step 2-3).

        The vehicle stops here, as the paper has it (`PlannerOutput.stops`): the A* path turns sharply away
        from the obstacle ahead, and an autopilot carries its speed past a turn (ArduPilot by ~1 m at 1 m/s),
        toward the obstacle. From rest the turn costs about a second.
        """
        self._events.append(f"t={t_s:.2f}s {why} at {_fmt(self.ref)}")
        if not self._plan(t_s, why):
            return False
        self._stops.append(self.ref)
        self._set_mode(Mode.ASTAR, t_s, f"A* to local goal {_fmt(self._local_goal)}")
        return False

    def _plan(self, t_s: float, why: str) -> bool:
        """Plan from the reference point to a local goal (hybrid) or to the waypoint (full A*, or the hybrid
        once its local goals have led nowhere: `_watch_progress`)."""
        grid = self.memory.inflated
        full = self._global
        target = self.goal if full else self._pick_local_goal(self.ref, self.goal)
        if not full and self.mode is Mode.ASTAR and target == self.goal:
            # replanning, and nothing sensed blocks the line to the goal any more: we are past it
            self._set_mode(Mode.APF, t_s, f"past the obstacle at {_fmt(self.ref)}: APF again")
            self.traps.reset()
            self._path = [self.ref, self.ref]
            self._path_i = 0
            return True
        if (self._repair and self.mode is Mode.ASTAR and self._local_goal is not None
                and grid.is_free(self._local_goal)):
            target = self._local_goal  # the same leg: keep its local goal, so its search can be repaired
        start_cell = _nearest_free(grid.occupied, grid.cell_of(self.ref))
        goal_cell = _nearest_free(grid.occupied, grid.cell_of(target))
        self.stats.astar_runs += 1
        name = "D* Lite" if self.algorithm == "dstar" else "A*"
        self._events.append(f"{name} run {self.stats.astar_runs}: {why}, from {_fmt(self.ref)} to {_fmt(target)}")
        result = None
        if start_cell is not None and goal_cell is not None and (self.algorithm == "dstar" or self._repair):
            result = self._repaired_search(start_cell, goal_cell, full)
        elif start_cell is not None and goal_cell is not None:
            margin = int(math.ceil(self.cfg.astar_margin / grid.cell_size))
            if full:  # room for the detours A* tries on the full map, so one window is nearly always enough
                margin = max(margin, int(math.dist(start_cell, goal_cell) / 4))
            while True:
                window = _window(start_cell, goal_cell, margin, grid.shape)
                if self.keep_scanned and self.stats.scanned is None:
                    self.stats.scanned = np.zeros(grid.shape, dtype=bool)
                result = _astar_in_window(grid, start_cell, goal_cell, window,
                                          self.stats.scanned if self.keep_scanned else None)
                self.stats.cells_expanded += result.expanded
                if window == (0, 0, *grid.shape):
                    break
                if result.found and (not full or _shortest_of_all(window, start_cell, goal_cell, result.cost,
                                                                  grid.shape)):
                    break
                margin *= 2  # the obstacle is bigger than the window (full map: or may be): widen it
        if result is None or not result.found:
            if self._vehicle is not None and math.dist(self._vehicle, self.ref) > grid.cell_size:
                # the reference is in a pocket that new readings closed in ahead of the vehicle: plan again
                # from where the vehicle is, whose way there was free
                self._events.append(f"no path from the reference {_fmt(self.ref)}: planning from the vehicle")
                self.ref = self._vehicle
                self._committed, self._stops = [self.ref], []
                self._vehicle = None  # once
                return self._plan(t_s, why)
            if self._hold_for_readings(target):
                return False
            self._fail(f"no path from {_fmt(self.ref)} to {_fmt(target)} ({why})")
            return False
        self._blocked_at = None
        points = [grid.center_of(c) for c in result.path]
        end = target if grid.is_free(target) else points[-1]
        points = [self.ref, *points[1:-1], end]  # from where we are to exactly where we are going
        self._path = _resample(_shortcut(points, grid), self.cfg.step)
        self._path_i = 0
        self._local_goal = self._path[-1] if not full else self.goal
        if full:
            self._path[-1] = self.goal
        return True

    def _hold_for_readings(self, target: Vec) -> bool:
        """No path, but the memory forgets: hold where the reference is for as many scans as clear any
        sensed cell seen through (a false return across the way is gone after a few), then give up. True
        while holding; the plan is tried again each step."""
        if not self.memory.forget:
            return False
        if self._blocked_at is None:
            self._blocked_at = self.memory.scans
            self._events.append(f"no path from {_fmt(self.ref)} to {_fmt(target)}: holding for up to "
                                f"{CLEAR_SCANS} scans, for readings to clear what blocks it")
        return self.memory.scans - self._blocked_at < CLEAR_SCANS

    def _repaired_search(self, start: Cell, goal: Cell, full: bool) -> DStarResult:
        """D* Lite, one search per goal cell, told the cells that changed since its last run and repaired.

        dstar: to the waypoint over the whole map. The hybrid with local_replan "repair": to the local goal,
        on the window A* would search, widened (its search kept, not restarted) while it holds no path."""
        grid = self.memory.inflated
        margin = int(math.ceil(self.cfg.astar_margin / grid.cell_size))
        d = self._search
        if d is None or d.goal != goal:  # a new goal: a new search, on the grid as it is now
            window = None if full else _window(start, goal, margin, grid.shape)
            d, changed = DStarLite(grid.occupied, goal, window), np.zeros((0, 2), dtype=int)
            self._search = d
        else:
            changed = self.memory.changed_cells(self._search_version)
        self._search_version = self.memory.version
        if not d.inside(start):
            d.grow(_window(start, goal, margin, grid.shape), grid.occupied)
        while True:
            result = d.replan(start, grid.occupied, changed)
            changed = ()
            self.stats.cells_expanded += result.expanded
            if result.found or d.window == (0, 0, *grid.shape):
                self._search_cells = np.array(result.path) if result.found else None
                return result
            margin *= 2  # the obstacle is bigger than the window: widen it, keeping what was searched
            d.grow(_window(start, goal, margin, grid.shape), grid.occupied)

    def _dstar_blocked(self) -> bool:
        """dstar: does a new reading block D* Lite's last path anywhere? Then it is repaired and the path
        re-derived. A change that leaves the path free only made other ways dearer: it is still a shortest one."""
        cells = self._search_cells
        return (self.algorithm == "dstar" and cells is not None
                and bool(self.memory.inflated.occupied[cells[:, 0], cells[:, 1]].any()))

    def _pick_local_goal(self, origin: Vec, goal: Vec) -> Vec:
        """The first free point beyond the obstacle on the line to the goal, plus one step of room.

        "Beyond the obstacle" means beyond the last stretch of the line that the obstacle it meets first
        covers (the sensed cells connected to that first blocked one): the line may cross the pocket of a
        U and its far wall, and a local goal in the pocket would lead A* back into the trap. "Free" means
        a free stretch of the line at least as long as the vehicle is wide with its margins (two inflation
        radii): a sliver between the two sensed faces of a thin wall, whose inside was never seen, is not
        past the obstacle; it is usually sealed off, and A* would flood the map to learn that.
        """
        d = math.dist(origin, goal)
        if d < 1e-9:
            return goal
        ux, uy = (goal[0] - origin[0]) / d, (goal[1] - origin[1]) / d
        grid = self.memory.inflated
        s_all = np.arange(0.0, d, self.memory.cell_size / 2.0)
        xs, ys = origin[0] + ux * s_all, origin[1] + uy * s_all
        inside = ((xs >= grid.origin[0]) & (xs < grid.origin[0] + grid.shape[0] * grid.cell_size)
                  & (ys >= grid.origin[1]) & (ys < grid.origin[1] + grid.shape[1] * grid.cell_size))
        ci = np.clip(((xs - grid.origin[0]) // grid.cell_size).astype(int), 0, grid.shape[0] - 1)
        cj = np.clip(((ys - grid.origin[1]) // grid.cell_size).astype(int), 0, grid.shape[1] - 1)
        blocked = ~inside | grid.occupied[ci, cj]  # outside the map is no way through either
        if not blocked.any():
            return goal  # nothing blocks the line (APF was trapped by repulsion alone)
        first = int(np.argmax(blocked))
        last = first
        while last + 1 < len(blocked) and blocked[last + 1]:
            last += 1
        if blocked[last + 1:].any():  # more blocked stretches beyond: which of them are the same obstacle?
            m = self.cfg.astar_margin
            lo = (min(origin[0], goal[0]) - m, min(origin[1], goal[1]) - m)
            hi = (max(origin[0], goal[0]) + m, max(origin[1], goal[1]) + m)
            comp = self.memory.same_obstacle((xs[first], ys[first]), lo, hi)
            w = grid.window_around(lo, hi)
            for k in np.flatnonzero(blocked[last + 1:]) + last + 1:
                i, j = ci[k] - w[0], cj[k] - w[1]
                if 0 <= i < comp.shape[0] and 0 <= j < comp.shape[1] and comp[i, j]:
                    last = int(k)
        room = 2.0 * self.memory.grow_m
        free_from = None  # where the current free stretch past the obstacle began
        # only the samples from the obstacle on to the first free stretch are read (not the whole line's:
        # a leg of a kilometre world is thousands)
        for k in range(last + 1, len(s_all)):
            s = float(s_all[k])
            if blocked[k]:
                free_from = None
                continue
            free_from = s if free_from is None else free_from
            if s - free_from >= room:
                s_goal = min(free_from + self.cfg.step, d)
                return origin[0] + ux * s_goal, origin[1] + uy * s_goal
        return goal  # the goal is right behind the obstacle

    def _path_still_free(self) -> bool:
        """Is the A* path free where the vehicle is about to fly (the next `replan_horizon` metres)?

        Only the near part is checked: the far end of a path round a half-seen obstacle is blocked
        again with every new reading, and replanning for each would scan the same patch over and
        over. The far part is checked when the vehicle gets there.
        """
        rest = self._path[self._path_i:]
        near = rest[: int(math.ceil(self.replan_horizon / self.cfg.step)) + 1]
        return all(self.memory.segment_free(a, b) for a, b in zip(near, near[1:], strict=False))

    # -- bookkeeping ---------------------------------------------------------------------------

    def _arrive_at_waypoint(self) -> None:
        """The reference is at the waypoint: it waits there until the vehicle is too."""
        self.ref = self.goal
        self._await_vehicle = True
        self._path = []

    def _reach_waypoint(self) -> None:
        self._events.append(f"waypoint {self.wp + 1}/{len(self.waypoints)} reached at {_fmt(self.ref)}")
        self.wp += 1
        self._best_dist, self._since_progress, self._escalated = math.inf, 0, False
        self.traps.reset()
        if self.wp >= len(self.waypoints):
            self.mode = Mode.DONE
        elif self.mode is Mode.ASTAR and self.algorithm == "hybrid":
            self._set_mode(Mode.APF, 0.0, "waypoint reached: APF again")

    @property
    def _global(self) -> bool:
        """Planning to the waypoint itself, not to a local goal."""
        return self.algorithm in GLOBAL or self._escalated

    @property
    def _may_escalate(self) -> bool:
        return self.algorithm == "hybrid" and not self._escalated

    def _watch_limit(self) -> int:
        """Steps without progress before the watch acts: the hybrid escalates at half its budget."""
        return self.give_up_steps // 2 if self._may_escalate else self.give_up_steps

    def _watch_progress(self, t_s: float) -> bool:
        """Give up after give_up_steps steps that brought the reference no nearer the goal.

        The hybrid's local goals (the first free point past the obstacle on the line to the goal) can lead it
        round and round a cluttered patch whose way out is away from the goal: after half the budget it plans
        A* to the waypoint itself on what it has sensed (unknown cells free), replanned as readings block it,
        and the watch starts again for that. Only then does it give up.
        """
        d = math.dist(self.ref, self.goal)
        if d < self._best_dist - self.cfg.step * 0.5:
            self._best_dist, self._since_progress = d, 0
            return True
        self._since_progress += 1
        if self._may_escalate and self._since_progress > self._watch_limit():
            why = (f"no progress toward waypoint {self.wp + 1} for {self._watch_limit()} steps: "
                   f"A* to the waypoint itself from {_fmt(self.ref)}")
            self._escalated, self._since_progress = True, 0
            self._path, self._local_goal = [], None
            if self.mode is Mode.ASTAR:  # already in A* (to a local goal): no switch, but it is news
                self._say(t_s, why)
            else:
                self._set_mode(Mode.ASTAR, t_s, why)
            return True
        if self._since_progress > self.give_up_steps:
            self._fail(f"no progress toward waypoint {self.wp + 1} for {self.give_up_steps} steps; "
                       f"stuck near {_fmt(self.ref)}")
            return False
        return True

    def _set_mode(self, mode: Mode, t_s: float, why: str) -> None:
        if mode is not self.mode:
            self.stats.mode_switches += 1
            self.mode = mode
            self._say(t_s, why)

    def _say(self, t_s: float, why: str) -> None:
        self._events.append(f"t={t_s:.2f}s {why}")  # the shell swaps this stamp for its own

    def _fail(self, why: str) -> None:
        self.mode = Mode.FAILED
        self.stats.failure = why
        self._events.append(f"planner failed: {why}")

    def _trace(self) -> None:
        self.stats.trace.append((self.ref[0], self.ref[1], self.mode.value))


def _fmt(p: Sequence[float] | None) -> str:
    return "?" if p is None else f"({p[0]:.1f}, {p[1]:.1f})"


def _window(a: Cell, b: Cell, margin: int, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    return (max(min(a[0], b[0]) - margin, 0), max(min(a[1], b[1]) - margin, 0),
            min(max(a[0], b[0]) + margin + 1, shape[0]), min(max(a[1], b[1]) + margin + 1, shape[1]))


def _astar_in_window(grid: OccupancyGrid, start: Cell, goal: Cell, window: Window,
                     scanned: np.ndarray | None = None) -> AStarResult:
    """A* on the dense array of one window of the tiled grid (the window's cost, not the world's), its
    cells shifted back to the grid's; the expanded cells marked into `scanned` (grid-shaped) if given."""
    i0, j0, i1, j1 = window
    result = astar(grid.window(window), (start[0] - i0, start[1] - j0), (goal[0] - i0, goal[1] - j0),
                   scanned=scanned is not None)
    if result.path is not None:
        result.path = [(i + i0, j + j0) for i, j in result.path]
    if scanned is not None and result.scanned is not None:
        scanned[i0:i1, j0:j1] |= result.scanned
    return result


def _shortest_of_all(window: Window, start: Cell, goal: Cell, cost: float, shape: tuple[int, int]) -> bool:
    """Is a path of this cost, found inside the window, the shortest on the whole grid as well?

    A path that leaves the window passes a cell just outside it, and costs at least the octile distance
    start -> that cell -> goal (octile is the exact cost on a free grid). The least of those lies on the
    ring of cells round the window, beside it (moving a cell toward the window lowers both terms). So
    when no ring cell beats the cost, no path outside does: full-map A* can search a window round start
    and goal, widened only while that is not proven, and find the full map's shortest cost.
    """
    i0, j0, i1, j1 = window
    ring_i, ring_j = np.arange(i0, i1), np.arange(j0, j1)
    cells = [np.column_stack([np.full(len(ring_j), i), ring_j]) for i in (i0 - 1, i1) if 0 <= i < shape[0]]
    cells += [np.column_stack([ring_i, np.full(len(ring_i), j)]) for j in (j0 - 1, j1) if 0 <= j < shape[1]]
    if not cells:
        return True  # the window is the whole grid
    ring = np.concatenate(cells)

    def octile(a: np.ndarray, b: Cell) -> np.ndarray:
        dx, dy = np.abs(a[:, 0] - b[0]), np.abs(a[:, 1] - b[1])
        return dx + dy + (math.sqrt(2.0) - 2.0) * np.minimum(dx, dy)

    return bool(np.min(octile(ring, start) + octile(ring, goal)) >= cost - 1e-9)


def _nearest_free(occupied: np.ndarray, cell: Cell, max_ring: int = 12) -> Cell | None:
    """The cell itself if free, else the nearest free cell on growing square rings (row-major ties)."""
    if not occupied[cell]:
        return cell
    nx, ny = occupied.shape
    for r in range(1, max_ring + 1):
        best = None
        for i in range(cell[0] - r, cell[0] + r + 1):
            for j in range(cell[1] - r, cell[1] + r + 1):
                if max(abs(i - cell[0]), abs(j - cell[1])) != r or not (0 <= i < nx and 0 <= j < ny):
                    continue
                if not occupied[i, j]:
                    d = math.hypot(i - cell[0], j - cell[1])
                    if best is None or d < best[0]:
                        best = (d, (i, j))
        if best is not None:
            return best[1]
    return None


def _shortcut(points: list[Vec], grid: OccupancyGrid) -> list[Vec]:
    """Line-of-sight smoothing: from each anchor, skip ahead while the straight segment stays free.

    With the compiled kernel the whole loop is one call over the grid (the same traversal as
    `grid.segment_free`, float for float); without it, the same loop in Python.
    """
    kernel = compiled()
    if kernel is not None and len(points) > 2:
        pts = np.asarray(points, dtype=np.float64)
        # the dense window of the points' box and a ring round it: every cell a segment between them reads
        lo, hi = grid.cell_of(pts.min(axis=0)), grid.cell_of(pts.max(axis=0))
        w = grid.clip((lo[0] - 1, lo[1] - 1, hi[0] + 2, hi[1] + 2))
        keep = kernel.shortcut(np.ascontiguousarray(grid.window(w)), w[0], w[1], *grid.shape,
                               grid.origin[0], grid.origin[1], grid.cell_size,
                               np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]))
        return [points[k] for k in keep.tolist()]
    segment_free = grid.segment_free
    out = [points[0]]
    anchor = 0
    k = 1
    while k < len(points):
        if k + 1 < len(points) and segment_free(points[anchor], points[k + 1]):
            k += 1
            continue
        out.append(points[k])
        anchor = k
        k += 1
    return out


def _resample(points: list[Vec], step: float) -> list[Vec]:
    """The polyline's vertices plus even subdivisions of each segment, no two points over `step` apart."""
    out = [points[0]]
    for a, b in zip(points, points[1:], strict=False):
        n = math.ceil(math.dist(a, b) / step - 1e-9)
        out.extend((a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n) for k in range(1, n + 1))
    return out if len(out) > 1 else [out[0], out[0]]  # a path is at least "from here to here"
