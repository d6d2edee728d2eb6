"""The paper's planners: APF, A*, and the hybrid of the two (and D* Lite), behind one `Planner` object."""

from companion.planner.output import Event, PlannerMode, PlannerOutput, PlannerStats
from companion.planner.planner import Planner

__all__ = ["Event", "PlannerMode", "Planner", "PlannerOutput", "PlannerStats"]
