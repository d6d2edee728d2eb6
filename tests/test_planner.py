"""The planner: the paper's formulas, A* against hand-computed paths and Dijkstra, the hybrid's claims."""

import math
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from companion.planner import Planner, PlannerMode
from companion.planner.apf import Trap, TrapDetector, apf_step, attraction, repulsion
from companion.planner.astar import SQRT2, astar, dijkstra
from companion.planner.offline import run_offline
from companion.world import geometry
from companion.world.load import load_mission
from companion.world.mission import MissionError, parse_mission
from tests.conftest import MISSIONS


def mission(name):
    return load_mission(MISSIONS / f"{name}.json")


# -- formulas ----------------------------------------------------------------------------------

def test_attraction_is_gain_times_distance_toward_goal():
    # p = (0, 99), g = (99, 10): |g - p| = sqrt(99^2 + 89^2); F = 2 |g - p|, angle toward the goal
    f = attraction((0, 99), (99, 10), 2.0)
    assert math.hypot(*f) == pytest.approx(2.0 * math.hypot(99, 89))
    assert f[0] == pytest.approx(198.0) and f[1] == pytest.approx(-178.0)  # cos A > 0, sin A < 0


def test_repulsion_by_hand():
    # one point at r = 1 straight south of p, d0 = 2, k = 4: 4 * (1/1 - 1/2) / 1^2 = 2, pointing north
    f = repulsion((5.0, 5.0), np.array([[4.0, 5.0]]), 4.0, 2.0)
    assert f == pytest.approx([2.0, 0.0])
    # r = 0.5: 4 * (2 - 0.5) / 0.25 = 24; two such points east and west cancel
    f2 = repulsion((0.0, 0.0), np.array([[0.0, 0.5], [0.0, -0.5]]), 4.0, 2.0)
    assert f2 == pytest.approx([0.0, 0.0])
    assert repulsion((0.0, 0.0), np.array([[0.0, 0.5]]), 4.0, 2.0) == pytest.approx([0.0, -24.0])


def test_points_beyond_the_danger_distance_do_not_repel():
    assert repulsion((0, 0), np.array([[3.0, 0.0], [0.0, -2.0]]), 10.0, 2.0) == pytest.approx([0, 0])


def test_step_is_fixed_length_along_the_resultant():
    assert apf_step((1.0, 1.0), np.array([3.0, 4.0]), 0.5) == pytest.approx((1.3, 1.4))


def test_trap_detector_names_the_three_outcomes():
    d = TrapDetector(step=0.5, window=10)
    assert d.observe((0, 0), (10, 0), np.array([20.0, 0]), np.array([0.1, 0]), True) is Trap.STALL
    assert d.observe((0, 0), (10, 0), np.array([20.0, 0]), np.array([20.0, 0]), False) is Trap.PUSHED_INTO_OBSTACLE
    d.reset()
    outcome = None
    for k in range(12):  # back and forth between two points: no progress
        outcome = d.observe((0.0, 0.5 * (k % 2)), (10, 0), np.array([20.0, 0]), np.array([1.0, 5]), True) or outcome
    assert outcome is Trap.OSCILLATION


# -- A* ----------------------------------------------------------------------------------------

def test_astar_hand_computed_path_around_a_wall():
    # 5 x 5 grid, a wall at i = 2 for j = 0..3; from (0, 0) to (4, 0) the path must round (2, 4)
    occ = np.zeros((5, 5), dtype=bool)
    occ[2, 0:4] = True
    r = astar(occ, (0, 0), (4, 0))
    assert r.path[0] == (0, 0) and r.path[-1] == (4, 0)
    # by hand: up the west side, over the wall's free end at j = 4 and down the east side; the
    # diagonal (1,3)->(2,4) would cut the occupied (2,3), so it goes straight through (1,4)
    # (down the east side several orders of the same moves tie; only the cost is unique there)
    assert r.path[:7] == [(0, 0), (1, 1), (1, 2), (1, 3), (1, 4), (2, 4), (3, 4)]
    assert r.cost == pytest.approx(8 + 2 * SQRT2)
    for a, b in zip(r.path, r.path[1:], strict=False):
        assert max(abs(a[0] - b[0]), abs(a[1] - b[1])) == 1
        if a[0] != b[0] and a[1] != b[1]:  # a diagonal never cuts an occupied corner
            assert not occ[a[0], b[1]] and not occ[b[0], a[1]]


def test_astar_open_grid_cost_is_octile_and_expands_few_cells():
    occ = np.zeros((20, 20), dtype=bool)
    r = astar(occ, (0, 0), (10, 4))
    assert r.cost == pytest.approx(6 + 4 * SQRT2)
    assert r.expanded == len(r.path)  # equal-F ties go to the deeper cell: it walks straight through the plateau
    assert dijkstra(occ, (0, 0), (10, 4)).expanded > 5 * r.expanded


def test_astar_window_bounds_the_search():
    occ = np.zeros((50, 50), dtype=bool)
    occ[25, 0:49] = True  # a wall with a gap only at j = 49
    mask = np.zeros_like(occ)
    inside = astar(occ, (20, 10), (30, 10), window=(15, 0, 35, 30), scanned=mask)
    assert not inside.found
    assert inside.expanded == mask.sum() == mask[15:35, 0:30].sum() > 0  # every cell it expanded is inside
    assert astar(occ, (20, 10), (30, 10)).found


def test_astar_unreachable_and_blocked_endpoints():
    occ = np.zeros((6, 6), dtype=bool)
    occ[3, :] = True
    assert not astar(occ, (0, 0), (5, 5)).found
    assert astar(occ, (3, 0), (0, 0)).path is None


grids = st.integers(min_value=4, max_value=18).flatmap(
    lambda n: st.tuples(st.just(n), st.lists(st.booleans(), min_size=n * n, max_size=n * n),
                        st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)),
                        st.tuples(st.integers(0, n - 1), st.integers(0, n - 1))))


@settings(max_examples=150, deadline=None)
@given(grids)
def test_astar_cost_equals_dijkstra_on_random_grids(case):
    n, cells, start, goal = case
    occ = np.array(cells, dtype=bool).reshape(n, n) & (np.arange(n * n).reshape(n, n) % 3 == 0)
    occ[start] = occ[goal] = False
    a, d = astar(occ, start, goal), dijkstra(occ, start, goal)
    assert a.found == d.found
    if a.found:
        assert a.cost == pytest.approx(d.cost)
        assert a.expanded <= d.expanded


# -- the hybrid on the paper's scenarios -----------------------------------------------------

@pytest.mark.parametrize("name", ["paper-fig6", "paper-fig7", "concave-trap"])
def test_hybrid_reaches_the_goal_where_apf_alone_is_trapped(name):
    m = mission(name)
    hybrid = run_offline(m)
    apf = run_offline(m.with_algorithm("apf"))
    assert hybrid.reached and not hybrid.collided
    assert math.dist(hybrid.path[-1], m.waypoints[-1]) < m.planner.step
    assert hybrid.min_clearance_m >= m.vehicle.radius
    assert not apf.reached and not apf.collided
    assert "no progress" in apf.failure
    assert math.dist(apf.path[-1], m.waypoints[-1]) > 20.0  # stuck in front of the obstacle


def test_fig6_apf_stops_one_step_before_the_box_near_the_papers_point():
    m = mission("paper-fig6")
    r = run_offline(m)
    switch = next(k for k, mode in enumerate(r.modes) if mode == "A*")
    x, y = r.path[switch - 1]
    # the paper's APF stops at (69, 35); ours stops one step before the box's face (x = 70) inflated by
    # radius + margin and the grid's half-cell diagonal
    assert math.dist((x, y), (69, 35)) < 4.0  # 1.5 m of inflation puts it ~1.3 m short of the paper in x
    grow = m.inflation_m + m.planner.cell_size * math.sqrt(2) / 2
    assert 70.0 - grow - m.planner.step - m.planner.cell_size < x < 70.0 - m.inflation_m


# Full-map A* no longer floods the plateau of equal F (ties are exact and go to the deeper cell), so on
# paper-fig7 and the concave trap it expands 3,898 and 6,013 cells (8,121 and 7,043 with the old float ties);
# the hybrid's 2,696 and 3,918 are unchanged: its local searches are blocked, not on a plateau.
FEWER = {"paper-fig6": 0.6, "paper-fig7": 0.75, "concave-trap": 0.75, "wall-gap": 0.6, "forest": 0.6}


@pytest.mark.parametrize("name", sorted(FEWER))
def test_hybrid_scans_far_fewer_cells_than_full_map_astar(name):
    m = mission(name)
    hybrid, full = run_offline(m), run_offline(m.with_algorithm("astar"))
    assert hybrid.reached and full.reached
    assert hybrid.cells_expanded < FEWER[name] * full.cells_expanded, (hybrid.cells_expanded, full.cells_expanded)


def test_fig7_ending_astar_past_the_obstacle_scans_only_near_it():
    # the obstacle is far from the goal: the hybrid's A* stops at a local goal just past it, so what it scans
    # stays by the obstacle; A* run on to the goal from the trigger point scans all the way to the goal
    m = mission("paper-fig7")
    hybrid = run_offline(m, keep_scanned=True)
    switch = next(k for k, mode in enumerate(hybrid.modes) if mode == "A*")
    trigger = hybrid.path[switch - 1]
    g = Planner(m.with_known_map()).memory.inflated
    goal = m.waypoints[0]
    i, j = np.nonzero(hybrid.scanned)
    assert len(i) > 0 and hybrid.scanned.sum() <= hybrid.cells_expanded
    away = np.hypot(g.origin[0] + (i + 0.5) * g.cell_size - goal[0], g.origin[1] + (j + 0.5) * g.cell_size - goal[1])
    assert away.min() > 0.75 * math.dist(trigger, goal)  # nothing scanned in the last three quarters of the way
    to_goal = astar(g.occupied, g.cell_of(trigger), g.cell_of(goal), scanned=True)
    assert to_goal.found and to_goal.scanned[g.cell_of(goal)]
    assert hybrid.modes[-1] == "APF"  # APF took over again after the obstacle


def test_all_shipped_missions_are_reached_by_the_hybrid_and_full_astar():
    for path in sorted(MISSIONS.glob("*.json")):
        m = load_mission(path)
        for algorithm in ("hybrid", "astar"):
            r = run_offline(m.with_algorithm(algorithm))
            assert r.reached and not r.collided, (path.stem, algorithm, r.failure)
            assert r.waypoints_reached == len(m.waypoints)


def test_the_planner_is_deterministic():
    m = mission("concave-trap")
    a, b = run_offline(m), run_offline(m)
    assert a.path == b.path and a.cells_expanded == b.cells_expanded and a.modes == b.modes


def test_the_local_goal_is_the_first_free_point_past_the_obstacle_on_the_line():
    m = mission("paper-fig6").with_known_map()
    p = Planner(m)
    origin, goal = (60.0, 45.0), (99.0, 10.0)
    lg = p.strategy.pick_local_goal(origin, goal)
    # on the line to the goal ...
    u = np.subtract(goal, origin) / math.dist(origin, goal)
    v = np.subtract(lg, origin)
    assert abs(u[0] * v[1] - u[1] * v[0]) < 1e-6
    # ... free, beyond the box's far face (x = 78 + inflation), and within one step and a cell of it
    assert p.memory.is_free(lg)
    s = float(np.dot(v, u))
    back = origin + u * (s - m.planner.step - m.planner.cell_size)
    assert not p.memory.is_free(back) or not p.memory.is_free(origin + u * (s - m.planner.step - 1.0))
    assert lg[0] > 78.0 + m.inflation_m


def test_the_local_goal_is_the_goal_when_nothing_blocks_the_line():
    p = Planner(mission("paper-fig6"))
    assert p.strategy.pick_local_goal((0.0, 99.0), (99.0, 10.0)) == (99.0, 10.0)


def test_astar_plans_on_what_was_sensed_not_on_the_truth():
    # nothing sensed yet: the memory is empty even though the mission has a box
    p = Planner(mission("paper-fig6"))
    assert not p.memory.inflated.occupied.any()
    out = p.step(0.0, (60.0, 36.0), 0.0, None)
    assert out.mode is PlannerMode.APF
    scan = geometry.cast_scan(mission("paper-fig6").shapes(), (60.0, 36.0), 0.0, 72, 15.0)
    p.step(0.1, out.target, 0.0, scan)
    assert p.memory.inflated.occupied.any()
    assert not p.memory.is_free((70.5, 36.0))


def test_in_flight_the_path_is_committed_a_braking_distance_ahead():
    m = mission("paper-fig6")  # max_speed 5 m/s, max_acceleration 3 m/s^2: 4.2 m to stop from cruise
    p = Planner(m, lookahead_m=2.0)
    assert p.horizon >= 5.0**2 / (2 * 3.0) + 1.0  # braking, plus reacting, plus steps
    out = p.step(0.0, (0.0, 99.0))
    for _ in range(3):
        out = p.step(0.1, (0.0, 99.0))
    ahead = geometry.path_length(out.path)
    assert p.horizon - 1e-9 <= ahead <= p.horizon + m.planner.step + 1e-9
    assert out.path[0] == (0.0, 99.0) and out.path[-1] == out.target
    again = p.step(0.15, (0.0, 99.0))  # the vehicle has not moved: nothing more is committed
    assert again.target == out.target


def test_a_new_reading_that_blocks_the_committed_path_cuts_it_back():
    m = parse_mission({"name": "wall", "start": [0, 0], "waypoints": [[40, 0]],
                       "world": {"bounds": [[-10, -20], [50, 20]],
                                 "obstacles": [{"type": "box", "min": [6, -1], "max": [7, 1]}]}})
    p = Planner(m, lookahead_m=8.0)
    out = p.step(0.0, (0.0, 0.0))
    for k in range(4):
        out = p.step(0.1 * k, (0.0, 0.0))
    assert out.target[0] > 7.0  # blind: committed straight through where the box is
    scan = geometry.cast_scan(m.shapes(), (0.0, 0.0), 0.0, 72, 15.0)
    out = p.step(0.5, (0.0, 0.0), 0.0, scan)
    assert any("blocks the path ahead" in text and t_s == 0.5 for t_s, text in out.events)
    assert all(p.memory.segment_free(a, b) for a, b in zip(out.path, out.path[1:], strict=False))


@pytest.mark.parametrize("algorithm", ["hybrid", "astar", "dstar", "apf"])
def test_every_event_carries_the_time_of_the_step_that_made_it_and_no_text_stamps_one(algorithm):
    # the console and the journal stamp each event with its time once: a time inside the text would be a second
    m = mission("concave-trap").with_algorithm(algorithm)
    r = run_offline(m, coast=False)
    dt = m.planner.step / m.vehicle.max_speed
    steps = {round(n * dt, 9) for n in range(1, r.steps + 1)}
    assert r.events and all(round(t_s, 9) in steps for t_s, _ in r.events)
    assert [t_s for t_s, _ in r.events] == sorted(t_s for t_s, _ in r.events)
    assert not any(re.match(r"t=\d", text) for _, text in r.events), r.events
    assert run_offline(m).events == r.events  # coasting says nothing, and takes no event's time


def test_a_waypoint_counts_within_one_acceptance_radius_a_step_and_never_under_half_a_metre():
    for step, radius in [(0.5, 0.5), (0.3, 0.5), (1.0, 1.0)]:
        m = mission("paper-fig6")
        m = m.model_copy(update={"planner": m.planner.model_copy(update={"step": step})})
        assert Planner(m).acceptance_m == radius and Planner(m, lookahead_m=8.0).acceptance_m == radius


def test_no_flip_flop_in_front_of_a_wide_obstacle():
    r = run_offline(mission("paper-fig6"))
    assert r.mode_switches <= 4
    assert r.astar_runs <= 4


# -- property: random maps ---------------------------------------------------------------------

boxes = st.lists(st.tuples(st.floats(10, 80), st.floats(10, 80), st.floats(2, 15), st.floats(2, 15)),
                 min_size=1, max_size=5)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(boxes, st.sampled_from(["hybrid", "astar"]))
def test_no_path_point_lies_inside_an_inflated_obstacle(spec, algorithm):
    obstacles = [{"type": "box", "min": [x, y], "max": [x + w, y + h], "known": True} for x, y, w, h in spec]
    doc = {"name": "random", "start": [2, 2], "waypoints": [[95, 95]],
           "world": {"bounds": [[0, 0], [100, 100]], "obstacles": obstacles},
           "planner": {"algorithm": algorithm}}
    try:
        m = parse_mission(doc)
    except MissionError:
        assume(False)  # start or goal inside an inflated box: that map is refused, as it should be
    r = run_offline(m, max_steps=3000)
    shapes = m.shapes()
    for point in r.path:
        d, _ = geometry.nearest(shapes, point)
        assert d >= m.inflation_m - 1e-6, (point, d)
    assert not r.collided


def test_bench_reports_the_hybrid_against_full_astar_side_by_side():
    from companion.commands.bench import bench_mission

    rows = {r["algorithm"]: r for r in bench_mission(MISSIONS / "paper-fig6.json", runs=1)}
    assert rows["hybrid"]["reached"] and rows["astar"]["reached"] and not rows["apf"]["reached"]
    assert rows["astar"]["cells_vs_astar"] == 1.0
    assert rows["hybrid"]["cells_vs_astar"] == pytest.approx(rows["hybrid"]["cells_expanded"] /
                                                             rows["astar"]["cells_expanded"], abs=1e-3)


def test_a_local_goal_in_the_start_cell_gives_a_path_not_an_error():
    p = Planner(mission("paper-fig6").with_known_map())
    p.ref = (60.1, 45.1)
    p.mode = PlannerMode.ASTAR
    p.strategy.pick_local_goal = lambda origin, goal: (60.2, 45.2)  # the same 0.5 m cell
    assert p.strategy.plan(0.0, "test")
    assert len(p.route) >= 2 and p.route[0] == (60.1, 45.1) and p.route[-1] == (60.2, 45.2)
    assert p.strategy.follow(0.0, "test")


def test_a_reference_closed_in_by_new_readings_is_planned_from_the_vehicle_instead():
    m = parse_mission({"name": "pocket", "start": [0, 0], "waypoints": [[40, 0]],
                       "world": {"bounds": [[-10, -20], [50, 20]], "obstacles": []}})
    p = Planner(m, lookahead_m=8.0)
    for k in range(4):
        out = p.step(0.1 * k, (0.0, 0.0))
    ref = out.target
    assert ref[0] > 6.0
    # a ring of sensed cells round the reference, the vehicle outside it
    grid = p.memory.inflated
    ci, cj = grid.cell_of(ref)
    for di in range(-3, 4):
        for dj in range(-3, 4):
            if max(abs(di), abs(dj)) == 3:
                grid.occupied[ci + di, cj + dj] = True
    p.mode = PlannerMode.ASTAR
    assert p.strategy.plan(1.0, "test")
    assert p.mode is not PlannerMode.FAILED and p.ref == (0.0, 0.0)
    assert any("planning from the vehicle" in text and t_s == 1.0 for t_s, text in p.events)


# -- returns the known map explains ---------------------------------------------------------------

def test_a_return_from_a_known_obstacle_marks_nothing_but_an_unknown_one_in_front_of_it_does():
    from companion.planner.memory import ObstacleMemory
    wall = geometry.Polygon([(20.0, 5.0), (21.0, 5.0), (21.0, 35.0), (20.0, 35.0)], name="wall")
    mem = ObstacleMemory(((0.0, 0.0), (40.0, 40.0)), 0.5, 1.5, [wall])
    hits, inflated, version = mem.hits.window().sum(), mem.inflated.window().sum(), mem.version
    # seen from an angle, the sectors' centre bearings land up to r * tan(2.5 deg) off the wall's face
    for p in [(10.0, 3.0), (12.0, 20.0), (15.0, 37.0)]:
        assert mem.add_scan(p, 0.0, geometry.cast_scan([wall], p, 0.0, 72, 15.0, 0.2)) == 0
    assert (mem.hits.window().sum(), mem.inflated.window().sum(), mem.version) == (hits, inflated, version)
    assert mem.explained > 0
    post = geometry.Circle((16.0, 20.0), 0.5, name="post")  # not on the map, in front of the wall
    assert mem.add_scan((12.0, 20.0), 0.0, geometry.cast_scan([wall, post], (12.0, 20.0), 0.0, 72, 15.0, 0.2)) > 0
    assert mem.hits.get(mem.hits.cell_of((15.5, 20.0))) and mem.version == version + 1


@pytest.mark.parametrize("name", ["paper-fig6", "concave-trap", "long-wall", "forest", "zigzag"])
def test_full_map_astar_with_every_obstacle_known_plans_once(name):
    # the sensor only sees what the known map holds, so nothing it reads can block the first plan
    m = mission(name)
    m = m.model_copy(update={"planner": m.planner.model_copy(update={"algorithm": "astar"})})
    r = run_offline(m, known_map=True)
    assert r.reached and not r.collided
    assert r.astar_runs == len(m.waypoints), r.events


def test_a_hybrid_led_round_a_cluttered_patch_plans_to_the_waypoint_itself_and_reaches():
    # random-s1-0332: the local goals (first free point past the obstacle on the line to the goal) keep the
    # hybrid circling a patch of walls whose way out is away from the goal; it used to give up there ("no
    # progress for 600 steps"). After half that budget it plans A* to the waypoint on what it has sensed.
    m = load_mission(MISSIONS.parent / "tests" / "data" / "cluttered-detour.json")
    r = run_offline(m)
    escalations = [text for _, text in r.events if "A* to the waypoint itself" in text]
    assert len(escalations) == 1 and "for 300 steps" in escalations[0], r.events
    assert r.reached and not r.collided and r.failure is None
    assert r.min_clearance_m >= m.vehicle.radius
    # the same map known: full-map A* flies far shorter; the detour is the price of exploring, not a loop
    assert run_offline(m.with_algorithm("astar")).path_length_m < r.path_length_m < 5 * math.dist(m.start,
                                                                                                  m.waypoints[0])


def test_the_escalation_is_the_hybrids_alone_and_once_a_waypoint():
    m = load_mission(MISSIONS.parent / "tests" / "data" / "cluttered-detour.json")
    for algorithm in ("apf", "astar", "dstar"):
        events = run_offline(m.with_algorithm(algorithm)).events
        assert not any("waypoint itself" in text for _, text in events), algorithm
    wall = {"type": "box", "min": [20, 0], "max": [22, 60]}  # from bound to bound: no way through
    boxed = parse_mission({"name": "walled-off", "start": [5, 5], "waypoints": [[50, 5]],
                           "world": {"bounds": [[0, 0], [60, 60]], "obstacles": [wall]}})
    r = run_offline(boxed)
    assert not r.reached and "no " in r.failure
    assert sum("waypoint itself" in text for _, text in r.events) <= 1


def test_the_compiled_shortcut_keeps_the_points_the_python_one_keeps_on_a_window(monkeypatch):
    """The compiled line-of-sight smoothing reads a window round the points' box; a segment ending exactly on a
    cell corner once stepped past its end cell by a rounding error and read memory outside that window, so the
    compiled and the Python smoothing kept different points (survey-tour, full-map A*)."""
    from companion.planner import astar as kernels
    from companion.planner import path, strategy
    from companion.planner.offline import run_offline

    if kernels.compiled() is None:
        pytest.skip("numba is not installed: only the Python smoothing runs")
    original, calls, differ = path.shortcut, [], []

    def both(points, grid):
        fast = original(points, grid)
        kernel, kernels._kernel = kernels._kernel, None
        try:
            slow = original(points, grid)
        finally:
            kernels._kernel = kernel
        calls.append(1)
        if fast != slow:
            differ.append((len(points), len(fast), len(slow)))
        return fast

    monkeypatch.setattr(strategy, "shortcut", both)
    run_offline(load_mission(MISSIONS / "survey-tour.json").with_algorithm("astar"))
    assert calls and differ == []


def test_in_flight_the_a_star_leg_starts_back_along_the_path_with_room_to_turn_and_offline_the_paper_stops():
    """Where APF meets an obstacle ahead with the vehicle still far behind (in flight the reference walks a braking
    distance ahead of it), the A* leg starts switch_room_m back along the committed path and there is no stop: the
    vehicle turns onto it with its speed, and what it carries on through the turn stays short of the obstacle. The
    ideal vehicle offline is at the reference: there the paper's stop one step before the obstacle is kept."""
    m = parse_mission({"name": "wall", "start": [0, 0], "waypoints": [[40, 0]], "sensor": {"range": 15.0},
                       "world": {"bounds": [[-10, -20], [50, 20]],
                                 "obstacles": [{"type": "box", "min": [10, -4], "max": [11, 4]}]}})
    room = Planner(m).tuning.switch_room_m
    assert room == 3.0
    p = Planner(m, lookahead_m=8.0)
    scan = geometry.cast_scan(m.shapes(), (0.0, 0.0), 0.0, 72, 15.0)
    texts, out = [], None
    for k in range(8):  # the vehicle held at the start, seeing the wall, while the reference walks up to it
        out = p.step(0.1 * k, (0.0, 0.0), 0.0, scan)
        texts += [text for _, text in out.events]
    assert any("obstacle within one step ahead" in t for t in texts), texts
    assert any(f"A* from {room:g} m back along the path" in t for t in texts), texts
    assert p.mode is PlannerMode.ASTAR and out.stops == ()
    inflated_face = 10.0 - m.inflation_m
    junction = max(x for x, y in out.path if abs(y) < 1e-9)  # where the committed path leaves the line y = 0
    assert junction <= inflated_face - room + 1e-6
    assert all(p.memory.segment_free(a, b) for a, b in zip(out.path, out.path[1:], strict=False))
    # offline: one step a call, the vehicle at the reference
    q, pos, stopped = Planner(m), (0.0, 0.0), False
    for k in range(200):
        got = q.step(0.1 * k, pos, 0.0, geometry.cast_scan(m.shapes(), pos, 0.0, 72, 15.0))
        assert not any("back along the path" in text for _, text in got.events)
        stopped |= bool(q.walk.stops)
        pos = got.target
        if q.mode is PlannerMode.ASTAR:
            break
    assert q.mode is PlannerMode.ASTAR and stopped
