"""The obstacle memory forgets what later readings see through (issue 10): hit/miss evidence per sensed cell,
known cells never cleared, the inflated layer rebuilt and the freed cells named for D* Lite; a transient false
return blocks the way for a few steps only. Socket-free but for one short lockstep flight."""

import math

import numpy as np
import pytest

from companion.planner import Planner, PlannerMode
from companion.planner.memory import CLEAR_SCANS, HIT, MAX_EVIDENCE, MISS, ObstacleMemory
from companion.planner.offline import run_offline
from companion.world import geometry
from companion.world.load import load_mission
from companion.world.mission import Faults, parse_mission
from tests.conftest import MISSIONS

BOUNDS = ((0.0, 0.0), (40.0, 40.0))
N = 72
INC = 2.0 * math.pi / N


def scan(ranges=None, min_m=0.2, max_m=15.0):
    """72 sectors, nothing in range but the sectors given ({sector: range})."""
    r = [math.inf] * N
    for k, v in (ranges or {}).items():
        r[k] = v
    return geometry.RangeScan(tuple(r), INC, max_m, min_m)


def held(memory, p):
    return bool(memory.hits.occupied[memory.hits.cell_of(p)])


def test_the_numbers_in_the_docstring():
    assert (HIT, MISS, MAX_EVIDENCE, CLEAR_SCANS) == (2, 1, 6, 6)


def test_a_return_seen_once_is_cleared_by_the_second_scan_that_sees_through_it():
    m = ObstacleMemory(BOUNDS, 0.5, 1.5)
    pos = (10.0, 10.0)
    m.add_scan(pos, 0.0, scan({0: 5.0, 1: 5.0}))  # sector 0 looks north: a return at (15, 10), and one beside it
    assert held(m, (15.0, 10.0)) and m.inflated.occupied.any()
    v = m.watch_changes()
    before = m.inflated.occupied.copy()
    m.add_scan(pos, 0.0, scan())  # nothing in range now: the ray passes through (15, 10)
    assert held(m, (15.0, 10.0)) and m.version == v  # one miss: evidence 2 -> 1, nothing changed
    m.add_scan(pos, 0.0, scan())
    assert not held(m, (15.0, 10.0)) and not m.inflated.occupied.any() and m.version == v + 1
    # D* Lite is told exactly the cells that became free
    assert sorted(map(tuple, m.changed_cells(v))) == sorted(map(tuple, np.argwhere(before)))
    assert not m.evidence.tiles and not m.hits.tiles and not m.inflated.tiles  # the emptied tiles are freed


def test_an_isolated_return_is_marked_only_once_the_next_scan_confirms_it():
    # a false return lies alone in free space (no return in the sectors beside it): held for a scan, marked only
    # when the next one has a return near it; an obstacle seen in one sector is seen again (issue 23: 2 % false
    # returns, each marked at once, cut the path back ~14 times a second and the flight never ended)
    m = ObstacleMemory(BOUNDS, 0.5, 1.5)
    assert m.add_scan((10.0, 10.0), 0.0, scan({0: 5.0})) == 0 and not held(m, (15.0, 10.0))
    assert m.add_scan((10.0, 10.0), 0.0, scan({0: 5.1})) > 0 and held(m, (15.0, 10.0))
    m2 = ObstacleMemory(BOUNDS, 0.5, 1.5)
    m2.add_scan((10.0, 10.0), 0.0, scan({0: 5.0}))
    m2.add_scan((10.0, 10.0), 0.0, scan({40: 7.0}))  # the next isolated one elsewhere: nothing confirms either
    assert not m2.hits.tiles and m2.unconfirmed == 2
    rng = np.random.default_rng(3)
    m3 = ObstacleMemory(BOUNDS, 0.5, 1.5)
    marked = sum(m3.add_scan((25.0, 25.0), 0.0, scan({int(k): float(rng.uniform(0.2, 15.0))
                                                       for k in np.flatnonzero(rng.random(N) < 0.02)}))
                 for _ in range(200))  # 20 s of 2 % false returns at 10 Hz: ~290 returns
    assert marked <= 30 and m3.unconfirmed >= 250  # a tenth of them at most (a false one beside another is marked)


def test_a_cell_seen_for_a_long_time_is_cleared_after_six_scans_that_see_through_it():
    m = ObstacleMemory(BOUNDS, 0.5, 1.5)
    for _ in range(20):
        m.add_scan((10.0, 10.0), 0.0, scan({0: 5.0}))
    for k in range(CLEAR_SCANS):
        assert held(m, (15.0, 10.0)), k
        m.add_scan((10.0, 10.0), 0.0, scan())
    assert not held(m, (15.0, 10.0))


def test_a_wall_seen_every_scan_stays_and_one_seen_every_other_scan_too():
    m = ObstacleMemory(BOUNDS, 0.5, 1.5)
    for k in range(40):  # a return, then a scan that sees through it, in turn: +2 -1 each pair
        m.add_scan((10.0, 10.0), 0.0, scan({0: 5.0, 1: 5.0} if k % 2 == 0 else None))
        assert held(m, (15.0, 10.0)), k


def test_a_ray_short_of_its_return_by_less_than_a_cell_does_not_clear_it():
    m = ObstacleMemory(BOUNDS, 0.5, 1.5)
    m.add_scan((10.0, 10.0), 0.0, scan({0: 5.0}))
    for _ in range(10):  # the return again a little farther (noise): the point is within a cell of it
        m.add_scan((10.0, 10.0), 0.0, scan({0: 5.4}))
    assert held(m, (15.0, 10.0))
    m2 = ObstacleMemory(BOUNDS, 0.5, 1.5)
    m2.add_scan((10.0, 10.0), 0.0, scan({0: 5.0}))
    for _ in range(2):  # a cell and more beyond it: seen through
        m2.add_scan((10.0, 10.0), 0.0, scan({0: 5.6}))
    assert not held(m2, (15.0, 10.0)) and held(m2, (15.6, 10.0))


def test_no_reading_and_the_min_range_clear_nothing():
    m = ObstacleMemory(BOUNDS, 0.5, 1.5)
    m.add_scan((10.0, 10.0), 0.0, scan({0: 5.0, 1: 5.0}))
    blind = geometry.RangeScan((math.nan,) * N, INC, 15.0, 0.2)
    for _ in range(10):
        m.add_scan((10.0, 10.0), 0.0, blind)  # NaN: no reading in any sector
        m.add_scan((14.5, 10.0), 0.0, scan(min_m=1.0))  # 0.5 m away: inside the sensor's min range
    assert held(m, (15.0, 10.0))
    m.add_scan((12.0, 10.0), 0.0, scan({k: math.nan for k in range(N) if k != 0}))  # only sector 0 reads
    m.add_scan((12.0, 10.0), 0.0, scan({k: math.nan for k in range(N) if k != 0}))
    assert not held(m, (15.0, 10.0))


def test_a_known_obstacle_is_never_cleared_even_when_rays_pass_through_it():
    box = geometry.Polygon(((20.0, 5.0), (22.0, 5.0), (22.0, 35.0), (20.0, 35.0)))
    m = ObstacleMemory(BOUNDS, 0.5, 1.5, known=[box])
    hits, inflated = m.hits.occupied.copy(), m.inflated.occupied.copy()
    m.add_scan((15.0, 20.0), 0.0, scan({0: 5.0}))  # the sensor sees the known box: no evidence for it
    assert not m.evidence.tiles
    for _ in range(20):  # and a sensor that does not see it (it is known, not sensed): it stays
        m.add_scan((15.0, 20.0), 0.0, scan())
    assert np.array_equal(m.hits.occupied.copy(), hits) and np.array_equal(m.inflated.occupied.copy(), inflated)


def test_a_cleared_cell_leaves_the_inflation_of_what_remains_and_the_known_map_as_it_was():
    # a sensed wall beside a known box, and a phantom between them; clearing the phantom must leave exactly
    # what a memory that never saw it holds
    box = geometry.Polygon(((24.0, 8.0), (26.0, 8.0), (26.0, 12.0), (24.0, 12.0)))
    wall = geometry.Polygon(((16.0, 12.0), (17.0, 12.0), (17.0, 20.0), (16.0, 20.0)))
    pos = (10.0, 10.0)
    real = geometry.cast_scan([wall], pos, 0.0, N, 15.0, 0.2)
    phantom = scan({0: 8.0, 71: 8.0, 1: 8.0})  # three returns north at 8 m, between the wall and the box
    phantom = geometry.RangeScan(tuple(min(a, b) for a, b in zip(real.ranges_m, phantom.ranges_m, strict=True)),
                                 INC, 15.0, 0.2)
    m, clean = ObstacleMemory(BOUNDS, 0.5, 1.5, [box]), ObstacleMemory(BOUNDS, 0.5, 1.5, [box])
    m.add_scan(pos, 0.0, phantom)
    clean.add_scan(pos, 0.0, real)
    assert held(m, (18.0, 10.0)) and not np.array_equal(m.inflated.occupied.copy(), clean.inflated.occupied.copy())
    v = m.watch_changes()
    before = m.inflated.occupied.copy()
    for _ in range(2):
        m.add_scan(pos, 0.0, real)
        clean.add_scan(pos, 0.0, real)
    assert not held(m, (18.0, 10.0))
    assert np.array_equal(m.hits.occupied.copy(), clean.hits.occupied.copy())
    assert np.array_equal(m.inflated.occupied.copy(), clean.inflated.occupied.copy())
    changed = sorted(map(tuple, m.changed_cells(v)))
    assert changed and changed == sorted(map(tuple, np.argwhere(before != m.inflated.occupied.copy())))


def test_without_forgetting_nothing_is_ever_cleared():
    m = ObstacleMemory(BOUNDS, 0.5, 1.5, forget=False)
    m.add_scan((10.0, 10.0), 0.0, scan({0: 5.0, 1: 5.0}))
    for _ in range(20):
        m.add_scan((10.0, 10.0), 0.0, scan())
    assert held(m, (15.0, 10.0)) and not m.evidence.tiles


# -- the planner over it ---------------------------------------------------------------------------

def corridor(forget=True, more=(), **planner):
    """A straight corridor 8 m wide between two known walls, 50 m long (and `more` obstacles)."""
    return parse_mission({
        "name": "corridor", "start": [0, 0], "waypoints": [[50, 0]],
        "world": {"bounds": [[-5, -10], [60, 10]], "obstacles": [
            {"type": "box", "min": [-5, 4], "max": [60, 6], "known": True, "name": "east wall"},
            {"type": "box", "min": [-5, -6], "max": [60, -4], "known": True, "name": "west wall"}, *more]},
        "planner": {"forget": forget, **planner}})


def fly(mission, phantom_at=None, steps=600):
    """The ideal vehicle (at each target) with the true scan; at step `phantom_at` one scan also has a wall of
    returns 2.5 m ahead across the whole corridor. Returns the planner and the steps the way was blocked."""
    truth = geometry.ShapeIndex(mission.shapes())
    planner = Planner(mission, max_advances=1)
    pos, blocked = tuple(map(float, mission.start)), 0
    s = mission.sensor
    for n in range(1, steps + 1):
        sc = geometry.cast_scan(truth, pos, 0.0, s.sectors, s.range, s.min_range)
        if n == phantom_at:  # the 60 degrees ahead (sectors 66..71, 0..6) read 2.5 m
            sc = geometry.RangeScan(tuple(2.5 if (k <= 6 or k >= 66) else r for k, r in enumerate(sc.ranges_m)),
                                    sc.increment_rad, sc.max_m, sc.min_m)
        out = planner.step(n * 0.1, pos, 0.0, sc)
        blocked += not planner.memory.segment_free(pos, (pos[0] + 4.0, pos[1]))
        pos = out.target
        d, _ = geometry.nearest(truth, pos)
        assert d >= mission.vehicle.radius, f"collision at {pos}"
        if planner.done:
            break
    return planner, blocked


def test_a_transient_false_return_across_a_corridor_blocks_it_for_a_few_steps_only():
    planner, blocked = fly(corridor(), phantom_at=20)
    assert planner.mode is PlannerMode.DONE, planner.stats.failure
    assert 1 <= blocked <= CLEAR_SCANS  # the phantom was in the way, and gone after a few scans
    assert not planner.memory.hits.any_in(planner.memory.hits.window_around((8.0, -3.0), (16.0, 3.0)))


def test_without_forgetting_the_same_false_return_ends_the_flight():
    planner, _ = fly(corridor(forget=False), phantom_at=20)
    assert planner.mode is PlannerMode.FAILED and "no path" in planner.stats.failure


def test_the_repair_mode_reaches_through_the_transient_false_return_too():
    planner, _ = fly(corridor(local_replan="repair"), phantom_at=20)
    assert planner.mode is PlannerMode.DONE, planner.stats.failure


def test_a_way_that_stays_blocked_still_fails_after_the_hold():
    # a real wall across the corridor: readings never see through it, so the hold ends in the old failure
    planner, _ = fly(corridor(more=[{"type": "box", "min": [20, -4], "max": [21, 4], "name": "plug"}]))
    assert planner.mode is PlannerMode.FAILED and "no path" in planner.stats.failure


def test_flying_past_a_long_wall_keeps_it_in_the_memory():
    # grazing rays along the wall must not erode it: every row of the wall the memory held without forgetting
    # is held (inflated across) with forgetting too, and the flight reaches without collision
    mission = load_mission(MISSIONS / "long-wall.json")
    memories = {}
    for forget in (False, True):
        mm = mission.model_copy(update={"planner": mission.planner.model_copy(update={"forget": forget})})
        planner, _ = fly(mm, steps=2000)
        assert planner.mode is PlannerMode.DONE, planner.stats.failure
        memories[forget] = planner.memory
    rows = [y for y in np.arange(-45.0, 95.0, 0.5)
            if not memories[False].segment_free((52.0, y), (58.0, y))]
    assert len(rows) > 100  # the vehicle saw most of the wall's 140 m
    assert all(not memories[True].segment_free((52.0, y), (58.0, y)) for y in rows)
    r = run_offline(mission)
    assert r.reached and not r.collided


@pytest.mark.flight
async def test_a_flight_with_false_returns_forgets_them_and_reaches(tmp_path):
    # the sim's false returns (a return from nothing in 0.3 % of sectors and scans, ~2 a second) on the paper's
    # map, lockstep: the phantoms are forgotten, the flight reaches and touches nothing (12 of 12 flights, both
    # flavours, seeds 1-6, 46-76 s against 40 s without). In a gap barely wider than the inflation (wall-gap)
    # a phantom every scan (1 %) can hold the vehicle long enough for the progress watch to give up (2 of 6):
    # that ending is test_faults' noisy-readings test, which promises the safe ending, not the arrival.
    from tests.test_faults import start

    run = await start("paper-fig6", tmp_path, faults=Faults(seed=3, false_returns=0.003))
    report = await run.end()
    assert run.sim.autopilot.faults.stats()["sensor"]["false_returns"] > 20
    assert report.exit_code == 0 and report.reached, report.reason
    assert run.sim.truth.collisions == [] and not report.collided
