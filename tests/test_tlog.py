"""The .tlog writer and reader: byte compatibility with pymavlink, crash safety, damage reports."""

from __future__ import annotations

import errno
import os
import random
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zlib
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link.tlog import (
    LINK_SENT,
    Skip,
    TlogError,
    TlogWriter,
    default_log_path,
    read_tlog,
)

T0_US = 1_765_000_000_000_000  # 2025-12-06, a realistic wall-clock time


def make_frames(n: int) -> list[bytes]:
    """A mix worth reading back: v2, v1, signed v2, arrays, strings, and a trimmed-zeros payload."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signer = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signer.signing.timestamp = 1
    makers = [
        lambda k: mav.heartbeat_encode(2, 12, 0x1D, 0, 4).pack(mav),
        lambda k: mav.attitude_encode(k, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0).pack(mav),
        lambda k: mav.obstacle_distance_encode(k, 0, [k % 900 + 20] * 72, 5, 20, 1000).pack(mav),
        lambda k: mav.statustext_encode(6, f"frame {k}".encode()).pack(mav),
        lambda k: mav.system_time_encode(0, 0).pack(mav),  # all-zero payload: v2 trims it to 1 byte
        lambda k: mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav, force_mavlink1=True),
        lambda k: signer.set_position_target_local_ned_encode(
            k, 1, 1, 1, 3576, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0
        ).pack(signer),
    ]
    return [bytes(makers[k % len(makers)](k)) for k in range(n)]


def write_log(path: Path, frames: list[bytes], step_us: int = 20_000) -> list[int]:
    times = [T0_US + k * step_us for k in range(len(frames))]
    with TlogWriter(path) as w:
        for frame, t in zip(frames, times, strict=True):
            w.write(frame, t)
    return times


def record_bytes(frame: bytes, t_us: int) -> bytes:
    return struct.pack(">Q", t_us) + frame


@pytest.fixture
def log(tmp_path: Path) -> tuple[Path, list[bytes], list[int]]:
    frames = make_frames(70)
    path = tmp_path / "flight.tlog"
    return path, frames, write_log(path, frames)


# ------------------------------------------------------------------------------------------ round trip


def test_round_trip_gives_back_every_frame_time_and_message(log):
    path, frames, times = log
    reader = read_tlog(path)
    records = list(reader)
    assert [r.frame for r in records] == frames
    assert [r.t_us for r in records] == times
    assert reader.clean and reader.records == len(frames) and not reader.not_a_log
    assert path.stat().st_size == sum(8 + len(f) for f in frames)
    t_us, frame, msg = records[2]
    assert msg.get_type() == "OBSTACLE_DISTANCE" and msg.distances == [22] * 72
    assert records[3].msg.text == "frame 3"
    assert records[5].frame[0] == 0xFE and records[5].msg.get_type() == "HEARTBEAT"
    assert records[6].msg.get_signed() is False  # signature present but not checked: no key
    assert records[6].msg.type_mask == 3576
    assert msg._timestamp == t_us * 1.0e-6 and records[2].t_s == msg._timestamp


def test_reader_can_be_iterated_again_with_the_same_result(log):
    path, frames, _ = log
    reader = read_tlog(path)
    assert [r.frame for r in reader] == [r.frame for r in reader] == frames


def test_link_id_rides_in_the_low_two_bits_of_the_timestamp(tmp_path):
    frame = make_frames(1)[0]
    path = tmp_path / "links.tlog"
    with TlogWriter(path) as w:
        w.write(frame, T0_US + 7)  # verbatim: low bits 3
        w.write(frame, T0_US + 7, link=0)
        w.write(frame, T0_US, link=LINK_SENT)
    records = list(read_tlog(path))
    assert [r.t_us for r in records] == [T0_US + 7, T0_US + 4, T0_US + 3]
    assert [r.link for r in records] == [3, 0, 3]
    assert [r.msg._link for r in records] == [3, 0, 3]


def test_a_clock_jump_in_an_intact_log_is_kept_not_treated_as_damage(tmp_path):
    frames = make_frames(6)
    times = [1_000, 2_000, 3_000, T0_US, T0_US + 1_000, T0_US + 2_000]  # clock set at boot, mid-log
    path = tmp_path / "jump.tlog"
    with TlogWriter(path) as w:
        for frame, t in zip(frames, times, strict=True):
            w.write(frame, t)
    reader = read_tlog(path)
    assert [r.t_us for r in reader] == times and reader.clean


def unknown_frame(seq: int) -> bytes:
    """A v2 frame of a message id no dialect knows: it has no CRC that can be checked."""
    payload = b"\x01\x02\x03"
    header = bytes([0xFD, len(payload), 0, 0, seq, 1, 1, 0xEF, 0xCD, 0xAB])
    return header + payload + b"\x00\x00"


# ------------------------------------------------------------------------------- pymavlink compatibility


@pytest.fixture
def restore_mavutil_globals(monkeypatch):
    """mavutil switches its global dialect (and MAVLINK20 in os.environ) on the first v2 frame it reads."""
    monkeypatch.setattr(mavutil, "mavlink", mavutil.mavlink)
    monkeypatch.setattr(mavutil, "current_dialect", mavutil.current_dialect)
    monkeypatch.setenv("MAVLINK20", os.environ.get("MAVLINK20", "1"))


def test_mavutil_reads_our_log_with_the_same_messages_and_timestamps(log, restore_mavutil_globals):
    path, frames, _ = log
    ours = list(read_tlog(path))
    conn = mavutil.mavlink_connection(str(path))
    theirs = []
    while (msg := conn.recv_match()) is not None:
        theirs.append(msg)
    conn.close()
    assert [m.get_type() for m in theirs] == [r.msg.get_type() for r in ours]
    assert [bytes(m.get_msgbuf()) for m in theirs] == frames
    assert [m._timestamp for m in theirs] == [r.msg._timestamp for r in ours]
    assert [m._link for m in theirs] == [r.msg._link for r in ours]
    assert [m.to_dict() for m in theirs] == [r.msg.to_dict() for r in ours]


def test_unknown_message_ids_come_through_as_mavutil_gives_them(tmp_path, restore_mavutil_globals):
    frames = make_frames(3)
    frames.insert(1, unknown_frame(9))
    path = tmp_path / "unknown.tlog"
    write_log(path, frames)
    ours = list(read_tlog(path))
    conn = mavutil.mavlink_connection(str(path))
    theirs = [conn.recv_match() for _ in frames]
    assert [r.frame for r in ours] == frames
    assert [r.msg.get_type() for r in ours] == [m.get_type() for m in theirs]
    assert ours[1].msg.get_type() == "UNKNOWN_11259375"


def test_mavlogdump_dumps_our_log(log):
    path, frames, _ = log
    script = Path(sys.executable).with_name("mavlogdump.py")
    out = subprocess.run(
        [sys.executable, str(script), str(path)], capture_output=True, text=True, timeout=60, check=True
    )
    lines = out.stdout.splitlines()
    assert len(lines) == len(frames)
    assert "BAD_DATA" not in out.stdout
    assert "OBSTACLE_DISTANCE" in lines[2] and "frame 3" in lines[3]


# ---------------------------------------------------------------------------------------- crash safety

_KILLED_WRITER = textwrap.dedent(
    """
    import sys
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    from companion.link.tlog import TlogWriter
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    with TlogWriter(sys.argv[1]) as w:
        k = 0
        while True:
            w.write(mav.obstacle_distance_encode(k, 0, [k % 60000] * 72, 5, 20, 1000).pack(mav), k * 1000)
            k += 1
    """
)


def test_a_writer_killed_with_sigkill_leaves_every_written_record_readable(tmp_path):
    path = tmp_path / "killed" / "run.tlog"
    child = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)])
    try:
        deadline = time.monotonic() + 30
        while not (path.exists() and path.stat().st_size > 200_000):
            assert child.poll() is None and time.monotonic() < deadline, "writer died or never wrote"
            time.sleep(0.01)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(timeout=10)
    assert child.returncode == -signal.SIGKILL
    reader = read_tlog(path)
    records = list(reader)
    assert reader.clean, reader.summary()
    assert len(records) > 1000
    assert [r.msg.time_usec for r in records] == list(range(len(records)))
    assert path.stat().st_size == sum(8 + len(r.frame) for r in records)


class FillingDisk:
    """`os` for the writer, whose write(2) takes `room` bytes more and then refuses (ENOSPC), a short write first."""

    def __init__(self, room: int):
        self.room = room

    def __getattr__(self, name):
        return getattr(os, name)

    def write(self, fd: int, data: bytes) -> int:
        if self.room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = os.write(fd, bytes(data[: self.room]))
        self.room -= n
        return n


def test_a_disk_that_fills_stops_the_log_at_a_whole_record_and_never_raises(tmp_path, monkeypatch):
    from companion.link import tlog

    frames = make_frames(40)
    path, said = tmp_path / "full.tlog", []
    with TlogWriter(path, on_error=said.append) as w:
        monkeypatch.setattr(tlog, "os", FillingDisk(room=sum(8 + len(f) for f in frames[:25]) + 7))
        for k, frame in enumerate(frames):  # record 26 gets 7 bytes, then the disk is full
            w.write(frame, T0_US + k)
    monkeypatch.undo()
    assert said == ["No space left on device"] and w.error == said[0] and w.records == 25
    reader = read_tlog(path)
    assert [r.frame for r in reader] == frames[:25] and reader.clean, reader.summary()  # the 7 bytes are gone


# ------------------------------------------------------------------------------------------- damage


def test_a_log_cut_anywhere_inside_its_last_record_reads_up_to_it(log):
    path, frames, _ = log
    data = path.read_bytes()
    last = len(data) - (8 + len(frames[-1]))
    for cut in range(last + 1, len(data)):
        path.write_bytes(data[:cut])
        reader = read_tlog(path)
        assert [r.frame for r in reader] == frames[:-1], cut
        assert reader.skipped == [Skip(last, cut - last, "truncated")], cut


def test_garbage_between_records_is_skipped_and_reported_where_it_is(log):
    path, frames, times = log
    data = path.read_bytes()
    at = sum(8 + len(f) for f in frames[:30])
    junk = random.Random(1).randbytes(500) + b"\xfd\xfe" * 40 + b"\xfd\x09\x00"  # fake magics too
    path.write_bytes(data[:at] + junk + data[at:])
    reader = read_tlog(path)
    records = list(reader)
    assert [r.frame for r in records] == frames and [r.t_us for r in records] == times
    assert reader.skipped == [Skip(at, len(junk), "garbage")]
    assert f"skipped {len(junk)} bytes at offset {at} (garbage)" in reader.summary()


def test_a_corrupted_record_costs_that_record_only(log):
    path, frames, _ = log
    data = bytearray(path.read_bytes())
    at = sum(8 + len(f) for f in frames[:10])
    data[at + 8 + 12] ^= 0xFF  # a payload byte of record 10: its CRC no longer checks
    path.write_bytes(bytes(data))
    reader = read_tlog(path)
    assert [r.frame for r in reader] == frames[:10] + frames[11:]
    assert reader.skipped == [Skip(at, 8 + len(frames[10]), "garbage")]


def test_a_log_behind_junk_and_with_a_cut_tail_reports_both(log):
    path, frames, _ = log
    data = b"not a log, at first\n" * 3 + path.read_bytes()[:-5]
    path.write_bytes(data)
    reader = read_tlog(path)
    assert [r.frame for r in reader] == frames[:-1]
    tail = len(data) - (8 + len(frames[-1]) - 5)
    assert reader.skipped == [Skip(0, 60, "garbage"), Skip(tail, len(data) - tail, "truncated")]


def test_an_empty_file_is_an_empty_clean_log(tmp_path):
    path = tmp_path / "empty.tlog"
    path.write_bytes(b"")
    reader = read_tlog(path)
    assert list(reader) == [] and reader.clean and not reader.not_a_log
    assert reader.summary().endswith("0 records in 0 bytes")


def _png() -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    pixels = random.Random(2).randbytes(64 * (64 * 3 + 1))
    header = struct.pack(">IIBBBBB", 64, 64, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(pixels))
        + chunk(b"IEND", b"")
    )


@pytest.mark.parametrize(
    "content",
    [_png(), b"# mission notes\n" * 200, bytes(5000), b"\xfd" * 3000, b"short"],
    ids=["png", "text", "zeros", "magic-bytes", "short"],
)
def test_a_file_that_is_not_a_log_yields_nothing_and_says_so(tmp_path, content):
    path = tmp_path / "x.tlog"
    path.write_bytes(content)
    reader = read_tlog(path)
    assert list(reader) == []
    assert reader.skipped == [Skip(0, len(content), "garbage")]
    assert reader.not_a_log and "not a .tlog" in reader.summary()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(junk=st.binary(min_size=1, max_size=300), where=st.integers(0, 40))
def test_any_junk_inserted_between_records_loses_no_record(tmp_path, junk, where):
    frames = make_frames(40)
    data = b"".join(record_bytes(f, T0_US + k * 1000) for k, f in enumerate(frames))
    at = sum(8 + len(f) for f in frames[:where])
    path = tmp_path / "fuzz.tlog"
    path.write_bytes(data[:at] + junk + data[at:])
    reader = read_tlog(path)
    assert [r.frame for r in reader] == frames
    assert sum(s.length for s in reader.skipped) == len(junk)


def test_unreadable_paths_raise_a_clear_tlog_error(tmp_path):
    with pytest.raises(TlogError, match="no such file") as err:
        read_tlog(tmp_path / "missing.tlog")
    assert err.value.path == tmp_path / "missing.tlog"
    with pytest.raises(TlogError, match="is a directory"):
        read_tlog(tmp_path)


# ------------------------------------------------------------------------------------------ the writer


def test_writer_creates_directories_and_appends_to_an_existing_log(tmp_path):
    frames = make_frames(4)
    path = tmp_path / "a" / "b" / "log.tlog"
    write_log(path, frames[:2])
    write_log(path, frames[2:])
    assert [r.frame for r in read_tlog(path)] == frames


def test_writer_refuses_what_is_not_exactly_one_frame_and_writes_nothing(tmp_path):
    frame = make_frames(1)[0]
    path = tmp_path / "strict.tlog"
    with TlogWriter(path) as w:
        for bad in [b"", b"hello", frame[:-1], frame + b"\x00", b"\xfd\x00\x04" + frame[3:]]:
            with pytest.raises(ValueError):
                w.write(bad, T0_US)
        for t_us in [-1, 1 << 64]:
            with pytest.raises(ValueError):
                w.write(frame, t_us)
        with pytest.raises(ValueError):
            w.write(frame, T0_US, link=4)
    assert path.read_bytes() == b""
    assert w.closed
    with pytest.raises(ValueError, match="closed"):
        w.write(frame, T0_US)
    w.close()  # idempotent


def test_writer_on_an_impossible_path_raises_tlog_error(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(TlogError):
        TlogWriter(tmp_path / "file" / "log.tlog")


def test_default_log_path_names_the_run_by_utc_time_and_mission(tmp_path):
    t_wall = datetime(2026, 12, 13, 1, 50, 0, tzinfo=UTC).timestamp()
    path = default_log_path(tmp_path / "logs", "paper-fig6", t_wall)
    assert path == tmp_path / "logs" / "2026-12-13T01-50-00_paper-fig6.tlog"
    plus2 = datetime(2026, 12, 13, 3, 50, 0, tzinfo=timezone(timedelta(hours=2)))
    assert default_log_path("logs", "paper fig/6: v2", plus2) == Path(
        "logs/2026-12-13T01-50-00_paper-fig-6-v2.tlog"
    )
    assert default_log_path("logs", "///", t_wall).name == "2026-12-13T01-50-00_mission.tlog"
    path.parent.mkdir()
    path.touch()
    assert (
        default_log_path(tmp_path / "logs", "paper-fig6", t_wall).name
        == "2026-12-13T01-50-00_paper-fig6-2.tlog"
    )

