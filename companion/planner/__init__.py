"""The paper's planners: APF, A*, and the hybrid of the two, behind one `Planner` object."""

from companion.planner.hybrid import Mode, Planner, PlannerOutput, PlannerStats

__all__ = ["Mode", "Planner", "PlannerOutput", "PlannerStats"]
