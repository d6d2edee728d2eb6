"""The offboard vocabulary: the setpoint the companion streams, and how it reads the vehicle's messages.

Pure functions over decoded pymavlink messages, shared by the flight machine (`machine.py`, `vehicle.py`),
the replay and the tests. Numbers come from pymavlink's enums, never typed by hand.

Telemetry is checked before it is used (`valid_position`, `valid_yaw`, `scan_from_obstacle_distance`):
a NaN, an infinity or an absurd value from a faulty estimator or a rewritten frame is dropped and
counted, never handed to the planner.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as dialect

# who the vehicle is: the link decides it (companion.link.ids); the machine and replay read it here too
from companion.link.ids import AUTOPILOT_COMPONENT as AUTOPILOT_COMPONENT
from companion.link.ids import is_autopilot_heartbeat as is_autopilot_heartbeat
from companion.world.geometry import RangeScan

mavlink = dialect

_IGNORE_ACCEL = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
_IGNORE_VELOCITY = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
                    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
# SET_POSITION_TARGET_LOCAL_NED type_mask values, the ones ArduPilot's GUIDED documents and PX4's offboard
# accepts: position only 3576 (0xDF8); position + velocity feed-forward 3520 (0xDC0); each with yaw: 2552, 2496
TYPE_MASK_POSITION = (_IGNORE_VELOCITY | _IGNORE_ACCEL | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
                      | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
TYPE_MASK_POSITION_VELOCITY = TYPE_MASK_POSITION & ~_IGNORE_VELOCITY
MAX_SPEED_M_S = 100.0  # a local velocity above this is no estimate
# a local position farther than this from the origin is no estimate (EKF origins are near the vehicle)
MAX_LOCAL_M = 1e5
# mode commands (MAV_CMD_DO_SET_MODE param1, param2, param3)
PX4_OFFBOARD = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD, 0)
PX4_HOLD = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mavutil.PX4_CUSTOM_MAIN_MODE_AUTO,
            mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER)
ARDUPILOT_GUIDED = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mavlink.COPTER_MODE_GUIDED, 0)
# the autopilot's own mission: PX4's AUTO.MISSION, ArduCopter's AUTO
PX4_MISSION = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mavutil.PX4_CUSTOM_MAIN_MODE_AUTO,
               mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION)
ARDUPILOT_AUTO = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mavlink.COPTER_MODE_AUTO, 0)


@dataclass(frozen=True)
class Setpoint:
    """A target in the vehicle's local NED frame (metres, m/s, radians), and why it was sent.

    With `feed_forward` it is a position and the velocity to fly through it (the speed profile's), else
    a position only; `yaw_rad` None leaves the heading to the autopilot."""

    north_m: float
    east_m: float
    down_m: float
    tag_ms: int  # time_boot_ms of the LOCAL_POSITION_NED it answers
    mode: str  # APF, A*, HOLD, READY
    vn_m_s: float = 0.0
    ve_m_s: float = 0.0
    feed_forward: bool = False
    yaw_rad: float | None = None
    vd_m_s: float = 0.0  # down positive (NED): a climb is negative

    def held(self) -> Setpoint:
        """The same target as a position-only hold (what a resend without news must be)."""
        if not self.feed_forward and self.vn_m_s == 0.0 and self.ve_m_s == 0.0 and self.vd_m_s == 0.0:
            return self
        return dataclasses.replace(self, vn_m_s=0.0, ve_m_s=0.0, vd_m_s=0.0, feed_forward=False)

    @property
    def type_mask(self) -> int:
        mask = TYPE_MASK_POSITION_VELOCITY if self.feed_forward else TYPE_MASK_POSITION
        return mask & ~mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE if self.yaw_rad is not None else mask

    def fields(self) -> dict[str, float | int]:
        """The fields of SET_POSITION_TARGET_LOCAL_NED (targets are filled in by the link)."""
        return {"time_boot_ms": self.tag_ms & 0xFFFFFFFF, "coordinate_frame": mavlink.MAV_FRAME_LOCAL_NED,
                "type_mask": self.type_mask, "x": self.north_m, "y": self.east_m, "z": self.down_m,
                "vx": self.vn_m_s, "vy": self.ve_m_s, "vz": self.vd_m_s, "afx": 0.0, "afy": 0.0, "afz": 0.0,
                "yaw": 0.0 if self.yaw_rad is None else self.yaw_rad, "yaw_rate": 0.0}

    def close_to(self, msg, tolerance_m: float) -> bool:
        """Whether a logged SET_POSITION_TARGET_LOCAL_NED carries this target (float32 on the wire)."""
        return (abs(self.north_m - msg.x) <= tolerance_m and abs(self.east_m - msg.y) <= tolerance_m
                and abs(self.down_m - msg.z) <= tolerance_m and abs(self.vn_m_s - msg.vx) <= tolerance_m
                and abs(self.ve_m_s - msg.vy) <= tolerance_m and abs(self.vd_m_s - msg.vz) <= tolerance_m
                and self.type_mask == msg.type_mask)


def is_armed(heartbeat) -> bool:
    return bool(heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def is_offboard_mode(heartbeat) -> bool:
    """PX4 OFFBOARD or ArduPilot GUIDED: the modes in which external position targets fly the vehicle."""
    if heartbeat.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return (heartbeat.custom_mode >> 16) & 0xFF == mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD
    return heartbeat.custom_mode == mavlink.COPTER_MODE_GUIDED


def is_mission_mode(heartbeat) -> bool:
    """PX4 AUTO.MISSION or ArduPilot AUTO: the autopilot flies its own mission."""
    if heartbeat.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        main, sub = (heartbeat.custom_mode >> 16) & 0xFF, (heartbeat.custom_mode >> 24) & 0xFF
        return main == mavutil.PX4_CUSTOM_MAIN_MODE_AUTO and sub == mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION
    return heartbeat.custom_mode == mavlink.COPTER_MODE_AUTO


def mode_params(heartbeat) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE's params 1-3 that ask for the mode this heartbeat shows: PX4's main and sub mode
    (custom_mode's bytes 2 and 3), ArduPilot's mode number (custom_mode itself)."""
    custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if heartbeat.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return custom, (heartbeat.custom_mode >> 16) & 0xFF, (heartbeat.custom_mode >> 24) & 0xFF
    return custom, heartbeat.custom_mode, 0


def mode_name(heartbeat) -> str:
    return mavutil.mode_string_v10(heartbeat)


def autopilot_name(autopilot: int) -> str:
    return {mavlink.MAV_AUTOPILOT_PX4: "PX4", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot"}.get(
        autopilot, f"MAV_AUTOPILOT {autopilot}")


def is_horizontal_rangefinder(msg) -> bool:
    """MAV_SENSOR_ROTATION_NONE .. YAW_315: 45-degree steps in the horizontal plane. A downward one (PX4 SIH
    streams one, orientation 25) is no obstacle reading and must not let the vehicle take off blind."""
    return int(msg.orientation) <= mavlink.MAV_SENSOR_ROTATION_YAW_315


def valid_position(msg) -> bool:
    """LOCAL_POSITION_NED with finite coordinates within MAX_LOCAL_M of the origin, and a finite velocity."""
    return (all(math.isfinite(v) and abs(v) <= MAX_LOCAL_M for v in (msg.x, msg.y, msg.z))
            and all(math.isfinite(v) and abs(v) <= MAX_SPEED_M_S for v in (msg.vx, msg.vy, msg.vz)))


def valid_yaw(msg) -> bool:
    return math.isfinite(msg.yaw) and abs(msg.yaw) <= 4 * math.pi


def scan_from_obstacle_distance(msg) -> RangeScan | None:
    """OBSTACLE_DISTANCE as a scan (per the MAVLink rules: UINT16_MAX unknown, max_distance + 1 free), or
    None when the message itself is unusable (no increment, min >= max, a non-finite angle)."""
    if not (math.isfinite(msg.increment_f) and math.isfinite(msg.angle_offset)):
        return None
    if msg.max_distance == 0 or msg.min_distance >= msg.max_distance:
        return None
    try:
        return RangeScan.from_obstacle_distance(list(msg.distances), msg.increment, msg.min_distance,
                                                msg.max_distance, msg.increment_f, msg.angle_offset)
    except ValueError:
        return None


def scan_from_distance_sensor(msg) -> RangeScan | None:
    """One horizontal rangefinder (DISTANCE_SENSOR) as a 72-sector scan with only its own sector known."""
    if not is_horizontal_rangefinder(msg) or msg.max_distance == 0 or msg.min_distance >= msg.max_distance:
        return None
    sectors = [math.nan] * 72
    d = msg.current_distance
    sectors[int(msg.orientation) * 9] = math.inf if d >= msg.max_distance else d / 100.0
    return RangeScan(tuple(sectors), math.radians(5.0), msg.max_distance / 100.0, msg.min_distance / 100.0)


def scan_in_body_frame(msg) -> bool:
    """OBSTACLE_DISTANCE in MAV_FRAME_LOCAL_NED has bearings from north; every other frame turns with yaw."""
    return msg.get_type() != "OBSTACLE_DISTANCE" or msg.frame != mavlink.MAV_FRAME_LOCAL_NED
