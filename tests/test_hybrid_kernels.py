"""The hybrid step's compiled kernels (`_hybrid_numba.py`) against their numpy reference: every shipped mission
planned both ways gives the same path, float for float, the same modes, events and figures."""

import glob
import math
from pathlib import Path

import numpy as np
import pytest

from companion.planner import apf, hybrid_kernels
from companion.planner.memory import ObstacleMemory, repulsion
from companion.planner.offline import run_offline
from companion.world.geometry import Circle, RangeScan, cast_scan
from companion.world.load import load_mission

pytestmark = pytest.mark.skipif(hybrid_kernels.hybrid_kernel() is None, reason="numba missing or a PURE switch set")

MISSIONS = sorted(glob.glob(str(Path(__file__).parent.parent / "missions" / "*.json")))


def outcome(mission, coast=True):
    r = run_offline(mission, coast=coast)
    return (r.path, r.modes, r.events, r.reached, r.failure, r.cells_expanded, r.astar_runs, r.mode_switches,
            r.steps, r.coasted_steps, r.min_clearance_m)


@pytest.mark.parametrize("path", MISSIONS)
def test_every_shipped_mission_plans_the_same_with_the_kernels_as_with_the_reference(path):
    mission = load_mission(path).with_algorithm("hybrid")  # its APF steps in it
    fast = outcome(mission)
    with hybrid_kernels.use_reference():
        assert hybrid_kernels.hybrid_kernel() is None
        reference = outcome(mission)
    assert fast == reference


def test_the_variants_plan_the_same_too():
    """Forgetting off, the local repair, APF alone and full-map A* (which checks its path ahead the same way)."""
    for name in ("paper-fig6", "u-trap", "forest"):
        base = load_mission(Path(__file__).parent.parent / "missions" / f"{name}.json")
        for update in ({"forget": False}, {"local_replan": "repair"}, {"algorithm": "apf"}, {"algorithm": "astar"}):
            mission = base.model_copy(update={"planner": base.planner.model_copy(update=update)})
            fast = outcome(mission, coast=False)
            with hybrid_kernels.use_reference():
                assert fast == outcome(mission, coast=False)


def test_repulsion_is_the_references_float_for_float():
    rng = np.random.default_rng(7)
    memory = ObstacleMemory(((-20.0, -20.0), (20.0, 20.0)), 0.5, 1.0, [], True)
    shapes = [Circle((float(x), float(y)), float(r)) for x, y, r in zip(rng.uniform(-15, 15, 12),
                                                                          rng.uniform(-15, 15, 12),
                                                                          rng.uniform(0.3, 2.0, 12), strict=True)]
    for p in rng.uniform(-12, 12, (20, 2)):
        memory.add_scan(tuple(p), 0.0, cast_scan(shapes, tuple(p), 0.0, 72, 15.0, 0.2))
    for p in rng.uniform(-18, 18, (300, 2)):
        for d0 in (2.0, 5.0, 9.5):
            fast = repulsion(memory, p, 3.0, d0)
            with hybrid_kernels.use_reference():
                ref = repulsion(memory, p, 3.0, d0)
            assert fast.tolist() == ref.tolist()
            assert ref.tolist() == apf.repulsion(p, memory.obstacle_points(p, d0), 3.0, d0).tolist()


def test_see_through_is_the_references_bit_for_bit():
    rng = np.random.default_rng(3)
    memory = ObstacleMemory(((-20.0, -20.0), (20.0, 20.0)), 0.5, 1.0, [], True)
    kernel = hybrid_kernels.hybrid_kernel()
    for sectors, yaw in ((72, 0.0), (72, 0.7), (36, -2.0)):
        inc = 2.0 * math.pi / 72
        ranges = rng.uniform(0.1, 18.0, sectors)
        ranges[rng.random(sectors) < 0.2] = math.inf
        ranges[rng.random(sectors) < 0.1] = math.nan
        scan = RangeScan(tuple(ranges.tolist()), inc, 15.0, 0.2, 0.1)
        dx, dy = rng.uniform(-16, 16, 5000), rng.uniform(-16, 16, 5000)
        ref = memory._see_through_reference(dx, dy, yaw, scan)
        fast = kernel.see_through(dx, dy, np.arctan2(dy, dx), ranges, yaw + scan.angle_offset_rad, inc,
                                  max(round(2.0 * math.pi / inc), 1), scan.max_m, scan.min_m, 0.5,
                                  math.tan(inc / 3.0))
        assert ref.any() and fast.tolist() == ref.tolist()


def test_polyline_free_is_the_references_segment_by_segment():
    rng = np.random.default_rng(5)
    memory = ObstacleMemory(((-20.0, -20.0), (20.0, 20.0)), 0.5, 1.0, [], True)
    shapes = [Circle((float(x), float(y)), 0.8) for x, y in rng.uniform(-15, 15, (10, 2))]
    for p in rng.uniform(-12, 12, (10, 2)):
        memory.add_scan(tuple(p), 0.0, cast_scan(shapes, tuple(p), 0.0, 72, 15.0, 0.2))
    answers = set()
    for _ in range(400):
        start = rng.uniform(-21, 21, 2)
        points = [tuple(q) for q in start + np.cumsum(rng.normal(0, 0.5, (int(rng.integers(2, 12)), 2)), axis=0)]
        points += [points[-1]] if rng.random() < 0.1 else []  # a segment of no length
        fast = memory.polyline_free(points)
        assert fast == all(memory.segment_free(a, b) for a, b in zip(points, points[1:], strict=False))
        answers.add(fast)
    assert answers == {True, False}
