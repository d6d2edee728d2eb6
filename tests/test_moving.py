"""Moving obstacles (issue 10, item 5): the motion itself, the world at a time, and the hybrid flying past one.

A mission obstacle may carry `motion`: a constant velocity, or back and forth along a path at a speed. Its time
origin is the lift-off (`geometry.ObstacleClock`; offline: the vehicle at the start, step n at n * step /
max_speed). The sim, the offline runner and the companion's own contact check all ask `geometry.Scene` where it
is at the time.
"""

import math

import numpy as np
import pytest

from companion.planner.offline import run_offline
from companion.world import geometry
from companion.world.load import load_mission
from companion.world.mission import parse_mission
from tests.conftest import MISSIONS, ROOT

DATA = ROOT / "tests" / "data"
CROSSING = MISSIONS / "moving-crossing.json"
_CIRCLE = load_mission(CROSSING).world.obstacles[0]  # a circle riding y = -HALF .. HALF m at x = 30 m
RADIUS = _CIRCLE.radius
SPEED = _CIRCLE.motion.speed  # m/s
HALF = _CIRCLE.motion.path[1][1]  # how far off the straight line it turns, m
CROSSES = HALF / SPEED  # when it first crosses the straight line (y = 0)
ONCOMING = DATA / "moving-oncoming.json"  # not shipped: the hybrid is hit head-on in flight (docs/missions.md)


def triangle(t: float, lo: float, hi: float, speed: float) -> float:
    """Where a point riding lo -> hi -> lo at speed is at t (an independent formula for the tests)."""
    length = hi - lo
    s = (speed * t) % (2 * length)
    return lo + (s if s <= length else 2 * length - s)


# -- the pure motion ------------------------------------------------------------------------------

def test_a_path_motion_rides_to_the_end_turns_round_and_rides_back():
    m = geometry.Motion(path=((0.0, 0.0), (10.0, 0.0), (10.0, 5.0)), speed=2.0)  # 15 m: 7.5 s each way
    expected = {0.0: (0, 0), 2.5: (5, 0), 5.0: (10, 0), 6.0: (10, 2), 7.5: (10, 5),  # the end at 7.5 s
                8.0: (10, 4), 10.0: (10, 0), 12.5: (5, 0), 15.0: (0, 0), 16.0: (2, 0), 22.5: (10, 5)}
    for t, (dx, dy) in expected.items():
        assert m.offset(t) == pytest.approx((dx, dy), abs=1e-9), t
    assert m.period_s == 15.0
    ts = np.linspace(0.0, 40.0, 401)
    xs, ys = m.offsets(ts)  # the vectorised form says the same
    assert np.allclose(np.column_stack([xs, ys]), [m.offset(t) for t in ts], atol=1e-9)


def test_offsets_are_from_the_paths_first_point_and_a_velocity_runs_on():
    m = geometry.Motion(path=((30.0, -6.0), (30.0, 6.0)), speed=1.5)
    assert m.offset(0.0) == (0.0, 0.0) and m.offset(4.0) == pytest.approx((0.0, 6.0))
    assert m.offset(8.0) == pytest.approx((0.0, 12.0)) and m.offset(12.0) == pytest.approx((0.0, 6.0))
    v = geometry.Motion(velocity=(-1.0, 0.5))
    assert v.offset(10.0) == (-10.0, 5.0) and v.period_s == math.inf
    assert np.allclose(v.offsets(np.array([0.0, 2.0])), [[0.0, -2.0], [0.0, 1.0]])


@pytest.mark.parametrize("kwargs", [{}, {"velocity": (1.0, 0.0), "path": ((0.0, 0.0), (1.0, 0.0)), "speed": 1.0},
                                    {"path": ((0.0, 0.0),), "speed": 1.0}, {"path": ((0.0, 0.0), (1.0, 0.0))},
                                    {"path": ((0.0, 0.0), (0.0, 0.0), (1.0, 0.0)), "speed": 1.0}])
def test_a_motion_that_cannot_move_is_refused(kwargs):
    with pytest.raises(ValueError):
        geometry.Motion(**kwargs)


def test_a_moving_shape_is_translated_never_turned_and_keeps_its_name_and_height():
    box = geometry.Polygon(((0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)), "cart", 12.0)
    moving = geometry.MovingShape(box, geometry.Motion(velocity=(1.0, 2.0)))
    at = moving.at(3.0)
    assert at.points == ((3.0, 6.0), (5.0, 6.0), (5.0, 7.0), (3.0, 7.0)) and at.name == "cart" and at.top_m == 12.0
    assert moving.bbox_at(3.0) == at.bbox
    disc = geometry.MovingShape(geometry.Circle((0.0, 0.0), 1.0, "ball"), geometry.Motion(velocity=(0.0, 1.0)))
    assert disc.at(2.0) == geometry.Circle((0.0, 2.0), 1.0, "ball")


def test_the_scene_answers_as_every_shape_placed_at_the_time():
    rng = np.random.default_rng(7)
    standing = [geometry.Circle((float(x), float(y)), 1.0, f"post {k}") for k, (x, y) in
                enumerate(rng.uniform(0, 50, (20, 2)))]
    moving = [geometry.MovingShape(geometry.Circle((25.0, 0.0), 2.0, "ball"),
                                   geometry.Motion(path=((25.0, 0.0), (25.0, 50.0)), speed=3.0)),
              geometry.MovingShape(geometry.Polygon(((0.0, 0.0), (3.0, 0.0), (3.0, 3.0)), "wedge"),
                                   geometry.Motion(velocity=(1.0, 1.0)))]
    scene = geometry.Scene(standing, moving)
    track = []
    for t, (x, y) in zip(rng.uniform(0, 60, 300), rng.uniform(-5, 55, (300, 2)), strict=True):
        everything = standing + [m.at(t) for m in moving]
        assert scene.at(t) == everything
        d, which = scene.nearest((x, y), t)
        brute = min(everything, key=lambda s: s.distance((x, y)))
        assert d == pytest.approx(brute.distance((x, y))) and which.name == brute.name
        near = {s.name for s in scene.near((x, y), 4.0, t)}
        assert {s.name for s in everything if s.distance((x, y)) < 4.0} <= near
        track.append((t, x, y))
    brute_min = min(s.distance((x, y)) for t, x, y in track for s in standing + [m.at(t) for m in moving])
    assert scene.min_clearance(track) == pytest.approx(brute_min)


# -- the mission model ----------------------------------------------------------------------------

def test_a_moving_obstacle_is_on_no_map_and_stays_unknown_with_the_known_map():
    m = load_mission(CROSSING)
    assert m.has_moving and m.shapes() == [] and m.shapes(known_only=True) == []
    (moving,) = m.moving_shapes()
    assert moving.name == "crossing circle" and moving.at(CROSSES).center == pytest.approx((30.0, 0.0))
    known = m.with_known_map()
    assert not known.world.obstacles[0].known and known.shapes(known_only=True) == []
    assert not load_mission(MISSIONS / "paper-fig6.json").has_moving


def test_a_waypoint_on_a_moving_obstacles_way_is_allowed():
    doc = {"name": "m", "start": [0, 0], "waypoints": [[30, 0], [60, 0]], "world": {
        "bounds": [[-10, -25], [70, 25]], "obstacles": [{"type": "circle", "center": [30, -6], "radius": 1.5,
                                                         "motion": {"path": [[30, -6], [30, 6]], "speed": 1.5}}]}}
    assert parse_mission(doc).waypoints[0] == (30, 0)  # it passes; it is not there at t = 0


# -- the sim's world at time t (no sockets) ----------------------------------------------------------

def test_the_sims_world_senses_collides_with_and_measures_the_obstacle_where_it_is_at_t():
    from companion.sim.sensor import TrueWorld

    m = load_mission(CROSSING)
    world = TrueWorld(m)  # spawn at the start (0, 0): local north, east = mission x, y
    world.clock.observe(0.0, 10.0)  # in the air from the sim's t = 0: the obstacles' time is the sim's
    for t in (0.0, 2.0, CROSSES, 5.5, 8.0, 12.0, 13.0, 100.0):
        y = triangle(t, -HALF, HALF, SPEED)
        there = [geometry.Circle((30.0, y), RADIUS, "crossing circle")]
        expected = geometry.cast_scan(there, (25.0, 0.0), 0.3, world.sectors, world.range_m, world.min_range_m)
        assert world.scan(25.0, 0.0, 10.0, 0.3, t) == expected, t
        assert world.sensed(t, 25.0, 0.0, 10.0, 0.3) == expected
        assert world.clearance_m(25.0, 0.0, 10.0, t) == pytest.approx(math.hypot(5.0, y) - RADIUS - world.radius_m)
        contact = world.collision(30.0, 0.0, 10.0, t)  # hovering on the straight line, where it crosses
        assert (contact is not None) == (abs(y) <= RADIUS + world.radius_m), t
    assert world.scan(25.0, 0.0, 10.0, 0.0, CROSSES).ranges_m[0] == pytest.approx(5.0 - RADIUS)  # dead ahead
    assert world.collision(30.0, 0.0, 10.0, CROSSES).obstacle == "crossing circle"


# -- the obstacles' clock: t = 0 is the lift-off --------------------------------------------------------

def test_the_obstacles_clock_stands_still_until_the_lift_off_and_then_counts_from_it():
    clock = geometry.ObstacleClock()
    for t, altitude in ((0.0, 0.0), (40.0, 0.0), (41.0, 0.1), (41.1, 0.3)):  # on the ground: no time passes
        clock.observe(t, altitude)
        assert clock.time(t) == 0.0
    clock.observe(41.2, 0.7)  # LIFT_OFF_M (0.5 m) crossed between 0.3 and 0.7 m: half way, at 41.15 s
    assert clock.origin_s == pytest.approx(41.15)
    assert clock.time(51.15) == pytest.approx(10.0) and clock.time(41.0) == 0.0
    clock.observe(60.0, 0.0)  # a landing does not restart it (a new arming does: the sim makes a new one)
    assert clock.origin_s == pytest.approx(41.15)
    blind = geometry.ObstacleClock()  # no altitude to go by: not a lift-off
    blind.observe(3.0, math.nan)
    blind.observe(3.1, math.inf)
    assert blind.origin_s is None
    blind.observe(3.2, 0.0)
    blind.observe(3.3, 1.0)
    assert blind.origin_s == pytest.approx(3.25)
    joined = geometry.ObstacleClock()  # a companion that first hears the vehicle in the air counts from there
    joined.observe(7.0, 12.0)
    assert joined.origin_s == 7.0


def test_in_the_sim_the_circle_waits_for_the_lift_off_however_long_the_vehicle_sat_on_the_ground():
    from companion.sim.autopilot import Autopilot

    m = load_mission(CROSSING)
    ap = Autopilot(m, "px4", arm_delay_s=0.0)
    ap.step(37.3)  # discovery and arming took 37.3 s of sim time (at 20x, under 2 s of wall): no matter
    world = ap.world
    assert world.clock.origin_s is None
    assert world.collision(30.0, -2.5, 10.0, ap.t_s).obstacle == "crossing circle"  # still where it is declared
    ap.fire("arm", "test")
    ap.takeoff_alt_m = 10.0
    ap.fire("takeoff", "test")
    ap.step(60.0)
    lift_off = world.clock.origin_s
    assert lift_off is not None and 37.3 < lift_off < 39.0
    k = next(i for i, s in enumerate(ap.truth.samples) if s.t_s >= lift_off)  # the first sample off the ground
    before, after = ap.truth.samples[k - 1], ap.truth.samples[k]
    assert -before.down_m < geometry.LIFT_OFF_M <= -after.down_m
    t = lift_off + CROSSES  # the circle crosses the line CROSSES s after the lift-off, not after the boot
    assert world.collision(30.0, 0.0, 10.0, t).obstacle == "crossing circle"
    assert world.collision(30.0, 0.0, 10.0, t + HALF / SPEED) is None  # at the far end of its ride then


# -- offline: the hybrid steps round it where it is --------------------------------------------------

@pytest.mark.parametrize("algorithm", ["hybrid", "astar", "dstar"])
def test_offline_the_planners_pass_the_crossing_circle_clear_of_where_it_is_at_each_step(algorithm):
    m = load_mission(CROSSING).with_algorithm(algorithm)
    r = run_offline(m)
    assert r.reached and not r.collided, r.failure
    dt = m.planner.step / m.vehicle.max_speed
    assert len(r.track) == r.steps + 1 and r.track[0] == (0.0, 0.0, 0.0)
    assert [t for t, _, _ in r.track] == pytest.approx([n * dt for n in range(r.steps + 1)])
    # the clearance at each step's time, from an independent formula for where the circle is
    gaps = [math.hypot(x - 30.0, y - triangle(t, -HALF, HALF, SPEED)) - RADIUS for t, x, y in r.track]
    assert min(gaps) == pytest.approx(r.min_clearance_m)
    assert min(gaps) >= m.vehicle.radius
    assert r.astar_runs >= 1  # it was met: the local planner went round it


def test_offline_the_oncoming_box_is_passed_too():
    m = load_mission(ONCOMING)
    r = run_offline(m)
    assert r.reached and not r.collided, r.failure
    box = m.moving_shapes()[0]
    assert min(box.at(t).distance((x, y)) for t, x, y in r.track) >= m.vehicle.radius


def test_a_static_missions_offline_run_keeps_no_track():
    r = run_offline(load_mission(MISSIONS / "paper-fig6.json"))
    assert r.reached and r.track == []


# -- loopback flights: the sim's truth ------------------------------------------------------------------

@pytest.mark.flight
@pytest.mark.parametrize("flavour", ["px4", pytest.param("ardupilot", marks=pytest.mark.slow)])
async def test_the_hybrid_flies_past_the_crossing_circle_without_a_collision(flavour, tmp_path):
    from tests.test_fly import Run

    run = await Run("moving-crossing", tmp_path, flavour).start()
    report = await run.end()
    m = run.mission
    assert report.exit_code == 0 and report.reached, report.reason
    assert run.sim.truth.collisions == [] and not report.collided
    assert report.astar_runs >= 1  # it met the circle
    # the companion's own clearance counts the circle where it was at the vehicle's time, as the sim's truth does
    assert report.min_clearance_m == pytest.approx(run.sim.truth.min_clearance_m + m.vehicle.radius, abs=0.3)
    assert run.sim.truth.min_clearance_m > 0.0
    # both count the circle's time from the lift-off (the companion from its positions, the sim from its physics
    # steps): the same instant, in the autopilot's boot time, to within a step of the sim's physics
    lift_off = run.sim.autopilot.world.clock.origin_s
    machine = run.flight.machine
    assert machine.obstacle_clock.origin_s + machine.vehicle.epoch_s == pytest.approx(lift_off, abs=0.003)
    run.replay_check()
