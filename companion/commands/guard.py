"""`companion guard --connect URL`: guard a mission someone else uploaded and started (QGroundControl, MAVProxy).

The companion never arms, uploads or starts anything here. It downloads the vehicle's mission, geofence and rally
points (commands/mission_link.py, the session `companion mission download` and `fly --connect` run), reads them as
the plan they make (world/load.py `held_mission`: the route, the fence's world, the settings given), and on
ArduPilot reads MIS_RESTART as `fly --guard` does. Then it flies the same shell and machine as `fly --guard`
(`flight.shell.Flight` with the vehicle's items as the guard's steps), told to watch only
(`MachineOptions.watch_only`): once positioned it waits for the vehicle to be armed and in AUTO / Mission mode
(or finds it so), then guards it exactly as `fly --guard` does after its start, until the mission ends (landed
and disarmed, or holding at its last item), the pilot changes mode, the link is lost, or Ctrl-C (or SIGTERM).

There is no built-in sim to guard: a mission file flown guarded against the built-in sim is `fly MISSION --guard`.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.commands.mission_link import (
    HeldMission,
    MissionLink,
    TransferFailed,
    download,
    mission_speed,
    resume_warnings,
    session,
    speed_warnings,
)
from companion.commands.options import (
    add_signing_argument,
    add_verbosity_arguments,
    bad_input,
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
from companion.outputs import plot_help
from companion.world.load import held_mission, read_settings
from companion.world.mission import ALGORITHMS, MissionError

if TYPE_CHECKING:
    from companion.flight.shell import Flight

NO_URL = ("guard watches a vehicle flying a mission someone else started: name it with --connect URL (there is no "
          "built-in sim to guard; to fly a mission file guarded against the built-in sim, use `companion fly MISSION "
          "--guard`)")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("guard", allow_abbrev=False,
                       help="guard a mission the vehicle flies in AUTO / Mission mode that someone else uploaded and "
                            "started: take over only where an obstacle blocks its path, then hand back")
    add_verbosity_arguments(p)
    p.add_argument("--connect", metavar="URL",
                   help="vehicle link, MAVSDK syntax (udpin://0.0.0.0:14540, serial:///dev/ttyACM0:57600)")
    p.add_argument("--settings", metavar="FILE.json",
                   help="the planner, sensor and vehicle settings for the vehicle's mission (a JSON object with "
                        "those blocks, or a mission of ours whose blocks are taken; default: the defaults)")
    p.add_argument("--algorithm", choices=ALGORITHMS, help="override the planner the takeovers fly")
    p.add_argument("--wait", type=float, default=60.0, metavar="S",
                   help="how long to wait for the vehicle to be armed and in AUTO / Mission mode, vehicle seconds "
                        "(default 60); the companion never arms it nor starts its mission")
    p.add_argument("--lockstep", action="store_true",
                   help="the vehicle is a `companion sim --lockstep` waiting for each answer (as `fly --lockstep`)")
    sensing = p.add_mutually_exclusive_group()
    sensing.add_argument("--known-map", action="store_true", help="every obstacle of the mission is known")
    sensing.add_argument("--virtual-sensor", action="store_true",
                         help="compute range readings from the mission's world (its fence and exclusions) and the "
                              "reported position")
    logs = p.add_mutually_exclusive_group()
    logs.add_argument("--log", metavar="FILE.tlog", help="flight log path (default logs/<time>_vehicle-mission.tlog)")
    logs.add_argument("--no-log", action="store_true", help="do not write a flight log")
    p.add_argument("--report", metavar="FILE.json", help="write the flight report as JSON")
    p.add_argument("--plot", metavar="FILE", help=plot_help("draw the flown path over the map"))
    p.add_argument("--position-only", action="store_true",
                   help="takeovers send position-only setpoints (type_mask 3576), for autopilots that take no velocity")
    p.add_argument("--connect-timeout", type=float, default=15.0, metavar="S",
                   help="how long to wait for the autopilot's first heartbeat, wall seconds (default 15)")
    p.add_argument("--link-timeout", type=float, default=3.0, metavar="S",
                   help="the link is lost after S seconds of vehicle time without a heartbeat or a position "
                        "(default 3)")
    p.add_argument("--view", metavar="[HOST:]PORT",
                   help="serve a live view (map, the mission's legs, the current item, each takeover) to a browser "
                        "at http://HOST:PORT/ (HOST default 127.0.0.1; PORT 0: any free port)")
    add_signing_argument(p, "the companion signs what it sends and ignores the vehicle's unsigned frames")
    p.set_defaults(func=run)


def problems(args: argparse.Namespace) -> list[str]:
    """Everything wrong with the command line, found before anything starts."""
    if not args.connect:
        return [NO_URL]
    out = []
    for flag, value in (("--wait", args.wait), ("--connect-timeout", args.connect_timeout),
                        ("--link-timeout", args.link_timeout)):
        if not (math.isfinite(value) and value > 0):
            out.append(f"{flag} {value:g}: must be a positive number of seconds")
    return out + output_problems(args)


@dataclass(frozen=True)
class Found:
    """What the vehicle holds, and what the guard must know of it: the seq of its mission's first item (ArduPilot's
    1: its 0 is home), whether it resumes where a hand-back sets it (MIS_RESTART) and the speed it flies the
    mission at (m/s; None: not said)."""

    held: HeldMission
    first_seq: int
    warnings: list[str]
    speed_m_s: float | None = None


async def find(link: MissionLink) -> Found:
    """The download, then on ArduPilot its MIS_RESTART, and the autopilot's mission speed (as `fly --guard`'s
    upload reads them)."""
    held = await download(link)
    speed = await mission_speed(link)
    return Found(held, 1 if link.ardupilot else 0, await resume_warnings(link) + speed_warnings(link, speed), speed)


def run(args: argparse.Namespace) -> int:
    found = problems(args)
    key = settings = None
    if not found:
        try:
            key = load_key(args.signing_key)
            settings = read_settings(args.settings) if args.settings else None
        except (SigningKeyError, ValueError, MissionError) as err:
            found.append(str(err))
    for problem in found:
        bad_input(problem)
    if found:
        return ExitCode.BAD_INPUT
    url = MavlinkUrl.parse(args.connect).mavsdk
    try:
        got = asyncio.run(session(url, key, args.connect_timeout, TIMEOUT_S, find))
    except (LinkError, TransferFailed) as err:
        print_error(f"the vehicle's mission was not downloaded: {err}")
        return ExitCode.FAILED
    say(args, got.held.summary())
    for warning in got.warnings:
        print(f"companion: warning: {warning}", file=sys.stderr, flush=True)
    # no mission on the vehicle: a MissionError, one line and exit 2 (cli.py), before anything is sent
    mission = held_mission(got.held.lists, f"{got.held.vehicle} on {args.connect}", settings)
    mission = mission.model_copy(update={"description": f"{mission.description}: {got.held.summary()}"})
    if args.algorithm:
        mission = mission.with_algorithm(args.algorithm)
    from companion.flight.guard import mission_steps  # noqa: PLC0415 - the flight's modules: when it starts
    from companion.flight.shell import Flight, FlyOptions  # noqa: PLC0415 - the asyncio shell (cli.py)

    try:
        steps = mission_steps(got.held.lists.mission, mission, got.first_seq)
    except ValueError as err:
        return bad_input(f"{got.held.vehicle}: {err}")
    if not any(s.point is not None for s in steps):
        return bad_input(f"{got.held.vehicle} on {args.connect}: its mission has no item that flies anywhere: "
                         "nothing to guard")
    log = None
    if not args.no_log:
        log = Path(args.log) if args.log else default_log_path("logs", mission.name, time.time())
    machine = MachineOptions(known_map=args.known_map, virtual_sensor=args.virtual_sensor,
                             link_timeout_s=args.link_timeout, feed_forward=not args.position_only,
                             where=args.connect, watch_only=True, mission_wait_s=args.wait,
                             auto_speed_m_s=got.speed_m_s)
    options = FlyOptions(url=url, machine=machine, log=log, report=Path(args.report) if args.report else None,
                         plot=Path(args.plot) if args.plot else None, connect_timeout_s=args.connect_timeout,
                         signing_key=key, lockstep=args.lockstep, verbosity=args.verbosity, guarded=steps)

    async def guard(observer: Any = None) -> Flight:
        flight = Flight(mission, replace(options, observer=observer))
        await flight.run()
        return flight

    warm_up_astar(mission.planner.algorithm, args.verbosity)
    return fly_watched(args, mission, guard, args.connect, truth=args.virtual_sensor)
