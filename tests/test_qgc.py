"""Missions from QGroundControl (.plan), Mission Planner (.waypoints) and in latitude/longitude.

What a user relies on: a plan made to QGC's documented format loads as a mission where it is on the map,
refuses what it cannot fly with one line naming the item, converts to our JSON and back without moving a
waypoint (1 cm) or the fence (exactly), and flies in the built-in sim to its waypoints where they are on
the map even when the vehicle's home is elsewhere than the plan's.
"""

import copy
import json
import math
import tempfile
import warnings
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.commands.cli import main
from companion.flight.vocabulary import Action, Phase
from companion.sim.autopilot import Autopilot
from companion.world import geodesy, qgc
from companion.world.load import load_mission
from companion.world.mission import MissionError, MissionWarning, parse_mission
from tests.conftest import MISSIONS
from tests.lockstep import fly_against_the_sim

BOX = MISSIONS / "qgc-box.plan"
FIELD = MISSIONS / "qgc-field.plan"


def plan_doc(path=BOX):
    return json.loads(path.read_text())


def write_plan(tmp_path, plan, name="edited.plan"):
    path = tmp_path / name
    path.write_text(json.dumps(plan))
    return path


def metres(a, b):
    """Distance between two (lat, lon) points, m."""
    return math.hypot(*geodesy.Reference(*a).project(*b))


def refused(capsys, argv, *needles):
    assert main(argv) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# -- the projection ------------------------------------------------------------------------------------------


def test_a_map_point_lands_where_the_vehicles_own_frame_puts_it_whatever_the_reference():
    home = geodesy.Reference(47.397742, 8.545594)
    origin = geodesy.Reference(*home.reproject(-700.0, 1200.0))  # a vehicle whose EKF origin is 1.4 km away
    to_vehicle = geodesy.Shift(home, origin)
    for lat, lon in [home.reproject(n, e) for n, e in ((0, 0), (150, -80), (-400, 900), (2500, 2500))]:
        assert math.dist(to_vehicle(*home.project(lat, lon)), origin.project(lat, lon)) < 1e-6
        assert math.dist(geodesy.Shift(origin, home)(*origin.project(lat, lon)), home.project(lat, lon)) < 1e-6
    # PX4's sphere: north along the meridian is R * dlat exactly (R = 6 371 000 m)
    north, east = home.project(47.397742 + 0.01, 8.545594)
    assert north == pytest.approx(6371000.0 * math.radians(0.01), abs=1e-6) and abs(east) < 1e-9


def test_the_sims_affine_shift_stays_within_a_millimetre_of_the_exact_one():
    home = geodesy.Reference(47.397742, 8.545594)
    exact = geodesy.Shift(geodesy.Reference(*home.reproject(600.0, -800.0)), home)  # references 1 km apart
    fast = exact.affine()
    for n in range(-2000, 2001, 400):
        for e in range(-2000, 2001, 400):
            assert math.dist(fast(n, e), exact(n, e)) < 1e-3


def test_the_home_flag_is_checked():
    assert geodesy.parse_lat_lon_alt("47.39, 8.54, 488") == (47.39, 8.54, 488.0)
    for bad in ("47.39", "91,8", "47,181", "a,b", "47,8,nan"):
        with pytest.raises(ValueError):
            geodesy.parse_lat_lon_alt(bad)


# -- reading plans -------------------------------------------------------------------------------------------


def test_a_plan_is_a_mission_about_its_planned_home_named_after_the_file():
    plan = plan_doc()
    m = load_mission(BOX)
    lat0, lon0, alt0 = plan["mission"]["plannedHomePosition"]
    assert m.name == "qgc-box" and (m.home.lat, m.home.lon, m.home.alt) == (lat0, lon0, alt0)
    assert m.start == (0.0, 0.0) and m.altitude == 10
    ref = geodesy.Reference(lat0, lon0)
    goal = plan["mission"]["items"][1]["params"][4:6]
    assert math.dist(m.waypoints[0], ref.project(*goal)) < 1e-9 and len(m.waypoints) == 1  # the land is the goal
    # the inclusion fence is the world: its bounding box, the rest of the box a known obstacle
    inclusion, exclusion = plan["geoFence"]["polygons"]
    fence = [ref.project(*p) for p in inclusion["polygon"]]
    assert m.world.bounds == ((min(p[0] for p in fence), min(p[1] for p in fence)),
                              (max(p[0] for p in fence), max(p[1] for p in fence)))
    assert m.world.obstacles == []  # the exclusion is a no-fly zone: a known obstacle as tall as the sky
    box = m.world.exclusions[0]
    assert [tuple(p) for p in box.points] == [ref.project(*p) for p in exclusion["polygon"]]
    assert m.shapes(known_only=True)[0].name == "exclusion zone 0 (polygon)"
    outside = m.shapes(known_only=True)[-1]
    (x0, y0), (x1, y1) = m.world.bounds
    assert outside.distance((x1 - 1.0, y1 - 1.0)) < 0  # the fence's north-east corner is cut off: no-fly
    assert outside.distance((50.0, -50.0)) > 0 and outside.distance((0.0, 0.0)) > 1.5  # inside: flyable


def test_a_plan_with_amsl_altitudes_a_circle_fence_and_a_return(tmp_path):
    m = load_mission(FIELD)
    plan = plan_doc(FIELD)
    assert m.altitude == pytest.approx(500.0 - plan["mission"]["plannedHomePosition"][2])  # AMSL -> above home
    assert m.waypoints[-1] == (0.0, 0.0) and len(m.waypoints) == 4  # RETURN_TO_LAUNCH: back home round obstacles
    assert m.vehicle.max_speed == plan["mission"]["hoverSpeed"]
    assert m.world.fence.type == "circle" and m.world.fence.radius == 60
    assert [z.type for z in m.world.exclusions] == ["polygon", "circle"] and m.world.obstacles == []
    assert main(["plan", str(FIELD), "--plot", str(tmp_path / "field.png")]) == 0  # the fence drawn as known
    assert (tmp_path / "field.png").stat().st_size > 0


def test_a_plan_without_a_fence_flies_in_the_box_round_its_points(tmp_path, capsys):
    plan = plan_doc()
    del plan["geoFence"]
    path = write_plan(tmp_path, plan)
    assert main(["plan", str(path)]) == 0
    assert "warning" not in capsys.readouterr().err
    m = load_mission(path)
    (x0, y0), (x1, y1) = m.world.bounds
    assert m.world.fence is None and m.world.obstacles == []
    assert (x0, y0) == pytest.approx((-20, m.waypoints[0][1] - 20), abs=1e-3)
    assert (x1, y1) == pytest.approx((m.waypoints[0][0] + 20, 20), abs=1e-3)


def test_a_plans_rally_points_are_kept_with_their_altitudes_and_widen_the_box(tmp_path):
    plan = plan_doc()
    del plan["geoFence"]
    home = plan["mission"]["plannedHomePosition"]
    ref = geodesy.Reference(home[0], home[1])
    plan["rallyPoints"]["points"] = [[*ref.reproject(-30.0, 10.0), 25.0]]  # as QGC writes one: [lat, lon, alt]
    m = load_mission(write_plan(tmp_path, plan))
    (x0, _), _ = m.world.bounds
    assert math.dist(m.rally_points[0].at, (-30.0, 10.0)) < 1e-6 and m.rally_points[0].altitude == 25.0
    assert x0 == pytest.approx(-50.0, abs=1e-3)  # the box holds the rally point too, 20 m round
    with pytest.raises(MissionError, match=r"rallyPoints.points\[0\]: must be \[latitude, longitude, altitude"):
        plan["rallyPoints"]["points"] = [{"coordinate": [47.398, 8.545, 20], "frame": 3}]
        load_mission(write_plan(tmp_path, plan))


@pytest.mark.parametrize("kind", ["survey", "CorridorScan", "StructureScan"])
def test_complex_items_are_refused_naming_the_item(capsys, tmp_path, kind):
    plan = plan_doc()
    plan["mission"]["items"].insert(1, {"type": "ComplexItem", "complexItemType": kind, "version": 5,
                                        "polygon": [[47.39, 8.54], [47.40, 8.54], [47.40, 8.55]]})
    path = write_plan(tmp_path, plan)
    refused(capsys, ["plan", str(path)], str(path), "$.mission.items[1]", repr(kind), "not supported")


@pytest.mark.parametrize("change, where, says", [
    (lambda p: p["mission"]["items"][1].update(frame=10), "$.mission.items[1].frame", "above terrain"),
    (lambda p: p["mission"]["items"][1].update(command=84), "$.mission.items[1].command", "NAV_VTOL_TAKEOFF (84)"),
    (lambda p: p["mission"]["items"].append(copy.deepcopy(p["mission"]["items"][1])), "$.mission.items[3]",
     "after MAV_CMD_NAV_LAND"),
    (lambda p: p["mission"].update(plannedHomePosition=[47.39, 8.54]), "$.mission.plannedHomePosition", "AMSL"),
    (lambda p: p.update(fileType="Mission"), "$.fileType", '"Plan"'),
    (lambda p: p["geoFence"]["polygons"][1].update(inclusion=True), "$.geoFence.polygons[1]",
     "second inclusion fence"),
    # a waypoint inside the exclusion: the error is the plan's, at the item
    (lambda p: p["mission"]["items"][1]["params"].__setitem__(slice(4, 6), p["geoFence"]["polygons"][1]["polygon"][0]),
     "$.mission.items[1].params[4]", "inflated area"),
    (lambda p: p["mission"].update(hoverSpeed=80), "$.mission.hoverSpeed", "less than or equal to 30"),
])
def test_what_cannot_fly_is_refused_in_one_line_at_its_place_in_the_plan(capsys, tmp_path, change, where, says):
    plan = plan_doc()
    change(plan)
    refused(capsys, ["plan", str(write_plan(tmp_path, plan))], where, says)


def test_each_waypoint_keeps_its_altitude_and_a_speed_change_is_its_legs(tmp_path):
    plan = plan_doc()
    items = plan["mission"]["items"]
    second = copy.deepcopy(items[1])
    second["params"][4:7] = [items[1]["params"][4] - 0.0002, items[1]["params"][5], 25]
    items.insert(1, second)  # a waypoint at 25 m before the goal at 10 m
    items.insert(1, {"type": "SimpleItem", "command": 178, "frame": 2, "params": [1, 3, -1, 0, 0, 0, 0],
                     "autoContinue": True, "doJumpId": 9})
    m = load_mission(write_plan(tmp_path, plan))
    assert m.altitude == 25 and m.altitudes == [25, 10] and len(m.waypoints) == 2
    assert m.tasks[0].leg[0].kind == "speed" and m.tasks[0].leg[0].speed == 3
    assert m.tasks[0].leg[0].source == "$.mission.items[1]" and not m.tasks[1].leg


def test_a_mission_planner_waypoints_file_is_a_mission(tmp_path):
    ref = geodesy.Reference(-35.363261, 149.165230)
    (la, lo), (lb, lb2) = ref.reproject(30.0, 0.0), ref.reproject(30.0, 25.0)
    text = "QGC WPL 110\n" + "\n".join("\t".join(map(str, row)) for row in [
        (0, 1, 0, 16, 0, 0, 0, 0, -35.363261, 149.165230, 584.0, 1),
        (1, 0, 3, 22, 0, 0, 0, 0, 0, 0, 15, 1),
        (2, 0, 3, 16, 0, 0, 0, 0, la, lo, 15, 1),
        (3, 0, 3, 16, 0, 0, 0, 0, lb, lb2, 15, 1),
        (4, 0, 3, 20, 0, 0, 0, 0, 0, 0, 0, 1)]) + "\n"
    path = tmp_path / "cmac.waypoints"
    path.write_text(text)
    m = load_mission(path)
    assert m.name == "cmac" and m.altitude == 15 and m.home.alt == 584.0
    assert [tuple(round(c, 6) for c in w) for w in m.waypoints] == [(30.0, 0.0), (30.0, 25.0), (0.0, 0.0)]
    path.write_text(text.replace("\t22\t", "\t84\t"))
    with pytest.raises(MissionError, match=r"line 3 column 4 \(command\): MAV_CMD_NAV_VTOL_TAKEOFF"):
        load_mission(path)


# -- our missions in latitude/longitude ----------------------------------------------------------------------


def global_mission(**changes):
    ref = geodesy.Reference(47.397742, 8.545594)
    ll = [dict(zip(("lat", "lon"), ref.reproject(n, e), strict=True)) for n, e in ((0, 0), (40, 10), (20, 15))]
    doc = {"name": "global", "home": {"lat": 47.397742, "lon": 8.545594, "alt": 488.0},
           "start": ll[0], "waypoints": [ll[1], [20, 30]],  # lat/lon and metres mixed
           "world": {"bounds": [[-10, -10], [50, 40]],
                     "obstacles": [{"type": "circle", "center": ll[2], "radius": 2.0, "known": True}]}}
    doc.update(changes)
    return doc


def test_points_in_latitude_longitude_are_metres_about_home():
    m = parse_mission(global_mission())
    assert math.dist(m.waypoints[0], (40, 10)) < 1e-6 and m.waypoints[1] == (20, 30)
    assert math.dist(m.world.obstacles[0].center, (20, 15)) < 1e-6
    assert parse_mission(json.loads(json.dumps(m.model_dump(mode="json")))) == m  # what the log's sidecar keeps


@pytest.mark.parametrize("doc, where, says", [
    (global_mission(home=None) | {"home": {"lat": 47.4}}, "$.home.lon", "missing"),
    ({k: v for k, v in global_mission().items() if k != "home"}, "$.start", "needs the mission's home"),
    (global_mission(waypoints=[{"lat": 48.0, "lon": 8.5}]), "$.waypoints[0]", "km from home"),
    (global_mission(waypoints=[{"lat": 47.4, "lon": 190}]), "$.waypoints[0].lon", "[-180, 180]"),
])
def test_bad_global_points_are_refused_naming_them(doc, where, says):
    with pytest.raises(MissionError) as err:
        parse_mission(doc)
    assert err.value.path == where and says in str(err.value)


# -- convert -------------------------------------------------------------------------------------------------


def test_plan_to_mission_to_plan_keeps_the_waypoints_and_the_fence(tmp_path, capsys):
    assert main(["convert", str(BOX), str(tmp_path / "box.json")]) == 0
    assert main(["convert", str(tmp_path / "box.json"), str(tmp_path / "box.plan")]) == 0
    before, after = plan_doc(), plan_doc(tmp_path / "box.plan")
    assert after["geoFence"] == before["geoFence"]  # exactly: the lat/lon as given
    wps = [i["params"][4:7] for i in before["mission"]["items"] if i["command"] == 16]
    assert [i["params"][4:7] for i in after["mission"]["items"] if i["command"] == 16] == wps
    assert after["mission"]["plannedHomePosition"] == before["mission"]["plannedHomePosition"]
    # the mission in between, in metres, puts every waypoint within 1 cm of where the plan has it
    mission = load_mission(tmp_path / "box.json")
    ref = geodesy.Reference(mission.home.lat, mission.home.lon)
    for w, (lat, lon, _) in zip(mission.waypoints, wps, strict=True):
        assert metres(ref.reproject(*w), (lat, lon)) < 0.01
    again, first = load_mission(tmp_path / "box.plan"), load_mission(BOX)
    assert (again.home, again.start, again.waypoints, again.altitude, again.world) == \
        (first.home, first.start, first.waypoints, first.altitude, first.world)


def test_a_metric_mission_becomes_a_plan_with_a_home_and_comes_back_within_a_centimetre(tmp_path, capsys):
    source = tmp_path / "fig6.json"
    doc = json.loads((MISSIONS / "paper-fig6.json").read_text())
    doc["world"]["obstacles"].append({"type": "polygon", "points": [[10, 60], [20, 60], [15, 70]], "known": True})
    source.write_text(json.dumps(doc))
    refused(capsys, ["convert", str(source), str(tmp_path / "fig6.plan")], "$.home", "--home")
    refused(capsys, ["convert", str(source), str(tmp_path / "fig6.plan"), "--home", "47.39"], "--home")
    refused(capsys, ["convert", str(source), str(tmp_path / "fig6.txt"), "--home", "47.39,8.54,400"], ".txt")
    assert main(["convert", str(source), str(tmp_path / "with-home.json"), "--home", "47.397742,8.545594,488"]) == 0
    assert main(["convert", str(source), str(tmp_path / "fig6.plan"), "--home", "47.397742,8.545594,488",
                 "--drop-unknown-obstacles"]) == 0  # without the flag refused: tests/test_cli_errors.py
    assert "not known before take-off (large box)" in capsys.readouterr().err  # a plan holds what is known
    assert main(["convert", str(tmp_path / "fig6.plan"), str(tmp_path / "back.json")]) == 0
    back, original = load_mission(tmp_path / "back.json"), load_mission(source.parent / "with-home.json")
    assert back.start == (0, 0)  # the plan's home is the take-off point: the metres start there now

    def on_map(m, points):  # the same place on the map, whichever origin the metres have
        ref = geodesy.Reference(m.home.lat, m.home.lon)
        return [ref.reproject(*p) for p in points]

    pairs = [([back.start, *back.waypoints], [original.start, *original.waypoints]),
             (back.world.exclusions[0].points, original.world.obstacles[1].points),  # a no-fly zone now
             (back.world.fence.points, [(105, -5), (105, 105), (-5, 105), (-5, -5)])]  # the bounds: the plan's fence
    for mine, theirs in pairs:
        for a, b in zip(on_map(back, mine), on_map(original, theirs), strict=True):
            assert metres(a, b) < 0.01


def test_a_plan_becomes_a_mission_planner_file_and_back(tmp_path, capsys):
    assert main(["convert", str(FIELD), str(tmp_path / "field.waypoints")]) == 0
    err = capsys.readouterr().err  # a .fen holds one inclusion polygon (and there are no rally points)
    assert "2 exclusion zone(s) left out" in err and "the circular fence is left out" in err
    assert not (tmp_path / "field.fen").exists() and not (tmp_path / "field.rally").exists()
    back, plan = load_mission(tmp_path / "field.waypoints"), load_mission(FIELD)
    assert back.altitude == plan.altitude and len(back.waypoints) == len(plan.waypoints)
    assert all(math.dist(a, b) < 0.01 for a, b in zip(back.waypoints, plan.waypoints, strict=True))


# -- the sim on the map --------------------------------------------------------------------------------------


def test_the_sim_reports_its_global_position_consistently_with_its_local_one():
    mission = parse_mission(global_mission())
    home = (*geodesy.Reference(47.397742, 8.545594).reproject(8.0, 12.0), 490.0)
    ap = Autopilot(mission, "px4", home=home)
    hp, origin = ap.build(M.MAVLINK_MSG_ID_HOME_POSITION), ap.build(M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
    assert (hp.latitude, hp.longitude, hp.altitude) == (origin.latitude, origin.longitude, origin.altitude)
    assert metres((hp.latitude * 1e-7, hp.longitude * 1e-7), home[:2]) < 0.01 and hp.altitude == 490000
    assert math.dist(ap.world.spawn, (8.0, 12.0)) < 0.01  # it stands where its home is on the mission's map
    ap.vehicle.north_m, ap.vehicle.east_m = 30.0, -20.0
    g = ap.build(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    here = geodesy.Reference(hp.latitude * 1e-7, hp.longitude * 1e-7).reproject(30.0, -20.0)
    assert metres((g.lat * 1e-7, g.lon * 1e-7), here) < 0.01
    # and the world is the mission's frame: the map point under the vehicle
    x, y = ap.world.to_world(30.0, -20.0)
    assert metres(geodesy.Reference(47.397742, 8.545594).reproject(x, y), here) < 1e-6


def small_plan(ref):
    """A plan as QGC writes one: take-off, two waypoints, land, an inclusion fence and an exclusion."""
    def ll(n, e):
        return [round(c, 8) for c in ref.reproject(n, e)]

    def item(n, command, at, alt):
        return {"AMSLAltAboveTerrain": None, "Altitude": alt, "AltitudeMode": 1, "autoContinue": True,
                "command": command, "doJumpId": n, "frame": 3, "params": [0, 0, 0, None, *at, alt],
                "type": "SimpleItem"}

    return {"fileType": "Plan", "groundStation": "QGroundControl", "version": 1,
            "mission": {"cruiseSpeed": 15, "firmwareType": 12, "globalPlanAltitudeMode": 1, "hoverSpeed": 5,
                        "items": [item(1, 22, [None, None], 8), item(2, 16, ll(35, 5), 8),
                                  item(3, 16, ll(30, 30), 8), item(4, 21, ll(30, 30), 0)],
                        "plannedHomePosition": [ref.lat_deg, ref.lon_deg, 488.0], "vehicleType": 2, "version": 2},
            "geoFence": {"circles": [], "version": 2, "polygons": [
                {"inclusion": True, "version": 1, "polygon": [ll(45, -15), ll(45, 45), ll(-15, 45), ll(-15, -15)]},
                {"inclusion": False, "version": 1, "polygon": [ll(16, 30), ll(16, 36), ll(10, 36), ll(10, 30)]}]},
            "rallyPoints": {"points": [], "version": 2}}


@pytest.mark.flight
async def test_a_plan_flies_to_its_waypoints_where_they_are_on_the_map(tmp_path):
    """The sim's home is 13 m from the plan's: anchored where it armed, the vehicle would fly every
    waypoint 13 m off; placed on the map, the truth passes over each and lands on the last."""
    ref = geodesy.Reference(47.397742, 8.545594)
    mission = load_mission(write_plan(tmp_path, small_plan(ref), "small.plan"))
    sim_home = (*ref.reproject(-6.0, 12.0), 493.0)
    code, flight, sim = await fly_against_the_sim(mission, "px4", tmp_path / "global.tlog", "small.plan",
                                                  speedup=10.0, home=sim_home)
    report = flight.report
    assert code == 0 and report.reached and sim.truth.collisions == [], report.reason
    assert any("placed on the map" in text for _, text in flight.machine.record.events)
    airborne = [s for s in sim.truth.samples if s.phase in ("offboard",)]
    assert math.dist((airborne[0].x_m, airborne[0].y_m), (-6.0, 12.0)) < 0.5  # it took off at its home on the map
    for w in mission.waypoints:
        closest = min(math.dist((s.x_m, s.y_m), w) for s in airborne)
        assert closest < 0.8, (w, closest)  # acceptance 0.5 m, samples at 10 Hz
    last = sim.truth.samples[-1]  # landed on the last waypoint, where the map has it
    seen = geodesy.Reference(*sim_home[:2]).reproject(last.north_m, last.east_m)
    assert metres(seen, ref.reproject(*mission.waypoints[-1])) < 1.0
    assert main(["replay", str(tmp_path / "global.tlog"), "--check"]) == 0


# -- the flight machine on the map (sans-I/O, a scripted vehicle) -------------------------------------------


def scripted(home_lat_lon, origin_lat_lon=None):
    from tests.test_flight import Vehicle

    v = Vehicle(m=parse_mission(global_mission()))
    v.local = [-3.0, -4.0, 0.0]  # 3 m south, 4 m west of its local origin
    lat, lon = home_lat_lon

    def home():  # what the vehicle answers the machine's requests with
        if origin_lat_lon is not None:
            v.feed(M.MAVLink_gps_global_origin_message(round(origin_lat_lon[0] * 1e7),
                                                       round(origin_lat_lon[1] * 1e7), 488000))
        return v.feed(M.MAVLink_home_position_message(round(lat * 1e7), round(lon * 1e7), 488000, 0, 0, 0,
                                                      [1, 0, 0, 0], 0, 0, 0))
    v.home = home
    return v


def test_the_flight_places_a_map_mission_through_the_vehicles_global_origin():
    ref = geodesy.Reference(47.397742, 8.545594)
    origin = tuple(round(c, 7) for c in ref.reproject(9.0, 12.0))  # the vehicle's EKF origin, on MAVLink's grid
    v = scripted(ref.reproject(500.0, 500.0), origin)  # a home far off: the origin, not the home, is the frame
    v.offboard()
    assert M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN in [c.params[0] for c in v.commands()
                                                  if c.command == M.MAV_CMD_REQUEST_MESSAGE]
    vehicle_origin = geodesy.Reference(*origin)
    # where the vehicle is, local (-3, -4): on the map, then in the mission's metres
    on_map = vehicle_origin.reproject(-3.0, -4.0)
    assert math.dist(v.machine.position, ref.project(*on_map)) < 1e-6
    assert "armed at (6.0, 8.0)" in v.said()
    # every setpoint is the mission point's place on the map in the vehicle's frame
    for _ in range(20):
        v.fly_step()
    sp = v.setpoints()[-1]
    assert math.dist(v.machine.to_mission(sp.north_m, sp.east_m),
                     ref.project(*vehicle_origin.reproject(sp.north_m, sp.east_m))) < 1e-6


def test_a_map_mission_does_not_arm_a_vehicle_that_cannot_say_where_it_is_on_the_map():
    v = scripted((0.0, 0.0))  # HOME_POSITION without latitude/longitude: no GPS
    v.connect()
    for _ in range(200):
        v.position(dt=0.5)
        v.home()
        v.heartbeat(dt=0.5)
        if v.machine.done:
            break
    assert v.phase is Phase.FAILED and Action.ARM not in v.runs()
    assert "latitude and longitude" in v.machine.ending.reason


# -- the property: .plan -> JSON -> .waypoints -> .plan keeps every supported item ------------------------------
# (what `companion convert` does, through companion/world/load.py's convert; tests/test_fences.py holds the fence and
# rally points to it, this every item a plan may hold: the frames, take-off, waypoints, each ending, the fence and
# exclusion shapes, rally points; compared as the missions they load as, field by field)

from hypothesis import HealthCheck, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

ROUND_TRIP_M = 0.01  # every point within 1 cm of where it was; every other number the same
AMSL_FRAMES, RELATIVE_FRAMES = (0, 5), (3, 6)
VEHICLE_DISC_M = 0.5 + 1.0 + 0.1  # the default vehicle radius and safety margin, and a little


def _ring(center, radius_m, corners, turn=0.0):
    return [(center[0] + radius_m * math.cos(turn + 2 * math.pi * k / corners),
             center[1] + radius_m * math.sin(turn + 2 * math.pi * k / corners)) for k in range(corners)]


@st.composite
def vocabulary_plans(draw):
    """A QGC plan of the items the companion flies, in any frame it takes: an optional take-off (with or without a
    position), 1-5 waypoints, each ending (none, a land here, at the last waypoint or elsewhere, a return), no fence,
    an inclusion polygon or circle, 0-2 exclusion zones (polygon or circle) and 0-3 rally points, about a home
    anywhere on earth at any altitude."""
    home = geodesy.Reference(draw(st.floats(-60.0, 60.0)), draw(st.floats(-179.0, 179.0)))
    # a .waypoints file's 0, 0 is "no position" (Mission Planner's, ArduPilot's "here"): no point there, the format
    # has no way to hold it
    assume(math.hypot(home.lat_deg, home.lon_deg) > 0.01)
    home_alt = draw(st.floats(-50.0, 3000.0))
    altitude = draw(st.floats(2.0, 120.0))  # one altitude above home: the model flies one
    reach = draw(st.floats(60.0, 300.0))  # every point within this of home
    points = draw(st.lists(st.tuples(st.floats(-reach, reach), st.floats(-reach, reach)), min_size=1, max_size=6))
    ending = draw(st.sampled_from(["none", "land-here", "land-last", "land-at", "rtl"]))
    waypoints, land_at = (points[:-1], points[-1]) if ending == "land-at" and len(points) > 1 else (points, None)
    zones = draw(st.lists(st.tuples(st.sampled_from(["polygon", "circle"]),
                                    st.tuples(st.floats(-reach, reach), st.floats(-reach, reach)),
                                    st.floats(2.0, 15.0)), max_size=2))
    rally = draw(st.lists(st.tuples(st.tuples(st.floats(-reach, reach), st.floats(-reach, reach)),
                                    st.floats(5.0, 120.0)), max_size=3))
    flown = [(0.0, 0.0), *points, *(p for p, _ in rally)]
    for _, center, radius in zones:  # nothing the vehicle flies to may lie in a no-fly zone, nor zones overlap it
        assume(all(math.dist(p, center) > radius * math.sqrt(2) + VEHICLE_DISC_M for p in flown))
    fence = draw(st.sampled_from(["none", "polygon", "circle"]))
    fence_radius = reach * math.sqrt(2) * 2 + 20.0  # a triangle's inscribed circle is half its radius

    def ll(p):
        return list(home.reproject(*p))

    def item(command, frame, at, alt):
        return {"AMSLAltAboveTerrain": None, "Altitude": alt, "AltitudeMode": 1, "autoContinue": True,
                "command": command, "doJumpId": 1, "frame": frame, "params": [0, 0, 0, None, *at, alt],
                "type": "SimpleItem"}

    def alt_in(frame):
        return home_alt + altitude if frame in AMSL_FRAMES else altitude

    frames = st.sampled_from(AMSL_FRAMES + RELATIVE_FRAMES)
    items = []
    if draw(st.booleans()):
        frame = draw(frames)
        items.append(item(22, frame, ll((0.0, 0.0)) if draw(st.booleans()) else [None, None], alt_in(frame)))
    for w in waypoints:
        frame = draw(frames)
        items.append(item(16, frame, ll(w), alt_in(frame)))
    if ending == "rtl":
        items.append(item(20, 2, [0, 0], 0))
    elif ending != "none":
        at = {"land-here": [None, None], "land-last": ll(waypoints[-1])}.get(ending) or ll(land_at or waypoints[-1])
        items.append(item(21, draw(frames), at, 0.0))
    polygons = [{"inclusion": False, "version": 1, "polygon": [ll(p) for p in _ring(c, r, 4)]}
                for kind, c, r in zones if kind == "polygon"]
    circles = [{"inclusion": False, "version": 1, "circle": {"center": ll(c), "radius": r}}
               for kind, c, r in zones if kind == "circle"]
    if fence == "polygon":
        corners = draw(st.integers(3, 8))
        polygons.insert(0, {"inclusion": True, "version": 1,
                            "polygon": [ll(p) for p in _ring((0.0, 0.0), fence_radius, corners,
                                                             draw(st.floats(0.0, math.pi)))]})
    elif fence == "circle":
        circles.insert(0, {"inclusion": True, "version": 1, "circle": {"center": ll((0.0, 0.0)),
                                                                        "radius": fence_radius}})
    return {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
            "mission": {"items": items, "plannedHomePosition": [home.lat_deg, home.lon_deg, home_alt],
                        "hoverSpeed": draw(st.sampled_from([qgc.DEFAULT_HOVER_SPEED, 2.5, 12.0])), "version": 2},
            "geoFence": {"version": 2, "circles": circles, "polygons": polygons},
            "rallyPoints": {"version": 2, "points": [[*ll(p), alt] for p, alt in rally]}}


def _same(got, want, where="mission"):
    """The first difference between two missions' dumps (points to ROUND_TRIP_M, metres), or None."""
    if isinstance(want, dict):
        if got.keys() != want.keys():
            return f"{where}: keys {sorted(got)} != {sorted(want)}"
        return next((d for k in want if (d := _same(got[k], want[k], f"{where}.{k}"))), None)
    if isinstance(want, list | tuple):
        if len(got) != len(want):
            return f"{where}: {len(got)} entries != {len(want)}"
        return next((d for k, (g, w) in enumerate(zip(got, want, strict=True)) if (d := _same(g, w, f"{where}[{k}]"))),
                    None)
    if isinstance(want, float) and not math.isclose(got, want, rel_tol=1e-9, abs_tol=ROUND_TRIP_M):
        return f"{where}: {got!r} != {want!r}"
    if not isinstance(want, float) and got != want:
        return f"{where}: {got!r} != {want!r}"
    return None


def _flown(mission):
    """What of a mission a flight depends on: all but its name and description (the file's stem). A fence that is
    the bounds' own rectangle is no fence (a plan written from a mission in metres holds its bounds as one)."""
    dump = mission.model_dump(mode="json", exclude={"name", "description"})
    world = dump["world"]
    fence, ((south, west), (north, east)) = world.get("fence"), world["bounds"]
    box = {(south, west), (south, east), (north, west), (north, east)}
    if fence and fence["type"] == "polygon" and len(fence["points"]) == 4 and all(
            any(math.dist(p, c) < ROUND_TRIP_M for c in box) for p in fence["points"]):
        world["fence"] = None
    return dump


def plan_round_trip(folder, plan):
    """.plan -> our JSON -> .waypoints (with the .fen and .rally beside it) -> .plan, as `companion convert` writes
    each: the three missions, and the notes of the .waypoints step (what Mission Planner's files cannot hold)."""
    from companion.world.load import convert  # noqa: PLC0415 - as `companion convert` does it

    source = folder / "source.plan"
    source.write_text(json.dumps(plan))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MissionWarning)
        convert(source, folder / "mission.json")
        notes = convert(folder / "mission.json", folder / "set.waypoints")
        convert(folder / "set.waypoints", folder / "back.plan")
        return [load_mission(folder / n) for n in ("source.plan", "mission.json", "back.plan")], notes


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(plan=vocabulary_plans())
def test_plan_to_json_to_waypoints_to_plan_keeps_every_supported_item(plan):
    with tempfile.TemporaryDirectory() as folder:  # one per example: no .fen or .rally left from the one before
        (first, through_json, back), notes = plan_round_trip(Path(folder), plan)
    assert _same(_flown(through_json), _flown(first)) is None  # our JSON holds every item of a plan
    want, got = _flown(first), _flown(back)
    # what Mission Planner's files cannot hold is said in a note, and only that is gone
    lost = set()
    if first.world.exclusions:
        assert f"a .fen holds one inclusion polygon: {len(first.world.exclusions)} exclusion zone(s) left out" in notes
        lost |= {"exclusions"} | ({"bounds"} if first.world.fence is None else set())
    if first.world.fence is not None and first.world.fence.type == "circle":
        assert "a .fen holds a polygon: the circular fence is left out" in notes
        lost |= {"fence", "bounds"}
    for key in lost:
        want["world"].pop(key), got["world"].pop(key)
    if first.vehicle.max_speed != qgc.DEFAULT_HOVER_SPEED:
        assert any(n.startswith("a .waypoints file holds no cruise speed") for n in notes)
        want["vehicle"].pop("max_speed"), got["vehicle"].pop("max_speed")
    assert _same(got, want) is None



def test_the_cruise_speed_a_waypoints_file_cannot_hold_is_said(tmp_path):
    """The one loss the property found with the speed drawn: a .waypoints holds a cruise speed only as a
    DO_CHANGE_SPEED item, which the reader does not take yet (issue 19, item 2); so the writer says so."""
    (first, _, back), notes = plan_round_trip(tmp_path, plan_doc(FIELD))  # hoverSpeed 4 m/s
    assert first.vehicle.max_speed == 4.0 and back.vehicle.max_speed == qgc.DEFAULT_HOVER_SPEED
    assert "a .waypoints file holds no cruise speed: vehicle.max_speed 4 m/s is left out (read back, it is 5 m/s)" \
        in notes
