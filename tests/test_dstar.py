"""D* Lite (planner/dstar.py): after every change its path costs what a fresh A* finds on the map as it is
now; it says so when the goal is cut off, and finds the way again when one opens; the memory tells it what
changed; and `--algorithm dstar` (and the hybrid's repaired local search) reaches the shipped missions."""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.commands.cli import main
from companion.planner.astar import SQRT2, astar
from companion.planner.dstar import DStarLite
from companion.planner.memory import ObstacleMemory
from companion.planner.offline import run_offline
from companion.world import geometry
from companion.world.load import load_mission
from tests.conftest import MISSIONS

SHIPPED = sorted(p.stem for p in MISSIONS.glob("*.json"))


def assert_valid_path(path, occupied, start, goal, cost):
    """8-connected, through free cells, no corner cut, start to goal, and `cost` is what its moves add up to."""
    assert path[0] == start and path[-1] == goal
    total = 0.0
    for (ai, aj), (bi, bj) in zip(path, path[1:], strict=False):
        di, dj = bi - ai, bj - aj
        assert max(abs(di), abs(dj)) == 1 and not occupied[bi, bj]
        if di and dj:
            assert not occupied[ai + di, aj] and not occupied[ai, aj + dj]
        total += SQRT2 if di and dj else 1.0
    assert total == pytest.approx(cost, abs=1e-9)


@st.composite
def worlds(draw):
    """A small random grid, a start and a goal on free cells, and a sequence of (moves of the start, cells that
    flip) steps: blocked cells get freed as well as free ones blocked."""
    nx, ny = draw(st.integers(3, 14)), draw(st.integers(3, 14))
    density = draw(st.floats(0.0, 0.4))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    occupied = rng.random((nx, ny)) < density
    cells = st.tuples(st.integers(0, nx - 1), st.integers(0, ny - 1))
    start, goal = draw(cells), draw(cells)
    occupied[start] = occupied[goal] = False
    steps = draw(st.lists(st.tuples(st.integers(0, 3), st.lists(cells, min_size=1, max_size=6)), min_size=1,
                          max_size=8))
    return occupied, start, goal, steps


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(worlds())
def test_after_every_change_the_path_costs_what_a_fresh_astar_finds(world):
    occupied, start, goal, steps = world
    d = DStarLite(occupied, goal)
    r = d.replan(start)
    for move, flips in [(0, []), *steps]:
        a = astar(occupied, start, goal)
        assert r.found == a.found
        if a.found:
            assert r.cost == pytest.approx(a.cost, abs=1e-9)
            assert_valid_path(r.path, occupied, start, goal, r.cost)
            start = r.path[min(move, len(r.path) - 1)]  # the vehicle moves on along its path
        changed = flips  # the start's and the goal's cells too: then there is no path until they are freed
        for c in changed:
            occupied[c] = not occupied[c]
        r = d.replan(start, occupied, changed)
    a = astar(occupied, start, goal)
    assert r.found == a.found and (not a.found or r.cost == pytest.approx(a.cost, abs=1e-9))


def test_a_change_near_the_vehicle_is_repaired_with_a_few_expansions_where_astar_starts_over():
    # a wall the path must go round; then a cell of the path just ahead of the vehicle gets blocked
    occupied = np.zeros((60, 60), dtype=bool)
    occupied[30, :50] = True
    d = DStarLite(occupied, (55, 5))
    first = d.replan((5, 5))
    assert first.cost == pytest.approx(astar(occupied, (5, 5), (55, 5)).cost)
    block = first.path[4]
    occupied[block] = True
    repair = d.replan(first.path[1], occupied, [block])
    fresh = astar(occupied, first.path[1], (55, 5))
    assert repair.cost == pytest.approx(fresh.cost) and block not in repair.path
    assert 0 < repair.expanded < fresh.expanded / 10
    assert d.expanded == first.expanded + repair.expanded  # counted as A* counts, one by one


def test_no_path_when_the_goal_is_cut_off_and_a_path_again_when_a_gap_opens():
    occupied = np.zeros((20, 20), dtype=bool)
    goal = (10, 10)
    d = DStarLite(occupied, goal)
    assert d.replan((1, 1)).found
    ring = [(i, j) for i in range(8, 13) for j in range(8, 13) if max(abs(i - 10), abs(j - 10)) == 2]
    occupied[tuple(np.array(ring).T)] = True
    r = d.replan((1, 2), occupied, ring)
    assert not r.found and r.path is None and r.cost == float("inf")
    occupied[8, 10] = False  # a gap opens on the north side of the ring
    r = d.replan((1, 2), occupied, [(8, 10)])
    fresh = astar(occupied, (1, 2), goal)
    assert r.found and r.cost == pytest.approx(fresh.cost)
    assert (8, 10) in r.path
    occupied[8, 10] = True  # and closes again
    assert not d.replan((1, 3), occupied, [(8, 10)]).found


def test_a_window_with_no_way_through_grows_into_one_keeping_its_search():
    # a wall across the window; its end lies outside: no path until the window takes in the way round
    occupied = np.zeros((30, 30), dtype=bool)
    occupied[15, :25] = True
    window = (5, 0, 26, 21)
    d = DStarLite(occupied, (25, 10), window)
    r = d.replan((5, 10))
    assert not r.found and r.expanded > 0
    assert not astar(occupied, (5, 10), (25, 10), window).found
    d.grow((0, 0, 30, 30), occupied)
    r = d.replan((5, 10))
    assert r.found and r.cost == pytest.approx(astar(occupied, (5, 10), (25, 10)).cost)
    assert r.path[0] == (5, 10) and max(j for _, j in r.path) >= 25


def test_the_memory_names_every_inflated_cell_a_scan_changed():
    m = ObstacleMemory(((0, 0), (40, 40)), 0.5, 1.5)
    box = geometry.Polygon(((20.0, 5.0), (22.0, 5.0), (22.0, 35.0), (20.0, 35.0)))
    v0 = m.watch_changes()
    before = m.inflated.occupied.copy()
    m.add_scan((10.0, 20.0), 0.0, geometry.cast_scan([box], (10.0, 20.0), 0.0, 72, 15.0, 0.2))
    changed = m.changed_cells(v0)
    expected = np.argwhere(before != m.inflated.occupied)
    assert len(expected) > 0
    assert sorted(map(tuple, changed)) == sorted(map(tuple, expected))
    assert len(m.changed_cells(m.version)) == 0  # nothing since the latest version
    assert len(m.changed_cells(v0)) == 0  # and what was read is not kept: a flight of hours keeps none of it


def test_a_memory_no_one_watches_keeps_no_changes():
    m = ObstacleMemory(((0, 0), (40, 40)), 0.5, 1.5)
    box = geometry.Polygon(((20.0, 5.0), (22.0, 5.0), (22.0, 35.0), (20.0, 35.0)))
    m.add_scan((10.0, 20.0), 0.0, geometry.cast_scan([box], (10.0, 20.0), 0.0, 72, 15.0, 0.2))
    with pytest.raises(RuntimeError, match="before watch_changes"):
        m.changed_cells(0)
    v = m.watch_changes()  # from now on
    m.add_scan((12.0, 20.0), 0.0, geometry.cast_scan([box], (12.0, 20.0), 0.0, 72, 15.0, 0.2))
    assert m.version > v and len(m.changed_cells(v)) > 0


def test_cells_the_memory_forgets_reopen_the_way_and_the_repaired_path_costs_what_a_fresh_a_star_finds():
    # a sensed wall with a gap, and phantom returns (one scan) across the gap: D* Lite goes round the wall's
    # end; then scans that see through the phantoms clear them, and told the cells that became free (cost
    # decreases), it comes back through the gap at the cost of a fresh A* on the memory as it is now
    wall = [geometry.Polygon(((20.0, 2.0), (21.0, 2.0), (21.0, 18.0), (20.0, 18.0))),
            geometry.Polygon(((20.0, 22.0), (21.0, 22.0), (21.0, 36.0), (20.0, 36.0)))]
    m = ObstacleMemory(((0, 0), (40, 40)), 0.5, 1.0)
    pos = (14.0, 20.0)
    real = geometry.cast_scan(wall, pos, 0.0, 72, 15.0, 0.2)
    phantom = geometry.RangeScan(tuple(6.0 if k in (0, 1, 2, 70, 71) else r for k, r in enumerate(real.ranges_m)),
                                 real.increment_rad, 15.0, 0.2)
    m.add_scan(pos, 0.0, real)
    m.add_scan(pos, 0.0, phantom)
    start, goal = m.inflated.cell_of(pos), m.inflated.cell_of((30.0, 20.0))
    d = DStarLite(m.inflated.occupied, goal)
    blocked = d.replan(start)
    def through_the_gap(path):  # a cell of the wall's rows (x 20..21 m) between its two parts (y 18..22 m)
        return any(40 <= i < 42 and 36 <= j < 44 for i, j in path)

    assert blocked.found and not through_the_gap(blocked.path)
    v = m.watch_changes()
    for _ in range(2):
        m.add_scan(pos, 0.0, real)
    freed = m.changed_cells(v)
    assert len(freed) and not m.inflated.occupied[freed[:, 0], freed[:, 1]].any()  # they only became free
    r = d.replan(start, m.inflated.occupied, map(tuple, freed))
    fresh = astar(m.inflated.occupied, start, goal)
    assert r.found and r.cost == pytest.approx(fresh.cost) and r.cost < blocked.cost and through_the_gap(r.path)
    assert_valid_path(r.path, m.inflated.occupied, start, goal, r.cost)


@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED)
def test_plan_with_dstar_reaches_every_shipped_mission_without_collision(name, capsys):
    assert main(["plan", str(MISSIONS / f"{name}.json"), "--algorithm", "dstar", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["algorithm"] == "dstar" and result["reached"] and not result["collided"]
    assert result["waypoints_reached"] == result["waypoints"]
    assert result["cells_expanded"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["long-wall", "u-trap"])
def test_the_hybrids_repaired_local_search_expands_fewer_cells_than_full_map_astar(name):
    # the figure: a fresh local A* for every reading that blocks the path costs more than full-map A*
    # (which knows the whole map); keeping one D* Lite search per local goal and repairing it does not
    m = load_mission(MISSIONS / f"{name}.json")
    repair = run_offline(m.model_copy(update={"planner": m.planner.model_copy(update={"local_replan": "repair"})}))
    full = run_offline(m.with_algorithm("astar"))
    assert repair.reached and not repair.collided
    assert repair.min_clearance_m >= m.vehicle.radius
    assert repair.cells_expanded <= full.cells_expanded


@pytest.mark.flight
@pytest.mark.slow
def test_a_loopback_flight_with_dstar_reaches_the_paper_mission_and_replays(tmp_path):
    log, report = tmp_path / "f.tlog", tmp_path / "f.json"
    code = main(["fly", str(MISSIONS / "paper-fig6.json"), "--algorithm", "dstar", "--speedup", "10",
                 "--log", str(log), "--report", str(report)])
    r = json.loads(report.read_text())
    assert code == 0, r["reason"]
    assert r["reached"] and not r["collided"] and r["waypoints_reached"] == r["waypoints"]
    assert r["astar_runs"] >= 1 and r["cells_expanded"] > 0
    assert main(["replay", str(log), "--check"]) == 0  # the log's mission says dstar: replay plans the same


@pytest.mark.flight
@pytest.mark.slow
def test_a_loopback_flight_with_the_repaired_local_search_reaches_the_paper_mission_and_replays(tmp_path):
    mission = json.loads((MISSIONS / "paper-fig6.json").read_text())
    mission.setdefault("planner", {})["local_replan"] = "repair"
    path, log, report = tmp_path / "m.json", tmp_path / "f.tlog", tmp_path / "f.json"
    path.write_text(json.dumps(mission))
    code = main(["fly", str(path), "--speedup", "10", "--log", str(log), "--report", str(report)])
    r = json.loads(report.read_text())
    assert code == 0, r["reason"]
    assert r["reached"] and not r["collided"] and r["min_clearance_m"] >= 0.5
    assert main(["replay", str(log), "--check"]) == 0
