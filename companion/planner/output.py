"""What the planner hands back each step: its mode, the target, the committed path, its events and statistics."""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.world.geometry import Vec

Event = tuple[float, str]  # (t_s, text): what the planner did and why, at the time of the step that did it
# reference points the trace keeps, whatever the flight's length: one a step of the reference (~0.5 m), so every
# shipped mission's whole, and ~8 trace points to a metre of an hour's flight (issue 23 item 8: bounded)
TRACE_KEPT = 2**13


class Thinned(list):
    """A time series of at most `limit` samples over the whole flight: the samples of one stride (every one, then
    every 2nd, 4th ...: the stride doubles when the list is full and every other sample goes), and the newest
    sample last whatever the stride (a collision check reads the last two). `thinned` counts the samples gone."""

    def __init__(self, limit: int) -> None:
        super().__init__()
        self.limit, self.stride, self.thinned = limit, 1, 0
        self._seen = 0  # samples appended in all
        self._tail = False  # the last sample is off the stride: the next one takes its place

    def append(self, sample: Any) -> None:
        if self._tail:
            self.pop()
            self.thinned += 1
        super().append(sample)
        self._tail = self._seen % self.stride != 0
        self._seen += 1
        if len(self) - self._tail > self.limit:
            n = len(self) - self._tail  # the samples on the stride
            kept = self[:n:2]
            if self._tail or (n - 1) % 2:  # the newest is off the new stride: it stays, last
                kept.append(self[-1])
                self._tail = True
            self.thinned += len(self) - len(kept)
            self[:] = kept
            self.stride *= 2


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
    # the reference points in order and the mode of each, thinned to TRACE_KEPT (a plot's colours; see `Thinned`)
    trace: list[tuple[float, float, str]] = field(default_factory=lambda: Thinned(TRACE_KEPT))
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
