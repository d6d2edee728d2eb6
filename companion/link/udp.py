"""A UDP endpoint on the asyncio loop that reads every datagram waiting, each time its socket is readable.

asyncio's DatagramTransport reads one datagram per turn of the loop, and an autopilot sends one MAVLink
frame per datagram (a sim at 10x: ~1,300 a second; a companion's setpoints: hundreds). When the peer
sends faster than the loop turns (a planner thread holding the GIL, a loaded machine) a backlog builds
in the socket and every frame is read late, by a second or more, while it still looks fresh. Reading the
whole backlog at once keeps what the flight logic and the sim see within one turn of the loop.

Used by the companion's link and by the sim's links: the same code on both ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import Callable

MAX_PER_TURN = 1024  # datagrams read per readiness at most: the other callbacks get their turn too
RECEIVE_BUFFER_BYTES = 4 << 20

# Ports picked for a link this process will open later, each held by a bound socket until `UdpEndpoint.open`
# takes it (or `release` lets it go). A port picked and closed at once (the system's pick of a free one) can be
# bound by any other socket before the link binds it: the built-in sim's, a test's next flight, another process.
_reserved: dict[tuple[str, int], socket.socket] = {}


def reserve(host: str) -> int:
    """A UDP port of `host` free now, held bound for this process until a `UdpEndpoint.open` of (host, port) takes
    the socket or `release` closes it."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((host, 0))
    port = sock.getsockname()[1]
    _reserved[host, port] = sock
    return port


def release(host: str, port: int) -> None:
    """Let a reserved port go, if no link took it."""
    sock = _reserved.pop((host, port), None)
    if sock is not None:
        sock.close()


class UdpEndpoint:
    def __init__(self, sock: socket.socket, on_datagram: Callable[[bytes, tuple], None]):
        self.sock, self.on_datagram = sock, on_datagram
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(sock.fileno(), self._drain)
        self._closed = False

    @classmethod
    async def open(cls, local_addr: tuple[str, int], on_datagram: Callable[[bytes, tuple], None]) -> UdpEndpoint:
        """Bind a UDP socket to local_addr (OSError if it cannot be), or take the one `reserve` holds bound there,
        and read it on the running loop."""
        sock = _reserved.pop((local_addr[0], local_addr[1]), None)
        bound = sock is not None
        sock = sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            sock.setblocking(False)
            if not bound:
                sock.bind(local_addr)
        except OSError:
            sock.close()
            raise
        return cls(sock, on_datagram)

    def _drain(self) -> None:
        for _ in range(MAX_PER_TURN):
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable from an earlier send: nobody listens there yet
                continue
            self.on_datagram(data, addr)

    def sendto(self, data: bytes, addr: tuple) -> None:
        """Send now, or drop (a full socket buffer or nobody there): MAVLink over UDP is lossy by design."""
        if self._closed:
            return
        with contextlib.suppress(OSError):
            self.sock.sendto(data, addr)

    def get_extra_info(self, name: str):
        return self.sock.getsockname() if name == "sockname" else None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self.sock.fileno())
            self.sock.close()
