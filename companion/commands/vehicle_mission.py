"""`companion mission`: the mission held by the vehicle, uploaded from a file or downloaded to one.

    companion mission upload missions/qgc-field.plan --connect udpin://0.0.0.0:14550
    companion mission download vehicle.plan --connect udpin://0.0.0.0:14550

FILE is ours (.json, written as `companion convert` writes a plan), a QGroundControl .plan or a Mission
Planner .waypoints; a .plan's and a .waypoints' own items go up as written (QGC and MAVProxy upload those: the
vehicle judges them), with the plan's geofence and rally points. OUT's suffix says what is written: .plan
(mission, fence and rally), .waypoints (the mission, home first) or .json (ours, through the plan reader, so
what the companion cannot fly is refused in one line). ArduPilot holds home as seq 0 (sent first on upload, read
back as the plan's home on download); PX4 holds none, and its home comes from HOME_POSITION.

The protocol itself is companion/link/mission_transfer.py (sans-I/O); its asyncio shell over the relay, shared
with `companion fly --connect` without a file, is commands/mission_link.py. Exit codes:
0 done, 1 the vehicle refused or the link failed (the line says which item), 2 bad input.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

from companion.commands.mission_link import MissionLink, TransferFailed, download, session, upload_tried
from companion.exitcode import ExitCode
from companion.link.mission_transfer import FENCE, MISSION, RALLY, RETRIES, TIMEOUT_S
from companion.link.relay import LinkError
from companion.link.signing import SigningKeyError, load_key
from companion.link.url import MavlinkUrl
from companion.outputs import check_writable
from companion.world import geodesy, load, qgc
from companion.world.mission import MissionError, parse_mission

OUT_SUFFIXES = (".plan", ".waypoints", ".json")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mission", help="upload a mission file to the vehicle, or download the vehicle's mission",
                       allow_abbrev=False)
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    up = actions.add_parser("upload", help="upload FILE (.json, .plan, .waypoints) to the vehicle", allow_abbrev=False)
    up.add_argument("file", metavar="FILE", help="mission file: .json (ours), .plan or .waypoints")
    up.add_argument("--home", metavar="LAT,LON[,ALT]", help="for a mission of ours in metres without a home field: "
                    "where its origin is (as `companion convert --home`)")
    down = actions.add_parser("download", help="download the vehicle's mission to OUT", allow_abbrev=False)
    down.add_argument("output", metavar="OUT", help="file to write; its suffix says the format (.plan, .waypoints, "
                      ".json)")
    for q in (up, down):
        q.add_argument("--connect", required=True, metavar="URL",
                       help="vehicle link, MAVSDK or pymavlink syntax (udpin://0.0.0.0:14550, tcpout://HOST:5760, "
                            "serial:///dev/ttyACM0:57600)")
        q.add_argument("--connect-timeout", type=float, default=15.0, metavar="S",
                       help="how long to wait for the autopilot's first heartbeat, wall seconds (default 15)")
        q.add_argument("--timeout", type=float, default=TIMEOUT_S, metavar="S",
                       help=f"seconds to wait for an answer before asking again, {RETRIES} times (default "
                            f"{TIMEOUT_S:g}, the protocol's; a download re-requests an item after a sixth of it, as "
                            "QGC does; more on a slow radio)")
        q.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing: FILE holds the 32-byte key as 64 "
                       "hex characters")
    p.set_defaults(func=run)


def _error(text: str, code: ExitCode) -> int:
    print(f"companion: error: {text}", file=sys.stderr)
    return code


def run(args: argparse.Namespace) -> int:
    try:
        url = MavlinkUrl.parse(args.connect)
        key = load_key(args.signing_key)
    except (ValueError, SigningKeyError) as err:
        return _error(f"--connect: {err}" if isinstance(err, ValueError) else str(err), ExitCode.BAD_INPUT)
    for flag, value in (("--timeout", args.timeout), ("--connect-timeout", args.connect_timeout)):
        if not value > 0:
            return _error(f"{flag} {value:g}: must be a positive number of seconds", ExitCode.BAD_INPUT)
    if args.action == "upload":
        try:
            lists = load.vehicle_lists(args.file, geodesy.parse_lat_lon_alt(args.home) if args.home else None)
        except ValueError as err:
            return _error(f"--home {err}", ExitCode.BAD_INPUT)
        except MissionError as err:
            return _error(str(err), ExitCode.BAD_INPUT)
        work = _upload(lists, with_fence=Path(args.file).suffix.lower() != ".waypoints")
    else:
        if problem := check_writable("OUT", args.output, OUT_SUFFIXES):
            return _error(problem, ExitCode.BAD_INPUT)
        work = _download(Path(args.output))
    try:
        return asyncio.run(session(url.mavsdk, key, args.connect_timeout, args.timeout, work))
    except (LinkError, TransferFailed) as err:
        return _error(str(err), ExitCode.FAILED)


def _upload(lists: qgc.VehicleLists, with_fence: bool):  # noqa: ANN202 - the session's work
    async def work(link: MissionLink) -> int:
        print(await upload_tried(link, lists, with_fence))
        return ExitCode.OK

    return work


def _download(out: Path):  # noqa: ANN202 - the session's work
    async def work(link: MissionLink) -> int:
        held = await download(link, (MISSION,) if out.suffix.lower() == ".waypoints" else (MISSION, FENCE, RALLY))
        suffix = out.suffix.lower()
        if suffix == ".waypoints":
            text = qgc.wpl_of_lists(held.lists)
        else:
            plan = qgc.plan_of_lists(held.lists)
            text = qgc.dumps(plan)
            if suffix == ".json":
                try:
                    doc, _, notes = qgc.plan_document(plan, str(out), out.stem)
                    parse_mission(doc, str(out))
                except MissionError as err:
                    return _error(f"the vehicle's mission is no companion mission: {err.message} (at "
                                  f"{err.path}); download it to a .plan instead", ExitCode.FAILED)
                for note in notes:
                    print(f"companion: note: {note}", file=sys.stderr)
                text = qgc.dumps(doc)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
        print(f"{held.summary()}; wrote {out}")
        return ExitCode.OK

    return work
