"""`companion fly --connect` against the real autopilots' SITL (opt-in: skipped unless a binary is named).

    COMPANION_PX4_BIN=/work/sitl/px4/PX4-Autopilot/build/px4_sitl_default/bin/px4 \\
        pytest -m sitl tests/test_sitl.py -k px4
    COMPANION_ARDUPILOT_BIN=/work/sitl/ardupilot/ardupilot/build/sitl/bin/arducopter \\
        pytest -m sitl tests/test_sitl.py -k ardupilot

Optional: COMPANION_PX4_ETC (PX4's etc folder; default BIN/../etc) and COMPANION_ARDUPILOT_DEFAULTS (the
parameter defaults; default Tools/autotest/default_params/copter.parm of the source tree the binary was
built in, BIN/../../..). The binaries come from /work/shared/sitl/build-*-sitl.sh. Each test starts its own
autopilot in a fresh folder (PX4 SIH, no Gazebo; ArduPilot Copter at 1x), flies a short mission with a box
on the line (then, on the same start, back again), or missions/moving-crossing.json, with --virtual-sensor
(SITL has no world), checks the exit code and the report, and kills exactly the process it started. The guard
tests (issue 20) fly a mission through a box with `--guard` in the autopilot's own mission mode, and its control
uploads the same mission and starts it with no companion flying (it goes through the box). PX4 sends
its offboard link to UDP 14540, so only one PX4 test at a time. The last run's figures: docs/sitl.md.
"""

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from companion.bench.sitl_process import start, stop
from tests.conftest import ROOT, free_port

pytestmark = pytest.mark.sitl

SHORT = {
    "name": "sitl-short",
    "description": "SITL check: 30 m north with a box on the line.",
    "start": [0, 0],
    "waypoints": [[30, 0]],
    "altitude": 5.0,
    "world": {"bounds": [[-10, -20], [45, 20]],
              "obstacles": [{"type": "box", "min": [13, -3], "max": [17, 3], "name": "box"}]},
}


# the way back: the mission frame is the autopilot's local origin, so a second flight after SHORT arms at its goal
# and flies from there (as QGroundControl's first leg does), back past the box to the start
BACK = {**SHORT, "name": "sitl-short-back", "description": "SITL check: back 30 m south past the box.",
        "waypoints": [[0, 0]]}


def _binary(var: str) -> Path:
    value = os.environ.get(var)
    if not value:
        pytest.skip(f"{var} is not set (path to the SITL binary)")
    path = Path(value)
    if not (path.is_file() and os.access(path, os.X_OK)):
        pytest.skip(f"{var}={value} is not an executable file")
    return path


def _fly(tmp_path: Path, url: str, timeout_s: float, *extra: str, doc: dict = SHORT) -> tuple[dict, Path, str]:
    """Fly `doc` with `companion fly --connect url`: its report, its log and what it printed."""
    tmp_path.mkdir(exist_ok=True)
    mission = tmp_path / "short.json"
    mission.write_text(json.dumps(doc))
    report, log = tmp_path / "report.json", tmp_path / "flight.tlog"
    done = subprocess.run([sys.executable, "-m", "companion.commands.cli", "fly", str(mission), "--connect", url,
                           "--virtual-sensor", "--report", str(report), "--log", str(log), "--timeout", "120",
                           "--connect-timeout", "30", *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    print(done.stdout, done.stderr)
    assert done.returncode == 0, done.stdout + done.stderr
    return json.loads(report.read_text()), log, done.stdout


def _check(report: dict, log: Path) -> None:
    assert report["reached"], report
    assert report["waypoints_reached"] == 1
    assert not report["collided"], report
    assert report["min_clearance_m"] is not None and report["min_clearance_m"] >= 0.5
    assert report["setpoint_rate_hz"] > 10.0
    done = subprocess.run([sys.executable, "-m", "companion.commands.cli", "replay", str(log), "--check"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr


MOVING = json.loads((ROOT / "missions" / "moving-crossing.json").read_text())


@contextlib.contextmanager
def px4_sih(tmp_path: Path, home: dict | None = None):
    """A PX4 SIH quadrotor in its own folder (at `home`, {lat, lon, alt}: PX4_HOME_* as px4-rc.sihsim reads them;
    default its own); yields the URL its offboard link reaches us on."""
    px4 = _binary("COMPANION_PX4_BIN")
    etc = Path(os.environ.get("COMPANION_PX4_ETC") or px4.parent.parent / "etc")
    if not etc.is_dir():
        pytest.skip(f"PX4 etc folder {etc} not found (set COMPANION_PX4_ETC)")
    run = tmp_path / "px4"
    run.mkdir()
    env = {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim"}
    if home is not None:
        env |= {"PX4_HOME_LAT": str(home["lat"]), "PX4_HOME_LON": str(home["lon"]), "PX4_HOME_ALT": str(home["alt"])}
    proc = start([str(px4), "-d", str(etc)], run, env)
    try:
        yield "udpin://0.0.0.0:14540"
    finally:
        stop(proc)


@contextlib.contextmanager
def ardupilot_copter(tmp_path: Path, home: dict | None = None, params: dict | None = None):
    """An ArduPilot Copter at 1x in its own folder (at `home`, {lat, lon, alt}: --home; default its own; `params`
    on top of the defaults); yields the URL it sends to."""
    copter = _binary("COMPANION_ARDUPILOT_BIN")
    defaults = Path(os.environ.get("COMPANION_ARDUPILOT_DEFAULTS")
                    or copter.parents[3] / "Tools/autotest/default_params/copter.parm")
    if not defaults.is_file():
        pytest.skip(f"ArduPilot defaults {defaults} not found (set COMPANION_ARDUPILOT_DEFAULTS)")
    port = free_port()
    run = tmp_path / "ardupilot"
    run.mkdir()
    if params:
        extra = run / "extra.parm"
        extra.write_text("".join(f"{k} {v}\n" for k, v in params.items()))
        defaults = f"{defaults},{extra}"
    proc = start([str(copter), "--model", "+", "--speedup", "1", "--defaults", str(defaults), "-I0",
                  "--serial0", f"udpclient:127.0.0.1:{port}", "--serial1", "none", "--serial2", "none",
                  *(["--home", f"{home['lat']},{home['lon']},{home['alt']},0"] if home else [])], run)
    try:
        yield f"udpin://127.0.0.1:{port}"
    finally:
        stop(proc)


def test_px4_sih_flies_the_short_mission(tmp_path):
    with px4_sih(tmp_path) as url:
        report, log, _ = _fly(tmp_path, url, 400)
    assert report["autopilot"] == "px4"
    _check(report, log)


def test_ardupilot_copter_flies_the_short_mission(tmp_path):
    with ardupilot_copter(tmp_path) as url:
        report, log, _ = _fly(tmp_path, url, 500)
    assert report["autopilot"] == "ardupilot"
    _check(report, log)


def test_px4_sih_flies_a_second_mission_without_a_restart(tmp_path):
    # PX4 goes back to OFFBOARD when it disarms after an offboard flight and refuses to arm there without
    # setpoints: the second flight must select Hold first (the built-in sim's PX4 flavour does the same)
    with px4_sih(tmp_path) as url:
        first, first_log, _ = _fly(tmp_path / "first", url, 400)
        second, second_log, said = _fly(tmp_path / "second", url, 400, doc=BACK)
    _check(first, first_log)
    _check(second, second_log)
    assert "in OFFBOARD: selecting Hold before arming" in said
    # it armed where the first flight landed, near (30, 0), and flew the 30 m back round the box
    assert "the first leg flies from there" in said
    assert second["path_length_m"] > 28.0, second


def test_ardupilot_copter_flies_a_second_mission_without_a_restart(tmp_path):
    # ArduCopter stays in LAND after the first flight lands, and MAVSDK's arm() from LAND would select BRAKE,
    # which is not armable: the second flight must select GUIDED first
    with ardupilot_copter(tmp_path) as url:
        first, first_log, _ = _fly(tmp_path / "first", url, 500)
        second, second_log, said = _fly(tmp_path / "second", url, 500, doc=BACK)
    _check(first, first_log)
    _check(second, second_log)
    assert "in LAND: selecting GUIDED before arming" in said
    assert "the first leg flies from there" in said
    assert second["path_length_m"] > 28.0, second


# The circle's motion counts from the lift-off, as the companion's positions show it (geometry.ObstacleClock):
# the virtual sensor, the collision check, the report's clearance and replay --check must all put it there.

def test_px4_sih_passes_the_moving_crossing_circle_with_the_virtual_sensor(tmp_path):
    with px4_sih(tmp_path) as url:
        report, log, _ = _fly(tmp_path, url, 400, doc=MOVING)
    assert report["autopilot"] == "px4"
    _check(report, log)


def test_ardupilot_copter_passes_the_moving_crossing_circle_with_the_virtual_sensor(tmp_path):
    with ardupilot_copter(tmp_path) as url:
        report, log, _ = _fly(tmp_path, url, 500, doc=MOVING)
    assert report["autopilot"] == "ardupilot"
    _check(report, log)


# --- the guard (issue 20): the autopilot flies the uploaded mission in AUTO / Mission mode; the companion takes
# over only where the leg ahead is blocked, flies round and hands back. The box is unknown (the virtual sensor
# finds it) and lies across the first leg 33-37 m north, beyond the guard's watch distance from the take-off, so
# the autopilot flies its own mission first. Each autopilot is started at the mission's home (the flavours' SITL
# homes), so that the latitudes and longitudes uploaded are where the flight's frame has its points.
# ArduCopter flies AUTO legs at WPNAV_SPEED, 10 m/s by default, twice the mission's max_speed (PX4's MPC_XY_CRUISE
# is 5 m/s): at 10 m/s the guard's watch distance is beyond the sensor's 15 m and the takeover came too late to
# stop (it touched the box: docs/sitl.md), so ArduCopter is given the mission's speed
AP_MISSION_SPEED = {"WPNAV_SPEED": 500}  # cm/s

HOMES = {"px4": {"lat": 47.397742, "lon": 8.545594, "alt": 488.0},
         "ardupilot": {"lat": -35.363261, "lon": 149.165230, "alt": 584.0}}
BOX = {"type": "box", "min": [33, -3], "max": [37, 3], "name": "box"}


def guarded_doc(autopilot: str) -> dict:
    return {"name": "sitl-guard", "home": HOMES[autopilot],
            "description": "SITL guard check: 50 m north through a box, then 20 m east, flown in the autopilot's "
                           "own mission mode.",
            "start": [0, 0], "waypoints": [[50, 0], [50, 20]], "altitude": 5.0,
            "world": {"bounds": [[-10, -20], [65, 35]], "obstacles": [BOX]}}


def leg_crosses_the_box(doc: dict) -> bool:
    """The straight first leg, start to first waypoint (what AUTO alone flies), passes through an obstacle."""
    from companion.world.mission import parse_mission

    mission = parse_mission(doc)
    (x0, y0), (x1, y1) = mission.start, mission.waypoints[0]
    return any(shape.distance((x0 + (x1 - x0) * k / 400, y0 + (y1 - y0) * k / 400)) < 0
               for shape in mission.shapes() for k in range(401))


def _replayed(log: Path) -> dict:
    done = subprocess.run([sys.executable, "-m", "companion.commands.cli", "replay", str(log), "--json"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    return json.loads(done.stdout)


def _check_guarded(report: dict, log: Path, said: str) -> dict:
    """A guarded flight's checks; its figures (printed, for docs/sitl.md)."""
    g = report["guard"]
    assert report["reached"] and report["ending"] == "finished", report
    assert report["waypoints_reached"] == 2
    assert not report["collided"], report
    assert report["min_clearance_m"] is not None and report["min_clearance_m"] > 0.0
    # every item (take-off, the two waypoints, the land; ArduPilot's from seq 1) reached, in order
    seqs = [0, 1, 2, 3] if report["autopilot"] == "px4" else [1, 2, 3, 4]
    if report["autopilot"] == "ardupilot" and g["items_reached"] == seqs[:-1]:
        # ArduCopter's land item: it disarmed at the mission's end before any MISSION_ITEM_REACHED for it came
        # (seen on SITL 9070097); the disarm on the ground is its end
        assert report["vehicle_state"] == "landed and disarmed at its mission's end", report["vehicle_state"]
    else:
        assert g["items_reached"] == seqs, g
    assert len(g["takeovers"]) >= 1, g
    for k in g["takeovers"]:
        assert k["handed_back_to"] is not None and k["duration_s"] > 0, k
    assert g["takeovers"][0]["handed_back_to"] == seqs[1]  # the waypoint past the box: still ahead
    assert g["in_mission_s"] > 0 and g["under_companion_s"] > 0
    assert "handing back to the mission" in said
    replay = _replayed(log)
    back = [c for c in replay["mode_changes"] if c["from"] in ("OFFBOARD", "GUIDED") and c["to"] in ("MISSION", "AUTO")
            and c["t_s"] > g["takeovers"][0]["t_s"]]  # ArduCopter enters AUTO from GUIDED after its take-off too
    assert len(back) == len(g["takeovers"]) and all(c["companion"] for c in back), back  # the hand-backs
    phases = replay["phases"]
    taking = next(p["t_s"] for p in phases if p["phase"] == "taking-over")
    avoiding = next(p["t_s"] for p in phases if p["phase"] == "avoiding" and p["t_s"] >= taking)
    figures = {"takeovers": len(g["takeovers"]), "takeover_to_offboard_s": round(avoiding - taking, 3),
               "blocked_ahead_m": g["takeovers"][0]["blocked_ahead_m"],
               "least_clearance_m": report["min_clearance_m"], "items_reached": g["items_reached"],
               "in_mission_s": g["in_mission_s"], "under_companion_s": g["under_companion_s"],
               "latency_p50_ms": report["latency_p50_ms"], "latency_p99_ms": report["latency_p99_ms"],
               "setpoint_rate_hz": report["setpoint_rate_hz"], "flight_time_s": report["flight_time_s"]}
    print("GUARD FIGURES", json.dumps(figures))
    done = subprocess.run([sys.executable, "-m", "companion.commands.cli", "replay", str(log), "--check"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    return figures


def test_px4_sih_guarded_mission_goes_round_the_box_and_reaches_every_item_in_order(tmp_path):
    doc = guarded_doc("px4")
    assert leg_crosses_the_box(doc)  # Mission mode alone flies through it
    with px4_sih(tmp_path, HOMES["px4"]) as url:
        report, log, said = _fly(tmp_path, url, 400, "--guard", doc=doc)
    assert report["autopilot"] == "px4"
    _check_guarded(report, log, said)


def test_ardupilot_copter_guarded_mission_goes_round_the_box_and_reaches_every_item_in_order(tmp_path):
    doc = guarded_doc("ardupilot")
    assert leg_crosses_the_box(doc)  # AUTO alone flies through it
    with ardupilot_copter(tmp_path, HOMES["ardupilot"], AP_MISSION_SPEED) as url:
        report, log, said = _fly(tmp_path, url, 500, "--guard", doc=doc)
    assert report["autopilot"] == "ardupilot"
    _check_guarded(report, log, said)


def fast_guarded_doc(autopilot: str) -> dict:
    """guarded_doc at ArduCopter's own default mission speed, WPNAV_SPEED 10 m/s, which the guard reads as it
    uploads: its watch distance at 10 m/s is 41.8 m (braking 23.8 at 0.7 x 3 m/s^2, the lookahead 8, 1 s of
    reaction), so the sensor reaches 50 m (its range + inflation must cover it) and the box is 78-82 m up the
    leg, where the autopilot flies its own mission at full speed first."""
    return guarded_doc(autopilot) | {
        "waypoints": [[120, 0], [120, 20]], "sensor": {"range": 50.0},
        "world": {"bounds": [[-10, -20], [135, 35]],
                  "obstacles": [{"type": "box", "min": [78, -3], "max": [82, 3], "name": "box"}]}}


def test_ardupilot_copter_guarded_at_its_own_mission_speed_takes_over_in_time(tmp_path):
    doc = fast_guarded_doc("ardupilot")
    assert leg_crosses_the_box(doc)  # AUTO alone flies through it
    with ardupilot_copter(tmp_path, HOMES["ardupilot"]) as url:  # WPNAV_SPEED as it ships: 1000 cm/s
        report, log, said = _fly(tmp_path, url, 600, "--guard", doc=doc)
    assert report["autopilot"] == "ardupilot"
    assert "the autopilot flies its mission at up to 10 m/s" in said  # WPNAV_SPEED read from the vehicle
    assert "WARNING" not in said  # the 50 m sensor sees the box in time at 10 m/s
    figures = _check_guarded(report, log, said)
    assert figures["blocked_ahead_m"] > 30.0  # taken over at the watch distance for 10 m/s, not the max_speed's


# The control: the same mission uploaded as `companion mission upload` sends it and started as a ground station
# starts it (PX4: MISSION_START, which arms; ArduCopter: GUIDED, arm, AUTO, MISSION_START), with no companion
# flying: the straight leg is flown through the box. Its truth is the least signed distance of the flown track
# (LOCAL_POSITION_NED: the autopilot's origin is the mission's home) to the box, negative inside.

def _unguarded(tmp_path: Path, url: str, doc: dict, ardupilot: bool, wall_s: float = 240.0) -> float:
    import time

    from pymavlink import mavutil

    from companion.world.mission import parse_mission

    tmp_path.mkdir(exist_ok=True)
    mission_file = tmp_path / "unguarded.json"
    mission_file.write_text(json.dumps(doc))
    for _ in range(5):  # ArduCopter answers MAV_MISSION_NO_SPACE for a moment after boot
        done = subprocess.run([sys.executable, "-m", "companion.commands.cli", "mission", "upload",
                               str(mission_file), "--connect", url, "--connect-timeout", "30"],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
        print(done.stdout, done.stderr)
        if done.returncode == 0 or "NO_SPACE" not in done.stderr:
            break
        time.sleep(3.0)
    assert done.returncode == 0, done.stdout + done.stderr
    box = parse_mission(doc).shapes()[0]
    link = mavutil.mavlink_connection(url.replace("udpin://", "udpin:"), source_system=255)
    M = mavutil.mavlink
    try:
        hb = None
        while hb is None or hb.autopilot == M.MAV_AUTOPILOT_INVALID:  # the autopilot's, not a camera's
            hb = link.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
            assert hb is not None, "no heartbeat"
        link.target_system, link.target_component = hb.get_srcSystem(), hb.get_srcComponent()
        link.mav.command_long_send(link.target_system, link.target_component, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                   M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e5, 0, 0, 0, 0, 0)

        def command(cmd: int, *params: float) -> int | None:
            link.mav.command_long_send(link.target_system, link.target_component, cmd, 0,
                                       *params, *(0.0,) * (7 - len(params)))
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                ack = link.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
                if ack is not None and ack.command == cmd:
                    return ack.result
            return None

        start = time.monotonic()
        while True:  # until the autopilot takes the start (ArduPilot: about 40 s until its EKF uses GPS)
            assert time.monotonic() - start < 150, "the unguarded mission was never started"
            link.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            if ardupilot:
                command(M.MAV_CMD_DO_SET_MODE, 1, 4)  # GUIDED: ArduCopter does not arm in AUTO
                if command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED:
                    command(M.MAV_CMD_DO_SET_MODE, 1, 3)  # AUTO, then the start: auto_armed, the take-off
                    if command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED:
                        break
            elif command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED:
                break
            time.sleep(2.0)
        least, flown, armed_seen, end = float("inf"), 0, False, time.monotonic() + wall_s
        while time.monotonic() < end:
            link.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            msg = link.recv_match(type=["LOCAL_POSITION_NED", "HEARTBEAT"], blocking=True, timeout=1.0)
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT":
                if (msg.get_srcSystem(), msg.get_srcComponent()) != (link.target_system, link.target_component):
                    continue
                armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
                armed_seen |= armed
                if armed_seen and not armed:
                    break  # the mission landed
                continue
            if -msg.z > 2.0:  # airborne: the leg, not the take-off
                least = min(least, box.distance((msg.x, msg.y)))
                flown += 1
        print(f"UNGUARDED least signed distance to the box {least:.2f} m over {flown} positions")
        return least
    finally:
        link.close()


def test_px4_sih_unguarded_the_same_mission_flies_through_the_box(tmp_path):
    with px4_sih(tmp_path, HOMES["px4"]) as url:
        least = _unguarded(tmp_path, url, guarded_doc("px4"), ardupilot=False)
    assert least < 0.0  # inside the box: what the guard turns round


def test_ardupilot_copter_unguarded_the_same_mission_flies_through_the_box(tmp_path):
    with ardupilot_copter(tmp_path, HOMES["ardupilot"], AP_MISSION_SPEED) as url:
        least = _unguarded(tmp_path, url, guarded_doc("ardupilot"), ardupilot=True)
    assert least < 0.0
