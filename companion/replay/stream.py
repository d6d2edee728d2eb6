"""`replay --out`: the vehicle's frames sent again, at their recorded pace, to a ground station."""

from __future__ import annotations

import socket
import time
from typing import TYPE_CHECKING

from companion.link.ids import LINK_RECEIVED
from companion.link.url import MavlinkUrl

if TYPE_CHECKING:
    from companion.link.tlog import TlogRecord


def parse_out(url: str) -> tuple[str, int]:
    """udpout:HOST:PORT or udp:HOST:PORT (or the same with '://'): (host, port); ValueError otherwise."""
    u = MavlinkUrl.parse(url, allowed=("udpout",), aliases={"udp": "udpout"})
    return u.host, u.port


def stream(records: list[TlogRecord], host: str, port: int, speedup: float,
           clock=time.perf_counter, sleep=time.sleep) -> tuple[int, float]:
    """Send the vehicle's frames (link 0) to host:port at their recorded pace, `speedup` times faster.

    Only what the vehicle sent is streamed: a ground station needs nothing else, and the companion's own
    setpoints, commands and journal must never reach a live vehicle listening at that address.
    Returns (frames sent, wall seconds taken). Each frame goes out when its time comes, so the pace
    does not drift however long the log.
    """
    frames = [rec for rec in records if rec.link == LINK_RECEIVED]
    if not frames:
        return 0, 0.0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        addr = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4]
        start, t_first = clock(), frames[0].t_us
        for rec in frames:
            due = start + (rec.t_us - t_first) * 1e-6 / speedup
            wait = due - clock()
            if wait > 0:
                sleep(wait)
            try:
                sock.sendto(rec.frame, addr)
            except OSError:  # nobody listening yet (ICMP refused) must not stop the stream
                pass
        return len(frames), clock() - start
