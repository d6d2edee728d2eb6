"""The compiled A* kernel against the pure-Python reference: same path, cost, count and scanned cells.

Both kernels must run the same search move for move (the tests compare whole paths, not just costs), so
the planner flies the same path whichever is installed. The line-of-sight test that `path.shortcut` uses is
held to `OccupancyGrid.segment_free` the same way.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from companion.planner import astar as astar_mod
from companion.planner.astar import SQRT2, astar, astar_compiled, astar_py
from companion.planner.path import shortcut
from companion.world.geometry import OccupancyGrid

numba = pytest.importorskip("numba", reason="the compiled kernel needs numba")


def same(a, b) -> None:
    """Two results of the same search are equal in everything a caller reads."""
    assert a.path == b.path
    assert a.cost == b.cost or (math.isinf(a.cost) and math.isinf(b.cost))
    assert a.expanded == b.expanded
    assert a.window == b.window
    if a.scanned is not None or b.scanned is not None:
        assert np.array_equal(a.scanned, b.scanned)


@st.composite
def maps(draw, max_n: int = 24):
    """A random grid (density 0..45 %), a window that may cut it, and ends that may be blocked or outside."""
    nx, ny = draw(st.integers(2, max_n)), draw(st.integers(2, max_n))
    density = draw(st.sampled_from([0.0, 0.1, 0.2, 0.3, 0.45]))
    seed = draw(st.integers(0, 2**32 - 1))
    occ = np.random.default_rng(seed).random((nx, ny)) < density
    cell = st.tuples(st.integers(-1, nx), st.integers(-1, ny))
    start, goal = draw(cell), draw(cell)
    window = draw(st.one_of(st.none(), st.tuples(st.integers(-2, nx), st.integers(-2, ny),
                                                 st.integers(0, nx + 2), st.integers(0, ny + 2))))
    return occ, start, goal, window


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(maps(), st.booleans())
def test_the_compiled_kernel_runs_the_pure_ones_search(case, heuristic):
    occ, start, goal, window = case
    ref = astar_py(occ, start, goal, window, use_heuristic=heuristic, scanned=True)
    got = astar_compiled(occ, start, goal, window, use_heuristic=heuristic, scanned=True)
    same(ref, got)
    assert ref.expanded == int(np.count_nonzero(ref.scanned))  # every cell is expanded once
    if ref.found:
        assert ref.path[0] == start and ref.path[-1] == goal
        assert ref.cost == pytest.approx(sum(math.dist(a, b) for a, b in zip(ref.path, ref.path[1:], strict=False)))


@settings(max_examples=60, deadline=None)
@given(maps(max_n=60))
def test_ends_that_are_free_and_inside_on_larger_maps(case):
    occ, start, goal, _ = case
    start = (min(max(start[0], 0), occ.shape[0] - 1), min(max(start[1], 0), occ.shape[1] - 1))
    goal = (min(max(goal[0], 0), occ.shape[0] - 1), min(max(goal[1], 0), occ.shape[1] - 1))
    occ[start] = occ[goal] = False
    same(astar_py(occ, start, goal), astar_compiled(occ, start, goal))


def test_a_maze_and_no_path():
    occ = np.zeros((43, 41), dtype=bool)
    occ[2:41:4, 0:38] = True  # walls from the west with a gap at the east ...
    occ[4:41:4, 3:41] = True  # ... and from the east with a gap at the west: a serpentine
    ref, got = astar_py(occ, (0, 0), (42, 40)), astar_compiled(occ, (0, 0), (42, 40))
    same(ref, got)
    assert ref.found and ref.cost > 300
    occ[41, :] = True  # seal the last corridor
    ref, got = astar_py(occ, (0, 0), (42, 40)), astar_compiled(occ, (0, 0), (42, 40))
    same(ref, got)
    assert not ref.found and ref.expanded > 0


def test_blocked_or_outside_ends_expand_nothing():
    occ = np.zeros((6, 6), dtype=bool)
    occ[2, 2] = True
    for kernel in (astar_py, astar_compiled):
        for start, goal, window in [((2, 2), (5, 5), None), ((0, 0), (2, 2), None), ((0, 0), (6, 0), None),
                                    ((0, 0), (5, 5), (1, 1, 6, 6)), ((-1, 0), (5, 5), None)]:
            r = kernel(occ, start, goal, window)
            assert not r.found and r.expanded == 0 and math.isinf(r.cost)
        r = kernel(occ, (3, 3), (3, 3))
        assert r.path == [(3, 3)] and r.cost == 0.0 and r.expanded == 1


def test_equal_f_plateau_is_crossed_not_flooded():
    # on an empty grid every cell of the octile parallelogram between the ends has the same F; preferring the
    # deeper node walks straight through it: only the path's own cells are expanded
    occ = np.zeros((300, 300), dtype=bool)
    for kernel in (astar_py, astar_compiled):
        for goal in [(299, 299), (299, 120), (40, 250), (0, 299)]:
            r = kernel(occ, (0, 0), goal)
            assert r.expanded == len(r.path) == max(goal) + 1
            dx, dy = sorted(goal)
            assert r.cost == (dy - dx) + dx * SQRT2


def test_ties_are_broken_the_same_way_every_time():
    occ = np.random.default_rng(7).random((80, 80)) < 0.25
    occ[0, 0] = occ[79, 79] = False
    first = astar_compiled(occ, (0, 0), (79, 79), scanned=True)
    for _ in range(3):
        same(first, astar_compiled(occ, (0, 0), (79, 79), scanned=True))
        same(first, astar_py(occ, (0, 0), (79, 79), scanned=True))


def test_a_mask_of_the_whole_grid_accumulates_over_searches():
    occ = np.zeros((30, 30), dtype=bool)
    occ[15, 0:28] = True
    mask = np.zeros_like(occ)
    a = astar(occ, (10, 5), (20, 5), window=(5, 0, 25, 30), scanned=mask)
    assert a.scanned is mask and int(mask.sum()) == a.expanded
    assert not mask[:5].any() and not mask[25:].any()  # nothing outside the window
    b = astar(occ, (0, 29), (29, 29), scanned=mask)
    own_a = astar(occ, (10, 5), (20, 5), window=(5, 0, 25, 30), scanned=True)  # over the window
    own_b = astar(occ, (0, 29), (29, 29), scanned=True)
    assert own_a.scanned.shape == (20, 30) and b.expanded == own_b.expanded
    expected = np.zeros_like(occ)
    expected[5:25, :] |= own_a.scanned
    expected |= own_b.scanned
    assert np.array_equal(mask, expected)
    with pytest.raises(ValueError, match="scanned mask"):
        astar(occ, (0, 0), (1, 1), scanned=np.zeros((3, 3), dtype=bool))


def test_a_heap_that_fills_up_grows_and_keeps_the_answer():
    from companion.planner import _astar_numba

    kernel = astar_mod._Compiled(_astar_numba)
    kernel._reserve(60 * 60)
    kernel.heap = (np.empty(1), np.empty(1), np.empty(1, dtype=np.int64), np.empty(1, dtype=np.int32))  # one entry
    occ = np.zeros((60, 60), dtype=bool)
    occ[20:40, 35] = True
    got = kernel.search_compiled(occ, (30, 30), (59, 59), (0, 0, 60, 60), False, None, (0, 0))
    assert kernel.heap[0].shape[0] >= 64  # it grew
    ref = astar_py(occ, (30, 30), (59, 59), use_heuristic=False)
    assert got == (ref.path, ref.cost, ref.expanded)


def test_the_pure_kernel_is_the_fallback(monkeypatch):
    monkeypatch.setenv("COMPANION_PURE_ASTAR", "1")
    monkeypatch.setattr(astar_mod, "_kernel", False)  # look again
    assert astar_mod.compiled() is None
    with pytest.raises(RuntimeError, match="unavailable"):
        astar_compiled(np.zeros((3, 3), dtype=bool), (0, 0), (2, 2))
    occ = np.zeros((12, 12), dtype=bool)
    occ[6, 1:] = True
    same(astar(occ, (0, 11), (11, 11)), astar_py(occ, (0, 11), (11, 11)))
    monkeypatch.delenv("COMPANION_PURE_ASTAR")
    monkeypatch.setattr(astar_mod, "_kernel", False)
    assert astar_mod.compiled() is not None


# -- line of sight ---------------------------------------------------------------------------------

@st.composite
def grids_and_segments(draw):
    nx, ny = draw(st.integers(1, 14)), draw(st.integers(1, 14))
    cell = draw(st.sampled_from([0.5, 1.0, 0.3]))
    origin = (draw(st.sampled_from([0.0, -3.0, 1.25])), draw(st.sampled_from([0.0, 2.0, -0.7])))
    occ = np.random.default_rng(draw(st.integers(0, 2**32 - 1))).random((nx, ny)) < draw(
        st.sampled_from([0.0, 0.05, 0.2]))
    grid = OccupancyGrid.from_array(origin, cell, occ)
    # points on a quarter-cell lattice hit corners and cell lines exactly; others are anywhere (and outside)
    lattice = st.tuples(st.integers(-2, 4 * nx + 2), st.integers(-2, 4 * ny + 2)).map(
        lambda q: (origin[0] + q[0] * cell / 4, origin[1] + q[1] * cell / 4))
    anywhere = st.tuples(st.floats(origin[0] - cell, origin[0] + (nx + 1) * cell),
                         st.floats(origin[1] - cell, origin[1] + (ny + 1) * cell))
    point = st.one_of(lattice, anywhere)
    return grid, draw(st.lists(point, min_size=2, max_size=12))


@settings(max_examples=400, deadline=None)
@given(grids_and_segments())
def test_the_compiled_line_of_sight_agrees_with_segment_free(case):
    grid, points = case
    seg = astar_mod.compiled().segment_free
    whole = np.ascontiguousarray(grid.window())
    for a in points:
        for b in points:
            assert seg(whole, 0, 0, *grid.shape, grid.origin[0], grid.origin[1], grid.cell_size,
                       a[0], a[1], b[0], b[1]) == grid.segment_free(a, b), (a, b)


@settings(max_examples=200, deadline=None)
@given(grids_and_segments())
def test_shortcut_keeps_the_same_points_compiled_or_not(case):
    grid, points = case
    assume(len(points) > 2)
    compiled = shortcut(points, grid)
    kernel, astar_mod._kernel = astar_mod._kernel, None  # the Python loop over grid.segment_free
    try:
        assert shortcut(points, grid) == compiled
    finally:
        astar_mod._kernel = kernel


def test_any_grid_layout_runs_the_one_compiled_signature():
    # another dtype or memory order would make numba compile a second kernel, for seconds, at its first call
    occ = np.random.default_rng(3).random((40, 30)) < 0.2
    occ[0, 0] = occ[39, 29] = False
    ref = astar_compiled(occ, (0, 0), (39, 29))
    signatures = len(astar_mod.compiled().jit.search.signatures)
    for other in (np.asfortranarray(occ), occ.astype(np.uint8), np.ascontiguousarray(occ.T).T):
        same(ref, astar_compiled(other, (0, 0), (39, 29)))
        same(ref, astar_py(other, (0, 0), (39, 29)))
    assert len(astar_mod.compiled().jit.search.signatures) == signatures
