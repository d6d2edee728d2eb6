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
(SITL has no world), checks the exit code and the report, and kills exactly the process it started. PX4 sends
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
def px4_sih(tmp_path: Path):
    """A PX4 SIH quadrotor in its own folder; yields the URL its offboard link reaches us on."""
    px4 = _binary("COMPANION_PX4_BIN")
    etc = Path(os.environ.get("COMPANION_PX4_ETC") or px4.parent.parent / "etc")
    if not etc.is_dir():
        pytest.skip(f"PX4 etc folder {etc} not found (set COMPANION_PX4_ETC)")
    run = tmp_path / "px4"
    run.mkdir()
    proc = start([str(px4), "-d", str(etc)], run, {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim"})
    try:
        yield "udpin://0.0.0.0:14540"
    finally:
        stop(proc)


@contextlib.contextmanager
def ardupilot_copter(tmp_path: Path):
    """An ArduPilot Copter at 1x in its own folder; yields the URL it sends to."""
    copter = _binary("COMPANION_ARDUPILOT_BIN")
    defaults = Path(os.environ.get("COMPANION_ARDUPILOT_DEFAULTS")
                    or copter.parents[3] / "Tools/autotest/default_params/copter.parm")
    if not defaults.is_file():
        pytest.skip(f"ArduPilot defaults {defaults} not found (set COMPANION_ARDUPILOT_DEFAULTS)")
    port = free_port()
    run = tmp_path / "ardupilot"
    run.mkdir()
    proc = start([str(copter), "--model", "+", "--speedup", "1", "--defaults", str(defaults), "-I0",
                  "--serial0", f"udpclient:127.0.0.1:{port}", "--serial1", "none", "--serial2", "none"], run)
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


# The circle's motion counts from the autopilot's boot (its time_boot_ms at the first position), seconds
# before the companion connects: the virtual sensor, the collision check, the report's clearance and
# replay --check must all put it where the autopilot's clock says it is.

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
