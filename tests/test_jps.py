"""Jump point search against A*: the same optimal cost on every map, a full cell path a caller can fly, and the
compiled kernel running the pure one's search move for move; every shipped MovingAI optimal length matched.

The path may differ from A*'s among equal-cost ones, so paths are checked for what a caller relies on (each step
one cell, free, no corner cut, inside the window, its length the cost), not compared with A*'s.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.bench.movingai import parse_map, parse_scenarios
from companion.planner import jps as jps_mod
from companion.planner.astar import AStarResult, astar
from companion.planner.jps import JPSResult, jps, jps_compiled, jps_py

MOVINGAI = Path(__file__).resolve().parent / "data" / "movingai"


@st.composite
def grids(draw, max_n: int = 24):
    """A random grid (density 0..45 %), a window that may cut it, and ends that may be blocked or outside."""
    nx, ny = draw(st.integers(1, max_n)), draw(st.integers(1, max_n))
    density = draw(st.sampled_from([0.0, 0.1, 0.2, 0.3, 0.45]))
    occ = np.random.default_rng(draw(st.integers(0, 2**32 - 1))).random((nx, ny)) < density
    cell = st.tuples(st.integers(-1, nx), st.integers(-1, ny))
    start, goal = draw(cell), draw(cell)
    if draw(st.booleans()):  # most problems worth solving have free ends
        for c in (start, goal):
            if 0 <= c[0] < nx and 0 <= c[1] < ny:
                occ[c] = False
    window = draw(st.one_of(st.none(), st.tuples(st.integers(-2, nx), st.integers(-2, ny),
                                                 st.integers(0, nx + 2), st.integers(0, ny + 2))))
    return occ, start, goal, window


def assert_flyable(res: AStarResult, occ: np.ndarray, start, goal) -> None:
    """A found path runs start to goal one cell a step through free cells of the window, cuts no corner, and
    its length is the cost."""
    i0, j0, i1, j1 = res.window
    path = res.path
    assert path[0] == tuple(start) and path[-1] == tuple(goal)
    for (ai, aj), (bi, bj) in zip(path, path[1:], strict=False):
        assert max(abs(bi - ai), abs(bj - aj)) == 1
        assert not occ[bi, bj] and i0 <= bi < i1 and j0 <= bj < j1
        if ai != bi and aj != bj:
            assert not occ[ai, bj] and not occ[bi, aj], "a diagonal step cut a corner"
    assert res.cost == pytest.approx(sum(math.dist(a, b) for a, b in zip(path, path[1:], strict=False)), abs=1e-9)


def same_search(a: JPSResult, b: JPSResult) -> None:
    """Two results of the same search are equal in everything a caller reads."""
    assert a.path == b.path
    assert a.cost == b.cost or (math.isinf(a.cost) and math.isinf(b.cost))
    assert (a.expanded, a.touched, a.window) == (b.expanded, b.touched, b.window)
    if a.scanned is not None or b.scanned is not None:
        assert np.array_equal(a.scanned, b.scanned)


def needs_the_compiled_kernel() -> None:
    if jps_mod.compiled() is None:
        pytest.skip("the compiled kernel is unavailable (numba missing or COMPANION_PURE_ASTAR=1)")


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(grids(), st.booleans())
def test_jps_finds_the_cost_astar_finds(case, heuristic):
    occ, start, goal, window = case
    ref = astar(occ, start, goal, window, use_heuristic=heuristic)
    got = jps_py(occ, start, goal, window, use_heuristic=heuristic, scanned=True)
    assert isinstance(got, AStarResult)
    assert got.window == ref.window
    assert got.found == ref.found
    if ref.found:
        assert abs(got.cost - ref.cost) <= 1e-9
        assert_flyable(got, occ, start, goal)
        assert got.scanned.sum() >= 1 and got.expanded >= 1
    else:
        assert got.path is None and math.isinf(got.cost)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(grids(max_n=40), st.booleans())
def test_the_compiled_kernel_runs_the_pure_ones_search(case, heuristic):
    needs_the_compiled_kernel()
    occ, start, goal, window = case
    same_search(jps_py(occ, start, goal, window, use_heuristic=heuristic, scanned=True),
                jps_compiled(occ, start, goal, window, use_heuristic=heuristic, scanned=True))
    listed = jps_compiled(occ, start, goal, window, use_heuristic=heuristic)
    same_search(jps_py(occ, start, goal, window, use_heuristic=heuristic), listed)
    # the same search with the path as the kernel's array: the same cells, in (i, j) rows
    rows = jps_compiled(occ, start, goal, window, use_heuristic=heuristic, path_as_array=True)
    if listed.path is None:
        assert rows.path is None
    else:
        assert isinstance(rows.path, np.ndarray) and rows.path.shape == (len(listed.path), 2)
        same_search(listed, JPSResult([tuple(c) for c in rows.path.tolist()], rows.cost, rows.expanded,
                                      rows.scanned, rows.window, rows.touched))


def test_a_serpentine_maze_and_no_path():
    occ = np.zeros((43, 41), dtype=bool)
    occ[2:41:4, 0:38] = True  # walls from the west with a gap at the east ...
    occ[4:41:4, 3:41] = True  # ... and from the east with a gap at the west: a serpentine
    ref, got = astar(occ, (0, 0), (42, 40)), jps(occ, (0, 0), (42, 40))
    assert got.cost == pytest.approx(ref.cost, abs=1e-9) and ref.cost > 300
    assert_flyable(got, occ, (0, 0), (42, 40))
    assert got.expanded < ref.expanded / 5  # a jump point at each bend, not each cell of the corridors
    occ[41, :] = True  # seal the last corridor
    got = jps(occ, (0, 0), (42, 40))
    assert not got.found and got.path is None and math.isinf(got.cost)


def test_open_ground_costs_a_jump_point_a_split_not_a_quadrant():
    """On an empty grid a jump stops only every SPLIT cells (and the plateau of equal-cost paths is crossed, not
    scanned whole); a goal two cells away reads the same few thousand cells whatever the size of the grid."""
    occ = np.zeros((300, 200), dtype=bool)
    got = jps(occ, (0, 0), (299, 150))
    assert got.cost == pytest.approx(149 + 150 * math.sqrt(2), abs=1e-9)
    assert len(got.path) == 300
    assert got.touched < occ.size / 2
    for n in (200, 1000):
        near = jps(np.zeros((n, n), dtype=bool), (n // 2, n // 2), (n // 2 + 2, n // 2 + 1))
        assert near.cost == pytest.approx(1 + math.sqrt(2), abs=1e-9) and near.expanded == 2
        assert near.touched <= 8 * (2 * jps_mod.SPLIT) ** 2 // 4


def test_blocked_or_outside_ends_and_the_trivial_search():
    occ = np.zeros((5, 5), dtype=bool)
    occ[2, 2] = True
    for start, goal in (((2, 2), (0, 0)), ((0, 0), (2, 2)), ((0, 0), (5, 5)), ((-1, 0), (4, 4))):
        res = jps(occ, start, goal)
        assert not res.found and res.expanded == 0 and res.touched == 0
    res = jps(occ, (1, 3), (1, 3))
    assert res.path == [(1, 3)] and res.cost == 0.0 and res.expanded == 1


def test_a_mask_of_the_whole_grid_marks_what_the_jumps_read():
    occ = np.random.default_rng(3).random((60, 50)) < 0.2
    occ[0, 0] = occ[59, 49] = False
    mask = np.zeros_like(occ)
    res = jps(occ, (0, 0), (59, 49), scanned=mask)
    assert res.scanned is mask and mask.any()
    assert all(mask[c] for c in res.path[::10] if res.found)  # the jumps stepped on every cell of the path
    assert not (mask & occ).any()  # and never onto a wall
    assert int(mask.sum()) <= res.touched + res.expanded


def test_a_heap_that_fills_up_grows_and_keeps_the_answer():
    needs_the_compiled_kernel()
    occ = np.random.default_rng(5).random((120, 120)) < 0.25
    occ[0, 0] = occ[119, 119] = False
    ref = jps_py(occ, (0, 0), (119, 119))
    kernel = jps_mod.compiled()
    kernel._reserve(400 * 400)  # a window bigger than any before ...
    kernel.gen -= 1
    kernel.heap = kernel.heap[:1]  # ... with a heap of one row
    same_search(ref, jps_compiled(occ, (0, 0), (119, 119)))


def test_the_pure_kernel_is_the_fallback(monkeypatch):
    occ = np.random.default_rng(7).random((30, 30)) < 0.2
    occ[0, 0] = occ[29, 29] = False
    monkeypatch.setattr(jps_mod, "_kernel", None)  # as when numba is missing or COMPANION_PURE_ASTAR=1
    same_search(jps(occ, (0, 0), (29, 29)), jps_py(occ, (0, 0), (29, 29)))
    with pytest.raises(RuntimeError, match="unavailable"):
        jps_compiled(occ, (0, 0), (29, 29))


@pytest.mark.parametrize("name", sorted(p.name.removesuffix(".map.scen") for p in MOVINGAI.glob("*.map.scen")))
def test_every_movingai_optimal_length_is_matched(name):
    occ = parse_map((MOVINGAI / f"{name}.map").read_text())
    scenarios = parse_scenarios((MOVINGAI / f"{name}.map.scen").read_text())
    assert scenarios
    every = 12  # A* runs on a sample
    if jps_mod.compiled() is None:
        scenarios, every = scenarios[::50], 1  # the pure kernels take ~30x longer: a sample of both
    expanded = {"jps": 0, "astar": 0}
    for k, sc in enumerate(scenarios):
        got = jps(occ, sc.start, sc.goal)
        assert abs(got.cost - sc.optimal_length) <= sc.tolerance, (name, sc)
        if k % every == 0:  # the same cost as A*'s to 1e-9, and far fewer cells expanded
            ref = astar(occ, sc.start, sc.goal)
            assert abs(got.cost - ref.cost) <= 1e-9, (name, sc)
            assert_flyable(got, occ, sc.start, sc.goal)
            expanded["jps"] += got.expanded
            expanded["astar"] += ref.expanded
    assert expanded["jps"] < expanded["astar"] / 2
