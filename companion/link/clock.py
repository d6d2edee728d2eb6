"""VehicleClock: the vehicle's time, read from its own messages, for every rate, timeout and report figure.

A simulator at 5x, a SITL in lockstep or a real autopilot: the only clock that counts is the vehicle's
(`time_boot_ms`). Frames that carry it set the clock; between them (and when the vehicle falls
silent) the clock runs on at the vehicle's speedup, which is given (the built-in sim's speedup) or
measured from the frames (vehicle seconds per wall second since the first one). A vehicle in
lockstep with us (the built-in sim waits for our answer to each position) has no steady rate: its
clock is given as 1, the pace at which such a sim runs on when it hears nothing from us, so silence
is measured as a real vehicle's would be; `measured_speedup` says what it reached.

    t_s = last time_boot_ms + (wall now - wall at that frame) x speedup

Only the vehicle the companion flies sets the clock: its autopilot component, of the system whose autopilot
heartbeat came first (the one the flight machine flies, and mavutil's target). Another vehicle on the link,
or a camera or gimbal of the same one, has a boot time of its own: one such frame would make the time line
jump by the difference (and a flight end LINK-LOST). MAVSDK and MAVROS likewise keep each system apart.
Before that heartbeat no frame sets the clock (it runs on from the first frame): the machine heeds nothing
before it either.

Pure: it is handed wall times and frames, so replay rebuilds the same times from the log's stamps.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.link.ids import AUTOPILOT_COMPONENT, is_autopilot_heartbeat

# messages whose time_boot_ms is the autopilot's clock
TIMED = frozenset({"LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT", "SYSTEM_TIME"})
MIN_SPAN_S = 1.0  # wall seconds of frames before a measured speedup replaces the default of 1
REBOOT_S = 5.0  # time_boot_ms going back this far means the vehicle restarted: start again
SILENT_S = 0.5  # vehicle seconds without a timed frame after which a setpoint counts as unheard


@dataclass
class VehicleClock:
    """Times are vehicle seconds since the first frame: the vehicle's boot time less a fixed offset, so the
    time line runs on without a jump when the first timed frame arrives (or after the vehicle reboots)."""

    given_speedup: float | None = None  # vehicle seconds per wall second; None: measure it
    sysid: int | None = None  # the system timed; None: the first whose autopilot heartbeat arrives
    _first: tuple[float, float] | None = None  # (wall s, boot s) of the first timed frame since (re)boot
    _last: tuple[float, float] | None = None  # (wall s, boot s) of the latest
    _offset_s: float = 0.0  # boot s - time line s
    _start_wall: float | None = None  # wall time of the first frame of any kind

    def observe(self, wall_s: float, msg) -> None:
        """Take one frame that arrived at wall_s (seconds)."""
        if self._start_wall is None:
            self._start_wall = wall_s
        if self.sysid is None and is_autopilot_heartbeat(msg):
            self.sysid = msg.get_srcSystem()
        if (msg.get_type() not in TIMED or msg.get_srcSystem() != self.sysid
                or msg.get_srcComponent() != AUTOPILOT_COMPONENT):
            return
        boot_s = msg.time_boot_ms * 1e-3
        if self._last is not None and boot_s < self._last[1]:
            if boot_s > self._last[1] - REBOOT_S:
                return  # a frame that was overtaken: the clock is past it
            self._first = None  # the vehicle restarted
        if self._first is None:
            self._offset_s = boot_s - self.now(wall_s)
            self._first = (wall_s, boot_s)
        self._last = (wall_s, boot_s)

    @property
    def measured_speedup(self) -> float | None:
        """Vehicle seconds per wall second from the frames alone, whatever rate the clock runs on with: what a
        vehicle in lockstep with us reached (None before two timed frames at two wall times). Unlike `speedup` it
        waits for no MIN_SPAN_S: a whole flight in lockstep now takes about a second of wall time (paper-fig6 at
        60x), and one that took less was reported at the 1x the clock runs on until then."""
        if self._first is None or self._last is None or self._last[0] <= self._first[0]:
            return None
        return (self._last[1] - self._first[1]) / (self._last[0] - self._first[0])

    @property
    def speedup(self) -> float:
        """Vehicle seconds per wall second: given, measured, or 1 until measured."""
        if self.given_speedup is not None:
            return self.given_speedup
        if self._first is None or self._last is None or self._last[0] - self._first[0] < MIN_SPAN_S:
            return 1.0
        return max((self._last[1] - self._first[1]) / (self._last[0] - self._first[0]), 1e-3)

    def now(self, wall_s: float) -> float:
        """The time line at wall_s: the last time_boot_ms run on at the vehicle's speedup."""
        if self._last is None:
            return 0.0 if self._start_wall is None else max(wall_s - self._start_wall, 0.0) * self.speedup
        wall, boot = self._last
        return boot - self._offset_s + max(wall_s - wall, 0.0) * self.speedup

    @property
    def heard_s(self) -> float:
        """The time line at the vehicle's latest timed frame: when the vehicle last said what time it is.

        A setpoint's send time is measured in it: a sim in the same process stalls with the companion,
        so running the clock on through a stall would count time the vehicle never lived."""
        return 0.0 if self._last is None else self._last[1] - self._offset_s

    def send_time(self, wall_s: float) -> float | None:
        """The vehicle time a setpoint sent at wall_s counts at in the report's rate and gaps: the clock as
        last heard, or None once the vehicle has been silent for more than SILENT_S (a setpoint then reaches
        nobody we know of: a dead autopilot must not make the stream look dense)."""
        if self._last is None or self.now(wall_s) - self.heard_s > SILENT_S:
            return None
        return self.heard_s
