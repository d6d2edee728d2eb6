"""`companion fly`: the command line, checked before anything starts.

Without --connect it starts the built-in sim (sim/) on loopback ports of its own and flies the
shell (`flight.shell.Flight`) against it, through commands/builtin.py: the flight itself neither
imports nor asks about the sim.

Without a mission file, `--connect` flies the mission the vehicle holds: commands/mission_link.py downloads its
mission, geofence and rally points first (as `companion mission download` does, on a session of its own that is
closed before the flight's opens), and world/load.py's `held_mission` reads them as the plan they make; a vehicle
that holds none is refused in one line before anything is armed.

The built-in sim runs in lockstep with the companion by default (sim/lockstep.py): from the take-off
on it steps on only once the companion has answered its last position, so `--speedup` is a cap, `--speedup
max` runs as fast as the slower side allows, and a flight is the same flight however busy the machine
is (at a cap, unless the process stalls for over 50 ms: the keepalive then resends a hold).
`--no-lockstep` runs it free on the wall clock, as before. A real vehicle (--connect) is never lockstepped.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.commands.builtin import Prepare, SimFailed, anchored, fly_builtin
from companion.commands.mission_link import TransferFailed, download, session, upload_to_guard
from companion.commands.options import (
    add_fault_arguments,
    add_signing_argument,
    add_verbosity_arguments,
    any_fault_given,
    bad_input,
    faults_from_args,
    fly_watched,
    output_problems,
    print_error,
    say,
    warm_up_astar,
)
from companion.exitcode import ExitCode
from companion.flight.vocabulary import MachineOptions
from companion.link.mission_transfer import TIMEOUT_S
from companion.link.relay import LinkError
from companion.link.signing import SigningKeyError, load_key
from companion.link.tlog import default_log_path
from companion.link.url import MavlinkUrl
from companion.outputs import Verbosity, describe_faults, plot_help
from companion.world.load import held_mission, load_mission, read_settings, vehicle_lists
from companion.world.mission import ALGORITHMS, Mission, MissionError

if TYPE_CHECKING:
    from companion.flight.shell import Flight, FlyOptions

DEFAULT_SPEEDUP = 5.0
MAX_SPEEDUP = 100.0  # a number beyond this is no pace anyone watches: --speedup max says "as fast as it goes"


def speedup_arg(text: str) -> float:
    """--speedup: a number, or "max" (math.inf: lockstep, as fast as the slower side allows)."""
    if text.strip().lower() == "max":
        return math.inf
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):  # "inf" is no pace: max says what it means
        raise argparse.ArgumentTypeError(f"{text!r}: a number of times real time, or max")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fly", help="fly a mission over MAVLink (default: against the built-in sim)", allow_abbrev=False)
    p.add_argument("mission", nargs="?", help="mission file (.json, .plan, .waypoints); without one, --connect "
                   "flies the mission the vehicle holds (its mission, geofence and rally points, downloaded)")
    add_verbosity_arguments(p)
    p.add_argument("--connect", metavar="URL",
                   help="vehicle link, MAVSDK syntax (udpin://0.0.0.0:14540, serial:///dev/ttyACM0:57600); "
                        "default: start the built-in sim")
    p.add_argument("--settings", metavar="FILE.json",
                   help="with --connect and no mission file: the planner, sensor and vehicle settings of the "
                        "vehicle's mission (a JSON object with those blocks, or a mission of ours whose blocks are "
                        "taken; default: the defaults)")
    p.add_argument("--algorithm", choices=ALGORITHMS, help="override the mission's planner")
    p.add_argument("--guard", action="store_true",
                   help="upload the mission (with its geofence and rally points) and let the autopilot fly it in "
                        "AUTO / Mission mode; the companion takes over (GUIDED / OFFBOARD) only where an obstacle "
                        "blocks the leg ahead, flies round it and hands back to the mission (docs/flying.md)")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4",
                   help="flavour of the built-in sim (a real vehicle tells its own)")
    p.add_argument("--speedup", type=speedup_arg, default=None, metavar="N|max",
                   help=f"built-in sim only: simulated time / wall time at most (default {DEFAULT_SPEEDUP:g}); max: "
                        "as fast as the sim and the companion go in lockstep")
    p.add_argument("--lockstep", action="store_true",
                   help="with --connect: the vehicle is a `companion sim --lockstep` waiting for each answer, so "
                        "between frames its clock runs on at 1x (the pace of its guard), not at its measured rate")
    p.add_argument("--no-lockstep", action="store_true",
                   help="built-in sim only: run it free on the wall clock instead of in lockstep with the companion "
                        "(at a high speedup the companion may then fall behind the vehicle)")
    sensing = p.add_mutually_exclusive_group()
    sensing.add_argument("--known-map", action="store_true", help="every obstacle of the mission is known")
    sensing.add_argument("--virtual-sensor", action="store_true",
                         help="compute range readings from the mission's world and the reported position")
    logs = p.add_mutually_exclusive_group()
    logs.add_argument("--log", metavar="FILE.tlog", help="flight log path (default logs/<time>_<mission>.tlog)")
    logs.add_argument("--no-log", action="store_true", help="do not write a flight log")
    p.add_argument("--report", metavar="FILE.json", help="write the flight report as JSON")
    p.add_argument("--plot", metavar="FILE", help=plot_help("draw the flown path over the map"))
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="give up the mission after S seconds of vehicle time in offboard (default: no limit; "
                        "a flight that makes no progress for --stall seconds ends all the same)")
    p.add_argument("--stall", type=float, default=60.0, metavar="S",
                   help="a flight that reaches no waypoint, shortens its planned path and flies over no new "
                        "ground for S seconds of vehicle time is stuck and lands (default 60)")
    p.add_argument("--on-finish", choices=["land", "hold", "rtl", "return"], default=None,
                   help="after the last waypoint: land there (default), hold there, rtl (the autopilot's own "
                        "return, a straight line home), or return (fly back to the start round what the planner "
                        "knows, then land); a mission that ends in NAV_LOITER_UNLIM holds by default")
    p.add_argument("--position-only", action="store_true",
                   help="send position-only setpoints (type_mask 3576) instead of position + velocity "
                        "feed-forward (3520), for autopilots that take no velocity")
    p.add_argument("--yaw-along-path", action="store_true", help="turn the vehicle's nose along the path")
    p.add_argument("--connect-timeout", type=float, default=15.0, metavar="S",
                   help="how long to wait for the autopilot's first heartbeat, wall seconds (default 15)")
    p.add_argument("--link-timeout", type=float, default=3.0, metavar="S",
                   help="the link is lost after S seconds of vehicle time without a heartbeat or a position "
                        "(default 3)")
    p.add_argument("--view", metavar="[HOST:]PORT",
                   help="serve a live view of the flight (map, obstacle memory, A* scan, path, vehicle) to a browser "
                        "at http://HOST:PORT/ (HOST default 127.0.0.1; PORT 0: any free port)")
    p.add_argument("--arm-delay", type=float, default=None, metavar="S", help=argparse.SUPPRESS)
    add_signing_argument(p, "the companion signs what it sends and ignores the vehicle's unsigned frames (the "
                            "built-in sim gets the same key)")
    add_fault_arguments(p)  # built-in sim only
    p.set_defaults(func=run)


def problems(args: argparse.Namespace) -> list[str]:
    """Everything wrong with the command line, found before anything starts."""
    out = []
    if args.mission is None and not args.connect:
        out.append("no mission: name a mission file, or --connect URL to fly the mission the vehicle holds")
    if args.guard and args.mission is None:
        out.append("--guard flies a mission file in the autopilot's own mission mode: name the file")
    if args.settings and args.mission is not None:
        out.append("--settings applies to the vehicle's mission (--connect without a mission file); a mission file "
                   "holds its own settings")
    for flag, value in (("--timeout", args.timeout), ("--connect-timeout", args.connect_timeout),
                        ("--link-timeout", args.link_timeout), ("--stall", args.stall)):
        if value is not None and not (math.isfinite(value) and value > 0):
            out.append(f"{flag} {value:g}: must be a positive number of seconds")
    if args.speedup is not None:
        if args.connect:
            out.append("--speedup applies to the built-in sim only; a real vehicle runs in real time")
        elif math.isinf(args.speedup) and args.speedup > 0:
            if args.no_lockstep:
                out.append("--speedup max needs the lockstep: without it the sim would not know how fast to run")
        elif not (math.isfinite(args.speedup) and 0 < args.speedup <= MAX_SPEEDUP):
            out.append(f"--speedup {args.speedup:g}: must be in (0, {MAX_SPEEDUP:g}] or max")
    if args.lockstep and not args.connect:
        out.append("--lockstep applies to --connect (the built-in sim runs in lockstep already)")
    if args.no_lockstep and args.connect:
        out.append("--no-lockstep applies to the built-in sim only; a real vehicle is never lockstepped")
    if args.connect and any_fault_given(args):
        out.append("fault injection (--loss, --blackout, ...) applies to the built-in sim only; run `companion sim` "
                   "with the faults and fly it with --connect")
    return out + output_problems(args)


def held(args: argparse.Namespace, key: bytes | None, settings: dict[str, Any] | None) -> Mission | ExitCode:
    """The mission the vehicle on --connect holds, downloaded (mission, geofence, rally points) and read as its plan
    would be; the download's line said. FAILED when the download fails; MissionError (exit 2) when the vehicle holds
    no mission or one the companion cannot fly, before anything is armed."""
    try:
        got = asyncio.run(session(MavlinkUrl.parse(args.connect).mavsdk, key, args.connect_timeout, TIMEOUT_S,
                                  download))
    except (LinkError, TransferFailed) as err:
        print_error(f"the vehicle's mission was not downloaded: {err}")
        return ExitCode.FAILED
    say(args, got.summary())
    mission = held_mission(got.lists, f"{got.vehicle} on {args.connect}", settings)
    return mission.model_copy(update={"description": f"{mission.description}: {got.summary()}"})


def release_llvm_pages() -> int:
    """Drop from this process the pages of LLVM's library (llvmlite, under numba) it has not written; returns
    the bytes let go (0: numba not loaded, or not Linux).

    Loading LLVM runs its static initialisers, spread over its whole ~80 MiB of code: about 100 MiB of RSS a
    flight holds from then on, though once the kernels are loaded (astar.warm_up; the hybrid step's kernels load
    with the planner, a few pages) LLVM runs again only to compile a kernel anew. Only mappings without a written
    page go (no write permission, no private or anonymous page: the file's bytes as they are), so a later touch
    reads them back from the file; the page cache keeps them for other processes, free for the kernel to reclaim."""
    if "llvmlite.binding" not in sys.modules:
        return 0
    import ctypes  # noqa: PLC0415 - only when numba is loaded, on Linux
    import mmap  # noqa: PLC0415 - as ctypes

    try:
        smaps = Path("/proc/self/smaps").read_text()
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return 0
    libc.madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    mappings: list[dict] = []
    for line in smaps.splitlines():
        head = line.split()
        if not head:
            continue
        if not head[0].endswith(":"):  # a mapping's first line: "start-end perms offset dev inode [path]"
            start, end = (int(x, 16) for x in head[0].split("-"))
            mappings.append({"start": start, "end": end, "perms": head[1], "path": head[5] if len(head) > 5 else ""})
        elif head[0] in ("Private_Dirty:", "Anonymous:") and mappings:
            mappings[-1][head[0]] = int(head[1])
    released = 0
    for m in mappings:
        if ("llvmlite" in m["path"] and "w" not in m["perms"] and not m.get("Private_Dirty:")
                and not m.get("Anonymous:")
                and libc.madvise(m["start"], m["end"] - m["start"], mmap.MADV_DONTNEED) == 0):
            released += m["end"] - m["start"]
    return released


def guard_upload(mission_file: str, mission: Mission, key: bytes | None, connect_timeout_s: float,
                 quiet: bool = False) -> Prepare:
    """--guard: before the flight, on a session of its own, the mission (its geofence and rally points) goes up as
    `companion mission upload` sends it, about the home the flight's frame has (builtin.anchored), and the
    flight is told the items as the vehicle holds them (their seqs: ArduPilot's from 1)."""
    from companion.flight.guard import mission_steps  # noqa: PLC0415 - as FlyOptions in run

    lists = vehicle_lists(mission_file, (mission.home.lat, mission.home.lon, mission.home.alt))

    async def prepare(url: str, options: FlyOptions) -> FlyOptions:
        up = await session(url, key, connect_timeout_s, TIMEOUT_S, lambda link: upload_to_guard(link, lists))
        if not quiet:
            print(up.line, flush=True)
        for warning in up.warnings:
            print(f"companion: warning: {warning}", file=sys.stderr, flush=True)
        return replace(options, guarded=mission_steps(lists.mission, mission, up.first_seq),
                       machine=replace(options.machine, auto_speed_m_s=up.speed_m_s))

    return prepare


def run(args: argparse.Namespace) -> int:
    # a mission file's bad input exits 2 here, before anything starts
    mission = load_mission(args.mission) if args.mission is not None else None
    found = problems(args)
    key = faults = settings = None
    try:
        key = load_key(args.signing_key)
        faults = faults_from_args(args, mission.faults) if mission is not None and not args.connect else None
        settings = read_settings(args.settings) if args.settings and args.mission is None else None
    except (SigningKeyError, ValueError, MissionError) as err:
        found.append(str(err))
    for problem in found:
        bad_input(problem)
    if found:
        return ExitCode.BAD_INPUT
    if mission is None:
        mission = held(args, key, settings)
        if isinstance(mission, ExitCode):
            return mission
    if args.algorithm:
        mission = mission.with_algorithm(args.algorithm)
    if args.guard:
        if args.connect and mission.home is None:
            return bad_input(f"{args.mission}: --guard --connect uploads latitudes and longitudes: the mission needs "
                             "a home (a \"home\": {\"lat\", \"lon\", \"alt\"} field)")
        mission = anchored(mission, args.autopilot)
    # what the sim injects (nothing a real vehicle is told of): the sidecar keeps it, for `companion replay` to show
    mission = mission.model_copy(update={"faults": faults})
    log = None
    if not args.no_log:
        log = Path(args.log) if args.log else default_log_path("logs", mission.name, time.time())
    from companion.flight.shell import FlyOptions  # noqa: PLC0415 - the asyncio shell: when a flight starts (cli.py)

    # the mission's own end (a NAV_LOITER_UNLIM holds for good) unless the command line says otherwise
    on_finish = args.on_finish or mission.finish or "land"
    machine = MachineOptions(known_map=args.known_map, virtual_sensor=args.virtual_sensor, on_finish=on_finish,
                             timeout_s=args.timeout, link_timeout_s=args.link_timeout, stall_s=args.stall,
                             feed_forward=not args.position_only, yaw_along_path=args.yaw_along_path,
                             where=args.connect or "the built-in sim")
    options = FlyOptions(url=MavlinkUrl.parse(args.connect).mavsdk if args.connect else "", machine=machine,
                         mission_file=None if args.mission is None else str(args.mission), log=log,
                         report=Path(args.report) if args.report else None,
                         plot=Path(args.plot) if args.plot else None, connect_timeout_s=args.connect_timeout,
                         signing_key=key, lockstep=bool(args.connect and args.lockstep), verbosity=args.verbosity,
                         faults=describe_faults(faults))
    extra: dict[str, Any] = {} if args.arm_delay is None else {"arm_delay_s": args.arm_delay}
    if args.guard:
        extra["prepare"] = guard_upload(args.mission, mission, key, args.connect_timeout,
                                        quiet=args.verbosity < Verbosity.NORMAL)
    speedup = args.speedup or DEFAULT_SPEEDUP

    async def fly(observer=None) -> Flight:
        flying = replace(options, observer=observer)
        if args.connect:
            from companion.flight.shell import Flight  # noqa: PLC0415 - as FlyOptions above

            if args.guard:
                flying = await extra["prepare"](flying.url, flying)
            flight = Flight(mission, flying)
            await flight.run()
            return flight
        return await fly_builtin(mission, flying, args.autopilot, speedup, lockstep=not args.no_lockstep,
                                 faults=faults, quiet=args.verbosity < Verbosity.NORMAL, **extra)

    warm_up_astar(mission.planner.algorithm, args.verbosity)
    from companion.planner import hybrid_kernels  # noqa: PLC0415 - numba: when a flight starts, as the A* kernel

    hybrid_kernels.warm_up()  # (as the planner does when the flight builds it): then LLVM's pages can go
    release_llvm_pages()

    try:
        # the mission's unknown obstacles are the world only where the vehicle senses them: the built-in sim's
        return fly_watched(args, mission, fly, machine.where, truth=not args.connect or args.virtual_sensor)
    except (LinkError, TransferFailed) as err:  # --guard's upload
        print_error(f"the mission was not uploaded for the guard: {err}")
        return ExitCode.FAILED
    except SimFailed as err:  # the simulator broke, not the flight nor the input: its own exit code
        print_error(f"the built-in sim failed: {err}")
        return ExitCode.SIM_FAILED
