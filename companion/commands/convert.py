"""`companion convert`: a mission from one format to another, by the files' suffixes: ours (.json),
QGroundControl's plan (.plan), Mission Planner's waypoints (.waypoints); companion/world/load.py does the
work. What the target format cannot hold is said in a note on stderr."""

from __future__ import annotations

import argparse
import sys

from companion.commands.options import bad_input
from companion.exitcode import ExitCode
from companion.outputs import check_writable
from companion.world import geodesy
from companion.world.load import convert

CONVERT_SUFFIXES = (".json", ".plan", ".waypoints")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convert", help="convert a mission: ours (.json) <-> QGroundControl (.plan), Mission "
                       "Planner (.waypoints)", allow_abbrev=False)
    p.add_argument("input", help="mission file: .json (ours), .plan or .waypoints")
    p.add_argument("output", help="file to write; its suffix says the format (.json, .plan, .waypoints)")
    p.add_argument("--home", metavar="LAT,LON[,ALT]",
                   help="the mission's home (origin of its x/y metres, AMSL altitude): needed to write a plan of a "
                        "mission in metres without a home field; replaces the mission's own")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if problem := check_writable("OUT", args.output, CONVERT_SUFFIXES):
        return bad_input(problem)
    try:
        home = geodesy.parse_lat_lon_alt(args.home) if args.home else None
    except ValueError as err:
        return bad_input(f"--home {err}")
    for note in convert(args.input, args.output, home):
        print(f"companion: note: {note}", file=sys.stderr)
    print(f"wrote {args.output}")
    return ExitCode.OK
