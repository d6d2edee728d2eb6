"""`companion plan`: run the planner offline on an ideal vehicle (no MAVLink, no sim), print or plot the result.

Exit codes: 0 the mission's last waypoint was reached, 1 it was not, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import time

from companion.collector import start_up_spared
from companion.commands.options import add_verbosity_arguments, bad_input, say, warm_up_astar
from companion.exitcode import ExitCode
from companion.outputs import PLOT_SUFFIXES, Verbosity, check_writable, clearance_text, plot_help
from companion.planner import offline
from companion.world.load import load_mission
from companion.world.mission import ALGORITHMS


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="run the planner offline on an ideal vehicle", allow_abbrev=False)
    p.add_argument("mission", help="mission file (JSON)")
    p.add_argument("--algorithm", choices=ALGORITHMS, help="override the mission's planner")
    p.add_argument("--known-map", action="store_true", help="every obstacle is known before take-off")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="FILE", help=plot_help("draw the map, path and scanned cells"))
    add_verbosity_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.plot and (problem := check_writable("--plot", args.plot, PLOT_SUFFIXES)):
        return bad_input(problem)
    mission = load_mission(args.mission)
    if args.algorithm:
        mission = mission.with_algorithm(args.algorithm)
    with start_up_spared() as loaded:
        warm_up_astar(mission.planner.algorithm, Verbosity.QUIET if args.json else args.verbosity)
        loaded()
        result = offline.run_offline(mission, known_map=args.known_map, clock=time.perf_counter,
                                     keep_scanned=bool(args.plot))
    if args.plot:
        from companion.plot import plot_plan  # noqa: PLC0415 - matplotlib: only when a figure is drawn

        args.plot = plot_plan(mission, result, args.plot, known_map=args.known_map).resolve()
    if args.json:
        print(json.dumps(result.to_json(), allow_nan=False))
    else:
        for _t_s, text in result.events:  # -v: the planner's reasoning on the way (the default is the summary)
            say(args, text, Verbosity.VERBOSE)
        verdict = "reached" if result.reached else f"NOT reached: {result.failure}"
        print(f"{mission.name} [{result.algorithm}{', known map' if args.known_map else ''}]: {verdict}")
        clearance = clearance_text(result.min_clearance_m, mission.inflation_m)
        print(f"  waypoints {result.waypoints_reached}/{result.waypoints}, path {result.path_length_m:.1f} m, "
              f"min clearance {clearance}, collided: {'yes' if result.collided else 'no'}")
        print(f"  A* runs {result.astar_runs}, cells expanded {result.cells_expanded}, "
              f"mode switches {result.mode_switches}, planning time {result.planning_time_s * 1e3:.1f} ms")
        if args.plot:
            print(f"  plot: {args.plot}")
    return ExitCode.OK if result.reached else ExitCode.FAILED
