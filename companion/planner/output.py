"""What the planner hands back each step: its mode, the target, the committed path, its events and statistics."""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.world.geometry import Vec

Event = tuple[float, str]  # (t_s, text): what the planner did and why, at the time of the step that did it


class PlannerMode(enum.Enum):
    APF = "APF"
    ASTAR = "A*"
    DONE = "DONE"
    FAILED = "FAILED"


@dataclass(frozen=True)
class PlannerOutput:
    target: Vec  # the position target, x north / y east, m
    mode: PlannerMode
    waypoint_index: int  # the waypoint being flown to; len(waypoints) once all are reached
    events: tuple[Event, ...] = ()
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

    def __repr__(self) -> str:
        """Two lines: the counts and why it failed; the trace and the scanned mask by their size."""
        scanned = None if self.scanned is None else f"<{int(self.scanned.sum())} of {self.scanned.size} cells>"
        return (f"PlannerStats(astar_runs={self.astar_runs}, cells_expanded={self.cells_expanded}, "
                f"mode_switches={self.mode_switches}, trace=<{len(self.trace)} points>, scanned={scanned},\n"
                f"             failure={self.failure!r})")


def fmt_point(p: Sequence[float] | None) -> str:
    """A point as the events write it: (north, east) to the decimetre."""
    return "?" if p is None else f"({p[0]:.1f}, {p[1]:.1f})"
