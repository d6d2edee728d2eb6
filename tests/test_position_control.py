"""Per-flavour position control (sim/position_control.py), against what the real SITL builds did.

The reference numbers are the ones tools/calibrate_sitl.py measured on PX4 SIH and ArduCopter SITL
(docs/calibration.md, two runs); the tolerances cover the scatter between those runs and the sim's residual. Pure:
the vehicle is stepped in simulated time at 400 Hz with setpoints held for 50 ms (a 20 Hz stream).
Frame: local NED, metres, m/s, radians.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from companion.sim.autopilot import Autopilot
from companion.sim.position_control import constrain_xy, sqrt_controller
from companion.sim.vehicle import Command
from companion.world.mission import parse_mission

DT = 1 / 400
# The SITL builds' own defaults (the sim's defaults follow the mission's vehicle instead).
SITL = {"px4": {"MPC_XY_VEL_MAX": 12.0, "MPC_ACC_HOR_MAX": 5.0},
        "ardupilot": {"WPNAV_SPEED": 1000, "WPNAV_ACCEL": 250}}

Setpoint = Callable[[float], Command]


def vehicle(flavour: str, **params: float):
    ap = Autopilot(parse_mission({"name": "t", "start": [0, 0], "waypoints": [[10, 0]], "altitude": 5.0,
                                  "world": {"bounds": [[-100, -100], [100, 100]], "obstacles": []}}),
                   flavour, params={**SITL[flavour], **params})
    v = ap.vehicle
    v.down_m = -5.0
    return v


def fly(v, setpoint: Setpoint, duration_s: float) -> list[tuple[float, float, float, float, float, float]]:
    """(t, north, east, vn, ve, yaw) at each step; the setpoint is sampled every 50 ms."""
    rows, cmd = [], setpoint(0.0)
    for k in range(round(duration_s / DT)):
        t = k * DT
        if k % 20 == 0:
            cmd = setpoint(t)
        v.step(DT, cmd)
        rows.append((t + DT, v.north_m, v.east_m, v.vn, v.ve, v.yaw_rad))
    return rows


def l_path(feed_forward: bool) -> Setpoint:
    """A target moving at 5 m/s along an L: 20 m north, 20 m east, then still (the calibration's turn)."""
    def at(t: float) -> Command:
        s = min(5.0 * t, 40.0)
        pos, vel = ((s, 0.0), (5.0, 0.0)) if s < 20.0 else ((20.0, s - 20.0), (0.0, 5.0)) if s < 40.0 else (
            (20.0, 20.0), (0.0, 0.0))
        return Command((pos[0], pos[1], -5.0), (*vel, 0.0) if feed_forward else (0.0, 0.0, 0.0))
    return at


def brake(t: float) -> Command:
    """A position + velocity target moving north at 5 m/s for 25 m that stops dead."""
    s = min(5.0 * t, 25.0)
    return Command((s, 0.0, -5.0), (5.0 if s < 25.0 else 0.0, 0.0, 0.0))


def turn_overshoot(rows) -> float:
    return max(r[1] for r in rows) - 20.0  # past the corner's line


def leg_lag(rows) -> float:
    """Mean distance behind the target on the first leg, t 2-4 s."""
    leg = [5.0 * r[0] - r[1] for r in rows if 2.0 <= r[0] <= 4.0]
    return sum(leg) / len(leg)


# ---- the shapes, as the real autopilots flew them -------------------------------------------------------

def test_px4_overshoots_a_sharp_turn_with_feed_forward_by_what_its_sitl_does() -> None:
    # PX4 SIH: 1.95 and 2.05 m past the corner (two runs); the sim: 2.1 m
    assert 1.5 < turn_overshoot(fly(vehicle("px4"), l_path(True), 12.0)) < 2.6


def test_px4_overshoots_a_position_only_turn_more_than_ardupilot() -> None:
    px4 = turn_overshoot(fly(vehicle("px4"), l_path(False), 14.0))
    ardupilot = turn_overshoot(fly(vehicle("ardupilot"), l_path(False), 14.0))
    assert px4 > ardupilot + 0.4  # SITL: PX4 0.86-1.16 m, ArduPilot 0.17 m
    assert 0.5 < px4 < 1.4
    assert 0.0 <= ardupilot < 0.5


def test_ardupilot_carries_a_feed_forward_turn_far_past_the_corner() -> None:
    # ArduPilot shapes a desired state that moves on with the target's velocity and can only brake at
    # WPNAV_ACCEL: the SITL went 12.35-12.37 m past the corner and came back (PX4: 2 m).
    assert 10.5 < turn_overshoot(fly(vehicle("ardupilot"), l_path(True), 16.0)) < 14.0


@pytest.mark.parametrize(("flavour", "low", "high"), [("px4", 1.6, 2.8), ("ardupilot", 7.3, 9.8)])
def test_braking_past_a_target_that_stops_dead(flavour: str, low: float, high: float) -> None:
    # SITL: PX4 2.0-2.2 m past the stop point (its offboard loop has no acceleration limit but the tilt),
    # ArduPilot 8.65 m (jerk-limited to WPNAV_ACCEL = 2.5 m/s^2)
    rows = fly(vehicle(flavour), brake, 14.0)
    assert low < max(r[1] for r in rows) - 25.0 < high
    assert abs(rows[-1][1] - 25.0) < 0.3  # and it comes back to it


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_a_feed_forward_target_is_tracked_with_less_lag_than_position_only(flavour: str) -> None:
    pos_only, pos_vel = leg_lag(fly(vehicle(flavour), l_path(False), 4.0)), leg_lag(fly(vehicle(flavour),
                                                                                         l_path(True), 4.0))
    assert pos_vel < pos_only - 1.5  # SITL PX4: 2.2-2.5 vs 6.9-7.3 m; ArduPilot: 5.7 vs 8.5 m
    if flavour == "px4":
        assert pos_only > 5.0 / 0.95  # at least v / MPC_XY_P: the integrator still builds against the drag


def test_a_20_m_step_matches_the_sitl_rise_time() -> None:
    def step(t: float) -> Command:
        return Command((20.0, 0.0, -5.0))

    for flavour, t90, tol in (("px4", 3.65, 0.4), ("ardupilot", 5.2, 0.2)):  # SITL: PX4 3.4 and 3.9 s, AP 5.2 s
        rows = fly(vehicle(flavour), step, 8.0)
        assert next(r[0] for r in rows if r[1] >= 18.0) == pytest.approx(t90, abs=tol), flavour


# ---- yaw ----------------------------------------------------------------------------------------------

def nose_off_path_deg(rows) -> float:
    """Mean |nose - course| while faster than 2 m/s (0: the nose along the path)."""
    errs = [abs(math.degrees(math.remainder(r[5] - math.atan2(r[4], r[3]), math.tau)))
            for r in rows if math.hypot(r[3], r[4]) > 2.0]
    return sum(errs) / len(errs)


def test_ardupilot_turns_its_nose_along_the_path_when_yaw_is_ignored_and_px4_keeps_it() -> None:
    ardupilot = fly(vehicle("ardupilot"), l_path(True), 16.0)
    assert all(abs(r[5]) < math.radians(10) for r in ardupilot if 2.0 <= r[0] <= 4.0)  # first leg: north
    assert nose_off_path_deg(ardupilot) < 15.0  # SITL: 10 degrees
    # it turns with the path, not at once: the nose passes 45 degrees about when the course does
    nose_45 = next(r[0] for r in ardupilot if r[5] > math.radians(45))
    course_45 = next(r[0] for r in ardupilot if r[0] > 4.0 and math.atan2(r[4], r[3]) > math.radians(45))
    assert abs(nose_45 - course_45) < 0.5  # SITL: -0.05 s
    px4 = vehicle("px4")
    fly(px4, l_path(True), 16.0)
    assert px4.yaw_rad == 0.0  # PositionControl: a NaN yaw is the current yaw


def test_ardupilot_keeps_its_nose_with_wp_yaw_behavior_0_or_a_given_yaw() -> None:
    v = vehicle("ardupilot", WP_YAW_BEHAVIOR=0)
    fly(v, l_path(True), 7.0)
    assert v.yaw_rad == 0.0
    v = vehicle("ardupilot")
    fly(v, lambda t: Command((0.0, 20.0, -5.0), yaw_rad=math.radians(30)), 6.0)
    assert math.degrees(v.yaw_rad) == pytest.approx(30.0, abs=0.5)


# ---- limits and hold ------------------------------------------------------------------------------------

def test_speed_stays_within_the_limit() -> None:
    # the sim's own default: the mission's vehicle.max_speed (5 m/s) as MPC_XY_VEL_MAX / WPNAV_SPEED
    def far(t: float) -> Command:
        return Command((60.0, 0.0, -5.0))

    def fast(t: float) -> Command:  # a feed-forward above the limit
        return Command((min(8.0 * t, 60.0), 0.0, -5.0), (8.0 if t < 7.5 else 0.0, 0.0, 0.0))

    def peak(flavour: str, sp: Setpoint, **limit: float) -> float:
        return max(math.hypot(r[3], r[4]) for r in fly(vehicle(flavour, **limit), sp, 15.0))

    # PX4 clips the whole velocity setpoint (constrainXY); the airframe's lag passes it by a few per cent
    assert peak("px4", far, MPC_XY_VEL_MAX=5.0) <= 5.0 * 1.04
    assert peak("px4", fast, MPC_XY_VEL_MAX=5.0) <= 5.0 * 1.04
    assert peak("ardupilot", far, WPNAV_SPEED=500) <= 5.0 * 1.04
    # ArduPilot GUIDED limits the position correction only, not the feed-forward on top of it
    # (input_pos_vel_accel_NE_cm(..., limit_output=false)): a client must keep its feed-forward in bounds
    assert 8.0 < peak("ardupilot", fast, WPNAV_SPEED=500) <= (8.0 + 5.0) * 1.04


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_hold_converges_from_a_push(flavour: str) -> None:
    v = vehicle(flavour)
    v.north_m, v.east_m, v.vn, v.ve = 1.0, -0.5, 1.0, 0.5  # off the hold point and drifting
    rows = fly(v, lambda t: Command((0.0, 0.0, -5.0)), 12.0)
    assert math.hypot(rows[-1][1], rows[-1][2]) < 0.05
    assert math.hypot(rows[-1][3], rows[-1][4]) < 0.05


# ---- the building blocks --------------------------------------------------------------------------------

def test_constrain_xy_gives_the_position_part_priority_over_the_feed_forward() -> None:
    assert constrain_xy((3.0, 0.0), (0.0, 3.0), 12.0) == (3.0, 3.0)  # within the limit: the sum
    assert constrain_xy((13.0, 0.0), (0.0, 3.0), 12.0) == pytest.approx((12.0, 0.0))  # position alone too long
    v = constrain_xy((4.0, 0.0), (0.0, 20.0), 5.0)  # the feed-forward is cut to fit
    assert v[0] == pytest.approx(4.0) and math.hypot(*v) == pytest.approx(5.0)


def test_sqrt_controller_is_linear_near_the_target_and_brakes_within_the_acceleration_further_out() -> None:
    p, a = 1.0, 2.5
    assert sqrt_controller(1.0, p, a) == pytest.approx(1.0)  # within a / p^2 = 2.5 m: p * error
    assert sqrt_controller(20.0, p, a) == pytest.approx(math.sqrt(2 * a * (20.0 - 1.25)))
    linear = a / p ** 2  # continuous at the joint
    assert sqrt_controller(linear + 1e-9, p, a) == pytest.approx(sqrt_controller(linear, p, a))
    assert sqrt_controller(-20.0, p, a) == -sqrt_controller(20.0, p, a)


def test_a_position_velocity_setpoint_3520_carries_its_feed_forward_through_mavlink() -> None:
    """SET_POSITION_TARGET_LOCAL_NED with type_mask 3520 (position + velocity, yaw ignored) against 3576
    (position only): the same target moving north at 5 m/s, flown through the Autopilot's message handling."""
    from tests.test_sim_core import flying, offboard, setpoint  # noqa: PLC0415

    lag = {}
    for mask, vel in ((3576, 0.0), (3520, 5.0)):
        ap = flying("px4", alt=5.0)
        offboard(ap, 0.0, 0.0, -5.0)
        t0 = ap.t_s
        for k in range(60):  # 3 s at 20 Hz
            ap.step(t0 + k * 0.05)
            setpoint(ap, 5.0 * k * 0.05, 0.0, -5.0, mask=mask, vel=(vel, 0.0, 0.0))
        ap.step(t0 + 3.0)
        lag[mask] = 5.0 * 2.95 - ap.vehicle.north_m
        assert ap.vehicle.yaw_rad == pytest.approx(0.0, abs=1e-9)  # yaw ignored: PX4 holds it
    assert lag[3520] < lag[3576] - 2.0


def test_a_param_set_of_a_gain_or_limit_reaches_the_controller_and_others_leave_it_alone() -> None:
    from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: PLC0415

    from tests.test_sim_core import GCS, src  # noqa: PLC0415

    ap = Autopilot(parse_mission({"name": "t", "start": [0, 0], "waypoints": [[10, 0]],
                                  "world": {"bounds": [[-100, -100], [100, 100]], "obstacles": []}}), "ardupilot")
    before = ap.vehicle.controller
    ap.handle(src(M.MAVLink_param_set_message(1, 1, b"LAND_SPEED", 60, M.MAV_PARAM_TYPE_INT16), GCS))
    assert ap.vehicle.controller is before  # not a controller parameter: its state is kept
    ap.handle(src(M.MAVLink_param_set_message(1, 1, b"WPNAV_ACCEL", 400, M.MAV_PARAM_TYPE_REAL32), GCS))
    assert ap.vehicle.controller.accel_m_s2 == pytest.approx(4.0)
