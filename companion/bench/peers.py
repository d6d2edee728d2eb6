"""Grid A* peers on the same grid as our full-map A*: what `companion bench` compares our kernel with.

The grid is the one the planner's full-map A* plans on with every obstacle known: the mission's
obstacles rasterised into `ObstacleMemory.inflated` (grown by radius + margin + half a cell diagonal),
start and goal cells chosen as the planner chooses them. Each peer solves every leg (start, each
waypoint in order); its path is priced as ours is, the polyline from the start point through the
cell centres to the goal point (so a diagonal move costs sqrt 2 cells: the octile length).

- `ours`: `companion.planner.astar.astar`, the planner's kernel.
- `heapq`: a plain textbook A* (dicts, a heap, the same moves and costs, no corner cutting).
- `pyastar2d` (C++, optional): cuts corners and prices a diagonal like a straight move; `own_cost_m`
  is what it believes its path costs, `corner_cuts` how many of its diagonal moves pass a blocked cell.
  It does not report cells expanded.
- `pathfinding` (python-pathfinding, optional): `DiagonalMovement.only_when_no_obstacle` (no corner
  cutting), octile heuristic; cells expanded is its `runs`, the loop's pops.

Pure apart from the clock it is handed (`clock`, e.g. time.perf_counter, times the search alone; a peer's
own grid conversion is done before the clock starts, as ours gets the numpy grid as it is).
"""

from __future__ import annotations

import heapq
import importlib.util
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.planner.astar import SQRT2, astar
from companion.planner.memory import ObstacleMemory
from companion.planner.search import nearest_free  # the planner's own start/goal cell rule
from companion.world.geometry import Vec, path_length
from companion.world.mission import Mission

Cell = tuple[int, int]
PEERS = ("ours", "heapq", "pyastar2d", "pathfinding")
_MODULE = {"pyastar2d": "pyastar2d", "pathfinding": "pathfinding"}  # the optional ones and what they import


@dataclass(frozen=True)
class Leg:
    start: Cell
    goal: Cell
    start_point: Vec
    goal_point: Vec


@dataclass
class GridProblem:
    occupied: np.ndarray  # bool [i, j], the inflated known map
    memory: ObstacleMemory
    legs: list[Leg]  # empty when a start or goal has no free cell near it


@dataclass
class PeerRun:
    peer: str
    reached: bool
    cells_expanded: int | None  # None: the peer does not say
    time_s: float
    path_length_m: float  # our cost model: the polyline through the cell centres
    own_cost_m: float  # what the peer's own cost model says the path costs
    corner_cuts: int  # diagonal moves past a blocked cell (0 for peers that forbid them)
    paths: list[list[Cell]]


def missing(peer: str) -> str | None:
    """Why a peer cannot run here (its package is not installed), or None."""
    module = _MODULE.get(peer)
    if module and importlib.util.find_spec(module) is None:
        return f"{peer} is not installed (pip install -e '.[bench]')"
    return None


def grid_problem(mission: Mission) -> GridProblem:
    """The inflated grid with every obstacle known, and the legs' cells, as the full-map A* sees them."""
    cfg = mission.planner
    memory = ObstacleMemory(mission.world.bounds, cfg.cell_size, mission.inflation_m, mission.shapes())
    grid = memory.inflated
    occupied = np.ascontiguousarray(grid.window())  # the peers search one dense grid of the whole map
    points = [tuple(map(float, mission.start)), *(tuple(map(float, w)) for w in mission.waypoints)]
    legs = []
    for a, b in zip(points, points[1:], strict=False):
        s, g = nearest_free(occupied, grid.cell_of(a)), nearest_free(occupied, grid.cell_of(b))
        if s is None or g is None:
            return GridProblem(occupied, memory, [])
        legs.append(Leg(s, g, a, b))
    return GridProblem(occupied, memory, legs)


def run_peer(peer: str, problem: GridProblem, clock: Callable[[], float] | None = None) -> PeerRun:
    """Solve every leg of the problem with one peer."""
    solve = {"ours": _ours, "heapq": _heapq_prepared, "pyastar2d": _pyastar2d, "pathfinding": _pathfinding}[peer]
    search = solve(problem.occupied)
    paths, cells, elapsed, own = [], 0, 0.0, 0.0
    counted = True
    for leg in problem.legs:
        t0 = clock() if clock else 0.0
        path, expanded = search(leg.start, leg.goal)
        elapsed += (clock() - t0) if clock else 0.0
        if path is None:
            return PeerRun(peer, False, cells if counted else None, elapsed, math.inf, math.inf, 0, paths)
        paths.append(path)
        if expanded is None:
            counted = False
        else:
            cells += expanded
        own += _moves(path) if peer == "pyastar2d" else _octile_cells(path)
    cell = problem.memory.cell_size
    length = sum(_leg_length(problem, leg, p) for leg, p in zip(problem.legs, paths, strict=True))
    cuts = sum(_corner_cuts(problem.occupied, p) for p in paths)
    return PeerRun(peer, bool(problem.legs), cells if counted else None, elapsed, length, own * cell, cuts, paths)


# ---------------------------------------------------------------------------------------------
# pricing a grid path


def _leg_length(problem: GridProblem, leg: Leg, path: list[Cell]) -> float:
    grid = problem.memory.inflated
    return path_length([leg.start_point, *(grid.center_of(c) for c in path[1:-1]), leg.goal_point])


def _octile_cells(path: list[Cell]) -> float:
    return sum(SQRT2 if a[0] != b[0] and a[1] != b[1] else 1.0 for a, b in zip(path, path[1:], strict=False))


def _moves(path: list[Cell]) -> float:
    return float(len(path) - 1)


def _corner_cuts(occupied: np.ndarray, path: list[Cell]) -> int:
    return sum(1 for a, b in zip(path, path[1:], strict=False)
               if a[0] != b[0] and a[1] != b[1] and (occupied[a[0], b[1]] or occupied[b[0], a[1]]))


def _count(expanded: object) -> int:
    """Cells expanded from an AStarResult: a count, or the list of cells of the older kernel."""
    return expanded if isinstance(expanded, int) else len(expanded)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# the peers: each takes the grid once and returns search(start, goal) -> (path or None, cells or None)

Search = Callable[[Cell, Cell], tuple[list[Cell] | None, int | None]]


def _ours(occupied: np.ndarray) -> Search:
    def search(s: Cell, g: Cell) -> tuple[list[Cell] | None, int | None]:
        r = astar(occupied, s, g)
        return (list(r.path) if r.found else None), _count(r.expanded)
    return search


def _heapq_prepared(occupied: np.ndarray) -> Search:
    blocked = occupied.tolist()
    return lambda s, g: textbook_astar(blocked, s, g)


def textbook_astar(blocked: list[list[bool]], start: Cell, goal: Cell) -> tuple[list[Cell] | None, int]:
    """The textbook A* (Hart, Nilsson & Raphael; Red Blob Games' heapq version): 8-connected, octile
    costs and heuristic, no corner cutting; returns the path and the cells expanded."""
    nx, ny = len(blocked), len(blocked[0])

    def h(c: Cell) -> float:
        dx, dy = abs(c[0] - goal[0]), abs(c[1] - goal[1])
        return dx + dy + (SQRT2 - 2.0) * min(dx, dy)

    frontier: list[tuple[float, int, Cell]] = [(h(start), 0, start)]
    came_from: dict[Cell, Cell | None] = {start: None}
    cost: dict[Cell, float] = {start: 0.0}
    closed: set[Cell] = set()
    order = 0
    while frontier:
        _, _, cur = heapq.heappop(frontier)
        if cur in closed:
            continue
        closed.add(cur)
        if cur == goal:
            path = [cur]
            while came_from[path[-1]] is not None:
                path.append(came_from[path[-1]])  # type: ignore[arg-type]
            return path[::-1], len(closed)
        i, j = cur
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                ni, nj = i + di, j + dj
                if (di == 0 and dj == 0) or not (0 <= ni < nx and 0 <= nj < ny) or blocked[ni][nj]:
                    continue
                if di and dj and (blocked[i][nj] or blocked[ni][j]):
                    continue
                new = cost[cur] + (SQRT2 if di and dj else 1.0)
                if new < cost.get((ni, nj), math.inf):
                    cost[(ni, nj)] = new
                    came_from[(ni, nj)] = cur
                    order += 1
                    heapq.heappush(frontier, (new + h((ni, nj)), order, (ni, nj)))
    return None, len(closed)


def _pyastar2d(occupied: np.ndarray) -> Search:
    import pyastar2d  # noqa: PLC0415 - an optional peer (pip install pyastar2d), checked by missing()

    weights = np.where(occupied, np.inf, 1.0).astype(np.float32)

    def search(s: Cell, g: Cell) -> tuple[list[Cell] | None, int | None]:
        path = pyastar2d.astar_path(weights, s, g, allow_diagonal=True)
        return (None if path is None else [(int(i), int(j)) for i, j in path]), None
    return search


def _pathfinding(occupied: np.ndarray) -> Search:
    from pathfinding.core.diagonal_movement import DiagonalMovement  # noqa: PLC0415 - an optional peer, as pyastar2d
    from pathfinding.core.grid import Grid  # noqa: PLC0415 - as above
    from pathfinding.finder.a_star import AStarFinder  # noqa: PLC0415 - as above

    # its matrix is [row y][column x], > 0 walkable; our [i][j] becomes x = i, y = j
    grid = Grid(matrix=(~occupied).T.astype(int).tolist())
    finder = AStarFinder(diagonal_movement=DiagonalMovement.only_when_no_obstacle)

    def search(s: Cell, g: Cell) -> tuple[list[Cell] | None, int | None]:
        path, runs = finder.find_path(grid.node(s[0], s[1]), grid.node(g[0], g[1]), grid)
        return ([(n.x, n.y) for n in path] if path else None), runs
    return search
