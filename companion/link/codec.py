"""MAVLink 2 as a pure codec (pymavlink's generated ardupilotmega dialect): bytes in, messages out.

One wrapper for the companion's link, the sim's protocol and their tests. pymavlink wants a file to
write to; nothing is ever written there, frames are taken from `pack()`. Each byte stream (a peer, a
direction) needs a parser of its own, because a TCP stream can split a frame anywhere.

The hot messages of a flight (HEARTBEAT, ATTITUDE, LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED,
OBSTACLE_DISTANCE and the telemetry the sim streams beside them) take a fast path (link/fastpath.py) that
gives the same frames and the same message objects as pymavlink; COMPANION_PURE_CODEC=1 in the environment
turns it off (pymavlink alone, the reference: tools/bench_lockstep.py flies both ways).
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import os
import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link import fastpath

Msg = mavlink.MAVLink_message
CRC_LEN = 2  # bytes of checksum after a frame's payload (pymavlink names the header lengths, not this)
# read once, at import: a flight (and the sim in it) runs on one codec path from start to end
PURE_CODEC = os.environ.get("COMPANION_PURE_CODEC", "") not in ("", "0")


class _Sink:
    def write(self, data: bytes) -> None:
        pass


def codec(sysid: int = 255, compid: int = 0) -> mavlink.MAVLink:
    """A parser and encoder with its own sequence counter; garbage decodes as BAD_DATA, never raises."""
    mav = mavlink.MAVLink(_Sink(), sysid, compid)
    mav.robust_parsing = True
    return mav


def decode(mav: mavlink.MAVLink, data: bytes) -> list[Msg]:
    """The whole frames in data (a partial one waits in `mav` for the next bytes); BAD_DATA dropped."""
    return [m for m in _parse(mav, data) if m.get_type() != "BAD_DATA"]


def _parse(mav: mavlink.MAVLink, data: bytes) -> list[Msg]:
    if PURE_CODEC:
        return mav.parse_buffer(data) or []
    return fastpath.parse(mav, data)


def encode(mav: mavlink.MAVLink, msg: Msg) -> bytes:
    """One frame, with mav's ids and the next sequence number."""
    frame = None if PURE_CODEC else fastpath.encode(mav, msg)
    if frame is None:
        frame = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return frame


def split(mav: mavlink.MAVLink, data: bytes) -> tuple[list[Msg], list[str]]:
    """The whole frames in data, and the reasons of those refused (bad CRC, garbage, a bad signature)."""
    good: list[Msg] = []
    bad: list[str] = []
    for m in _parse(mav, data):
        if m.get_type() == "BAD_DATA":
            bad.append(str(getattr(m, "reason", "")))
        else:
            good.append(m)
    return good, bad


# -- MAVLink 2 signing (https://mavlink.io/en/guide/message_signing.html) -------------------------------------

SIGNING_EPOCH_S = 1420070400  # 2015-01-01 00:00 UTC: signing timestamps count 10 us from here
NEW_STREAM_WINDOW = 60 * 100_000  # a stream never heard may start at most 60 s behind our timestamp
BAD_SIGNATURE = "Invalid signature"  # pymavlink's reason for a frame the key does not verify (or unsigned)


def signing_timestamp(unix_s: float) -> int:
    """A signing timestamp (10 us units since 2015) for a wall time: only a shell reads the clock for it."""
    return max(int((unix_s - SIGNING_EPOCH_S) * 100_000), 0)


def _check_signature(mav: mavlink.MAVLink, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's check, in the safe order: the signature first, then the timestamp. (pymavlink records a
    stream's timestamp before it checks the signature, so one forged frame with a huge timestamp would make
    every genuine frame of that stream look replayed.)"""
    s = mav.signing
    if not hmac.compare_digest(hashlib.sha256(s.secret_key + bytes(msgbuf[:-6])).digest()[:6], bytes(msgbuf[-6:])):
        return False
    tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = s.stream_timestamps.get(stream)
    if last is not None and timestamp <= last:
        return False  # replayed (or reordered): a stream's timestamps only go up
    if last is None and timestamp + NEW_STREAM_WINDOW < s.timestamp:
        return False  # an old frame from a stream we never heard: a replay
    s.stream_timestamps[stream] = timestamp
    s.timestamp = max(s.timestamp, timestamp)
    return True


def enable_signing(mav: mavlink.MAVLink, key: bytes, link_id: int, timestamp: int,
                   shared: mavlink.MAVLinkSigning | None = None) -> mavlink.MAVLinkSigning:
    """Sign what `mav` packs and accept only frames this key signed (no unsigned ones at all). Codecs given the
    same `shared` state share one timestamp and one record of streams, so a frame replayed on another peer's
    parser is refused too. Returns the state."""
    if shared is None:
        if len(key) != 32:
            raise ValueError("a MAVLink 2 signing key is 32 bytes")
        shared = mavlink.MAVLinkSigning()
        shared.secret_key, shared.link_id, shared.timestamp = bytes(key), link_id, timestamp
        shared.sign_outgoing = True
        shared.allow_unsigned_callback = lambda _mav, _msg_id: False
    mav.signing = shared
    mav.check_signature = functools.partial(_check_signature, mav)  # decode() looks it up on the instance
    return shared


def sign_frame(frame: bytes, signing: mavlink.MAVLinkSigning) -> bytes | None:
    """One raw frame (MAVLink 1 or unsigned 2, as another program packed it: MAVSDK) as a signed MAVLink 2
    frame with the same ids, sequence and payload; None if it is no frame of a known message."""
    v1, v2 = mavlink.HEADER_LEN_V1, mavlink.HEADER_LEN_V2
    if len(frame) >= v2 + CRC_LEN and frame[0] == mavlink.PROTOCOL_MARKER_V2:
        plen = frame[1]
        header = bytearray(frame[:v2])
        payload = frame[v2:v2 + plen]
        msg_id = header[7] | header[8] << 8 | header[9] << 16
    elif len(frame) >= v1 + CRC_LEN and frame[0] == mavlink.PROTOCOL_MARKER_V1:
        plen, (seq, sysid, compid, msg_id) = frame[1], frame[2:v1]
        header = bytearray([mavlink.PROTOCOL_MARKER_V2, plen, 0, 0, seq, sysid, compid, msg_id, 0, 0])
        payload = frame[v1:v1 + plen]
    else:
        return None
    known = mavlink.mavlink_map.get(msg_id)
    if known is None or len(payload) != plen:
        return None
    header[2] = mavlink.MAVLINK_IFLAG_SIGNED
    crc = mavlink.x25crc(bytes(header[1:]) + payload)
    crc.accumulate(bytes([known.crc_extra]))
    body = bytes(header) + payload + struct.pack("<H", crc.crc) + struct.pack("<BQ", signing.link_id,
                                                                                signing.timestamp)[:7]
    signing.timestamp += 1
    return body + hashlib.sha256(signing.secret_key + body).digest()[:6]
