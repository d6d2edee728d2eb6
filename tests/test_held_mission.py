"""`companion fly --connect URL` without a mission file: the mission the vehicle holds, downloaded and flown.

Uploaded the way a ground station uploads it (pymavlink's own mission client, as MAVProxy's `wp load` drives it,
and `companion mission upload`), to a `companion sim` on loopback; the companion then finds the route, the fence,
the exclusions and the rally points on the vehicle, and what the vehicle's sensor finds, nothing else."""

from __future__ import annotations

import asyncio
import json
import math
import os

import pytest

os.environ["MAVLINK20"] = "1"  # mavwp builds MAVLink 2 MISSION_ITEMs (with mission_type)
from pymavlink import mavutil  # noqa: E402

from companion.commands.cli import main  # noqa: E402
from companion.sim.shell import SimShell  # noqa: E402
from companion.world import geodesy, qgc  # noqa: E402
from companion.world.load import held_mission, load_mission, read_json, read_settings  # noqa: E402
from companion.world.mission import MissionError, parse_mission  # noqa: E402
from tests.conftest import MISSIONS, free_port  # noqa: E402
from tests.test_sim_mission import FIELD_HOME, mavwp_upload  # noqa: E402

SPEEDUP = 10.0  # the sim's cap: in lockstep it runs no faster than the companion answers
FLAVOURS = ["px4", "ardupilot"]
FIELD = geodesy.Reference(*FIELD_HOME[:2])
FIRST_WAYPOINT = (47.39814669, 8.54566043)  # missions/qgc-field.waypoints' first waypoint


def sim_world(obstacles=()):
    """The sim's truth about the field round its home (the local frame's origin): what its sensor senses."""
    return parse_mission({"name": "field", "start": [0, 0], "waypoints": [[50, 0]], "altitude": 12.0,
                          "world": {"bounds": [[-150, -150], [150, 150]], "obstacles": list(obstacles)}})


async def with_sim(flavour, side, obstacles=()):
    port = free_port()
    sim = await SimShell.start(sim_world(obstacles), flavour, out=[f"udpout:127.0.0.1:{port}"], speedup=SPEEDUP,
                               lockstep=True, home=FIELD_HOME, arm_delay_s=1.0)
    try:
        return await asyncio.to_thread(side, port, sim)
    finally:
        await sim.stop()


def upload_field_waypoints(port: int, flavour: str) -> int:
    """missions/qgc-field.waypoints to the sim with mavwp, as a ground station sends it to each flavour: row 0 is
    home, which ArduPilot takes as its seq 0 (and ignores); to PX4, which holds no home in its mission, QGC sends
    none (FirmwarePlugin::sendHomePositionToVehicle is false but for ArduPilot), so neither do we. Returns the
    number of waypoints (NAV_WAYPOINT) uploaded."""
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                   dialect="ardupilotmega")
    try:
        loader = mavwp_upload(m, MISSIONS / "qgc-field.waypoints", home_row=flavour == "ardupilot")
    finally:
        m.close()
    return sum(1 for w in loader.wpoints[1 if flavour == "ardupilot" else 0:] if w.command == 16)


# -- flown against the sim ---------------------------------------------------------------------------------


@pytest.mark.flight
@pytest.mark.parametrize("flavour", ["px4", pytest.param("ardupilot", marks=pytest.mark.slow)])
async def test_fly_connect_flies_the_mission_mavwp_uploaded_round_what_the_sensor_finds(flavour, tmp_path,
                                                                                        capsys) -> None:
    # a post 2 m across on the first leg, 22 m out: on no list the vehicle holds, so only the sensor can find it
    north, east = FIELD.project(*FIRST_WAYPOINT)
    post = {"type": "circle", "center": [north / 2, east / 2], "radius": 1.0}
    report = tmp_path / "report.json"

    def side(port: int, sim: SimShell) -> int:
        waypoints = upload_field_waypoints(port, flavour)
        code = main(["fly", "--connect", f"udpin://127.0.0.1:{port}", "--lockstep", "--log", str(tmp_path / "f.tlog"),
                     "--report", str(report), "--connect-timeout", "20"])
        assert code == 0, capsys.readouterr()
        assert sim.autopilot.phase == "disarmed"  # landed and disarmed where the mission ends
        # the straight first leg runs through the post's centre: the sim's truth says it was sensed and flown round
        assert sim.truth.collisions == [] and sim.truth.min_clearance_m > 0.5
        return waypoints

    waypoints = await with_sim(flavour, side, [post])
    out = capsys.readouterr().out
    held = 6 if flavour == "px4" else 7  # take-off, 4 waypoints, land; and ArduPilot's seq 0, home
    assert f"downloaded from system 1 ({'PX4' if flavour == 'px4' else 'ArduPilot'}): mission {held} item(s), " \
           "geofence 0 item(s), rally points 0 item(s)" in out
    r = json.loads(report.read_text())
    assert r["mission"] == "vehicle-mission" and r["ending"] == "finished" and r["reached"]
    assert r["waypoints_reached"] == r["waypoints"] == waypoints == 4
    assert [f"waypoint {k}/4 reached" in out for k in range(1, 4)] == [True] * 3 and "last waypoint reached" in out
    assert not r["collided"]
    # the log re-flies as it flew: its sidecar holds the mission downloaded, and the download's line
    sidecar = json.loads((tmp_path / "f.json").read_text())
    assert "downloaded from system 1" in sidecar["flight"]["mission"]["description"]
    assert main(["replay", str(tmp_path / "f.tlog"), "--check"]) == 0


@pytest.mark.flight
@pytest.mark.slow  # 13-28 s; the held mission itself is flown in every run by the mavwp flights
async def test_the_held_fence_and_exclusions_are_the_known_world(tmp_path, capsys) -> None:
    """qgc-field.plan goes up with `companion mission upload` (its inclusion circle and two exclusion zones as
    the vehicle's geofence); `fly --connect` brings them back as the world the planner knows, and flies at the
    speed --settings gives."""
    settings = tmp_path / "slow.json"
    settings.write_text(json.dumps({"vehicle": {"max_speed": 3.0}}))

    def side(port: int, sim: SimShell) -> None:
        url = f"udpin://127.0.0.1:{port}"
        assert main(["mission", "upload", str(MISSIONS / "qgc-field.plan"), "--connect", url]) == 0
        code = main(["fly", "--connect", url, "--lockstep", "--log", str(tmp_path / "f.tlog"), "--report",
                     str(tmp_path / "r.json"), "--connect-timeout", "20", "--settings", str(settings)])
        assert code == 0, capsys.readouterr()

    await with_sim("px4", side)
    out = capsys.readouterr().out
    assert "downloaded from system 1 (PX4): mission 5 item(s), geofence 6 item(s), rally points 0 item(s)" in out
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["reached"] and r["waypoints_reached"] == r["waypoints"] == 4  # three, and the return home
    assert not r["collided"] and 2.0 < r["max_speed_m_s"] <= 3.0 * 1.1  # the plan's hoverSpeed 4 m/s gave way
    flown = parse_mission(json.loads((tmp_path / "f.json").read_text())["flight"]["mission"])  # as the log has it
    plan = load_mission(MISSIONS / "qgc-field.plan")
    # the inclusion circle, the exclusion circle and polygon, each where the plan has it to MISSION_ITEM_INT's 1e-7
    # degrees (~1 cm)
    assert near(flown.world.fence.model_dump(), plan.world.fence.model_dump())
    assert near([z.model_dump() for z in flown.world.exclusions], [z.model_dump() for z in plan.world.exclusions])


def near(got, want, tolerance_m: float = 0.02) -> bool:
    if isinstance(want, dict):
        return got.keys() == want.keys() and all(near(got[k], want[k], tolerance_m) for k in want)
    if isinstance(want, list | tuple):
        return len(got) == len(want) and all(near(g, w, tolerance_m) for g, w in zip(got, want, strict=True))
    if isinstance(want, float):
        return math.isclose(got, want, abs_tol=tolerance_m)
    return got == want


@pytest.mark.flight
@pytest.mark.parametrize("flavour", FLAVOURS)
async def test_a_vehicle_that_holds_no_mission_is_refused_in_one_line_and_never_armed(flavour, capsys) -> None:
    def side(port: int, sim: SimShell) -> int:
        code = main(["fly", "--connect", f"udpin://127.0.0.1:{port}", "--lockstep", "--no-log"])
        assert [c for c in sim.truth.mode_changes if c.from_phase == "disarmed"] == []  # never armed
        return code

    code = await with_sim(flavour, side)
    out, err = capsys.readouterr()
    assert code == 2
    name = "PX4" if flavour == "px4" else "ArduPilot"
    assert err.startswith(f"companion: error: system 1 ({name}) on udpin://127.0.0.1:") and err.count("\n") == 1
    assert "holds no mission: upload one first" in err
    assert f"downloaded from system 1 ({name}): mission" in out and "arm" not in out.lower()


# -- the vehicle's lists read as a mission (no sockets) ----------------------------------------------------


def field_plan_lists():
    return qgc.plan_lists(read_json(MISSIONS / "qgc-field.plan"), "qgc-field.plan")


def test_the_held_lists_are_the_mission_their_plan_is() -> None:
    """The vehicle's lists read as the plan they came from: the same route, altitude, fence and exclusions about the
    same home, and no obstacle beyond them (the rest is the sensor's)."""
    held, plan = held_mission(field_plan_lists(), "system 1 (PX4)"), load_mission(MISSIONS / "qgc-field.plan")
    assert held.name == "vehicle-mission" and held.home == plan.home and held.start == plan.start
    assert held.waypoints == plan.waypoints and held.altitude == plan.altitude
    assert held.world.fence == plan.world.fence and held.world.exclusions == plan.world.exclusions
    assert held.world.bounds == plan.world.bounds and held.world.obstacles == []


def test_the_held_rally_points_are_the_missions_with_their_altitudes() -> None:
    plan = read_json(MISSIONS / "qgc-rally.plan")
    held, want = held_mission(qgc.plan_lists(plan, "qgc-rally.plan"), "system 1 (PX4)"), \
        load_mission(MISSIONS / "qgc-rally.plan")
    assert held.rally_points == want.rally_points and len(held.rally_points) == 2  # --on-finish return goes there


def test_without_a_fence_the_bounds_are_the_box_round_the_points_and_a_margin() -> None:
    lists = field_plan_lists()
    held = held_mission(qgc.VehicleLists(lists.home, lists.mission, [], []), "system 1 (PX4)")
    points = [held.start, *held.waypoints]
    (south, west), (north, east) = held.world.bounds
    assert south == pytest.approx(min(p[0] for p in points) - qgc.BOUNDS_MARGIN_M, abs=1e-3)
    assert north == pytest.approx(max(p[0] for p in points) + qgc.BOUNDS_MARGIN_M, abs=1e-3)
    assert west == pytest.approx(min(p[1] for p in points) - qgc.BOUNDS_MARGIN_M, abs=1e-3)
    assert east == pytest.approx(max(p[1] for p in points) + qgc.BOUNDS_MARGIN_M, abs=1e-3)
    assert held.world.fence is None and held.world.exclusions == []


def test_an_item_the_companion_cannot_fly_is_named_by_its_seq_on_the_vehicle() -> None:
    lists = field_plan_lists()
    named = [qgc.Item(f"seq {k + 1}", False, it.command, it.frame, it.params) for k, it in enumerate(lists.mission)]
    # a waypoint above terrain: refused without terrain data (issue 19 keeps it so)
    terrain = qgc.Item("seq 3", False, 16, 10, (0.0, 0.0, 0.0, 0.0, *FIRST_WAYPOINT, 12.0))
    with pytest.raises(MissionError) as err:
        held_mission(qgc.VehicleLists(lists.home, named[:2] + [terrain] + named[2:], [], []), "system 1 (ArduPilot)")
    assert str(err.value).startswith("system 1 (ArduPilot): seq 3.frame: altitude above terrain")
    assert "$.mission" not in str(err.value)


def test_settings_replace_the_defaults_and_a_bad_one_is_refused_naming_its_file(tmp_path) -> None:
    good = tmp_path / "s.json"
    good.write_text(json.dumps({"planner": {"algorithm": "dstar"}, "vehicle": {"max_speed": 3.0}}))
    held = held_mission(field_plan_lists(), "system 1 (PX4)", read_settings(good))
    assert held.planner.algorithm == "dstar" and held.vehicle.max_speed == 3.0
    assert held.sensor == load_mission(MISSIONS / "qgc-field.plan").sensor  # what the file does not say: defaults
    # a whole mission of ours gives its blocks, not its route
    fig6 = held_mission(field_plan_lists(), "system 1 (PX4)", read_settings(MISSIONS / "paper-fig6.json"))
    assert fig6.planner == load_mission(MISSIONS / "paper-fig6.json").planner
    assert fig6.waypoints == held.waypoints
    for doc, says in (({"planner": {"step": 0}}, "$.planner.step"), ({"waypoint": [[1, 2]]}, "$.waypoint: is no "
                                                                                                "setting")):
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(doc))
        with pytest.raises(MissionError) as err:
            read_settings(bad)
        assert str(err.value).startswith(f"{bad}: {says}")


@pytest.mark.parametrize(("argv", "says"), [
    (["fly", "--no-log"], "no mission: name a mission file, or --connect URL to fly the mission the vehicle holds"),
    (["fly", str(MISSIONS / "paper-fig6.json"), "--no-log", "--settings", "s.json"],
     "--settings applies to the vehicle's mission"),
    (["fly", "--connect", "udpin://127.0.0.1:9", "--no-log", "--settings", "missing.json"],
     "missing.json: no such file"),
])
def test_a_flight_without_a_mission_or_with_misplaced_settings_is_refused_before_any_socket(argv, says,
                                                                                            capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("companion: error: ") and says in err and err.count("\n") == 1


def test_a_vehicle_that_does_not_answer_is_one_line_and_exit_1(capsys) -> None:
    port = free_port()
    code = main(["fly", "--connect", f"udpin://127.0.0.1:{port}", "--no-log", "--connect-timeout", "0.3"])
    assert code == 1
    assert capsys.readouterr().err == ("companion: error: the vehicle's mission was not downloaded: no autopilot "
                                       f"heartbeat on udpin://127.0.0.1:{port} within 0.3 s\n")
