"""QGroundControl plans (.plan) and Mission Planner waypoint files (QGC WPL 110) as missions, and back.

A plan becomes our mission document in the global frame (companion/world/mission.py's `home` and {lat, lon}
points, every latitude and longitude copied as the file gives it), which the mission loader converts to
metres about home like any other. This module opens no file: companion/world/load.py reads and writes them
by suffix, so `load_mission("x.plan")` is `parse_mission(plan_document(...))`, and `companion convert`
writes that document as JSON, or writes a plan from a document, copying points given as {lat, lon} unchanged:
a plan -> mission JSON -> plan round trip keeps waypoints and fence exactly.

What a plan means here (QGC's "Plan File Format", docs.qgroundcontrol.com, qgc-dev-guide/file_formats/plan):
- `mission.plannedHomePosition` [lat, lon, AMSL alt] is the mission's home: the origin and the start.
- Simple items are read as the autopilot runs them (companion/world/items.py: what each MAV_CMD means, DO_JUMP
  unrolled, ArduPilot's lat/lon 0 = here and altitude 0 = the previous one, the frames): each waypoint with its
  altitude above home (`altitudes`) and its task (holds, loiters, delays, speed and heading changes, commands for
  the autopilot); NAV_TAKEOFF is the take-off (its position ignored: a multicopter climbs where it stands);
  NAV_LAND lands, at its position if it has one (a last waypoint); NAV_RETURN_TO_LAUNCH flies back to home round
  the obstacles (a last waypoint at home) and lands. Items after a land or return are refused, and so is any
  command the companion does not fly, naming its index or line. A survey or corridor scan is flown as the items
  QGC generated and saved with it; a structure scan (QGC saves none) is refused. `altitude` is the first
  waypoint's.
- `mission.hoverSpeed` is the vehicle's cruise speed (vehicle.max_speed).
- Geofence: one inclusion polygon or circle is the world's fence (bounds = its bounding box; what lies
  between is a known obstacle); exclusion polygons and circles are the world's exclusion zones, no-fly zones
  the planner treats as known obstacles as tall as the sky (and the sim as its geofence). Without an inclusion
  fence the bounds are the box round home, waypoints, rally points and exclusions grown by 20 m.
- Rally points ([lat, lon, altitude above home]) are the mission's rally_points, with their altitudes.
Mission Planner's .waypoints: line 0 is home (as Mission Planner writes it), the rest are items as above; its
fence (.fen: the return point, then one inclusion polygon) and rally (.rally: RALLY lines) files are read with
it and written beside it (companion/world/load.py).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.world import geodesy
from companion.world.items import AMSL_FRAMES, RELATIVE_FRAMES, TERRAIN_FRAMES, Item, route
from companion.world.mission import Mission, MissionError

WAYPOINT, RTL = mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
LAND, TAKEOFF = mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_TAKEOFF
BOUNDS_MARGIN_M = 20.0
DEFAULT_HOVER_SPEED = 5.0  # QGC's default hoverSpeed, and ours


# -- reading ----------------------------------------------------------------------------------------------


def in_file(err: MissionError, where: dict[str, str]) -> MissionError:
    """The document's error at the place in the plan it came from (the longest matching document path)."""
    best = ""
    for key in where:
        if (err.path == key or err.path.startswith((key + ".", key + "["))) and len(key) > len(best):
            best = key
    if not best:
        return err
    return MissionError(err.source, where[best], err.message, err.value, err.has_value)


def _number(value: Any, source: str, path: str, what: str = "a number") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise MissionError(source, path, f"must be {what}", value)
    return float(value)


def _lat_lon(value: Any, source: str, path: str) -> dict[str, float]:
    if not isinstance(value, list) or len(value) < 2:
        raise MissionError(source, path, "must be [latitude, longitude] in degrees", value)
    lat, lon = (_number(v, source, f"{path}[{i}]", "a number of degrees") for i, v in enumerate(value[:2]))
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise MissionError(source, path, "latitude must be in [-90, 90] and longitude in [-180, 180]", value)
    return {"lat": lat, "lon": lon}


def _simple_item(it: Any, path: str, source: str, kind: Any, seq: int | None = None) -> Item:
    """A plan's SimpleItem (QGC's MissionItem::save: command, frame, params, doJumpId); `seq` its sequence number
    where it has no doJumpId (QGC numbers the items from 1, home being 0)."""
    if kind != "SimpleItem":
        raise MissionError(source, f"{path}.type", 'must be "SimpleItem" or "ComplexItem"', kind)
    params = it.get("params")
    if not isinstance(params, list) or len(params) != 7:
        raise MissionError(source, f"{path}.params", "must be a list of 7 parameters", params, "params" in it)
    values = tuple(None if p is None else _number(p, source, f"{path}.params[{k}]") for k, p in enumerate(params))
    command = _number(it.get("command"), source, f"{path}.command", "a MAV_CMD number")
    frame = _number(it.get("frame"), source, f"{path}.frame", "a MAV_FRAME number")
    given = it.get("doJumpId")
    return Item(path, False, int(command), int(frame), values,
                given if isinstance(given, int) and not isinstance(given, bool) else seq)


TRANSECT_ITEMS = ("survey", "CorridorScan")  # QGC's TransectStyleComplexItem kinds, which save their items


def _generated_items(it: dict[str, Any], path: str, source: str) -> list[Item]:
    """A survey's or corridor scan's items as QGC generated and saved them (QGC:src/MissionManager/
    TransectStyleComplexItem.cc, _save: `TransectStyleComplexItem.Items`, each a MissionItem's JSON): the
    waypoints of its transects and its camera items, flown like any simple item. A structure scan saves none
    (QGC generates them on load), so it is refused."""
    kind = it.get("complexItemType")
    inner = it.get("TransectStyleComplexItem")
    generated = inner.get("Items") if isinstance(inner, dict) else None
    if kind not in TRANSECT_ITEMS or not isinstance(generated, list) or not generated:
        raise MissionError(source, path, f"complex item {kind!r} is not supported: the companion flies a survey's "
                           "or corridor scan's generated items, and this one has none; in QGC, convert it to "
                           "waypoints or leave it out", has_value=False)
    inner_path = f"{path}.TransectStyleComplexItem.Items"
    return [_simple_item(g, f"{inner_path}[{j}]", source, g.get("type") if isinstance(g, dict) else None)
            for j, g in enumerate(generated)]


def plan_document(plan: Any, source: str, name: str) -> tuple[dict[str, Any], dict[str, str], list[str]]:
    """A decoded .plan as (our mission document, doc path -> plan path, warnings); MissionError if it cannot fly."""
    if not isinstance(plan, dict):
        raise MissionError(source, "$", "a plan is a JSON object", type(plan).__name__)
    if plan.get("fileType") != "Plan":
        raise MissionError(source, "$.fileType", 'must be "Plan" (a QGroundControl plan file)',
                           plan.get("fileType"), "fileType" in plan)
    mission = plan.get("mission")
    if not isinstance(mission, dict):
        raise MissionError(source, "$.mission", "required object is missing", has_value=False)
    home_value = mission.get("plannedHomePosition")
    if not isinstance(home_value, list) or len(home_value) != 3:
        raise MissionError(source, "$.mission.plannedHomePosition", "must be [latitude, longitude, AMSL altitude]",
                           home_value, "plannedHomePosition" in mission)
    home = _lat_lon(home_value, source, "$.mission.plannedHomePosition")
    home["alt"] = _number(home_value[2], source, "$.mission.plannedHomePosition[2]", "an altitude in metres")
    raw_items = mission.get("items")
    if not isinstance(raw_items, list) or not raw_items:
        raise MissionError(source, "$.mission.items", "must be a list of at least one mission item", raw_items,
                           "items" in mission)
    items: list[Item] = []
    notes: list[str] = []
    for i, it in enumerate(raw_items):
        path = f"$.mission.items[{i}]"
        kind = it.get("type") if isinstance(it, dict) else None
        if kind == "ComplexItem":
            generated = _generated_items(it, path, source)
            items += generated
            notes.append(f"{path}: {it.get('complexItemType')} flown as the {len(generated)} items QGC generated for "
                         "it (TransectStyleComplexItem.Items)")
            continue
        items.append(_simple_item(it, path, source, kind, i + 1))
    doc, where, said = _document(items, home, source, name, "QGroundControl plan")
    notes += said
    where["$.home"] = where["$.start"] = "$.mission.plannedHomePosition"
    hover = mission.get("hoverSpeed")
    if hover is not None:
        doc["vehicle"] = {"max_speed": _number(hover, source, "$.mission.hoverSpeed", "a speed in m/s")}
        where["$.vehicle"] = "$.mission.hoverSpeed"
    _fence(plan.get("geoFence"), doc, where, source)
    _rally(plan.get("rallyPoints"), doc, where, source)
    _default_bounds(doc)
    return doc, where, notes


def _rally(rally: Any, doc: dict[str, Any], where: dict[str, str], source: str) -> None:
    """rallyPoints: each [lat, lon, altitude above home] (QGC writes them in MAV_FRAME_GLOBAL_RELATIVE_ALT)."""
    if rally is None:
        return
    points = rally.get("points") if isinstance(rally, dict) else None
    if not isinstance(points, list):
        raise MissionError(source, "$.rallyPoints.points", "must be a list of [latitude, longitude, altitude]",
                           points, isinstance(rally, dict) and "points" in rally)
    for k, p in enumerate(points):
        path = f"$.rallyPoints.points[{k}]"
        if not isinstance(p, list) or len(p) != 3:
            raise MissionError(source, path, "must be [latitude, longitude, altitude above home]", p)
        add_rally_point(doc, where, _lat_lon(p, source, path), _number(p[2], source, f"{path}[2]"), path)


def add_rally_point(doc: dict[str, Any], where: dict[str, str], at: dict[str, float], altitude_m: float,
                    path: str) -> None:
    """A rally point (altitude above home) into the document, `path` where the file has it."""
    k = len(doc.setdefault("rally_points", []))
    doc["rally_points"].append({"at": at, "altitude": altitude_m})
    where[f"$.rally_points[{k}]"] = path


def wpl_document(text: str, source: str, name: str, fence: tuple[str, str] | None = None,
                 rally: tuple[str, str] | None = None) -> tuple[dict[str, Any], dict[str, str], list[str]]:
    """A QGC WPL 110 text (Mission Planner's .waypoints) as (document, doc path -> line, warnings); `fence` and
    `rally` are the (text, file name) of the Mission Planner .fen and .rally files that go with it."""
    lines = [(n, line) for n, line in enumerate(text.splitlines(), 1) if line.strip()]
    if not lines or not lines[0][1].strip().startswith("QGC WPL"):
        raise MissionError(source, "line 1", 'must be "QGC WPL 110" (a Mission Planner waypoint file)',
                           lines[0][1].strip() if lines else "", bool(lines))
    rows = []
    for n, line in lines[1:]:
        fields = line.split()
        if len(fields) != 12:
            raise MissionError(source, f"line {n}", "must have 12 fields: INDEX CURRENT FRAME COMMAND P1 P2 P3 P4 "
                               "LAT LON ALT AUTOCONTINUE", line.strip())
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise MissionError(source, f"line {n}", "fields must be numbers", line.strip()) from None
        if not all(math.isfinite(v) for v in values):
            raise MissionError(source, f"line {n}", "numbers must be finite", line.strip())
        rows.append((n, values))
    if len(rows) < 2:
        raise MissionError(source, f"line {lines[-1][0]}", "needs the home line and at least one item",
                           has_value=False)
    n, home_row = rows[0]  # Mission Planner writes home as item 0 (AMSL)
    home = _lat_lon(home_row[8:10], source, f"line {n}")
    home["alt"] = home_row[10]
    # frame 0 at 0, 0 in Mission Planner means "no position": the same as a plan's null
    items = [Item(f"line {n}", True, int(v[3]), int(v[2]),
                  tuple(v[4:8]) + ((None, None) if v[8] == 0 and v[9] == 0 else (v[8], v[9])) + (v[10],), int(v[0]))
             for n, v in rows[1:]]
    doc, where, notes = _document(items, home, source, name, "Mission Planner waypoint file")
    where["$.home"] = where["$.start"] = f"line {rows[0][0]}"
    if fence is not None:
        notes += _fen(*fence, doc, where)
    if rally is not None:
        _rally_lines(*rally, doc, where)
    _default_bounds(doc)
    return doc, where, notes


def _data_lines(text: str) -> list[tuple[int, list[str]]]:
    """(line number, fields) of each line that is not blank or a # comment (Mission Planner's and MAVProxy's
    fence and rally readers skip those)."""
    return [(n, line.split()) for n, line in enumerate(text.splitlines(), 1)
            if line.strip() and not line.lstrip().startswith("#")]


def _fen(text: str, source: str, doc: dict[str, Any], where: dict[str, str]) -> list[str]:
    """A Mission Planner fence file (.fen; MAVProxy's `fence save` too) as the document's inclusion fence: one
    "lat lon" a line, the first the return point, then the polygon's vertices, closed by the first again
    (MissionPlanner:GCSViews/FlightPlanner.cs, loadFromFileToolStripMenuItem_Click; pymavlink mavwp
    MAVFenceLoader). The return point is not used: a return goes home or to the nearest rally point."""
    points = []
    for n, fields in _data_lines(text):
        if len(fields) != 2:
            raise MissionError(source, f"line {n}", 'must be "latitude longitude" (a Mission Planner fence file)',
                               " ".join(fields))
        try:
            lat, lon = float(fields[0]), float(fields[1])
        except ValueError:
            raise MissionError(source, f"line {n}", "fields must be numbers", " ".join(fields)) from None
        points.append((n, _lat_lon([lat, lon], source, f"line {n}")))
    if points[1:] and points[-1][1] == points[1][1]:
        points.pop()  # the closing vertex, as Mission Planner writes it
    if len(points) < 4:
        raise MissionError(source, f"line {points[-1][0] if points else 1}", "needs the return point and at least "
                           "3 vertices", has_value=False)
    doc["world"]["fence"] = {"type": "polygon", "points": [p for _, p in points[1:]]}
    where["$.world.fence"] = where["$.world.bounds"] = f"{source} line {points[1][0]}"
    (n, back) = points[0]
    if _metres(doc["home"], back) > 1.0:
        return [f"{source} line {n}: the fence's return point is not used (a return goes home or to the nearest "
                "rally point)"]
    return []


RALLY_ALT_FRAME_VALID = mavlink.ALT_FRAME_VALID  # RALLY_FLAGS bit 2
RALLY_ALT_FRAME_SHIFT = 3  # bits 3-4 of the flags: Location::AltFrame (0 AMSL, 1 above home, 2 origin, 3 terrain)


def _rally_lines(text: str, source: str, doc: dict[str, Any], where: dict[str, str]) -> None:
    """A Mission Planner rally file (.rally, .ral; MAVProxy's `rally save` too) as the document's rally points:
    `RALLY lat lon alt break_alt land_dir flags` a line, alt the loiter altitude in m above home unless flags
    say otherwise (MissionPlanner:GCSViews/FlightPlanner.cs, saveToFileToolStripMenuItem1_Click; pymavlink mavwp
    MAVRallyLoader; AP:libraries/AP_Rally/AP_Rally.h RallyLocation). break_alt and land_dir are a plane's landing
    and unused by a copter's RTL, so here too."""
    for n, fields in _data_lines(text):
        if len(fields) != 7 or fields[0].upper() != "RALLY":
            raise MissionError(source, f"line {n}", "must be RALLY LAT LON ALT BREAK_ALT LAND_DIR FLAGS (a Mission "
                               "Planner rally file)", " ".join(fields))
        try:
            lat, lon, alt, _, _ = (float(f) for f in fields[1:6])
            flags = int(fields[6])
        except ValueError:
            raise MissionError(source, f"line {n}", "fields must be numbers (FLAGS an integer)",
                               " ".join(fields)) from None
        frame = (flags >> RALLY_ALT_FRAME_SHIFT) & 3 if flags & RALLY_ALT_FRAME_VALID else 1
        if frame not in (0, 1):
            raise MissionError(source, f"line {n} column 7 (flags)", "an altitude above the EKF origin or terrain "
                               "is not supported: give it above home (flags 0)", flags)
        if not math.isfinite(alt):
            raise MissionError(source, f"line {n}", "numbers must be finite", " ".join(fields))
        altitude_m = alt - doc["home"]["alt"] if frame == 0 else alt
        add_rally_point(doc, where, _lat_lon([lat, lon], source, f"line {n}"), altitude_m, f"{source} line {n}")


def _document(items: list[Item], home: dict[str, float], source: str, name: str,
              kind: str) -> tuple[dict[str, Any], dict[str, str], list[str]]:
    """The route of a list of simple items (companion/world/items.py): waypoints ({lat, lon} as given), each one's
    altitude and task, warnings."""
    flown = route(items, home, source)
    if not flown.waypoints:
        raise MissionError(source, "$.mission.items" if items[0].path.startswith("$") else items[-1].path,
                           "no waypoint: the mission needs a NAV_WAYPOINT (or a loiter), a NAV_LAND with a position "
                           "or a NAV_RETURN_TO_LAUNCH", has_value=False)
    doc: dict[str, Any] = {"name": name, "description": f"from {name} ({kind})", "home": dict(home),
                           "start": {"lat": home["lat"], "lon": home["lon"]},
                           "waypoints": flown.waypoints, "altitude": flown.altitudes[0],
                           "altitudes": flown.altitudes, "world": {"obstacles": []}}
    where = {}
    for k, it in enumerate(flown.sources):
        where[f"$.waypoints[{k}]"] = it.at("lat") if it.has_position else it.path
        where[f"$.altitudes[{k}]"] = where[f"$.tasks[{k}]"] = it.path
    where["$.altitude"] = flown.sources[0].at("alt")
    if flown.ended is not None and flown.ended.command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
        doc["finish"] = "hold"  # it holds there for good (items.py)
    if flown.has_tasks():
        doc["tasks"] = flown.tasks
        for k, task in enumerate(flown.tasks):
            for key in ("leg", "reached"):
                for j, act in enumerate(task[key]):
                    where[f"$.tasks[{k}].{key}[{j}]"] = act["source"]
    return doc, where, flown.notes


def _metres(a: dict[str, float], b: dict[str, float]) -> float:
    return math.hypot(*geodesy.Reference(a["lat"], a["lon"]).project(b["lat"], b["lon"]))


def _fence(fence: Any, doc: dict[str, Any], where: dict[str, str], source: str) -> None:
    """geoFence: one inclusion shape as world.fence, exclusions as known obstacles (no-fly zones)."""
    if fence is None:
        return
    if not isinstance(fence, dict):
        raise MissionError(source, "$.geoFence", "must be an object", fence)
    world = doc["world"]
    inclusion: str | None = None
    shapes = []
    for key in ("polygons", "circles"):
        entries = fence.get(key, [])
        if not isinstance(entries, list):
            raise MissionError(source, f"$.geoFence.{key}", "must be a list", entries)
        for j, entry in enumerate(entries):
            path = f"$.geoFence.{key}[{j}]"
            if not isinstance(entry, dict):
                raise MissionError(source, path, "must be an object", entry)
            if key == "polygons":
                points = entry.get("polygon")
                if not isinstance(points, list) or len(points) < 3:
                    raise MissionError(source, f"{path}.polygon", "must be a list of at least 3 [lat, lon] points",
                                       points, "polygon" in entry)
                shape = {"type": "polygon",
                         "points": [_lat_lon(p, source, f"{path}.polygon[{k}]") for k, p in enumerate(points)]}
            else:
                circle = entry.get("circle")
                if not isinstance(circle, dict):
                    raise MissionError(source, f"{path}.circle", "must be {center: [lat, lon], radius}", circle,
                                       "circle" in entry)
                if entry.get("homeCentered"):  # QGC's MAV_CMD_NAV_FENCE_HOME_CIRCLE_INCLUSION: about home
                    center = {"lat": doc["home"]["lat"], "lon": doc["home"]["lon"]}
                else:
                    center = _lat_lon(circle.get("center"), source, f"{path}.circle.center")
                radius = _number(circle.get("radius"), source, f"{path}.circle.radius", "a radius in metres")
                shape = {"type": "circle", "center": center, "radius": radius}
            if entry.get("inclusion", True):
                if inclusion is not None:
                    raise MissionError(source, path, f"a second inclusion fence (the first is {inclusion}): the "
                                       "companion flies inside one", has_value=False)
                inclusion = path
                world["fence"] = shape
                where["$.world.fence"] = path
                where["$.world.bounds"] = path
            else:
                shapes.append((shape, key, j, path))
    for k, (shape, _key, _j, path) in enumerate(shapes):
        world.setdefault("exclusions", []).append(shape)
        where[f"$.world.exclusions[{k}]"] = path


def _default_bounds(doc: dict[str, Any]) -> None:
    """Without an inclusion fence: the box round home, the waypoints, the rally points and the exclusions, grown
    by 20 m."""
    world = doc["world"]
    if "fence" in world:
        return
    ref = geodesy.Reference(doc["home"]["lat"], doc["home"]["lon"])
    pts = [(0.0, 0.0)] + [ref.project(w["lat"], w["lon"]) for w in doc["waypoints"]]
    pts += [ref.project(r["at"]["lat"], r["at"]["lon"]) for r in doc.get("rally_points", [])]
    for o in world["obstacles"] + world.get("exclusions", []):
        if o["type"] == "polygon":
            pts += [ref.project(p["lat"], p["lon"]) for p in o["points"]]
        else:
            x, y = ref.project(o["center"]["lat"], o["center"]["lon"])
            pts += [(x - o["radius"], y - o["radius"]), (x + o["radius"], y + o["radius"])]
    m = BOUNDS_MARGIN_M
    world["bounds"] = [[round(min(p[0] for p in pts) - m, 3), round(min(p[1] for p in pts) - m, 3)],
                       [round(max(p[0] for p in pts) + m, 3), round(max(p[1] for p in pts) + m, 3)]]


# -- writing ----------------------------------------------------------------------------------------------


def with_home(doc: Any, home: tuple[float, float, float | None], source: str) -> Any:
    """The document with the home given (--home) in place of its own."""
    if not isinstance(doc, dict):
        return doc  # the loader says what is wrong with it
    lat, lon, alt = home
    return {**doc, "home": {"lat": lat, "lon": lon, "alt": 0.0 if alt is None else alt}}


class _Geo:
    """A document's points as latitude/longitude: as given when given so, else converted about home."""

    def __init__(self, mission: Mission) -> None:
        assert mission.home is not None
        self.ref = geodesy.Reference(mission.home.lat, mission.home.lon)

    def __call__(self, given: Any, local: tuple[float, float]) -> tuple[float, float]:
        if isinstance(given, dict):
            return float(given["lat"]), float(given["lon"])
        return self.ref.reproject(float(local[0]), float(local[1]))


def _route_out(doc: dict[str, Any], mission: Mission) -> tuple[list[tuple[float, float]], list[str]]:
    geo, notes = _Geo(mission), []
    points = [geo(g, m) for g, m in zip(doc["waypoints"], mission.waypoints, strict=True)]
    unknown = [o.name or f"obstacle {i}" for i, o in enumerate(mission.world.obstacles) if not o.known]
    if unknown:
        notes.append(f"{len(unknown)} obstacle(s) not known before take-off ({', '.join(unknown[:3])}"
                     f"{', ...' if len(unknown) > 3 else ''}) are not in a plan: a plan holds what is known")
    stops = [k + 1 for k in range(len(points)) if mission.task(k).stop]
    if stops:  # no item says "stop here" with no hold: read back, such a waypoint is flown through
        notes.append(f"waypoint(s) {', '.join(map(str, stops[:5]))}{', ...' if len(stops) > 5 else ''}: a stop "
                     "with no hold (tasks[].stop) has no mission item; read back, it is flown through")
    return points, notes


Row = tuple[int, int, tuple[float, float, float, float], float, float, float]  # command, frame, param1-4, lat, lon, z


def _route_rows(doc: dict[str, Any], mission: Mission, points: list[tuple[float, float]]) -> list[Row]:
    """The mission's waypoints with their altitudes and tasks as items, between the take-off and the landing:
    each leg's DO and CONDITION items (a CONDITION_DELAY or CONDITION_DISTANCE where what holds them back
    changes) before its waypoint, whose param1 is its hold and param2 its acceptance radius, and the items after
    the last waypoint after it: what companion/world/items.py reads back as the same tasks."""
    geo, rows = _Geo(mission), []
    relative = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
    given_tasks = doc.get("tasks") or []

    def actions(acts: list[Any], given: list[Any]) -> None:
        after, within = 0.0, None
        for j, act in enumerate(acts):
            if act.after > after:
                rows.append((mavlink.MAV_CMD_CONDITION_DELAY, MISSION_FRAME, (act.after - after, 0, 0, 0), 0, 0, 0))
                after = act.after
            if act.within is not None and act.within != within:
                rows.append((mavlink.MAV_CMD_CONDITION_DISTANCE, MISSION_FRAME, (act.within, 0, 0, 0), 0, 0, 0))
                within = act.within
            if act.kind == "speed":
                rows.append((mavlink.MAV_CMD_DO_CHANGE_SPEED, MISSION_FRAME, (1, act.speed or -2, -1, 0), 0, 0, 0))
            elif act.kind == "heading":
                rows.append((mavlink.MAV_CMD_CONDITION_YAW, MISSION_FRAME, (act.heading, 0, 0, int(act.relative)),
                             0, 0, 0))
            elif act.kind == "roi" and act.at is None:
                rows.append((mavlink.MAV_CMD_DO_SET_ROI_NONE, MISSION_FRAME, (0, 0, 0, 0), 0, 0, 0))
            elif act.kind == "roi":
                g = given[j].get("at") if j < len(given) and isinstance(given[j], dict) else None
                rows.append((mavlink.MAV_CMD_DO_SET_ROI_LOCATION, relative, (0, 0, 0, 0), *geo(g, act.at), 0))
            else:
                rows.append((act.command, MISSION_FRAME, tuple(act.params[:4]), *act.params[4:]))

    for k, (lat, lon) in enumerate(points):
        task = mission.task(k)
        given = given_tasks[k] if k < len(given_tasks) and isinstance(given_tasks[k], dict) else {}
        actions(task.leg, given.get("leg") or [])
        rows.append((WAYPOINT, relative, (task.hold, task.acceptance or 0, 0, 0), lat, lon,
                     mission.altitude_of(k)))
        actions(task.reached, given.get("reached") or [])
        if task.land_and_take_off is not None:  # land here and take off again (items.py, _Reader.relaunch)
            rows.append((LAND, relative, (0, 0, 0, 0), 0, 0, 0))
            rows.append((TAKEOFF, relative, (0, 0, 0, 0), 0, 0, task.land_and_take_off))
    return rows


def plan_from(doc: dict[str, Any], mission: Mission) -> tuple[dict[str, Any], list[str]]:
    """A QGC plan of a mission (its document and the validated model, which must have a home), and notes
    on what a plan cannot hold. Points the document gives as {lat, lon} are copied unchanged."""
    geo = _Geo(mission)
    points, notes = _route_out(doc, mission)
    home, alt = mission.home, mission.altitude

    def item(n: int, command: int, lat: float | None, lon: float | None, z: float,
             params: tuple[float, ...] = (0, 0, 0, 0), frame: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
             ) -> dict[str, Any]:
        return {"AMSLAltAboveTerrain": None, "Altitude": z, "AltitudeMode": 1, "autoContinue": True,
                "command": command, "doJumpId": n, "frame": frame,
                "params": [*params[:3], params[3] if params[3] or frame == MISSION_FRAME else None, lat, lon, z],
                "type": "SimpleItem"}

    # the planned home is where the vehicle takes off: our start (the origin of our metres may be elsewhere)
    start = geo(doc.get("start"), mission.start)
    items = [item(1, TAKEOFF, *start, alt)]
    items += [item(n, command, lat, lon, z, params, frame)
              for n, (command, frame, params, lat, lon, z) in enumerate(_route_rows(doc, mission, points), 2)]
    if mission.finish == "hold":  # it ends holding at the last waypoint for good
        items.append(item(len(items) + 1, mavlink.MAV_CMD_NAV_LOITER_UNLIM, points[-1][0], points[-1][1],
                          mission.altitude_of(len(points) - 1)))
    else:
        items.append(item(len(items) + 1, LAND, points[-1][0], points[-1][1], 0))
    polygons, circles = [], []
    world_doc = doc.get("world", {})
    fence = mission.world.fence
    if fence is not None:
        given = world_doc.get("fence", {})
        polygons_or_circles = _fence_out(given, fence, geo, True)
        (polygons if fence.type == "polygon" else circles).append(polygons_or_circles)
    else:  # the bounds are the flyable area: an inclusion polygon, clockwise as QGC winds them
        (x0, y0), (x1, y1) = mission.world.bounds
        given = world_doc.get("bounds") or [None, None]
        (lat0, lon0), (lat1, lon1) = geo(given[0], (x0, y0)), geo(given[1], (x1, y1))
        if isinstance(given[0], dict) and isinstance(given[1], dict):
            corners = [[lat1, lon0], [lat1, lon1], [lat0, lon1], [lat0, lon0]]
        else:
            corners = [list(geo(None, c)) for c in ((x1, y0), (x1, y1), (x0, y1), (x0, y0))]
        polygons.append({"inclusion": True, "polygon": corners, "version": 1})
    for given, obstacle in zip(world_doc.get("obstacles", []), mission.world.obstacles, strict=True):
        if not obstacle.known:
            continue
        if obstacle.type == "box":
            (x0, y0), (x1, y1) = obstacle.min, obstacle.max
            polygons.append({"inclusion": False, "version": 1,
                             "polygon": [list(geo(None, c)) for c in ((x1, y0), (x1, y1), (x0, y1), (x0, y0))]})
        else:
            (polygons if obstacle.type == "polygon" else circles).append(_fence_out(given, obstacle, geo, False))
        if obstacle.height is not None:
            notes.append(f"{obstacle.name or obstacle.type}: a fence has no height ({obstacle.height:g} m here); "
                         "the plan's exclusion is as tall as the sky")
    for given, zone in zip(world_doc.get("exclusions", []), mission.world.exclusions, strict=True):
        (polygons if zone.type == "polygon" else circles).append(_fence_out(given, zone, geo, False))
    plan = {"fileType": "Plan",
            "geoFence": {"circles": circles, "polygons": polygons, "version": 2},
            "groundStation": "companion",
            "mission": {"cruiseSpeed": 15, "firmwareType": mavlink.MAV_AUTOPILOT_PX4, "globalPlanAltitudeMode": 1,
                        "hoverSpeed": mission.vehicle.max_speed, "items": items,
                        "plannedHomePosition": [*start, home.alt], "vehicleType": mavlink.MAV_TYPE_QUADROTOR,
                        "version": 2},
            "rallyPoints": {"points": [[*geo(g.get("at") if isinstance(g, dict) else None, r.at), r.altitude]
                                       for g, r in zip(doc.get("rally_points", []), mission.rally_points,
                                                       strict=True)], "version": 2},
            "version": 1}
    return plan, notes


def _fence_out(given: Any, shape: Any, geo: _Geo, inclusion: bool) -> dict[str, Any]:
    given = given if isinstance(given, dict) else {}
    if shape.type == "polygon":
        pts = given.get("points") or [None] * len(shape.points)
        return {"inclusion": inclusion, "polygon": [list(geo(g, p)) for g, p in zip(pts, shape.points, strict=True)],
                "version": 1}
    return {"circle": {"center": list(geo(given.get("center"), shape.center)), "radius": shape.radius},
            "inclusion": inclusion, "version": 1}


def waypoints_from(doc: dict[str, Any], mission: Mission) -> tuple[str, list[str]]:
    """A QGC WPL 110 text (Mission Planner's .waypoints) of a mission, and what it cannot hold (the fence)."""
    points, notes = _route_out(doc, mission)
    home, alt = mission.home, mission.altitude
    start = _Geo(mission)(doc.get("start"), mission.start)
    if any(o.known for o in mission.world.obstacles):
        notes.append("a .waypoints file holds no geofence: the known obstacles are left out")
    if mission.vehicle.max_speed != DEFAULT_HOVER_SPEED:  # Mission Planner's would be a DO_CHANGE_SPEED, not read yet
        notes.append(f"a .waypoints file holds no cruise speed: vehicle.max_speed {mission.vehicle.max_speed:g} m/s "
                     f"is left out (read back, it is {DEFAULT_HOVER_SPEED:g} m/s)")
    amsl, relative = mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
    none = (0.0, 0.0, 0.0, 0.0)
    rows = [(0, 1, amsl, WAYPOINT, none, *start, home.alt), (1, 0, relative, TAKEOFF, none, 0.0, 0.0, alt)]
    rows += [(n, 0, frame, command, params, lat, lon, z)
             for n, (command, frame, params, lat, lon, z) in enumerate(_route_rows(doc, mission, points), 2)]
    if mission.finish == "hold":  # it ends holding at the last waypoint for good
        rows.append((len(rows), 0, relative, mavlink.MAV_CMD_NAV_LOITER_UNLIM, none, points[-1][0], points[-1][1],
                     mission.altitude_of(len(points) - 1)))
    else:
        rows.append((len(rows), 0, relative, LAND, none, points[-1][0], points[-1][1], 0.0))
    lines = ["QGC WPL 110"] + ["\t".join(map(repr, (i, cur, frame, cmd, *map(float, params), float(lat), float(lon),
                                                    float(z), 1)))
                               for i, cur, frame, cmd, params, lat, lon, z in rows]
    return "\n".join(lines) + "\n", notes


def fen_from(doc: dict[str, Any], mission: Mission) -> tuple[str | None, list[str]]:
    """Mission Planner's .fen of a mission's inclusion polygon (None without one), and what it cannot hold: the
    return point first (the start: home), then the vertices closed by the first, as Mission Planner saves one."""
    fence, notes = mission.world.fence, []
    if mission.world.exclusions:
        notes.append(f"a .fen holds one inclusion polygon: {len(mission.world.exclusions)} exclusion zone(s) "
                     "left out")
    if fence is None:
        return None, notes
    if fence.type != "polygon":
        return None, notes + ["a .fen holds a polygon: the circular fence is left out"]
    geo = _Geo(mission)
    given = doc.get("world", {}).get("fence", {}).get("points") or [None] * len(fence.points)
    ring = [geo(g, p) for g, p in zip(given, fence.points, strict=True)]
    rows = [geo(doc.get("start"), mission.start), *ring, ring[0]]
    return "#saved by companion\n" + "".join(f"{lat!r} {lon!r}\n" for lat, lon in rows), notes


def rally_from(doc: dict[str, Any], mission: Mission) -> str | None:
    """Mission Planner's rally file of a mission's rally points (None without any), altitudes above home."""
    if not mission.rally_points:
        return None
    geo = _Geo(mission)
    rows = [(*geo(g.get("at") if isinstance(g, dict) else None, r.at), r.altitude)
            for g, r in zip(doc.get("rally_points", []), mission.rally_points, strict=True)]
    return "#saved by companion\n" + "".join(f"RALLY\t{lat!r}\t{lon!r}\t{alt!r}\t0\t0\t0\n" for lat, lon, alt in rows)


def dumps(data: Any) -> str:
    return json.dumps(data, indent=2, allow_nan=False) + "\n"


# -- what the vehicle holds: a file's items as the MISSION_ITEM fields of its three lists, and back ---------------

FENCE_POLYGON_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
FENCE_POLYGON_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
FENCE_CIRCLE_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
FENCE_CIRCLE_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
RALLY_POINT = mavlink.MAV_CMD_NAV_RALLY_POINT
GLOBAL, MISSION_FRAME, GLOBAL_RELATIVE = mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_MISSION, \
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
POSITIONAL_FRAMES = AMSL_FRAMES + RELATIVE_FRAMES + TERRAIN_FRAMES


@dataclass(frozen=True)
class VehicleLists:
    """A mission as an autopilot holds it: home (lat, lon, AMSL alt) and its mission, fence and rally lists, each
    item an `Item` (params: param1-4, lat, lon, alt; None where a plan has null). Home is not in `mission`: an
    ArduPilot upload puts it first itself (seq 0), PX4 holds none."""

    home: tuple[float, float, float]
    mission: list[Item]
    fence: list[Item]
    rally: list[Item]


def plan_lists(plan: Any, source: str) -> VehicleLists:
    """A decoded .plan's simple items, geofence and rally points as the vehicle's three lists."""
    if not isinstance(plan, dict) or plan.get("fileType") != "Plan" or not isinstance(plan.get("mission"), dict):
        raise MissionError(source, "$.fileType", 'must be "Plan" (a QGroundControl plan file)',
                           plan.get("fileType") if isinstance(plan, dict) else plan)
    mission = plan["mission"]
    home_value = mission.get("plannedHomePosition")
    if not isinstance(home_value, list) or len(home_value) != 3:
        raise MissionError(source, "$.mission.plannedHomePosition", "must be [latitude, longitude, AMSL altitude]",
                           home_value, "plannedHomePosition" in mission)
    home = _lat_lon(home_value, source, "$.mission.plannedHomePosition")
    alt = _number(home_value[2], source, "$.mission.plannedHomePosition[2]", "an altitude in metres")
    items: list[Item] = []
    for i, it in enumerate(mission.get("items") or []):  # a survey goes up as QGC uploads it: its generated items
        path = f"$.mission.items[{i}]"
        kind = it.get("type") if isinstance(it, dict) else None
        items += _generated_items(it, path, source) if kind == "ComplexItem" else [_simple_item(it, path, source, kind)]
    fence: list[Item] = []
    geofence = plan.get("geoFence") if isinstance(plan.get("geoFence"), dict) else {}
    for j, entry in enumerate(geofence.get("polygons") or []):
        path = f"$.geoFence.polygons[{j}]"
        points = entry.get("polygon") if isinstance(entry, dict) else None
        if not isinstance(points, list) or len(points) < 3:
            raise MissionError(source, f"{path}.polygon", "must be a list of at least 3 [lat, lon] points", points)
        command = FENCE_POLYGON_INCLUSION if entry.get("inclusion", True) else FENCE_POLYGON_EXCLUSION
        for k, p in enumerate(points):
            ll = _lat_lon(p, source, f"{path}.polygon[{k}]")
            fence.append(Item(f"{path}.polygon[{k}]", False, command, GLOBAL,
                              (float(len(points)), 0.0, 0.0, 0.0, ll["lat"], ll["lon"], 0.0)))
    for j, entry in enumerate(geofence.get("circles") or []):
        path = f"$.geoFence.circles[{j}]"
        circle = entry.get("circle") if isinstance(entry, dict) else None
        if not isinstance(circle, dict):
            raise MissionError(source, f"{path}.circle", "must be {center: [lat, lon], radius}", circle)
        center = _lat_lon(circle.get("center"), source, f"{path}.circle.center")
        radius = _number(circle.get("radius"), source, f"{path}.circle.radius", "a radius in metres")
        command = FENCE_CIRCLE_INCLUSION if entry.get("inclusion", True) else FENCE_CIRCLE_EXCLUSION
        fence.append(Item(path, False, command, GLOBAL, (radius, 0.0, 0.0, 0.0, center["lat"], center["lon"], 0.0)))
    rally = []
    points = plan.get("rallyPoints", {}).get("points") if isinstance(plan.get("rallyPoints"), dict) else None
    for j, p in enumerate(points or []):
        path = f"$.rallyPoints.points[{j}]"
        if not isinstance(p, list) or len(p) != 3:
            raise MissionError(source, path, "must be [latitude, longitude, altitude above home]", p)
        ll = _lat_lon(p, source, path)
        rally.append(Item(path, False, RALLY_POINT, GLOBAL_RELATIVE,
                          (0.0, 0.0, 0.0, 0.0, ll["lat"], ll["lon"], _number(p[2], source, f"{path}[2]"))))
    return VehicleLists((home["lat"], home["lon"], alt), items, fence, rally)


def wpl_lists(text: str, source: str) -> VehicleLists:
    """A QGC WPL 110 text's items as the vehicle's mission (line 0 is home, as Mission Planner writes it)."""
    lines = [(n, line) for n, line in enumerate(text.splitlines(), 1) if line.strip() and not line.startswith("#")]
    if not lines or not lines[0][1].strip().startswith("QGC WPL 110"):
        raise MissionError(source, "line 1", 'must be "QGC WPL 110" (a Mission Planner waypoint file)',
                           lines[0][1].strip() if lines else "", bool(lines))
    rows = []
    for n, line in lines[1:]:
        fields = line.split()
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise MissionError(source, f"line {n}", "fields must be numbers", line.strip()) from None
        if len(values) != 12 or not all(math.isfinite(v) for v in values):
            raise MissionError(source, f"line {n}", "must have 12 finite numbers: INDEX CURRENT FRAME COMMAND P1 P2 "
                               "P3 P4 LAT LON ALT AUTOCONTINUE", line.strip())
        rows.append((n, values))
    if not rows:
        raise MissionError(source, f"line {lines[0][0]}", "needs the home line", has_value=False)
    n, home_row = rows[0]
    home = _lat_lon(home_row[8:10], source, f"line {n}")
    items = [Item(f"line {n}", True, int(v[3]), int(v[2]), tuple(v[4:11])) for n, v in rows[1:]]
    return VehicleLists((home["lat"], home["lon"], home_row[10]), items, [], [])


def with_beside(lists: VehicleLists, fence: tuple[str, str] | None, rally: tuple[str, str] | None) -> VehicleLists:
    """A waypoint file's lists with the Mission Planner .fen and .rally (text, file name) beside it: the fence's
    polygon as inclusion vertices (its return point is not sent: PX4 has no such item), the rally points above
    home, as QGC and Mission Planner upload them."""
    lat, lon, alt = lists.home
    doc: dict[str, Any] = {"home": {"lat": lat, "lon": lon, "alt": alt}, "world": {}}
    where: dict[str, str] = {}
    if fence is not None:
        _fen(*fence, doc, where)
    if rally is not None:
        _rally_lines(*rally, doc, where)
    ring = doc["world"].get("fence", {}).get("points", [])
    fence_items = [Item(where["$.world.fence"], True, FENCE_POLYGON_INCLUSION, GLOBAL,
                        (float(len(ring)), 0.0, 0.0, 0.0, p["lat"], p["lon"], 0.0)) for p in ring]
    rally_items = [Item(where[f"$.rally_points[{k}]"], True, RALLY_POINT, GLOBAL_RELATIVE,
                        (0.0, 0.0, 0.0, 0.0, r["at"]["lat"], r["at"]["lon"], r["altitude"]))
                   for k, r in enumerate(doc.get("rally_points", []))]
    return VehicleLists(lists.home, lists.mission, fence_items, rally_items)


def _json_number(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else x


def plan_of_lists(lists: VehicleLists) -> dict[str, Any]:
    """A QGC plan of what a vehicle holds (a downloaded mission): its items as they came, positions at lat/lon
    0/0 as null (Mission Planner's "no position"), the fence's vertices gathered back into polygons."""
    items = []
    for n, it in enumerate(lists.mission, 1):
        p = [_json_number(x) for x in it.params]
        if it.frame in POSITIONAL_FRAMES and not p[4] and not p[5]:
            p[4] = p[5] = None
        relative = it.frame in RELATIVE_FRAMES
        items.append({"AMSLAltAboveTerrain": None, "Altitude": p[6], "AltitudeMode": 1 if relative else 2,
                      "autoContinue": True, "command": it.command, "doJumpId": n, "frame": it.frame, "params": p,
                      "type": "SimpleItem"})
    polygons, circles = [], []
    k = 0
    while k < len(lists.fence):
        it = lists.fence[k]
        if it.command in (FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION):
            count = max(int(it.params[0] or 0), 1)
            vertices = lists.fence[k:k + count]
            polygons.append({"inclusion": it.command == FENCE_POLYGON_INCLUSION, "version": 1,
                             "polygon": [[v.params[4], v.params[5]] for v in vertices]})
            k += count
            continue
        if it.command in (FENCE_CIRCLE_INCLUSION, FENCE_CIRCLE_EXCLUSION):
            circles.append({"circle": {"center": [it.params[4], it.params[5]], "radius": it.params[0]},
                            "inclusion": it.command == FENCE_CIRCLE_INCLUSION, "version": 1})
        k += 1  # a return point (5000) has no place in a plan's geoFence
    return {"fileType": "Plan", "geoFence": {"circles": circles, "polygons": polygons, "version": 2},
            "groundStation": "companion",
            "mission": {"cruiseSpeed": 15, "firmwareType": 0, "globalPlanAltitudeMode": 1,
                        "hoverSpeed": DEFAULT_HOVER_SPEED, "items": items,
                        "plannedHomePosition": list(lists.home), "vehicleType": 2, "version": 2},
            "rallyPoints": {"points": [[r.params[4], r.params[5], r.params[6]] for r in lists.rally], "version": 2},
            "version": 1}


def wpl_of_lists(lists: VehicleLists) -> str:
    """A QGC WPL 110 text (Mission Planner's .waypoints, MAVProxy's `wp save`) of a vehicle's mission, home first."""
    lat, lon, alt = lists.home
    rows = [(0, 1, GLOBAL, WAYPOINT, 0.0, 0.0, 0.0, 0.0, lat, lon, alt)]
    for n, it in enumerate(lists.mission, 1):
        values = [0.0 if x is None or not math.isfinite(x) else x for x in it.params]
        rows.append((n, 0, it.frame, it.command, *values))
    lines = ["QGC WPL 110"] + ["\t".join(map(repr, (*row, 1))) for row in rows]
    return "\n".join(lines) + "\n"
