"""Fences and rally points through every format: a .plan's, Mission Planner's .waypoints with its .fen and .rally
beside it (known by its header whatever the suffix), and `companion convert` writing them back out."""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import warnings
from pathlib import Path

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.commands.cli import main
from companion.world import geodesy
from companion.world.load import convert, load_mission, vehicle_lists
from companion.world.mission import MissionError, MissionWarning
from tests.conftest import MISSIONS

MP_SET = MISSIONS / "mp-rally.waypoints"
RALLY_PLAN = MISSIONS / "qgc-rally.plan"


def lat_lon_lines(path):
    return [tuple(float(f) for f in line.split()) for line in path.read_text().splitlines() if not line.startswith("#")]


def test_a_mission_planner_set_is_its_waypoints_with_the_fence_and_rally_points_beside_it():
    with pytest.warns(MissionWarning) as caught:
        m = load_mission(MP_SET)
    said = [str(w.message) for w in caught]
    assert said == [f"{MP_SET}: read with {MP_SET.with_suffix('.fen')} beside it",
                    f"{MP_SET}: read with {MP_SET.with_suffix('.rally')} beside it"]
    ref = geodesy.Reference(m.home.lat, m.home.lon)
    back_point, *ring = lat_lon_lines(MP_SET.with_suffix(".fen"))
    assert ring[0] == ring[-1] and back_point == (m.home.lat, m.home.lon)  # closed, after the return point
    assert [tuple(p) for p in m.world.fence.points] == [ref.project(*p) for p in ring[:-1]]
    rally = [line.split("\t") for line in MP_SET.with_suffix(".rally").read_text().splitlines()[1:]]
    assert [(r.at, r.altitude) for r in m.rally_points] == [(ref.project(float(r[1]), float(r[2])), float(r[3]))
                                                              for r in rally]
    assert m.geofence_breach(m.start) is None and m.nearest_rally((75.0, 5.0)) == m.rally_points[0]


def test_a_waypoint_file_is_known_by_its_header_whatever_its_suffix(tmp_path, capsys):
    txt = tmp_path / "survey.txt"
    shutil.copy(MP_SET, txt)  # Mission Planner saves .waypoints or .txt; no fence or rally beside this one
    m = load_mission(txt)
    assert m.world.fence is None and m.rally_points == [] and len(m.waypoints) == 4
    (tmp_path / "notes.txt").write_text("shopping list\n")
    with pytest.raises(MissionError, match=r"notes.txt: line 1: is not a mission file: a Mission Planner waypoint "
                                           r'file starts "QGC WPL 110"'):
        load_mission(tmp_path / "notes.txt")
    with pytest.raises(MissionError, match=r"mp-rally.fen: is a Mission Planner fence or rally file, not a mission"):
        load_mission(MP_SET.with_suffix(".fen"))
    assert main(["plan", str(txt)]) == 0


@pytest.mark.parametrize(("fen", "rally", "error"), [
    ("47.3977 8.5456\n47.3978 8.5457\n47.3979 8.5456\n", None, r"fen: line 3: needs the return point and at least 3"),
    ("47.3977 8.5456 9\n", None, r'fen: line 1: must be "latitude longitude"'),
    (None, "RALLY 47.3978 8.5457 20 0 0\n", r"rally: line 1: must be RALLY LAT LON ALT BREAK_ALT LAND_DIR FLAGS"),
    (None, "RALLY 47.3978 8.5457 20 0 0 28\n", r"rally: line 1 column 7 \(flags\): an altitude above the EKF "
     r"origin or terrain is not supported"),
])
def test_a_broken_fence_or_rally_file_is_refused_naming_its_line(tmp_path, fen, rally, error):
    shutil.copy(MP_SET, tmp_path / "m.waypoints")
    for suffix, text in ((".fen", fen), (".rally", rally)):
        if text is not None:
            (tmp_path / "m").with_suffix(suffix).write_text(text)
    with warnings.catch_warnings(), pytest.raises(MissionError, match=error):
        warnings.simplefilter("ignore", MissionWarning)
        load_mission(tmp_path / "m.waypoints")


def test_a_rally_altitude_in_amsl_is_taken_above_home_and_the_ral_suffix_is_read_too(tmp_path):
    shutil.copy(MP_SET, tmp_path / "m.waypoints")
    (tmp_path / "m.ral").write_text("RALLY 47.39846146 8.54572686 508 0 0 4\n")  # ALT_FRAME_VALID, frame 0: AMSL
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MissionWarning)
        m = load_mission(tmp_path / "m.waypoints")
    assert m.rally_points[0].altitude == pytest.approx(508 - 488)


def test_convert_writes_the_fence_and_rally_points_beside_a_waypoint_file_and_reads_them_back(tmp_path, capsys):
    out = tmp_path / "set.waypoints"
    assert main(["convert", str(RALLY_PLAN), str(out)]) == 0
    err = capsys.readouterr().err
    assert "1 exclusion zone(s) left out" in err and f"wrote {out.with_suffix('.fen')} beside it" in err
    assert out.with_suffix(".rally").read_text().splitlines()[1].startswith("RALLY\t")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MissionWarning)
        back, plan = load_mission(out), load_mission(RALLY_PLAN)
    assert back.world.fence == plan.world.fence and back.rally_points == plan.rally_points
    assert back.world.exclusions == [] and len(plan.world.exclusions) == 1
    assert main(["convert", str(RALLY_PLAN), str(tmp_path / "again.plan")]) == 0  # a plan holds all three
    again = json.loads((tmp_path / "again.plan").read_text())
    source = json.loads(RALLY_PLAN.read_text())
    assert again["rallyPoints"]["points"] == source["rallyPoints"]["points"]
    assert [p["polygon"] for p in again["geoFence"]["polygons"]] == [p["polygon"] for p in
                                                                      source["geoFence"]["polygons"]]


# -- the property: .plan -> JSON -> .waypoints -> .plan keeps every supported item --------------------------

HOME = geodesy.Reference(47.397742, 8.545594)
TOLERANCE_M = 0.01


def ring(center, radius_m, corners, turn):
    cx, cy = center
    return [(cx + radius_m * math.cos(turn + 2 * math.pi * k / corners),
             cy + radius_m * math.sin(turn + 2 * math.pi * k / corners)) for k in range(corners)]


def point_in(radius_m):
    return st.tuples(st.floats(-radius_m, radius_m), st.floats(-radius_m, radius_m))


@st.composite
def plans(draw):
    """A QGC plan: take-off, waypoints, land, an inclusion polygon round them, an exclusion zone and rally
    points, at one altitude (the model flies one)."""
    radius = draw(st.floats(80.0, 400.0))
    fence = ring((0.0, 0.0), radius, draw(st.integers(3, 8)), draw(st.floats(0.0, math.pi)))
    inner = radius * math.cos(math.pi / 3) - 5.0  # inside the smallest polygon (a triangle) by 5 m
    waypoints = draw(st.lists(point_in(inner / math.sqrt(2)), min_size=1, max_size=5))
    rally = draw(st.lists(st.tuples(point_in(inner / math.sqrt(2)), st.floats(5.0, 120.0)), max_size=4))
    zone_center, zone_radius = draw(point_in(inner / 2)), draw(st.floats(2.0, 20.0))
    zone = ring(zone_center, zone_radius, 4, 0.0)
    clear = zone_radius + 1.5 + 0.1  # vehicle radius + safety margin, and a little
    assume(all(math.dist(p, zone_center) > clear for p in [(0.0, 0.0), *waypoints, *(r for r, _ in rally)]))
    altitude = draw(st.floats(2.0, 120.0))

    def ll(p):
        return list(HOME.reproject(*p))

    def item(command, at, alt):
        return {"AMSLAltAboveTerrain": None, "Altitude": alt, "AltitudeMode": 1, "autoContinue": True,
                "command": command, "doJumpId": 1, "frame": 3, "params": [0, 0, 0, None, *at, alt],
                "type": "SimpleItem"}

    items = [item(22, [None, None], altitude)] + [item(16, ll(w), altitude) for w in waypoints]
    return {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
            "mission": {"items": items, "plannedHomePosition": [HOME.lat_deg, HOME.lon_deg, 400.0],
                        "hoverSpeed": 5, "version": 2},
            "geoFence": {"version": 2, "circles": [], "polygons": [
                {"inclusion": True, "version": 1, "polygon": [ll(p) for p in fence]},
                {"inclusion": False, "version": 1, "polygon": [ll(p) for p in zone]}]},
            "rallyPoints": {"version": 2, "points": [[*ll(p), alt] for p, alt in rally]}}


def close(a, b):
    return len(a) == len(b) and all(math.dist(p, q) < TOLERANCE_M for p, q in zip(a, b, strict=True))


@settings(max_examples=25, deadline=None)
@given(plan=plans())
def test_plan_to_json_to_waypoints_to_plan_keeps_the_waypoints_fence_and_rally_points(plan):
    with tempfile.TemporaryDirectory() as folder:  # one per example: no file left beside from the one before
        round_trip(Path(folder), plan)


def round_trip(tmp_path, plan):
    source = tmp_path / "source.plan"
    source.write_text(json.dumps(plan))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MissionWarning)
        convert(source, tmp_path / "mission.json")
        notes = convert(tmp_path / "mission.json", tmp_path / "set.waypoints")
        convert(tmp_path / "set.waypoints", tmp_path / "back.plan")
        first, back = load_mission(source), load_mission(tmp_path / "back.plan")
        through_json = load_mission(tmp_path / "mission.json")
    assert "a .fen holds one inclusion polygon: 1 exclusion zone(s) left out" in notes  # Mission Planner's limit
    assert close(through_json.world.exclusions[0].points, first.world.exclusions[0].points)
    assert close(back.waypoints, first.waypoints) and back.altitude == pytest.approx(first.altitude)
    assert close(back.world.fence.points, first.world.fence.points)
    assert close([r.at for r in back.rally_points], [r.at for r in first.rally_points])
    assert [r.altitude for r in back.rally_points] == pytest.approx([r.altitude for r in first.rally_points])


def test_convert_says_when_a_fence_or_rally_file_of_another_mission_lies_beside_its_output(tmp_path, capsys):
    (tmp_path / "set.rally").write_text("RALLY 47.39846146 8.54572686 20 0 0 0\n")
    assert main(["convert", str(MISSIONS / "qgc-box.plan"), str(tmp_path / "set.waypoints")]) == 0
    assert f"{tmp_path / 'set.rally'} lies beside it and will be read with it" in capsys.readouterr().err


def test_a_waypoint_file_uploads_with_the_fence_and_rally_points_beside_it():
    lists = vehicle_lists(MP_SET)
    ring = lat_lon_lines(MP_SET.with_suffix(".fen"))[1:-1]  # no return point, not closed
    assert [(it.command, it.params[0], *it.params[4:6]) for it in lists.fence] == \
        [(M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, float(len(ring)), *p) for p in ring]
    assert [(it.command, it.frame, it.params[6]) for it in lists.rally] == \
        [(M.MAV_CMD_NAV_RALLY_POINT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, 20.0),
         (M.MAV_CMD_NAV_RALLY_POINT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, 15.0)]
    assert len(lists.mission) == 5  # take-off, 3 waypoints, return: the file's items as written
