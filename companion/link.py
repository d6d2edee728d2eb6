"""The vehicle link: a loopback relay between MAVSDK and the vehicle that logs every frame.

    vehicle (UDP / TCP / serial) <--> Relay <--> 127.0.0.1:P <--> MAVSDK (actions, health)
                                        |--> .tlog (every frame, both ways, raw, as it passed)
                                        |--> messages(): the vehicle's frames, decoded, in arrival order
                                        <--  send(): the companion's own frames (setpoints, mode commands)

Why a relay: MAVSDK 4.x hands out decoded fields, never the raw frames a .tlog holds, and its
offboard plugin resends setpoints at 20 Hz of wall time whatever the vehicle's clock (at a sim
speedup of 20 that is PX4's whole offboard-loss timeout). Sitting in front of MAVSDK, the relay
logs exactly what went over the wire, feeds the flight logic the vehicle's frames in the order
they arrived (the order the log keeps, so replay is exact), and lets the companion stream its
own setpoints at the rate it needs. MAVSDK still does discovery, arming, take-off and landing.

Vehicle URLs use MAVSDK's syntax: udpin://HOST:PORT, udpout://HOST:PORT, tcpout://HOST:PORT,
tcpin://HOST:PORT, serial:///dev/ttyACM0:57600.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.tlog import TlogWriter

MAV_COMP_ID_OBSTACLE_AVOIDANCE = 196  # the component id PX4-Avoidance used for its setpoints
# The low 2 bits of a .tlog timestamp carry a link id (pymavlink's reader exposes it as _link);
# MAVProxy marks what it sent itself with 3. We do the same, so a log tells the two directions apart.
LINK_RECEIVED, LINK_SENT = 0, 3


def stamp(t_s: float, link: int) -> int:
    """Microseconds since the epoch with the link id in the low 2 bits (the value logged AND used)."""
    return (int(t_s * 1e6) & ~3) | link


class LinkError(Exception):
    """A vehicle URL that cannot be parsed or opened."""


@dataclass(frozen=True)
class VehicleUrl:
    kind: str  # udpin, udpout, tcpin, tcpout, serial
    host: str  # or the device path for serial
    port: int  # or the baud rate for serial

    @classmethod
    def parse(cls, url: str) -> VehicleUrl:
        scheme, sep, rest = url.partition("://")
        if not sep:
            raise LinkError(f"bad connection URL {url!r}: expected udpin://HOST:PORT, udpout://HOST:PORT, "
                            "tcpout://HOST:PORT, tcpin://HOST:PORT or serial:///dev/DEVICE:BAUD")
        where, _, number = rest.rpartition(":")
        if scheme not in ("udpin", "udpout", "tcpin", "tcpout", "serial") or not number.isdigit() or not where:
            raise LinkError(f"bad connection URL {url!r}: expected udpin://HOST:PORT, udpout://HOST:PORT, "
                            "tcpout://HOST:PORT, tcpin://HOST:PORT or serial:///dev/DEVICE:BAUD")
        return cls(scheme, where, int(number))


class _Codec:
    """One pymavlink parser per byte stream: it keeps partial frames between reads."""

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True

    def frames(self, data: bytes) -> list:
        out = []
        for msg in self.mav.parse_buffer(data) or []:
            if msg.get_type() != "BAD_DATA":
                out.append(msg)
        return out


class _Datagram(asyncio.DatagramProtocol):
    def __init__(self, on_data: Callable[[bytes, tuple], None]):
        self.on_data = on_data
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.on_data(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP refusals while a peer is not up yet
        pass


class Relay:
    """See the module docstring. `await Relay.open(url, log)`; MAVSDK connects to `mavsdk_url`."""

    def __init__(self, url: VehicleUrl, log: TlogWriter | None, clock: Callable[[], float] = time.time):
        self.url, self.log, self.clock = url, log, clock
        self.queue: asyncio.Queue = asyncio.Queue()
        self._from_vehicle, self._from_mavsdk = _Codec(), _Codec()
        self._ours = mavlink.MAVLink(None, srcSystem=1, srcComponent=MAV_COMP_ID_OBSTACLE_AVOIDANCE)
        self._vehicle_addr: tuple | None = None
        self._mavsdk_addr: tuple | None = None
        self._vehicle_tx: Callable[[bytes], None] | None = None
        self._closers: list[Callable[[], None]] = []
        self.frames_in = self.frames_out = 0
        self.last_vehicle_frame_t: float | None = None

    @classmethod
    async def open(cls, url: str, log: TlogWriter | None) -> Relay:
        relay = cls(VehicleUrl.parse(url), log)
        await relay._open_mavsdk_side()
        await relay._open_vehicle_side()
        return relay

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://127.0.0.1:{self._mavsdk_port}"

    # -- the two sides -------------------------------------------------------------------------

    async def _open_mavsdk_side(self) -> None:
        loop = asyncio.get_running_loop()
        # MAVSDK listens (udpin) on a port we pick; we send to it from our own socket, and it answers there
        with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as probe:
            probe.bind(("127.0.0.1", 0))
            self._mavsdk_port = probe.getsockname()[1]
        transport, _ = await loop.create_datagram_endpoint(lambda: _Datagram(self._on_mavsdk),
                                                           local_addr=("127.0.0.1", 0))
        self._mavsdk_transport = transport
        self._closers.append(transport.close)

    async def _open_vehicle_side(self) -> None:
        loop = asyncio.get_running_loop()
        u = self.url
        try:
            if u.kind in ("udpin", "udpout"):
                local = (u.host, u.port) if u.kind == "udpin" else ("0.0.0.0", 0)
                transport, _ = await loop.create_datagram_endpoint(lambda: _Datagram(self._on_vehicle_datagram),
                                                                   local_addr=local)
                if u.kind == "udpout":
                    self._vehicle_addr = (u.host, u.port)
                self._vehicle_tx = lambda data: self._vehicle_addr and transport.sendto(data, self._vehicle_addr)
                self._closers.append(transport.close)
            elif u.kind == "tcpout":
                reader, writer = await asyncio.open_connection(u.host, u.port)
                self._use_stream(reader, writer)
            elif u.kind == "tcpin":
                connected: asyncio.Future = loop.create_future()
                server = await asyncio.start_server(
                    lambda r, w: connected.done() or connected.set_result((r, w)), u.host, u.port)
                self._closers.append(server.close)
                self._accept_task = asyncio.ensure_future(self._accept(connected))
            else:
                self._open_serial(u.host, u.port)
        except OSError as err:
            raise LinkError(f"cannot open {u.kind}://{u.host}:{u.port}: {err.strerror or err}") from None

    async def _accept(self, connected: asyncio.Future) -> None:
        reader, writer = await connected
        self._use_stream(reader, writer)

    def _use_stream(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._vehicle_tx = writer.write

        async def pump() -> None:
            while data := await reader.read(4096):
                self._on_vehicle_bytes(data)

        task = asyncio.ensure_future(pump())
        self._closers += [task.cancel, writer.close]

    def _open_serial(self, device: str, baud: int) -> None:
        try:
            import serial  # pyserial: only needed on a real companion computer
        except ImportError:
            raise LinkError("serial links need pyserial: pip install pyserial") from None
        try:
            port = serial.Serial(device, baud, timeout=0.05)
        except serial.SerialException as err:
            raise LinkError(f"cannot open serial port {device}: {err}") from None
        loop = asyncio.get_running_loop()
        stop = threading.Event()

        def read_loop() -> None:  # pyserial blocks: read in a thread, hand the bytes to the loop
            while not stop.is_set():
                data = port.read(4096)
                if data:
                    loop.call_soon_threadsafe(self._on_vehicle_bytes, data)

        threading.Thread(target=read_loop, name="serial-reader", daemon=True).start()
        self._vehicle_tx = port.write
        self._closers += [stop.set, port.close]

    # -- traffic -------------------------------------------------------------------------------

    def _on_vehicle_datagram(self, data: bytes, addr: tuple) -> None:
        if self.url.kind == "udpin":
            self._vehicle_addr = addr  # answer whoever talks to us, as MAVSDK's udpin does
        self._on_vehicle_bytes(data)

    def _on_vehicle_bytes(self, data: bytes) -> None:
        t_us = stamp(self.clock(), LINK_RECEIVED)
        self.last_vehicle_frame_t = t_us / 1e6
        for msg in self._from_vehicle.frames(data):
            self._log(msg.get_msgbuf(), t_us)
            self.frames_in += 1
            self.queue.put_nowait((t_us, msg))
        self._mavsdk_transport.sendto(data, ("127.0.0.1", self._mavsdk_port))

    def _on_mavsdk(self, data: bytes, addr: tuple) -> None:
        t_us = stamp(self.clock(), LINK_SENT)
        for msg in self._from_mavsdk.frames(data):
            self._log(msg.get_msgbuf(), t_us)
        if self._vehicle_tx:
            self._vehicle_tx(data)

    def send(self, msg) -> int:
        """Encode and send one of the companion's own messages to the vehicle; returns its send time (us)."""
        frame = msg.pack(self._ours)
        self._ours.seq = (self._ours.seq + 1) % 256
        t_us = stamp(self.clock(), LINK_SENT)
        self._log(frame, t_us)
        self.frames_out += 1
        if self._vehicle_tx:
            self._vehicle_tx(frame)
        return t_us

    @property
    def codec(self) -> mavlink.MAVLink:
        return self._ours

    def _log(self, frame: bytes, t_us: int) -> None:
        if self.log is not None:
            self.log.write(bytes(frame), t_us)

    def close(self) -> None:
        for close in reversed(self._closers):
            with contextlib.suppress(Exception):
                close()
        self._closers.clear()
