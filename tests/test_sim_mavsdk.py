"""MAVSDK 4.x flies the sim over loopback UDP, both flavours: discover, arm, take off, offboard
20 m, hold within 0.3 m, land, disarm. Simulated time runs SPEEDUP times faster than the wall."""

from __future__ import annotations

import asyncio
import math

import mavsdk.logging
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

from companion.sim.shell import SimShell
from companion.world.mission import parse_mission
from tests.conftest import free_port

mavsdk.logging.log_subscribe(lambda *a: True)  # MAVSDK prints its own log to stdout otherwise
SPEEDUP = 8.0  # MAVSDK's 20 Hz wall-clock resend = a setpoint every 0.4 s simulated, under COM_OF_LOSS_T
ALT = 5.0


def open_field():
    return parse_mission({"name": "open field", "start": [10, 20], "waypoints": [[30, 20]], "altitude": ALT,
                          "world": {"bounds": [[0, 0], [100, 100]]}})


async def first(gen, predicate, timeout_s: float = 20.0):
    """The first item of a MAVSDK subscription that satisfies predicate (wall-clock timeout)."""
    async def scan():
        async for item in gen:
            if predicate(item):
                return item
    return await asyncio.wait_for(scan(), timeout_s)


async def poll(getter, predicate, timeout_s: float = 20.0):
    """Poll a MAVSDK cached value until predicate holds (wall-clock timeout)."""
    async def scan():
        while not predicate(value := await getter()):
            await asyncio.sleep(0.05)
        return value
    return await asyncio.wait_for(scan(), timeout_s)


async def retry_arm(action: ActionAsync, tries: int = 20) -> None:
    for _ in range(tries):  # the sim, like the real ones, refuses until its pre-arm delay passed
        try:
            await action.arm()
            return
        except ActionError as err:
            last = err
            await asyncio.sleep(0.2)
    raise AssertionError(f"arming refused throughout: {last.result.name}")


@pytest.mark.flight
@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_mavsdk_flies_offboard_leg(flavour: str) -> None:
    port = free_port()
    sim = await SimShell.start(open_field(), flavour, out=[f"udpout:127.0.0.1:{port}"], speedup=SPEEDUP,
                               arm_delay_s=1.0)
    try:
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        async with Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await m.first_autopilot(10.0)
            assert system is not None
            tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            if flavour == "ardupilot":  # ArduPilot streams nothing until asked
                await tel.set_rate_position_velocity_ned(20.0)
                await tel.set_rate_position(10.0)
            home = await poll(tel.home, lambda h: math.isfinite(h.latitude_deg))  # ArduPilot sends it once
            assert abs(home.latitude_deg - sim.autopilot.home[0]) < 1e-6
            pos = await first(tel.subscribe_position_velocity_ned(), lambda p: math.isfinite(p.position.north_m))
            assert abs(pos.position.north_m) < 0.01 and abs(pos.position.east_m) < 0.01  # spawn is the origin
            await action.set_takeoff_altitude(ALT)
            if flavour == "px4":
                assert sim.autopilot.params["MIS_TAKEOFF_ALT"] == ALT  # MAVSDK wrote the parameter
            await retry_arm(action)
            await first(tel.subscribe_armed(), lambda a: a)
            await action.takeoff()
            await first(tel.subscribe_position_velocity_ned(), lambda p: p.position.down_m < -ALT + 0.3)
            if flavour == "px4":
                await first(tel.subscribe_flight_mode(), lambda f: f == FlightMode.HOLD)

            # MAVSDK's own sequence: one setpoint, then start() (PX4 accepts it, as the notes say).
            await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -ALT, 0.0))
            await offboard.start()
            await first(tel.subscribe_flight_mode(), lambda f: f == FlightMode.OFFBOARD)
            await offboard.set_position_ned(PositionNedYaw(20.0, 0.0, -ALT, 0.0))

            def err(p) -> float:
                return math.dist((p.position.north_m, p.position.east_m, p.position.down_m), (20.0, 0.0, -ALT))
            await first(tel.subscribe_position_velocity_ned(), lambda p: err(p) < 0.3, 30.0)
            t_end = sim.t_s + 3.0  # 3 s of simulated time: it overshoots as the real autopilots do, then settles
            worst = 0.0
            async for p in tel.subscribe_position_velocity_ned():
                worst = max(worst, err(p))
                if sim.t_s >= t_end:
                    break
            # the real SITLs overshoot this step by 0.93 m (PX4 SIH, MPC_XY_VEL_MAX 5) and 0.55 m (ArduCopter),
            # docs/calibration.md; the sim by 1.0 and 0.6
            assert worst < 1.5
            await first(tel.subscribe_position_velocity_ned(), lambda p: err(p) < 0.3, 15.0)

            await action.land()
            await first(tel.subscribe_armed(), lambda a: not a, 30.0)
            assert sim.autopilot.vehicle.on_ground
    finally:
        await sim.stop()
    phases = [c.to_phase for c in sim.truth.mode_changes if c.from_phase != c.to_phase]
    after_takeoff = "hold" if flavour == "px4" else "offboard"
    assert phases == ["armed", "takeoff", after_takeoff, *(["offboard"] if flavour == "px4" else []),
                      "land", "landed", "disarmed"]
    assert sim.truth.collisions == []
