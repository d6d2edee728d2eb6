"""Reading and writing .tlog telemetry logs, the format pymavlink, MAVProxy and QGroundControl share.

A .tlog is a bare sequence of records: an 8-byte big-endian uint64 (microseconds since the Unix epoch)
followed by one raw MAVLink v1 or v2 frame. There is no header, index or length prefix, so a reader can
only find records by parsing frames. Hence the two halves of this module:

- the writer issues one write(2) per whole record, so a killed process leaves whole records only;
- the reader never raises on damaged bytes: it skips them, resynchronises on the next plausible record
  and reports what it skipped and where (byte offsets).

pymavlink's `mavutil.mavlink_connection("x.tlog")` reads the same bytes and sets `msg._timestamp` to
`t_us * 1.0e-6` and `msg._link` to `t_us & 3`; our reader sets both the same way, so code written against
either reader sees the same messages. MAVProxy logs the frames it sends with link 3 (`LINK_SENT`).
"""

from __future__ import annotations

import contextlib
import os
import re
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal, NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as _dialect

from companion.link.codec import CRC_LEN
from companion.link.ids import LINK_SENT

__all__ = [
    "LINK_SENT",
    "Skip",
    "TlogError",
    "TlogReader",
    "TlogRecord",
    "TlogWriter",
    "default_log_path",
    "read_tlog",
]

_V1, _V2 = _dialect.PROTOCOL_MARKER_V1, _dialect.PROTOCOL_MARKER_V2
_MAGIC = re.compile(b"[" + bytes((_V2, _V1)) + b"]")
_TS = struct.Struct(">Q")
# pymavlink's scan_timestamp accepts a timestamp within 3 days of the last good one; so do we.
_MAX_JUMP_US = 3 * 24 * 3600 * 1_000_000
# With no good record yet, a timestamp is plausible if it is before 2100: wall-clock logs and logs timed
# from zero (simulations) both are, and it rejects most byte runs before the costly decode.
_LATEST_US = 4_102_444_800 * 1_000_000


class TlogError(Exception):
    """A log that cannot be opened at all (missing, unreadable, a directory). Damage is never one."""

    def __init__(self, path: str | os.PathLike[str], message: str) -> None:
        super().__init__(f"{os.fspath(path)}: {message}")
        self.path = Path(path)
        self.message = message


def _frame_size(buf: bytes | bytearray | memoryview, m: int) -> int:
    """Length of the frame whose magic byte is at m: 0 if no frame starts there, -1 if header cut off."""
    n = len(buf)
    if m >= n:
        return -1
    magic = buf[m]
    if magic == _V2:
        if m + 2 >= n:
            return -1
        flags = buf[m + 2]
        if flags & ~_dialect.MAVLINK_IFLAG_SIGNED:  # the only incompat flag defined; pymavlink rejects others too
            return 0
        return buf[m + 1] + _dialect.HEADER_LEN_V2 + CRC_LEN + (_dialect.MAVLINK_SIGNATURE_BLOCK_LEN if flags else 0)
    if magic == _V1:
        if m + 1 >= n:
            return -1
        return buf[m + 1] + _dialect.HEADER_LEN_V1 + CRC_LEN
    return 0


# --------------------------------------------------------------------------------------------- writing


class TlogWriter:
    """Appends records to a .tlog, each with one unbuffered write so a SIGKILL loses no written record.

    The caller supplies the time: this class reads no clock. Opening an existing log appends to it.

    A write the disk refuses (full, a failing SD card) never raises into the flight: the half record is cut off
    (the log stays whole records), `error` says why, `on_error` is called once with it, and every later write is
    dropped. A flight outlives its log; the report says where the log stops.
    """

    def __init__(self, path: str | os.PathLike[str], on_error: Callable[[str], None] | None = None) -> None:
        self.path = Path(path)
        self.records = 0
        self.error: str | None = None  # why writing stopped, after `records` whole records
        self.on_error = on_error
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC | getattr(os, "O_BINARY", 0)
            self._fd: int | None = os.open(self.path, flags, 0o644)
        except OSError as e:
            raise TlogError(self.path, f"cannot open for writing: {e.strerror or e}") from e

    def write(self, frame: bytes | bytearray, t_us: int, *, link: int | None = None) -> None:
        """Append one record: `t_us` (microseconds since the Unix epoch) and one raw MAVLink frame.

        `link` (0-3), when given, replaces the low 2 bits of `t_us`, as pymavlink and MAVProxy do.
        Raises ValueError for a frame that is not exactly one v1/v2 frame: a misframed record would
        desynchronise every reader (mavlogdump has no resync), so it must not reach the file.
        """
        if self._fd is None:
            raise ValueError(f"{self.path}: write to a closed TlogWriter")
        if self.error is not None:
            return
        size = _frame_size(frame, 0)
        if size <= 0 or size != len(frame):
            raise ValueError(f"not one MAVLink frame ({len(frame)} bytes, header says {size})")
        if link is not None:
            if not 0 <= link <= 3:
                raise ValueError(f"link must be 0-3, got {link}")
            t_us = (t_us & ~3) | link
        if not 0 <= t_us < 1 << 64:
            raise ValueError(f"t_us out of uint64 range: {t_us}")
        record = _TS.pack(t_us) + bytes(frame)
        written = 0
        try:
            # A regular file only writes short when the disk is full; finish the record rather than leave half.
            while written < len(record):
                written += os.write(self._fd, record[written:])
        except OSError as e:
            self._fail(e, cut=written)
            return
        self.records += 1

    def _fail(self, e: OSError, cut: int) -> None:
        """Stop writing for good; a record cut short is taken off the end (O_APPEND: it is the file's end)."""
        if cut:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, os.fstat(self._fd).st_size - cut)
        self.error = e.strerror or str(e)
        if self.on_error is not None:
            self.on_error(self.error)

    def close(self) -> None:
        """Close the file (idempotent); fsync so the log also survives a power cut after the flight."""
        if self._fd is not None:
            fd = self._fd
            try:
                os.fsync(fd)
            except OSError as e:  # what the disk did not take: the log may end sooner than its records say
                if self.error is None:
                    self._fail(e, cut=0)
            finally:
                self._fd = None
                os.close(fd)

    @property
    def closed(self) -> bool:
        return self._fd is None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def default_log_path(logs_dir: str | os.PathLike[str], mission_name: str, t_wall: float | datetime) -> Path:
    """`logs_dir/2026-12-13T01-50-00_paper-fig6.tlog` for a flight started at `t_wall`.

    `t_wall` is Unix seconds (shown in UTC, so names do not depend on the machine's zone) or a datetime
    (aware ones are converted to UTC, naive ones used as they are). Colons are avoided in the name because
    Windows forbids them; if the name is taken (two runs in one second) a `-2`, `-3`... suffix is added so
    the writer never appends to another run's log.
    """
    if isinstance(t_wall, datetime):
        when = t_wall.astimezone(UTC) if t_wall.tzinfo is not None else t_wall
    else:
        when = datetime.fromtimestamp(t_wall, UTC)
    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", mission_name).strip("-.") or "mission"
    stem = f"{when:%Y-%m-%dT%H-%M-%S}_{slug}"
    path = Path(logs_dir) / f"{stem}.tlog"
    n = 2
    while path.exists():
        path = Path(logs_dir) / f"{stem}-{n}.tlog"
        n += 1
    return path


# --------------------------------------------------------------------------------------------- reading


class TlogRecord(NamedTuple):
    """One record: unpacks as `t_us, frame, msg`. `msg` carries `_timestamp` and `_link` like mavutil's."""

    t_us: int
    frame: bytes
    msg: _dialect.MAVLink_message

    @property
    def t_s(self) -> float:
        return self.t_us * 1.0e-6

    @property
    def link(self) -> int:
        return self.t_us & 3


@dataclass(frozen=True, slots=True)
class Skip:
    """Bytes `[offset, offset + length)` of the file that held no readable record.

    `truncated`: the log ends inside a record (a killed writer, a copy of a log still being written).
    `garbage`: bytes that are not a record (corruption, a different file, a bad record in the middle).
    """

    offset: int
    length: int
    reason: Literal["truncated", "garbage"]

    def __str__(self) -> str:
        return f"{self.length} bytes at offset {self.offset} ({self.reason})"


class TlogReader:
    """The records of one .tlog in file order; iterate it. The whole file is read when it is opened.

    Damage never raises: each iteration refills `skipped` as it passes damaged bytes, so after a full
    iteration `skipped` lists every gap, `records` counts what was read and `summary()` says both.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            self._data = self.path.read_bytes()
        except IsADirectoryError as e:
            raise TlogError(self.path, "is a directory, not a .tlog file") from e
        except FileNotFoundError as e:
            raise TlogError(self.path, "no such file") from e
        except OSError as e:
            raise TlogError(self.path, f"cannot read: {e.strerror or e}") from e
        self.size = len(self._data)
        self.skipped: list[Skip] = []
        self.records = 0
        # Pure codec: no file, no clock; decode() checks the CRC (with crc_extra) of every known message.
        self._mav = _dialect.MAVLink(None)
        self._mav.robust_parsing = True

    @property
    def clean(self) -> bool:
        return not self.skipped

    @property
    def not_a_log(self) -> bool:
        """True after iterating a non-empty file in which no record was found."""
        return self.size > 0 and self.records == 0 and bool(self.skipped)

    def summary(self) -> str:
        head = f"{self.path}: {self.records} records in {self.size} bytes"
        if self.not_a_log:
            return f"{head}; not a .tlog (no record found)"
        if not self.skipped:
            return head
        return f"{head}; skipped " + ", ".join(str(s) for s in self.skipped)

    def __iter__(self) -> Iterator[TlogRecord]:
        self.skipped, self.records = [], 0
        i, last_t = 0, None
        while i < self.size:
            rec = self._record_at(i, last_t, known_only=False)
            if rec is None:
                j, rec = self._resync(i + 1, last_t)
                self.skipped.append(Skip(i, j - i, self._why(i, j, last_t)))
                if rec is None:
                    break
                i = j
            self.records += 1
            last_t = rec.t_us
            i += 8 + len(rec.frame)
            yield rec

    def _record_at(self, i: int, last_t: int | None, *, known_only: bool) -> TlogRecord | None:
        """The record starting at byte i, or None.

        Any frame whose CRC checks is accepted, whatever its timestamp: a companion computer's clock may
        jump at boot, and pymavlink accepts that too. A frame of an unknown message id has no CRC we can
        check, so it must have a timestamp near the last one, and when resynchronising it is not enough.
        """
        data = self._data
        size = _frame_size(data, i + 8)
        end = i + 8 + size
        if size <= 0 or end > self.size:
            return None
        t_us = _TS.unpack_from(data, i)[0]
        frame = data[i + 8 : end]
        try:
            msg = self._mav.decode(bytearray(frame))
        except Exception:  # MAVError mostly, but damaged bytes must never escape as an exception
            return None
        if isinstance(msg, _dialect.MAVLink_unknown):
            if known_only or (last_t is not None and abs(t_us - last_t) > _MAX_JUMP_US):
                return None
        msg._timestamp = t_us * 1.0e-6
        msg._link = t_us & 3
        return TlogRecord(t_us, frame, msg)

    def _plausible_head(self, i: int, last_t: int) -> bool:
        """A record could start at i: magic byte in place and a timestamp near last_t (frame unchecked)."""
        if i + 9 > self.size or _frame_size(self._data, i + 8) == 0:
            return False
        return abs(_TS.unpack_from(self._data, i)[0] - last_t) <= _MAX_JUMP_US

    def _resync(self, start: int, last_t: int | None) -> tuple[int, TlogRecord | None]:
        """The next record at or after `start` (its offset and itself), or (file size, None).

        A candidate is a known message whose CRC checks, timestamped near the last good record, and
        followed by the end of the file or by another plausible record: the second condition makes a
        false match in random bytes (1 in ~2^16 per magic byte from the CRC alone) vanishingly rare.
        """
        data, n = self._data, self.size
        for m in _MAGIC.finditer(data, start + 8):
            i = m.start() - 8
            size = _frame_size(data, m.start())
            end = m.start() + size
            if size <= 0 or end > n:
                continue
            # The cheap tests first: decoding is what costs, in long runs of bytes that look like headers.
            t_us = _TS.unpack_from(data, i)[0]
            if (abs(t_us - last_t) > _MAX_JUMP_US) if last_t is not None else t_us >= _LATEST_US:
                continue
            if end < n and not self._plausible_head(end, t_us):
                continue
            rec = self._record_at(i, last_t, known_only=True)
            if rec is not None:
                return i, rec
        return n, None

    def _why(self, i: int, j: int, last_t: int | None) -> Literal["truncated", "garbage"]:
        """A gap running to the end of the file that begins like a record is a record cut short."""
        if j < self.size:
            return "garbage"
        if self.size - i < 9:
            return "truncated" if last_t is not None else "garbage"
        size = _frame_size(self._data, i + 8)
        if size == 0 or (size > 0 and i + 8 + size <= self.size):
            return "garbage"
        return "truncated" if last_t is None or self._plausible_head(i, last_t) else "garbage"


def read_tlog(path: str | os.PathLike[str]) -> TlogReader:
    """Open a .tlog for reading: `for t_us, frame, msg in read_tlog(p): ...`, then `.skipped`.

    Raises TlogError if the file cannot be read; never on its contents.
    """
    return TlogReader(path)

