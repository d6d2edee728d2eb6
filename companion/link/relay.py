"""The vehicle link: a loopback relay between MAVSDK and the vehicle that logs every frame.

    vehicle (UDP / TCP / serial) <--> Relay <--> 127.0.0.1:P <--> MAVSDK (actions, health)
                                        |--> .tlog (every frame, both ways, raw, as it passed)
                                        |--> queue: the vehicle's frames in arrival order, with their vehicle time
                                        <--  send(): the companion's own frames (setpoints, mode commands)

Why a relay: MAVSDK 4.x hands out decoded fields, never the raw frames a .tlog holds, and its
offboard plugin resends setpoints at 20 Hz of wall time whatever the vehicle's clock (at a sim
speedup of 20 that is PX4's whole offboard-loss timeout). Sitting in front of MAVSDK, the relay
logs exactly what went over the wire, feeds the flight logic the vehicle's frames in the order
they arrived (the order the log keeps, so replay is exact), and lets the companion stream its
own setpoints at the rate it needs. MAVSDK still does discovery, arming, take-off and landing.

Vehicle URLs use MAVSDK's syntax: udpin://HOST:PORT, udpout://HOST:PORT, tcpout://HOST:PORT,
tcpin://HOST:PORT, serial:///dev/ttyACM0:57600.

A udpin link answers one vehicle: it locks to the address and system id of the first sender of a
valid autopilot HEARTBEAT, and every datagram from anywhere else is dropped and counted
(`foreign_datagrams`), so a stray or hostile sender on the same port can neither steer the flight
logic nor divert the setpoints.

MAVLink 2 signing (`signing_key`): MAVSDK 4.x has no signing API, so the relay does it for both. What the
companion and MAVSDK send is signed here (MAVSDK's frames re-signed with their own ids and sequence), and
of the vehicle's frames only those the key verifies (fresh timestamps: a replayed frame is refused) reach
the flight logic, MAVSDK and the log; the rest are dropped and counted (`health.rejected`). With a key,
the udpin lock goes only to a signed HEARTBEAT. The key is held in memory only: never logged or printed.

`health` counts what the link carried (received frames, MAVLink sequence gaps per sender, invalid and
refused frames, foreign senders) for the report.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link.clock import VehicleClock
from companion.link.codec import (
    BAD_SIGNATURE,
    codec,
    decode,
    enable_signing,
    encode,
    sign_frame,
    signing_timestamp,
    split,
)
from companion.link.ids import COMPANION_COMPONENT, LINK_RECEIVED, LINK_SENT, is_autopilot_heartbeat
from companion.link.serial_link import SerialLink
from companion.link.tlog import TlogWriter
from companion.link.udp import UdpEndpoint
from companion.link.url import MavlinkUrl

_wall_anchor: tuple[float, float] | None = None  # (time.time(), time.monotonic()) at the first steady_time()


def steady_time() -> float:
    """Seconds since the epoch that never step: the wall clock read once, then run on by the monotonic clock.

    Every stamp of a flight (its log, the wall times the vehicle clock is handed, the shell's own inputs) is one.
    time.time() steps when NTP first syncs a companion with no real-time clock (a Raspberry Pi that booted with
    a stale date: often once the network comes up, which may be in flight) or under `date -s`; a stamp that
    stepped an hour put the hour in the log and the report's speedup (0.018x) and in any vehicle time computed
    between two frames."""
    global _wall_anchor
    if _wall_anchor is None:
        _wall_anchor = (time.time(), time.monotonic())
    return _wall_anchor[0] + (time.monotonic() - _wall_anchor[1])


def stamp(t_s: float, link: int) -> int:
    """Microseconds since the epoch with the link id in the low 2 bits (the value logged AND used)."""
    return (int(t_s * 1e6) & ~3) | link


class LinkError(Exception):
    """A vehicle URL that cannot be parsed or opened."""


RECONNECT_S = 0.2  # between two tries to connect a tcpout link again
SIGNING_LINK_ID = 1  # the companion's link id in its signatures (the sim's is 0)
MAX_STREAMS = 64  # (sysid, compid) pairs whose sequence is followed; any more are counted together


@dataclass
class LinkHealth:
    """What the link carried from the vehicle, for the report (pure counters; the relay feeds them)."""

    frames: int = 0
    invalid: int = 0  # garbage, bad CRCs, unknown messages
    rejected: int = 0  # signing on: unsigned, wrongly signed or replayed frames
    sequence_gaps: dict[str, int] = field(default_factory=dict)  # "sysid/compid" -> frames missing by seq
    foreign_senders: int = 0  # addresses other than the vehicle's that sent to a udpin link
    _last_seq: dict[tuple[int, int], int] = field(default_factory=dict, repr=False)
    # per sender, the sequence numbers counted missing within the last half of the sequence's wrap (at most 127)
    _missing: dict[tuple[int, int], set[int]] = field(default_factory=dict, repr=False)

    def seen(self, msg) -> None:
        """One accepted frame: its MAVLink sequence against the last of the same sender. A frame overtaken on the
        way (behind the newest) was counted missing when the newer one came: it arrived, so it is lost no more."""
        self.frames += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = msg.get_seq()
        last = self._last_seq.get(src)
        if last is None and len(self._last_seq) >= MAX_STREAMS:
            return
        gap = 0 if last is None else (seq - last - 1) % 256
        key = f"{src[0]}/{src[1]}"
        missing = self._missing.setdefault(src, set())
        if gap >= 128:  # behind the newest: late, or a duplicate (not counted missing, not news)
            if seq in missing:
                missing.discard(seq)
                self.sequence_gaps[key] -= 1
            return
        self._last_seq[src] = seq
        if gap:
            self.sequence_gaps[key] = self.sequence_gaps.get(key, 0) + gap
            missing.update((last + k) % 256 for k in range(1, gap + 1))
            missing.difference_update([s for s in missing if (seq - s) % 256 >= 128])

    def refused(self, reasons: list[str]) -> None:
        for reason in reasons:
            if reason == BAD_SIGNATURE:
                self.rejected += 1
            else:
                self.invalid += 1


def _autopilot_in(data: bytes, signing=None) -> int | None:
    """The system id of an autopilot HEARTBEAT in one datagram, if it holds one (signed with the key, if one).
    The check uses a copy of the signing state, so the frame is still fresh for the real parser."""
    probe = codec()
    if signing is not None:
        state = enable_signing(probe, signing.secret_key, signing.link_id, signing.timestamp)
        state.stream_timestamps = dict(signing.stream_timestamps)
    for msg in decode(probe, data):
        if is_autopilot_heartbeat(msg):
            return msg.get_srcSystem()
    return None


class Relay:
    """See the module docstring. `await Relay.open(url, log)`; MAVSDK connects to `mavsdk_url`."""

    def __init__(self, url: MavlinkUrl, log: TlogWriter | None, clock: Callable[[], float] = steady_time,
                 vehicle_clock: VehicleClock | None = None, signing_key: bytes | None = None):
        self.url, self.log, self.clock = url, log, clock
        self.vehicle_clock = vehicle_clock or VehicleClock()
        self.queue: asyncio.Queue = asyncio.Queue()
        self._from_vehicle, self._from_mavsdk = codec(), codec()
        self._ours = codec(1, COMPANION_COMPONENT)  # system 1, the autopilot's, as MAVSDK's own frames share it
        self._vehicle_addr: tuple | None = None
        self._mavsdk_addr: tuple | None = None
        self._vehicle_tx: Callable[[bytes], None] | None = None
        self._closers: list[Callable[[], None]] = []
        self._stream: asyncio.StreamWriter | None = None  # a TCP link's connection now (None: between two)
        self._stream_task: asyncio.Future | None = None
        self.dropped_writes = 0  # frames not sent: a TCP link between two connections
        self.on_notice: Callable[[str], None] | None = None  # what the link has to say (a serial device gone, back)
        self.frames_in = self.frames_out = 0
        self.foreign_datagrams = 0
        self.locked: tuple[tuple, int] | None = None  # udpin: (address, system id) of the vehicle
        self._before_lock: dict[tuple, int] = {}  # datagrams by sender before the lock
        self._foreign: set[tuple] = set()  # other senders after it (at most 1024 remembered)
        self.last_vehicle_frame_t: float | None = None
        self.health = LinkHealth()
        self._signing = None
        if signing_key is not None:
            self._signing = enable_signing(self._ours, signing_key, SIGNING_LINK_ID, signing_timestamp(clock()))
            enable_signing(self._from_vehicle, b"", 0, 0, shared=self._signing)

    @classmethod
    async def open(cls, url: str, log: TlogWriter | None, vehicle_clock: VehicleClock | None = None,
                   signing_key: bytes | None = None) -> Relay:
        try:
            parsed = MavlinkUrl.parse(url)
        except ValueError as err:
            raise LinkError(str(err)) from None
        relay = cls(parsed, log, vehicle_clock=vehicle_clock, signing_key=signing_key)
        await relay._open_mavsdk_side()
        await relay._open_vehicle_side()
        return relay

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://127.0.0.1:{self._mavsdk_port}"

    # -- the two sides -------------------------------------------------------------------------

    async def _open_mavsdk_side(self) -> None:
        # MAVSDK listens (udpin) on a port we pick; we send to it from our own socket, and it answers there.
        # Our socket is bound first, so the pick cannot be its port.
        transport = await UdpEndpoint.open(("127.0.0.1", 0), self._on_mavsdk)
        self._mavsdk_transport = transport
        self._closers.append(transport.close)
        self.pick_mavsdk_port()

    def pick_mavsdk_port(self) -> None:
        """A loopback port free now for MAVSDK to listen on. Another process can take it before MAVSDK binds
        it (MAVSDK then fails with BIND_ERROR): the caller picks again and retries."""
        with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as probe:
            probe.bind(("127.0.0.1", 0))
            self._mavsdk_port = probe.getsockname()[1]

    async def _open_vehicle_side(self) -> None:
        u = self.url
        try:
            if u.kind in ("udpin", "udpout"):
                local = (u.host, u.port) if u.kind == "udpin" else ("0.0.0.0", 0)
                transport = await UdpEndpoint.open(local, self._on_vehicle_datagram)
                if u.kind == "udpout":
                    self._vehicle_addr = (u.host, u.port)
                self._vehicle_tx = lambda data: self._vehicle_addr and transport.sendto(data, self._vehicle_addr)
                self._closers.append(transport.close)
            elif u.kind == "tcpout":
                reader, writer = await asyncio.open_connection(u.host, u.port)
                self._use_stream(reader, writer, again=lambda: self._connect_again(u.host, u.port))
            elif u.kind == "tcpin":
                incoming: asyncio.Queue = asyncio.Queue()
                server = await asyncio.start_server(lambda r, w: incoming.put_nowait((r, w)), u.host, u.port)
                self._closers.append(server.close)
                self._stream_task = asyncio.ensure_future(self._accept(incoming))
            else:
                self._open_serial(u.host, u.port)
        except OSError as err:
            raise LinkError(f"cannot open {u.kind}://{u.host}:{u.port}: {err.strerror or err}") from None
        self._closers.append(self._close_stream)

    async def _accept(self, incoming: asyncio.Queue) -> None:
        reader, writer = await incoming.get()
        self._use_stream(reader, writer, again=incoming.get)

    async def _connect_again(self, host: str, port: int) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        while True:
            try:
                return await asyncio.open_connection(host, port)
            except OSError:
                await asyncio.sleep(RECONNECT_S)

    def _use_stream(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                    again: Callable[[], Awaitable[tuple[asyncio.StreamReader, asyncio.StreamWriter]]]) -> None:
        """A TCP link that outlives its connection (SITL restarted, a network bridge dropped): on its end the
        relay says so, drops what it would send (`dropped_writes`) and connects again (tcpout) or takes the next
        connection (tcpin); the flight's link timeout decides meanwhile, as for any silence."""
        self._stream = writer

        def write(data: bytes) -> None:
            if self._stream is None or self._stream.is_closing():
                self.dropped_writes += 1
            else:
                self._stream.write(data)

        async def pump() -> None:
            why = "closed by the other end"
            try:
                while data := await reader.read(4096):
                    self._on_vehicle_bytes(data)
            except OSError as err:
                why = err.strerror or str(err)
            writer.close()
            self._stream = None
            self._notice(f"tcp link lost ({why}): connecting again every {RECONNECT_S:g} s" if self.url.kind ==
                         "tcpout" else f"tcp link lost ({why}): waiting for the vehicle to connect again")
            new_reader, new_writer = await again()
            self._notice(f"tcp link back after {self.dropped_writes} dropped frame(s) so far")
            self._use_stream(new_reader, new_writer, again)

        self._vehicle_tx = write
        self._stream_task = asyncio.ensure_future(pump())

    def _close_stream(self) -> None:
        if self._stream_task is not None:
            self._stream_task.cancel()
        if self._stream is not None:
            self._stream.close()

    def _open_serial(self, device: str, baud: int) -> None:
        try:
            import serial  # noqa: PLC0415 - pyserial: only needed on a real companion computer
        except ImportError:
            raise LinkError("serial links need pyserial: pip install pyserial") from None
        loop = asyncio.get_running_loop()

        def on_loop(call: Callable[..., None]) -> Callable[..., None]:  # from the reader thread to the loop
            def hand_over(*args) -> None:
                with contextlib.suppress(RuntimeError):  # the loop closed as the link did
                    loop.call_soon_threadsafe(call, *args)
            return hand_over

        try:
            link = SerialLink(lambda: serial.Serial(device, baud, timeout=0.05), on_loop(self._on_vehicle_bytes),
                              on_loop(self._notice))
        except OSError as err:  # pyserial's SerialException is one
            raise LinkError(f"cannot open serial port {device}: {err}") from None
        self._vehicle_tx = link.write
        self._closers.append(link.close)

    def _notice(self, text: str) -> None:
        if self.on_notice is not None:
            self.on_notice(text)

    # -- traffic -------------------------------------------------------------------------------

    def _on_vehicle_datagram(self, data: bytes, addr: tuple) -> None:
        if self.url.kind == "udpin":
            if self.locked is None:
                sysid = _autopilot_in(data, self._signing)
                if sysid is None:  # before the first heartbeat: the vehicle's own frames count as nobody's
                    self.foreign_datagrams += 1
                    if addr not in self._before_lock and len(self._before_lock) < 1024:
                        self._before_lock[addr] = 0
                    if addr in self._before_lock:
                        self._before_lock[addr] += 1
                    return
                self.locked = (addr, sysid)
                self._vehicle_addr = addr
                self.foreign_datagrams -= self._before_lock.pop(addr, 0)
                self._foreign = set(self._before_lock)
            elif addr != self.locked[0]:
                self.foreign_datagrams += 1
                if len(self._foreign) < 1024:
                    self._foreign.add(addr)
                self.health.foreign_senders = len(self._foreign)
                return
        self._on_vehicle_bytes(data)

    def _on_vehicle_bytes(self, data: bytes) -> None:
        t_us = stamp(self.clock(), LINK_RECEIVED)
        self.last_vehicle_frame_t = t_us / 1e6
        wall = t_us * 1e-6
        msgs, bad = split(self._from_vehicle, data)
        if bad:
            self.health.refused(bad)
        for msg in msgs:
            self._log(msg.get_msgbuf(), t_us)
            self.frames_in += 1
            self.health.seen(msg)
            # the vehicle's time as each frame arrives, in arrival order: what replay computes from the log
            self.vehicle_clock.observe(wall, msg)
            self.queue.put_nowait((t_us, msg, self.vehicle_clock.now(wall)))
        if self._signing is not None:  # MAVSDK hears only what the key verified
            data = b"".join(bytes(m.get_msgbuf()) for m in msgs)
            if not data:
                return
        self._mavsdk_transport.sendto(data, ("127.0.0.1", self._mavsdk_port))

    def _on_mavsdk(self, data: bytes, addr: tuple) -> None:
        t_us = stamp(self.clock(), LINK_SENT)
        msgs = decode(self._from_mavsdk, data)
        if self._signing is not None:  # MAVSDK cannot sign: its frames are signed here, ids and sequence kept
            frames = [f for m in msgs if (f := sign_frame(bytes(m.get_msgbuf()), self._signing)) is not None]
            for f in frames:
                self._log(f, t_us)
            data = b"".join(frames)
        else:
            for msg in msgs:
                self._log(msg.get_msgbuf(), t_us)
        if self._vehicle_tx and data:
            self._vehicle_tx(data)

    def note(self, item, t_us: int, record) -> None:
        """A shell input for the flight machine: logged (link 2, never sent) and queued after every frame
        that arrived before it, so the log keeps the order the machine sees."""
        self._log(record.pack(self._ours), t_us)
        self.queue.put_nowait((t_us, item, item.t_s))

    def journal(self, record, t_us: int) -> None:
        """A journal record that is no input (a MAVSDK action the machine asked for): logged only."""
        self._log(record.pack(self._ours), t_us)

    def send(self, msg) -> int:
        """Encode and send one of the companion's own messages to the vehicle; returns its send time (us)."""
        frame = encode(self._ours, msg)
        t_us = stamp(self.clock(), LINK_SENT)
        self._log(frame, t_us)
        self.frames_out += 1
        if self._vehicle_tx:
            self._vehicle_tx(frame)
        return t_us

    @property
    def codec(self) -> mavlink.MAVLink:
        return self._ours

    @property
    def bad_frames(self) -> int:
        """Bytes from the vehicle that decoded to no frame (a bad CRC, garbage, a truncated frame): a link health
        counter, as the sim's protocol counts them."""
        return self._from_vehicle.total_receive_errors

    def _log(self, frame: bytes, t_us: int) -> None:
        if self.log is not None:
            self.log.write(bytes(frame), t_us)

    def close(self) -> None:
        for close in reversed(self._closers):
            with contextlib.suppress(Exception):
                close()
        self._closers.clear()
