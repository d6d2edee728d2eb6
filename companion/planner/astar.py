"""A* on an 8-connected occupancy grid (section 2 of the paper): F = G + H, open and closed lists.

G is the cost from the start (1 per straight move, sqrt 2 per diagonal), H the octile distance to
the target, which is exact on an empty 8-connected grid and so admissible and consistent. With
H = 0 the same search is Dijkstra's. A diagonal move is allowed only when both straight cells it
passes are free: the path never cuts the corner of an occupied cell.

`astar()` is the one entry point the planner calls. It searches only inside a window (i0, j0, i1, j1,
exclusive) and counts every cell it expanded; only when asked does it also mark them (the grey
"scanned area" of the paper's figures) in a boolean mask. Two kernels run the same search move for move:
a compiled one (numba, `_astar_numba.py`) that works on the numpy grid in place, and this module's pure
Python one, the reference the tests hold the compiled one to and the fallback where numba is missing or
COMPANION_PURE_ASTAR=1 is set.

Tie-breaking, the same in both: the open list pops the smallest F; on equal F the smallest H (the node
deepest along its path, so a plateau of equal F is crossed, not flooded); then the first pushed. G and H
are kept as whole counts of straight and diagonal moves, so cells whose F is equal in exact arithmetic
get the same float, and the rule sees every tie (summing 1s and sqrt 2s in float would not).
"""

from __future__ import annotations

import heapq
import math
import os
import sys
from dataclasses import dataclass
from types import ModuleType

import numpy as np

Cell = tuple[int, int]
Window = tuple[int, int, int, int]

SQRT2 = math.sqrt(2.0)
# (di, dj, straight, diagonal): four straight moves, then four diagonal ones, as the compiled kernel has them
_MOVES = ((1, 0, 1, 0), (-1, 0, 1, 0), (0, 1, 1, 0), (0, -1, 1, 0),
          (1, 1, 0, 1), (1, -1, 0, 1), (-1, 1, 0, 1), (-1, -1, 0, 1))


@dataclass
class AStarResult:
    path: list[Cell] | None  # start .. goal inclusive, None when the goal cannot be reached in the window
    cost: float  # in cells (multiply by cell size for metres); inf without a path
    expanded: int = 0  # cells taken off the open list and closed, the goal included
    # only when asked (astar's `scanned`): True at every expanded cell; over the window (offset `window[:2]`),
    # or over the whole grid when the caller handed in its own mask
    scanned: np.ndarray | None = None
    window: Window | None = None  # the window searched, clipped to the grid

    @property
    def found(self) -> bool:
        return self.path is not None


def octile(a: Cell, b: Cell) -> float:
    dx, dy = abs(a[0] - b[0]), abs(a[1] - b[1])
    return (max(dx, dy) - min(dx, dy)) + min(dx, dy) * SQRT2


def astar(occupied: np.ndarray, start: Cell, goal: Cell, window: Window | None = None,
          use_heuristic: bool = True, scanned: bool | np.ndarray = False) -> AStarResult:
    """Shortest 8-connected path from start to goal through free cells of `occupied` (bool [i, j]).

    `scanned`: False (count only), True (a new mask over the window), or a bool array shaped like
    `occupied` to mark the expanded cells into (the planner keeps one for the whole flight).
    """
    kernel = compiled()
    return _run(kernel.search_compiled if kernel is not None else _search_py,
                occupied, start, goal, window, use_heuristic, scanned)


def astar_py(occupied: np.ndarray, start: Cell, goal: Cell, window: Window | None = None,
             use_heuristic: bool = True, scanned: bool | np.ndarray = False) -> AStarResult:
    """`astar` on the pure-Python kernel, whatever is installed: the reference."""
    return _run(_search_py, occupied, start, goal, window, use_heuristic, scanned)


def astar_compiled(occupied: np.ndarray, start: Cell, goal: Cell, window: Window | None = None,
                   use_heuristic: bool = True, scanned: bool | np.ndarray = False) -> AStarResult:
    """`astar` on the compiled kernel; RuntimeError when it is unavailable (no numba, or COMPANION_PURE_ASTAR=1)."""
    kernel = compiled()
    if kernel is None:
        raise RuntimeError("the compiled A* kernel is unavailable (numba missing or COMPANION_PURE_ASTAR=1)")
    return _run(kernel.search_compiled, occupied, start, goal, window, use_heuristic, scanned)


def dijkstra(occupied: np.ndarray, start: Cell, goal: Cell, window: Window | None = None,
             scanned: bool | np.ndarray = False) -> AStarResult:
    """A* with H = 0, as the paper notes."""
    return astar(occupied, start, goal, window, use_heuristic=False, scanned=scanned)


def _run(search, occupied: np.ndarray, start: Cell, goal: Cell, window: Window | None, use_heuristic: bool,
         scanned: bool | np.ndarray) -> AStarResult:
    """What both kernels share: clip the window, refuse ends outside it or blocked, set up the mask."""
    if not isinstance(occupied, np.ndarray) or occupied.dtype != np.bool_ or not occupied.flags.c_contiguous:
        # one layout for the compiled kernel (another would be compiled anew, for seconds, at its first call)
        occupied = np.ascontiguousarray(occupied, dtype=np.bool_)
    nx, ny = occupied.shape
    i0, j0, i1, j1 = window if window is not None else (0, 0, nx, ny)
    win = (max(i0, 0), max(j0, 0), min(i1, nx), min(j1, ny))
    i0, j0, i1, j1 = win
    if isinstance(scanned, np.ndarray):
        if scanned.shape != occupied.shape or scanned.dtype != np.bool_ or not scanned.flags.c_contiguous:
            raise ValueError(f"scanned mask must be a C-contiguous bool array shaped {occupied.shape}, "
                             f"not {scanned.dtype} {scanned.shape}")
        mask, mask_origin = scanned, (0, 0)
    elif scanned:
        mask, mask_origin = np.zeros((max(i1 - i0, 0), max(j1 - j0, 0)), dtype=bool), (i0, j0)
    else:
        mask, mask_origin = None, (0, 0)
    start, goal = (int(start[0]), int(start[1])), (int(goal[0]), int(goal[1]))
    inside = (i0 <= start[0] < i1 and j0 <= start[1] < j1 and i0 <= goal[0] < i1 and j0 <= goal[1] < j1)
    if not inside or occupied[start] or occupied[goal]:
        return AStarResult(None, math.inf, 0, mask, win)
    path, cost, expanded = search(occupied, start, goal, win, use_heuristic, mask, mask_origin)
    return AStarResult(path, cost, expanded, mask, win)


def _search_py(occupied: np.ndarray, start: Cell, goal: Cell, win: Window, use_heuristic: bool,
               mask: np.ndarray | None, mask_origin: Cell) -> tuple[list[Cell] | None, float, int]:
    """The pure-Python kernel: state in dicts (it grows with the cells touched, not the window), the grid
    read in place through a flat memoryview."""
    i0, j0, i1, j1 = win
    ny = occupied.shape[1]
    blocked = memoryview(occupied).cast("B")  # flat [i * ny + j], no copy (`_run` made it C-contiguous bool)
    gi, gj = goal
    g: dict[int, float] = {}
    counts: dict[int, tuple[int, int]] = {}  # straight and diagonal moves of the best path so far
    parent: dict[int, int] = {}
    closed: set[int] = set()
    s, goal_flat = start[0] * ny + start[1], gi * ny + gj
    g[s], counts[s], parent[s] = 0.0, (0, 0), -1
    h0 = octile(start, goal) if use_heuristic else 0.0
    counter = 0  # last tie-break, first in first out: deterministic
    open_heap = [(h0, h0, 0, s)]
    expanded = 0
    ha = hb = 0
    while open_heap:
        *_, cur = heapq.heappop(open_heap)
        if cur in closed:
            continue  # a stale entry: this cell was already closed with a smaller G
        closed.add(cur)
        expanded += 1
        ci, cj = divmod(cur, ny)
        if mask is not None:
            mask[ci - mask_origin[0], cj - mask_origin[1]] = True
        if cur == goal_flat:
            a, b = counts[cur]
            return _walk_back(parent, cur, ny), a + b * SQRT2, expanded
        a, b = counts[cur]
        for di, dj, da, db in _MOVES:
            ni, nj = ci + di, cj + dj
            if not (i0 <= ni < i1 and j0 <= nj < j1):
                continue
            n = ni * ny + nj
            if blocked[n] or n in closed:
                continue
            if db and (blocked[ci * ny + nj] or blocked[ni * ny + cj]):
                continue  # no corner cutting
            na, nb = a + da, b + db
            ng = na + nb * SQRT2
            if ng < g.get(n, math.inf):
                g[n], counts[n], parent[n] = ng, (na, nb), cur
                counter += 1
                if use_heuristic:
                    dx, dy = abs(ni - gi), abs(nj - gj)
                    ha, hb = max(dx, dy) - min(dx, dy), min(dx, dy)
                heapq.heappush(open_heap, ((na + ha) + (nb + hb) * SQRT2, ha + hb * SQRT2, counter, n))
    return None, math.inf, expanded


def _walk_back(parent: dict[int, int], cur: int, ny: int) -> list[Cell]:
    path = []
    while cur != -1:
        path.append(divmod(cur, ny))
        cur = parent[cur]
    return path[::-1]


# -- the compiled kernel ---------------------------------------------------------------------------

_kernel: ModuleType | None | bool = False  # False: not looked for yet


def numba_cache_dir() -> str | None:
    """Point numba's on-disk cache of the compiled kernel outside the installed package; before numba is imported.

    numba's default is beside the module, site-packages/companion/planner/__pycache__: a later `pip install -e` of
    the same venv removes the wheel's files but not those, and the folder they keep, now a namespace package, hides
    the editable install (`companion --version`: "cannot import name '__version__'", issue 22.1). The folder is
    the user's own NUMBA_CACHE_DIR if set, else $XDG_CACHE_HOME/companion/numba (XDG's default: ~/.cache). When
    it cannot be written, NUMBA_CACHE_DIR is set empty for this process and None returned: the kernel is then
    compiled on each run and cached nowhere (numba would fall back to the package's folder)."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = xdg if os.path.isabs(xdg) else os.path.join(os.path.expanduser("~"), ".cache")  # (XDG: relative is unset)
    folder = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(base, "companion", "numba")
    try:
        os.makedirs(folder, exist_ok=True)
        writable = os.access(folder, os.W_OK | os.X_OK)
    except OSError:
        writable = False
    os.environ["NUMBA_CACHE_DIR"] = folder if writable else ""
    if (config := sys.modules.get("numba.core.config")) is not None:  # numba imported already: it read the env then
        config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
    return folder if writable else None


def compiled() -> ModuleType | None:
    """The compiled kernel's module, or None (numba not installed, or COMPANION_PURE_ASTAR=1).

    Looked up once, on the first search, so neither `import companion` nor a run that never plans pays
    for numba's import. Its cache goes where `numba_cache_dir` says, never into the installed package."""
    global _kernel
    if _kernel is False:
        _kernel = None
        if os.environ.get("COMPANION_PURE_ASTAR", "") != "1":
            numba_cache_dir()
            try:
                from companion.planner import _astar_numba  # noqa: PLC0415 - numba, optional and heavy: on the first search
            except ImportError:
                pass
            else:
                _kernel = _Compiled(_astar_numba)
    return _kernel  # type: ignore[return-value]


def warm_up() -> None:
    """Compile the kernel now, or load it from numba's cache: the first call costs seconds (tens of seconds
    cold on a small board), which must not fall in the middle of a flight. A no-op without numba."""
    kernel = compiled()
    if kernel is not None:
        astar(np.zeros((3, 3), dtype=bool), (0, 0), (2, 2), scanned=True)
        xs = np.array([0.5, 1.5, 2.5])
        kernel.shortcut(np.zeros((3, 3), dtype=bool), 0, 0, 3, 3, 0.0, 0.0, 1.0, xs, xs)


class _Compiled:
    """The numba kernel with its state arrays, kept between calls and grown to the largest window seen."""

    def __init__(self, module: ModuleType):
        self.jit = module
        self.shortcut = module.shortcut
        self.segment_free = module.segment_free
        self.capacity = 0
        self.gen = 0
        self._dummy_mask = np.zeros((1, 1), dtype=bool)

    def _reserve(self, cells: int) -> None:
        if cells > self.capacity:
            # np.zeros maps fresh zero pages: only the pages a search touches become memory
            self.state = np.zeros((cells, 4), dtype=np.int32)  # stamp, straight, diagonal, move in
            rows = max(cells // 16, 64)  # the open list; the kernel doubles it when it fills up
            self.heap = (np.empty(rows), np.empty(rows), np.empty(rows, dtype=np.int64), np.empty(rows, dtype=np.int32))
            self.capacity, self.gen = cells, 0
        self.gen += 1
        if 2 * self.gen + 1 >= 2**31:  # stamps would overflow: start the generations again
            self.state[:, 0] = 0
            self.gen = 1

    def search_compiled(self, occupied: np.ndarray, start: Cell, goal: Cell, win: Window, use_heuristic: bool,
                        mask: np.ndarray | None, mask_origin: Cell) -> tuple[list[Cell] | None, float, int]:
        i0, j0, i1, j1 = win
        self._reserve((i1 - i0) * (j1 - j0))
        found, expanded, a, b, *heap = self.jit.search(
            occupied, start[0], start[1], goal[0], goal[1], i0, j0, i1, j1, use_heuristic,
            self._dummy_mask if mask is None else mask, mask_origin[0], mask_origin[1], mask is not None,
            self.gen, self.state, *self.heap)
        self.heap = tuple(heap)
        if not found:
            return None, math.inf, int(expanded)
        cells = self.jit.walk_back(self.state, (goal[0] - i0) * (j1 - j0) + (goal[1] - j0), j1 - j0, i0, j0)
        return list(zip(cells[:, 0].tolist(), cells[:, 1].tolist(), strict=True)), a + b * SQRT2, int(expanded)
