"""The MAVLink mission protocol, the ground station's end: upload and download as sans-I/O state machines.

    up = MissionUpload(items, MISSION, vehicle=(1, 1), own=(255, 190))
    send(up.start(t_s))
    for each message received at t_s:  send(up.handle(msg, t_s))
    and as time passes:                send(up.tick(t_s))
    until up.done; then up.error is None (it worked) or says why, naming the item

A list is a mission, a geofence or the rally points (MAV_MISSION_TYPE); each item is what MISSION_ITEM_INT
carries (`MissionItem`). The protocol (mavlink-devguide services/mission.md) and how QGroundControl's PlanManager
and MAVProxy's wp module run it:
- Upload: MISSION_COUNT; the vehicle asks for each item (MISSION_REQUEST_INT, or the old MISSION_REQUEST, which
  ArduPilot and a fresh PX4 link send) and gets it as MISSION_ITEM_INT, in any order and as often as it asks; its
  MISSION_ACK ends it. Nothing asked within the timeout: MISSION_COUNT again (the first request may have been
  lost), up to `retries` times; the vehicle silent mid-transfer: it is the vehicle's turn to re-request, so the
  upload waits `retries` timeouts and then gives up naming the last item asked for; after the last item, the item
  is sent again (PX4 re-ACKs it), as the final ACK may have been lost. ACCEPTED before every item was asked for
  is an error, as QGC has it.
- Download: MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT for each seq in turn -> MISSION_ITEM_INT,
  then our MISSION_ACK ACCEPTED. A timeout (1.5 s for the count, 0.25 s for an item, as QGC's) asks again (the
  list, or the same item) up to `retries` times; an item
  that is not the one asked for (a duplicate, a late answer) is ignored; a MISSION_ITEM (float) is taken too.
- Either way: a MISSION_ACK with an error ends it with that error (MAV_MISSION_INVALID_SEQUENCE excepted: ArduPilot
  sends it for an item out of order, and the transfer goes on); only the vehicle's messages for this list count.

Time is a parameter (seconds, any clock the caller keeps); nothing here reads one or opens a socket.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

M = mavlink
Msg = mavlink.MAVLink_message
MISSION, FENCE, RALLY = M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY
TYPE_NAMES = {MISSION: "mission", FENCE: "geofence", RALLY: "rally points"}
TIMEOUT_S = 1.5  # the protocol's default timeout (mavlink-devguide: Timeouts and Retries); QGC's PlanManager too
ITEM_TIMEOUT_S = 0.25  # ... its item timeout: QGC's _retryTimeoutMilliseconds, re-requesting an item of a download
RETRIES = 5  # ... and its retries; QGC's PlanManager gives up after as many (_maxRetryCount)
GLOBAL_FRAMES = frozenset({M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
                           M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                           M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})
INT32_MAX = 2**31 - 1


def result_name(result: int) -> str:
    """MAV_MISSION_RESULT as pymavlink names it, with its meaning: what an error line says."""
    entry = M.enums["MAV_MISSION_RESULT"].get(result)
    if entry is None:
        return f"MAV_MISSION_RESULT {result}"
    return f"{entry.name} ({entry.description.rstrip('.').lower()})" if entry.description else entry.name


def command_name(command: int) -> str:
    entry = M.enums["MAV_CMD"].get(command)
    return f"{entry.name} ({command})" if entry is not None else f"MAV_CMD {command}"


@dataclass(frozen=True)
class MissionItem:
    """One item as MISSION_ITEM_INT carries it: x, y in 1e-7 degrees in a global frame (raw in frame 2), z in m."""

    command: int
    frame: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float
    autocontinue: int = 1

    @classmethod
    def from_message(cls, msg: Msg) -> MissionItem:
        """A received MISSION_ITEM_INT, or a MISSION_ITEM (its float degrees scaled as MAVProxy does)."""
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            scale = 1e7 if msg.frame in GLOBAL_FRAMES else 1.0
            x, y = (int(max(-INT32_MAX, min(INT32_MAX, v * scale))) if math.isfinite(v * scale) else 0 for v in (x, y))
        return cls(msg.command, msg.frame, (msg.param1, msg.param2, msg.param3, msg.param4), int(x), int(y), msg.z,
                   msg.autocontinue)

    def message(self, target: tuple[int, int], seq: int, mission_type: int) -> Msg:
        return M.MAVLink_mission_item_int_message(*target, seq, self.frame, self.command, 0, self.autocontinue,
                                                  *self.params, self.x, self.y, self.z, mission_type)


class _Transfer:
    """What upload and download share: whose messages count, the timer and its retries, the ending."""

    verb = "transfer"

    def __init__(self, mission_type: int, vehicle: tuple[int, int], own: tuple[int, int],
                 timeout_s: float = TIMEOUT_S, retries: int = RETRIES) -> None:
        self.mission_type, self.vehicle, self.own = mission_type, vehicle, own
        self.timeout_s, self.retries = timeout_s, retries
        self.done = False
        self.error: str | None = None
        self.refused: int | None = None  # the MISSION_ACK result the vehicle refused the transfer with
        self.deadline_s = math.inf
        self.tries = 0  # sends of what is awaited without an answer
        self.ignored = 0  # messages of this list that were not the one awaited (duplicates, late answers)

    @property
    def what(self) -> str:
        return TYPE_NAMES.get(self.mission_type, f"mission type {self.mission_type}")

    def _ours(self, msg: Msg) -> bool:
        """From the vehicle, for us (or for everyone), about this list."""
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.vehicle:
            return False
        target = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
        if target[0] not in (0, self.own[0]) or target[1] not in (0, self.own[1]):
            return False
        return getattr(msg, "mission_type", self.mission_type) == self.mission_type

    def _fail(self, why: str) -> list[Msg]:
        self.done, self.error, self.deadline_s = True, f"{self.what} {self.verb} failed: {why}", math.inf
        return []

    def _armed(self, t_s: float, fresh: bool) -> None:
        """The timer for what was just sent: a fresh wait (an answer came) or one more try."""
        self.tries = 1 if fresh else self.tries + 1
        self.deadline_s = t_s + self.timeout_s

    def handle(self, msg: Msg, t_s: float) -> list[Msg]:
        """One received message; the messages to send in answer."""
        if self.done or not self._ours(msg):
            return []
        if msg.get_type() == "MISSION_ACK":
            return self._on_ack(msg, t_s)
        return self._on(msg, t_s)

    def tick(self, t_s: float) -> list[Msg]:
        """Time has passed to t_s: a retry, or the end, when the awaited answer is late."""
        if self.done or t_s < self.deadline_s:
            return []
        return self._timeout(t_s)

    def _on(self, msg: Msg, t_s: float) -> list[Msg]:
        raise NotImplementedError

    def _on_ack(self, msg: Msg, t_s: float) -> list[Msg]:
        raise NotImplementedError

    def _timeout(self, t_s: float) -> list[Msg]:
        raise NotImplementedError


class MissionUpload(_Transfer):
    """Upload one list (see the module docstring). `items` are the vehicle's seq 0.. in order (for ArduPilot's
    mission, seq 0 is home: the caller puts it first)."""

    verb = "upload"

    def __init__(self, items: list[MissionItem], mission_type: int, vehicle: tuple[int, int],
                 own: tuple[int, int], timeout_s: float = TIMEOUT_S, retries: int = RETRIES) -> None:
        super().__init__(mission_type, vehicle, own, timeout_s, retries)
        self.items = list(items)
        self.asked: set[int] = set()
        self.last_asked: int | None = None

    def start(self, t_s: float) -> list[Msg]:
        self._armed(t_s, fresh=True)
        return [self._count()]

    def _count(self) -> Msg:
        return M.MAVLink_mission_count_message(*self.vehicle, len(self.items), self.mission_type)

    def _item_text(self, seq: int) -> str:
        return f"item {seq} of {len(self.items)} ({command_name(self.items[seq].command)})"

    def _on(self, msg: Msg, t_s: float) -> list[Msg]:
        if msg.get_type() not in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            return []
        seq = msg.seq
        if seq >= len(self.items):
            return self._fail(f"the vehicle asked for item {seq}, but the upload has {len(self.items)} "
                              f"(seq 0 to {len(self.items) - 1})")
        if seq in self.asked and seq != self.last_asked:
            self.ignored += 1  # an old request overtaken on the way: answered all the same, as QGC does
        self.asked.add(seq)
        self.last_asked = seq
        self._armed(t_s, fresh=True)
        return [self.items[seq].message(self.vehicle, seq, self.mission_type)]

    def _on_ack(self, msg: Msg, t_s: float) -> list[Msg]:
        result = msg.type
        if result == M.MAV_MISSION_ACCEPTED:
            missing = [s for s in range(len(self.items)) if s not in self.asked]
            if missing:
                return self._fail(f"the vehicle accepted it without asking for item {missing[0]} "
                                  f"({len(missing)} of {len(self.items)} never asked for)")
            self.done, self.deadline_s = True, math.inf
            return []
        if result == M.MAV_MISSION_INVALID_SEQUENCE:
            self.ignored += 1  # ArduPilot: an item out of order; it asks for the one it wants
            return []
        where = "at MISSION_COUNT" if self.last_asked is None else f"at {self._item_text(self.last_asked)}"
        self.refused = result
        return self._fail(f"the vehicle answered {result_name(result)} {where}")

    def _timeout(self, t_s: float) -> list[Msg]:
        if self.tries >= self.retries:
            if self.last_asked is None:
                return self._fail(f"no answer to MISSION_COUNT after {self.tries} tries "
                                  f"({self.timeout_s:g} s each): is the vehicle listening?")
            if self.last_asked == len(self.items) - 1:
                return self._fail(f"no MISSION_ACK after the last item, sent {self.tries} times (the vehicle may "
                                  "hold the list anyway: download it to check)")
            return self._fail(f"the vehicle stopped asking for items: the last it asked for was "
                              f"{self._item_text(self.last_asked)}, {self.tries * self.timeout_s:g} s ago")
        self._armed(t_s, fresh=False)
        if self.last_asked is None:
            return [self._count()]  # the count, or the first request, was lost
        if self.last_asked == len(self.items) - 1:  # the last item, or the vehicle's ACK of it, was lost
            return [self.items[-1].message(self.vehicle, self.last_asked, self.mission_type)]
        return []  # mid-list the vehicle re-requests; it is its turn


class MissionDownload(_Transfer):
    """Download one list (see the module docstring); `items` holds it once done without an error."""

    verb = "download"

    def __init__(self, mission_type: int, vehicle: tuple[int, int], own: tuple[int, int],
                 timeout_s: float = TIMEOUT_S, retries: int = RETRIES, item_timeout_s: float = ITEM_TIMEOUT_S) -> None:
        super().__init__(mission_type, vehicle, own, timeout_s, retries)
        self.item_timeout_s = item_timeout_s
        self.count: int | None = None
        self.items: list[MissionItem] = []

    def start(self, t_s: float) -> list[Msg]:
        self._armed(t_s, fresh=True)
        return [self._request_list()]

    def _armed(self, t_s: float, fresh: bool) -> None:
        super()._armed(t_s, fresh)
        if self.count is not None:  # waiting for an item: the short timeout
            self.deadline_s = t_s + self.item_timeout_s

    def _request_list(self) -> Msg:
        return M.MAVLink_mission_request_list_message(*self.vehicle, self.mission_type)

    def _request(self) -> Msg:
        return M.MAVLink_mission_request_int_message(*self.vehicle, len(self.items), self.mission_type)

    def _ack(self, result: int) -> Msg:
        return M.MAVLink_mission_ack_message(*self.vehicle, result, self.mission_type)

    def _on(self, msg: Msg, t_s: float) -> list[Msg]:
        kind = msg.get_type()
        if kind == "MISSION_COUNT":
            if self.count is not None:
                self.ignored += 1  # the answer to a repeated MISSION_REQUEST_LIST
                return []
            self.count = msg.count
            if self.count == 0:
                return self._finish()
            self._armed(t_s, fresh=True)
            return [self._request()]
        if kind not in ("MISSION_ITEM_INT", "MISSION_ITEM") or self.count is None:
            return []
        if msg.seq != len(self.items):
            self.ignored += 1  # a duplicate, or the late answer to a request made again
            return []
        self.items.append(MissionItem.from_message(msg))
        if len(self.items) == self.count:
            return self._finish()
        self._armed(t_s, fresh=True)
        return [self._request()]

    def _finish(self) -> list[Msg]:
        self.done, self.deadline_s = True, math.inf
        return [self._ack(M.MAV_MISSION_ACCEPTED)]

    def _on_ack(self, msg: Msg, t_s: float) -> list[Msg]:
        if msg.type == M.MAV_MISSION_ACCEPTED:
            return []
        if msg.type == M.MAV_MISSION_INVALID_SEQUENCE and self.count is None:
            return []
        where = "at MISSION_REQUEST_LIST" if self.count is None else f"at item {len(self.items)} of {self.count}"
        return self._fail(f"the vehicle answered {result_name(msg.type)} {where}")

    def _timeout(self, t_s: float) -> list[Msg]:
        if self.tries >= self.retries:
            if self.count is None:
                return self._fail(f"no MISSION_COUNT after {self.tries} MISSION_REQUEST_LIST "
                                  f"({self.timeout_s:g} s each): is the vehicle listening?")
            return self._fail(f"item {len(self.items)} of {self.count} did not arrive after {self.tries} requests "
                              f"({self.item_timeout_s:g} s each); {len(self.items)} item(s) came")
        self._armed(t_s, fresh=False)
        return [self._request_list() if self.count is None else self._request()]
