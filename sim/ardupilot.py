"""The ArduPilot (Copter) flavour: ArduPilot mode numbers, parameters and stream policy.

Streams only HEARTBEAT until asked (REQUEST_DATA_STREAM or SET_MESSAGE_INTERVAL); refuses to
arm ("PreArm: ...") until its start-up delay has passed; takes off only in GUIDED and stays in
GUIDED afterwards; flies the held mission in AUTO (3: sim/auto_mission.py), which it will not arm in, and
which starts on the ground only after MAV_CMD_MISSION_START (auto_armed, as without RC throttle); disarms
when armed without a take-off for DISARM_DELAY seconds. Position
targets are offsets from the EKF origin (the spawn point). No setpoint-loss failsafe
(FS_GCS_ENABLE is 0 by default on ArduPilot), but velocity targets time out (GUID_TIMEOUT).
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.world.mission import Mission

from . import position_control as pc
from .auto_mission import AP_REACHED_DO, AutoPolicy
from .flavour import AutopilotState, DeviceAnswer, Flavour, default_ceiling_m
from .params import INT8, INT16, ParamDef, ParamTable
from .position_control import ArduPilotControl
from .vehicle import AirframeLimits

MODES = {"stabilize": 0, "acro": 1, "alt_hold": 2, "auto": 3, "guided": 4, "loiter": 5, "rtl": 6,
         "circle": 7, "land": 9, "poshold": 16, "brake": 17, "smart_rtl": 21}
HOLD_MODES = ("loiter", "brake", "poshold", "alt_hold", "stabilize")
# FENCE_ACTION values (Copter): 0 report only, 1 RTL or land, 2 always land, 3 SmartRTL or RTL or land,
# 4 brake or land, 5 SmartRTL or land
FENCE_ACTION = {0: None, 1: "rtl", 2: "land", 3: "rtl", 4: "hold", 5: "rtl"}

M = mavlink
MOTOR_OUTPUTS = 4  # a quad's SERVO1-4_FUNCTION are its motors (33-36): DO_SET_SERVO may not move them
SERVO_OUTPUTS = 16
RELAYS = 6  # AP_Relay's instances
# REQUEST_DATA_STREAM groups, as ArduPilot's SRn_* groups (only the messages the sim has).
# OBSTACLE_DISTANCE is the sim's range sensor; it rides in EXTRA3 with ArduPilot's
# DISTANCE_SENSOR, or can be asked for alone with SET_MESSAGE_INTERVAL 330.
GROUPS = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: [M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                                        M.MAVLINK_MSG_ID_MISSION_CURRENT],
    M.MAV_DATA_STREAM_POSITION: [M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED],
    M.MAV_DATA_STREAM_EXTRA1: [M.MAVLINK_MSG_ID_ATTITUDE],
    M.MAV_DATA_STREAM_EXTRA2: [M.MAVLINK_MSG_ID_VFR_HUD],
    M.MAV_DATA_STREAM_EXTRA3: [M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE],
}


class ArduPilot(Flavour):
    name = "ardupilot"
    autopilot_type = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    bytewise_params = False
    home = (-35.363261, 149.165230, 584.0)  # ArduPilot SITL's default home (CMAC)
    arm_delay_s = 5.0  # SITL needs ~40 s; a few seconds keep the same refusal without the wait
    boot_mode = "stabilize"
    ground_modes = frozenset(MODES)  # any mode can be selected on the ground
    mode_event = {"guided": "offboard", "land": "land", "rtl": "rtl", "smart_rtl": "rtl", "auto": "auto",
                  **{m: "hold" for m in HOLD_MODES}}
    mission_mode = "auto"
    transitions = {(AutopilotState.TAKEOFF, "reached"): AutopilotState.OFFBOARD}  # the take-off ends in GUIDED
    takeoff_modes = frozenset({"guided"})
    position_before_ready = False
    base_mode = 0x59  # CUSTOM_MODE_ENABLED | GUIDED | STABILIZE | MANUAL_INPUT, as ArduCopter sends
    capabilities = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
    flight_sw_version = 0x040500FF  # 4.5.0 official
    unarmable_modes = frozenset({"land", "rtl", "smart_rtl", "auto", "circle"})
    controller_params = frozenset({"WPNAV_SPEED", "WPNAV_ACCEL", "PSC_JERK_XY", "PSC_POSXY_P", "PSC_VELXY_P",
                                   "PSC_VELXY_I", "PSC_VELXY_D", "ANGLE_MAX", "ATC_SLEW_YAW", "ATC_ACCEL_Y_MAX",
                                   "WP_YAW_BEHAVIOR"})

    def params(self, mission: Mission) -> list[ParamDef]:
        v, z = mission.vehicle, mission.vertical_limits("ardupilot")
        return [
            ParamDef("WPNAV_SPEED", v.max_speed * 100, min=10, max=3000, unit="cm/s",
                     description="horizontal speed limit (default: the mission's vehicle.max_speed)"),
            ParamDef("WPNAV_ACCEL", v.max_acceleration * 100, min=10, max=3000, unit="cm/s/s",
                     description="acceleration limit (default: the mission's vehicle.max_acceleration)"),
            ParamDef("WPNAV_SPEED_UP", z.up_m_s * 100, min=10, max=1000, unit="cm/s",
                     description="climb rate limit (ArduCopter's 250 cm/s, at most the mission's "
                     "vehicle.max_climb_rate)"),
            ParamDef("WPNAV_SPEED_DN", z.down_m_s * 100, min=10, max=500, unit="cm/s",
                     description="descent rate limit (ArduCopter's 150 cm/s, at most the mission's "
                     "vehicle.max_climb_rate)"),
            ParamDef("WPNAV_ACCEL_Z", z.accel_up_m_s2 * 100, min=50, max=500, unit="cm/s/s",
                     description="vertical acceleration limit (ArduCopter's default)"),
            # GUIDED position control (AC_PosControl), ArduCopter's defaults; see sim/position_control.py.
            ParamDef("PSC_POSXY_P", 1.0, min=0.5, max=2.0, unit="1/s", description="horizontal position gain"),
            ParamDef("PSC_VELXY_P", 2.0, min=0.1, max=6.0, unit="1/s", description="horizontal velocity P gain"),
            ParamDef("PSC_VELXY_I", 1.0, min=0.02, max=1.0, unit="1/s^2", description="horizontal velocity I gain"),
            ParamDef("PSC_VELXY_D", 0.25, min=0.0, max=1.0, unit="s", description="horizontal velocity D gain"),
            ParamDef("PSC_JERK_XY", 5.0, min=1.0, max=20.0, unit="m/s^3", description="horizontal jerk limit"),
            ParamDef("ANGLE_MAX", 3000, INT16, 1000, 8000, "cdeg", "lean angle limit"),
            ParamDef("ATC_SLEW_YAW", 6000, min=500, max=18000, unit="cdeg/s",
                     description="yaw slew limit of a heading command (the nose along the path)"),
            ParamDef("ATC_ACCEL_Y_MAX", 27000, min=0, max=72000, unit="cdeg/s/s", description="yaw acceleration limit"),
            ParamDef("WP_YAW_BEHAVIOR", 2, INT8, 0, 3, description="yaw when a target ignores it: 0 hold, "
                     "1-3 face along the path (GUIDED: the desired velocity)"),
            # AUTO (sim/auto_mission.py): ArduCopter's defaults (AC_WPNav.cpp, AP_Mission.cpp)
            ParamDef("WPNAV_RADIUS", 200, min=5, max=1000, unit="cm", description="AUTO waypoint radius (3-D)"),
            ParamDef("MIS_RESTART", 0, INT8, 0, 1, description="AUTO re-entered: 0 resumes the mission, 1 restarts it"),
            ParamDef("MIS_OPTIONS", 0, INT16, 0, 255, description="bit 2 (4): a NAV_LAND then a NAV_TAKEOFF stays "
                     "armed and takes off again (else it disarms on touchdown)"),
            ParamDef("LAND_SPEED", 50, INT16, 30, 200, "cm/s", "final descent rate"),
            ParamDef("DISARM_DELAY", 10, INT16, 0, 127, "s", "disarm when armed on the ground this long (0: never)"),
            ParamDef("GUID_TIMEOUT", 3.0, min=0.1, max=5.0, unit="s", description="GUIDED velocity targets time out"),
            ParamDef("FENCE_ENABLE", 1, INT8, 0, 1, description="geofence on (ArduPilot's default is 0; the sim "
                     "fences the mission's world)"),
            ParamDef("FENCE_ACTION", 1, INT8, 0, 5, description="geofence breach action: 0 report, 1 RTL (ArduPilot's "
                     "default), 2 land, 3 SmartRTL, 4 brake, 5 SmartRTL or land"),
            ParamDef("FENCE_ALT_MAX", default_ceiling_m(mission), min=10.0, max=1000.0, unit="m",
                     description="geofence ceiling above home (ArduPilot's default 100 m; higher for a mission "
                     "flown higher)"),
            ParamDef("GRIP_ENABLE", 0, INT8, 0, 1, description="a gripper is fitted: DO_GRIPPER is done (ArduPilot's "
                     "default 0: DO_GRIPPER FAILED)"),
            ParamDef("CHUTE_ENABLED", 0, INT8, 0, 1, description="the parachute is armed: a DO_PARACHUTE release "
                     "fires it (0: accepted, \"Parachute: Not enabled\")"),
            ParamDef("CAM1_TYPE", 0, INT8, 0, 7, description="a camera backend: the camera commands are done "
                     "(ArduPilot's default 0: FAILED)"),
            ParamDef("MNT1_TYPE", 0, INT8, 0, 9, description="a mount backend: DO_MOUNT_CONTROL is done "
                     "(ArduPilot's default 0: FAILED)"),
        ]

    def custom_mode(self, mode: str) -> int:
        return MODES[mode]

    def decode_mode(self, base_mode: float, custom: float, sub: float) -> str | None:
        for name, number in MODES.items():
            if number == int(custom):
                return name
        return None

    def mode_names(self) -> list[str]:
        return list(MODES)

    def auto_mode(self, phase: AutopilotState, mode: str) -> str:
        if phase in (AutopilotState.TAKEOFF, AutopilotState.OFFBOARD):
            return "guided"
        if phase == AutopilotState.AUTO or (phase == AutopilotState.LANDED and mode == "auto"):
            return "auto"  # a landing inside AUTO stays in AUTO
        if phase in (AutopilotState.LAND, AutopilotState.LANDED):
            return "land"
        if phase == AutopilotState.RTL:
            return "rtl"
        if phase == AutopilotState.HOLD:
            return mode if mode in HOLD_MODES else "loiter"
        return mode  # on the ground ArduPilot keeps the selected mode

    def auto_policy(self, p: ParamTable) -> AutoPolicy:
        return AutoPolicy(first_seq=1, acceptance_m=p["WPNAV_RADIUS"] / 100, item_radius=False,
                          vertical_acceptance_m=None, cruise_m_s=p["WPNAV_SPEED"] / 100,
                          land_speed_m_s=p["LAND_SPEED"] / 100, takeoff_lat_lon=False, zero_is_here=True,
                          whole_seconds=True, reached_do=AP_REACHED_DO, current_shows_do=False, rtl_in_auto=True,
                          restart_on_entry=bool(p["MIS_RESTART"]), jump_forever=True, speed_kept_on_entry=False,
                          takeoff_after_land=bool(int(p["MIS_OPTIONS"]) & 4))

    def limits(self, p: ParamTable) -> AirframeLimits:
        return AirframeLimits(p["WPNAV_SPEED"] / 100, p["WPNAV_ACCEL"] / 100, p["WPNAV_SPEED_UP"] / 100,
                              max_descent_m_s=p["WPNAV_SPEED_DN"] / 100, max_accel_up_m_s2=p["WPNAV_ACCEL_Z"] / 100,
                              max_accel_down_m_s2=p["WPNAV_ACCEL_Z"] / 100)

    def controller(self, p: ParamTable) -> ArduPilotControl:
        # AC_AttitudeControl::input_thrust_vector_heading_rad: the heading rate is held to ATC_SLEW_YAW
        yaw_free_rate = math.radians(p["ATC_SLEW_YAW"] / 100) if p["WP_YAW_BEHAVIOR"] else 0.0
        return ArduPilotControl(speed_m_s=p["WPNAV_SPEED"] / 100, accel_m_s2=p["WPNAV_ACCEL"] / 100,
                                jerk_m_s3=p["PSC_JERK_XY"], pos_p=p["PSC_POSXY_P"], vel_p=p["PSC_VELXY_P"],
                                vel_i=p["PSC_VELXY_I"], vel_d=p["PSC_VELXY_D"],
                                angle_max_rad=math.radians(p["ANGLE_MAX"] / 100), tau_s=pc.AP_TAU_S,
                                drag_per_s=pc.AP_DRAG_PER_S, yaw_p=pc.AP_YAW_P,
                                yaw_accel_rad_s2=math.radians(p["ATC_ACCEL_Y_MAX"] / 100),
                                yaw_rate_max_rad_s=yaw_free_rate)

    def land_speed_m_s(self, p: ParamTable) -> float:
        return p["LAND_SPEED"] / 100

    def takeoff_altitude_m(self, p: ParamTable, param7: float, home_alt_m: float) -> float:
        return param7 if math.isfinite(param7) else math.nan  # relative to home

    def preflight_disarm_s(self, p: ParamTable) -> float:
        return p["DISARM_DELAY"] if p["DISARM_DELAY"] > 0 else math.inf

    def land_disarm_s(self, p: ParamTable) -> float:
        return 1.0  # LAND disarms as soon as the land detector is sure

    def velocity_timeout_s(self, p: ParamTable) -> float | None:
        return p["GUID_TIMEOUT"]

    def fence_enabled(self, p: ParamTable) -> bool:
        return bool(p["FENCE_ENABLE"])

    def fence_action(self, p: ParamTable) -> str | None:
        return FENCE_ACTION[int(p["FENCE_ACTION"])]

    def fence_ceiling_m(self, p: ParamTable) -> float:
        return p["FENCE_ALT_MAX"]

    def device_answer(self, command: int, p: list[float], params: ParamTable) -> DeviceAnswer | None:
        """ArduCopter's answers (AP:libraries/GCS_MAVLink/GCS_Common.cpp handle_command_int_packet and
        AP:ArduCopter/GCS_Mavlink.cpp):
        - DO_GRIPPER: FAILED unless GRIP_ENABLE, or for an action (param2) other than 0 release / 1 grab;
        - DO_SET_SERVO / DO_REPEAT_SERVO (handle_servorelay_message, AP_ServoRelayEvents): FAILED for an output
          that is a motor or does not exist ("ServoRelayEvent: Channel N is already in use"), else ACCEPTED;
          DO_SET_RELAY / DO_REPEAT_RELAY: ACCEPTED for one of the RELAYS;
        - DO_PARACHUTE (handle_MAV_CMD_DO_PARACHUTE): ACCEPTED for 0 disable, 1 enable, 2 release (a release
          without CHUTE_ENABLED only says "Parachute: Not enabled", parachute_manual_release), else FAILED;
        - DO_AUX_FUNCTION (handle_command_do_aux_function): DENIED for a switch position (param2) above 2;
        - the camera's (handle_command_camera) and the mount's (handle_command_mount): FAILED without a backend
          (CAM1_TYPE, MNT1_TYPE 0)."""
        ok, failed = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_FAILED
        if command == M.MAV_CMD_DO_GRIPPER:
            return DeviceAnswer(ok if params["GRIP_ENABLE"] and round(p[1]) in (0, 1) else failed)
        if command in (M.MAV_CMD_DO_SET_SERVO, M.MAV_CMD_DO_REPEAT_SERVO):
            channel = round(p[0])
            if MOTOR_OUTPUTS < channel <= SERVO_OUTPUTS:
                return DeviceAnswer(ok)
            return DeviceAnswer(failed, f"ServoRelayEvent: Channel {channel} is already in use")
        if command in (M.MAV_CMD_DO_SET_RELAY, M.MAV_CMD_DO_REPEAT_RELAY):
            return DeviceAnswer(ok if 0 <= round(p[0]) < RELAYS else failed)
        if command == M.MAV_CMD_DO_PARACHUTE:
            action = round(p[0])
            if action not in (0, 1, 2):
                return DeviceAnswer(failed)
            return DeviceAnswer(ok, "Parachute: Not enabled" if action == 2 and not params["CHUTE_ENABLED"] else None)
        if command == M.MAV_CMD_DO_AUX_FUNCTION:
            return DeviceAnswer(M.MAV_RESULT_DENIED if p[1] > 2 else ok)
        if command in (M.MAV_CMD_DO_DIGICAM_CONTROL, M.MAV_CMD_DO_DIGICAM_CONFIGURE, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
                       M.MAV_CMD_IMAGE_START_CAPTURE, M.MAV_CMD_IMAGE_STOP_CAPTURE):
            return DeviceAnswer(ok if params["CAM1_TYPE"] else failed)
        if command in (M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_CMD_DO_MOUNT_CONFIGURE):
            return DeviceAnswer(ok if params["MNT1_TYPE"] else failed)
        return None

    def default_streams(self, mission: Mission) -> dict[int, float]:
        return {M.MAVLINK_MSG_ID_HEARTBEAT: 1.0}

    def stream_group(self, stream_id: int) -> list[int]:
        if stream_id == M.MAV_DATA_STREAM_ALL:
            return [i for ids in GROUPS.values() for i in ids]
        return GROUPS.get(stream_id, [])
