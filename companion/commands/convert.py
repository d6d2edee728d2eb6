"""`companion convert`: a mission from one format to another, by the files' suffixes: ours (.json),
QGroundControl's plan (.plan), Mission Planner's waypoints (.waypoints); companion/world/load.py does the
work. What the target format cannot hold is said in a note on stderr.

A plan (.plan, .waypoints) holds what is known before take-off: the obstacles a mission's vehicle senses in flight
(`"known": false`) have no place in it, and the mission converted back would fly straight through where they
stand. So the conversion refuses to drop them unless told to (--drop-unknown-obstacles): a round trip that
loses an obstacle must never happen by a note on stderr that scrolls by."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from companion.commands.options import bad_input
from companion.exitcode import ExitCode
from companion.outputs import check_writable
from companion.world import geodesy
from companion.world.load import PLAN_SUFFIXES, convert, load_document

CONVERT_SUFFIXES = (".json", ".plan", ".waypoints")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convert", help="convert a mission: ours (.json) <-> QGroundControl (.plan), Mission "
                       "Planner (.waypoints)", allow_abbrev=False)
    p.add_argument("input", help="mission file: .json (ours), .plan or .waypoints")
    p.add_argument("output", help="file to write; its suffix says the format (.json, .plan, .waypoints)")
    p.add_argument("--home", metavar="LAT,LON[,ALT]",
                   help="the mission's home (origin of its x/y metres, AMSL altitude): needed to write a plan of a "
                        "mission in metres without a home field; replaces the mission's own")
    p.add_argument("--drop-unknown-obstacles", action="store_true",
                   help="write a .plan or .waypoints without the obstacles not known before take-off (sensed in "
                        "flight), which those formats cannot hold; converted back, the mission has none of them")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if problem := check_writable("output", args.output, CONVERT_SUFFIXES):
        return bad_input(problem)
    try:
        home = geodesy.parse_lat_lon_alt(args.home) if args.home else None
    except ValueError as err:
        return bad_input(f"--home {err}")
    if Path(args.output).suffix.lower() in PLAN_SUFFIXES and not args.drop_unknown_obstacles:
        _, mission = load_document(args.input, home)
        unknown = [o.name or f"obstacle {i}" for i, o in enumerate(mission.world.obstacles) if not o.known]
        if unknown and mission.home is not None:  # (without a home, convert says first that a plan needs one)
            return bad_input(f"output {args.output}: a plan holds only what is known before take-off, and "
                             f"{len(unknown)} obstacle(s) of {args.input} are sensed in flight ({', '.join(unknown)}): "
                             "the mission converted back would fly straight through them; keep the .json, or pass "
                             "--drop-unknown-obstacles to write the plan without them")
    for note in convert(args.input, args.output, home):
        print(f"companion: note: {note}", file=sys.stderr)
    print(f"wrote {args.output}")
    return ExitCode.OK
