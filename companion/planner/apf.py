"""Artificial potential field (Khatib), as the paper restores it.

UAV at p, goal g, obstacle point o, r = |p - o|:

    F_att = k_att * |g - p|, along the angle A toward the goal
    F_rep = k_rep * (1/r - 1/d_0) / r^2, along the angle R away from o, only where r < d_0

The paper writes each force as a magnitude times (cos A, sin A); with cos A = (x_g - x)/|g - p|
and sin A = (y_g - y)/|g - p| that is the vector k_att * (g - p), which is what we compute
(arccos alone would lose the sign of the y component). Each step moves the UAV one fixed step
length l along the resultant: p_next = p + l * F / |F|.

The trap detector names the paper's three local-minimum outcomes (section 1.4): the forces
cancel and the UAV stalls; it oscillates in front of the obstacle; or attraction wins and the
next step pushes it into the obstacle.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Sequence

import numpy as np

from companion.planner.config import TUNING


def attraction(p: Sequence[float], goal: Sequence[float], gain: float) -> np.ndarray:
    """F_att = k_att * (g - p): magnitude k_att * |g - p|, pointing at the goal."""
    return gain * (np.asarray(goal, dtype=float) - np.asarray(p, dtype=float))


def repulsion(p: Sequence[float], obstacle_points: np.ndarray, gain: float, danger_distance: float) -> np.ndarray:
    """Sum over obstacle points with r < d_0 of k_rep * (1/r - 1/d_0) / r^2, pointing away from each."""
    pts = np.asarray(obstacle_points, dtype=float).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros(2)
    away = np.asarray(p, dtype=float) - pts
    r = np.hypot(away[:, 0], away[:, 1])
    near = (r < danger_distance) & (r > 1e-9)
    if not np.any(near):
        return np.zeros(2)
    r, away = r[near], away[near]
    magnitude = gain * (1.0 / r - 1.0 / danger_distance) / r**2
    return np.sum((magnitude / r)[:, None] * away, axis=0)


def apf_step(p: Sequence[float], resultant: np.ndarray, step: float) -> tuple[float, float]:
    """p_next = p + l * F / |F| (no move when the forces cancel exactly)."""
    norm = float(np.hypot(*resultant))
    if norm < 1e-12:
        return float(p[0]), float(p[1])
    return float(p[0] + step * resultant[0] / norm), float(p[1] + step * resultant[1] / norm)


class Trap(enum.Enum):
    STALL = "stall"  # attraction and repulsion cancel
    OSCILLATION = "oscillation"  # back and forth in front of the obstacle, no progress
    PUSHED_INTO_OBSTACLE = "pushed into obstacle"  # the next step lands in an occupied cell


class TrapDetector:
    """Watches the APF steps for the three local-minimum outcomes.

    Stall: the resultant is a small fraction of the attraction. Oscillation: over the last
    `window` steps the UAV moved less than `progress_ratio` of the distance it stepped, and
    got no nearer the goal.
    """

    def __init__(self, step: float, window: int = TUNING.trap_window,
                 progress_ratio: float = TUNING.trap_progress_ratio, stall_ratio: float = TUNING.trap_stall_ratio):
        self.step, self.window, self.progress_ratio, self.stall_ratio = step, window, progress_ratio, stall_ratio
        self._history: deque[tuple[float, float, float]] = deque(maxlen=window + 1)  # x, y, distance to goal

    def reset(self) -> None:
        self._history.clear()

    def quiet_steps(self, p: Sequence[float], goal: Sequence[float], step: float, n: int) -> int:
        """How many of n straight steps from p toward the goal, each `step` long with attraction alone, it
        observes before it might declare a trap (n when none): a stretch the planner may coast over.

        With attraction alone there is no stall and no push into an obstacle; an oscillation needs the
        oldest point of the window to be one observed before the stretch (a window of the stretch's own
        points moved window * step, more than progress_ratio of it). Those few are checked on the straight
        line's points, by a micrometre's margin against the floats the steps will give.
        """
        d0 = math.dist(p, goal)
        if d0 <= 0.0:
            return 0
        ux, uy = (goal[0] - p[0]) / d0, (goal[1] - p[1]) / d0
        hist, tol = list(self._history), 1e-6
        for m in range(min(n, self.window)):
            first = len(hist) + m - self.window  # the oldest entry once the m-th point is appended
            if first < 0:
                continue  # the window is not full yet: no verdict
            x0, y0, d_first = hist[first]
            x, y, d = p[0] + ux * step * m, p[1] + uy * step * m, d0 - step * m
            if (math.hypot(x - x0, y - y0) < self.progress_ratio * self.window * self.step + tol
                    and d > d_first - self.progress_ratio * self.step - tol):
                return m
        return n

    def observe(self, p: Sequence[float], goal: Sequence[float], f_att: np.ndarray, f_total: np.ndarray,
                next_free: bool) -> Trap | None:
        if not next_free:
            return Trap.PUSHED_INTO_OBSTACLE
        if float(np.hypot(*f_total)) < self.stall_ratio * float(np.hypot(*f_att)):
            return Trap.STALL
        self._history.append((float(p[0]), float(p[1]), math.dist(p, goal)))
        if len(self._history) <= self.window:
            return None
        x0, y0, d0 = self._history[0]
        x1, y1, d1 = self._history[-1]
        moved = math.hypot(x1 - x0, y1 - y0)
        if moved < self.progress_ratio * self.window * self.step and d1 > d0 - self.progress_ratio * self.step:
            return Trap.OSCILLATION
        return None
