"""`companion sim`: run the built-in simulated autopilot as a process your own tools can fly.

    companion sim --mission missions/paper-fig6.json --autopilot px4 --speedup 1
    companion sim --autopilot ardupilot --listen udpin:0.0.0.0:14550 --truth truth.json
    companion sim --mission missions/paper-fig6.json --lockstep --speedup max

By default it sends to UDP 127.0.0.1:14540 (where PX4 SITL sends its offboard link) and answers
whoever talks to it. It prints one line per link saying how to connect. Ctrl-C stops it and
writes the ground truth (--truth). Also runnable alone: `python -m companion.commands.sim ...`.

Exit codes: 0 stopped (--duration, Ctrl-C is 130), 1 a link could not be opened, 2 bad input (the mission,
a flag, a link URL), 3 the sim itself failed: it says why in one line and still writes what it has of the
ground truth (--truth). What the sim refused or dropped (bad frames, refused commands and targets, datagrams
beyond its peer limit) is counted in the truth file's "dropped" and in the line printed when it stops.

--lockstep: in OFFBOARD (GUIDED), and in a take-off while the client streams, the sim steps on only once a
SET_POSITION_TARGET_LOCAL_NED tagged with the time_boot_ms of its last LOCAL_POSITION_NED (or a later one) has
arrived, as PX4 SITL waits for its simulator; a client that stops answering for 0.5 s of wall time gets the sim at
1x. --speedup is then a cap, and `max` means as fast as the slower side allows. (`companion fly` runs its own
built-in sim in lockstep. With --connect it measures the vehicle's rate and runs its clock on at it between frames,
so a lockstepped sim waiting for its answer looks silent to it: at a high measured rate a slow answer could end its
flight LINK_LOST. Lockstep is for the built-in case and clients of your own.) """

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import signal
import sys
from pathlib import Path

from companion.commands.builtin import SimFailed
from companion.commands.options import (
    add_fault_arguments,
    add_signing_argument,
    add_verbosity_arguments,
    bad_input,
    faults_from_args,
    print_error,
    say,
)
from companion.exitcode import ExitCode
from companion.link.signing import SigningKeyError, load_key
from companion.link.url import MavlinkUrl
from companion.outputs import check_writable
from companion.sim.faults import FaultPlan
from companion.world import geodesy
from companion.world.load import load_mission
from companion.world.mission import Faults, Mission, MissionError, parse_mission

DEFAULT_OUT = "udpout:127.0.0.1:14540"


def open_field() -> Mission:
    """The world without --mission: 200 m x 200 m, no obstacles, start at the origin."""
    return parse_mission({"name": "open field", "start": [0, 0], "waypoints": [[50, 0]],
                          "world": {"bounds": [[-100, -100], [100, 100]]}}, "<open field>")


def _speedup(text: str) -> float:
    if text.strip().lower() == "max":
        return math.inf
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a number of times real time, or max") from None


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser("sim", help="run the built-in simulated autopilot (PX4 or ArduPilot flavour)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                              allow_abbrev=False)
    p.add_argument("--mission", help="mission file: spawn point and true obstacles (default: an open field)")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    p.add_argument("--out", action="append", metavar="URL",
                   help=f"send to this link (udpout:HOST:PORT, tcpout:...); repeatable; default {DEFAULT_OUT}")
    p.add_argument("--listen", action="append", metavar="URL", default=[],
                   help="also listen here (udpin:0.0.0.0:14550 for a ground station, tcpin:0.0.0.0:5760)")
    p.add_argument("--speedup", type=_speedup, default=1.0, metavar="N|max",
                   help="simulated time / wall time (default 1); with --lockstep a cap, and max: no cap")
    p.add_argument("--lockstep", action="store_true",
                   help="in offboard, wait for the client's setpoint answering each position (tagged with its "
                        "time_boot_ms) before stepping on")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    p.add_argument("--arm-delay", type=float, default=None, metavar="S",
                   help="simulated seconds before arming is allowed (default: px4 2, ardupilot 5)")
    p.add_argument("--duration", type=float, default=math.inf, metavar="S",
                   help="stop after this many simulated seconds (default: run until Ctrl-C)")
    p.add_argument("--home", metavar="LAT,LON[,ALT]",
                   help="where the vehicle is on the map (degrees, degrees, m AMSL; default: the mission's start on "
                        "its map, or the flavour's SITL home); a mission with a home is placed round it as drawn")
    p.add_argument("--truth", metavar="FILE", help="write the ground truth (trajectory, collisions, modes) as JSON")
    add_verbosity_arguments(p)
    add_signing_argument(p, "the sim then takes only frames signed with it and signs its own")
    add_fault_arguments(p)
    p.set_defaults(func=run)
    return p


async def _serve(args: argparse.Namespace, mission: Mission, faults: Faults | None, key: bytes | None) -> None:
    from companion.sim.shell import SimShell  # noqa: PLC0415 - its asyncio shell: when the sim starts (cli.py)

    links = (args.out or [DEFAULT_OUT]) + args.listen
    sim = await SimShell.start(mission, args.autopilot, out=links, speedup=args.speedup, sysid=args.sysid,
                               lockstep=args.lockstep, arm_delay_s=args.arm_delay, home=args.home,
                               faults=FaultPlan(faults), signing_key=key)
    say(args, sim.describe())  # (it names the faults it injects)
    with contextlib.suppress(NotImplementedError):  # SIGTERM stops it as cleanly as Ctrl-C
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, asyncio.current_task().cancel)
    failure: BaseException | None = None
    try:
        await sim.sleep(args.duration)
    finally:
        try:
            await sim.stop()  # re-raises what ended the sim's clock task, if anything did
        except Exception as err:  # noqa: BLE001 - whatever broke, the truth so far is still written
            failure = err
        s = sim.stats()
        for name in ("bad_frames", "peers_refused", "slow_peer_drops"):
            if s[name]:
                sim.truth.dropped[name] = int(s[name])
        dropped = ", ".join(f"{k} {v}" for k, v in sorted(sim.truth.dropped.items()))
        print(f"sim: stopped at t={sim.t_s:.1f} s simulated ({s['speedup']:.1f}x reached), "
              f"{len(sim.truth.collisions)} collision(s){'; dropped: ' + dropped if dropped else ''}"
              + (f", {s['rejected']} frame(s) refused by signing" if key is not None else ""), flush=True)
        if args.truth:
            Path(args.truth).parent.mkdir(parents=True, exist_ok=True)
            sim.truth.write_json(args.truth)
    if failure is not None:
        raise SimFailed(f"{type(failure).__name__}: {failure}") from failure


def run(args: argparse.Namespace) -> int:
    try:
        mission = load_mission(args.mission) if args.mission else open_field()
    except MissionError as err:
        return bad_input(str(err))
    if args.home is not None:
        try:
            lat, lon, alt = geodesy.parse_lat_lon_alt(args.home)
        except ValueError as err:
            return bad_input(f"--home {err}")
        args.home = (lat, lon, alt if alt is not None else mission.home.alt if mission.home else 0.0)
    if not args.speedup > 0:
        return bad_input("--speedup must be positive")
    if math.isinf(args.speedup) and not args.lockstep:
        return bad_input("--speedup max needs --lockstep (without it the sim would not know how fast "
                       "to run)")
    if args.truth and (problem := check_writable("--truth", args.truth)):
        return bad_input(problem)
    from companion.sim.shell import LINK_KINDS  # noqa: PLC0415 - as SimShell above

    for url in (args.out or [DEFAULT_OUT]) + args.listen:  # bad input is refused before anything starts
        try:
            MavlinkUrl.parse(url, allowed=LINK_KINDS)
        except ValueError as err:
            return bad_input(str(err))
    try:
        key = load_key(args.signing_key)
        faults = faults_from_args(args, mission.faults)
    except (SigningKeyError, ValueError) as err:
        return bad_input(str(err))
    try:
        asyncio.run(_serve(args, mission, faults, key))
    except (KeyboardInterrupt, asyncio.CancelledError):
        return ExitCode.INTERRUPTED
    except SimFailed as err:
        print_error(f"the sim failed: {err}")
        return ExitCode.SIM_FAILED
    except OSError as err:  # a port already taken, an address not ours
        print_error(f"cannot open a link: {err}")
        return ExitCode.FAILED
    return ExitCode.OK


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m companion.commands.sim", allow_abbrev=False)
    sub = parser.add_subparsers(dest="command")
    add_parser(sub)
    with contextlib.suppress(BrokenPipeError):
        sys.exit(run(parser.parse_args(["sim", *sys.argv[1:]])))
