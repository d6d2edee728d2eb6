"""The grid searches the planners run on the obstacle memory: windowed A*, and D* Lite kept and repaired.

A search goes from the cell of the reference to the cell of its target (each moved to the nearest free cell
when an inflated obstacle covers it) inside a window round the two, widened while it holds no path (and, for
a search to the waypoint itself, while a shorter path outside it is not ruled out: `shortest_of_all`).
"""

from __future__ import annotations

import math

import numpy as np

from companion.planner.astar import AStarResult, Cell, astar
from companion.planner.dstar import DStarLite, DStarResult
from companion.planner.memory import ObstacleMemory
from companion.planner.output import PlannerStats
from companion.world.geometry import OccupancyGrid, Window


def nearest_free(occupied: np.ndarray, cell: Cell, max_ring: int = 12) -> Cell | None:
    """The cell itself if free, else the nearest free cell on growing square rings (row-major ties)."""
    if not occupied[cell]:
        return cell
    nx, ny = occupied.shape
    for r in range(1, max_ring + 1):
        best = None
        for i in range(cell[0] - r, cell[0] + r + 1):
            for j in range(cell[1] - r, cell[1] + r + 1):
                if max(abs(i - cell[0]), abs(j - cell[1])) != r or not (0 <= i < nx and 0 <= j < ny):
                    continue
                if not occupied[i, j]:
                    d = math.hypot(i - cell[0], j - cell[1])
                    if best is None or d < best[0]:
                        best = (d, (i, j))
        if best is not None:
            return best[1]
    return None


def window_round(a: Cell, b: Cell, margin: int, shape: tuple[int, int]) -> Window:
    """The bounding box of two cells grown by `margin` cells, clipped to the grid (exclusive upper ends)."""
    return (max(min(a[0], b[0]) - margin, 0), max(min(a[1], b[1]) - margin, 0),
            min(max(a[0], b[0]) + margin + 1, shape[0]), min(max(a[1], b[1]) + margin + 1, shape[1]))


def astar_in_window(grid: OccupancyGrid, start: Cell, goal: Cell, window: Window,
                    scanned: np.ndarray | None = None) -> AStarResult:
    """A* on the dense array of one window of the tiled grid (the window's cost, not the world's), its
    cells shifted back to the grid's; the expanded cells marked into `scanned` (grid-shaped) if given."""
    i0, j0, i1, j1 = window
    result = astar(grid.window(window), (start[0] - i0, start[1] - j0), (goal[0] - i0, goal[1] - j0),
                   scanned=scanned is not None)
    if result.path is not None:
        result.path = [(i + i0, j + j0) for i, j in result.path]
    if scanned is not None and result.scanned is not None:
        scanned[i0:i1, j0:j1] |= result.scanned
    return result


def shortest_of_all(window: Window, start: Cell, goal: Cell, cost: float, shape: tuple[int, int]) -> bool:
    """Is a path of this cost, found inside the window, the shortest on the whole grid as well?

    A path that leaves the window passes a cell just outside it, and costs at least the octile distance
    start -> that cell -> goal (octile is the exact cost on a free grid). The least of those lies on the
    ring of cells round the window, beside it (moving a cell toward the window lowers both terms). So
    when no ring cell beats the cost, no path outside does: full-map A* can search a window round start
    and goal, widened only while that is not proven, and find the full map's shortest cost.
    """
    i0, j0, i1, j1 = window
    ring_i, ring_j = np.arange(i0, i1), np.arange(j0, j1)
    cells = [np.column_stack([np.full(len(ring_j), i), ring_j]) for i in (i0 - 1, i1) if 0 <= i < shape[0]]
    cells += [np.column_stack([ring_i, np.full(len(ring_i), j)]) for j in (j0 - 1, j1) if 0 <= j < shape[1]]
    if not cells:
        return True  # the window is the whole grid
    ring = np.concatenate(cells)

    def octile(a: np.ndarray, b: Cell) -> np.ndarray:
        dx, dy = np.abs(a[:, 0] - b[0]), np.abs(a[:, 1] - b[1])
        return dx + dy + (math.sqrt(2.0) - 2.0) * np.minimum(dx, dy)

    return bool(np.min(octile(ring, start) + octile(ring, goal)) >= cost - 1e-9)


def windowed_astar(grid: OccupancyGrid, start: Cell, goal: Cell, margin_m: float, full: bool, stats: PlannerStats,
                   keep_scanned: bool) -> AStarResult:
    """A* in a window `margin_m` round start and goal, widened (doubled) while it holds no path or, `full` (to
    the waypoint itself), while a shorter path outside it is not ruled out; counted into `stats`."""
    margin = int(math.ceil(margin_m / grid.cell_size))
    if full:  # room for the detours A* tries on the full map, so one window is nearly always enough
        margin = max(margin, int(math.dist(start, goal) / 4))
    while True:
        window = window_round(start, goal, margin, grid.shape)
        if keep_scanned and stats.scanned is None:
            stats.scanned = np.zeros(grid.shape, dtype=bool)
        result = astar_in_window(grid, start, goal, window, stats.scanned if keep_scanned else None)
        stats.cells_expanded += result.expanded
        if window == (0, 0, *grid.shape):
            return result
        if result.found and (not full or shortest_of_all(window, start, goal, result.cost, grid.shape)):
            return result
        margin *= 2  # the obstacle is bigger than the window (full map: or may be): widen it


class RepairedSearch:
    """D* Lite, one search per goal cell, told the cells that changed since its last run and repaired.

    dstar: to the waypoint over the whole map. The hybrid with local_replan "repair": to the local goal,
    on the window A* would search, widened (its search kept, not restarted) while it holds no path."""

    def __init__(self, memory: ObstacleMemory, margin_m: float):
        self.memory, self.margin_m = memory, margin_m
        self._search: DStarLite | None = None
        self._version = memory.watch_changes()  # the memory version the search has been told about
        self._cells: np.ndarray | None = None  # the cells of its last path, (n, 2)

    def run(self, start: Cell, goal: Cell, full: bool, stats: PlannerStats) -> DStarResult:
        grid = self.memory.inflated
        margin = int(math.ceil(self.margin_m / grid.cell_size))
        d = self._search
        if d is None or d.goal != goal:  # a new goal: a new search, on the grid as it is now
            window = None if full else window_round(start, goal, margin, grid.shape)
            d, changed = DStarLite(grid.occupied, goal, window), np.zeros((0, 2), dtype=int)
            self._search = d
        else:
            changed = self.memory.changed_cells(self._version)
        self._version = self.memory.version
        if not d.inside(start):
            d.grow(window_round(start, goal, margin, grid.shape), grid.occupied)
        while True:
            result = d.replan(start, grid.occupied, changed)
            changed = ()
            stats.cells_expanded += result.expanded
            if result.found or d.window == (0, 0, *grid.shape):
                self._cells = np.array(result.path) if result.found else None
                return result
            margin *= 2  # the obstacle is bigger than the window: widen it, keeping what was searched
            d.grow(window_round(start, goal, margin, grid.shape), grid.occupied)

    def path_blocked(self) -> bool:
        """Does the memory now cover a cell of the last path found?"""
        cells = self._cells
        return cells is not None and bool(self.memory.inflated.occupied[cells[:, 0], cells[:, 1]].any())
