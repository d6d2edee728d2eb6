"""D* Lite to the waypoint (`algorithm: dstar`): the classic for unknown terrain (Koenig and Likhachev).

It plans on the sensed map, unknown cells free, from the reference to the waypoint itself, and keeps its
search (`dstar.py`): when a new reading blocks the path it found, the search is told the cells that
changed, repaired rather than restarted, and the path derived again from where the reference is.
"""

from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING

from companion.planner.output import PlannerMode
from companion.planner.search import RepairedSearch
from companion.planner.strategy import ToTheWaypoint

if TYPE_CHECKING:
    from companion.planner.planner import Planner


class DStarReplanner(ToTheWaypoint):
    search_name = "D* Lite"

    def __init__(self, planner: Planner):
        super().__init__(planner)
        self.search = RepairedSearch(planner.memory, planner.cfg.astar_margin)

    def on_reading(self, t_s: float) -> None:
        """A change that leaves the path free only made other ways dearer: it is still a shortest one. One
        that blocks it anywhere has the search repaired and the path re-derived."""
        p = self.planner
        if p.replan_why is None and p.mode is PlannerMode.ASTAR and self.search.path_blocked():
            p.replan_why = "a new reading blocks the path"

    def plan(self, t_s: float, why: str) -> bool:
        p = self.planner
        return self.plan_to(t_s, why, p.goal, True, partial(self.search.run, full=True, stats=p.stats))
