"""Every waypoint's altitude is flown, and obstacles have heights (issue 19, item 1).

The mission model's per-waypoint altitudes and their validation; the planner's altitude band per leg (what a leg
avoids is what reaches the altitudes it flies through, less the vertical margin); the sim's and the companion's 3D
sensor and collision; the vertical guidance and the 3D braking; and missions/altitude-steps.json flown against
both sim flavours: each waypoint at its altitude, the leg over the low building not deflected.
"""

from __future__ import annotations

import asyncio
import json
import math

import numpy as np
import pytest

from companion.commands.cli import main
from companion.flight.machine import MachineOptions
from companion.flight.offboard import Setpoint
from companion.flight.shell import Flight, FlyOptions
from companion.flight.truth import TrueObstacles
from companion.planner import Planner
from companion.planner.memory import ObstacleMemory
from companion.planner.offline import run_offline
from companion.planner.profile import ALTITUDE_SETTLED_M, Limits, SpeedProfile, vertical_reference
from companion.sim.ardupilot import ArduPilot
from companion.sim.params import ParamTable
from companion.sim.px4 import PX4
from companion.sim.sensor import TrueWorld
from companion.sim.shell import SimShell
from companion.sim.vehicle import Command, Vehicle
from companion.world import geometry
from companion.world.load import load_mission
from companion.world.mission import MissionError, VerticalLimits, parse_mission
from tests.conftest import MISSIONS, free_port

STEPS = MISSIONS / "altitude-steps.json"
BUILDING_X = (60.0, 100.0)  # the 30 m building's extent along the leg flown over it at 40 m


def steps_doc() -> dict:
    return json.loads(STEPS.read_text())


def steps(**changes) -> object:
    doc = steps_doc()
    doc.update(changes)
    return parse_mission(doc, "altitude-steps.json")


# -- the model -------------------------------------------------------------------------------------------


def test_each_waypoint_has_its_altitude_and_each_leg_the_band_it_flies_through():
    m = steps()
    assert [m.altitude_of(i) for i in range(3)] == [40.0, 40.0, 20.0]
    assert m.altitude_of(7) == 20.0  # a return added in flight keeps the last waypoint's
    assert [m.leg_band(i) for i in range(3)] == [(20.0, 40.0), (40.0, 40.0), (20.0, 40.0)]
    flat = steps(altitudes=None)
    assert flat.altitude_of(2) == flat.altitude == 20.0 and flat.leg_band(1) == (20.0, 20.0)


@pytest.mark.parametrize("altitudes, path, said", [
    ([40.0, 40.0], "$.altitudes", "2 altitudes for 3 waypoints"),
    ([40.0, 600.0, 20.0], "$.altitudes[1]", "at most 500 m"),
    ([40.0, 40.0, 0.0], "$.altitudes[2]", "above take-off"),
    ([40.0, -3.0, 20.0], "$.altitudes[1]", "above take-off"),
])
def test_a_bad_altitude_is_refused_naming_its_index_and_value(altitudes, path, said):
    with pytest.raises(MissionError) as err:
        steps(altitudes=altitudes)
    assert err.value.path == path and said in err.value.message
    assert str(err.value).startswith(f"altitude-steps.json: {path}: ")


def test_a_non_finite_altitude_is_refused_by_the_model():
    doc = steps_doc()
    doc["altitudes"] = [40.0, float("nan"), 20.0]
    with pytest.raises(MissionError) as err:
        parse_mission(doc, "m.json")
    assert err.value.path == "$.altitudes[1]"


def test_a_waypoint_is_checked_against_what_reaches_the_legs_to_and_from_it():
    doc = steps_doc()
    doc["waypoints"][1] = [80.0, 0.0]  # over the 30 m building's roof at 40 m, and on at 40 m: flown over
    doc["altitudes"] = [40.0, 40.0, 40.0]
    assert parse_mission(doc, "m.json").waypoints[1] == (80.0, 0.0)
    for altitudes in ([40.0, 31.0, 31.0], [40.0, 40.0, 20.0]):  # 1 m over the roof (within the 2 m vertical
        doc["altitudes"] = altitudes  # margin); or the next leg descends to 20 m, starting inside it
        with pytest.raises(MissionError) as err:
            parse_mission(doc, "m.json")
        low = min(altitudes[1:])
        assert err.value.path == "$.waypoints[1]" and "30 m building" in err.value.message
        assert err.value.message.endswith(f"on a leg that flies down to {low:g} m")


# -- the band filter ---------------------------------------------------------------------------------------


def test_a_leg_avoids_what_reaches_its_band_less_the_vertical_margin():
    m = steps()
    names = lambda band: [s.name for s in m.shapes(band=band)]  # noqa: E731
    assert names((20.0, 40.0)) == ["30 m building"]  # the climb passes its height
    assert names((40.0, 40.0)) == []  # 10 m above it
    assert names((32.0, 40.0)) == ["30 m building"]  # its roof within the 2 m margin of the band's low edge
    assert names((32.5, 40.0)) == []
    wide = steps(planner={"vertical_margin": 12.0})
    assert [s.name for s in wide.shapes(band=(40.0, 40.0))] == ["30 m building"]
    assert [s.name for s in m.shapes()] == ["30 m building"]  # no band: the take-off altitude, 20 m


def test_the_planners_known_map_follows_the_leg():
    m = steps()
    planner = Planner(m, lookahead_m=8.0)
    roof = (80.0, 0.0)
    assert not planner.memory.is_free(roof)  # the climb leg: the building is an obstacle
    planner.wp = 1
    planner._known_for_leg(0.0)
    assert planner.memory.is_free(roof) and planner.memory.hits.lookup([160], [20]).tolist() == [False]
    planner.wp = 2
    planner._known_for_leg(0.0)
    assert not planner.memory.is_free(roof)


def test_a_sensed_return_is_kept_when_the_known_map_changes():
    """A horizontal range sensor cannot tell an obstacle's height: what it saw stays on every leg."""
    building = geometry.Polygon(((60, -10), (100, -10), (100, 10), (60, 10)), "b", 30.0)
    memory = ObstacleMemory(((-10, -30), (170, 30)), 0.5, 1.5, [building])
    scan = geometry.cast_scan([geometry.Circle((30.0, 0.0), 1.0, "pole")], (20.0, 0.0), 0.0, 72, 15.0, 0.2)
    assert memory.add_scan((20.0, 0.0), 0.0, scan) > 0
    version = memory.watch_changes()
    assert memory.set_known([]) and memory.version == version + 1
    assert memory.is_free((80.0, 0.0)) and not memory.is_free((29.0, 0.0))  # the building gone, the pole kept
    changed = memory.changed_cells(version)
    assert len(changed) and all(memory.inflated.lookup([i], [j])[0] == False for i, j in changed[:50])  # noqa: E712
    assert not memory.set_known([])  # the same map again: nothing changes
    memory.set_known([building])
    assert not memory.is_free((80.0, 0.0)) and not memory.is_free((29.0, 0.0))


def test_offline_the_leg_over_the_low_building_is_flown_straight():
    for known in (True, False):  # mapped, or only sensed (a sensor at 40 m does not see it)
        doc = steps_doc()
        doc["world"]["obstacles"][0]["known"] = known
        result = run_offline(parse_mission(doc, "m.json"))
        over = [(x, y) for x, y in result.path if BUILDING_X[0] <= x <= BUILDING_X[1]]
        assert result.reached and over and max(abs(y) for _, y in over) < 1e-6, known
        assert result.path_length_m == pytest.approx(160.0, abs=0.5)
    flat = run_offline(steps(altitudes=None))  # the same route at 20 m goes round the building
    assert flat.reached and flat.path_length_m > 170.0
    assert max(abs(y) for x, y in flat.path if BUILDING_X[0] <= x <= BUILDING_X[1]) > 10.0


# -- 3D sensing and collision ------------------------------------------------------------------------------


def test_the_3d_distance_to_an_obstacle_is_to_its_roof_from_above():
    box = geometry.Polygon(((0, 0), (10, 0), (10, 10), (0, 10)), "box", 30.0)
    assert geometry.distance_3d(box, (5.0, 5.0), 20.0) == pytest.approx(-5.0)  # inside, beside its walls
    assert geometry.distance_3d(box, (5.0, 5.0), 33.0) == pytest.approx(3.0)  # over its roof
    assert geometry.distance_3d(box, (13.0, 5.0), 34.0) == pytest.approx(5.0)  # over its edge: 3-4-5
    assert geometry.distance_3d(box, (13.0, 5.0), 20.0) == pytest.approx(3.0)  # beside it, below its top
    tall = geometry.Circle((0.0, 0.0), 1.0, "tower")
    assert geometry.distance_3d(tall, (3.0, 0.0), 400.0) == pytest.approx(2.0)


def test_the_sims_collision_is_3d_flying_over_is_no_contact_a_descent_onto_the_roof_is():
    world = TrueWorld(steps())  # start (0, 0): local = mission frame; radius 0.5 m
    assert world.collision(80.0, 0.0, 40.0, 0.0) is None
    assert world.collision(80.0, 0.0, 30.6, 0.0) is None  # 0.6 m above the roof
    contact = world.collision(80.0, 0.0, 30.4, 0.0)  # coming down onto it
    assert contact is not None and contact.obstacle == "30 m building"
    assert world.collision(59.7, 0.0, 20.0, 0.0) is not None  # against its wall
    assert world.collision(59.7, 0.0, 31.0, 0.0) is None  # past its top edge, 1.0 m above it


def test_the_sensor_sees_only_what_reaches_the_vehicles_altitude():
    world, obstacles = TrueWorld(steps()), TrueObstacles(steps())
    for altitude, sees in ((20.0, True), (29.9, True), (30.1, False), (40.0, False)):
        ranges = np.asarray(world.scan(50.0, 0.0, altitude, 0.0, 0.0).ranges_m, dtype=float)
        virtual = np.asarray(obstacles.scan((50.0, 0.0), 0.0, altitude).ranges_m, dtype=float)
        assert bool(np.isfinite(ranges).any()) is sees and bool(np.isfinite(virtual).any()) is sees, altitude
        if sees:
            assert np.nanmin(ranges) == pytest.approx(10.0, abs=0.05)


def test_the_companions_collision_and_clearance_are_3d():
    obstacles = TrueObstacles(steps())
    assert obstacles.touched((80.0, 0.0), 0.0, altitude_m=40.0) is None
    assert obstacles.min_clearance_m == pytest.approx(10.0)
    assert obstacles.touched((80.0, 0.0), 0.0, altitude_m=30.3) == "30 m building"
    assert obstacles.min_clearance_m == pytest.approx(0.3)


# -- vertical limits, guidance and 3D braking --------------------------------------------------------------


@pytest.mark.parametrize("flavour, defaults, names", [
    (PX4(), VerticalLimits(2.0, 1.5, 4.0, 3.0), ("MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN", "MPC_ACC_UP_MAX",
                                                 "MPC_ACC_DOWN_MAX")),
    (ArduPilot(), VerticalLimits(2.0, 1.5, 1.0, 1.0), ("WPNAV_SPEED_UP", "WPNAV_SPEED_DN", "WPNAV_ACCEL_Z",
                                                       "WPNAV_ACCEL_Z")),
])
def test_each_flavours_vertical_limits_are_its_parameters_and_the_companion_plans_with_the_same(flavour, defaults,
                                                                                                 names):
    m = steps()  # max_climb_rate 2 m/s caps PX4's 3 m/s and ArduPilot's 2.5 m/s climbs
    assert m.vertical_limits(flavour.name) == defaults
    params = ParamTable(flavour.params(m), bytewise=False)
    scale = 100.0 if flavour.name == "ardupilot" else 1.0
    assert [params[n] / scale for n in names] == [defaults.up_m_s, defaults.down_m_s, defaults.accel_up_m_s2,
                                                  defaults.accel_down_m_s2]
    limits = flavour.limits(params)
    assert limits.climb_range() == (-defaults.up_m_s, defaults.down_m_s)
    assert limits.vertical_accel_range() == (-defaults.accel_up_m_s2, defaults.accel_down_m_s2)


@pytest.mark.parametrize("flavour", [PX4(), ArduPilot()])
def test_the_sims_vehicle_climbs_and_descends_within_its_flavours_limits(flavour):
    m = steps()
    params = ParamTable(flavour.params(m), bytewise=False)
    v = Vehicle(flavour.limits(params), down_m=-20.0, controller=flavour.controller(params))
    z = m.vertical_limits(flavour.name)
    speeds, dt = [], 0.0025
    for target in (-40.0, -20.0):
        for _ in range(int(30 / dt)):
            before = v.vd
            v.step(dt, Command((0.0, 0.0, target)))
            speeds.append((v.vd, (v.vd - before) / dt))
        assert v.down_m == pytest.approx(target, abs=0.05)
    vd = np.array([s for s, _ in speeds])
    ad = np.array([a for _, a in speeds])
    assert vd.min() == pytest.approx(-z.up_m_s, abs=1e-6) and vd.max() == pytest.approx(z.down_m_s, abs=1e-6)
    assert ad.min() >= -z.accel_up_m_s2 - 1e-6 and ad.max() <= z.accel_down_m_s2 + 1e-6


def test_the_vertical_guidance_climbs_at_the_limit_and_brakes_for_the_altitude():
    z = VerticalLimits(2.0, 1.5, 1.0, 1.0)
    far = vertical_reference(20.0, 0.0, 40.0, z)
    assert far.climb_m_s == 2.0 and far.altitude_m == pytest.approx(20.1)  # leads by SETPOINT_LEAD_S
    # from rest: 2 / 0.7 s to 2 m/s, 2 / 0.7 s to stop, 20 - 2 x 2.857 m at 2 m/s between
    assert far.time_to_go_s == pytest.approx(2 * 2.0 / 0.7 + (20.0 - 2 * 4.0 / 1.4) / 2.0)
    near = vertical_reference(39.0, 1.0, 40.0, z)
    assert near.climb_m_s == pytest.approx(math.sqrt(2 * 0.7 * 1.0))  # braking to stop there
    down = vertical_reference(40.0, 0.0, 20.0, z)
    assert down.climb_m_s == -1.5 and down.altitude_m < 40.0
    there = vertical_reference(40.0 - ALTITUDE_SETTLED_M / 2, 0.3, 40.0, z)
    assert (there.altitude_m, there.climb_m_s, there.time_to_go_s) == (40.0, 0.0, 0.0)
    assert there.speed_cap_m_s(30.0) == math.inf
    position_only = vertical_reference(20.0, 0.0, 40.0, z, feed_forward=False)
    assert position_only.climb_m_s == 0.0 and position_only.altitude_m == pytest.approx(22.0)  # leads v / k_p


def test_the_profile_brakes_in_3d_a_horizontal_speed_that_arrives_with_the_altitude():
    profile = SpeedProfile([(0.0, 0.0), (40.0, 0.0)], Limits(5.0, 3.0))
    free = profile.reference((0.0, 0.0), (5.0, 0.0), last_speed_m_s=5.0)
    climb = vertical_reference(20.0, 2.0, 40.0, VerticalLimits(2.0, 1.5, 1.0, 1.0))
    cap = climb.speed_cap_m_s(40.0)
    capped = profile.reference((0.0, 0.0), (5.0, 0.0), last_speed_m_s=5.0, speed_cap_m_s=cap)
    assert free.speed_m_s == pytest.approx(5.0) and cap < 4.0 and capped.speed_m_s == pytest.approx(cap)
    assert 40.0 / capped.speed_m_s >= climb.time_to_go_s  # the waypoint no sooner than its altitude


def test_a_waypoint_counts_only_at_its_altitude_and_its_error_is_recorded():
    from companion.flight.navigator import ALTITUDE_ACCEPTANCE_M, Navigator

    m = steps(waypoints=[[10, 0], [20, 0], [30, 0]])  # short legs: the vehicle stands at each while it climbs
    nav = Navigator(m, MachineOptions(known_map=True), TrueObstacles(m))
    nav.start(0.0)
    out, _ = nav.plan(0.0, (0.0, 0.0), 0.0)
    pos, t = (10.0, 0.0), 0.0
    for altitude in (20.0, 30.0, 40.0 - 2 * ALTITUDE_ACCEPTANCE_M):  # over the waypoint, still climbing
        for _ in range(40):  # 4 s there: far more than the reference needs to reach it
            t += 0.1
            steer = nav.steer(pos, (0.0, 0.0), out, "px4", altitude, 1.0)
            out, _ = nav.plan(t, pos, 0.0)
        assert out.waypoint_index == 0 and nav.altitude_errors_m == [], altitude
        assert steer.altitude_m > altitude and steer.climb_m_s > 0.0  # the setpoint still climbs
    nav.steer(pos, (0.0, 0.0), out, "px4", 39.8, 0.2)
    out, _ = nav.plan(t + 0.1, pos, 0.0)
    assert out.waypoint_index == 1 and nav.altitude_errors_m == [pytest.approx(-0.2)]


def test_a_setpoint_carries_its_vertical_velocity():
    sp = Setpoint(1.0, 2.0, -40.0, 5, "APF", 3.0, 0.0, True, None, -1.5)
    fields = sp.fields()
    assert (fields["z"], fields["vz"]) == (-40.0, -1.5)
    assert sp.held().vd_m_s == 0.0 and sp.held().down_m == -40.0


# -- flown against both sim flavours ---------------------------------------------------------------------


async def fly(tmp_path, autopilot: str, log: bool = False):
    mission = load_mission(STEPS)
    port = free_port()
    sim = await SimShell.start(mission, autopilot, out=[f"udpout:127.0.0.1:{port}"], speedup=math.inf,
                               lockstep=True, arm_delay_s=1.0)
    try:
        options = FlyOptions(url=f"udpin://127.0.0.1:{port}", speedup=None, lockstep=True, echo=False,
                             machine=MachineOptions(where="the built-in sim"),
                             log=tmp_path / "steps.tlog" if log else None, mission_file=STEPS.name)
        flight = Flight(mission, options)
        code = await asyncio.wait_for(flight.run(), 300)
    finally:
        await sim.stop()
    return code, flight, sim


@pytest.mark.flight
# PX4's with -m slow: the survey-steps flight (test_mission_survey) steps altitudes on ArduPilot in every run too
@pytest.mark.parametrize("autopilot", [pytest.param("px4", marks=pytest.mark.slow), "ardupilot"])
async def test_a_mission_with_altitude_steps_is_flown_at_each_waypoints_altitude(tmp_path, autopilot):
    code, flight, sim = await fly(tmp_path, autopilot, log=autopilot == "px4")
    report = flight.report
    assert code == 0 and report.reached and not report.collided and sim.truth.collisions == [], report.reason
    assert len(report.altitude_errors_m) == 3 and all(abs(e) <= 0.5 for e in report.altitude_errors_m), \
        report.altitude_errors_m
    samples = [s for s in sim.truth.samples if s.phase == "offboard"]
    over = [s for s in samples if BUILDING_X[0] - 1.0 <= s.x_m <= BUILDING_X[1] + 1.0]
    # the leg over the 30 m building: straight on (no deflection round it), 10 m above its roof
    assert over and max(abs(s.y_m) for s in over) < 0.5, max(abs(s.y_m) for s in over)
    assert min(-s.down_m for s in over) > 39.0
    assert report.min_clearance_m == pytest.approx(10.0, abs=0.6)
    assert max(-s.down_m for s in samples) < 40.8  # no overshoot past the top step worth the name
    # the yardstick counts the climb and the descent at the vertical limits (20 m up at 2 m/s: 10 s; 20 m down at
    # 1.5 m/s: 13.3 s), not the 40 m legs flown level (~8.8 s each); the 80 m leg between at 5 m/s is ~16 s (a
    # waypoint counts as reached a little short of it)
    z = flight.machine.mission.vertical_limits(autopilot)
    assert len(flight.machine.record.leg_ends_t) == 3
    assert report.min_time_s >= 20.0 / z.up_m_s + 15.0 + 20.0 / z.down_m_s
    assert report.time_ratio == pytest.approx(report.flight_time_s / report.min_time_s, abs=1e-3)
    if autopilot == "px4":  # the vertical setpoints replay exactly as they were sent
        assert main(["replay", str(tmp_path / "steps.tlog"), "--check"]) == 0



def test_convert_writes_each_waypoints_altitude(tmp_path):
    doc = steps_doc()
    doc["home"] = {"lat": 47.397742, "lon": 8.545594, "alt": 488.0}
    (tmp_path / "steps.json").write_text(json.dumps(doc))
    assert main(["convert", str(tmp_path / "steps.json"), str(tmp_path / "steps.plan")]) == 0
    items = json.loads((tmp_path / "steps.plan").read_text())["mission"]["items"]
    assert [i["Altitude"] for i in items] == [20.0, 40.0, 40.0, 20.0, 0]  # take-off, the three, the landing
    assert main(["convert", str(tmp_path / "steps.json"), str(tmp_path / "steps.waypoints")]) == 0
    rows = [line.split("\t") for line in (tmp_path / "steps.waypoints").read_text().splitlines()[1:]]
    assert [float(r[10]) for r in rows[2:5]] == [40.0, 40.0, 20.0]
