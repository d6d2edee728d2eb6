"""`companion fly MISSION --guard` end to end: the built-in sim flies the uploaded mission in AUTO / Mission mode, the
companion guards it over loopback UDP and takes over only where the leg ahead is blocked. Every check is on the
sim's ground truth and the report, in vehicle time. The control, the same leg flown in AUTO unguarded into the
wall, is tests/test_sim_auto.py's (socket-free): here the guard must turn it into a flight with no contact."""

from __future__ import annotations

import asyncio
import json
import math
import re

import pytest

from companion.commands import mission_link
from companion.commands.builtin import anchored
from companion.commands.cli import main
from companion.commands.fly import guard_upload
from companion.commands.mission_link import TransferFailed
from companion.flight.shell import Flight, FlyOptions
from companion.flight.vocabulary import MachineOptions
from companion.sim.shell import SimShell
from companion.world.load import load_mission
from tests.conftest import MISSIONS, free_port

SPEEDUP = 20.0  # a cap: in AUTO the sim runs free at it, under a takeover in lockstep with the companion


def crosses(mission, a, b, n: int = 400) -> bool:
    """The straight leg a-b passes through one of the mission's obstacles (what AUTO alone flies into)."""
    return any(s.distance((a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n)) < 0
               for s in mission.shapes() for k in range(n + 1))


async def guarded_flight(name: str, flavour: str, tmp_path, params: dict | None = None) -> tuple[Flight, SimShell]:
    """One `fly --guard` flight as the command wires it: the mission anchored where the sim spawns, uploaded on a
    session of its own, then guarded; returns the flight and the sim (its truth)."""
    path = str(MISSIONS / f"{name}.json")
    mission = anchored(load_mission(path), flavour)
    port = free_port()
    sim = await SimShell.start(mission, flavour, out=[f"udpout:127.0.0.1:{port}"], speedup=SPEEDUP, arm_delay_s=1.0,
                               lockstep=True, **({"params": params} if params else {}))
    options = FlyOptions(url=f"udpin://127.0.0.1:{port}", lockstep=True, echo=False, log=tmp_path / f"{name}.tlog",
                         machine=MachineOptions(where="the built-in sim"), mission_file=path)
    try:
        options = await guard_upload(path, mission, None, 15.0, quiet=True)(options.url, options)
        flight = Flight(mission, options)
        await asyncio.wait_for(flight.run(), 400.0)
    finally:
        await sim.stop()
    return flight, sim


@pytest.mark.parametrize("flavour", ["px4", pytest.param("ardupilot", marks=pytest.mark.slow)])
async def test_the_long_wall_guarded_reaches_every_item_in_order_round_the_wall(flavour, tmp_path):
    flight, sim = await guarded_flight("long-wall", flavour, tmp_path)
    m, r = flight.machine, flight.report
    steps = m.guard.steps
    assert crosses(m.mission, m.mission.start, m.mission.waypoints[0])  # AUTO alone flies into the wall
    assert r.exit_code == 0 and r.ending == "finished" and r.reached, r.reason
    assert sim.truth.collisions == []  # the sim's own contact check, at its own rate
    assert r.guard.items_reached == [s.seq for s in steps]  # take-off, the waypoint, the land: in order
    assert len(r.guard.takeovers) >= 1
    for k in r.guard.takeovers:
        assert k.handed_back_to is not None and k.duration_s > 0 and k.cells_expanded > 0
        # where the leg meets the wall's inflation (its face at 54 m, less the vehicle's radius and margin)
        assert k.at[0] == pytest.approx(54.0 - m.mission.inflation_m, abs=m.planner.memory.cell_size)
    assert r.guard.takeovers[0].handed_back_to == steps[1].seq  # the waypoint past the wall, still ahead
    assert r.guard.under_companion_s > 0 and r.guard.in_mission_s > 0
    # the autopilot flew its own mission until the wall came within the watch distance of the vehicle
    first = r.guard.takeovers[0]
    assert first.blocked_ahead_m <= m.guard.watch_m(m.mission.vehicle.max_speed) + 1.0
    # the log re-flies through the same guard: the sidecar keeps the vehicle's items as the guard read them
    assert main(["replay", str(tmp_path / "long-wall.tlog"), "--check"]) == 0
    # each switch back to the mission was the companion's hand-back (PX4's is a MISSION_START), not the autopilot's
    from companion.api import load_log, make_setup, rerun, summary

    log = load_log(tmp_path / "long-wall.tlog")
    changes = summary(log, rerun(log, make_setup(log, None, None)))["mode_changes"]
    back = [c for c in changes if c["from"] in ("OFFBOARD", "GUIDED") and c["to"] in ("MISSION", "AUTO")
            and c["t_s"] > r.guard.takeovers[0].t_s]  # ArduCopter enters AUTO from GUIDED after its take-off too
    assert len(back) == len(r.guard.takeovers) and all(c["companion"] for c in back), back


async def test_the_control_the_same_upload_started_in_mission_mode_unguarded_flies_into_the_wall(tmp_path):
    # what the guard turns round: the very items `fly --guard` uploads, started as a ground station starts PX4's
    # mission (Mission mode, then arm) and left alone
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from companion.commands.mission_link import session

    path = str(MISSIONS / "long-wall.json")
    mission = anchored(load_mission(path), "px4")
    port = free_port()
    sim = await SimShell.start(mission, "px4", out=[f"udpout:127.0.0.1:{port}"], speedup=SPEEDUP, arm_delay_s=1.0,
                               lockstep=True)
    url = f"udpin://127.0.0.1:{port}"

    async def start_and_watch(link) -> None:
        for command, params in ((mav.MAV_CMD_DO_SET_MODE, (1, 4, 4)), (mav.MAV_CMD_COMPONENT_ARM_DISARM, (1,))):
            link.relay.send(link.relay.codec.command_long_encode(*link.vehicle, command, 0, *params,
                                                                 *(0,) * (7 - len(params))))
            await asyncio.sleep(0.5)
        for _ in range(600):  # 60 s of wall time at most: the wall is ~45 m of leg away, 9 s at 5 m/s
            link.heartbeat.due(asyncio.get_running_loop().time())
            if sim.truth.collisions:
                return
            await asyncio.sleep(0.1)

    try:
        await guard_upload(path, mission, None, 15.0, quiet=True)(url, FlyOptions(url=url))
        await session(url, None, 15.0, 1.5, start_and_watch)
    finally:
        await sim.stop()
    hit = sim.truth.collisions[0]
    assert hit.obstacle == "long wall" and 52.0 < hit.x_m < 54.0 and hit.y_m == pytest.approx(50.0, abs=0.5)


@pytest.mark.parametrize("flavour", ["px4", pytest.param("ardupilot", marks=pytest.mark.slow)])
async def test_a_mission_with_nothing_on_its_leg_is_flown_in_the_mission_mode_with_no_takeover(flavour, tmp_path):
    flight, sim = await guarded_flight("open-leg", flavour, tmp_path)
    r = flight.report
    assert r.exit_code == 0 and r.reached, r.reason
    assert r.guard.takeovers == [] and r.guard.under_companion_s == 0
    assert r.guard.items_reached == [s.seq for s in flight.machine.guard.steps]
    assert sim.truth.collisions == [] and r.setpoint_rate_hz == 0.0
    assert all(mode == "AUTO" for _, _, _, mode in flight.machine.record.track)


async def test_an_ardupilot_that_restarts_its_mission_on_reentry_is_warned_of(tmp_path, capsys):
    mission = anchored(load_mission(MISSIONS / "long-wall.json"), "ardupilot")
    port = free_port()
    sim = await SimShell.start(mission, "ardupilot", out=[f"udpout:127.0.0.1:{port}"], speedup=SPEEDUP,
                               params={"MIS_RESTART": 1, "WPNAV_SPEED": 1000})
    try:
        options = FlyOptions(url=f"udpin://127.0.0.1:{port}")
        options = await guard_upload(str(MISSIONS / "long-wall.json"), mission, None, 15.0, quiet=True)(options.url,
                                                                                                         options)
    finally:
        await sim.stop()
    err = capsys.readouterr().err
    assert "has MIS_RESTART 1: each hand-back starts its mission again at item 1" in err
    assert [s.seq for s in options.guarded] == [1, 2, 3]  # ArduPilot's seq 0 is home
    assert options.machine.auto_speed_m_s == pytest.approx(10.0)  # its WPNAV_SPEED, cm/s: the guard watches for it


async def upload_long_wall_to_px4(params: dict | None = None) -> FlyOptions:
    """`fly --guard`'s upload of long-wall.json to a PX4-flavour sim with `params`: the options the flight gets."""
    mission = anchored(load_mission(MISSIONS / "long-wall.json"), "px4")
    port = free_port()
    sim = await SimShell.start(mission, "px4", out=[f"udpout:127.0.0.1:{port}"], speedup=SPEEDUP, params=params)
    try:
        url = f"udpin://127.0.0.1:{port}"
        return await guard_upload(str(MISSIONS / "long-wall.json"), mission, None, 15.0, quiet=True)(
            url, FlyOptions(url=url))
    finally:
        await sim.stop()


async def test_the_guard_upload_reads_the_speed_px4_flies_its_mission_at():
    options = await upload_long_wall_to_px4({"MPC_XY_CRUISE": 8.0})
    assert [s.seq for s in options.guarded] == [0, 1, 2] and options.machine.auto_speed_m_s == pytest.approx(8.0)


async def test_an_autopilot_that_does_not_say_its_mission_speed_is_warned_of(monkeypatch, capsys):
    # a vehicle that does not answer the parameter (an older firmware, a renamed one): the guard watches for the
    # mission's max_speed, and says it could not tell (the sim knows no such name, as an autopilot ignores it)
    monkeypatch.setattr(mission_link, "MISSION_SPEED", {False: ("NO_SUCH_SPEED", 1.0), True: ("NO_SUCH_SPEED", 1.0)})
    monkeypatch.setattr(mission_link, "PARAM_TRIES", 1)
    options = await upload_long_wall_to_px4()
    assert options.machine.auto_speed_m_s is None and [s.seq for s in options.guarded] == [0, 1, 2]
    err = capsys.readouterr().err
    assert "gave no usable NO_SUCH_SPEED (none, or not a positive speed): the guard watches ahead for the " \
           "mission's max_speed" in err


def test_the_uploaded_items_are_where_the_flight_has_its_points():
    # a mission of metres without a home: its start is where the sim spawns, and its waypoint projects back to the
    # same metres (not shifted by the start, as an upload about the origin would be)
    from companion.flight.guard import mission_steps
    from companion.world.load import vehicle_lists

    for flavour in ("px4", "ardupilot"):
        mission = anchored(load_mission(MISSIONS / "long-wall.json"), flavour)
        lists = vehicle_lists(MISSIONS / "long-wall.json", (mission.home.lat, mission.home.lon, mission.home.alt))
        steps = mission_steps(lists.mission, mission, 0)
        assert math.dist(steps[1].point, (100.0, 50.0)) < 0.01
        from companion.sim.autopilot import FLAVOURS

        spawn = FLAVOURS[flavour].home
        start = lists.mission[0].params[4:6]
        assert math.dist(start, spawn[:2]) < 1e-6  # the take-off item stands at the spawn (degrees)


def test_guard_without_a_mission_file_or_a_home_on_a_real_vehicle_is_refused_in_one_line(capsys, tmp_path):
    assert main(["fly", "--guard", "--connect", "udpin://127.0.0.1:1", "--no-log"]) == 2
    assert "--guard flies a mission file" in capsys.readouterr().err
    code = main(["fly", str(MISSIONS / "long-wall.json"), "--guard", "--connect", "udpin://127.0.0.1:1", "--no-log"])
    err = capsys.readouterr().err
    assert code == 2 and "the mission needs a home" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_the_command_line_flies_the_long_wall_guarded_against_the_built_in_sim(tmp_path, capsys):
    report = tmp_path / "report.json"
    code = main(["fly", str(MISSIONS / "long-wall.json"), "--guard", "--speedup", "20", "--no-log",
                 "--report", str(report)])
    out = capsys.readouterr().out
    assert code == 0, out
    r = json.loads(report.read_text())
    assert r["ending"] == "finished" and r["reached"] and not r["collided"]
    assert r["guard"]["items_reached"] == [0, 1, 2] and len(r["guard"]["takeovers"]) >= 1
    assert "uploaded to system 1 (PX4): mission 3 item(s)" in out
    assert "guard: " in out and re.search(r"handed back at \(-?\d+\.\d, -?\d+\.\d\) to item 1", out)


async def test_an_upload_refused_at_its_count_is_tried_again_and_a_refused_item_is_not(monkeypatch):
    # ArduCopter answers MISSION_COUNT with NO_SPACE for a moment after boot (before its mission storage is read):
    # `companion mission upload` and the guard's upload try the whole upload again; an item's refusal is final
    answers = [TransferFailed("the vehicle answered MAV_MISSION_NO_SPACE to MISSION_COUNT"), "uploaded"]

    async def upload(link, lists, with_fence):
        answer = answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer

    monkeypatch.setattr(mission_link, "upload", upload)
    monkeypatch.setattr(mission_link, "UPLOAD_RETRY_S", 0.01)
    assert await mission_link.upload_tried(None, None, True) == "uploaded" and answers == []
    answers[:] = [TransferFailed("item 3 refused: MAV_MISSION_UNSUPPORTED", refused=3), "uploaded"]
    with pytest.raises(TransferFailed, match="item 3 refused"):
        await mission_link.upload_tried(None, None, True)
    assert answers == ["uploaded"]  # not tried again
    answers[:] = [TransferFailed("no answer to MISSION_COUNT")] * mission_link.UPLOAD_TRIES + ["uploaded"]
    with pytest.raises(TransferFailed, match="no answer"):
        await mission_link.upload_tried(None, None, True)
    assert answers == ["uploaded"]  # UPLOAD_TRIES in all


@pytest.mark.parametrize("value", [float("nan"), float("inf"), 0.0, -500.0, None])
async def test_a_mission_speed_that_is_not_a_speed_is_not_believed(monkeypatch, value):
    # a hostile or broken vehicle's PARAM_VALUE (NaN, inf, zero, negative) or none at all: the guard keeps to
    # the mission's max_speed and says it could not tell, rather than watching 0 m or infinitely far ahead
    async def read_param(link, name):
        return value

    monkeypatch.setattr(mission_link, "read_param", read_param)

    class Link:
        ardupilot = True

        def name(self):
            return "system 1 (ArduPilot)"

    speed = await mission_link.mission_speed(Link())
    assert speed is None
    assert "gave no usable WPNAV_SPEED" in mission_link.speed_warnings(Link(), speed)[0]
