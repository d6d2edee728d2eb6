"""`companion replay`: read, summarise, plot, re-stream and re-check recorded flights (companion/replay/ does it).

Exit codes: 0 every log usable (and, with --check, every check agrees), 1 a --check divergence (or a
log that cannot be re-run), 2 nothing usable (not a log, empty, no mission for --check or --plot, bad
arguments).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from companion.commands.options import add_verbosity_arguments, bad_input, print_error
from companion.exitcode import ExitCode
from companion.link.tlog import TlogError
from companion.outputs import PLOT_SUFFIXES, Verbosity, check_writable, plot_help
from companion.replay.load import expand, load_log, make_setup
from companion.replay.rerun import TOLERANCE_M, check_result, rerun
from companion.replay.stream import parse_out, stream
from companion.replay.summary import PlotView, plot_title, print_check, print_summary, summary
from companion.world.load import load_mission


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="summarise, plot, re-stream or re-check recorded flights (.tlog)",
                       allow_abbrev=False,
                       description="Read flight logs written by `companion fly` (or any .tlog). With --check, "
                                   "re-run the whole flight (the flight machine on the logged inputs) and compare "
                                   f"every setpoint (tolerance {TOLERANCE_M * 1e3:g} mm), command, MAVSDK action "
                                   "and the ending with what the flight did.")
    p.add_argument("logs", nargs="+", metavar="LOG", help=".tlog files, or folders searched for *.tlog")
    p.add_argument("--mission", metavar="M", help="mission file (default: the one in the sidecar LOG.json)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="FILE", help=plot_help("draw the map, planned and flown path, and position "
                                                            "and setpoint against time; one log only"))
    p.add_argument("--check", action="store_true",
                   help="re-run the flight on the logged inputs; exit 1 at the first thing that differs")
    p.add_argument("--out", metavar="URL", help="stream the vehicle's frames to udpout:HOST:PORT (or udp:HOST:PORT) "
                                                 "in their recorded timing; one log only")
    p.add_argument("--view", metavar="[HOST:]PORT",
                   help="replay the flight in a live view in the browser at http://HOST:PORT/ (HOST default "
                        "127.0.0.1; PORT 0: any free port), at the flight's pace (see --speedup); one log only")
    # the one time-scale name fly, sim and bench use; --rate (once --out's) and --speed (once --view's) still work:
    # docs/replay-and-view.md showed them, and command lines in scripts may hold them
    p.add_argument("--speedup", "--rate", "--speed", dest="speedup", type=float, default=1.0, metavar="X",
                   help="with --out or --view: X times the flight's vehicle time (default 1; --rate and --speed: "
                        "its old names)")
    add_verbosity_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    paths, problems = expand(args.logs)
    one = len(paths) == 1 and not problems
    if (args.plot or args.out or args.view) and not one:
        return bad_input("--plot, --out and --view take exactly one log")
    if args.view is not None:
        from companion.view.server import parse_address  # noqa: PLC0415 - the live view's server: when asked for

        try:
            parse_address(args.view)
        except ValueError as err:
            return bad_input(f"--view {err}")
    if args.plot and (problem := check_writable("--plot", args.plot, PLOT_SUFFIXES)):
        return bad_input(problem)
    target = None
    if args.out:
        try:
            target = parse_out(args.out)
        except ValueError as err:
            return bad_input(f"--out: {err}")
    if (args.out or args.view is not None) and not (math.isfinite(args.speedup) and args.speedup > 0):
        return bad_input(f"--speedup {args.speedup:g}: must be a positive number")
    mission_arg = load_mission(args.mission) if args.mission else None  # MissionError: the CLI exits 2
    for problem in problems:
        print_error(problem)
    results: list[dict[str, Any]] = [{"log": problem.split(":")[0], "usable": False, "error": problem}
                                     for problem in problems]
    codes = [ExitCode.BAD_INPUT] * len(problems)
    for path in paths:
        entry: dict[str, Any] = {"log": str(path)}
        try:
            log = load_log(path)
        except TlogError as err:
            print_error(str(err))
            results.append({**entry, "usable": False, "error": err.message})
            codes.append(ExitCode.BAD_INPUT)
            continue
        if not log.records:
            why = "empty file" if log.size == 0 else f"not a .tlog (no MAVLink record found in {log.size} bytes)"
            print_error(f"{path}: {why}")
            results.append({**entry, "usable": False, "error": why, "damage": log.damage()})
            codes.append(ExitCode.BAD_INPUT)
            continue
        setup = make_setup(log, mission_arg, f"--mission {args.mission}" if args.mission else None)
        if args.view is not None:
            if setup.mission is None:
                return bad_input(f"{path}: --view needs the mission: none in a sidecar LOG.json; pass --mission")
            from companion.view import server as view  # noqa: PLC0415 - as above

            try:
                r = view.watch_replay(args.view, log, setup, args.speedup, rerun)
            except view.ViewError as err:
                return bad_input(str(err))
        else:
            r = rerun(log, setup)
        s = summary(log, r)
        s["usable"] = True
        code = ExitCode.OK
        if args.check:
            if setup.mission is None:
                print_error(f"{path}: --check needs the mission: none in a sidecar LOG.json; pass --mission")
                s["check"] = None
                code = ExitCode.BAD_INPUT
            else:
                s["check"] = check_result(r)
                code = ExitCode.OK if s["check"]["ok"] else ExitCode.FAILED
                if not args.json:
                    print_check(path, s["check"], log, r)
        elif not args.json:
            print_summary(s, args.verbosity)
        if args.plot:
            if r.machine is None:
                print_error(f"{path}: --plot needs the flight re-run: {r.why_not}")
                code = ExitCode.BAD_INPUT if code == ExitCode.OK else code
            else:
                from companion.plot import plot_replay  # noqa: PLC0415 - matplotlib: only when a figure is drawn

                written = plot_replay(setup.mission, PlotView(r), args.plot, title=plot_title(s)).resolve()
                s["plot"] = str(written)
                if not args.json:
                    print(f"  plot: {written}")
        if target is not None:
            host, port = target
            wall = (log.records[-1].t_us - log.records[0].t_us) * 1e-6 / args.speedup
            if args.verbosity >= Verbosity.NORMAL:
                print(f"streaming {path} to {host}:{port} at {args.speedup:g}x ({wall:.1f} s) ...", file=sys.stderr)
            sent, took = stream(log.records, host, port, args.speedup)
            # "rate": the --json key scripts read since --out had --rate; its value is the speedup
            s["out"] = {"url": args.out, "rate": args.speedup, "frames": sent, "wall_s": round(took, 3)}
            if not args.json:
                print(f"  streamed {sent} frames to {host}:{port} in {took:.1f} s")
        results.append(s)
        codes.append(code)
    if args.json:
        doc = results[0] if one else {"logs": results}
        print(json.dumps(_finite(doc), allow_nan=False, default=str))
    # a divergence is what a user looks for in a folder of flights; 2 only when no log was usable (the
    # unusable ones have been named on stderr)
    if ExitCode.FAILED in codes:
        return ExitCode.FAILED
    return ExitCode.OK if ExitCode.OK in codes else ExitCode.BAD_INPUT


def _finite(value: Any) -> Any:
    """JSON has no NaN or infinity: a vehicle may still report them (NaN positions before a fix)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value
