"""MAVLink 2 as a pure codec (pymavlink's generated ardupilotmega dialect): bytes in, messages out.

One wrapper for the companion's link, the sim's protocol and their tests. pymavlink wants a file to
write to; nothing is ever written there, frames are taken from `pack()`. Each byte stream (a peer, a
direction) needs a parser of its own, because a TCP stream can split a frame anywhere.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

Msg = mavlink.MAVLink_message


class _Sink:
    def write(self, data: bytes) -> None:
        pass


def codec(sysid: int = 255, compid: int = 0) -> mavlink.MAVLink:
    """A parser and encoder with its own sequence counter; garbage decodes as BAD_DATA, never raises."""
    mav = mavlink.MAVLink(_Sink(), sysid, compid)
    mav.robust_parsing = True
    return mav


def decode(mav: mavlink.MAVLink, data: bytes) -> list[Msg]:
    """The whole frames in data (a partial one waits in `mav` for the next bytes); BAD_DATA dropped."""
    return [m for m in mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


def encode(mav: mavlink.MAVLink, msg: Msg) -> bytes:
    """One frame, with mav's ids and the next sequence number."""
    frame = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return frame
