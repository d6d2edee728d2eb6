"""MAVLink on the wire, sans-I/O: bytes in (per peer) and simulated time -> frames out.

    proto = Protocol(autopilot)
    frames = proto.receive(peer, data)      # bytes from one peer (a datagram, a TCP chunk)
    frames = proto.step(t_s)                # advance the sim; the frames to send to every peer

Frames are MAVLink 2 (as PX4 and ArduPilot speak once they hear MAVLink 2, and OBSTACLE_DISTANCE
needs it), encoded once with one sequence counter and sent to every peer. Each peer has its own
parser, because a TCP stream can split a frame anywhere. pymavlink's generated dialect is used
as a pure codec: its `file` is a sink that is never written to.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.autopilot import Autopilot, Msg


class _Sink:
    def write(self, data: bytes) -> None:  # pymavlink wants a file; we take frames from pack()
        pass


def codec(sysid: int = 255, compid: int = 0) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(_Sink(), sysid, compid)
    mav.robust_parsing = True  # garbage becomes BAD_DATA, not an exception
    return mav


def decode(mav: mavlink.MAVLink, data: bytes) -> list[Msg]:
    msgs = mav.parse_buffer(data) or []
    return [m for m in msgs if m.get_type() != "BAD_DATA"]


def encode(mav: mavlink.MAVLink, msg: Msg) -> bytes:
    frame = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return frame


@dataclass
class Stats:
    frames_in: int = 0
    frames_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0


class Protocol:
    def __init__(self, autopilot: Autopilot) -> None:
        self.autopilot = autopilot
        self._tx = codec(autopilot.sysid, autopilot.compid)
        self._rx: dict[Hashable, mavlink.MAVLink] = {}
        self.stats = Stats()

    def receive(self, peer: Hashable, data: bytes) -> list[bytes]:
        rx = self._rx.get(peer)
        if rx is None:
            rx = self._rx[peer] = codec()
        out: list[Msg] = []
        for msg in decode(rx, data):
            self.stats.frames_in += 1
            out += self.autopilot.handle(msg)
        self.stats.bytes_in += len(data)
        return self._encode(out)

    def step(self, t_s: float) -> list[bytes]:
        return self._encode(self.autopilot.step(t_s))

    def forget(self, peer: Hashable) -> None:
        self._rx.pop(peer, None)

    def _encode(self, msgs: list[Msg]) -> list[bytes]:
        frames = [encode(self._tx, m) for m in msgs]
        self.stats.frames_out += len(frames)
        self.stats.bytes_out += sum(map(len, frames))
        return frames
