"""OffboardController: the sans-I/O flight logic of `companion fly` (and of `companion replay --check`).

It is handed every MAVLink message that came from the vehicle, in arrival order, each with the
time it arrived (`t_s`, the vehicle's time scale: wall seconds x speedup), and hands back the
position target to stream. It reads no clock and no socket, so replaying a log through it gives
the same targets the flight sent.

Its phases, and what moves them (everything that changes the phase is in `_on_heartbeat`,
`_on_position` and `TRANSITIONS`):

    WAIT_ARM --armed--> CLIMB --at 90 % of altitude--> READY --offboard mode--> FLY
    FLY --readings older than stale_after_s--> HOLD --fresh readings--> FLY
    FLY --planner done and vehicle at the last waypoint--> FINISHED
    FLY/HOLD/READY --mode the companion did not ask for, or disarmed--> ABORTED
    FLY --planner failed--> ABORTED (holding)

The mission frame is anchored where the vehicle stood when it armed: mission point = local NED
position - take-off position + mission start. Every target is tagged with the `time_boot_ms` of
the LOCAL_POSITION_NED it was computed from, so a log says which input caused which setpoint.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink import mavutil

from companion import geometry
from companion.geometry import RangeScan
from companion.mission import Mission
from companion.planner import Mode, Planner

MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128
PX4_MAIN_OFFBOARD = 6
ARDUCOPTER_GUIDED = 4
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
# SET_POSITION_TARGET_LOCAL_NED: position only (ignore velocity, acceleration, yaw and yaw rate)
TYPE_MASK_POSITION = 0b0000_1101_1111_1000  # 3576, what ArduPilot documents for position targets


class Phase(enum.Enum):
    WAIT_ARM = "wait-arm"
    CLIMB = "climb"
    READY = "ready"
    FLY = "fly"
    HOLD = "hold"
    FINISHED = "finished"
    ABORTED = "aborted"


@dataclass(frozen=True)
class Setpoint:
    """A position target in the vehicle's local NED frame (metres), and why it was sent."""

    north_m: float
    east_m: float
    down_m: float
    tag_ms: int  # time_boot_ms of the LOCAL_POSITION_NED it answers
    mode: str  # APF, A*, HOLD, READY

    def fields(self) -> dict[str, float | int]:
        """The fields of SET_POSITION_TARGET_LOCAL_NED (targets are filled in by the link)."""
        return {"time_boot_ms": self.tag_ms & 0xFFFFFFFF, "coordinate_frame": MAV_FRAME_LOCAL_NED,
                "type_mask": TYPE_MASK_POSITION, "x": self.north_m, "y": self.east_m, "z": self.down_m,
                "vx": 0.0, "vy": 0.0, "vz": 0.0, "afx": 0.0, "afy": 0.0, "afz": 0.0, "yaw": 0.0, "yaw_rate": 0.0}


@dataclass
class FlightRecord:
    """What the report needs, gathered as the flight goes (mission frame, x north / y east)."""

    track: list[tuple[float, float, float, str]] = field(default_factory=list)  # t_s, x, y, mode in flight
    events: list[tuple[float, str]] = field(default_factory=list)
    holds: list[tuple[float, float, float]] = field(default_factory=list)  # t_s, x, y where it held
    waypoints_reached: int = 0
    fly_start_t: float | None = None
    fly_end_t: float | None = None
    abort_reason: str | None = None
    statustexts: list[tuple[float, int, str]] = field(default_factory=list)


def is_offboard_mode(heartbeat) -> bool:
    """PX4 OFFBOARD or ArduPilot GUIDED: the modes in which external position targets fly the vehicle."""
    if heartbeat.autopilot == MAV_AUTOPILOT_PX4:
        return (heartbeat.custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD
    return heartbeat.custom_mode == ARDUCOPTER_GUIDED


def mode_name(heartbeat) -> str:
    return mavutil.mode_string_v10(heartbeat)


def is_autopilot_heartbeat(msg, sysid: int | None = None) -> bool:
    return (msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1
            and msg.autopilot != MAV_AUTOPILOT_INVALID and (sysid is None or msg.get_srcSystem() == sysid))


def is_horizontal_rangefinder(msg) -> bool:
    """MAV_SENSOR_ROTATION_NONE .. YAW_315: 45-degree steps in the horizontal plane. A downward one (PX4 SIH
    streams one, orientation 25) is no obstacle reading and must not let the vehicle take off blind."""
    return int(msg.orientation) <= 7


def scan_from_distance_sensor(msg) -> RangeScan:
    """One rangefinder (DISTANCE_SENSOR) as a 72-sector scan with only its own sector known."""
    sectors = [math.nan] * 72
    orientation = int(msg.orientation)
    if is_horizontal_rangefinder(msg):
        d = msg.current_distance
        sectors[orientation * 9] = math.inf if d >= msg.max_distance else d / 100.0
    return RangeScan(tuple(sectors), math.radians(5.0), msg.max_distance / 100.0, msg.min_distance / 100.0)


class OffboardController:
    def __init__(self, mission: Mission, known_map: bool = False, virtual_sensor: bool = False,
                 stale_after_s: float = 0.5, lookahead_m: float | None = None, sysid: int | None = None,
                 acceptance_m: float | None = None):
        self.mission = mission
        self.virtual_sensor = virtual_sensor
        self.stale_after_s = stale_after_s
        self.sysid = sysid
        self.autopilot_type: int | None = None
        self.acceptance_m = acceptance_m if acceptance_m is not None else max(mission.planner.step, 0.5)
        self.planner = Planner(mission, known_map=known_map,
                               lookahead_m=mission.planner.lookahead if lookahead_m is None else lookahead_m,
                               acceptance_m=self.acceptance_m)
        self.truth = mission.shapes()  # for --virtual-sensor only: the flight never sees the truth otherwise
        self.phase = Phase.WAIT_ARM
        self.record = FlightRecord()
        self.setpoint: Setpoint | None = None
        self.anchor: tuple[float, float, float] | None = None  # local NED where the vehicle armed
        self.armed = False
        self.mode = "?"
        self.heartbeat = None  # the autopilot's latest HEARTBEAT (the shell reads the mode from it)
        self.yaw_rad = 0.0
        self.position: tuple[float, float] | None = None  # mission frame
        self.scan: RangeScan | None = None
        self.scan_t: float | None = None
        self._scan_in_body = True
        self._last_t = 0.0
        self._hold_at: tuple[float, float] | None = None
        self.on_event: Callable[[float, str], None] | None = None

    # -- input ---------------------------------------------------------------------------------

    def handle(self, msg, t_s: float) -> Setpoint | None:
        """Take one message from the vehicle; returns a new setpoint when one was computed."""
        kind = msg.get_type()
        if self.sysid is None and is_autopilot_heartbeat(msg):
            self.sysid, self.autopilot_type = msg.get_srcSystem(), int(msg.autopilot)  # the first autopilot heard
        if self.sysid is not None and msg.get_srcSystem() != self.sysid:
            return None
        if kind == "HEARTBEAT":
            if is_autopilot_heartbeat(msg, self.sysid):
                self._on_heartbeat(msg, t_s)
        elif kind == "ATTITUDE":
            self.yaw_rad = float(msg.yaw)
        elif kind == "OBSTACLE_DISTANCE" and not self.virtual_sensor:
            try:
                scan = RangeScan.from_obstacle_distance(list(msg.distances), msg.increment, msg.min_distance,
                                                        msg.max_distance, msg.increment_f, msg.angle_offset)
            except ValueError:
                return None
            # LOCAL_NED readings are angles from north: a body yaw of 0 reads them as they are
            self._set_scan(scan, t_s, body=msg.frame != MAV_FRAME_LOCAL_NED)
        elif kind == "DISTANCE_SENSOR" and not self.virtual_sensor and is_horizontal_rangefinder(msg):
            self._set_scan(scan_from_distance_sensor(msg), t_s, body=True)
        elif kind == "STATUSTEXT":
            self.record.statustexts.append((t_s, int(msg.severity), str(msg.text)))
        elif kind == "LOCAL_POSITION_NED":
            return self._on_position(msg, t_s)
        return None

    @property
    def readings_age_s(self) -> float:
        return math.inf if self.scan_t is None else self._last_t - self.scan_t

    def _set_scan(self, scan: RangeScan, t_s: float, body: bool) -> None:
        self.scan, self.scan_t, self._scan_in_body = scan, t_s, body

    # -- phases --------------------------------------------------------------------------------

    def _on_heartbeat(self, hb, t_s: float) -> None:
        armed = bool(hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        mode, was_armed = mode_name(hb), self.armed
        if mode != self.mode:
            self._event(t_s, f"vehicle mode {mode}")
        self.armed, self.mode, self.heartbeat = armed, mode, hb
        if self.phase is Phase.WAIT_ARM and armed:
            self.phase = Phase.CLIMB
        elif self.phase is Phase.READY and is_offboard_mode(hb):
            self.phase = Phase.FLY
            self.record.fly_start_t = t_s
            self._event(t_s, f"offboard control in {mode}: flying {len(self.mission.waypoints)} waypoint(s)")
        elif self.phase in (Phase.FLY, Phase.HOLD):
            if was_armed and not armed:
                self._abort(t_s, "the vehicle disarmed in flight (a collision, a kill switch or a failsafe)")
            elif not is_offboard_mode(hb):
                self._abort(t_s, f"the vehicle switched to {mode}, which the companion did not ask for: "
                                 "a pilot, a ground station or a failsafe has it now")

    def _on_position(self, msg, t_s: float) -> Setpoint | None:
        self._last_t = t_s
        tag = int(msg.time_boot_ms)
        if self.anchor is None:
            if self.phase is Phase.WAIT_ARM:
                return None
            self.anchor = (float(msg.x), float(msg.y), float(msg.z))
        sx, sy = self.mission.start
        pos = (float(msg.x) - self.anchor[0] + sx, float(msg.y) - self.anchor[1] + sy)
        self.position = pos
        altitude = self.anchor[2] - float(msg.z)
        if self.phase is Phase.CLIMB and altitude >= 0.9 * self.mission.altitude:
            self.phase = Phase.READY
            self._event(t_s, f"at altitude {altitude:.1f} m: ready for offboard control")
        if self.phase is Phase.READY:
            return self._emit(pos, tag, "READY")
        if self.phase not in (Phase.FLY, Phase.HOLD):
            return None
        self.record.track.append((t_s, pos[0], pos[1], "HOLD" if self.phase is Phase.HOLD else self.planner.mode.value))
        if self.virtual_sensor:
            s = self.mission.sensor
            # cast with bearings from north (yaw 0): a scan in the mission frame, never turned by the
            # vehicle's yaw (ArduPilot turns its nose along the path in GUIDED; PX4 keeps its heading)
            self._set_scan(geometry.cast_scan(self.truth, pos, 0.0, s.sectors, s.range, s.min_range), t_s,
                           body=False)
        if self.readings_age_s > self.stale_after_s:
            if self.phase is Phase.FLY:
                self.phase = Phase.HOLD
                self._hold_at = pos
                self.record.holds.append((t_s, pos[0], pos[1]))
                age = "none received yet" if self.scan_t is None else f"last {self.readings_age_s:.2f} s ago"
                self._event(t_s, f"obstacle readings stale ({age}): holding at ({pos[0]:.1f}, {pos[1]:.1f})")
            return self._emit(self._hold_at, tag, "HOLD")
        if self.phase is Phase.HOLD:
            self.phase = Phase.FLY
            self._event(t_s, "obstacle readings fresh again: resuming")
        yaw = self.yaw_rad if self._scan_in_body else 0.0
        out = self.planner.step(t_s, pos, yaw, self.scan)
        self.scan = None  # each reading is fed once
        for e in out.events:
            self._event(t_s, e)
        self.record.waypoints_reached = out.waypoint_index
        if out.mode is Mode.FAILED:
            self._abort(t_s, f"the planner failed: {self.planner.stats.failure}; holding")
            self._hold_at = pos
            return self._emit(pos, tag, "HOLD")
        if out.mode is Mode.DONE and math.dist(pos, self.mission.waypoints[-1]) <= self.acceptance_m:
            self.phase = Phase.FINISHED
            self.record.fly_end_t = t_s
            self._event(t_s, f"last waypoint reached at ({pos[0]:.1f}, {pos[1]:.1f})")
        return self._emit(out.target, tag, out.mode.value if out.mode in (Mode.APF, Mode.ASTAR) else "HOLD")

    # -- output --------------------------------------------------------------------------------

    def _emit(self, target: tuple[float, float], tag: int, mode: str) -> Setpoint:
        (x0, y0), (x1, y1) = self.mission.world.bounds
        x, y = min(max(target[0], x0), x1), min(max(target[1], y0), y1)  # never outside the bounds
        sx, sy = self.mission.start
        ax, ay, az = self.anchor
        self.setpoint = Setpoint(x - sx + ax, y - sy + ay, az - self.mission.altitude, tag, mode)
        return self.setpoint

    def hold_here(self) -> None:
        """The shell's safe fallback (Ctrl-C, timeout): from now on the target is the current position."""
        if self.position is not None and self.anchor is not None:
            tag = self.setpoint.tag_ms if self.setpoint else 0
            self._hold_at = self.position
            self._emit(self.position, tag, "HOLD")
            if self.phase in (Phase.FLY, Phase.HOLD, Phase.READY):
                self.phase = Phase.ABORTED
                self.record.abort_reason = "held by the companion (interrupted or timed out)"

    def _abort(self, t_s: float, why: str) -> None:
        if self.phase is not Phase.ABORTED:
            self.phase = Phase.ABORTED
            self.record.abort_reason = why
            self.record.fly_end_t = t_s
            self._event(t_s, f"offboard control ended: {why}")

    def _event(self, t_s: float, text: str) -> None:
        self.record.events.append((t_s, text))
        if self.on_event:
            self.on_event(t_s, text)

    @property
    def streaming(self) -> bool:
        """Whether targets should go out: not after an abort by a mode change (hand back control)."""
        if self.setpoint is None:
            return False
        if self.phase is Phase.ABORTED:  # holding on our own account, not after someone took over
            why = self.record.abort_reason or ""
            return why.startswith(("the planner failed", "held by the companion"))
        return self.phase in (Phase.READY, Phase.FLY, Phase.HOLD, Phase.FINISHED)
