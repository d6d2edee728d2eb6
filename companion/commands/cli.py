"""`companion`: the command line. Exit codes: 0 success, 1 mission failed, 2 bad input, 130 Ctrl-C.

Each subcommand's module is imported only when it runs, so `companion plan` never loads MAVSDK.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
import warnings
from pathlib import Path

from companion.exitcode import ExitCode
from companion.outputs import PLOT_SUFFIXES, check_writable, plot_help
from companion.world.mission import ALGORITHMS, MissionError, MissionWarning, json_schema, load_mission, tunables_table

# subcommands that live in modules of their own: name -> module with add_parser(sub) and run(args)
EXTERNAL = {"sim": "companion.commands.sim", "fly": "companion.commands.fly", "replay": "companion.replay",
            "bench": "companion.commands.bench", "mission": "companion.commands.vehicle_mission"}


def bad_input(problem: str) -> int:
    """Say what is wrong with the command line in one line on stderr; the exit code for it."""
    print(f"companion: error: {problem}", file=sys.stderr)
    return ExitCode.BAD_INPUT


def cmd_plan(args: argparse.Namespace) -> int:
    from companion.planner.offline import run_offline

    if args.plot and (problem := check_writable("--plot", args.plot, PLOT_SUFFIXES)):
        return bad_input(problem)
    mission = load_mission(args.mission)
    if args.algorithm:
        mission = mission.with_algorithm(args.algorithm)
    result = run_offline(mission, known_map=args.known_map, clock=time.perf_counter, keep_scanned=bool(args.plot))
    if args.plot:
        from companion.plot import plot_plan

        args.plot = plot_plan(mission, result, args.plot).resolve()
    if args.json:
        print(json.dumps(result.to_json(), allow_nan=False))
    else:
        verdict = "reached" if result.reached else f"NOT reached: {result.failure}"
        print(f"{mission.name} [{result.algorithm}{', known map' if args.known_map else ''}]: {verdict}")
        print(f"  waypoints {result.waypoints_reached}/{result.waypoints}, path {result.path_length_m:.1f} m, "
              f"min clearance {result.min_clearance_m:.2f} m, collided: {'yes' if result.collided else 'no'}")
        print(f"  A* runs {result.astar_runs}, cells expanded {result.cells_expanded}, "
              f"mode switches {result.mode_switches}, planning time {result.planning_time_s * 1e3:.1f} ms")
        if args.plot:
            print(f"  plot: {args.plot}")
    return ExitCode.OK if result.reached else ExitCode.FAILED


def cmd_schema(args: argparse.Namespace) -> int:
    if args.out and (problem := check_writable("--out", args.out)):
        return bad_input(problem)
    text = tunables_table() if args.table else json.dumps(json_schema(), indent=2) + "\n"
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return ExitCode.OK


CONVERT_SUFFIXES = (".json", ".plan", ".waypoints")


def cmd_convert(args: argparse.Namespace) -> int:
    from companion.world import geodesy, qgc

    if problem := check_writable("OUT", args.output, CONVERT_SUFFIXES):
        return bad_input(problem)
    try:
        home = geodesy.parse_lat_lon_alt(args.home) if args.home else None
    except ValueError as err:
        return bad_input(f"--home {err}")
    for note in qgc.convert(args.input, args.output, home):
        print(f"companion: note: {note}", file=sys.stderr)
    print(f"wrote {args.output}")
    return ExitCode.OK


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
    """MissionWarning as one line on stderr, the rest as Python shows them."""
    if issubclass(category, MissionWarning):
        print(f"companion: warning: {message}", file=sys.stderr)
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


_python_showwarning = warnings.showwarning


def build_parser() -> argparse.ArgumentParser:
    from companion import __version__

    parser = argparse.ArgumentParser(prog="companion", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("plan", help="run the planner offline on an ideal vehicle")
    p.add_argument("mission", help="mission file (JSON)")
    p.add_argument("--algorithm", choices=ALGORITHMS, help="override the mission's planner")
    p.add_argument("--known-map", action="store_true", help="every obstacle is known before take-off")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="FILE", help=plot_help("draw the map, path and scanned cells"))
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("schema", help="print the JSON Schema of mission files")
    p.add_argument("--out", metavar="FILE", help="write it to FILE (missions/schema/mission.schema.json)")
    p.add_argument("--table", action="store_true", help="a Markdown table of the defaults instead")
    p.set_defaults(func=cmd_schema)

    p = sub.add_parser("convert", help="convert a mission: ours (.json) <-> QGroundControl (.plan), Mission "
                       "Planner (.waypoints)")
    p.add_argument("input", help="mission file: .json (ours), .plan or .waypoints")
    p.add_argument("output", help="file to write; its suffix says the format (.json, .plan, .waypoints)")
    p.add_argument("--home", metavar="LAT,LON[,ALT]",
                   help="the mission's home (origin of its x/y metres, AMSL altitude): needed to write a plan of a "
                        "mission in metres without a home field; replaces the mission's own")
    p.set_defaults(func=cmd_convert)

    for module in EXTERNAL.values():
        try:
            importlib.import_module(module).add_parser(sub)
        except ModuleNotFoundError as err:
            if err.name != module:
                raise
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    warnings.showwarning = _show_warning
    try:
        return args.func(args)
    except MissionError as err:
        print(f"companion: error: {err}", file=sys.stderr)
        return ExitCode.BAD_INPUT
    except KeyboardInterrupt:
        print("companion: interrupted", file=sys.stderr)
        return ExitCode.INTERRUPTED
    except BrokenPipeError:
        return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
