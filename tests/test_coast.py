"""Coasting: `companion plan` takes the open-space steps many at once, and gives the one-step loop's plan."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.bench.worlds import square
from companion.planner import Planner, PlannerMode
from companion.planner.apf import TrapDetector
from companion.planner.offline import open_space_m, run_offline
from companion.world import geometry
from companion.world.load import load_mission
from companion.world.mission import parse_mission
from tests.conftest import MISSIONS


def _world_1km() -> dict:
    return square(1000.0, 50)


@pytest.mark.parametrize("name", ["paper-fig6", "concave-trap", "world-1km"])
def test_the_coasted_plan_is_the_one_step_plan_point_for_point(name):
    m = parse_mission(_world_1km()) if name == "world-1km" else load_mission(MISSIONS / f"{name}.json")
    one, coasted = run_offline(m, coast=False), run_offline(m, coast=True)
    assert coasted.coasted_steps > 0 and one.coasted_steps == 0  # it did coast, and only when asked
    assert len(coasted.path) == len(one.path)
    assert max(math.dist(a, b) for a, b in zip(one.path, coasted.path, strict=True)) <= 1e-9
    assert coasted.modes == one.modes
    assert (coasted.cells_expanded, coasted.astar_runs, coasted.mode_switches) == \
        (one.cells_expanded, one.astar_runs, one.mode_switches)
    assert (coasted.reached, coasted.failure, coasted.collided, coasted.waypoints_reached) == \
        (one.reached, one.failure, one.collided, one.waypoints_reached)
    assert coasted.steps == one.steps and coasted.events == one.events  # steps count what was coasted
    assert coasted.min_clearance_m == one.min_clearance_m


def test_the_environment_turns_coasting_off(monkeypatch):
    m = load_mission(MISSIONS / "paper-fig6.json")
    monkeypatch.setenv("COMPANION_COAST", "0")
    assert run_offline(m).coasted_steps == 0
    monkeypatch.setenv("COMPANION_COAST", "1")
    assert run_offline(m).coasted_steps > 0


def test_the_planner_coasts_only_in_open_space_in_apf_mode():
    m = parse_mission({"name": "one-circle", "start": [5, 50], "waypoints": [[95, 50]],
                       "world": {"bounds": [[0, 0], [100, 100]],
                                 "obstacles": [{"type": "circle", "center": [60, 50], "radius": 5}]}})
    p = Planner(m, max_advances=1)
    assert p.open_steps((5.0, 50.0), 10) == 0  # before the first step: no reference yet
    out = p.step(0.0, (5.0, 50.0))
    assert p.open_steps((5.0, 50.0), 10) == 0  # the vehicle is not at the reference
    n = p.open_steps(out.target, 40)
    assert n == 40  # nothing remembered: pure attraction
    targets = p.coast([0.1 * k for k in range(n)])
    assert len(targets) == n and all(abs(y - 50.0) < 1e-9 for _, y in targets)  # straight at the waypoint
    assert targets[-1][0] == pytest.approx(out.target[0] + n * m.planner.step)
    # a remembered hit ahead: not within the APF's reach of the stretch (danger distance 3 m)
    hit = (targets[-1][0] + 10.0, 50.0)
    p.memory.hits.mark_points(np.array([hit]))
    assert p.open_steps(targets[-1], 40) * m.planner.step < 10.0 - m.planner.danger_distance
    p.mode = PlannerMode.ASTAR
    assert p.open_steps(targets[-1], 40) == 0
    # the waypoint near: never coast onto it (arrival is the one-step loop's)
    p.mode = PlannerMode.APF
    assert p.open_steps(targets[-1], 1000) * m.planner.step < math.dist(targets[-1], p.goal)
    # in flight (a horizon of braking distance, several steps a call) there is no coasting
    flying = Planner(m, lookahead_m=5.0)
    out = flying.step(0.0, (5.0, 50.0))
    assert flying.open_steps(flying.ref, 10) == 0


def test_the_truth_predicate_keeps_clear_of_what_the_sensor_could_see():
    m = parse_mission({"name": "one-circle", "start": [5, 50], "waypoints": [[95, 50]],
                       "world": {"bounds": [[0, 0], [100, 100]],
                                 "obstacles": [{"type": "circle", "center": [60, 50], "radius": 5}]}})
    truth = m.scene()
    reach = m.sensor.range
    for x in (5.0, 20.0, 35.0, 40.0, 45.0, 52.0):
        clear = open_space_m(truth, m, (x, 50.0), 32.0)
        # every point within that distance is further than the sensor's range from the circle (radius 5 at 60)
        assert clear == pytest.approx(min(32.0, max(0.0, 55.0 - x - reach)), abs=1e-5)
        assert clear == 0.0 or 55.0 - x - clear > reach
    assert open_space_m(geometry.Scene([]), m, (5.0, 50.0), 32.0) == 32.0
    # an obstacle that moves could come into range from anywhere: never open space
    oncoming = geometry.MovingShape(geometry.Circle((90.0, 50.0), 1.0), geometry.Motion(velocity=(-1.0, 0.0)))
    moving = geometry.Scene([], [oncoming])
    assert open_space_m(moving, m, (5.0, 50.0), 32.0) == 0.0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=0, max_size=30),
       st.floats(0.0, 2 * math.pi), st.floats(5.0, 60.0))
def test_quiet_steps_are_steps_the_trap_detector_lets_pass(history, angle, dist):
    step = 0.5
    goal = (dist * math.cos(angle), dist * math.sin(angle))
    d = TrapDetector(step)
    for x, y in history:  # whatever came before: a wander near the origin
        d.observe((x, y), goal, np.array([1.0, 0.0]), np.array([1.0, 0.0]), True)
    n = int(dist // step) - 1
    quiet = d.quiet_steps((0.0, 0.0), goal, step, n)
    assert 0 <= quiet <= n
    ux, uy = goal[0] / dist, goal[1] / dist
    for m in range(quiet):  # the steps it vouched for: no trap on any of them
        p = (ux * step * m, uy * step * m)
        f = np.array([goal[0] - p[0], goal[1] - p[1]])
        assert d.observe(p, goal, f, f, True) is None
