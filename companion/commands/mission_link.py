"""The mission protocol over a link to the vehicle, as a ground station runs it: what `companion mission` and
`companion fly --connect` (without a mission file) share.

    await session(url, key, connect_timeout_s, timeout_s, work)   # work(link) once the autopilot is heard
    held = await download(link)                                     # its mission, fence and rally, and its home
    guarded = await upload_to_guard(link, lists)                    # `fly --guard`: up, and how it resumes

The protocol itself is companion/link/mission_transfer.py (sans-I/O); this is its asyncio shell over the relay
(companion/link/relay.py), timing each answer on the wall clock as QGroundControl's PlanManager and MAVProxy's
wp module do. ArduPilot holds home as its mission's seq 0 (AP_Mission: "the first command is home"), PX4 holds
none and tells it in HOME_POSITION (asked for with MAV_CMD_REQUEST_MESSAGE).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import TypeVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link.ids import is_autopilot_heartbeat
from companion.link.mission_transfer import (
    FENCE,
    GLOBAL_FRAMES,
    ITEM_TIMEOUT_S,
    MISSION,
    RALLY,
    TIMEOUT_S,
    TYPE_NAMES,
    MissionDownload,
    MissionItem,
    MissionUpload,
)
from companion.link.relay import Relay
from companion.world import qgc

M = mavlink
PLAN_FRAME = {5: 0, 6: 3, 11: 10}  # a plan's items name the float frames; _INT only says x and y are integers
ARDUPILOT = M.MAV_AUTOPILOT_ARDUPILOTMEGA  # its mission's seq 0 is home
T = TypeVar("T")


class TransferFailed(Exception):
    """The vehicle was not heard, refused a transfer, or went silent in one: the line says which item. `refused`:
    the vehicle's MISSION_ACK result when it refused an item (sending the same again gets the same answer)."""

    def __init__(self, text: str, refused: int | None = None) -> None:
        super().__init__(text)
        self.refused = refused


class _Heartbeat:
    """A ground station's HEARTBEAT once a second, as QGC and MAVProxy send it: a vehicle that listens
    (udpout to it, or a `companion sim --listen`) answers only a peer it has heard."""

    def __init__(self, relay: Relay) -> None:
        self.relay, self.next_s = relay, 0.0

    def due(self, now_s: float) -> None:
        if now_s >= self.next_s:
            self.next_s = now_s + 1.0
            self.relay.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))


class MissionLink:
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


async def session(url: str, key: bytes | None, connect_timeout_s: float, timeout_s: float,
                  work: Callable[[MissionLink], Awaitable[T]]) -> T:
    """Open the link (MAVSDK syntax), wait for the autopilot's heartbeat, run `work` on it, close it.
    TransferFailed when no autopilot is heard within connect_timeout_s (wall seconds)."""
    relay = await Relay.open(url, None, signing_key=key)
    try:
        deadline, heartbeat = time.monotonic() + connect_timeout_s, _Heartbeat(relay)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TransferFailed(f"no autopilot heartbeat on {url} within {connect_timeout_s:g} s")
            heartbeat.due(time.monotonic())
            try:
                _, msg, _ = await asyncio.wait_for(relay.queue.get(), min(left, 1.0))
            except TimeoutError:
                continue
            if hasattr(msg, "get_type") and is_autopilot_heartbeat(msg):
                break
        link = MissionLink(relay, (msg.get_srcSystem(), msg.get_srcComponent()), msg.autopilot, timeout_s)
        return await work(link)
    finally:
        relay.close()


def to_vehicle(item: qgc.Item) -> MissionItem:
    """A file's item as MISSION_ITEM_INT carries it (a null parameter as NaN, a null position as 0, 0)."""
    p = [float("nan") if x is None else x for x in item.params]
    if item.frame in GLOBAL_FRAMES:
        x, y = (0 if v is None else round(v * 1e7) for v in item.params[4:6])
    else:
        x, y = (0 if v is None else round(v) for v in item.params[4:6])
    return MissionItem(item.command, item.frame, tuple(p[:4]), x, y, 0.0 if item.params[6] is None else p[6])


def from_vehicle(item: MissionItem, seq: int) -> qgc.Item:
    """A downloaded item as a file's, named by its seq on the vehicle."""
    scale = 1e7 if item.frame in GLOBAL_FRAMES else 1.0  # a division: 473976521 / 1e7 is 47.3976521 exactly
    return qgc.Item(f"seq {seq}", False, item.command, PLAN_FRAME.get(item.frame, item.frame),
                    (*item.params, item.x / scale, item.y / scale, item.z))


def counts(lists: dict[int, list]) -> str:
    """What a transfer carried, as its line says it: "mission 5 item(s), geofence 0 item(s), ..."."""
    return ", ".join(f"{TYPE_NAMES[t]} {len(items)} item(s)" for t, items in lists.items())


# what PX4 takes in a mission's place, for the commands of ours its upload refuses (PX4:src/modules/mavlink/
# mavlink_mission.cpp parse_mavlink_mission_item: the rest is MAV_MISSION_UNSUPPORTED)
PX4_INSTEAD = {M.MAV_CMD_DO_SET_SERVO: "PX4 runs no DO_SET_SERVO in a mission; DO_SET_ACTUATOR (187) sets its outputs",
               M.MAV_CMD_DO_SET_RELAY: "PX4 runs no DO_SET_RELAY in a mission; DO_SET_ACTUATOR (187) sets its outputs"}


def _unsupported_hint(link: MissionLink, items: list[MissionItem], machine: MissionUpload) -> str:
    """For PX4's MAV_MISSION_UNSUPPORTED at an item it has no such command for: what it takes instead."""
    seq = machine.last_asked
    if link.ardupilot or machine.refused != M.MAV_MISSION_UNSUPPORTED or seq is None or seq >= len(items):
        return ""
    hint = PX4_INSTEAD.get(items[seq].command)
    return f": {hint}" if hint else ""


async def upload(link: MissionLink, lists: qgc.VehicleLists, with_fence: bool) -> str:
    """Send the mission (and, with_fence, the geofence and rally points); the line that says what went up.
    TransferFailed naming the item the vehicle refused or went silent at."""
    mission = [to_vehicle(it) for it in lists.mission]
    if link.ardupilot:  # its seq 0 is home: any decodable item, which it ignores (AP_Mission::replace_cmd)
        lat, lon, alt = lists.home
        mission.insert(0, MissionItem(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL, (0.0, 0.0, 0.0, 0.0),
                                      round(lat * 1e7), round(lon * 1e7), alt))
    sent = {MISSION: mission}
    if with_fence:
        sent |= {FENCE: [to_vehicle(it) for it in lists.fence], RALLY: [to_vehicle(it) for it in lists.rally]}
    for kind, items in sent.items():
        machine = MissionUpload(items, kind, link.vehicle, link.own, link.timeout_s)
        error = await link.transfer(machine)
        if error:
            # an item refused is the vehicle's answer to that item; a refused MISSION_COUNT may pass (ArduPilot
            # answers NO_SPACE for a moment after boot, before its mission storage is read)
            item_refused = machine.refused if machine.last_asked is not None else None
            raise TransferFailed(error + _unsupported_hint(link, items, machine), item_refused)
    return f"uploaded to {link.name()}: {counts(sent)}"


async def upload_tried(link: MissionLink, lists: qgc.VehicleLists, with_fence: bool) -> str:
    """`upload`, tried again (UPLOAD_TRIES in all, UPLOAD_RETRY_S apart) while the vehicle is silent or refuses the
    count: ArduCopter answers MISSION_COUNT with NO_SPACE for a few seconds after boot (docs/sitl.md). An item
    refused is the vehicle's answer, the same each time (and a retry's answer to a transfer still closing can
    hide it): not tried again."""
    for attempt in range(1, UPLOAD_TRIES + 1):
        try:
            return await upload(link, lists, with_fence)
        except TransferFailed as err:
            if attempt == UPLOAD_TRIES or err.refused is not None:
                raise
        await asyncio.sleep(UPLOAD_RETRY_S)
    raise AssertionError("unreachable: the last try returns or raises")


@dataclass(frozen=True)
class HeldMission:
    """What a vehicle holds, downloaded: the lists (home first, each item named by its seq on the vehicle), what
    came of each type (for the line that says so), and which vehicle it was."""

    lists: qgc.VehicleLists
    counts: dict[int, list[MissionItem]]
    vehicle: str  # "system 1 (PX4)"

    def summary(self) -> str:
        return f"downloaded from {self.vehicle}: {counts(self.counts)}"


async def download(link: MissionLink, kinds: tuple[int, ...] = (MISSION, FENCE, RALLY)) -> HeldMission:
    """Download the vehicle's lists of `kinds` and its home (ArduPilot's seq 0, PX4's HOME_POSITION; without either,
    the first positioned item's, with a warning on stderr). TransferFailed naming the item the download stopped at,
    or saying that there is no home to be had."""
    if not link.ardupilot:  # PX4 keeps home apart from the mission
        link.relay.send(link.relay.codec.command_long_encode(*link.vehicle, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                                             M.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
    got: dict[int, list[MissionItem]] = {}
    for kind in kinds:
        machine = MissionDownload(kind, link.vehicle, link.own, link.timeout_s,
                                  item_timeout_s=link.timeout_s * ITEM_TIMEOUT_S / TIMEOUT_S)
        error = await link.transfer(machine)
        if error:
            raise TransferFailed(error)
        got[kind] = machine.items
    mission, first_seq = got[MISSION], 0
    if link.ardupilot and mission:
        home_item, mission, first_seq = mission[0], mission[1:], 1
        home = (home_item.x / 1e7, home_item.y / 1e7, home_item.z)
    else:
        home = link.home
    if home is None:
        first = next((it for it in mission if it.frame in GLOBAL_FRAMES and (it.x or it.y)), None)
        if first is None:
            held = "its mission has no position" if mission else "it holds no mission"
            raise TransferFailed(f"{link.name()} sent no HOME_POSITION and {held}: a file needs a home")
        home = (first.x / 1e7, first.y / 1e7, 0.0)
        print(f"companion: warning: {link.name()} sent no HOME_POSITION: the file's home is the first item's "
              "position", file=sys.stderr)
    lists = qgc.VehicleLists(home, [from_vehicle(it, first_seq + k) for k, it in enumerate(mission)],
                             [from_vehicle(it, k) for k, it in enumerate(got.get(FENCE, []))],
                             [from_vehicle(it, k) for k, it in enumerate(got.get(RALLY, []))])
    return HeldMission(lists, got, link.name())


RESUMES = "MIS_RESTART"  # ArduPilot's AUTO re-entered: 0 resumes at the current item, 1 starts at item 1 again
PARAM_TRIES = 3
# a whole upload tried again: the built-in sim counts the protocol's timeouts in vehicle time (PX4's 5 s), which at
# a high speedup on a busy machine is a fraction of a wall second between two items
UPLOAD_TRIES = 4
# wall seconds between two tries of a whole upload: ArduCopter SITL answers MISSION_COUNT with NO_SPACE at once,
# and for longer than three tries back to back take (both guarded ArduCopter flights of one SITL run, docs/sitl.md)
UPLOAD_RETRY_S = 2.0


async def read_param(link: MissionLink, name: str) -> float | None:
    """A parameter's value as the vehicle sends it (PARAM_REQUEST_READ by name, asked up to PARAM_TRIES times,
    link.timeout_s apart); None when it does not answer. Integers as ArduPilot sends them: the value cast to float
    (its GCS_Param.cpp; PX4 sends an int's bytes, which this does not read)."""
    for _ in range(PARAM_TRIES):
        link.relay.send(M.MAVLink_param_request_read_message(*link.vehicle, name.encode(), -1))
        deadline = time.monotonic() + link.timeout_s
        while (left := deadline - time.monotonic()) > 0:
            link.heartbeat.due(time.monotonic())
            try:
                _, msg, _ = await asyncio.wait_for(link.relay.queue.get(), min(left, 1.0))
            except TimeoutError:
                continue
            if hasattr(msg, "get_type") and msg.get_type() == "PARAM_VALUE" and msg.param_id == name \
                    and msg.get_srcSystem() == link.vehicle[0]:
                return float(msg.param_value)
    return None


# the speed the autopilot flies its mission's legs at, unless an item changes it: ArduCopter's WPNAV_SPEED, cm/s
# (libraries/AC_WPNav/AC_WPNav.cpp), PX4's MPC_XY_CRUISE, m/s (Navigator::get_cruising_speed)
MISSION_SPEED = {True: ("WPNAV_SPEED", 0.01), False: ("MPC_XY_CRUISE", 1.0)}  # by link.ardupilot: name, to m/s


async def mission_speed(link: MissionLink) -> float | None:
    """The autopilot's own mission speed, m/s (the guard watches as far ahead as that speed brakes in); None when
    the vehicle does not say it."""
    name, to_m_s = MISSION_SPEED[link.ardupilot]
    value = await read_param(link, name)
    return None if value is None or not math.isfinite(value) or value <= 0 else value * to_m_s


def speed_warnings(link: MissionLink, speed_m_s: float | None) -> list[str]:
    """What the guard must be warned of when the autopilot did not say its mission speed: it then watches for the
    mission's max_speed, and an autopilot that flies faster meets an obstacle sooner than it expects."""
    if speed_m_s is not None:
        return []
    name = MISSION_SPEED[link.ardupilot][0]
    return [f"{link.name()} gave no usable {name} (none, or not a positive speed): the guard watches ahead for "
            f"the mission's max_speed; if the autopilot flies its mission faster, it may see an obstacle too late "
            f"to take over"]


@dataclass(frozen=True)
class GuardUpload:
    """A mission uploaded for the guard: the line that says so, the seq its first item has on the vehicle
    (ArduPilot's 1: its 0 is home), what the guard must be warned of (the resume parameter) and the speed the
    autopilot flies the mission at (m/s, None: not said)."""

    line: str
    first_seq: int
    warnings: list[str]
    speed_m_s: float | None = None


async def upload_to_guard(link: MissionLink, lists: qgc.VehicleLists) -> GuardUpload:
    """Upload the mission, geofence and rally points the vehicle will fly in AUTO / Mission mode, and read how it
    resumes: a hand-back sets the current item, then the mission's mode, and ArduPilot resumes there only with
    MIS_RESTART 0 (ArduCopter/mode_auto.cpp start_or_resume: 1 calls mission.start(), item 1 again). PX4 resumes
    at its current item on re-entry (navigator/mission_base.cpp on_activation): nothing to read."""
    line = await upload_tried(link, lists, with_fence=True)
    speed = await mission_speed(link)
    return GuardUpload(line, 1 if link.ardupilot else 0, await resume_warnings(link) + speed_warnings(link, speed),
                       speed)


async def resume_warnings(link: MissionLink) -> list[str]:
    """What the guard must be warned of in how the vehicle resumes its mission after a hand-back: on ArduPilot its
    MIS_RESTART, read (`fly --guard` after its upload, `companion guard` after its download); PX4 resumes at its
    current item whatever its parameters."""
    if not link.ardupilot:
        return []
    restart = await read_param(link, RESUMES)
    if restart is None:
        return [f"{link.name()} did not say its {RESUMES}: a hand-back resumes the mission at the item the guard "
                f"sets only with {RESUMES} 0"]
    if restart != 0:
        return [f"{link.name()} has {RESUMES} {restart:g}: each hand-back starts its mission again at item 1 (set "
                f"{RESUMES} 0 to resume where the guard hands back)"]
    return []
