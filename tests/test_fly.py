"""`companion fly` end to end: the built-in sim on one side, the real companion on the other, loopback UDP.

Flights run at SPEEDUP x; every check is on what the sim's ground truth and the report say, never
on wall-clock time.
"""

import asyncio
import json
import math
import signal
import subprocess
import sys

import pytest
from pymavlink import mavutil

from companion import geometry
from companion.cli import build_parser, main
from companion.flycmd import Flight
from companion.mission import load_mission
from companion.offboard import Phase
from tests.conftest import MISSIONS, free_port

SPEEDUP = "10"


def flight_for(name, *extra, tmp_path=None):
    path = MISSIONS / f"{name}.json"
    log = ["--log", str(tmp_path / f"{name}.tlog")] if tmp_path else ["--no-log"]
    args = build_parser().parse_args(["fly", str(path), "--speedup", SPEEDUP, "--arm-delay", "1", *log, *extra])
    return Flight(load_mission(path), args)


async def wait_for(predicate, timeout_s=60.0):
    async def poll():
        while not predicate():
            await asyncio.sleep(0.02)
    await asyncio.wait_for(poll(), timeout_s)


class GroundStation:
    """A pymavlink ground station on a link of the sim's own (sysid 255, as QGroundControl)."""

    def __init__(self, port):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)

    async def connect(self):
        def hello():
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)
            return self.conn.wait_heartbeat(timeout=10)
        assert await asyncio.to_thread(hello) is not None

    def command(self, command, *params):
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, command, 0, *p)

    def close(self):
        self.conn.close()


async def start_with_gcs(flight):
    task = asyncio.create_task(flight.run())
    await wait_for(lambda: flight.sim is not None)
    port = free_port()
    await flight.sim.add_link(f"udpin:127.0.0.1:{port}")
    gcs = GroundStation(port)
    await gcs.connect()
    return task, gcs


# -- the paper's missions and the trap, both flavours -------------------------------------------

@pytest.mark.flight
@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("name", ["paper-fig6", "paper-fig7", "concave-trap"])
async def test_missions_are_reached_without_collision(name, flavour, tmp_path):
    flight = flight_for(name, "--autopilot", flavour, tmp_path=tmp_path)
    code = await flight.run()
    report = flight.report(code)
    assert code == 0, report["failure"]
    assert report["reached"] and report["waypoints_reached"] == report["waypoints"]
    assert flight.sim.truth.collisions == []
    mission = load_mission(MISSIONS / f"{name}.json")
    assert report["min_clearance_m"] >= mission.vehicle.radius
    assert report["astar_runs"] >= 1  # the obstacle was met and passed with the local planner
    assert report["setpoint_rate_hz"] >= 20.0
    # below PX4's offboard-loss timeout (COM_OF_LOSS_T = 1 s); typical figures are in the benchmarks
    assert report["max_setpoint_gap_s"] < 1.0
    # it landed and disarmed at the end
    assert flight.sim.truth.mode_changes[-1].to_phase == "disarmed"


@pytest.mark.flight
async def test_report_agrees_with_the_sims_ground_truth(tmp_path):
    flight = flight_for("wall-gap", "--report", str(tmp_path / "r.json"), tmp_path=tmp_path)
    code = await flight.run()
    assert code == 0
    report = json.loads((tmp_path / "r.json").read_text())
    mission = load_mission(MISSIONS / "wall-gap.json")
    offboard = [s for s in flight.sim.truth.samples if s.phase == "offboard"]
    truth_track = [(s.x_m, s.y_m) for s in offboard]
    assert report["path_length_m"] == pytest.approx(geometry.path_length(truth_track), rel=0.05)
    assert report["min_clearance_m"] == pytest.approx(geometry.min_clearance(mission.shapes(), truth_track), abs=0.2)
    assert report["flight_time_s"] == pytest.approx(offboard[-1].t_s - offboard[0].t_s, abs=1.0)
    assert math.dist(truth_track[-1], mission.waypoints[-1]) < 1.0
    assert report["collided"] is False and report["autopilot"] == "px4" and report["mission"] == "wall-gap"
    # the log is where the report says, and pymavlink reads it
    conn = mavutil.mavlink_connection(report["log"])
    kinds = set()
    while (m := conn.recv_match()) is not None:
        kinds.add(m.get_type())
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "OBSTACLE_DISTANCE", "SET_POSITION_TARGET_LOCAL_NED"} <= kinds


@pytest.mark.flight
async def test_stale_readings_hold_then_resume(tmp_path):
    flight = flight_for("paper-fig6")
    task, gcs = await start_with_gcs(flight)
    try:
        await wait_for(lambda: flight.controller and flight.controller.phase is Phase.FLY)
        await asyncio.sleep(0.3)
        gcs.command(511, 330, -1)  # MAV_CMD_SET_MESSAGE_INTERVAL: stop OBSTACLE_DISTANCE
        await wait_for(lambda: flight.controller.phase is Phase.HOLD, 20)
        t_hold = flight.sim.t_s
        held_at = flight.sim.autopilot.vehicle.north_m, flight.sim.autopilot.vehicle.east_m
        await flight.sim.sleep(3.0)  # 3 s of simulated time without readings: it stays put
        now = flight.sim.autopilot.vehicle.north_m, flight.sim.autopilot.vehicle.east_m
        assert math.dist(now, held_at) < 1.5
        assert flight.controller.phase is Phase.HOLD and flight.sim.t_s > t_hold + 2.5
        gcs.command(511, 330, 100_000)  # readings again, at 10 Hz
        code = await asyncio.wait_for(task, 120)
    finally:
        gcs.close()
    assert code == 0
    report = flight.report(code)
    assert report["holds"] >= 1 and report["reached"]  # (a loaded machine may add a short one of its own)
    assert any("stale" in text for _, text in flight.controller.record.events)
    assert any("resuming" in text for _, text in flight.controller.record.events)


@pytest.mark.flight
@pytest.mark.parametrize("flavour, mode_cmd, shown", [
    ("px4", (176, 1 | 128, 4, 3), "LOITER"),  # DO_SET_MODE: PX4 AUTO.LOITER (Hold)
    ("ardupilot", (176, 1, 5), "LOITER"),  # DO_SET_MODE: ArduCopter LOITER
])
async def test_a_ground_station_mode_change_ends_offboard_control(flavour, mode_cmd, shown):
    flight = flight_for("paper-fig6", "--autopilot", flavour)
    task, gcs = await start_with_gcs(flight)
    try:
        await wait_for(lambda: flight.controller and flight.controller.phase is Phase.FLY)
        await asyncio.sleep(0.3)
        gcs.command(*mode_cmd)
        code = await asyncio.wait_for(task, 60)
    finally:
        gcs.close()
    assert code == 1
    report = flight.report(code)
    assert "did not ask for" in report["failure"] and shown in report["failure"]
    assert not report["reached"]
    # the companion commanded nothing after that: the vehicle is still in the mode the GCS chose, airborne
    last = flight.sim.truth.mode_changes[-1]
    assert last.to_phase == "hold" and not flight.sim.autopilot.vehicle.on_ground


@pytest.mark.flight
async def test_without_readings_it_does_not_take_off(capsys):
    flight = flight_for("paper-fig6", "--autopilot", "ardupilot")
    flight.sim_params = {"SIM_PRX_ENABLE": 0}  # an ArduPilot with no proximity sensor
    task = asyncio.create_task(flight.run())
    code = await asyncio.wait_for(task, 60)
    out = capsys.readouterr().out
    assert code == 2, out
    assert "no obstacle readings" in out and "--known-map" in out and "--virtual-sensor" in out
    assert all(c.to_phase != "armed" for c in flight.sim.truth.mode_changes)


@pytest.mark.flight
async def test_virtual_sensor_flies_the_sense_and_avoid_loop_without_readings():
    flight = flight_for("concave-trap", "--virtual-sensor")
    flight.sim_params = {"SIM_PRX_ENABLE": 0}  # no range sensor on the vehicle
    task = asyncio.create_task(flight.run())
    code = await asyncio.wait_for(task, 120)
    report = flight.report(code)
    assert code == 0 and report["reached"] and report["astar_runs"] >= 1
    assert flight.sim.truth.collisions == []


@pytest.mark.flight
async def test_known_map_flight_reaches_the_goal():
    flight = flight_for("survey-tour", "--known-map")
    code = await flight.run()
    report = flight.report(code)
    assert code == 0 and report["waypoints_reached"] == 4 and not report["collided"]


# -- bad input: exit 2 before anything starts ---------------------------------------------------

def test_bad_mission_exits_2_before_anything_flies(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    doc = json.loads((MISSIONS / "paper-fig6.json").read_text())
    doc["waypoints"] = [[74, 30]]  # inside the box
    bad.write_text(json.dumps(doc))
    assert main(["fly", str(bad), "--no-log"]) == 2
    captured = capsys.readouterr()
    assert "$.waypoints[0]" in captured.err and "built-in sim" not in captured.out


def test_bad_connection_url_exits_2(capsys):
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "--no-log", "--connect", "udp:/nowhere"]) == 2
    assert "bad connection URL" in capsys.readouterr().out


def test_no_autopilot_on_the_link_exits_2(capsys):
    port = free_port()
    code = main(["fly", str(MISSIONS / "paper-fig6.json"), "--no-log", "--connect", f"udpin://127.0.0.1:{port}",
                 "--connect-timeout", "1.5"])
    assert code == 2
    assert "no autopilot answered" in capsys.readouterr().out


@pytest.mark.flight
def test_ctrl_c_holds_lands_and_exits_130(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "fly", str(MISSIONS / "paper-fig6.json"),
                             "--speedup", "4", "--no-log"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if "offboard control in" in line:
            proc.send_signal(signal.SIGINT)
            break
    rest, _ = proc.communicate(timeout=120)
    out = "".join(lines) + rest
    assert proc.returncode == 130, out
    assert "interrupted: holding, then landing" in out and "landed and disarmed" in out
    assert "Traceback" not in out


@pytest.mark.parametrize("flag, value, fragment", [
    ("--report", "{file}/r.json", "cannot write there"),  # a "folder" that is a file
    ("--plot", "flight.gif", "must end in .png"),
])
def test_unwritable_outputs_are_refused_before_anything_flies(flag, value, fragment, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    value = value.format(file=tmp_path / "file")
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "--no-log", flag, value]) == 2
    captured = capsys.readouterr()
    assert fragment in captured.err and "built-in sim" not in captured.out
