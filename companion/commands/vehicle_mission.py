"""`companion mission`: the mission held by the vehicle, uploaded from a file or downloaded to one.

    companion mission upload missions/qgc-field.plan --connect udpin://0.0.0.0:14550
    companion mission download vehicle.plan --connect udpin://0.0.0.0:14550

FILE is ours (.json, written as `companion convert` writes a plan), a QGroundControl .plan or a Mission
Planner .waypoints; a .plan's and a .waypoints' own items go up as written (QGC and MAVProxy upload those: the
vehicle judges them), with the plan's geofence and rally points. OUT's suffix says what is written: .plan
(mission, fence and rally), .waypoints (the mission, home first) or .json (ours, through the plan reader, so
what the companion cannot fly is refused in one line). ArduPilot holds home as seq 0 (sent first on upload, read
back as the plan's home on download); PX4 holds none, and its home comes from HOME_POSITION.

The protocol itself is companion/link/mission_transfer.py (sans-I/O); this is its asyncio shell over the
relay (companion/link/relay.py), timing each answer on the wall clock as a ground station does. Exit codes:
0 done, 1 the vehicle refused or the link failed (the line says which item), 2 bad input.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.exitcode import ExitCode
from companion.link.ids import is_autopilot_heartbeat
from companion.link.mission_transfer import (
    FENCE,
    GLOBAL_FRAMES,
    ITEM_TIMEOUT_S,
    MISSION,
    RALLY,
    RETRIES,
    TIMEOUT_S,
    TYPE_NAMES,
    MissionDownload,
    MissionItem,
    MissionUpload,
)
from companion.link.relay import LinkError, Relay
from companion.link.signing import SigningKeyError, load_key
from companion.link.url import MavlinkUrl
from companion.outputs import check_writable
from companion.world import geodesy, load, qgc
from companion.world.mission import MissionError, parse_mission

M = mavlink
OUT_SUFFIXES = (".plan", ".waypoints", ".json")
PLAN_FRAME = {5: 0, 6: 3, 11: 10}  # a plan's items name the float frames; _INT only says x and y are integers
ARDUPILOT = M.MAV_AUTOPILOT_ARDUPILOTMEGA  # its mission's seq 0 is home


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
        return asyncio.run(_session(url.mavsdk, key, args.connect_timeout, args.timeout, work))
    except LinkError as err:
        return _error(str(err), ExitCode.FAILED)


class _Heartbeat:
    """A ground station's HEARTBEAT once a second, as QGC and MAVProxy send it: a vehicle that listens
    (udpout to it, or a `companion sim --listen`) answers only a peer it has heard."""

    def __init__(self, relay: Relay) -> None:
        self.relay, self.next_s = relay, 0.0

    def due(self, now_s: float) -> None:
        if now_s >= self.next_s:
            self.next_s = now_s + 1.0
            self.relay.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))


class _Link:
    """The relay, the vehicle it found, and what it said besides the transfer (its home)."""

    def __init__(self, relay: Relay, vehicle: tuple[int, int], autopilot: int, timeout_s: float) -> None:
        self.relay, self.vehicle, self.autopilot, self.timeout_s = relay, vehicle, autopilot, timeout_s
        self.own = (relay.codec.srcSystem, relay.codec.srcComponent)
        self.home: tuple[float, float, float] | None = None
        self.heartbeat = _Heartbeat(relay)

    @property
    def ardupilot(self) -> bool:
        return self.autopilot == ARDUPILOT

    def name(self) -> str:
        return f"system {self.vehicle[0]} ({'ArduPilot' if self.ardupilot else 'PX4'})"

    def seen(self, msg) -> None:  # noqa: ANN001 - a pymavlink message
        if msg.get_type() == "HOME_POSITION" and msg.get_srcSystem() == self.vehicle[0]:
            self.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)

    async def transfer(self, machine: MissionUpload | MissionDownload) -> str | None:
        """Run one transfer to its end; its error, or None."""
        for m in machine.start(time.monotonic()):
            self.relay.send(m)
        while not machine.done:
            self.heartbeat.due(time.monotonic())
            wait_s = max(0.0, min(machine.deadline_s - time.monotonic(), 1.0))
            out = []
            with contextlib.suppress(TimeoutError):
                _, msg, _ = await asyncio.wait_for(self.relay.queue.get(), wait_s)
                if hasattr(msg, "get_type"):
                    self.seen(msg)
                    out += machine.handle(msg, time.monotonic())
            out += machine.tick(time.monotonic())
            for m in out:
                self.relay.send(m)
        return machine.error


async def _session(url: str, key: bytes | None, connect_timeout_s: float, timeout_s: float, work) -> int:  # noqa: ANN001
    relay = await Relay.open(url, None, signing_key=key)
    try:
        deadline, heartbeat = time.monotonic() + connect_timeout_s, _Heartbeat(relay)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return _error(f"no autopilot heartbeat on {url} within {connect_timeout_s:g} s", ExitCode.FAILED)
            heartbeat.due(time.monotonic())
            try:
                _, msg, _ = await asyncio.wait_for(relay.queue.get(), min(left, 1.0))
            except TimeoutError:
                continue
            if hasattr(msg, "get_type") and is_autopilot_heartbeat(msg):
                break
        link = _Link(relay, (msg.get_srcSystem(), msg.get_srcComponent()), msg.autopilot, timeout_s)
        return await work(link)
    finally:
        relay.close()


def _to_vehicle(item: qgc.Item) -> MissionItem:
    p = [float("nan") if x is None else x for x in item.params]
    if item.frame in GLOBAL_FRAMES:
        x, y = (0 if v is None else round(v * 1e7) for v in item.params[4:6])
    else:
        x, y = (0 if v is None else round(v) for v in item.params[4:6])
    return MissionItem(item.command, item.frame, tuple(p[:4]), x, y, 0.0 if item.params[6] is None else p[6])


def _from_vehicle(item: MissionItem, seq: int) -> qgc.Item:
    scale = 1e7 if item.frame in GLOBAL_FRAMES else 1.0  # a division: 473976521 / 1e7 is 47.3976521 exactly
    return qgc.Item(f"seq {seq}", False, item.command, PLAN_FRAME.get(item.frame, item.frame),
                    (*item.params, item.x / scale, item.y / scale, item.z))


def _counts(lists: dict[int, list]) -> str:
    return ", ".join(f"{TYPE_NAMES[t]} {len(items)} item(s)" for t, items in lists.items())


def _upload(lists: qgc.VehicleLists, with_fence: bool):  # noqa: ANN202 - the session's work
    async def work(link: _Link) -> int:
        mission = [_to_vehicle(it) for it in lists.mission]
        if link.ardupilot:  # its seq 0 is home: any decodable item, which it ignores (AP_Mission::replace_cmd)
            lat, lon, alt = lists.home
            mission.insert(0, MissionItem(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL, (0.0, 0.0, 0.0, 0.0),
                                          round(lat * 1e7), round(lon * 1e7), alt))
        sent = {MISSION: mission}
        if with_fence:
            sent |= {FENCE: [_to_vehicle(it) for it in lists.fence], RALLY: [_to_vehicle(it) for it in lists.rally]}
        for kind, items in sent.items():
            error = await link.transfer(MissionUpload(items, kind, link.vehicle, link.own, link.timeout_s))
            if error:
                return _error(error, ExitCode.FAILED)
        print(f"uploaded to {link.name()}: {_counts(sent)}")
        return ExitCode.OK

    return work


def _download(out: Path):  # noqa: ANN202 - the session's work
    async def work(link: _Link) -> int:
        kinds = (MISSION,) if out.suffix.lower() == ".waypoints" else (MISSION, FENCE, RALLY)
        if not link.ardupilot:  # PX4 keeps home apart from the mission
            link.relay.send(link.relay.codec.command_long_encode(*link.vehicle, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                                                 M.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
        got: dict[int, list[MissionItem]] = {}
        for kind in kinds:
            machine = MissionDownload(kind, link.vehicle, link.own, link.timeout_s,
                                      item_timeout_s=link.timeout_s * ITEM_TIMEOUT_S / TIMEOUT_S)
            error = await link.transfer(machine)
            if error:
                return _error(error, ExitCode.FAILED)
            got[kind] = machine.items
        mission = got[MISSION]
        if link.ardupilot and mission:
            home_item, mission = mission[0], mission[1:]
            home = (home_item.x / 1e7, home_item.y / 1e7, home_item.z)
        else:
            home = link.home
        if home is None:
            first = next((it for it in mission if it.frame in GLOBAL_FRAMES and (it.x or it.y)), None)
            if first is None:
                return _error(f"{link.name()} sent no HOME_POSITION and its mission has no position: a file needs a "
                              "home", ExitCode.FAILED)
            home = (first.x / 1e7, first.y / 1e7, 0.0)
            print(f"companion: warning: {link.name()} sent no HOME_POSITION: the file's home is the first item's "
                  "position", file=sys.stderr)
        lists = qgc.VehicleLists(home, [_from_vehicle(it, k) for k, it in enumerate(mission)],
                                 [_from_vehicle(it, k) for k, it in enumerate(got.get(FENCE, []))],
                                 [_from_vehicle(it, k) for k, it in enumerate(got.get(RALLY, []))])
        suffix = out.suffix.lower()
        if suffix == ".waypoints":
            text = qgc.wpl_of_lists(lists)
        else:
            plan = qgc.plan_of_lists(lists)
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
        print(f"downloaded from {link.name()}: {_counts(got)}; wrote {out}")
        return ExitCode.OK

    return work
