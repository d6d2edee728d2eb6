"""companion bench: the exact reference, the JSON rows, honest counts, random missions, workers and Ray.

Socket-free (a local Ray, when installed, is its own processes on this machine). Small worlds keep it quick.
"""

import json
import math

import numpy as np
import pytest

from companion.bench.peers import grid_problem, missing, run_peer
from companion.bench.random_mission import random_mission, solvable
from companion.commands import bench, cli
from companion.commands.bench import ALGORITHMS, MEASURED, Task, bench_rows, execute, summarise
from companion.planner.astar import astar
from companion.planner.offline import run_offline
from companion.world import geometry
from companion.world.exact_path import reference, shortest_path
from companion.world.load import load_mission
from companion.world.mission import mission_dict, parse_mission
from tests.conftest import MISSIONS

FIG6 = str(MISSIONS / "paper-fig6.json")


def small_mission(obstacles, start=(2.0, 15.0), goal=(38.0, 15.0), size=40.0, name="small"):
    return parse_mission({"name": name, "start": list(start), "waypoints": [list(goal)],
                          "world": {"bounds": [[0, 0], [size, 30]], "obstacles": obstacles}})


def around_one_circle(a, b, c, radius):
    """Shortest path from a to b round a disc (centre c): two tangents and the arc between them."""
    ax, ay, bx, by = a[0] - c[0], a[1] - c[1], b[0] - c[0], b[1] - c[1]
    da, db = math.hypot(ax, ay), math.hypot(bx, by)
    angle = math.acos((ax * bx + ay * by) / (da * db))
    arc = angle - math.acos(radius / da) - math.acos(radius / db)
    return math.sqrt(da * da - radius * radius) + math.sqrt(db * db - radius * radius) + radius * arc


# ---------------------------------------------------------------------------------------------
# the exact reference


def test_the_exact_path_round_one_circle_is_within_a_thousandth_of_the_analytic_length():
    m = small_mission([{"type": "circle", "center": [20, 15.5], "radius": 4}])
    ref = reference(m)
    true = around_one_circle(m.start, m.waypoints[0], (20, 15.5), 4 + m.inflation_m)
    assert ref.length_m == pytest.approx(true, rel=1e-3)
    assert ref.lower_m <= true <= ref.length_m  # inscribed below, circumscribed (feasible) above
    assert ref.rel_gap <= 1e-3


def test_the_exact_path_round_one_box_is_within_a_thousandth_of_the_analytic_length():
    # box 10 x 10, start and goal level with its middle: over one side, round two rounded corners
    r = 1.5
    m = small_mission([{"type": "box", "min": [15, 10], "max": [25, 20]}], start=(10, 15), goal=(30, 15))
    d = math.hypot(5, 5)  # start to the corner (15, 20)
    wrap = math.radians(135) - math.acos(r / d)  # the arc round that corner up to the side y = 20 + r
    true = 10 + 2 * (math.sqrt(d * d - r * r) + r * wrap)
    ref = reference(m)
    assert ref.length_m == pytest.approx(true, rel=1e-3)
    assert ref.lower_m <= true <= ref.length_m


def test_paper_fig6_exact_path_is_the_issues_138_07_m():
    ref = reference(load_mission(FIG6))
    assert ref.length_m == pytest.approx(138.07, rel=1e-3)


def test_the_exact_path_is_straight_when_nothing_is_in_the_way_and_keeps_its_clearance_round_a_u():
    m = small_mission([{"type": "circle", "center": [20, 27], "radius": 1}])
    assert reference(m).length_m == pytest.approx(36.0, abs=1e-9)
    u = load_mission(MISSIONS / "u-trap.json")
    path = reference(u).path.points
    pts = np.concatenate([np.linspace(a, b, 200) for a, b in zip(path, path[1:], strict=False)])
    assert geometry.min_clearance(u.shapes(), pts) >= u.inflation_m - 1e-6  # feasible for the inflated U


def test_an_unreachable_waypoint_has_no_exact_path():
    ring = geometry.Circle((0.0, 0.0), 3.0)
    wall = [geometry.Polygon(((-10.0, -1.0), (10.0, -1.0), (10.0, 1.0), (-10.0, 1.0)))]
    p = shortest_path([ring, *wall], 1.0, [(0.0, -8.0), (0.0, 8.0)], bounds=((-10, -10), (10, 10)))
    assert not p.found and math.isinf(p.length_m)


# ---------------------------------------------------------------------------------------------
# the rows


def test_bench_json_has_a_row_per_algorithm_and_peer_with_path_ratio_and_memory(tmp_path, capsys):
    path = tmp_path / "small.json"
    path.write_text(json.dumps(mission_dict(small_mission([{"type": "box", "min": [15, 8], "max": [20, 24]}]))))
    code = cli.main(["bench", "--runs", "1", "--json", str(path)])
    out, err = capsys.readouterr()
    assert code == 0
    rows = [json.loads(line) for line in out.splitlines()]  # one object a line, plain JSON (no NaN)
    planners = [r for r in rows if r["kind"] == "planner"]
    peers = [r for r in rows if r["kind"] == "peer"]
    assert [r["algorithm"] for r in planners] == list(ALGORITHMS)
    assert {"ours", "heapq"} <= {r["algorithm"] for r in peers}
    for r in rows:
        assert {"mission", "algorithm", "reached", "cells_expanded", "path_length_m", "exact_m", "path_ratio",
                "planning_time_ms_median", "peak_mem_kib", "runs"} <= set(r)
        assert r["peak_mem_kib"] > 0
        if r["reached"]:
            assert r["path_ratio"] == pytest.approx(r["path_length_m"] / r["exact_m"], rel=1e-3)
            assert r["path_ratio"] >= 1.0 - 1e-3  # nothing beats the exact shortest path
    for peer in ("pyastar2d", "pathfinding"):
        assert (peer in {r["algorithm"] for r in peers}) == (missing(peer) is None)
        assert (peer in err) == (missing(peer) is not None)  # skipped with a note


def test_the_rows_report_the_planners_and_the_kernels_own_counts():
    m = small_mission([{"type": "box", "min": [15, 8], "max": [20, 24]}])
    rows = bench_rows(m, runs=1, peers=("ours", "heapq"))
    for algorithm in ALGORITHMS:
        row = next(r for r in rows if r["kind"] == "planner" and r["algorithm"] == algorithm)
        own = run_offline(m.with_algorithm(algorithm))
        assert (row["cells_expanded"], row["astar_runs"], row["reached"]) == (own.cells_expanded, own.astar_runs,
                                                                              own.reached)
        assert row["path_length_m"] == pytest.approx(own.path_length_m, abs=0.01)
    problem = grid_problem(m)
    kernel = [astar(problem.occupied, leg.start, leg.goal) for leg in problem.legs]
    expanded = sum(k.expanded if isinstance(k.expanded, int) else len(k.expanded) for k in kernel)
    ours = next(r for r in rows if r["kind"] == "peer" and r["algorithm"] == "ours")
    assert ours["cells_expanded"] == expanded
    heapq_row = next(r for r in rows if r["kind"] == "peer" and r["algorithm"] == "heapq")
    assert heapq_row["own_cost_m"] == pytest.approx(ours["own_cost_m"], abs=1e-6)  # same costs, same optimum


@pytest.mark.skipif(missing("pyastar2d") is not None, reason="pyastar2d not installed (the bench extra)")
def test_pyastar2d_is_repriced_under_our_cost_model():
    problem = grid_problem(load_mission(FIG6))
    theirs, ours = run_peer("pyastar2d", problem), run_peer("ours", problem)
    assert theirs.reached and theirs.cells_expanded is None  # it does not say
    assert theirs.own_cost_m < theirs.path_length_m  # a diagonal priced like a straight move
    assert theirs.corner_cuts > 0 and ours.corner_cuts == 0
    assert theirs.path_length_m >= ours.path_length_m - 1e-6  # ours is optimal under our model


def test_summaries_give_success_rate_and_median_and_p90():
    rows = [{"kind": "planner", "algorithm": "hybrid", "reached": k < 9, "path_ratio": 1 + k / 100 if k < 9 else None,
             "cells_expanded": 10 * (k + 1), "planning_time_ms_median": float(k + 1), "peak_mem_kib": 5.0}
            for k in range(10)]
    (s,) = summarise(rows)
    assert s["missions"] == 10 and s["success_rate"] == 0.9
    assert s["path_ratio_median"] == pytest.approx(1.04)  # over the 9 reached: 1.00 .. 1.08
    assert s["cells_median"] == 55 and s["cells_p90"] == pytest.approx(91)  # linear between ranks
    assert s["time_ms_p90"] == pytest.approx(9.1)


def test_from_json_prints_the_tables_of_a_saved_run(tmp_path, capsys):
    m = small_mission([{"type": "circle", "center": [20, 15], "radius": 3}])
    rows = bench_rows(m, runs=1, memory=False)
    saved = tmp_path / "bench.jsonl"
    saved.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert cli.main(["bench", "--from-json", str(saved)]) == 0
    out = capsys.readouterr().out
    for r in rows:
        line = next(line for line in out.splitlines() if line.split()[:2] == [r["mission"], r["algorithm"]])
        assert (f"{r['path_ratio']:.3f}" if r["path_ratio"] else "-") in line.split()


def test_bench_refuses_bad_random_arguments_in_one_line(tmp_path, capsys):
    assert bench.run(cli.build_parser().parse_args(["bench", "--random", "2", FIG6])) == 2
    bad = tmp_path / "bad.jsonl"
    bad.write_text("{not json\n")
    assert cli.main(["bench", "--from-json", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("companion: error:") for e in err) and "line 1" in err[1]
    with pytest.raises(SystemExit) as exit_:
        cli.main(["bench", "--random", "2", "--clutter", "0.9"])
    assert exit_.value.code == 2


# ---------------------------------------------------------------------------------------------
# random missions


def test_random_missions_are_deterministic_for_a_seed_and_solvable():
    first = [random_mission(7, i, size_m=40.0) for i in range(4)]
    again = [random_mission(7, i, size_m=40.0) for i in range(4)]
    other = [random_mission(8, i, size_m=40.0) for i in range(4)]
    assert [m.model_dump() for m in first] == [m.model_dump() for m in again]
    assert [m.model_dump() for m in first] != [m.model_dump() for m in other]
    for m in first:
        assert m.world.obstacles and solvable(m)
        assert reference(m).path.found
        problem = grid_problem(m)  # the known inflated grid: full-map A* gets through
        assert all(astar(problem.occupied, leg.start, leg.goal).found for leg in problem.legs)


def test_random_missions_draw_every_kind_of_obstacle():
    names = {o.name for i in range(12) for o in random_mission(1, i, size_m=60.0).world.obstacles}
    assert names == {"box", "circle", "wall", "U-trap"}


# ---------------------------------------------------------------------------------------------
# workers and Ray


def _without_measurements(rows):
    return [{k: v for k, v in r.items() if k not in MEASURED} for r in rows]


TASKS = [Task(None, seed=3, index=i, size_m=30.0, clutter=0.08, peers=("ours",), memory=False) for i in range(2)]


def test_rows_do_not_depend_on_the_number_of_workers():
    one = [r for rows in execute(TASKS, workers=1) for r in rows]
    two = [r for rows in execute(TASKS, workers=2) for r in rows]
    assert len(one) == 2 * (len(ALGORITHMS) + 1)
    assert _without_measurements(one) == _without_measurements(two)


@pytest.mark.slow
def test_a_local_ray_gives_the_same_rows():
    ray = pytest.importorskip("ray")
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    except Exception as err:  # Ray's own start-up (its raylet has 30 s to register): not ours to test
        pytest.skip(f"a local Ray did not start here: {err}")
    try:
        on_ray = [r for rows in execute(TASKS, ray_address="local") for r in rows]
    finally:
        ray.shutdown()
    here = [r for rows in execute(TASKS, workers=1) for r in rows]
    assert _without_measurements(on_ray) == _without_measurements(here)


def test_a_mission_with_moving_obstacles_has_no_exact_reference_and_says_why(capsys):
    code = cli.main(["bench", "--runs", "1", "--json", "--no-memory", str(MISSIONS / "moving-crossing.json")])
    out, _ = capsys.readouterr()
    assert code == 0
    rows = [json.loads(line) for line in out.splitlines()]
    assert rows and all(r["exact_m"] is None and r["path_ratio"] is None for r in rows)
    assert all("moving obstacles" in r["notes"] for r in rows)
    assert {r["algorithm"]: r["reached"] for r in rows if r["kind"] == "planner"}["hybrid"]
    assert "note, moving-crossing: path_ratio None" in bench.tables(rows)
