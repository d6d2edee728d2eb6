"""MAVLink on the wire, sans-I/O: bytes in (per peer) and simulated time -> frames out.

    proto = Protocol(autopilot)
    frames = proto.receive(peer, data)      # bytes from one peer (a datagram, a TCP chunk)
    frames = proto.step(t_s)                # advance the sim; the frames to send to every peer
    frames = proto.release(t_s)             # frames a late message (the uplink's latency) produced by t_s

Frames are MAVLink 2 (as PX4 and ArduPilot speak once they hear MAVLink 2, and OBSTACLE_DISTANCE
needs it), encoded once with one sequence counter and sent to every peer. Each peer has its own
parser, because a TCP stream can split a frame anywhere (the codec: companion/link/codec.py, shared
with the companion's link).

Signing (`signing_key`): every frame out is signed, and only frames this key signed are taken, as an
autopilot with MAVLink 2 signing enabled does: the rest are dropped and counted (`stats.rejected`), with
one STATUSTEXT the first time. All peers' parsers share one signing state, so a frame replayed from
another address is as old as it was on the first.

The uplink's faults (sim/faults.py): each message a client sent is seen first by `on_message` (the
lockstep gate: the companion did answer, whatever the radio then does with it), then lost, handed to
the autopilot at once, or held until its delay has passed in vehicle time (`release`).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link.codec import BAD_SIGNATURE, codec, decode, enable_signing, encode, split

from .autopilot import Autopilot, Msg
from .faults import DelayLine

SIGNING_LINK_ID = 0  # the sim's link id in its signatures
__all__ = ["Protocol", "Stats", "decode", "encode", "codec"]  # tests decode with the same codec


@dataclass
class Stats:
    frames_in: int = 0
    frames_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    invalid: int = 0  # garbage, bad CRCs, frames of unknown messages (`bad_frames`)
    rejected: int = 0  # signing on: unsigned, wrongly signed or replayed frames
    lost_in: int = 0  # by the uplink's faults
    setpoints: int = 0  # SET_POSITION_TARGET_LOCAL_NED handed to the autopilot
    senders: dict[tuple[int, int], int] = field(default_factory=dict)  # (sysid, compid) -> frames taken

    @property
    def bad_frames(self) -> int:
        """Bytes that decoded to no frame: bad CRC, garbage, unknown message ids (the `sim` stop line's name)."""
        return self.invalid


MAX_SENDERS = 64  # distinct (sysid, compid) pairs counted; any more count as one


class Protocol:
    def __init__(self, autopilot: Autopilot, on_message: Callable[[Hashable, Msg], None] | None = None,
                 signing_key: bytes | None = None, signing_timestamp: int = 0) -> None:
        self.autopilot = autopilot
        self.on_message = on_message  # sees (peer, message) for each one before the autopilot (the lockstep gate)
        self._tx = codec(autopilot.sysid, autopilot.compid)
        self._signing = None
        if signing_key is not None:
            self._signing = enable_signing(self._tx, signing_key, SIGNING_LINK_ID, signing_timestamp)
        self._rx: dict[Hashable, mavlink.MAVLink] = {}
        self._late = DelayLine()
        self.stats = Stats()
        self._said_rejected = False

    @property
    def signing(self) -> bool:
        return self._signing is not None

    def receive(self, peer: Hashable, data: bytes) -> list[bytes]:
        rx = self._rx.get(peer)
        if rx is None:
            rx = self._rx[peer] = codec()
            if self._signing is not None:
                enable_signing(rx, b"", 0, 0, shared=self._signing)
        out: list[Msg] = []
        msgs, bad = split(rx, data)
        for reason in bad:
            if reason == BAD_SIGNATURE:
                self.stats.rejected += 1
                if not self._said_rejected:  # once: a flood of them must not flood the link
                    self._said_rejected = True
                    out += self.autopilot.announce(mavlink.MAV_SEVERITY_WARNING,
                                                   "Signing: unsigned or badly signed MAVLink refused")
            else:
                self.stats.invalid += 1
        uplink = self.autopilot.faults.uplink
        for msg in msgs:
            self.stats.frames_in += 1
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if src in self.stats.senders or len(self.stats.senders) < MAX_SENDERS:
                self.stats.senders[src] = self.stats.senders.get(src, 0) + 1
            if self.on_message is not None:
                self.on_message(peer, msg)
            delay = uplink.decide(self.autopilot.t_s) if uplink.active else 0.0
            if delay is None:
                self.stats.lost_in += 1
            elif delay > 0:
                self._late.push(self.autopilot.t_s + delay, msg)
            else:
                out += self._handle(msg)
        self.stats.bytes_in += len(data)
        return self._encode(out)

    def _handle(self, msg: Msg) -> list[Msg]:
        if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            self.stats.setpoints += 1
        return self.autopilot.handle(msg)

    def next_release_s(self) -> float | None:
        """The vehicle time the next late message is due (None: none waits)."""
        return self._late.next_due_s()

    def release(self, t_s: float) -> list[bytes]:
        """Hand the autopilot every late message due by t_s (the caller has stepped it there)."""
        out: list[Msg] = []
        for msg in self._late.pop_due(t_s):
            out += self._handle(msg)
        return self._encode(out)

    def step(self, t_s: float) -> list[bytes]:
        frames = []
        while (due := self._late.next_due_s()) is not None and due <= t_s:
            frames += self._encode(self.autopilot.step(due))
            frames += self.release(due)
        return frames + self._encode(self.autopilot.step(t_s))

    def encode(self, msgs: list[Msg]) -> list[bytes]:
        """Frames for messages the caller stepped the autopilot for itself (the lockstep shell)."""
        return self._encode(msgs)

    def forget(self, peer: Hashable) -> None:
        self._rx.pop(peer, None)

    def _encode(self, msgs: list[Msg]) -> list[bytes]:
        frames = [encode(self._tx, m) for m in msgs]
        self.stats.frames_out += len(frames)
        self.stats.bytes_out += sum(map(len, frames))
        return frames
