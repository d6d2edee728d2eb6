"""The navigator alone: handed time, position and readings, it answers with a setpoint or a fault."""

import math

from companion.flight.navigator import PLAN_PERIOD_S, Navigator
from companion.flight.truth import TrueObstacles
from companion.flight.vocabulary import MachineOptions
from companion.planner import PlannerMode
from companion.world import geometry
from tests.test_flight import mission


def navigator(options=None, m=None):
    m = m or mission()
    options = options or MachineOptions()
    m = m.with_known_map() if options.known_map else m
    nav = Navigator(m, options, TrueObstacles(m))
    nav.start(0.0)  # as the machine does on entering FLYING
    return nav, m


def reading(m, pos):
    return geometry.cast_scan(m.shapes(), pos, 0.0, 72, m.sensor.range)


def test_readings_are_stale_until_one_arrives_and_again_once_it_is_old():
    nav, m = navigator()
    assert nav.stale(0.0) == "none received yet"
    nav.read(1.0, reading(m, (0.0, 0.0)), False, (0.0, 0.0))
    assert nav.stale(1.4) is None
    assert nav.stale(1.6) == "last 0.60 s ago" and nav.last_speed is None  # holding: the next move starts slow


def test_with_a_known_map_the_readings_never_go_stale():
    nav, _ = navigator(MachineOptions(known_map=True))
    assert nav.stale(1e6) is None


def test_the_virtual_sensor_reads_the_true_obstacles_when_the_planner_is_due():
    nav, m = navigator(MachineOptions(virtual_sensor=True))
    nav.sense(0.0, (10.0, 5.0), 0.0)
    assert nav.scan is not None and nav.scan_t == 0.0 and not nav.scan_in_body  # in the mission frame
    assert min(nav.scan.ranges_m) < 5.0  # the shed, 3 m north-east
    nav.plan(0.0, (10.0, 5.0), 0.0)
    nav.sense(0.05, (10.0, 5.0), 0.05)
    assert nav.scan is None  # the planner is not due again before PLAN_PERIOD_S
    nav.sense(PLAN_PERIOD_S, (10.0, 5.0), PLAN_PERIOD_S)
    assert nav.scan is not None


def test_the_virtual_sensor_reads_every_plan_period_when_the_planner_steps_on_every_position():
    # a guard's takeover (flight/guarding.py AVOIDING) plans on each position, 30 Hz: read only when the planner
    # was due, the virtual sensor never read again and the readings went stale every 0.5 s (the takeover held)
    nav, m = navigator(MachineOptions(virtual_sensor=True))
    reads = 0
    for k in range(60):  # 2 s of positions at 30 Hz
        t = k / 30.0
        nav.sense(t, (10.0, 5.0), t)
        reads += nav.scan is not None
        assert nav.stale(t) is None, t
        nav.plan(t, (10.0, 5.0), 0.0)
    assert 2.0 / (PLAN_PERIOD_S + 1 / 30) - 1 <= reads <= 2.0 / PLAN_PERIOD_S + 1  # each period, one position late


def test_a_position_is_answered_from_the_plan_in_hand_and_the_new_plan_made_after():
    nav, m = navigator()
    nav.read(0.0, reading(m, (0.0, 0.0)), False, (0.0, 0.0))
    assert not nav.defer(0.0, (0.0, 0.0))  # no plan yet: plan now
    out, fault = nav.plan(0.0, (0.0, 0.0), 0.0)
    assert fault is None and out.mode in (PlannerMode.APF, PlannerMode.ASTAR)
    assert nav.defer(0.05, (0.1, 0.0)) and nav.deferred is None  # nothing new, not due: the plan in hand
    nav.read(0.06, reading(m, (0.1, 0.0)), False, (0.1, 0.0))
    assert nav.defer(0.07, (0.2, 0.0)) and nav.take_deferred() == (0.07, (0.2, 0.0))  # news: planned after
    steer = nav.steer((0.2, 0.0), (1.0, 0.0), out, "px4")
    assert steer.mode == out.mode.value and steer.target[0] > 0.2 and steer.yaw_rad is None


def test_no_progress_for_stall_s_is_a_fault():
    nav, m = navigator(MachineOptions(stall_s=5.0, known_map=True))
    faults = []
    for i in range(200):  # hovering where it started, the readings fresh
        t = 0.1 * i
        _, fault = nav.plan(t, (0.0, 0.0), 0.0)
        faults.append(fault)
    first = next(i for i, f in enumerate(faults) if f is not None)
    assert math.isclose(0.1 * first, 5.1, abs_tol=0.11)
    assert faults[first].startswith("no progress toward waypoint 1 for 5 s of flight (")


def test_arrival_needs_the_planner_done_and_the_vehicle_within_the_acceptance_radius():
    nav, m = navigator(MachineOptions(known_map=True))
    for i in range(100):  # at the only waypoint: the planner's reference walks there and it is done
        out, _ = nav.plan(0.1 * i, (20.0, 0.0), 0.0)
        if out.mode is PlannerMode.DONE:
            break
    assert out.mode is PlannerMode.DONE
    assert nav.arrived(out, (20.0, 0.0)) and not nav.arrived(out, (20.0 + 2 * nav.acceptance_m, 0.0))
    target, name = nav.return_target((20.0, 0.0), "px4")
    assert (target, name) == ((0.0, 0.0), "the start")  # no rally point: home
    nav.head_back(1.0, target, name)
    assert nav.returning and nav.planner.waypoints[-1] == tuple(m.start) and nav.progress.remaining_m == math.inf


def test_a_return_goes_to_the_nearest_rally_point_the_autopilots_rtl_would_pick():
    """--on-finish return flies where the autopilot's own RTL would go: the nearest rally point nearer than home
    (ArduCopter: within RALLY_LIMIT_KM, 300 m; PX4: no limit), else the start."""
    m = mission(rally_points=[{"at": [30.0, 15.0], "altitude": 10.0}, {"at": [18.0, -5.0], "altitude": 10.0}])
    nav, _ = navigator(MachineOptions(known_map=True), m)
    assert nav.return_target((20.0, 0.0), "px4") == ((18.0, -5.0), "rally point 2")
    assert nav.return_target((1.0, 0.0), "ardupilot") == ((0.0, 0.0), "the start")  # home is nearer there
    far = mission(start=[0, 0], waypoints=[[20, 0]], rally_points=[{"at": [35.0, 15.0], "altitude": 10.0}],
                  world={"bounds": [[-400, -400], [400, 400]], "obstacles": []})
    nav, _ = navigator(MachineOptions(known_map=True), far)
    assert nav.return_target((-380.0, -380.0), "ardupilot") == ((0.0, 0.0), "the start")  # past ArduCopter's 300 m
    assert nav.return_target((-380.0, -380.0), "px4")[0] == (0.0, 0.0)  # home nearer than the rally point
    assert nav.return_target((30.0, 10.0), "px4") == ((35.0, 15.0), "rally point 1")


def test_a_reading_is_placed_where_the_vehicle_was_when_it_came_not_where_the_planner_steps_next():
    # a reading taken at (10, 5), 3 m from the shed's south face, planned on from 0.4 m further south (a
    # position or two later at 5 m/s): the face's cells, as a reading planned on where it was taken marks them,
    # not a row of cells 0.4 m in front of them
    def seen(taken_at, planned_at):
        nav, m = navigator()
        nav.read(0.0, reading(m, (10.0, 5.0)), False, taken_at)
        nav.plan(0.0, planned_at, 0.0)
        return {tuple(p) for p in nav.planner.memory.obstacle_points((10.0, 5.0), m.sensor.range)}

    assert seen((10.0, 5.0), (10.0, 4.6)) == seen((10.0, 5.0), (10.0, 5.0)) != seen(None, (10.0, 4.6))
