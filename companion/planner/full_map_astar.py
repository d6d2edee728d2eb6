"""Full-map A* (`algorithm: astar`): the baseline the paper compares the hybrid with (section 3).

It plans on the whole known map, every obstacle marked from the start, from the reference to the
waypoint itself, and follows that path; a new reading that blocks the next stretch of it has it planned
again from where the reference is. The window it searches is widened until no path outside it could be
shorter (`search.shortest_of_all`): the full map's shortest path, at the cost of a window's search.
"""

from __future__ import annotations

from functools import partial

from companion.planner.search import windowed_astar
from companion.planner.strategy import ToTheWaypoint


class FullMapAStar(ToTheWaypoint):
    plans_on_the_known_map = True

    def on_reading(self, t_s: float) -> None:
        pass  # the path is checked where the vehicle is about to fly, at each step (`follow`)

    def plan(self, t_s: float, why: str) -> bool:
        p = self.planner
        search = partial(windowed_astar, p.memory.inflated, margin_m=p.cfg.astar_margin, full=True, stats=p.stats,
                         keep_scanned=p.keep_scanned)
        return self.plan_to(t_s, why, p.goal, True, search)
