"""MAVLink connection URLs, in both spellings people type: pymavlink's and MAVSDK's.

    MavlinkUrl.parse("udpin:0.0.0.0:14550")      # pymavlink / MAVProxy
    MavlinkUrl.parse("udpin://0.0.0.0:14550")    # MAVSDK 4.x
    MavlinkUrl.parse("serial:///dev/ttyACM0:57600")

Kinds: udpin (listen on UDP), udpout (send to UDP), tcpin (serve TCP), tcpout (connect to TCP) and
serial (host = the device, port = the baud rate). pymavlink's legacy names are aliases: `udp:` is
udpin and `tcp:` is tcpout, as `mavutil.mavlink_connection` reads them; a caller whose `udp:` means
something else passes its own aliases. An empty host means every interface (0.0.0.0) for the listening
kinds, as in MAVSDK's old `udp://:14540`; the sending kinds need one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

KINDS = ("udpin", "udpout", "tcpin", "tcpout", "serial")
PYMAVLINK_ALIASES: Mapping[str, str] = {"udp": "udpin", "tcp": "tcpout"}
LISTENING = ("udpin", "tcpin")  # where port 0 (the OS picks) and an empty host (every interface) make sense
_FORMS = {"udpin": "udpin:HOST:PORT", "udpout": "udpout:HOST:PORT", "tcpin": "tcpin:HOST:PORT",
          "tcpout": "tcpout:HOST:PORT", "serial": "serial:DEVICE:BAUD"}


@dataclass(frozen=True)
class MavlinkUrl:
    kind: str  # one of KINDS
    host: str  # the device path for serial
    port: int  # the baud rate for serial

    @classmethod
    def parse(cls, text: str, allowed: tuple[str, ...] | None = None,
              aliases: Mapping[str, str] = PYMAVLINK_ALIASES) -> MavlinkUrl:
        """`kind:host:port` or `kind://host:port` -> MavlinkUrl; ValueError naming the URL and what is accepted.

        `allowed` limits the kinds (after aliases), e.g. ("udpout",) for a command that only sends UDP.
        """
        kinds = KINDS if allowed is None else allowed

        def bad(why: str) -> ValueError:
            forms = [_FORMS.get(k, k) for k in kinds]
            listed = forms[0] if len(forms) == 1 else f"{', '.join(forms[:-1])} or {forms[-1]}"
            return ValueError(f"bad MAVLink URL {text!r}: {why}; use {listed} (or the same with '://')")

        scheme, sep, rest = text.partition(":")
        kind = aliases.get(scheme.lower(), scheme.lower())
        if not sep or kind not in KINDS:
            raise bad(f"unknown kind {scheme!r}" if sep else "no kind")
        if kind not in kinds:
            named = kind if kind == scheme.lower() else f"{scheme!r} ({kind})"
            raise bad(f"{named} is not accepted here")
        host, sep, number = rest.removeprefix("//").rpartition(":")
        what = "baud rate" if kind == "serial" else "port"
        if not sep or not number:
            raise bad(f"no {what} at the end")
        if not (number.isascii() and number.isdigit()):
            raise bad(f"{what} {number!r} is not a number")
        value = int(number)
        if kind == "serial":
            if not host:
                raise bad("no device")
            if value == 0:
                raise bad("baud rate 0")
            return cls(kind, host, value)
        if not host and kind not in LISTENING:
            raise bad(f"{kind} needs a host to send to")
        lowest = 0 if kind in LISTENING else 1
        if not lowest <= value <= 65535:
            raise bad(f"port {value} is outside {lowest}..65535")
        return cls(kind, host or "0.0.0.0", value)

    def __str__(self) -> str:
        """The pymavlink form: udpin:H:P, udpout:H:P, tcpin:H:P, tcp:H:P (its name for tcpout), serial:DEV:BAUD.

        pymavlink itself opens a serial port as mavlink_connection(url.host, baud=url.port).
        """
        kind = "tcp" if self.kind == "tcpout" else self.kind
        return f"{kind}:{self.host}:{self.port}"

    @property
    def mavsdk(self) -> str:
        """The MAVSDK 4.x form: udpin://H:P, udpout://H:P, tcpin://H:P, tcpout://H:P, serial:///dev/X:BAUD."""
        return f"{self.kind}://{self.host}:{self.port}"
