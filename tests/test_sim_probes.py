"""Probes of issue 23 against a whole lockstep flight: what one hostile peer on a link of the sim's own can do.
Counted in vehicle time; the peer is a plain UDP socket, unsigned, as the probes were."""

from __future__ import annotations

import asyncio
import math
import socket

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.flight.shell import Flight
from companion.flight.vocabulary import Phase
from companion.link.codec import codec, encode
from companion.sim.shell import SimShell
from tests.conftest import free_port
from tests.test_fly import Run


@pytest.mark.flight
async def test_one_forged_setpoint_from_another_system_neither_stalls_lockstep_nor_ends_the_flight(tmp_path):
    # issue 23.5: one SET_POSITION_TARGET_LOCAL_NED from system 200 tagged 4294967295 made the sim run away from
    # the companion; PX4's offboard-loss failsafe fired and the flight ended HANDED-OVER, exit 1
    run = Run("paper-fig6", tmp_path)
    run.sim = await SimShell.start(run.mission, "px4", out=[f"udpout:127.0.0.1:{run.port}"], speedup=math.inf,
                                   arm_delay_s=1.0, lockstep=True)
    hostile = free_port()
    await run.sim.add_link(f"udpin:127.0.0.1:{hostile}")
    run.flight = Flight(run.mission, run.options)
    run.task = asyncio.create_task(run.flight.run())
    await run.wait_phase(Phase.FLYING)
    await run.sim.sleep(2.0)
    forged = encode(codec(200, 1), M.MAVLink_set_position_target_local_ned_message(
        4_294_967_295, 1, 1, M.MAV_FRAME_LOCAL_NED, 3576, 0, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.sendto(forged, ("127.0.0.1", hostile))
    report = await run.end()
    assert report.exit_code == 0 and report.reached and run.sim.truth.collisions == [], report.reason
    assert not any("offboard loss" in c.reason for c in run.sim.truth.mode_changes)
    # the sim still waited for the companion's answers: a setpoint for each 30 Hz position, in vehicle time
    assert report.setpoint_rate_hz >= 28.0 and report.max_setpoint_gap_s < 0.25
    assert run.sim.lockstep.refused >= 1 and run.sim.lockstep.answered_ms < 4_294_967_295


@pytest.mark.flight
async def test_ardupilot_stops_within_guid_timeout_when_the_companions_setpoints_stop(tmp_path):
    # issue 23.1: the companion killed in GUIDED, the vehicle flew its last feed-forward on for ever (5 m/s, into the
    # large box); ArduCopter zeroes the velocity target GUID_TIMEOUT (3 s) after the last one and stops
    run = await Run("paper-fig6", tmp_path, "ardupilot").start()
    try:
        await run.wait_phase(Phase.FLYING)
        await run.sim.sleep(4.0)
        run.flight._send_setpoint = lambda sp: None  # the companion lives on, but no setpoint leaves it any more
        ap = run.sim.autopilot
        timeout_s = ap.params["GUID_TIMEOUT"]
        await run.sim.wait_until(lambda a: a.t_s - a.last_setpoint_t_s > timeout_s + 10.0, timeout_sim_s=30.0)
        # it flew the last target on for GUID_TIMEOUT (at ~5 m/s), braked past where that left the target and came
        # back to it (as ArduCopter's shaper does: ~5 m to stop from 5 m/s at WPNAV_ACCEL 2.5 m/s^2), and holds
        assert ap.phase == "offboard" and math.hypot(ap.vehicle.vn, ap.vehicle.ve) < 0.05  # in GUIDED, stopped
        last = min(run.sim.truth.samples, key=lambda s: abs(s.t_s - ap.last_setpoint_t_s))
        assert math.dist((last.north_m, last.east_m), (ap.vehicle.north_m, ap.vehicle.east_m)) < 5.0 * timeout_s + 3.0
        here = ap.vehicle.position
        await run.sim.sleep(5.0)
        assert math.dist(here, ap.vehicle.position) < 0.1  # and stays there
        assert run.sim.truth.collisions == []
    finally:
        run.task.cancel()
        await asyncio.gather(run.task, return_exceptions=True)
        await run.sim.stop()
