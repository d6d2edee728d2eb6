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


class UdpEndpoint:
    def __init__(self, sock: socket.socket, on_datagram: Callable[[bytes, tuple], None]):
        self.sock, self.on_datagram = sock, on_datagram
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(sock.fileno(), self._drain)
        self._closed = False

    @classmethod
    async def open(cls, local_addr: tuple[str, int], on_datagram: Callable[[bytes, tuple], None]) -> UdpEndpoint:
        """Bind a UDP socket to local_addr (OSError if it cannot be) and read it on the running loop."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            sock.setblocking(False)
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
