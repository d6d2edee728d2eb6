"""Mission files: ours (.json), QGroundControl plans (.plan) and Mission Planner waypoint files (QGC WPL 110,
known by that header whatever the suffix: .waypoints, .txt) read into a validated mission, and `companion
convert` writing one format from another.

Mission Planner keeps a mission's fence and rally points in files of their own (.fen; .rally or its own .ral):
those beside a waypoint file, with its name, are read with it (a warning names each), so a set travels by name as
a .plan does in one file, and every command that loads a mission takes them without flags of its own;
`convert` to .waypoints writes them beside it the same way.

    load_mission("missions/paper-fig6.json")   # our JSON: companion/world/mission.py's model
    load_mission("missions/qgc-box.plan")      # a plan: companion/world/qgc.py's document, then the model

The mission a vehicle holds (its mission, fence and rally lists, downloaded by `companion fly --connect` without a
file) is read the same way, as the plan those lists make (`held_mission`), with the planner, sensor and vehicle
settings of a `--settings` file (`read_settings`).

Every reader raises MissionError naming the file, the field (in the file's own terms: "$.mission.items[3]",
"line 4") and the value; what a plan asks that is flown differently is a MissionWarning.

Limits on the file itself, so that a hostile or mistyped one is refused in one line instead of blocking or
exhausting memory: a regular file (not a FIFO, a device such as /dev/zero, a directory) of at most 16 MiB
(MAX_FILE_BYTES); the document's own limits (depth, coordinates, grid size) are the model's.
"""

from __future__ import annotations

import json
import os
import re
import stat
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.world.mission import MAX_DEPTH, Mission, MissionError, MissionWarning, parse_mission

if TYPE_CHECKING:
    from companion.world import qgc

MAX_FILE_BYTES = 16 * 2**20
PLAN_SUFFIXES = (".plan", ".waypoints")  # the formats `convert` writes in lat/lon: QGroundControl's, Mission Planner's
WPL_HEADER = "QGC WPL"  # Mission Planner's test of a waypoint file (MissionPlanner:ExtLibs/Utilities/MissionFile.cs)
FENCE_SUFFIX, RALLY_SUFFIXES = ".fen", (".rally", ".ral")  # Mission Planner's fence and rally files beside it
JSON_SUFFIXES = (".json", ".plan")


def kind_of(path: str | Path) -> str:
    """"wpl" (a QGC WPL text, by its header whatever the suffix), "plan" (.plan) or "json" (ours: .json, or any
    other suffix that holds a JSON object); MissionError naming the file for anything else."""
    source, suffix = str(path), Path(path).suffix.lower()
    head = _read_limited(path, source)[:4096].lstrip("\ufeff \t\r\n")
    if head.startswith(WPL_HEADER):
        return "wpl"
    if suffix == ".plan":
        return "plan"
    if suffix in JSON_SUFFIXES or head.startswith("{"):
        return "json"
    if suffix == FENCE_SUFFIX or suffix in RALLY_SUFFIXES:
        raise MissionError(source, "", "is a Mission Planner fence or rally file, not a mission: load the waypoint "
                           "file it goes with (the same name, beside it)", has_value=False)
    first = head.splitlines()[0][:40] if head else ""
    raise MissionError(source, "line 1", f'is not a mission file: a Mission Planner waypoint file starts "{WPL_HEADER} '
                       '110", ours and QGroundControl\'s are JSON (.json, .plan)', first, bool(head))


def load_mission(path: str | Path) -> Mission:
    """Load and validate a mission file; raises MissionError naming file, field and value.

    A QGroundControl plan (.plan) or a Mission Planner / QGC WPL 110 file (by its header) goes through
    companion/world/qgc.py (which may warn, MissionWarning); anything else is our mission JSON."""
    if kind_of(path) != "json":
        return load_document(path)[1]
    return parse_mission(read_json(path), str(path))


def load_document(path: str | Path, home: tuple[float, float, float | None] | None = None,
                  ) -> tuple[dict[str, Any], Mission]:
    """Any mission file (ours, .plan, .waypoints) as (its document in our format, the validated mission);
    `home` (--home) sets the document's home. Warnings as MissionWarning."""
    source = str(path)
    if kind_of(path) != "json":
        doc, where, notes = _read_plan(path)
    else:
        doc, where, notes = read_json(path), {}, []
    for note in notes:
        warnings.warn(MissionWarning(f"{path}: {note}"), stacklevel=2)
    if home is not None:
        from companion.world import qgc  # noqa: PLC0415 - pymavlink's dialect: only for a plan

        doc = qgc.with_home(doc, home, source)
    try:
        return doc, parse_mission(doc, source)
    except MissionError as err:
        from companion.world import qgc  # noqa: PLC0415 - pymavlink's dialect: only for a plan

        raise qgc.in_file(err, where) from None


def _read_plan(path: str | Path) -> tuple[dict[str, Any], dict[str, str], list[str]]:
    """(our mission document, doc path -> the file's path for messages, warnings) of a .plan or .waypoints."""
    from companion.world import qgc  # noqa: PLC0415 - pymavlink's dialect: only for a plan

    source, name = str(path), Path(path).stem
    if kind_of(path) == "wpl":
        fence, rally = _beside(path, (FENCE_SUFFIX,)), _beside(path, RALLY_SUFFIXES)
        doc, where, notes = qgc.wpl_document(_read_limited(path, source), source, name, fence, rally)
        taken = [f for f in (fence, rally) if f is not None]
        return doc, where, [f"read with {f[1]} beside it" for f in taken] + notes
    return qgc.plan_document(read_json(path), source, name)


def _beside(path: str | Path, suffixes: tuple[str, ...]) -> tuple[str, str] | None:
    """(text, name) of the first file beside `path` with its name and one of the suffixes, or None."""
    for suffix in suffixes:
        other = Path(path).with_suffix(suffix)
        if other.is_file():
            return _read_limited(other, str(other)), str(other)
    return None


def convert(src: str | Path, dst: str | Path, home: tuple[float, float, float | None] | None = None) -> list[str]:
    """Write the mission in `src` (ours, .plan, .waypoints) to `dst` in the format of its suffix; the notes
    say what the target format cannot hold. MissionError when the mission cannot fly or lacks a home."""
    from companion.world import qgc  # noqa: PLC0415 - pymavlink's dialect: only for a plan

    doc, mission = load_document(src, home)
    kind = Path(dst).suffix.lower()
    if kind in PLAN_SUFFIXES and mission.home is None:
        raise MissionError(str(src), "$.home", "a plan is in latitude and longitude: the mission needs a home "
                           "(a \"home\": {\"lat\", \"lon\", \"alt\"} field, or --home LAT,LON[,ALT])",
                           has_value=False)
    if kind == ".plan":
        plan, notes = qgc.plan_from(doc, mission)
        text = qgc.dumps(plan)
    elif kind == ".waypoints":
        text, notes = qgc.waypoints_from(doc, mission)
        fence, fence_notes = qgc.fen_from(doc, mission)
        for other, content in ((FENCE_SUFFIX, fence), (RALLY_SUFFIXES[0], qgc.rally_from(doc, mission))):
            beside = Path(dst).with_suffix(other)
            if content is not None:
                beside.write_text(content, encoding="utf-8")
                notes.append(f"wrote {beside} beside it (Mission Planner keeps it apart)")
            elif beside.exists():  # not this mission's, but it would be read with it
                notes.append(f"{beside} lies beside it and will be read with it: remove it if it is not this "
                             "mission's")
        notes += fence_notes
    else:
        text, notes = qgc.dumps(doc), []
    Path(dst).write_text(text, encoding="utf-8")
    return notes


def _read_limited(path: str | Path, source: str) -> str:
    """The text of a regular file of at most MAX_FILE_BYTES; refuses FIFOs, devices and directories before
    opening them (a FIFO would block forever, /dev/zero would fill the memory)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise MissionError(source, "", "no such file", has_value=False) from None
    except OSError as err:
        raise MissionError(source, "", f"cannot be read: {err.strerror or err}", has_value=False) from None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
                else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "a socket"
                if stat.S_ISSOCK(st.st_mode) else "not a regular file")
        raise MissionError(source, "", f"is {kind}, not a mission file", has_value=False)
    too_big = f"is larger than {MAX_FILE_BYTES // 2**20} MiB; a mission file is JSON text of a few kB to a few MB"
    if st.st_size > MAX_FILE_BYTES:
        raise MissionError(source, "", too_big, has_value=False)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)  # the file may have grown since the stat
        if len(data) > MAX_FILE_BYTES:
            raise MissionError(source, "", too_big, has_value=False)
        return data.decode("utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise MissionError(source, "", f"cannot be read: {err}", has_value=False) from None


def read_json(path: str | Path) -> Any:
    """A JSON file's document; MissionError naming the file (and line) when it cannot be read or decoded."""
    source = str(path)
    text = _read_limited(path, source)
    try:
        data = json.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as err:
        raise MissionError(source, f"line {err.lineno} column {err.colno}", f"not valid JSON: {err.msg}",
                           has_value=False) from None
    except RecursionError:  # the C parser's own guard, deeper than MAX_DEPTH by far
        raise MissionError(source, "", f"JSON nested deeper than the {MAX_DEPTH} levels allowed",
                           has_value=False) from None
    except ValueError as err:
        raise MissionError(source, "", str(err), has_value=False) from None
    return data


def not_a_mission(path: str | Path) -> str | None:
    """Why a file a glob picked up is not a mission (a JSON Schema, say), or None when it may be one.

    Only what is plainly something else is skipped; a broken mission still goes to `load_mission` and its error.
    """
    p = Path(path)
    try:
        if p.suffix.lower() != ".json" or not p.is_file() or p.stat().st_size > 16 * 2**20:
            return None
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    if isinstance(data, dict) and "$schema" in data and "properties" in data and "name" not in data:
        return "a JSON Schema, not a mission"
    return None


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows; numbers must be finite")


def vehicle_lists(path: str | Path, home: tuple[float, float, float | None] | None = None) -> qgc.VehicleLists:
    """The lists a file uploads: a .plan's or .waypoints' own items as written (QGC and MAVProxy upload those;
    a waypoint file's fence and rally points from the Mission Planner .fen and .rally beside it;
    the vehicle, not the companion, judges them), our JSON as `convert` writes it to a plan, about `home`
    (--home) if given. MissionError when the file is unreadable, or ours cannot fly."""
    from companion.world import qgc  # noqa: PLC0415 - pymavlink's dialect: only for a plan

    source, kind = str(path), kind_of(path)
    if kind == "plan":
        return qgc.plan_lists(read_json(path), source)
    if kind == "wpl":
        return qgc.with_beside(qgc.wpl_lists(_read_limited(path, source), source),
                               _beside(path, (FENCE_SUFFIX,)), _beside(path, RALLY_SUFFIXES))
    doc, mission = load_document(path, home)
    if mission.home is None:
        raise MissionError(source, "$.home", "a vehicle holds latitudes and longitudes: the mission needs a home "
                           "(a \"home\": {\"lat\", \"lon\", \"alt\"} field, or --home LAT,LON[,ALT])",
                           has_value=False)
    return qgc.plan_lists(qgc.plan_from(doc, mission)[0], source)


# -- the mission a vehicle holds ---------------------------------------------------------------------------

HELD_NAME = "vehicle-mission"  # the name of a mission downloaded from the vehicle (its log's, its report's)
SETTINGS_BLOCKS = ("planner", "sensor", "vehicle")
# the smallest mission our model takes: a settings file's blocks are checked inside it, so that a bad setting is
# refused with the model's own message, naming the settings file and the field
_SETTINGS_PROBE = {"name": "settings", "start": [0, 0], "waypoints": [[1, 0]], "world": {"bounds": [[-5, -5], [5, 5]]}}


def read_settings(path: str | Path) -> dict[str, Any]:
    """The planner, sensor and vehicle blocks of a settings file (`fly --settings`), checked: a JSON object
    with some of those three, or a whole mission of ours whose blocks are taken (its route and world are not).
    MissionError naming the file and the field."""
    source, data = str(path), read_json(path)
    if not isinstance(data, dict):
        raise MissionError(source, "$", "a settings file is a JSON object with planner, sensor and vehicle blocks "
                           "(or a mission of ours)", type(data).__name__)
    if "waypoints" in data or "world" in data:  # a mission of ours: it must be one
        parse_mission(data, source)
    else:
        extra = sorted(set(data) - set(SETTINGS_BLOCKS))
        if extra:
            raise MissionError(source, f"$.{extra[0]}", "is no setting: a settings file holds planner, sensor and "
                               "vehicle (the vehicle's mission gives the route and the world)", has_value=False)
        parse_mission({**_SETTINGS_PROBE, **data}, source)
    return {k: data[k] for k in SETTINGS_BLOCKS if k in data}


def held_mission(lists: qgc.VehicleLists, source: str, settings: dict[str, Any] | None = None,
                 name: str = HELD_NAME) -> Mission:
    """The mission a vehicle holds (its downloaded mission, fence and rally lists) as a validated mission, read as
    its plan would be (qgc.plan_of_lists, then qgc.plan_document): about the vehicle's home, the world its fence
    and exclusions (bounds: the fence's box, or the box round the points grown by qgc.BOUNDS_MARGIN_M), nothing
    else known; `settings` (read_settings) replace the planner, sensor and vehicle defaults. `source` names the
    vehicle in every message ("system 1 (PX4) on udpin://..."), and an item by its seq on the vehicle; what is
    flown differently is a MissionWarning, what cannot fly (an empty mission too) a MissionError."""
    from companion.world import qgc  # noqa: PLC0415 - pymavlink's dialect: only for a plan

    if not lists.mission:
        raise MissionError(source, "", "holds no mission: upload one first (from QGroundControl, MAVProxy's wp load "
                           "or `companion mission upload FILE --connect URL`), or fly a mission file",
                           has_value=False)
    try:
        doc, where, notes = qgc.plan_document(qgc.plan_of_lists(lists), source, name)
        doc["description"] = f"the mission {source} held"
        for block, values in (settings or {}).items():
            doc[block] = {**doc.get(block, {}), **values}
        for note in notes:
            warnings.warn(MissionWarning(f"{source}: {_on_vehicle(note, lists)}"), stacklevel=2)
        try:
            return parse_mission(doc, source)
        except MissionError as err:
            raise qgc.in_file(err, where) from None
    except MissionError as err:
        raise MissionError(source, _on_vehicle(err.path, lists), _on_vehicle(err.message, lists), err.value,
                           err.has_value) from None


_PLAN_ITEM = re.compile(r"\$\.mission\.items\[(\d+)\]")


def _on_vehicle(text: str, lists: qgc.VehicleLists) -> str:
    """A plan's place as the vehicle has it: its mission's item k is the seq the download named it by."""
    text = _PLAN_ITEM.sub(lambda m: lists.mission[int(m[1])].path, text)
    return text.replace("$.mission.plannedHomePosition", "home").replace("$.mission.items", "the mission")
