"""Jump point search (Harabor & Grastien 2011) on the grid A* searches: the same answer with far fewer expansions.

The problem is A*'s exactly (`astar.py`): 8-connected, a straight move costs 1 and a diagonal sqrt 2, a
diagonal only when both straight cells it passes are free (no corner cutting), cells outside the window are
walls. The cost is the optimum, as A*'s; the path may be another of the equal-cost ones. It is returned as
the full cell path (every cell between two jump points), so a caller can use it as A*'s.

JPS runs A* over jump points only. From a jump point it scans ("jumps") along straight lines and diagonals
until a cell where an optimal path may have to turn: the goal, or a cell with a forced neighbour. The rules
are those of the variant without corner cutting (the MovingAI benchmarks' rules), not the 2011 paper's:

- a diagonal move has no forced neighbour (both cells beside it are free, so every cell behind it is reached
  at least as cheaply without it); from every cell of a diagonal run the jump scans straight along both of its
  components, and the run ends where its next diagonal step is not allowed;
- a straight move along i into (i, j) has a forced neighbour (i, j + s) when that cell is free and the one
  behind it, (i - di, j + s), is blocked: the parent cannot reach it diagonally, so the path may turn here;
- successors of a jump point: after a diagonal move (di, dj) the moves (di, 0), (0, dj), (di, dj); after a
  straight move the move itself plus, for each forced side s, (0, s) and (di, s); from the start all eight.

Two departures from the paper, both safe because a jump may be cut at any cell (the rules at that cell go on
with exactly the scans it stopped): a diagonal jump does not stop where its straight scans find a jump point,
it pushes what they found and runs on (the diagonal cells are never expanded, so their scans are not done twice:
28 % fewer expansions on a random grid); and every scan stops after SPLIT steps, its cell pushed as a jump
point, so open ground is scanned only as far as the search gets. An edge from a jump point is then a diagonal
run and a straight one (the diagonal-first octile path): its cost is the octile distance, and the move that
reached a jump point, which the rules need, is the last move of that path.

G is kept as whole counts of straight and diagonal moves, as A* keeps it (an edge adds its octile parts): equal
costs are equal floats, and the open list breaks ties as A*'s (smallest F, then smallest H, then first pushed).

Two counts say what the search cost: `expanded`, the jump points taken off the open list (A*'s `expanded`),
and `touched`, the cells the jumps stepped onto (a cell scanned by two jumps counts twice). The `scanned`
mask, when asked, marks every cell a jump stepped onto and every jump point expanded: the area JPS read.

Two kernels run the same search move for move: a compiled one (numba, `_jps_numba.py`, working on the numpy
grid in place with state kept between calls) and this module's pure Python one, the reference the tests hold
the compiled one to and the fallback where numba is missing or COMPANION_PURE_ASTAR=1 is set (the switch the
A* kernels share).
"""

from __future__ import annotations

import heapq
import math
import os
from dataclasses import dataclass
from functools import partial
from types import ModuleType

import numpy as np

from companion.planner.astar import SQRT2, AStarResult, Cell, Window, _run, numba_cache_dir

# A scan stops after this many steps and its last cell becomes a jump point (a split): the rest of a long run is
# scanned only if the search gets there. Splitting a jump anywhere is safe (the pruning rules at the split cell
# continue exactly the scans it stopped); without it one expansion on open ground scans a whole quadrant (a search
# to a cell two away on an empty 4000 x 4000 grid scanned 16 million cells, 24 ms, against A*'s 13 us).
SPLIT = 32
# from the start: four straight moves, then four diagonal ones, in the order the compiled kernel has them
_ALL_MOVES = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


@dataclass
class JPSResult(AStarResult):
    """A*'s result; its `path` is an (n, 2) int64 array instead of a list when `jps_compiled(path_as_array=True)`
    was asked."""

    touched: int = 0  # cells the jumps stepped onto, with repeats: the scanning work beside `expanded`


def jps(occupied: np.ndarray, start: Cell, goal: Cell, window: Window | None = None,
        use_heuristic: bool = True, scanned: bool | np.ndarray = False) -> JPSResult:
    """Shortest 8-connected path from start to goal through free cells of `occupied` (bool [i, j]), as `astar`.

    `scanned`: False (count only), True (a new mask over the window), or a bool array shaped like `occupied`
    to mark the cells read into. With `use_heuristic=False` it is Dijkstra's over jump points.
    """
    kernel = compiled()
    return _jps(kernel.search_compiled if kernel is not None else _search_py,
                occupied, start, goal, window, use_heuristic, scanned)


def jps_py(occupied: np.ndarray, start: Cell, goal: Cell, window: Window | None = None,
           use_heuristic: bool = True, scanned: bool | np.ndarray = False) -> JPSResult:
    """`jps` on the pure-Python kernel, whatever is installed: the reference."""
    return _jps(_search_py, occupied, start, goal, window, use_heuristic, scanned)


def jps_compiled(occupied: np.ndarray, start: Cell, goal: Cell, window: Window | None = None,
                 use_heuristic: bool = True, scanned: bool | np.ndarray = False,
                 path_as_array: bool = False) -> JPSResult:
    """`jps` on the compiled kernel; RuntimeError when it is unavailable (no numba, or COMPANION_PURE_ASTAR=1).

    `path_as_array`: the path as the kernel makes it, an int64 array of (i, j) rows, not a list of tuples. On a
    long path the list is a third of the call (80,061 cells on a 999^2 maze: 3.9 of 12.9 ms); a caller that
    hands the path to numpy, or only draws it, need not pay for it."""
    kernel = compiled()
    if kernel is None:
        raise RuntimeError("the compiled JPS kernel is unavailable (numba missing or COMPANION_PURE_ASTAR=1)")
    search = partial(kernel.search_compiled, as_array=True) if path_as_array else kernel.search_compiled
    return _jps(search, occupied, start, goal, window, use_heuristic, scanned)


def _jps(search, occupied: np.ndarray, start: Cell, goal: Cell, window: Window | None, use_heuristic: bool,
         scanned: bool | np.ndarray) -> JPSResult:
    """A*'s own set-up (window clipping, ends refused, the mask), with the touched count carried past it."""
    touched = 0

    def counted(*args):
        nonlocal touched
        path, cost, expanded, touched = search(*args)
        return path, cost, expanded

    res = _run(counted, occupied, start, goal, window, use_heuristic, scanned)
    return JPSResult(res.path, res.cost, res.expanded, res.scanned, res.window, touched)


def _search_py(occupied: np.ndarray, start: Cell, goal: Cell, win: Window, use_heuristic: bool,
               mask: np.ndarray | None, mask_origin: Cell) -> tuple[list[Cell] | None, float, int, int]:
    """The pure-Python kernel: jump points in dicts, the grid read in place through a flat memoryview."""
    i0, j0, i1, j1 = win
    ny = occupied.shape[1]
    blocked = memoryview(occupied).cast("B")  # flat [i * ny + j], no copy (`_run` made it C-contiguous bool)
    gi, gj = goal
    mi, mj = mask_origin
    touched = 0

    def free(i: int, j: int) -> bool:
        return i0 <= i < i1 and j0 <= j < j1 and not blocked[i * ny + j]

    def step_onto(i: int, j: int) -> None:
        nonlocal touched
        touched += 1
        if mask is not None:
            mask[i - mi, j - mj] = True

    def jump_straight(i: int, j: int, di: int, dj: int) -> Cell | None:
        for _ in range(SPLIT):
            i += di
            j += dj
            if not free(i, j):
                return None
            step_onto(i, j)
            if i == gi and j == gj:
                return i, j
            if di:
                if (free(i, j + 1) and not free(i - di, j + 1)) or (free(i, j - 1) and not free(i - di, j - 1)):
                    return i, j
            elif (free(i + 1, j) and not free(i + 1, j - dj)) or (free(i - 1, j) and not free(i - 1, j - dj)):
                return i, j
        return i, j  # the split of a long scan

    def jump_diagonal(i: int, j: int, di: int, dj: int) -> list[Cell]:
        """Every jump point found from the diagonal run: the run goes on until it is blocked (or reaches the goal)."""
        found = []
        for run in range(1, SPLIT + 1):
            if not (free(i + di, j) and free(i, j + dj) and free(i + di, j + dj)):
                return found  # the next diagonal step would cut a corner or enter a wall
            i += di
            j += dj
            step_onto(i, j)
            if (i == gi and j == gj) or run == SPLIT:  # the goal, or the split of a long run: its scans wait
                return found + [(i, j)]
            found += [c for c in (jump_straight(i, j, di, 0), jump_straight(i, j, 0, dj)) if c is not None]
        return found

    g: dict[Cell, float] = {start: 0.0}
    counts: dict[Cell, tuple[int, int]] = {start: (0, 0)}  # straight and diagonal moves of the best path so far
    parent: dict[Cell, Cell | None] = {start: None}
    closed: set[Cell] = set()
    h0 = _octile_parts(start, goal) if use_heuristic else (0, 0)
    counter = 0
    open_heap = [(h0[0] + h0[1] * SQRT2, h0[0] + h0[1] * SQRT2, 0, start)]
    expanded = 0
    while open_heap:
        *_, cur = heapq.heappop(open_heap)
        if cur in closed:
            continue  # a stale entry: this jump point was already closed with a smaller G
        closed.add(cur)
        expanded += 1
        ci, cj = cur
        if mask is not None:
            mask[ci - mi, cj - mj] = True
        if cur == goal:
            a, b = counts[cur]
            return _full_path(parent, cur), a + b * SQRT2, expanded, touched
        a, b = counts[cur]
        for di, dj in _successor_moves(free, cur, parent[cur]):
            if di and dj:
                found = jump_diagonal(ci, cj, di, dj)
            else:
                nxt = jump_straight(ci, cj, di, dj)
                found = [nxt] if nxt is not None else []
            for nxt in found:
                if nxt in closed:
                    continue
                da, db = _octile_parts(cur, nxt)  # along the diagonal-first path the jump took
                na, nb = a + da, b + db
                ng = na + nb * SQRT2
                if ng < g.get(nxt, math.inf):
                    g[nxt], counts[nxt], parent[nxt] = ng, (na, nb), cur
                    counter += 1
                    ha, hb = _octile_parts(nxt, goal) if use_heuristic else (0, 0)
                    heapq.heappush(open_heap, ((na + ha) + (nb + hb) * SQRT2, ha + hb * SQRT2, counter, nxt))
    return None, math.inf, expanded, touched


def _octile_parts(a: Cell, b: Cell) -> tuple[int, int]:
    """The octile distance as (straight moves, diagonal moves)."""
    dx, dy = abs(a[0] - b[0]), abs(a[1] - b[1])
    return max(dx, dy) - min(dx, dy), min(dx, dy)


def _successor_moves(free, cur: Cell, par: Cell | None) -> list[tuple[int, int]]:
    """The moves JPS keeps at a jump point, given where it was reached from (the pruning rules above)."""
    if par is None:
        return list(_ALL_MOVES)
    ci, cj = cur
    ddi, ddj = ci - par[0], cj - par[1]
    di = _sign(ddi) if abs(ddi) >= abs(ddj) else 0  # the last move of the diagonal-first path from the parent
    dj = _sign(ddj) if abs(ddj) >= abs(ddi) else 0
    if di and dj:
        return [(di, 0), (0, dj), (di, dj)]
    moves = [(di, dj)]
    forced = []
    for s in (1, -1):
        if di and free(ci, cj + s) and not free(ci - di, cj + s):
            moves.append((0, s))
            forced.append((di, s))
        elif dj and free(ci + s, cj) and not free(ci + s, cj - dj):
            moves.append((s, 0))
            forced.append((s, dj))
    return moves + forced


def _sign(v: int) -> int:
    return (v > 0) - (v < 0)


def _full_path(parent: dict[Cell, Cell | None], cur: Cell) -> list[Cell]:
    """The cell path from the start to `cur`: every cell of the diagonal-first path between two jump points."""
    points = []
    node: Cell | None = cur
    while node is not None:
        points.append(node)
        node = parent[node]
    points.reverse()
    path = [points[0]]
    for (ai, aj), (bi, bj) in zip(points, points[1:], strict=False):
        di, dj = _sign(bi - ai), _sign(bj - aj)
        diagonal = min(abs(bi - ai), abs(bj - aj))
        path += [(ai + k * di, aj + k * dj) for k in range(1, diagonal + 1)]
        ai, aj = ai + diagonal * di, aj + diagonal * dj
        di, dj = (di, 0) if abs(bi - ai) else (0, dj)
        path += [(ai + k * di, aj + k * dj) for k in range(1, max(abs(bi - ai), abs(bj - aj)) + 1)]
    return path


# -- the compiled kernel ---------------------------------------------------------------------------

_kernel: ModuleType | None | bool = False  # False: not looked for yet


def compiled() -> _Compiled | None:
    """The compiled kernel, or None (numba not installed, or COMPANION_PURE_ASTAR=1); looked up on first use."""
    global _kernel
    if _kernel is False:
        _kernel = None
        if os.environ.get("COMPANION_PURE_ASTAR", "") != "1":
            numba_cache_dir()  # the A* kernel's folder, before numba is imported (a bench may search JPS first)
            try:
                from companion.planner import _jps_numba  # noqa: PLC0415 - numba: imported only when a search runs
            except ImportError:
                pass
            else:
                _kernel = _Compiled(_jps_numba)
    return _kernel  # type: ignore[return-value]


def warm_up() -> None:
    """Compile the kernel now, or load it from numba's cache (seconds), outside any timing. A no-op without numba."""
    if compiled() is not None:
        jps(np.zeros((3, 3), dtype=bool), (0, 0), (2, 2), scanned=True)


class _Compiled:
    """The numba kernel with its state arrays, kept between calls and grown to the largest window seen."""

    def __init__(self, module: ModuleType):
        self.jit = module
        self.capacity = 0
        self.gen = 0
        self._dummy_mask = np.zeros((1, 1), dtype=bool)

    def _reserve(self, cells: int) -> None:
        if cells > self.capacity:
            # np.zeros maps fresh zero pages: only the pages a search touches become memory
            self.state = np.zeros((cells, 4), dtype=np.int32)  # stamp, straight, diagonal, parent jump point
            rows = max(cells // 64, 64)  # the open list; the kernel doubles it when it fills up
            self.heap = np.empty((rows, 4))  # F, H, order, cell: whole numbers are exact in a float below 2**53
            self.capacity, self.gen = cells, 0
        self.gen += 1
        if 2 * self.gen + 1 >= 2**31:  # stamps would overflow: start the generations again
            self.state[:, 0] = 0
            self.gen = 1

    def search_compiled(self, occupied: np.ndarray, start: Cell, goal: Cell, win: Window, use_heuristic: bool,
                        mask: np.ndarray | None, mask_origin: Cell,
                        as_array: bool = False) -> tuple[list[Cell] | np.ndarray | None, float, int, int]:
        i0, j0, i1, j1 = win
        self._reserve((i1 - i0) * (j1 - j0))
        found, expanded, touched, a, b, heap = self.jit.search(
            occupied, start[0], start[1], goal[0], goal[1], i0, j0, i1, j1, use_heuristic,
            self._dummy_mask if mask is None else mask, mask_origin[0], mask_origin[1], mask is not None,
            self.gen, self.state, self.heap)
        self.heap = heap
        if not found:
            return None, math.inf, int(expanded), int(touched)
        cells = self.jit.full_path(self.state, (goal[0] - i0) * (j1 - j0) + (goal[1] - j0), j1 - j0, i0, j0)
        path = cells if as_array else list(zip(cells[:, 0].tolist(), cells[:, 1].tolist(), strict=True))
        return path, a + b * SQRT2, int(expanded), int(touched)
