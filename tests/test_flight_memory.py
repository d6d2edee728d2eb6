"""The companion's memory over a long flight (issue 23 item 8): what a flight keeps stays bounded whatever its
length, and the LLVM pages `companion fly` lets go before take-off come back when LLVM runs again. Socket-free,
no flight: the numbers a flight reaches are measured by tools/soak.py (docs/soak-hour.md)."""

import math
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from companion.commands.fly import release_llvm_pages
from companion.planner import Planner, astar, hybrid_kernels, output
from companion.planner.output import TRACE_KEPT, Thinned
from companion.planner.profile import Limits, SpeedProfile, min_time_s
from companion.world import geometry
from companion.world.mission import parse_mission

LINUX = Path("/proc/self/smaps").exists()


def test_the_planners_trace_is_thinned_to_its_bound_keeping_the_start_and_the_newest_in_order(monkeypatch):
    """The trace (the reference points and their modes, for a plot) was one tuple a reference step for the whole
    flight: ~29,000 an hour at 4 m/s, ~2.5 MiB. Now it keeps TRACE_KEPT (here 64) as the flight record's tracks do."""
    monkeypatch.setattr(output, "TRACE_KEPT", 64)
    mission = parse_mission({"name": "open", "start": [0, 0], "waypoints": [[400, 0]], "altitude": 10.0,
                             "world": {"bounds": [[-10, -10], [410, 10]], "obstacles": []}}, source="test")
    planner = Planner(mission)
    position, t = (0.0, 0.0), 0.0
    while not planner.done and t < 2000.0:
        t += 0.1
        position = planner.step(t, position, 0.0, None).target
    trace = planner.stats.trace
    assert planner.done and math.dist(position, (400.0, 0.0)) < 1.0
    assert len(trace) <= 64 + 1 and trace.thinned > 600  # (400 m in 0.5 m steps)
    assert trace[0][:2] == (0.0, 0.0) and trace[-1][:2] == planner.ref  # the first point and the newest
    xs = [x for x, _, _ in trace]
    assert xs == sorted(xs) and max(b - a for a, b in zip(xs, xs[1:], strict=False)) <= 0.5 * trace.stride + 1e-9


def test_three_hours_of_trace_take_no_more_memory_than_one():
    """An hour of reference steps at 4 m/s (0.5 m each: 28,800) and three hours: the trace's memory is the same."""
    def grown(steps):
        tracemalloc.start()
        trace = Thinned(TRACE_KEPT)
        before = tracemalloc.get_traced_memory()[0]
        for k in range(steps):
            trace.append((k * 0.5, float(k % 400), "APF"))
        size = tracemalloc.get_traced_memory()[0] - before
        tracemalloc.stop()
        return size, trace
    hour, trace = grown(28_800)
    three_hours, _ = grown(3 * 28_800)
    assert len(trace) <= TRACE_KEPT + 1 and trace[-1][0] == 28_799 * 0.5
    # ~100 bytes a point kept (a tuple and two floats; the mode's string is shared), whatever the flight's length
    assert three_hours <= hour * 1.05 and hour < TRACE_KEPT * 160


def llvm_mappings() -> list[dict]:
    """This process's mappings of llvmlite's library: perms, Rss and Private_Dirty (kB)."""
    out: list[dict] = []
    for line in Path("/proc/self/smaps").read_text().splitlines():
        head = line.split()
        if not head[0].endswith(":"):
            out.append({"perms": head[1], "path": head[5] if len(head) > 5 else ""})
        elif head[0] in ("Rss:", "Private_Dirty:"):
            out[-1][head[0]] = int(head[1])
    return [m for m in out if "llvmlite" in m["path"]]


@pytest.mark.skipif(not LINUX, reason="/proc/self/smaps: Linux only")
def test_the_llvm_pages_let_go_come_back_when_llvm_compiles_and_the_kernels_answer_as_before():
    astar.warm_up()
    hybrid_kernels.warm_up()
    if "llvmlite.binding" not in sys.modules:
        pytest.skip("numba is not loaded (not installed, or COMPANION_PURE_ASTAR / COMPANION_PURE_HYBRID set)")
    grid = np.zeros((40, 40), dtype=bool)
    grid[5:35, 20] = True  # a wall with a way round at either end
    before = astar.astar_compiled(grid, (20, 5), (20, 35))
    assert before.path is not None
    written = {(m["perms"], m["Rss:"]) for m in llvm_mappings() if m["Private_Dirty:"]}

    assert release_llvm_pages() > 0
    # what the process wrote into LLVM's library (its relocations, its data) is never let go
    assert {(m["perms"], m["Rss:"]) for m in llvm_mappings() if m["Private_Dirty:"]} == written
    # the loaded kernels answer as before, and LLVM itself runs again (a new function compiled): its code comes
    # back from the file
    after = astar.astar_compiled(grid, (20, 5), (20, 35))
    assert (after.path, after.cost, after.expanded) == (before.path, before.cost, before.expanded)
    numba = pytest.importorskip("numba")

    @numba.njit(cache=False)
    def twice(x):
        return 2 * x

    assert twice(21) == 42
    assert release_llvm_pages() > 0  # (and can go again)


def test_without_numba_loaded_nothing_is_let_go(monkeypatch):
    monkeypatch.delitem(sys.modules, "llvmlite.binding", raising=False)
    assert release_llvm_pages() == 0


def min_time_s_before(path, limits, spacing_m=0.5):
    """min_time_s as it was (two lists of the resampled points), the yardstick the leaner one must equal."""
    pts = [tuple(path[0])]
    for p in path[1:]:
        d = math.dist(p, pts[-1])
        if d >= spacing_m:
            n = int(d // spacing_m)
            x0, y0 = pts[-1]
            pts.extend((x0 + (p[0] - x0) * k / n, y0 + (p[1] - y0) * k / n) for k in range(1, n + 1))
    if math.dist(pts[-1], path[-1]) > 1e-9:
        pts.append(tuple(path[-1]))
    prof = SpeedProfile(pts, limits, corner_cut_m=None, accel_share=1.0)
    v, a, t = list(prof.v), limits.max_accel_m_s2, 0.0
    v[0] = 0.0
    for k in range(len(pts) - 1):
        ds = prof.s[k + 1] - prof.s[k]
        v[k + 1] = min(v[k + 1], math.sqrt(v[k] ** 2 + 2.0 * a * ds))
        if ds > 0:
            t += 2.0 * ds / max(v[k] + v[k + 1], 1e-9)
    return t


def lawn_mower(legs: int, every_m: float = 1.8) -> list[tuple[float, float]]:
    """A thinned hour's track, as the report gets it: 200 m legs 20 m apart, a point every ~1.8 m."""
    corners = [(0.0, 0.0)]
    for k in range(legs):
        x = 200.0 if k % 2 == 0 else 0.0
        corners += [(x, corners[-1][1]), (x, corners[-1][1] + 20.0)]
    out = []
    for a, b in zip(corners, corners[1:], strict=False):
        n = max(int(math.dist(a, b) / every_m), 1)
        out += [(a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n) for k in range(n)]
    return [*out, corners[-1]]


def test_the_reports_least_time_is_as_before_with_one_list_of_the_resampled_track_not_two():
    """The report's min_time_s resamples the flown track every 0.5 m: ~29,000 points after an hour's 14.6 km, a
    one-off at the end of the flight that was ~190 bytes a point at its peak; the same figure now, for less."""
    limits = Limits(5.0, 2.0)
    for path in ([(0.0, 0.0), (100.0, 0.0)], [(0.0, 0.0), (0.2, 0.1), (0.3, 0.0)], lawn_mower(3), lawn_mower(14)):
        assert min_time_s(path, limits) == min_time_s_before(path, limits)
    path = lawn_mower(14)  # 3.1 km: ~6,200 resampled points
    points = geometry.path_length(path) / 0.5
    tracemalloc.start()
    min_time_s(path, limits)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 150 * points, peak / points
