"""A* on an 8-connected occupancy grid (section 2 of the paper): F = G + H, open and closed lists.

G is the cost from the start (1 per straight move, sqrt 2 per diagonal), H the octile distance to
the target, which is exact on an empty 8-connected grid and so admissible and consistent. With
H = 0 the same search is Dijkstra's. A diagonal move is allowed only when both straight cells it
passes are free: the path never cuts the corner of an occupied cell.

`astar()` is the one entry point the planner calls, so a compiled kernel can replace the body
without touching its callers. It searches only inside a window (i0, j0, i1, j1, exclusive), and
reports every cell it expanded (the grey "scanned area" of the paper's figures).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

Cell = tuple[int, int]
Window = tuple[int, int, int, int]

SQRT2 = math.sqrt(2.0)
_MOVES = ((1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0),
          (1, 1, SQRT2), (1, -1, SQRT2), (-1, 1, SQRT2), (-1, -1, SQRT2))


@dataclass
class AStarResult:
    path: list[Cell] | None  # start .. goal inclusive, None when the goal cannot be reached in the window
    cost: float  # in cells (multiply by cell size for metres); inf without a path
    expanded: list[Cell] = field(default_factory=list)  # closed-list cells in expansion order

    @property
    def found(self) -> bool:
        return self.path is not None


def octile(a: Cell, b: Cell) -> float:
    dx, dy = abs(a[0] - b[0]), abs(a[1] - b[1])
    return (dx + dy) + (SQRT2 - 2.0) * min(dx, dy)


def astar(occupied: np.ndarray, start: Cell, goal: Cell, window: Window | None = None,
          use_heuristic: bool = True) -> AStarResult:
    """Shortest 8-connected path from start to goal through free cells of `occupied` (bool [i, j])."""
    nx, ny = occupied.shape
    i0, j0, i1, j1 = window if window is not None else (0, 0, nx, ny)
    i0, j0, i1, j1 = max(i0, 0), max(j0, 0), min(i1, nx), min(j1, ny)
    inside = (i0 <= start[0] < i1 and j0 <= start[1] < j1 and i0 <= goal[0] < i1 and j0 <= goal[1] < j1)
    if not inside or occupied[start] or occupied[goal]:
        return AStarResult(None, math.inf)

    w, h = i1 - i0, j1 - j0
    blocked = occupied[i0:i1, j0:j1].ravel().tolist()  # flat, window-local: fast to index in Python
    g = [math.inf] * (w * h)
    parent = [-1] * (w * h)
    closed = bytearray(w * h)
    gi, gj = goal[0] - i0, goal[1] - j0
    s = (start[0] - i0) * h + (start[1] - j0)
    goal_flat = gi * h + gj
    g[s] = 0.0
    counter = 0  # last tie-break, first in first out: deterministic
    h0 = octile((start[0] - i0, start[1] - j0), (gi, gj)) if use_heuristic else 0.0
    open_heap = [(h0, h0, 0, s)]  # (F, H, order, cell): ties on F go to the cell nearer the target
    expanded: list[Cell] = []

    while open_heap:
        *_, cur = heapq.heappop(open_heap)
        if closed[cur]:
            continue  # a stale entry: this cell was already closed with a smaller G
        closed[cur] = 1
        ci, cj = divmod(cur, h)
        expanded.append((ci + i0, cj + j0))
        if cur == goal_flat:
            return AStarResult(_walk_back(parent, cur, h, i0, j0), g[cur], expanded)
        gc = g[cur]
        for di, dj, cost in _MOVES:
            ni, nj = ci + di, cj + dj
            if not (0 <= ni < w and 0 <= nj < h):
                continue
            n = ni * h + nj
            if blocked[n] or closed[n]:
                continue
            if di and dj and (blocked[ci * h + nj] or blocked[ni * h + cj]):
                continue  # no corner cutting
            ng = gc + cost
            if ng < g[n]:
                g[n] = ng
                parent[n] = cur
                counter += 1
                hn = ((abs(ni - gi) + abs(nj - gj)) + (SQRT2 - 2.0) * min(abs(ni - gi), abs(nj - gj))
                      if use_heuristic else 0.0)
                heapq.heappush(open_heap, (ng + hn, hn, counter, n))
    return AStarResult(None, math.inf, expanded)


def dijkstra(occupied: np.ndarray, start: Cell, goal: Cell, window: Window | None = None) -> AStarResult:
    """A* with H = 0, as the paper notes."""
    return astar(occupied, start, goal, window, use_heuristic=False)


def _walk_back(parent: list[int], cur: int, h: int, i0: int, j0: int) -> list[Cell]:
    path = []
    while cur != -1:
        ci, cj = divmod(cur, h)
        path.append((ci + i0, cj + j0))
        cur = parent[cur]
    return path[::-1]
