"""The codec's fast path for the hot messages gives what pymavlink gives: the same frame bytes for the same fields,
the same message objects from the same bytes, and the same BAD_DATA and counters from a stream that mixes hot
frames with everything else (pymavlink is the reference; COMPANION_PURE_CODEC=1 flies on it alone)."""

from __future__ import annotations

import math
import os
import struct
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.link import codec as codec_module
from companion.link import fastpath
from companion.link.codec import codec, decode, encode, split
from tests.conftest import ROOT

INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
              "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
              "int64_t": (-2**63, 2**63 - 1)}
HOT_CLASSES = [M.mavlink_map[getattr(M, f"MAVLINK_MSG_ID_{name}")] for name in fastpath.HOT]
pytestmark = pytest.mark.skipif(codec_module.PURE_CODEC, reason="COMPANION_PURE_CODEC=1: no fast path to check")


def value(fieldtype: str) -> st.SearchStrategy:
    if fieldtype == "float":  # float32 on the wire: NaN, infinities, extremes and subnormals included
        return st.floats(width=32, allow_nan=True, allow_infinity=True)
    if fieldtype == "double":
        return st.floats(allow_nan=True, allow_infinity=True)
    lo, hi = INT_RANGES[fieldtype]
    return st.one_of(st.integers(lo, hi), st.sampled_from([lo, hi, 0]))  # zeros: MAVLink 2 cuts trailing ones


@st.composite
def hot_messages(draw, cls=None) -> M.MAVLink_message:
    cls = cls or draw(st.sampled_from(HOT_CLASSES))
    kwargs = {}
    for name, fieldtype, n in zip(cls.fieldnames, cls.fieldtypes, [cls.array_lengths[o] for o in cls.orders],
                                  strict=True):
        kwargs[name] = draw(st.lists(value(fieldtype), min_size=n, max_size=n)) if n else draw(value(fieldtype))
    return cls(**kwargs)


ids = st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255))  # seq, sysid, compid


def same(a, b) -> bool:
    """Equal, a NaN equal to a NaN (the same bits on the wire decode to the same NaN)."""
    if isinstance(a, float) and isinstance(b, float):
        return struct.pack("<d", a) == struct.pack("<d", b) or (math.isnan(a) and math.isnan(b))
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and a == b


def state(msg: M.MAVLink_message) -> dict:
    """Everything a message object holds: its fields and pymavlink's private attributes, its header's too."""
    d = dict(vars(msg))
    d["_header"] = vars(d["_header"])
    return d


def assert_same_state(ours: M.MAVLink_message, theirs: M.MAVLink_message) -> None:
    a, b = state(ours), state(theirs)
    assert type(ours) is type(theirs) and a.keys() == b.keys()
    for k in a:
        assert same(a[k], b[k]) if k != "_header" else a[k] == b[k], k


def pair(seq: int, sysid: int, compid: int) -> tuple[M.MAVLink, M.MAVLink]:
    ours, theirs = codec(sysid, compid), codec(sysid, compid)
    ours.seq = theirs.seq = seq
    return ours, theirs


@pytest.mark.parametrize("cls", HOT_CLASSES, ids=lambda c: c.msgname)
@settings(max_examples=150, deadline=None)
@given(data=st.data(), header=ids)
def test_a_hot_message_encodes_to_pymavlinks_bytes(cls, data, header):
    msg = data.draw(hot_messages(cls))
    ours, theirs = pair(*header)
    frame = encode(ours, msg)
    fast_side_effects = state(msg)
    assert frame == msg.pack(theirs)  # pymavlink's pack, on the same message: the same bytes
    assert ours.seq == (header[0] + 1) % 256
    slow_side_effects = state(msg)
    assert fast_side_effects["_header"] == slow_side_effects["_header"]
    for k in ("_msgbuf", "_payload", "_crc"):
        assert fast_side_effects[k] == slow_side_effects[k], k


@pytest.mark.parametrize("cls", HOT_CLASSES, ids=lambda c: c.msgname)
@settings(max_examples=150, deadline=None)
@given(data=st.data(), header=ids)
def test_a_pymavlink_frame_of_a_hot_message_decodes_to_the_same_fields(cls, data, header):
    msg = data.draw(hot_messages(cls))
    tx = codec(header[1], header[2])
    tx.seq = header[0]
    frame = msg.pack(tx)
    ours, theirs = codec(), codec()
    [fast] = decode(ours, frame)
    [slow] = theirs.parse_buffer(frame)
    assert_same_state(fast, slow)
    assert bytes(fast.get_msgbuf()) == frame and fast.get_seq() == header[0]
    assert (fast.get_srcSystem(), fast.get_srcComponent()) == header[1:]
    for k in ("total_bytes_received", "total_packets_received", "total_receive_errors"):
        assert getattr(ours, k) == getattr(theirs, k), k


def other_frame(draw) -> bytes:
    """A frame that is not the fast path's: another message, MAVLink 1, garbage, a bad CRC, a cut-off frame."""
    mav = codec(draw(st.integers(1, 255)), draw(st.integers(0, 255)))
    kind = draw(st.sampled_from(["statustext", "command", "v1", "garbage", "bad_crc", "unknown_flag"]))
    if kind == "statustext":
        return M.MAVLink_statustext_message(4, draw(st.binary(max_size=50)), 0, 0).pack(mav)
    if kind == "command":
        return M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    if kind == "v1":
        return M.MAVLink_heartbeat_message(2, 12, 81, 0, 4, 3).pack(mav, force_mavlink1=True)
    if kind == "garbage":
        return draw(st.binary(min_size=1, max_size=40))
    hot = bytearray(draw(hot_messages()).pack(mav))
    if kind == "bad_crc":
        hot[-1] ^= 0x5A
    else:
        hot[2] = 0x02  # an incompat flag nobody defines: pymavlink refuses it
    return bytes(hot)


@st.composite
def streams(draw) -> tuple[bytes, list[int]]:
    parts = []
    for _ in range(draw(st.integers(1, 8))):
        if draw(st.booleans()):
            mav = codec(draw(st.integers(1, 255)), draw(st.integers(0, 255)))
            parts.append(draw(hot_messages()).pack(mav))
        else:
            parts.append(other_frame(draw))
    data = b"".join(parts)
    cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=3)))  # a TCP stream splits anywhere
    return data, cuts


@settings(max_examples=300, deadline=None)
@given(streams())
def test_a_stream_of_hot_and_other_frames_splits_as_pymavlink_splits_it(stream):
    data, cuts = stream
    ours, theirs = codec(), codec()
    got, want, got_bad, want_bad = [], [], [], []
    for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True):
        good, bad = split(ours, data[a:b])
        got += good
        got_bad += bad
        for m in theirs.parse_buffer(data[a:b]) or []:
            (want_bad.append(str(getattr(m, "reason", ""))) if m.get_type() == "BAD_DATA" else want.append(m))
    assert got_bad == want_bad
    assert len(got) == len(want)
    for fast, slow in zip(got, want, strict=True):
        assert_same_state(fast, slow)
    for k in ("total_bytes_received", "total_packets_received", "total_receive_errors", "expected_length"):
        assert getattr(ours, k) == getattr(theirs, k), k
    # a partial frame waits for the next bytes the same way (where in the buffer it sits is pymavlink's business)
    assert bytes(ours.buf[ours.buf_index:]) == bytes(theirs.buf[theirs.buf_index:])


def test_a_codec_that_signs_takes_pymavlinks_path():
    mav = codec(1, 1)
    codec_module.enable_signing(mav, bytes(32), 1, 1000)
    msg = M.MAVLink_local_position_ned_message(1, 0, 0, 0, 0, 0, 0)
    assert fastpath.encode(mav, msg) is None
    frame = encode(mav, msg)
    assert frame[2] & M.MAVLINK_IFLAG_SIGNED and len(frame) == 10 + frame[1] + 2 + 13


def test_the_fast_path_covers_the_hot_messages_with_pymavlinks_definitions():
    assert {h.cls.msgname for h in fastpath.BY_ID.values()} >= {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED",
                                                                 "SET_POSITION_TARGET_LOCAL_NED", "OBSTACLE_DISTANCE"}
    for msg_id, hot in fastpath.BY_ID.items():
        assert hot.crc_extra == M.mavlink_map[msg_id].crc_extra and hot.unpacker is M.mavlink_map[msg_id].unpacker


def test_the_environment_turns_the_fast_path_off():
    env = dict(os.environ, COMPANION_PURE_CODEC="1", PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", "from companion.link import codec; print(codec.PURE_CODEC)"],
                         env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


@settings(max_examples=50, deadline=None)
@given(st.lists(hot_messages(), min_size=1, max_size=6), ids)
def test_hot_messages_never_reach_pymavlinks_parser_or_packer(msgs, header):
    """The fast path is the path taken: a stream of hot frames is encoded and parsed with pymavlink's own
    packer and parser out of reach (the ones a flight's hot traffic would otherwise go through)."""
    reference = []  # pymavlink's frames, the sequence running on as encode() runs it
    for k, m in enumerate(msgs):
        ref = codec(header[1], header[2])
        ref.seq = (header[0] + k) % 256
        reference.append(m.pack(ref))
    tx = codec(header[1], header[2])
    tx.seq = header[0]
    rx = codec()
    rx.parse_buffer = rx.parse_char = None  # a call would raise
    classes = {type(m) for m in msgs}
    packers = {cls: cls.__dict__["pack"] for cls in classes}
    try:
        for cls in classes:
            cls.pack = None
        frames = [encode(tx, m) for m in msgs]
        got = decode(rx, b"".join(frames))
    finally:
        for cls, pack in packers.items():
            cls.pack = pack
    assert frames == reference and [bytes(m.get_msgbuf()) for m in got] == frames
