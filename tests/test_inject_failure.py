"""MAV_CMD_INJECT_FAILURE in the sim's pure core (sim/faults.py Injected): PX4's answers, and each accepted
fault showing in what the sim sends, until FAILURE_TYPE_OK ends it (vehicle time, no sockets); then one loopback
flight with the fault injected mid-flight over MAVLink."""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.commands.builtin import vehicle_link
from companion.flight.shell import Flight
from companion.flight.vocabulary import Phase
from companion.sim.autopilot import Autopilot
from companion.sim.faults import DEAD_RECKON_S, FAILURE_TYPE_DRIFT, GPS_DRIFT_M_S, GPS_RESET_S, WRONG_DISTANCE_M
from companion.sim.shell import SimShell
from tests.conftest import free_port
from tests.test_fly import SPEEDUP, Run
from tests.test_sim_core import ack, cmd, flying, offboard, setpoint

GPS, DISTANCE, SIGNAL = (M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_UNIT_SENSOR_DISTANCE_SENSOR,
                         M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL)
OK, OFF, STUCK, GARBAGE, WRONG = (M.FAILURE_TYPE_OK, M.FAILURE_TYPE_OFF, M.FAILURE_TYPE_STUCK,
                                  M.FAILURE_TYPE_GARBAGE, M.FAILURE_TYPE_WRONG)
SUPPORTED = {GPS: {OK, OFF, STUCK, WRONG, FAILURE_TYPE_DRIFT}, DISTANCE: {OK, OFF, STUCK, WRONG}, SIGNAL: {OK, OFF}}
ALL_TYPES = [OK, OFF, STUCK, GARBAGE, WRONG, M.FAILURE_TYPE_SLOW, M.FAILURE_TYPE_DELAYED,
             M.FAILURE_TYPE_INTERMITTENT, FAILURE_TYPE_DRIFT]
WALL = [{"name": "wall", "type": "box", "min": [60, 30], "max": [62, 70]}]  # 10 m north of the start


def inject(ap: Autopilot, unit: int, kind: int) -> int:
    return ack(cmd(ap, M.MAV_CMD_INJECT_FAILURE, unit, kind, 0))


def enabled(**kw) -> Autopilot:
    ap = flying("px4", obstacles=WALL, **kw)
    ap.params.set("SYS_FAILURE_EN", 1)
    return ap


def sent(ap: Autopilot, seconds: float, kind: str) -> list:
    return [m for m in ap.step(ap.t_s + seconds) if m.get_type() == kind]


def readings(ap: Autopilot, seconds: float = 0.5) -> list[tuple[int, ...]]:
    return [tuple(m.distances) for m in sent(ap, seconds, "OBSTACLE_DISTANCE")]


def stream(ap: Autopilot, n: float, seconds: float) -> None:
    """Setpoints at 10 Hz to (n, 0, -10) in the estimate's frame, for seconds of vehicle time."""
    for _ in range(round(seconds * 10)):
        setpoint(ap, n, 0.0, -10.0)
        ap.step(ap.t_s + 0.1)


def local_north(ap: Autopilot, seconds: float = 0.2) -> float:
    return sent(ap, seconds, "LOCAL_POSITION_NED")[-1].x


# ---- the answers ----------------------------------------------------------------------------------------------

def test_px4_refuses_failure_injection_by_default_and_nothing_changes() -> None:
    ap = flying("px4", obstacles=WALL)
    assert ap.params["SYS_FAILURE_EN"] == 0  # PX4's default
    for unit in SUPPORTED:
        assert inject(ap, unit, OFF) == M.MAV_RESULT_DENIED
    assert readings(ap) and sent(ap, 0.2, "LOCAL_POSITION_NED")  # the sensor and the GPS go on
    assert ap.faults.injected.log == []


def test_ardupilot_does_not_implement_the_command() -> None:
    ap = flying("ardupilot", obstacles=WALL)
    assert inject(ap, DISTANCE, OFF) == M.MAV_RESULT_UNSUPPORTED
    assert ap.faults.sensor.injected == OK and ap.faults.injected.log == []


@pytest.mark.parametrize("unit", sorted(SUPPORTED))
def test_each_type_is_answered_as_px4_answers_it_and_an_unsupported_one_changes_nothing(unit: int) -> None:
    for kind in ALL_TYPES:
        ap = enabled()
        expected = M.MAV_RESULT_ACCEPTED if kind in SUPPORTED[unit] else M.MAV_RESULT_UNSUPPORTED
        assert inject(ap, unit, kind) == expected, (unit, kind)
        if expected == M.MAV_RESULT_UNSUPPORTED:
            inj = ap.faults.injected
            assert (inj.gps_off, inj.gps_stuck_t_s, inj.gps_wrong, inj.gps_drift_t_s, inj.mavlink_signal_off,
                    ap.faults.sensor.injected) == (False, None, False, None, False, OK)


def test_a_unit_the_sim_does_not_model_is_unsupported() -> None:
    ap = enabled()
    assert inject(ap, M.FAILURE_UNIT_SYSTEM_MOTOR, OFF) == M.MAV_RESULT_UNSUPPORTED
    assert inject(ap, M.FAILURE_UNIT_SENSOR_BARO, OFF) == M.MAV_RESULT_UNSUPPORTED


# ---- the distance sensor --------------------------------------------------------------------------------------

def test_distance_sensor_off_stops_the_readings_and_ok_brings_them_back() -> None:
    ap = enabled()
    assert readings(ap)
    assert inject(ap, DISTANCE, OFF) == M.MAV_RESULT_ACCEPTED
    assert readings(ap, 1.0) == []
    assert inject(ap, DISTANCE, OK) == M.MAV_RESULT_ACCEPTED
    assert readings(ap)


def test_distance_sensor_stuck_repeats_the_last_reading_while_the_wall_comes_closer() -> None:
    ap = enabled()
    offboard(ap, 2.0, 0.0, -10.0)
    stream(ap, 2.0, 3.0)
    before = readings(ap, 0.1)[-1]
    assert inject(ap, DISTANCE, STUCK) == M.MAV_RESULT_ACCEPTED
    stream(ap, 6.0, 4.0)  # 4 m closer to the wall
    assert set(readings(ap)) == {before}
    assert inject(ap, DISTANCE, OK) == M.MAV_RESULT_ACCEPTED
    assert min(readings(ap)[-1]) < min(before)  # nearer now, and seen again


def test_distance_sensor_wrong_reads_half_a_metre_in_every_sector() -> None:
    ap = enabled()
    assert inject(ap, DISTANCE, WRONG) == M.MAV_RESULT_ACCEPTED
    cm = round(max(WRONG_DISTANCE_M, ap.mission.sensor.min_range) * 100)
    assert {d for r in readings(ap) for d in r} == {cm}
    assert inject(ap, DISTANCE, OK) == M.MAV_RESULT_ACCEPTED
    assert {d for r in readings(ap) for d in r} != {cm}


# ---- the GPS ----------------------------------------------------------------------------------------------------

def test_gps_off_leaves_the_estimate_valid_while_ekf2_dead_reckons_then_stops_it_and_ok_restores_it() -> None:
    # PX4: no GPS sample; EKF2 dead-reckons EKF2_NOAID_TOUT (5 s), then its estimate is invalid and PX4's streams,
    # which send only a valid LOCAL_POSITION_NED, stop
    ap = enabled()
    assert inject(ap, GPS, OFF) == M.MAV_RESULT_ACCEPTED
    assert sent(ap, DEAD_RECKON_S - 0.5, "LOCAL_POSITION_NED")
    ap.step(ap.t_s + 0.6)
    assert sent(ap, 1.0, "LOCAL_POSITION_NED") == [] and sent(ap, 0.1, "GLOBAL_POSITION_INT") == []
    assert inject(ap, GPS, OK) == M.MAV_RESULT_ACCEPTED
    assert sent(ap, 0.2, "LOCAL_POSITION_NED")


@pytest.mark.parametrize("kind", [OFF, WRONG])
def test_px4_in_offboard_descends_once_its_estimate_is_invalid(kind) -> None:
    # offboardCheck.cpp: position offboard with an invalid local position is an offboard loss; its Hold needs a
    # position too, so PX4 falls back to Descend (a land on the altitude alone)
    ap = enabled()
    offboard(ap, 0.0, 0.0, -10.0)
    assert inject(ap, GPS, kind) == M.MAV_RESULT_ACCEPTED
    stream(ap, 0.0, DEAD_RECKON_S - 0.5)
    assert ap.phase == "offboard"
    stream(ap, 0.0, 1.0)  # setpoints still come: the estimate, not the link, is what is lost
    assert ap.phase == "land" and "position estimate lost" in ap.truth.mode_changes[-1].reason


def test_gps_stuck_holds_the_estimate_where_it_was_while_the_vehicle_flies_on() -> None:
    ap = enabled()
    assert inject(ap, GPS, STUCK) == M.MAV_RESULT_ACCEPTED
    held = local_north(ap)
    offboard(ap, 4.0, 0.0, -10.0)
    stream(ap, 4.0, 6.0)
    assert local_north(ap) == pytest.approx(held, abs=1e-6)
    assert ap.vehicle.north_m > held + 2.0  # the vehicle moved; its estimate did not
    assert inject(ap, GPS, OK) == M.MAV_RESULT_ACCEPTED
    assert local_north(ap) == pytest.approx(ap.vehicle.north_m, abs=1e-3)


def test_gps_drift_carries_the_estimate_north_at_its_rate_and_ok_ends_it() -> None:
    ap = enabled()
    assert inject(ap, GPS, FAILURE_TYPE_DRIFT) == M.MAV_RESULT_ACCEPTED
    t0 = ap.t_s
    ap.step(t0 + 10.0)
    drift = local_north(ap) - ap.vehicle.north_m
    assert drift == pytest.approx(GPS_DRIFT_M_S * (ap.t_s - t0), abs=0.05)
    assert inject(ap, GPS, OK) == M.MAV_RESULT_ACCEPTED
    assert local_north(ap) == pytest.approx(ap.vehicle.north_m, abs=1e-3)


def test_gps_wrong_is_rejected_by_ekf2_until_it_resets_to_it_a_degree_off() -> None:
    # every sample a degree off fails EKF2's innovation gate: it dead-reckons (valid for 5 s, then invalid) and after
    # reset_timeout_max (7 s) resets its states to the GPS: from then the estimate is a degree off, and valid
    ap = enabled()
    lat0 = sent(ap, 0.1, "GLOBAL_POSITION_INT")[-1].lat / 1e7
    assert inject(ap, GPS, WRONG) == M.MAV_RESULT_ACCEPTED
    assert sent(ap, 0.1, "GLOBAL_POSITION_INT")[-1].lat / 1e7 == pytest.approx(lat0, abs=1e-5)
    ap.step(ap.t_s + DEAD_RECKON_S)
    assert sent(ap, 1.0, "GLOBAL_POSITION_INT") == []
    ap.step(ap.t_s + GPS_RESET_S - DEAD_RECKON_S - 1.0)
    fix = sent(ap, 0.1, "GLOBAL_POSITION_INT")[-1]
    assert fix.lat / 1e7 - lat0 == pytest.approx(1.0, abs=0.01)
    assert math.isclose(fix.lon / 1e7 - ap.home[1], 1.0, abs_tol=0.02)
    assert inject(ap, GPS, OK) == M.MAV_RESULT_ACCEPTED
    assert sent(ap, 0.1, "GLOBAL_POSITION_INT")[-1].lat / 1e7 == pytest.approx(lat0, abs=1e-5)


# ---- the MAVLink signal -----------------------------------------------------------------------------------------

def test_mavlink_signal_off_stops_every_frame_but_its_ack_and_ok_brings_them_back() -> None:
    ap = enabled()
    out = cmd(ap, M.MAV_CMD_INJECT_FAILURE, SIGNAL, OFF, 0)
    assert [m.get_type() for m in out] == ["COMMAND_ACK"] and out[0].result == M.MAV_RESULT_ACCEPTED
    assert ap.step(ap.t_s + 3.0) == []  # no HEARTBEAT, no position, no readings
    assert ap.phase == "hold"  # the vehicle flies on as it was
    assert inject(ap, SIGNAL, OK) == M.MAV_RESULT_ACCEPTED
    assert sent(ap, 1.1, "HEARTBEAT") and readings(ap)


def test_a_fault_injected_before_ok_on_another_unit_stays() -> None:
    ap = enabled()
    assert inject(ap, DISTANCE, OFF) == M.MAV_RESULT_ACCEPTED
    assert inject(ap, GPS, OK) == M.MAV_RESULT_ACCEPTED  # OK ends the faults of its own unit only
    assert readings(ap) == []


def test_the_parameters_are_rounded_as_px4_rounds_them() -> None:
    ap = enabled()
    assert ack(cmd(ap, M.MAV_CMD_INJECT_FAILURE, DISTANCE - 0.4, OFF + 0.3, 0)) == M.MAV_RESULT_ACCEPTED
    assert readings(ap) == []


# ---- a loopback flight: the fault injected over MAVLink, as PX4's own tests inject it -------------------------

@pytest.mark.flight
async def test_distance_sensor_off_mid_flight_holds_the_companion_naming_the_lost_readings_until_ok(tmp_path):
    """A ground station's pymavlink link injects FAILURE_UNIT_SENSOR_DISTANCE_SENSOR OFF into the built-in sim
    while the companion flies paper-fig6 in lockstep; the companion holds, naming the stale readings, and flies
    on to the goal once FAILURE_TYPE_OK brings them back."""
    run = Run("paper-fig6", tmp_path)
    gcs_port = free_port()
    run.sim = await SimShell.start(run.mission, "px4", out=[f"udpout:127.0.0.1:{run.port}",
                                                              f"udpin:127.0.0.1:{gcs_port}"],
                                   speedup=SPEEDUP, arm_delay_s=1.0, lockstep=True, params={"SYS_FAILURE_EN": 1})
    run.flight = Flight(run.mission, replace(run.options, vehicle_link=lambda: vehicle_link(run.sim)))
    run.task = asyncio.create_task(run.flight.run())
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    try:
        async def send(kind: int) -> int:
            def exchange() -> int:
                gcs.mav.command_long_send(1, 1, M.MAV_CMD_INJECT_FAILURE, 0, DISTANCE, kind, 0, 0, 0, 0, 0)
                reply = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=10.0,
                                       condition=f"COMMAND_ACK.command == {M.MAV_CMD_INJECT_FAILURE}")
                assert reply is not None, "no COMMAND_ACK"
                return reply.result
            return await asyncio.to_thread(exchange)

        await run.wait_phase(Phase.FLYING)
        await run.sim.sleep(2.0)
        assert await send(OFF) == M.MAV_RESULT_ACCEPTED
        t_off = run.sim.t_s
        await run.wait_phase(Phase.HOLDING)
        assert run.sim.t_s - t_off < 1.5  # the staleness limit (0.5 s) and a position or two
        await run.sim.sleep(2.0)
        assert run.flight.machine.phase is Phase.HOLDING  # no readings, no progress
        assert await send(OK) == M.MAV_RESULT_ACCEPTED
        report = await run.end()
    finally:
        gcs.close()
    events = [text for _, text in run.flight.machine.record.events]
    assert any(text.startswith("obstacle readings stale") for text in events), events
    assert any("fresh again" in text for text in events)
    assert report.exit_code == 0 and report.reached and report.holds >= 1, report.reason
    assert run.sim.truth.collisions == [] and not report.collided
    assert [(unit, kind, result) for _, unit, kind, result in run.sim.autopilot.faults.injected.log] == [
        (DISTANCE, OFF, M.MAV_RESULT_ACCEPTED), (DISTANCE, OK, M.MAV_RESULT_ACCEPTED)]
    run.replay_check()


def test_drift_is_px4s_type_8_and_every_other_type_is_pymavlinks_own():
    """MAVLink's common.xml (pymavlink 2.4.50) ends FAILURE_TYPE at INTERMITTENT; PX4's VehicleCommand.msg adds DRIFT
    as 8. The sim's number must be PX4's, and must not be any type pymavlink names otherwise."""
    types = {v: k for k, v in vars(M).items() if k.startswith("FAILURE_TYPE_") and k != "FAILURE_TYPE_ENUM_END"}
    assert FAILURE_TYPE_DRIFT == 8 == M.FAILURE_TYPE_INTERMITTENT + 1
    assert types.get(FAILURE_TYPE_DRIFT, "FAILURE_TYPE_DRIFT") == "FAILURE_TYPE_DRIFT"
