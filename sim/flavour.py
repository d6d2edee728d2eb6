"""What a flavour (PX4, ArduPilot) supplies to the one autopilot state machine in autopilot.py.

A flavour is data and small policies: mode numbers, the parameter table, which messages stream
unasked, home, arming delays and failsafe choices. It has no state machine of its own; where
it differs in a transition it overrides one row of the table (`transitions`).
"""

from __future__ import annotations

from enum import StrEnum
from typing import NamedTuple

from companion.world.mission import Mission

from .auto_mission import AutoPolicy
from .params import ParamDef, ParamTable
from .position_control import ArduPilotControl, PX4Control
from .vehicle import AirframeLimits


def default_ceiling_m(mission: Mission) -> float:
    """The geofence ceiling both flavours default to: ArduPilot's FENCE_ALT_MAX of 100 m, or higher for a
    mission that flies higher (its highest altitude, the take-off's or a waypoint's, + 50 m)."""
    highest = max([mission.altitude, *(mission.altitudes or [])])
    return max(100.0, highest + 50.0)


class AutopilotState(StrEnum):
    DISARMED = "disarmed"
    ARMED = "armed"  # on the ground, motors spinning, waiting for a take-off
    TAKEOFF = "takeoff"
    HOLD = "hold"
    OFFBOARD = "offboard"  # PX4 OFFBOARD, ArduPilot GUIDED: external position/velocity targets
    AUTO = "auto"  # PX4 Mission, ArduPilot AUTO: the held mission flown by sim/auto_mission.py
    LAND = "land"
    RTL = "rtl"
    LANDED = "landed"  # touched down, armed, until the auto-disarm


class DeviceAnswer(NamedTuple):
    """How an autopilot answers a device command (a gripper, servo, relay, camera, mount, parachute) sent as
    COMMAND_LONG: its MAV_RESULT (None: no COMMAND_ACK at all, the module that would answer is not running), and
    what it says of it (a STATUSTEXT, None: nothing)."""

    result: int | None
    text: str | None = None


class Flavour:
    name = "base"
    autopilot_type = 0  # MAV_AUTOPILOT_*
    bytewise_params = False
    home = (0.0, 0.0, 0.0)  # lat deg, lon deg, alt m AMSL of the spawn point
    arm_delay_s = 0.0  # sim time after boot before arming is allowed (the EKF settling)
    boot_mode = "hold"
    ground_modes: frozenset[str] = frozenset()  # modes that can be selected on the ground
    mode_event: dict[str, str] = {}  # mode name -> state machine event when airborne
    transitions: dict[tuple[AutopilotState, str], AutopilotState] = {}  # rows that override the shared table
    offboard_needs_setpoints = False  # PX4: OFFBOARD refused unless setpoints are streaming
    # PX4: a disarm goes back to the last of these modes a mode command selected (None: the mode stays as the
    # phase has it). PX4's UserModeIntention::onDisarm restores the last mode the user chose that does not
    # prevent arming (Land and Return do), take-off excepted: after an offboard flight ended by a land
    # command, that is OFFBOARD, in which PX4 will not arm again without setpoints streaming
    disarm_returns_to: frozenset[str] | None = None
    takeoff_modes: frozenset[str] | None = None  # modes that accept NAV_TAKEOFF (None: any)
    position_before_ready = True  # ArduPilot: no position until the EKF has its origin
    base_mode = 1  # HEARTBEAT.base_mode bits besides SAFETY_ARMED
    capabilities = 0  # AUTOPILOT_VERSION.capabilities
    flight_sw_version = 0  # AUTOPILOT_VERSION: major << 24 | minor << 16 | patch << 8 | type
    controller_params: frozenset[str] = frozenset()  # a PARAM_SET of one of these rebuilds the controller
    setpoint_mask_per_axis = False  # PX4: each type_mask bit ignores one axis; ArduPilot: one bit, the group
    nan_is_unset = False  # PX4: a NaN in a setpoint field is "not set"; ArduPilot: an invalid target
    mission_mode: str | None = None  # the mode that flies the held mission (PX4 "mission", ArduPilot "auto")

    def params(self, mission: Mission) -> list[ParamDef]:
        raise NotImplementedError

    def custom_mode(self, mode: str) -> int:
        raise NotImplementedError

    def decode_mode(self, base_mode: float, custom: float, sub: float) -> str | None:
        raise NotImplementedError

    def mode_names(self) -> list[str]:
        raise NotImplementedError

    def auto_mode(self, phase: AutopilotState, mode: str) -> str:
        """The mode a phase shows when the autopilot enters it by itself (take-off done, landed)."""
        raise NotImplementedError

    def limits(self, p: ParamTable) -> AirframeLimits:
        raise NotImplementedError

    def auto_policy(self, p: ParamTable) -> AutoPolicy:
        """How this autopilot flies its mission in mission_mode (sim/auto_mission.py)."""
        raise NotImplementedError

    def controller(self, p: ParamTable) -> PX4Control | ArduPilotControl | None:
        """The vehicle's horizontal position controller for this autopilot (None: the sim's simple one)."""
        return None

    def land_speed_m_s(self, p: ParamTable) -> float:
        raise NotImplementedError

    def takeoff_altitude_m(self, p: ParamTable, param7: float, home_alt_m: float) -> float:
        raise NotImplementedError

    def preflight_disarm_s(self, p: ParamTable) -> float:
        """Armed on the ground without a take-off for this long: disarm (inf: never)."""
        raise NotImplementedError

    def land_disarm_s(self, p: ParamTable) -> float:
        """Touched down for this long: disarm."""
        raise NotImplementedError

    def offboard_loss(self, p: ParamTable) -> tuple[float, str] | None:
        """(timeout s, event) when setpoints stop in OFFBOARD; None: no such failsafe."""
        return None

    def fence_enabled(self, p: ParamTable) -> bool:
        return True

    def fence_action(self, p: ParamTable) -> str | None:
        """The state machine event a geofence breach fires (None: a warning only)."""
        return "hold"

    def fence_ceiling_m(self, p: ParamTable) -> float:
        """The geofence's ceiling above home, m (inf: none)."""
        return float("inf")

    def velocity_timeout_s(self, p: ParamTable) -> float | None:
        """Velocity targets older than this are dropped (ArduPilot GUID_TIMEOUT); None: never."""
        return None

    def device_answer(self, command: int, p: list[float], params: ParamTable) -> DeviceAnswer | None:
        """The answer to device command `command` with params p (param1-7); None: not a device command of this
        autopilot's (the autopilot answers UNSUPPORTED, as to any command it does not know)."""
        return None

    def default_streams(self, mission: Mission) -> dict[int, float]:
        """Message id -> rate in Hz (simulated time) streamed without being asked."""
        raise NotImplementedError

    def stream_group(self, stream_id: int) -> list[int]:
        """REQUEST_DATA_STREAM: the message ids of one legacy stream group."""
        return []
