"""What the commands share of the command line: argument groups and types, and the one-line error.

A command module (fly, sim, plan, ...) imports no other command: what two of them take alike lives here
(the fault flags and the signing key of `companion sim` and `companion fly`, the output checks and the live
view's run of `companion fly` and `companion guard`), or in commands/builtin.py
(the built-in sim's wiring, for `fly` and `bench --flights`).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from companion.exitcode import ExitCode
from companion.link.signing import KEY_ENV
from companion.link.url import MavlinkUrl
from companion.outputs import PLOT_SUFFIXES, Verbosity, check_writable
from companion.planner import astar

if TYPE_CHECKING:
    from companion.flight.shell import Flight
    from companion.world.mission import Faults, Mission


def print_error(problem: str) -> None:
    """One line on stderr, `companion: error: PROBLEM`, as argparse's own errors end."""
    print(f"companion: error: {problem}", file=sys.stderr)


def bad_input(problem: str) -> ExitCode:
    """Say what is wrong with the command line in one line on stderr; the exit code for it."""
    print_error(problem)
    return ExitCode.BAD_INPUT


def add_verbosity_arguments(p: argparse.ArgumentParser) -> None:
    """-q and -v, alike on every command (args.verbosity, a Verbosity)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", dest="verbosity", action="store_const", const=Verbosity.QUIET,
                   default=Verbosity.NORMAL, help="print the summary (and errors) only")
    g.add_argument("-v", "--verbose", dest="verbosity", action="store_const", const=Verbosity.VERBOSE,
                   help="print the detail too: the planner's reasoning (each A* run and why), the vehicle's modes")


def say(args: argparse.Namespace, text: str, level: Verbosity = Verbosity.NORMAL) -> None:
    """A command's line on stdout, when -q/-v asks for its level."""
    if level <= args.verbosity:
        print(text, flush=True)


COMPILE_NOTICE_S = 1.0  # a kernel loaded from numba's cache is ready well within this; a compile takes 9-50 s


def warm_up_astar(algorithm: str, verbosity: Verbosity) -> None:
    """Compile the A* kernel (or load it from numba's cache) before a command plans, and say so when it takes
    long (the first run after an install: 9-50 s that would otherwise be silence). A no-op for APF alone."""
    if algorithm == "apf":
        return
    failed: list[BaseException] = []

    def compile_kernel() -> None:
        try:
            astar.warm_up()
        except BaseException as err:  # noqa: BLE001 - re-raised on the command's thread
            failed.append(err)

    worker = threading.Thread(target=compile_kernel, name="astar-compile", daemon=True)
    t0 = time.monotonic()
    worker.start()
    worker.join(COMPILE_NOTICE_S)
    if worker.is_alive():
        if verbosity >= Verbosity.NORMAL:
            print("compiling the A* kernel (first run only) ...", file=sys.stderr, flush=True)
        worker.join()
        if verbosity >= Verbosity.NORMAL:
            print(f"compiled the A* kernel in {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    if failed:
        raise failed[0]


def _window(text: str) -> dict[str, float]:
    """T:D, simulated seconds: a fault from T for D seconds."""
    try:
        at, duration = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: T:D, start and duration in simulated seconds") from None
    return {"at": at, "duration": duration}


def _jump(text: str) -> dict[str, object]:
    """T:N,E[,D]: the position estimate jumps by (N, E, D) metres at T."""
    try:
        at, vector = text.split(":")
        offset = [float(x) for x in vector.split(",")]
        if len(offset) == 2:
            offset.append(0.0)
        if len(offset) != 3:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: T:N,E[,D], a time in simulated seconds and metres") from None
    return {"at": float(at), "offset": offset}


def _burst(text: str) -> tuple[float, float]:
    try:
        enter, leave = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: ENTER:EXIT, two probabilities per datagram") from None
    return enter, leave


def add_fault_arguments(p: argparse.ArgumentParser) -> None:
    """The fault knobs (sim/faults.py), shared by `companion sim` and `companion fly`; on top of a mission's own
    `faults` block. Times are simulated seconds since the sim started; every draw is seeded."""
    g = p.add_argument_group("faults the sim injects (vehicle time; added to the mission's faults block)")
    g.add_argument("--loss", type=float, metavar="P", help="datagrams lost both ways, probability each")
    g.add_argument("--loss-up", type=float, metavar="P", help="... companion -> vehicle only")
    g.add_argument("--loss-down", type=float, metavar="P", help="... vehicle -> companion only")
    g.add_argument("--burst", type=_burst, metavar="ENTER:EXIT",
                   help="Gilbert-Elliott bursts both ways: per datagram, the chance the link turns bad and that it "
                        "recovers (all lost while bad)")
    g.add_argument("--latency", type=float, metavar="MS", help="delay both ways, ms of simulated time")
    g.add_argument("--jitter", type=float, metavar="MS", help="extra delay, uniform in [0, MS] ms, both ways")
    g.add_argument("--blackout", type=_window, action="append", metavar="T:D", help="nothing passes from T for D s")
    g.add_argument("--sensor-dropout", type=_window, action="append", metavar="T:D",
                   help="no OBSTACLE_DISTANCE from T for D s")
    g.add_argument("--sensor-noise", type=float, metavar="M", help="range noise, standard deviation in metres")
    g.add_argument("--false-returns", type=float, metavar="P", help="a return from nothing, probability per sector")
    g.add_argument("--gps-jump", type=_jump, action="append", metavar="T:N,E[,D]",
                   help="LOCAL_POSITION_NED jumps by (N, E, D) m at T (a GPS glitch)")
    g.add_argument("--reboot", type=_window, action="append", metavar="T:D",
                   help="the autopilot restarts at T: silent D s, then back disarmed with a new boot time")
    g.add_argument("--fault-seed", type=int, metavar="N", help="seed of the random faults (default: the mission's, 0)")


def add_signing_argument(p: argparse.ArgumentParser, who: str) -> None:
    p.add_argument("--signing-key", metavar="FILE",
                   help=f"MAVLink 2 signing: FILE holds the 32-byte key as 64 hex characters; {who} (default: the "
                        f"file ${KEY_ENV} names, else no signing)")


def faults_from_args(args: argparse.Namespace, base: Faults | None) -> Faults | None:
    """The mission's faults with the command line's on top; raises ValueError naming the flag."""
    def link(loss: float | None) -> dict[str, float]:
        d: dict[str, float] = {}
        if loss is not None:
            d["loss"] = loss
        if args.burst is not None:
            d["burst_enter"], d["burst_exit"] = args.burst
        if args.latency is not None:
            d["latency"] = args.latency / 1e3  # the flags take ms (a radio's delay is quoted so), Faults seconds
        if args.jitter is not None:
            d["jitter"] = args.jitter / 1e3
        return d

    from companion.sim.faults import merged  # noqa: PLC0415 - the sim's model, pymavlink's dialect: not for `plan`

    up = args.loss if args.loss_up is None else args.loss_up
    down = args.loss if args.loss_down is None else args.loss_down
    try:
        return merged(base, seed=args.fault_seed, uplink=link(up), downlink=link(down),
                      blackouts=args.blackout or [], sensor_dropouts=args.sensor_dropout or [],
                      sensor_noise=args.sensor_noise, false_returns=args.false_returns,
                      position_jumps=args.gps_jump or [], reboots=args.reboot or [])
    except ValidationError as err:
        raise ValueError(_fault_problem(args, err.errors(include_url=False)[0])) from None


# a field of Faults -> the flag that sets it, and the flag's unit per the field's (seconds, 1 for the rest)
_FAULT_FLAGS = {"loss": ("--loss", "", 1.0), "burst_enter": ("--burst", "", 1.0), "burst_exit": ("--burst", "", 1.0),
                "latency": ("--latency", " ms", 1e3), "jitter": ("--jitter", " ms", 1e3),
                "blackouts": ("--blackout", " s", 1.0), "sensor_dropouts": ("--sensor-dropout", " s", 1.0),
                "reboots": ("--reboot", " s", 1.0), "position_jumps": ("--gps-jump", " s", 1.0),
                "sensor_noise": ("--sensor-noise", " m", 1.0), "false_returns": ("--false-returns", "", 1.0),
                "seed": ("--fault-seed", "", 1.0)}
_BOUNDS = {"le": "at most", "lt": "below", "ge": "at least", "gt": "above"}


def _fault_problem(args: argparse.Namespace, error: dict[str, Any]) -> str:
    """A Faults validation error as the command line's problem: the flag, its value and its bound in the flag's
    unit ("--latency 50000 ms: must be at most 10000 ms"), never the model's field name."""
    loc = [str(x) for x in error["loc"]]
    field = next((x for x in reversed(loc) if x in _FAULT_FLAGS), loc[0])
    flag, unit, scale = _FAULT_FLAGS.get(field, ("a fault", "", 1.0))
    one_way = {"uplink": ("--loss-up", args.loss_up), "downlink": ("--loss-down", args.loss_down)}.get(loc[0])
    if field == "loss" and one_way is not None and one_way[1] is not None:
        flag = one_way[0]  # the direction's own flag, not --loss
    value = error.get("input")
    shown = f" {value * scale:g}{unit}" if isinstance(value, int | float) else ""
    if len(loc) > 1 and loc[-1] in ("at", "duration", "offset"):
        unit = " s" if loc[-1] != "offset" else " m"
        shown = f" {loc[-1]} {value * scale:g}{unit}" if isinstance(value, int | float) else ""
    ctx = error.get("ctx") or {}
    bound = next((f"must be {_BOUNDS[k]} {ctx[k] * scale:g}{unit}" for k in _BOUNDS if k in ctx), error["msg"])
    return f"{flag}{shown}: {bound}"


def any_fault_given(args: argparse.Namespace) -> bool:
    return any(getattr(args, k) is not None for k in (
        "loss", "loss_up", "loss_down", "burst", "latency", "jitter", "blackout", "sensor_dropout", "sensor_noise",
        "false_returns", "gps_jump", "reboot", "fault_seed"))


def output_problems(args: argparse.Namespace) -> list[str]:
    """--view, --connect, --report, --plot and --log as every command that flies checks them (`fly`, `guard`)."""
    out = []
    if args.view is not None:
        from companion.view.server import parse_address  # noqa: PLC0415 - the live view's server: when asked for

        try:
            parse_address(args.view)
        except ValueError as err:
            out.append(f"--view {err}")
    if args.connect:
        try:
            MavlinkUrl.parse(args.connect)
        except ValueError as err:
            out.append(f"--connect: {err}")
    for flag, path, suffixes in (("--report", args.report, ()), ("--plot", args.plot, PLOT_SUFFIXES),
                                 ("--log", args.log, ())):
        if path and (problem := check_writable(flag, path, suffixes)):
            out.append(problem)
    if not args.log and not args.no_log and (problem := check_writable("logs/", Path("logs") / ".probe")):
        out.append(f"{problem}; name a log with --log FILE.tlog or fly with --no-log")
    return out


def fly_watched(args: argparse.Namespace, mission: Mission, fly: Callable[..., Awaitable[Flight]], where: str,
                truth: bool) -> int:
    """Run `fly(observer)` to its end, under the live view when --view asks for one (`truth`: the mission's unknown
    obstacles are shown as the world); the flight's exit code (bad input when the view cannot serve)."""
    import asyncio  # noqa: PLC0415 - a flight's: not for the commands that fly nothing

    if args.view is None:
        return asyncio.run(fly()).exit_code
    from companion.view import server as view  # noqa: PLC0415 - as parse_address in output_problems

    try:
        return asyncio.run(view.watch_flight(args.view, mission.with_known_map() if args.known_map else mission,
                                             truth, fly, where)).exit_code
    except view.ViewError as err:
        return bad_input(str(err))
