"""What every planner algorithm does the same way, and the two methods each one answers.

An algorithm (`apf_alone.py`, `hybrid.py`, `full_map_astar.py`, `dstar_replanner.py`) is a `Strategy`, and
`Planner` calls two methods of it: `on_reading` hears that the obstacle memory changed (after the committed
path was cut back if the change blocks it), and `advance` moves the reference point one step, False when it
cannot move this call. The steps they share are here: an APF step, the progress watch, following a planned
grid path (planned by the algorithm's own `plan`), planning one from the reference with a given search
(from the vehicle's position instead when new readings closed the reference in), and holding for readings
to clear. `ToTheWaypoint` is the advance of the two that plan to the waypoint itself (full-map A*, D* Lite).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from companion.planner.apf import Trap, apf_step, attraction
from companion.planner.astar import AStarResult, Cell, warm_up
from companion.planner.dstar import DStarResult
from companion.planner.memory import CLEAR_SCANS, repulsion
from companion.planner.output import PlannerMode, fmt_point
from companion.planner.path import resample, shortcut
from companion.planner.search import nearest_free
from companion.world.geometry import Vec

if TYPE_CHECKING:
    from companion.planner.planner import Planner

_NO_FORCE = np.zeros(2)  # repulsion's answer in open space, where no obstacle point is within reach
Search = Callable[[Cell, Cell], AStarResult | DStarResult]


class Verdict(enum.Enum):
    ESCALATE = "escalate"  # half the budget without progress: plan to the waypoint itself (the hybrid)
    GIVE_UP = "give up"


class ProgressWatch:
    """Steps of the reference that brought it no nearer the waypoint (by half a step below its best)."""

    def __init__(self, give_up_steps: int, step_m: float, escalates: bool):
        self.give_up_steps, self.step_m, self.escalates = give_up_steps, step_m, escalates
        self.reset()

    def reset(self) -> None:
        """A new leg: a waypoint reached, or more waypoints."""
        self.best_m, self.since, self.escalated = math.inf, 0, False

    @property
    def escalation_steps(self) -> int:
        return self.give_up_steps // 2

    @property
    def limit(self) -> int:
        """Steps without progress before the watch acts: the hybrid escalates at half its budget."""
        return self.escalation_steps if self.escalates and not self.escalated else self.give_up_steps

    def observe(self, distance_m: float) -> Verdict | None:
        if distance_m < self.best_m - self.step_m * 0.5:
            self.best_m, self.since = distance_m, 0
            return None
        self.since += 1
        if self.escalates and not self.escalated and self.since > self.limit:
            self.escalated, self.since = True, 0
            return Verdict.ESCALATE
        if self.since > self.give_up_steps:
            return Verdict.GIVE_UP
        return None


class Strategy:
    """One planner algorithm, stepping the reference of `planner`; see the module docstring."""

    start_mode = PlannerMode.APF  # the mode of a new leg
    plans_on_the_known_map = False  # planned on the whole known map, every obstacle marked (not only the sensed)
    search_name = "A*"  # what its events call its grid search
    escalates = False  # plans to the waypoint itself after half its give-up budget without progress

    def __init__(self, planner: Planner):
        self.planner = planner
        self.watch = ProgressWatch(planner.tuning.give_up_steps, planner.cfg.step, self.escalates)
        self.local_goal: Vec | None = None  # where the planned path ends: a local goal, or the waypoint itself

    def on_reading(self, t_s: float) -> None:
        """The obstacle memory changed: what that means for the plan in hand."""
        raise NotImplementedError

    def advance(self, t_s: float) -> bool:
        """Move the reference point one step; False when it cannot move this call."""
        raise NotImplementedError

    # -- shared steps ---------------------------------------------------------------------------

    def arrive_if_near(self) -> bool:
        """APF: within one step of the waypoint, the reference goes to it and waits for the vehicle."""
        p = self.planner
        if p.mode is PlannerMode.APF and math.dist(p.ref, p.goal) < p.cfg.step:
            p.arrive_at_waypoint()
            return True
        return False

    def watch_progress(self, t_s: float) -> bool:
        """Give up after give_up_steps steps that brought the reference no nearer the goal (False)."""
        p = self.planner
        verdict = self.watch.observe(math.dist(p.ref, p.goal))
        if verdict is Verdict.ESCALATE:
            self.escalate(t_s)
        elif verdict is Verdict.GIVE_UP:
            p.fail(t_s, f"no progress toward waypoint {p.wp + 1} for {self.watch.give_up_steps} steps; "
                        f"stuck near {fmt_point(p.ref)}")
            return False
        return True

    def escalate(self, t_s: float) -> None:
        """Half the budget without progress (only a strategy whose watch escalates hears it)."""
        raise NotImplementedError

    def apf_step(self) -> tuple[Vec, Trap | None, bool]:
        """One APF step from the reference: where it leads, the trap the detector sees in it, whether it is free."""
        p = self.planner
        ref, goal, cfg = p.ref, p.goal, p.cfg
        f_att = attraction(ref, goal, cfg.attraction_gain)
        # coasting (open_steps proved it): nothing remembered within reach (no repulsion), the step free
        f_rep = _NO_FORCE if p.coasting else repulsion(p.memory, ref, cfg.repulsion_gain, cfg.danger_distance)
        f = f_att + f_rep
        nxt = apf_step(ref, f, cfg.step)
        ahead_free = p.coasting or p.memory.segment_free(ref, nxt)
        return nxt, p.traps.observe(ref, goal, f_att, f, ahead_free), ahead_free

    def follow(self, t_s: float, why_first: str) -> bool:
        """One step along the planned grid path, planned first (`why_first`) or again when a reading blocks it."""
        p = self.planner
        if not p.route and not self.plan(t_s, why_first):
            return False
        if p.replan_why is not None:
            why, p.replan_why = p.replan_why, None
            if not self.plan(t_s, why):
                return False
        if not self.route_still_free():
            if not self.plan(t_s, "path blocked by a new reading"):
                return False
        p.route_i += 1
        p.ref = p.route[p.route_i]
        if p.route_i == len(p.route) - 1:
            self.route_end(t_s)
        return True

    def route_end(self, t_s: float) -> None:
        """The reference is at the end of the planned path: the waypoint."""
        self.planner.arrive_at_waypoint()

    def plan(self, t_s: float, why: str) -> bool:
        """Plan a grid path from the reference to where this algorithm goes; False when there is none now."""
        raise NotImplementedError

    def plan_to(self, t_s: float, why: str, target: Vec, full: bool, search: Search) -> bool:
        """Plan from the reference point to `target` with `search` (start and goal cells as given), the path
        shortcut and resampled to steps; `full`: the target is the waypoint itself."""
        p = self.planner
        grid = p.memory.inflated
        start_cell = nearest_free(grid.occupied, grid.cell_of(p.ref))
        goal_cell = nearest_free(grid.occupied, grid.cell_of(target))
        p.stats.astar_runs += 1
        p.say(t_s, f"{self.search_name} run {p.stats.astar_runs}: {why}, from {fmt_point(p.ref)} to "
                   f"{fmt_point(target)}")
        result = search(start_cell, goal_cell) if start_cell is not None and goal_cell is not None else None
        if result is None or not result.found:
            if p.vehicle is not None and math.dist(p.vehicle, p.ref) > grid.cell_size:
                # the reference is in a pocket that new readings closed in ahead of the vehicle: plan again
                # from where the vehicle is, whose way there was free
                p.say(t_s, f"no path from the reference {fmt_point(p.ref)}: planning from the vehicle")
                p.walk.restart(p.vehicle)
                p.vehicle = None  # once
                return self.plan(t_s, why)
            if self.hold_for_readings(t_s, target):
                return False
            p.fail(t_s, f"no path from {fmt_point(p.ref)} to {fmt_point(target)} ({why})")
            return False
        p.blocked_at = None
        points = [grid.center_of(c) for c in result.path]
        end = target if grid.is_free(target) else points[-1]
        points = [p.ref, *points[1:-1], end]  # from where we are to exactly where we are going
        p.route = resample(shortcut(points, grid), p.cfg.step)
        p.route_i = 0
        self.local_goal = p.route[-1] if not full else p.goal
        if full:
            p.route[-1] = p.goal
        return True

    def hold_for_readings(self, t_s: float, target: Vec) -> bool:
        """No path, but the memory forgets: hold where the reference is for as many scans as clear any
        sensed cell seen through (a false return across the way is gone after a few), then give up. True
        while holding; the plan is tried again each step."""
        p = self.planner
        if not p.memory.forget:
            return False
        if p.blocked_at is None:
            p.blocked_at = p.memory.scans
            p.say(t_s, f"no path from {fmt_point(p.ref)} to {fmt_point(target)}: holding for up to "
                       f"{CLEAR_SCANS} scans, for readings to clear what blocks it")
        return p.memory.scans - p.blocked_at < CLEAR_SCANS

    def route_still_free(self) -> bool:
        """Is the planned path free where the vehicle is about to fly (the next `replan_horizon` metres)?

        Only the near part is checked: the far end of a path round a half-seen obstacle is blocked
        again with every new reading, and replanning for each would scan the same patch over and
        over. The far part is checked when the vehicle gets there.
        """
        p = self.planner
        rest = p.route[p.route_i:]
        near = rest[: int(math.ceil(p.replan_horizon / p.cfg.step)) + 1]
        return p.memory.polyline_free(near)


class ToTheWaypoint(Strategy):
    """An algorithm that plans to the waypoint itself and follows that path (full-map A*, D* Lite)."""

    start_mode = PlannerMode.ASTAR

    def __init__(self, planner: Planner):
        super().__init__(planner)
        warm_up()  # the A* kernel's JIT compile or cache load, here rather than at the first obstacle

    def advance(self, t_s: float) -> bool:
        if not self.watch_progress(t_s):
            return False
        return self.follow(t_s, "full-map A* to the waypoint")
