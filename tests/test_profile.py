"""The speed profile: braking for what is ahead, full speed beside a wall, corner speed; socket-free."""

import math

import pytest

from companion.planner import Planner
from companion.planner.profile import (
    ACCEL_SHARE,
    CORNER_CUT_M,
    REACTION_S,
    TRACKING_LAG_S,
    Limits,
    SpeedProfile,
    min_time_s,
    reference,
)
from companion.sim.autopilot import Autopilot
from companion.sim.vehicle import Command
from companion.world import geometry
from companion.world.load import load_mission
from companion.world.mission import parse_mission
from tests.conftest import MISSIONS

LIMITS = Limits(max_speed_m_s=5.0, max_accel_m_s2=3.0)


def line(x0: float, x1: float, step: float = 0.5) -> list[tuple[float, float]]:
    n = round((x1 - x0) / step)
    return [(x0 + (x1 - x0) * k / n, 0.0) for k in range(n + 1)]


def test_full_speed_when_the_path_ahead_is_long_enough_to_stop_in():
    ref = reference(line(0, 12), (0.0, 0.0), (5.0, 0.0), LIMITS)
    assert ref.speed_m_s == pytest.approx(5.0)
    assert ref.velocity == pytest.approx((5.0, 0.0))


@pytest.mark.parametrize("ahead_m", [1.0, 2.0, 4.0])
def test_brakes_so_as_to_stop_where_the_path_ends(ahead_m):
    ref = reference(line(0, ahead_m), (0.0, 0.0), (5.0, 0.0), LIMITS)
    assert ref.speed_m_s <= math.sqrt(2 * 3.0 * ahead_m) + 1e-9
    assert ref.speed_m_s < 5.0


def test_starts_from_rest_within_the_acceleration_limit():
    ref = reference(line(0, 20), (0.0, 0.0), (0.0, 0.0), LIMITS)
    # the least of the profile over the next REACTION_S (at 1 m/s at least), at the planned acceleration
    assert 0.5 < ref.speed_m_s <= math.sqrt(2 * 3.0 * ACCEL_SHARE * REACTION_S) + 1e-9


def test_a_sharp_corner_is_taken_at_the_speed_that_cuts_it_by_at_most_the_allowance():
    corner = line(0, 10) + [(10.0, 0.5 * k) for k in range(1, 21)]
    profile = SpeedProfile(corner, LIMITS)
    r = CORNER_CUT_M / (1 / math.cos(math.radians(45)) - 1)  # the arc that rounds 90 degrees cutting c
    a = 3.0 * ACCEL_SHARE  # the profile leaves the rest of max_acceleration to the autopilot's own tracking
    at_corner = profile.v[20]
    assert at_corner == pytest.approx(math.sqrt(a * r), rel=0.02)
    # approaching it, never faster than what still brakes to the corner speed
    for k in range(20):
        d = 10.0 - corner[k][0]
        assert profile.v[k] <= math.sqrt(at_corner**2 + 2 * a * d) + 1e-9
    assert max(profile.v) == pytest.approx(5.0)


def test_off_the_path_the_feed_forward_steers_back_to_it_and_slows():
    on = reference(line(0, 20), (2.0, 0.0), (5.0, 0.0), LIMITS, last_speed_m_s=5.0)
    off = reference(line(0, 20), (2.0, 1.0), (5.0, 0.0), LIMITS, last_speed_m_s=5.0)  # 1 m to the left (east)
    assert on.velocity[1] == pytest.approx(0.0) and off.velocity[1] < -1.0  # back toward the path (west)
    assert off.speed_m_s == pytest.approx(0.5 * on.speed_m_s)  # halfway to OFF_PATH_M: half the speed


def test_position_only_targets_lead_by_speed_over_gain_and_carry_no_velocity():
    ff = reference(line(0, 20), (0.0, 0.0), (5.0, 0.0), LIMITS, feed_forward=True)
    pos = reference(line(0, 20), (0.0, 0.0), (5.0, 0.0), LIMITS, feed_forward=False)
    assert pos.velocity == (0.0, 0.0)
    assert pos.position[0] == pytest.approx(5.0)  # 5 m/s / k_p 1
    assert ff.position[0] < 0.5  # with the feed-forward the target sits just ahead


def test_min_time_of_a_straight_leg_is_accelerate_cruise_brake():
    assert min_time_s([(0.0, 0.0), (100.0, 0.0)], LIMITS) == pytest.approx(100 / 5 + 5 / 3, rel=1e-3)


def test_a_leg_takes_at_least_its_climb_at_the_vertical_speed_limit():
    path = [(0.0, 0.0), (40.0, 0.0), (120.0, 0.0), (160.0, 0.0)]
    level = min_time_s(path, LIMITS)
    assert min_time_s(path, LIMITS, legs=[(1, 0.0), (2, 0.0), (3, 0.0)]) == pytest.approx(level)
    # the legs' horizontal times (one profile, no stop at the waypoints: cruising through them)
    first = min_time_s(path, LIMITS, legs=[(1, 0.0), (3, 1000.0)]) - 1000.0
    assert first == pytest.approx(40 / 5 + 5 / 6, rel=1e-2)  # accelerate from rest, then cruise to x = 40
    # a 20 m descent at 1.5 m/s (13.3 s) on the last leg, longer than its 8.8 s flown level: that leg takes 13.3 s
    last = min_time_s(path, LIMITS, legs=[(2, 0.0), (3, 0.0)]) - min_time_s(path, LIMITS, legs=[(2, 0.0), (3, 13.3)])
    assert last == pytest.approx(40 / 5 + 5 / 6 - 13.3, rel=1e-2)
    # climbs quicker than their legs are flown level change nothing (the second leg here runs 40 -> 160 m)
    assert min_time_s(path, LIMITS, legs=[(1, 1.0), (3, 20 / 1.5)]) == pytest.approx(level)


WALL_BESIDE = {"name": "wall-beside", "start": [0, 0], "waypoints": [[80, 0]],
               "world": {"bounds": [[-10, -20], [90, 20]],
                         "obstacles": [{"type": "box", "min": [5, 2.6], "max": [75, 3.6], "known": True}]}}


def test_a_wall_beside_the_path_does_not_slow_the_vehicle():
    m = parse_mission(WALL_BESIDE)  # 2.6 m from the line: outside the 1.85 m the memory inflates it by
    p = Planner(m, known_map=True, lookahead_m=m.planner.lookahead)
    out = None
    for k in range(5):
        out = p.step(0.1 * k, (30.0, 0.0))
    assert geometry.path_length(out.path) >= p.horizon - 1e-9
    assert reference(out.path, (30.0, 0.0), (5.0, 0.0), LIMITS).speed_m_s == pytest.approx(5.0)


def fly_closed_loop(m, flavour: str, seconds: float = 150.0, setpoint_hz: float = 30.0, sensing: bool = True):
    """Planner + profile against the sim's calibrated vehicle model of one autopilot, no sockets:
    (track, speeds, reached). Readings at a third of the setpoint rate, as the sim's 10 Hz sensor."""
    v = Autopilot(m, flavour).vehicle
    v.north_m, v.east_m, v.down_m = m.start[0], m.start[1], -m.altitude
    v.controller.reset(v)
    planner = Planner(m, known_map=not sensing, lookahead_m=m.planner.lookahead, acceptance_m=0.5)
    limits = Limits(m.vehicle.max_speed, m.vehicle.max_acceleration)
    track, speeds, profile, last = [], [], None, None
    for k in range(int(seconds * setpoint_hz)):
        pos = (v.north_m, v.east_m)
        if k % 3 == 0:
            scan = geometry.cast_scan(m.shapes(), pos, 0.0, m.sensor.sectors, m.sensor.range, m.sensor.min_range) \
                if sensing else None
            out = planner.step(k / setpoint_hz, pos, 0.0, scan)
            profile = SpeedProfile(out.path, limits, stops=out.stops)
            if planner.done and math.dist(pos, m.waypoints[-1]) <= 0.5:
                return track, speeds, True
        ref = profile.reference(pos, (v.vn, v.ve), True, last, TRACKING_LAG_S[flavour])
        last = ref.speed_m_s
        cmd = Command((ref.position[0], ref.position[1], -m.altitude), (ref.velocity[0], ref.velocity[1], 0.0))
        for _ in range(int(400 / setpoint_hz)):
            v.step(1.0 / 400, cmd)
        track.append((v.north_m, v.east_m))
        speeds.append(math.hypot(v.vn, v.ve))
    return track, speeds, False


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("name", ["paper-fig6", "concave-trap"])
def test_missions_keep_half_the_margin_against_each_autopilots_calibrated_controller(name, flavour):
    # PX4 overshoots a 90-degree feed-forward turn at 5 m/s by 2 m, ArduPilot by 12 m (docs/calibration.md):
    # the profile's corner speeds, braking with lag and pursuit of the path keep the vehicle out of the margin
    m = load_mission(MISSIONS / f"{name}.json")
    track, speeds, reached = fly_closed_loop(m, flavour)
    assert reached
    assert geometry.min_clearance(m.shapes(), track) >= m.vehicle.radius + m.planner.safety_margin / 2
    assert max(speeds) <= m.vehicle.max_speed * 1.1  # the command never asks for more than max_speed
    mean = geometry.path_length(track) / (len(track) / 30.0)
    # the lead-distance target flew these at 2.5 (paper-fig6) and 1.7 (concave-trap) m/s on average
    # (docs/bench-flights-before-after.md); the profile at 2.5-3.7 against these controllers
    assert mean >= 2.4


def test_a_vehicle_held_back_by_late_setpoints_is_not_asked_for_ever_less():
    # the vehicle was slowed to 3 m/s (a late target behind it pulled it back); the last command was 5 m/s
    held = reference(line(0, 20), (0.0, 0.0), (3.0, 0.0), LIMITS, last_speed_m_s=5.0)
    fresh = reference(line(0, 20), (0.0, 0.0), (3.0, 0.0), LIMITS)
    assert held.speed_m_s == pytest.approx(5.0) and fresh.speed_m_s < 4.8
    # a vehicle that does not move at all (blocked) is asked for at most 2 m/s more than it flies
    blocked = reference(line(0, 20), (0.0, 0.0), (0.0, 0.0), LIMITS, last_speed_m_s=5.0)
    a = 3.0 * ACCEL_SHARE
    assert blocked.speed_m_s <= math.sqrt(2.0**2 + 2 * a * 2.0 * REACTION_S) + 1e-9
