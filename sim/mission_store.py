"""What the autopilot holds: the mission, the geofence and the rally points, and the MAVLink mission protocol
that uploads and downloads them, as PX4 and ArduPilot each speak it. Pure: messages and the time in, messages out.

    store = MissionStore("px4", sysid=1, compid=1, home=(lat, lon, alt))
    out = store.handle(msg, t_s)            # a MISSION_* message from a ground station
    out = store.tick(t_s)                   # re-requests, timeouts and MISSION_CURRENT as time passes

Sources (see /work/shared/notes/missions.md, section 4): PX4 `src/modules/mavlink/mavlink_mission.cpp`
(MavlinkMissionManager), ArduPilot `libraries/GCS_MAVLink/MissionItemProtocol.cpp` with
`MissionItemProtocol_Waypoints.cpp`, `MissionItemProtocol_Fence.cpp` and `AP_Mission.cpp`.

PX4 (MavlinkMissionManager): one transfer at a time, for one partner (sysid, compid).
- Upload: MISSION_COUNT -> requests, each the next seq; an item out of sequence is ignored and the 250 ms retry
  re-requests; 5 s with nothing received ends it ("Operation timeout", no ACK). The items go to the inactive slot
  and replace the held list only when the last one arrives (atomic). A bad item is ACKed with its error and ends
  the transfer; the last item arriving again after the end is re-ACKed ACCEPTED. Requests are MISSION_REQUEST
  until the partner shows it speaks _INT (an _INT item or request), as PX4's `_int_mode` flips.
- Download: only after MISSION_REQUEST_LIST; each request must be the next seq or the last one again, else ACK
  ERROR and the transfer ends; the partner's ACK ends it. Items in _INT mode come back in frames 5/6.
- Busy: MISSION_COUNT from anyone while a transfer runs gets ERROR; MISSION_REQUEST_LIST during an upload is
  ignored with a STATUSTEXT; MISSION_CLEAR_ALL only when idle. No home item: seq 0 is the first real item.
- Items: PX4's `parse_mavlink_mission_item`: global frames 0/3 (5/6 in _INT) for positional commands, frame 2
  for the others, each from its list; anything else UNSUPPORTED or UNSUPPORTED_FRAME; a fence polygon vertex
  with fewer than 3 vertices is ERROR. Capacity (dataman.h): 10000 mission items, 64 fence, 32 rally (NO_SPACE).
- MISSION_CURRENT at 1 Hz and on a change: total = count (UINT16_MAX when there is none). MISSION_SET_CURRENT
  only when idle and within the list.

ArduPilot (MissionItemProtocol): one upload at a time, downloads are stateless.
- Upload: MISSION_COUNT (the same partner may restart it, anyone else gets DENIED) -> MISSION_REQUEST (never
  _INT); an item out of sequence gets INVALID_SEQUENCE and the wait goes on; re-requested after 1 s; 8 s after
  the last item it gives up with ACK OPERATION_CANCELLED and "Mission upload timeout". The mission and rally
  lists are truncated to the count at once and written item by item (an aborted upload leaves a mixed
  mission); the fence is written when the last vertex arrives. A bad item is ACKed with its error and ends it.
- Seq 0 of the mission is home: an uploaded item 0 is ignored, a download returns home there, and an empty
  mission has a count of 1. Items come back in frames 0/3/10, never the _INT numbers.
- Download: any MISSION_REQUEST(_INT) is answered at any time (MISSION_REQUEST with a MISSION_ITEM); out of range
  gets MISSION_COUNT and INVALID_SEQUENCE; during an upload, REQUEST_LIST and requests get DENIED.
- Items (AP_Mission::mavlink_int_to_mission_cmd): an unknown command is UNSUPPORTED, a positional one in a frame
  other than 0/2/3/5/6/10/11 UNSUPPORTED_FRAME, a NaN or infinite param1-4 INVALID_PARAM1-4 (param4 may be NaN
  on WAYPOINT, LAND and TAKEOFF: sanity_check_params), a DO_JUMP to 0 or past the count ERROR.
- MISSION_SET_CURRENT: seq 0 means item 1; answered with MISSION_CURRENT.
- MISSION_CURRENT on a change and in the EXTENDED_STATUS stream (sim/ardupilot.py's groups; the autopilot
  builds it here): total = count - 1 (home excluded).

What the sim does not model: MAVLink 1 links (ArduPilot refuses fence and rally over them), partial writes
(MISSION_WRITE_PARTIAL_LIST), the per-command packing of ArduPilot's 15-byte storage (the sim keeps the
params as sent, NaN stored as 0 as an integer store would). Flying the mission is sim/auto_mission.py's: the
autopilot moves `current_seq` and `mission_state` as it flies, and reads `version` to see a new upload.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

M = mavlink
Msg = mavlink.MAVLink_message
MISSION, FENCE, RALLY, ALL = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY,
                              M.MAV_MISSION_TYPE_ALL)
TYPES = (MISSION, FENCE, RALLY)
MISSION_PLANNER_COMPONENT = M.MAV_COMP_ID_MISSIONPLANNER  # PX4 takes mission messages addressed to it as its own

GLOBAL_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
                 M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                 M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
FLOAT_FRAME = {M.MAV_FRAME_GLOBAL_INT: M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
               M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: M.MAV_FRAME_GLOBAL_TERRAIN_ALT}
INT_FRAME = {v: k for k, v in FLOAT_FRAME.items()}

# PX4 parse_mavlink_mission_item: the commands it takes in a global frame, and those it takes in frame 2 (MISSION)
PX4_GLOBAL_COMMANDS = frozenset({16, 17, 19, 21, 22, 31, 80, 201, 195, 84, 85, 4501, 5000, 5001, 5002, 5003, 5004,
                                 5100})
PX4_MISSION_FRAME_COMMANDS = frozenset({177, 80, 201, 42600, 211, 178, 179, 189, 2003, 203, 204, 205, 1000, 532,
                                        1001, 2000, 2001, 2500, 2501, 200, 206, 260, 214, 530, 534, 3000, 93, 20,
                                        196, 197, 112, 114, 187})
PX4_CAPACITY = {MISSION: 10000, FENCE: 64, RALLY: 32}  # dataman.h (SITL)
PX4_RETRY_S = 0.25  # MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT
PX4_TIMEOUT_S = 5.0  # MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT

# ArduCopter: the commands AP_Mission decodes (the ones a copter mission uses), fence (5000-5004) and rally (5100)
AP_COMMANDS = frozenset({16, 17, 18, 19, 20, 21, 22, 30, 31, 82, 83, 92, 93, 94, 112, 113, 114, 115, 177, 178,
                         179, 181, 182, 183, 184, 189, 195, 197, 201, 202, 203, 205, 206, 208, 211, 212, 214, 218,
                         222, 2000, 2001, 2500, 2501, 3000, 42600})
AP_FENCE_COMMANDS = frozenset({5000, 5001, 5002, 5003, 5004})
AP_NAN_PARAM4_OK = frozenset({16, 21, 22})  # sanity_check_params: these may leave param4 (yaw) NaN
AP_CAPACITY = {MISSION: 700, FENCE: 84, RALLY: 10}  # the sim's storage (a board's depends on its flash)
AP_RETRY_S = 1.0  # wp_recv_timeout_ms (without the stream slowdown)
AP_TIMEOUT_S = 8.0  # upload_timeout_ms
INVALID_PARAM = (M.MAV_MISSION_INVALID_PARAM1, M.MAV_MISSION_INVALID_PARAM2, M.MAV_MISSION_INVALID_PARAM3,
                 M.MAV_MISSION_INVALID_PARAM4)
INT32 = 2**31 - 1
CURRENT_INTERVAL_S = 1.0  # PX4's slow rate of MISSION_CURRENT


@dataclass(frozen=True)
class StoredItem:
    """One item as the autopilot holds it: MISSION_ITEM_INT's fields (x, y: 1e-7 degrees in a global frame)."""

    frame: int
    command: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float
    current: int = 0


def read_item(msg: Msg) -> StoredItem:
    """A MISSION_ITEM_INT or MISSION_ITEM as held (a float item's degrees scaled to 1e-7 in a global frame)."""
    x, y = msg.x, msg.y
    if msg.get_type() == "MISSION_ITEM":
        scale = 1e7 if msg.frame in GLOBAL_FRAMES else 1.0
        x, y = (int(max(-INT32, min(INT32, v * scale))) if math.isfinite(v * scale) else 0 for v in (x, y))
    return StoredItem(msg.frame, msg.command, msg.autocontinue, (msg.param1, msg.param2, msg.param3, msg.param4),
                      int(x), int(y), msg.z, msg.current)


@dataclass
class Transfer:
    """One transfer in progress: who with, which list, how far."""

    upload: bool
    mission_type: int
    partner: tuple[int, int]
    count: int
    seq: int = 0  # upload: the item awaited; PX4 download: the request awaited
    items: list[StoredItem] = field(default_factory=list)  # PX4 upload: the inactive slot
    last_received_s: float = 0.0
    last_request_s: float = 0.0


class MissionStore:
    def __init__(self, flavour: str, sysid: int, compid: int, home: tuple[float, float, float]) -> None:
        self.px4 = flavour == "px4"
        self.sysid, self.compid, self.home = sysid, compid, home
        self.lists: dict[int, list[StoredItem]] = {t: [] for t in TYPES}
        self.transfer: Transfer | None = None
        self.int_mode = False  # PX4: requests and downloads in _INT once the partner has shown it speaks them
        self.current_seq = 0
        self.mission_state: int | None = None  # MISSION_STATE_* while flown (None: NOT_STARTED or NO_MISSION)
        self.version = 0  # counts changes to the held mission (an item written, a list replaced or cleared)
        self.finished: Transfer | None = None  # PX4: the last upload, to re-ACK its last item arriving again
        self._next_current_s = 0.0
        self._sent_current: tuple[int, int, int | None] | None = None
        self.statustexts: list[str] = []  # what it said, for the tests and the truth

    # ---- what it holds -----------------------------------------------------------------------

    def count(self, mission_type: int) -> int:
        """The count a download announces (ArduPilot's mission counts home as seq 0)."""
        n = len(self.lists[mission_type])
        return n + 1 if mission_type == MISSION and not self.px4 else n

    def home_item(self) -> StoredItem:
        lat, lon, alt = self.home
        return StoredItem(M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 1, (0.0, 0.0, 0.0, 0.0),
                          round(lat * 1e7), round(lon * 1e7), alt)

    def held(self, mission_type: int) -> list[StoredItem]:
        """The list as a download gives it, seq by seq."""
        items = self.lists[mission_type]
        return [self.home_item(), *items] if mission_type == MISSION and not self.px4 else list(items)

    # ---- messages in --------------------------------------------------------------------------

    def handle(self, msg: Msg, t_s: float) -> list[Msg]:
        """One MISSION_* message from a ground station (or anything else: ignored) at time t_s."""
        kind = msg.get_type()
        target = getattr(msg, "target_component", 0)
        if target not in (0, self.compid) and not (self.px4 and target == MISSION_PLANNER_COMPONENT):
            return []
        handler = getattr(self, "_on_" + kind.lower(), None)
        if handler is None:
            return []
        out: list[Msg] = []
        handler(msg, t_s, out)
        return out + self._current_if_changed()

    def _ack(self, to: tuple[int, int], result: int, mission_type: int) -> Msg:
        return M.MAVLink_mission_ack_message(to[0], to[1], result, mission_type)

    def _say(self, text: str, out: list[Msg], severity: int = M.MAV_SEVERITY_CRITICAL) -> None:
        self.statustexts.append(text)
        out.append(M.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _request(self, tr: Transfer, t_s: float) -> Msg:
        tr.last_request_s = t_s
        if self.px4 and self.int_mode:
            return M.MAVLink_mission_request_int_message(*tr.partner, tr.seq, tr.mission_type)
        return M.MAVLink_mission_request_message(*tr.partner, tr.seq, tr.mission_type)

    def _on_mission_count(self, msg: Msg, t_s: float, out: list[Msg]) -> None:
        src, mtype, count = (msg.get_srcSystem(), msg.get_srcComponent()), msg.mission_type, msg.count
        tr = self.transfer
        if self.px4:
            if tr is not None:
                if tr.upload and tr.partner == src and tr.seq == 0:  # our first request was lost: again
                    tr.last_received_s = t_s
                    out.append(self._request(tr, t_s))
                    return
                self._say("WPM: REJ. CMD: Busy" if tr.upload else "WPM: IGN MISSION_COUNT: Busy", out)
                out.append(self._ack(src, M.MAV_MISSION_ERROR, mtype))
                return
            if mtype not in TYPES:
                out.append(self._ack(src, M.MAV_MISSION_INVALID, mtype))
                return
            if count > PX4_CAPACITY[mtype]:
                out.append(self._ack(src, M.MAV_MISSION_NO_SPACE, mtype))
                return
            if count == 0:
                self.lists[mtype] = []
                self.version += mtype == MISSION
                out.append(self._ack(src, M.MAV_MISSION_ACCEPTED, mtype))
                return
        else:
            if mtype not in TYPES:
                out.append(self._ack(src, M.MAV_MISSION_UNSUPPORTED, mtype))
                return
            if tr is not None and tr.upload and tr.partner != src:
                out.append(self._ack(src, M.MAV_MISSION_DENIED, mtype))
                return
            self.transfer = None  # the same partner may start again
            if count > AP_CAPACITY[mtype]:
                out.append(self._ack(src, M.MAV_MISSION_NO_SPACE, mtype))
                self._say(f"Only {AP_CAPACITY[mtype]} items are supported", out, M.MAV_SEVERITY_WARNING)
                return
            if mtype != FENCE:  # truncated now, written item by item
                self.lists[mtype] = self.lists[mtype][:max(count - (mtype == MISSION), 0)]
                self.version += mtype == MISSION
            if count == 0:
                if mtype == FENCE:
                    self.lists[FENCE] = []
                out.append(self._ack(src, M.MAV_MISSION_ACCEPTED, mtype))
                return
        self.transfer = Transfer(True, mtype, src, count, last_received_s=t_s)
        out.append(self._request(self.transfer, t_s))

    def _on_mission_item_int(self, msg: Msg, t_s: float, out: list[Msg]) -> None:
        if self.px4:
            self.int_mode = True
        self._item(msg, t_s, out)

    def _on_mission_item(self, msg: Msg, t_s: float, out: list[Msg]) -> None:
        if self.px4:
            self.int_mode = False
        self._item(msg, t_s, out)

    def _item(self, msg: Msg, t_s: float, out: list[Msg]) -> None:
        src, mtype, seq = (msg.get_srcSystem(), msg.get_srcComponent()), msg.mission_type, msg.seq
        tr = self.transfer
        if self.px4:
            if tr is None or not tr.upload:
                last = self.finished
                if tr is None and last is not None and last.partner == src and last.count == seq + 1:
                    out.append(self._ack(src, M.MAV_MISSION_ACCEPTED, mtype))  # our final ACK was lost
                elif tr is None:
                    self._say("IGN MISSION_ITEM: No transfer", out)
                    out.append(self._ack(src, M.MAV_MISSION_ERROR, mtype))
                else:
                    self._say("IGN MISSION_ITEM: Busy", out)
                    out.append(self._ack(src, M.MAV_MISSION_ERROR, mtype))
                return
            if src != tr.partner:
                self._say("REJ. MIS ITEM: partner id mismatch", out)
                return
            if mtype != tr.mission_type:
                out.append(self._ack(src, M.MAV_MISSION_ERROR, mtype))
                return
            tr.last_received_s = t_s
            if seq != tr.seq:
                return  # ignored: the retry timer asks again
        else:
            if tr is None or not tr.upload:
                return  # no upload: ArduPilot has no link to answer on
            if seq != tr.seq:
                out.append(self._ack(src, M.MAV_MISSION_INVALID_SEQUENCE, mtype))
                return
            if src != tr.partner or mtype != tr.mission_type:
                out.append(self._ack(src, M.MAV_MISSION_DENIED, mtype))
                return
        item = read_item(msg)
        result = self._check(item, tr)
        if result != M.MAV_MISSION_ACCEPTED:
            if self.px4:
                self._say("IGN MISSION_ITEM: Invalid item", out)
            out.append(self._ack(src, result, mtype))
            self.transfer = None
            return
        self._keep(item, tr)
        tr.last_received_s = t_s
        tr.seq += 1
        if tr.seq < tr.count:
            out.append(self._request(tr, t_s))
            return
        if self.px4 or tr.mission_type == FENCE:
            self.lists[tr.mission_type] = tr.items  # the inactive slot becomes the list
        self.version += tr.mission_type == MISSION
        self.transfer, self.finished = None, tr
        out.append(self._ack(src, M.MAV_MISSION_ACCEPTED, mtype))
        if not self.px4 and tr.mission_type == MISSION:
            self._say("Flight plan received", out, M.MAV_SEVERITY_INFO)

    def _keep(self, item: StoredItem, tr: Transfer) -> None:
        if not self.px4:
            item = StoredItem(FLOAT_FRAME.get(item.frame, item.frame), item.command, item.autocontinue,
                              tuple(p if math.isfinite(p) else 0.0 for p in item.params), item.x, item.y,
                              item.z if math.isfinite(item.z) else 0.0)
        if self.px4 or tr.mission_type == FENCE:
            tr.items.append(item)
            return
        if tr.mission_type == MISSION:
            if tr.seq == 0:
                return  # home: ArduPilot keeps its own
            index = tr.seq - 1
            self.version += 1  # written at once: an aborted upload leaves a mixed mission
        else:
            index = tr.seq
        held = self.lists[tr.mission_type]
        if index < len(held):
            held[index] = item
        else:
            held.append(item)

    def _check(self, item: StoredItem, tr: Transfer) -> int:
        """MAV_MISSION_RESULT of decoding one item, as the flavour does."""
        if self.px4:
            global_frames = (0, 3, 5, 6) if self.int_mode else (0, 3)
            if item.frame in global_frames:
                if item.command not in PX4_GLOBAL_COMMANDS:
                    return M.MAV_MISSION_UNSUPPORTED
                if item.command in (5001, 5002) and not item.params[0] + 0.5 >= 3:
                    return M.MAV_MISSION_ERROR  # "Fence: too few vertices"
                if tr.mission_type == MISSION and item.command in (5001, 5002, 5003, 5004, 5100):
                    return M.MAV_MISSION_ERROR  # a fence or rally item in the mission
                return M.MAV_MISSION_ACCEPTED
            if item.frame == M.MAV_FRAME_MISSION:
                return (M.MAV_MISSION_ACCEPTED if item.command in PX4_MISSION_FRAME_COMMANDS
                        else M.MAV_MISSION_UNSUPPORTED)
            return M.MAV_MISSION_UNSUPPORTED_FRAME
        if tr.mission_type == MISSION and tr.seq == 0:
            return M.MAV_MISSION_ACCEPTED  # home, ignored: any decodable item will do
        known = AP_FENCE_COMMANDS if tr.mission_type == FENCE else (
            frozenset({M.MAV_CMD_NAV_RALLY_POINT}) if tr.mission_type == RALLY else AP_COMMANDS)
        if item.command not in known:
            return M.MAV_MISSION_UNSUPPORTED
        if item.frame not in (0, 2, 3, 5, 6, 10, 11):
            return M.MAV_MISSION_UNSUPPORTED_FRAME
        for k, p in enumerate(item.params):
            if math.isinf(p) or (math.isnan(p) and not (k == 3 and item.command in AP_NAN_PARAM4_OK)):
                return INVALID_PARAM[k]
        if item.command == M.MAV_CMD_DO_JUMP and not 0 < item.params[0] < tr.count:
            return M.MAV_MISSION_ERROR  # MissionItemProtocol_Waypoints::append_item
        return M.MAV_MISSION_ACCEPTED

    def _on_mission_request_list(self, msg: Msg, t_s: float, out: list[Msg]) -> None:
        src, mtype = (msg.get_srcSystem(), msg.get_srcComponent()), msg.mission_type
        tr = self.transfer
        if mtype not in TYPES:
            out.append(self._ack(src, M.MAV_MISSION_UNSUPPORTED, mtype))
            return
        if self.px4:
            if tr is not None and not tr.upload and tr.seq >= tr.count:
                tr = self.transfer = None  # all sent and the ACK lost: a new request may start
            if tr is not None and not (not tr.upload and tr.partner == src and tr.mission_type == mtype):
                self._say("Mission download request ignored, already active", out, M.MAV_SEVERITY_INFO)
                return
            self.transfer = Transfer(False, mtype, src, self.count(mtype), last_received_s=t_s)
        elif tr is not None and tr.upload:
            out.append(self._ack(src, M.MAV_MISSION_DENIED, mtype))
            return
        out.append(M.MAVLink_mission_count_message(*src, self.count(mtype), mtype))

    def _on_mission_request_int(self, msg: Msg, t_s: float, out: list[Msg]) -> None:
        if self.px4:
            self.int_mode = True
        self._send_item(msg, t_s, out, as_int=True)

    def _on_mission_request(self, msg: Msg, t_s: float, out: list[Msg]) -> None:
        if self.px4:
            self.int_mode = False
        self._send_item(msg, t_s, out, as_int=False)

    def _send_item(self, msg: Msg, t_s: float, out: list[Msg], as_int: bool) -> None:
        src, mtype, seq = (msg.get_srcSystem(), msg.get_srcComponent()), msg.mission_type, msg.seq
        tr = self.transfer
        if self.px4:
            if tr is None:
                return  # "Silently ignore this as some OSDs have buggy mission protocol implementations"
            if tr.upload:
                self._say("WPM: REJ. CMD: Busy", out)
                return
            if src != tr.partner:
                self._say("WPM: REJ. CMD: partner id mismatch", out)
                return
            if mtype != tr.mission_type:
                return
            tr.last_received_s = t_s
            if seq == tr.seq and seq < tr.count:
                tr.seq += 1
            elif seq != tr.seq - 1:
                self.transfer = None
                out.append(self._ack(src, M.MAV_MISSION_ERROR, mtype))
                self._say("WPM: REJ. CMD: Req. WP was unexpected", out)
                return
        else:
            if tr is not None and tr.upload:
                out.append(self._ack(src, M.MAV_MISSION_DENIED, mtype))
                return
            if mtype not in TYPES:
                out.append(self._ack(src, M.MAV_MISSION_UNSUPPORTED, mtype))
                return
            if seq >= self.count(mtype):
                out.append(M.MAVLink_mission_count_message(*src, self.count(mtype), mtype))
                out.append(self._ack(src, M.MAV_MISSION_INVALID_SEQUENCE, mtype))
                return
        out.append(self._item_message(self.held(mtype)[seq], src, seq, mtype, as_int))

    def _item_message(self, item: StoredItem, to: tuple[int, int], seq: int, mtype: int, as_int: bool) -> Msg:
        frame = item.frame
        if self.px4:  # PX4 answers in the mode it is in, and names the _INT frames in _INT mode
            as_int = self.int_mode
            frame = (INT_FRAME if as_int else FLOAT_FRAME).get(frame, frame)
        else:
            frame = FLOAT_FRAME.get(frame, frame)  # ArduPilot: 0/3/10 whatever came in
        fields = (*to, seq, frame, item.command, 1 if seq == self.current_seq and mtype == MISSION else 0,
                  item.autocontinue, *item.params)
        if as_int:
            return M.MAVLink_mission_item_int_message(*fields, item.x, item.y, item.z, mtype)
        scale = 1e-7 if frame in GLOBAL_FRAMES else 1.0
        return M.MAVLink_mission_item_message(*fields, item.x * scale, item.y * scale, item.z, mtype)

    def _on_mission_ack(self, msg: Msg, t_s: float, out: list[Msg]) -> None:
        src, tr = (msg.get_srcSystem(), msg.get_srcComponent()), self.transfer
        if not self.px4 or tr is None or src != tr.partner:
            return  # ArduPilot ignores the ground station's final ACK
        if not tr.upload and tr.mission_type == msg.mission_type:
            self.transfer = None
        elif tr.upload and msg.type == M.MAV_MISSION_UNSUPPORTED:  # the partner wants the other item type
            self.int_mode = not self.int_mode
            out.append(self._request(tr, t_s))
        elif tr.upload and msg.type == M.MAV_MISSION_OPERATION_CANCELLED:
            self.transfer = None

    def _on_mission_clear_all(self, msg: Msg, t_s: float, out: list[Msg]) -> None:
        src, mtype = (msg.get_srcSystem(), msg.get_srcComponent()), msg.mission_type
        if self.transfer is not None and (self.px4 or self.transfer.upload):
            if self.px4:
                self._say("WPM: IGN CLEAR CMD: Busy", out)
            else:
                out.append(self._ack(src, M.MAV_MISSION_ERROR, mtype))
            return
        types = TYPES if mtype == ALL and self.px4 else (mtype,) if mtype in TYPES else ()
        if not types:
            out.append(self._ack(src, M.MAV_MISSION_UNSUPPORTED if not self.px4 else M.MAV_MISSION_ERROR, mtype))
            return
        for t in types:
            self.lists[t] = []
        self.current_seq, self.version = 0, self.version + 1
        out.append(self._ack(src, M.MAV_MISSION_ACCEPTED, mtype))

    def _on_mission_set_current(self, msg: Msg, t_s: float, out: list[Msg]) -> None:
        """The item to fly next. PX4: only when idle and seq < count, no ACK, MISSION_CURRENT follows
        (handle_mission_set_current); ArduPilot: seq 0 means item 1 (AP_Mission::set_current_cmd), answered with
        MISSION_CURRENT (GCS_Common.cpp handle_mission_set_current)."""
        seq, count = msg.seq, self.count(MISSION)
        if self.px4 and self.transfer is not None:
            self._say("WPM: IGN WP CURR CMD: Busy", out)
            return
        if not self.px4 and seq == 0:
            seq = 1
        if seq >= count:
            if self.px4:
                self._say("WPM: WP CURR CMD: Not in list", out)
            return
        self.current_seq = seq
        out.append(self.current_message())

    # ---- time ---------------------------------------------------------------------------------

    def tick(self, t_s: float) -> list[Msg]:
        """What the passing of time to t_s sends: a re-request, a timeout, PX4's 1 Hz MISSION_CURRENT."""
        out: list[Msg] = []
        tr = self.transfer
        retry_s, timeout_s = (PX4_RETRY_S, PX4_TIMEOUT_S) if self.px4 else (AP_RETRY_S, AP_TIMEOUT_S)
        if tr is not None:
            if t_s - tr.last_received_s > timeout_s:
                self.transfer = None
                if self.px4:
                    self._say("Operation timeout", out)
                elif tr.upload:
                    out.append(self._ack(tr.partner, M.MAV_MISSION_OPERATION_CANCELLED, tr.mission_type))
                    self._say("Mission upload timeout", out, M.MAV_SEVERITY_WARNING)
            elif tr.upload and t_s - tr.last_request_s > retry_s:
                out.append(self._request(tr, t_s))
        if self.px4 and t_s >= self._next_current_s:
            self._next_current_s = t_s + CURRENT_INTERVAL_S
            out.append(self.current_message())
        return out + self._current_if_changed()

    def current_message(self) -> Msg:
        """MISSION_CURRENT: the current item and the count, as the flavour counts them."""
        n = len(self.lists[MISSION])
        if self.px4:
            total = n if n else 65535
        else:
            total = n  # count - 1: home is not counted
        state = (self.mission_state or M.MISSION_STATE_NOT_STARTED) if n else M.MISSION_STATE_NO_MISSION
        self._sent_current = (self.current_seq, n, self.mission_state)
        return M.MAVLink_mission_current_message(self.current_seq, total, state, 0)

    def _current_if_changed(self) -> list[Msg]:
        if self._sent_current == (self.current_seq, len(self.lists[MISSION]), self.mission_state):
            return []
        if self._sent_current is None and not self.lists[MISSION]:
            return []  # nothing held, nothing changed yet
        return [self.current_message()]
