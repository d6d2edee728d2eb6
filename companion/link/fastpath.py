"""The codec's fast path for the hot messages: the frames a lockstep flight carries by the thousand a second.

A flight at `--speedup max` moves ~130 frames per vehicle second through pymavlink's pure-Python parser
(a `parse_char` per frame, the field order re-derived per frame) and packer. For the messages that make up
nearly all of that traffic (`HOT`) this module packs and parses MAVLink 2
frames itself, with pymavlink's own definitions (each message class's struct, wire order, array lengths
and CRC_EXTRA, read from the class, none typed here) and pymavlink's own CRC function, and builds the same
message objects pymavlink would (same class, same attributes, same bytes in `get_msgbuf()`): a caller cannot
tell which path made a frame. tests/test_codec.py holds it to pymavlink byte for byte.

Anything else goes to pymavlink: another message, a MAVLink 1 frame, a signed frame (or a codec that signs
or checks signatures), a bad CRC, garbage, a frame split across two reads. The parser's state stays
pymavlink's: the fast path reads a chunk only while the parser holds no partial frame, and hands it the
rest from the first byte it does not take, so what pymavlink parses and counts (bad data, receive
errors) is exactly what it would have without this module.

Pure: bytes and message objects in, bytes and message objects out.
"""

from __future__ import annotations

import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

# the five the lockstep turns on, and the four the sim streams beside them (a paper-fig6 flight in control, per
# vehicle second: ~30 each of LOCAL_POSITION_NED, ATTITUDE, GLOBAL_POSITION_INT and setpoints, 10 each of
# OBSTACLE_DISTANCE, VFR_HUD and ALTITUDE, 5 SYS_STATUS, 1 HEARTBEAT: all of the traffic but a frame a second)
HOT = ("HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED", "OBSTACLE_DISTANCE",
       "GLOBAL_POSITION_INT", "VFR_HUD", "ALTITUDE", "SYS_STATUS")

_V2 = mavlink.PROTOCOL_MARKER_V2
_HEADER_LEN = mavlink.HEADER_LEN_V2
_HEADER = struct.Struct("<BBBBBBBHB")  # MAVLink 2: magic, len, incompat, compat, seq, sysid, compid, msgid (24 bit)
_CRC = struct.Struct("<H")
_x25crc = mavlink.x25crc  # pymavlink's CRC-16/MCRF4XX (fastcrc's C when installed)
_mcrf4xx = getattr(mavlink, "mcrf4xx", None)


def _crc16(data: bytes) -> int:
    if _mcrf4xx is not None:
        return _mcrf4xx(data, 0xFFFF)
    return _x25crc(data).crc


@dataclass(frozen=True)
class HotMessage:
    """One message's wire layout, read from its pymavlink class."""

    cls: type
    msg_id: int
    crc_extra: int
    unpacker: struct.Struct
    wire_fields: tuple[tuple[str, int], ...]  # (name, array length or 0) in wire order
    fields: tuple[tuple[str, int, int], ...]  # (name, start, end or 0 for a scalar) in the class's field order
    template: dict  # the attributes pymavlink's constructor sets that are not fields
    scalars: Callable | None  # no arrays: the wire-order values in one call

    @classmethod
    def of(cls, name: str) -> HotMessage:
        msg_cls = mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{name}")]
        wire = tuple(zip(msg_cls.ordered_fieldnames, msg_cls.array_lengths, strict=True))
        starts, at = [], 0
        for n in msg_cls.lengths:
            starts.append(at)
            at += n
        # pymavlink's decode: a field of length 1 is a scalar, a longer one a list
        fields = tuple((fname, starts[order], starts[order] + msg_cls.lengths[order] if msg_cls.lengths[order] > 1
                        else 0) for fname, order in zip(msg_cls.fieldnames, msg_cls.orders, strict=True))
        if any(t.startswith("char") for t in msg_cls.fieldtypes):
            raise ValueError(f"{name}: text fields are not on the fast path")  # pymavlink strips their NULs
        # a zero frame decoded by pymavlink: the attributes its constructor sets, whatever the version sets
        zero = msg_cls.unpacker.pack(*([0] * len(msg_cls.unpacker.unpack(bytes(msg_cls.unpacker.size)))))
        reference = mavlink.MAVLink(None).decode(bytearray(_frame(msg_cls.id, msg_cls.crc_extra, zero, 0, 0, 0)))
        template = {k: v for k, v in vars(reference).items() if k not in msg_cls.fieldnames}
        scalars = None if any(msg_cls.array_lengths) else operator.attrgetter(*msg_cls.ordered_fieldnames)
        return cls(msg_cls, msg_cls.id, msg_cls.crc_extra, msg_cls.unpacker, wire, fields, template, scalars)

    def payload(self, msg: mavlink.MAVLink_message) -> bytes:
        if self.scalars is not None:
            return self.unpacker.pack(*self.scalars(msg))
        values: list = []
        for name, n in self.wire_fields:
            if n:
                array = getattr(msg, name)
                if len(array) < n:
                    raise IndexError(f"{self.cls.msgname}.{name}: {n} values needed, {len(array)} given")
                values.extend(array[:n])
            else:
                values.append(getattr(msg, name))
        return self.unpacker.pack(*values)

    def message(self, payload: bytes | bytearray) -> mavlink.MAVLink_message:
        """The message of a payload as it came (MAVLink 2 may cut its trailing zeros), header not yet set."""
        size = self.unpacker.size
        if len(payload) < size:
            payload = bytes(payload) + bytes(size - len(payload))
        t = self.unpacker.unpack_from(payload)
        msg = self.cls.__new__(self.cls)
        d = msg.__dict__
        d.update(self.template)
        for name, start, end in self.fields:
            d[name] = list(t[start:end]) if end else t[start]
        return msg


def _frame(msg_id: int, crc_extra: int, payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
    """A MAVLink 2 frame, unsigned, its payload stripped of trailing zeros (one byte kept), as MAVLink 2 says."""
    payload = payload.rstrip(b"\0") or payload[:1]
    frame = _HEADER.pack(_V2, len(payload), 0, 0, seq, sysid, compid, msg_id & 0xFFFF, msg_id >> 16) + payload
    return frame + _CRC.pack(_crc16(frame[1:] + bytes((crc_extra,))))


BY_CLASS: dict[type, HotMessage] = {}
BY_ID: dict[int, HotMessage] = {}
for _name in HOT:
    _hot = HotMessage.of(_name)
    BY_CLASS[_hot.cls] = BY_ID[_hot.msg_id] = _hot


def encode(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes | None:
    """The frame pymavlink's `msg.pack(mav)` would give, with the same side effects on msg (its header, payload,
    CRC and buffer); None when it is not for the fast path (not a hot message, or mav signs)."""
    hot = BY_CLASS.get(type(msg))
    if hot is None or mav.signing.sign_outgoing:
        return None
    frame = _frame(hot.msg_id, hot.crc_extra, hot.payload(msg), mav.seq, mav.srcSystem, mav.srcComponent)
    msg._payload = frame[_HEADER_LEN:-2]
    msg._header = mavlink.MAVLink_header(hot.msg_id, 0, 0, frame[1], mav.seq, mav.srcSystem, mav.srcComponent)
    msg._crc = _CRC.unpack_from(frame, len(frame) - 2)[0]
    msg._msgbuf = bytearray(frame)
    return frame


def parse(mav: mavlink.MAVLink, data: bytes) -> list[mavlink.MAVLink_message]:
    """Every message in data, as `mav.parse_buffer(data)` would give them (BAD_DATA included), the hot ones
    parsed here and the rest by pymavlink, in order; mav's buffer and counters as pymavlink leaves them."""
    if mav.buf_len() or mav.signing.secret_key is not None or mav.callback is not None:
        return mav.parse_buffer(data) or []
    out: list[mavlink.MAVLink_message] = []
    i, end = 0, len(data)
    while i < end:
        if data[i] == _V2 and i + _HEADER_LEN + 2 <= end:
            plen, incompat = data[i + 1], data[i + 2]
            n = _HEADER_LEN + plen + 2
            hot = BY_ID.get(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16) if incompat == 0 else None
            if hot is not None and i + n <= end:
                frame = data[i:i + n]
                crc = _CRC.unpack_from(frame, n - 2)[0]
                if _crc16(frame[1:n - 2] + bytes((hot.crc_extra,))) == crc:
                    msg = hot.message(frame[_HEADER_LEN:n - 2])
                    msgbuf = bytearray(frame)
                    msg._msgbuf = msgbuf
                    msg._payload = msgbuf[6:-2]  # (sic: pymavlink's decode takes it from byte 6 in MAVLink 2 too)
                    msg._crc = crc
                    msg._header = mavlink.MAVLink_header(hot.msg_id, 0, data[i + 3], plen, data[i + 4],
                                                         data[i + 5], data[i + 6])
                    mav.total_bytes_received += n
                    mav.total_packets_received += 1
                    mav.expected_length = _HEADER_LEN + 2  # where pymavlink's parser leaves it after a MAVLink 2 frame
                    out.append(msg)
                    i += n
                    continue
        # not ours: pymavlink parses the rest of the chunk from here (it may hold hot frames again, that is rare:
        # one frame per datagram is what UDP carries)
        out += mav.parse_buffer(data[i:]) or []
        break
    return out
