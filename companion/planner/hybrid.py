"""The paper's hybrid planner (section 3): APF as the global planner, A* as a local one.

1. Fly by APF, one fixed step along the resultant force.
2. When an obstacle is sensed within one step ahead (or APF is trapped: stall, oscillation),
   stop there, one step before it. (Ours in flight: where the vehicle is still more than
   `Tuning.switch_room_m` behind that point, the A* leg starts that far back instead, and the
   vehicle turns onto it without stopping: an autopilot carries its speed on through a turn, and
   that room is where it carries it. Offline the ideal vehicle is at the reference: the paper's stop.)
3. Run A* from that point to a local goal just past the obstacle: the first free point beyond
   it on the line toward the goal (fig. 7's fix: A* never runs on to a far goal).
4. Follow the A* path; once at the local goal, APF takes over again.
5. A waypoint is reached when it is less than one step away.

Hysteresis, so it neither flips modes nor sides in front of an obstacle: an A* path is kept as long as it
stays free in the memory (it is not replanned on every new reading), a replan starts from where the
reference already is (so it keeps the side it has taken), and after an A* leg the trap detector starts
afresh, so APF gets a full window of steps before a stall can be declared.

Ours beyond the paper: its local goals can lead it round and round a cluttered patch whose way out is away
from the goal, so after half its give-up budget without progress it plans A* to the waypoint itself on what
it has sensed (unknown cells free), and only gives up after the rest. With `local_replan: "repair"` the local
planner keeps the local goal of an A* leg and one D* Lite search for it, repaired when a reading blocks its
path, instead of a fresh A* each time.
"""

from __future__ import annotations

import math
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from companion.planner.astar import warm_up
from companion.planner.output import PlannerMode, fmt_point
from companion.planner.search import RepairedSearch, windowed_astar
from companion.planner.strategy import Strategy
from companion.world.geometry import Vec

if TYPE_CHECKING:
    from companion.planner.planner import Planner


class Hybrid(Strategy):
    escalates = True

    def __init__(self, planner: Planner):
        super().__init__(planner)
        warm_up()  # the A* kernel's JIT compile or cache load, here rather than at the first obstacle
        # local_replan "repair": one D* Lite search kept for the local goal of the current A* leg
        self.repair = (RepairedSearch(planner.memory, planner.cfg.astar_margin)
                       if planner.cfg.local_replan == "repair" else None)

    def on_reading(self, t_s: float) -> None:
        pass  # the A* path is kept while it stays free where the vehicle is about to fly (`follow`)

    def advance(self, t_s: float) -> bool:
        p = self.planner
        if self.arrive_if_near():
            return True
        if not self.watch_progress(t_s):
            return False
        if p.mode is PlannerMode.ASTAR:
            return self.follow(t_s, "A* to the waypoint" if self.watch.escalated else "full-map A* to the waypoint")
        nxt, trap, ahead_free = self.apf_step()
        if trap is None:
            p.ref = nxt
            return True
        return self.switch_to_astar(t_s, "obstacle within one step ahead" if not ahead_free else
                                    f"APF trapped ({trap.value})")

    def escalate(self, t_s: float) -> None:
        """No progress for half the budget: A* to the waypoint itself, replanned as readings block it."""
        p = self.planner
        why = (f"no progress toward waypoint {p.wp + 1} for {self.watch.escalation_steps} steps: "
               f"A* to the waypoint itself from {fmt_point(p.ref)}")
        p.route, self.local_goal = [], None
        if p.mode is PlannerMode.ASTAR:  # already in A* (to a local goal): no switch, but it is news
            p.say(t_s, why)
        else:
            p.set_mode(PlannerMode.ASTAR, t_s, why)

    def switch_to_astar(self, t_s: float, why: str) -> bool:
        """Stop here, one step before the obstacle, and plan round it (the paper's step 2-3).

        The vehicle stops here, as the paper has it (`PlannerOutput.stops`): the A* path turns sharply away
        from the obstacle ahead, and an autopilot carries its speed past a turn (ArduPilot by ~1 m at 1 m/s),
        toward the obstacle. From rest the turn costs about a second. In flight, with the vehicle still more
        than `switch_room_m` behind (and no waypoint flown through on the way), the A* leg starts that far back
        along the committed path instead, and the turn onto it is a corner of the path, no stop: what the
        autopilot carries on through it stays short of where the stop was (docs/bench-flights.md: the flights
        got faster and their least clearance larger on every shipped mission with obstacles).
        """
        p = self.planner
        p.say(t_s, f"{why} at {fmt_point(p.ref)}")
        room = p.tuning.switch_room_m
        backed = (room > 0.0 and p.vehicle is not None and not p.passing
                  and p.walk.back_off(p.vehicle, room, p.cfg.step))
        if backed:
            p.say(t_s, f"A* from {room:g} m back along the path, at {fmt_point(p.ref)}: turning there")
        if not self.plan(t_s, why):
            return False
        if not backed:
            p.walk.stop_here()
        p.set_mode(PlannerMode.ASTAR, t_s, f"A* to local goal {fmt_point(self.local_goal)}")
        if backed:
            p.trace()  # the trace walks back with it: the A* leg starts here (the APF steps beyond are dropped)
        return False

    def plan(self, t_s: float, why: str) -> bool:
        """A* from the reference to a local goal, or, once the local goals have led nowhere (`escalate`), to
        the waypoint itself."""
        p = self.planner
        grid = p.memory.inflated
        full = self.watch.escalated
        target = p.goal if full else self.pick_local_goal(p.ref, p.goal)
        if not full and p.mode is PlannerMode.ASTAR and target == p.goal:
            # replanning, and nothing sensed blocks the line to the goal any more: we are past it
            self.past_the_obstacle(t_s)
            p.route, p.route_i = [p.ref, p.ref], 0
            return True
        if (self.repair is not None and p.mode is PlannerMode.ASTAR and self.local_goal is not None
                and grid.is_free(self.local_goal)):
            target = self.local_goal  # the same leg: keep its local goal, so its search can be repaired
        search = (partial(self.repair.run, full=full, stats=p.stats) if self.repair is not None else
                  partial(windowed_astar, grid, margin_m=p.cfg.astar_margin, full=full, stats=p.stats,
                          keep_scanned=p.keep_scanned))
        return self.plan_to(t_s, why, target, full, search)

    def route_end(self, t_s: float) -> None:
        """At the end of an A* leg: the waypoint, or past the obstacle and APF again."""
        if self.local_goal is not None and math.dist(self.local_goal, self.planner.goal) < 1e-9:
            self.planner.arrive_at_waypoint()
        else:
            self.past_the_obstacle(t_s)

    def past_the_obstacle(self, t_s: float) -> None:
        p = self.planner
        p.set_mode(PlannerMode.APF, t_s, f"past the obstacle at {fmt_point(p.ref)}: APF again")
        p.traps.reset()

    def pick_local_goal(self, origin: Vec, goal: Vec) -> Vec:
        """The first free point beyond the obstacle on the line to the goal, plus one step of room.

        "Beyond the obstacle" means beyond the last stretch of the line that the obstacle it meets first
        covers (the sensed cells connected to that first blocked one): the line may cross the pocket of a
        U and its far wall, and a local goal in the pocket would lead A* back into the trap. "Free" means
        a free stretch of the line at least as long as the vehicle is wide with its margins (two inflation
        radii): a sliver between the two sensed faces of a thin wall, whose inside was never seen, is not
        past the obstacle; it is usually sealed off, and A* would flood the map to learn that.
        """
        p = self.planner
        d = math.dist(origin, goal)
        if d < 1e-9:
            return goal
        ux, uy = (goal[0] - origin[0]) / d, (goal[1] - origin[1]) / d
        grid = p.memory.inflated
        s_all = np.arange(0.0, d, p.memory.cell_size / 2.0)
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
            m = p.cfg.astar_margin
            lo = (min(origin[0], goal[0]) - m, min(origin[1], goal[1]) - m)
            hi = (max(origin[0], goal[0]) + m, max(origin[1], goal[1]) + m)
            comp = p.memory.same_obstacle((xs[first], ys[first]), lo, hi)
            w = grid.window_around(lo, hi)
            for k in np.flatnonzero(blocked[last + 1:]) + last + 1:
                i, j = ci[k] - w[0], cj[k] - w[1]
                if 0 <= i < comp.shape[0] and 0 <= j < comp.shape[1] and comp[i, j]:
                    last = int(k)
        room = 2.0 * p.memory.grow_m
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
                s_goal = min(free_from + p.cfg.step, d)
                return origin[0] + ux * s_goal, origin[1] + uy * s_goal
        return goal  # the goal is right behind the obstacle
