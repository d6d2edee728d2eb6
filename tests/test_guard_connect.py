"""`companion guard --connect URL` end to end: a mission someone else uploaded and started, guarded.

The built-in sim is started here with two links: one for a ground station (this test: it uploads the mission
with our mission_link session, as `companion mission upload` does, and starts it as QGroundControl does: arm and
MISSION_START / AUTO), one for `companion guard`, run as its own process so that Ctrl-C is a real SIGINT. The
ground station acts on the lines the guard prints (waiting, taking over), so what happens is decided by the
flight, never by the wall clock. Every check is on the sim's ground truth, the exit code and the report."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.commands.builtin import anchored
from companion.commands.cli import main
from companion.commands.fly import guard_upload
from companion.commands.mission_link import MissionLink, session
from companion.flight.shell import FlyOptions
from companion.sim.shell import SimShell
from companion.world.load import load_mission
from tests.conftest import MISSIONS, ROOT, free_port

SPEEDUP = 20.0  # the sim's cap: in AUTO it runs free at it, under a takeover in lockstep with the guard
WAITING = "waiting for the vehicle to fly its mission"
TAKING_OVER = "taking over"


def command(link: MissionLink, cmd: int, *params: float) -> None:
    link.relay.send(link.relay.codec.command_long_encode(*link.vehicle, cmd, 0, *params, *(0,) * (7 - len(params))))


async def start_mission(link: MissionLink) -> None:
    """As a ground station starts a held mission: PX4's MISSION_START (Mission mode, and it arms); ArduPilot arms,
    then MISSION_START (AUTO, and its motors go: auto_armed)."""
    if not link.ardupilot:
        command(link, mav.MAV_CMD_MISSION_START, 0, 0)
        return
    while not link.relay.queue.empty():  # what it said before now
        link.relay.queue.get_nowait()
    command(link, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    while True:  # armed: its heartbeat says so
        _, msg, _ = await link.relay.queue.get()
        if hasattr(msg, "get_type") and msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == link.vehicle[0] \
                and msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
            break
    command(link, mav.MAV_CMD_MISSION_START, 0, 0)


async def guarded(flavour: str, tmp_path, act, *extra: str) -> tuple[int, str, dict | None, SimShell]:
    """long-wall.json uploaded and started by the ground station, guarded by `companion guard` in a process of its
    own; `act(line, link, proc)` runs on each line the guard prints (returning True when it has done its part).
    Returns the exit code, everything printed, the report and the sim."""
    mission = anchored(load_mission(MISSIONS / "long-wall.json"), flavour)
    guard_port, gcs_port = free_port(), free_port()
    sim = await SimShell.start(mission, flavour, out=[f"udpout:127.0.0.1:{guard_port}", f"udpout:127.0.0.1:{gcs_port}"],
                               speedup=SPEEDUP, arm_delay_s=1.0, lockstep=True)
    gcs, report = f"udpin://127.0.0.1:{gcs_port}", tmp_path / "report.json"
    printed: list[str] = []
    try:
        await guard_upload(str(MISSIONS / "long-wall.json"), mission, None, 15.0, quiet=True)(gcs, FlyOptions(url=gcs))
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "companion", "guard", "--connect", f"udpin://127.0.0.1:{guard_port}", "--lockstep",
            "--report", str(report), "--log", str(tmp_path / "guard.tlog"), "--connect-timeout", "30", *extra,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=tmp_path, env=env)

        async def station(link: MissionLink) -> None:
            done = False
            while line := (await proc.stdout.readline()).decode():
                printed.append(line)
                link.heartbeat.due(asyncio.get_running_loop().time())
                if not done:
                    done = await act(line, link, proc)
            await proc.wait()

        await session(gcs, None, 15.0, 1.5, station)
        code = await asyncio.wait_for(proc.wait(), 60.0)
    finally:
        await sim.stop()
    return code, "".join(printed), json.loads(report.read_text()) if report.exists() else None, sim


async def until_px4_offboard(link: MissionLink) -> None:
    """Until the ground station hears a HEARTBEAT in PX4's OFFBOARD (custom main mode 6), 10 wall seconds at most."""
    while True:
        _, msg, _ = await asyncio.wait_for(link.relay.queue.get(), 10.0)
        if hasattr(msg, "get_type") and msg.get_type() == "HEARTBEAT" and (msg.custom_mode >> 16) & 0xFF == 6:
            return


async def start_when_waiting(line: str, link: MissionLink, proc) -> bool:
    if WAITING in line:
        await start_mission(link)
        return True
    return False


@pytest.mark.flight
@pytest.mark.parametrize("flavour", ["px4", pytest.param("ardupilot", marks=pytest.mark.slow)])
async def test_guard_connect_guards_a_mission_a_ground_station_started_round_the_wall_to_its_end(flavour, tmp_path):
    code, out, r, sim = await guarded(flavour, tmp_path, start_when_waiting)
    assert code == 0, out
    assert r["ending"] == "finished" and not r["collided"], out
    assert sim.truth.collisions == []  # the sim's own contact check: AUTO alone flies into the wall (test_guard_flight)
    # the wall is on no list the vehicle holds (the report's clearance is to its fence): the sim's is to the wall
    assert sim.truth.min_clearance_m >= 0.5  # (the planner keeps 1 m of margin: 1.02 m measured, docs/flying.md)
    first = 1 if flavour == "ardupilot" else 0
    assert r["guard"]["items_reached"] == [first, first + 1, first + 2]  # take-off, the waypoint, the land
    takeovers = r["guard"]["takeovers"]
    assert len(takeovers) >= 1 and takeovers[0]["handed_back_to"] == first + 1
    assert r["guard"]["under_companion_s"] > 0 and r["guard"]["in_mission_s"] > 0
    assert r["setpoint_rate_hz"] >= 15.0  # over the time under the companion: the stream's own rate
    assert f"Hz over the {r['guard']['under_companion_s']:.1f} s under the companion" in out
    assert sim.autopilot.phase == "disarmed"  # the mission's own land
    # the companion never armed, uploaded or started anything: what it sent was modes, the item and setpoints
    assert "downloaded from system 1" in out and WAITING in out and "arming" not in out
    assert main(["replay", str(tmp_path / "guard.tlog"), "--check"]) == 0


@pytest.mark.flight
async def test_a_pilot_mode_change_during_a_takeover_ends_the_guard_handed_over(tmp_path):
    async def act(line: str, link: MissionLink, proc) -> bool:
        if WAITING in line:
            await start_mission(link)
        elif TAKING_OVER in line:
            # the pilot acts once the takeover's OFFBOARD has landed; a Hold that crosses the switch, landing
            # before it: tests/test_guard.py (here the switch lands first unless the machine is loaded)
            await until_px4_offboard(link)
            command(link, mav.MAV_CMD_DO_SET_MODE, 1, 4, 3)  # the pilot: PX4's Hold (AUTO.LOITER)
            return True
        return False

    code, out, r, sim = await guarded("px4", tmp_path, act)
    assert code == 1 and r["ending"] == "handed-over", out
    assert "which the companion did not ask for" in r["reason"] and "guard stopped" in r["vehicle_state"]
    assert sim.autopilot.mode == "hold" and sim.truth.collisions == []


@pytest.mark.flight
async def test_ctrl_c_during_a_takeover_holds_while_the_wall_still_blocks_and_exits_130(tmp_path):
    async def act(line: str, link: MissionLink, proc) -> bool:
        if WAITING in line:
            await start_mission(link)
        elif TAKING_OVER in line:
            proc.send_signal(signal.SIGINT)
            return True
        return False

    code, out, r, sim = await guarded("px4", tmp_path, act)
    assert code == 130 and r["ending"] == "interrupted", out
    # the wall is on no list the vehicle holds: what blocks is what the sensor found of it
    assert "holding under the autopilot's hold" in r["vehicle_state"] and "an obstacle sensed at" in r["vehicle_state"]
    assert sim.autopilot.mode == "hold" and sim.truth.collisions == []
    assert len(r["guard"]["takeovers"]) == 1 and r["guard"]["takeovers"][0]["handed_back_to"] is None


def test_guard_without_a_url_says_there_is_no_built_in_sim_to_guard_in_one_line(capsys):
    assert main(["guard", "--no-log"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no built-in sim to guard" in err and "fly MISSION --guard" in err


async def test_a_vehicle_that_holds_no_mission_is_refused_in_one_line_before_anything_is_sent(tmp_path, capsys):
    mission = anchored(load_mission(MISSIONS / "long-wall.json"), "px4")
    port = free_port()
    sim = await SimShell.start(mission, "px4", out=[f"udpout:127.0.0.1:{port}"], speedup=SPEEDUP)
    try:
        code = await asyncio.to_thread(main, ["guard", "--connect", f"udpin://127.0.0.1:{port}", "--no-log"])
    finally:
        await sim.stop()
    err = capsys.readouterr().err
    assert code == 2 and "holds no mission: upload one first" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert sim.autopilot.phase == "disarmed"


async def test_guard_reads_how_an_ardupilot_resumes_and_the_seq_its_mission_begins_at():
    from companion.commands.guard import find

    mission = anchored(load_mission(MISSIONS / "long-wall.json"), "ardupilot")
    port = free_port()
    url = f"udpin://127.0.0.1:{port}"
    sim = await SimShell.start(mission, "ardupilot", out=[f"udpout:127.0.0.1:{port}"], speedup=SPEEDUP,
                               params={"MIS_RESTART": 1, "WPNAV_SPEED": 750})
    try:
        await guard_upload(str(MISSIONS / "long-wall.json"), mission, None, 15.0, quiet=True)(url, FlyOptions(url=url))
        found = await session(url, None, 15.0, 1.5, find)
    finally:
        await sim.stop()
    assert found.first_seq == 1 and [it.path for it in found.held.lists.mission] == ["seq 1", "seq 2", "seq 3"]
    assert found.speed_m_s == pytest.approx(7.5)  # WPNAV_SPEED 750 cm/s
    (warning,) = found.warnings
    assert "has MIS_RESTART 1: each hand-back starts its mission again at item 1" in warning
