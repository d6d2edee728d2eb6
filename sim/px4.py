"""The PX4 flavour: PX4 custom modes, PX4 parameter names, PX4's unprompted streams.

Modes: custom_mode = main << 16 | sub << 24 (main: POSCTL 3, AUTO 4, OFFBOARD 6; AUTO sub:
TAKEOFF 2, LOITER 3 = Hold, MISSION 4, RTL 5, LAND 6). Mission flies the held mission (sim/auto_mission.py); it
can be chosen on the ground, and arming in it (or MAV_CMD_MISSION_START, which arms) takes off into it.
OFFBOARD needs a setpoint younger than COM_OF_LOSS_T, to enter it and to arm in it; losing them for that long
runs COM_OBL_RC_ACT.
A disarm goes back to the last mode chosen that allows arming (`Flavour.disarm_returns_to`).
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.world.mission import Mission

from . import position_control
from .auto_mission import AutoPolicy
from .flavour import AutopilotState, DeviceAnswer, Flavour, default_ceiling_m
from .params import INT32, ParamDef, ParamTable
from .position_control import PX4Control
from .vehicle import AirframeLimits

MODES = {  # name -> (main, sub)
    "manual": (1, 0), "altctl": (2, 0), "posctl": (3, 0), "ready": (4, 1), "takeoff": (4, 2),
    "hold": (4, 3), "mission": (4, 4), "rtl": (4, 5), "land": (4, 6), "offboard": (6, 0),
    "stabilized": (7, 0),
}
# COM_OBL_RC_ACT values: 0 Position, 1 Altitude, 2 Manual (all "hold" without RC), 3 RTL,
# 4 Land, 5 Hold, 6 Terminate, 7 Disarm.
OBL_ACTION = {0: "hold", 1: "hold", 2: "hold", 3: "rtl", 4: "land", 5: "hold", 6: "kill", 7: "kill"}
# GF_ACTION values: 0 None, 1 Warning, 2 Hold mode, 3 Return mode, 4 Terminate, 5 Land mode.
GF_ACTION = {0: None, 1: None, 2: "hold", 3: "rtl", 4: "kill", 5: "land"}
# The device commands Commander::handle_command (PX4:src/modules/commander/Commander.cpp) leaves to the module
# that does them ("handled by other parts of the system"), with the parameter that starts that module: it answers
# them when it runs, and no one answers when it does not. DO_GRIPPER: payload_deliverer (PD_GRIPPER_EN;
# PX4:src/modules/payload_deliverer/payload_deliverer.cpp answers ACCEPTED once released); the camera trigger's
# (TRIG_MODE > 0; PX4:src/drivers/camera_trigger/camera_trigger.cpp); the mount's (MNT_MODE_IN >= 0;
# PX4:src/modules/gimbal). DO_SET_ACTUATOR is in the same list, and the actuator outputs take it unanswered.
M = mavlink
MODULE_COMMANDS = {M.MAV_CMD_DO_GRIPPER: "PD_GRIPPER_EN", M.MAV_CMD_DO_DIGICAM_CONTROL: "TRIG_MODE",
                   M.MAV_CMD_DO_DIGICAM_CONFIGURE: "TRIG_MODE", M.MAV_CMD_DO_SET_CAM_TRIGG_DIST: "TRIG_MODE",
                   M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL: "TRIG_MODE", M.MAV_CMD_DO_TRIGGER_CONTROL: "TRIG_MODE",
                   M.MAV_CMD_DO_MOUNT_CONTROL: "MNT_MODE_IN", M.MAV_CMD_DO_MOUNT_CONFIGURE: "MNT_MODE_IN",
                   M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW: "MNT_MODE_IN", M.MAV_CMD_DO_SET_ACTUATOR: None}
MODULE_OFF = {"PD_GRIPPER_EN": 0, "TRIG_MODE": 0, "MNT_MODE_IN": -1}  # the value with which the module is not started



class PX4(Flavour):
    name = "px4"
    autopilot_type = mavlink.MAV_AUTOPILOT_PX4
    bytewise_params = True
    home = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)
    arm_delay_s = 2.0  # PX4 SITL is armable ~5 s after boot; shorter here, the sim has no EKF
    boot_mode = "hold"
    ground_modes = frozenset({"hold", "mission"})  # Mission is chosen on the ground; arming in it takes off
    mode_event = {"hold": "hold", "takeoff": "takeoff", "land": "land", "rtl": "rtl", "offboard": "offboard",
                  "mission": "auto"}
    mission_mode = "mission"
    offboard_needs_setpoints = True
    disarm_returns_to = frozenset({"hold", "offboard", "mission"})
    base_mode = 0x1D  # CUSTOM_MODE_ENABLED | AUTO | GUIDED | STABILIZE, as PX4 sends
    capabilities = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
    flight_sw_version = 0x010F00FF  # 1.15.0 official
    setpoint_mask_per_axis = True
    nan_is_unset = True
    controller_params = frozenset({"MPC_XY_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC",
                                   "MPC_XY_VEL_MAX", "MPC_TILTMAX_AIR"})

    def params(self, mission: Mission) -> list[ParamDef]:
        v, z = mission.vehicle, mission.vertical_limits("px4")
        return [
            ParamDef("COM_OF_LOSS_T", 1.0, min=0.0, max=60.0, unit="s",
                     description="offboard setpoints older than this: offboard lost"),
            ParamDef("COM_OBL_RC_ACT", 0, INT32, 0, 7, description="offboard loss action: 0-2,5 hold, 3 RTL, "
                     "4 land, 6-7 disarm"),
            ParamDef("COM_DISARM_LAND", 2.0, min=-1.0, max=20.0, unit="s", description="disarm after landing"),
            ParamDef("COM_DISARM_PRFLT", 10.0, min=-1.0, max=20.0, unit="s",
                     description="disarm when armed without take-off (<=0: never)"),
            ParamDef("MIS_TAKEOFF_ALT", 2.5, min=0.0, max=500.0, unit="m", description="take-off altitude (and a "
                     "mission take-off's least altitude)"),
            # Mission mode (sim/auto_mission.py): PX4's multicopter defaults (rc.mc_defaults, navigator_params.c)
            ParamDef("NAV_ACC_RAD", 2.0, min=0.05, max=200.0, unit="m",
                     description="mission waypoint acceptance radius, horizontal (a waypoint's param2 > 0 overrides)"),
            ParamDef("NAV_MC_ALT_RAD", 0.8, min=0.05, max=200.0, unit="m",
                     description="mission waypoint acceptance, vertical"),
            ParamDef("MPC_XY_CRUISE", v.max_speed, min=3.0, max=20.0, unit="m/s",
                     description="mission leg speed (default: the mission's vehicle.max_speed); DO_CHANGE_SPEED "
                     "overrides it"),
            ParamDef("MPC_XY_VEL_MAX", v.max_speed, min=0.0, max=30.0, unit="m/s",
                     description="horizontal speed limit (default: the mission's vehicle.max_speed)"),
            ParamDef("MPC_ACC_HOR_MAX", v.max_acceleration, min=0.1, max=30.0, unit="m/s^2",
                     description="the acceleration limit of the sim's plain vehicle (default: the mission's "
                     "vehicle.max_acceleration); OFFBOARD's horizontal one is the tilt, MPC_TILTMAX_AIR"),
            # Offboard position control (PositionControl.cpp), PX4's defaults; see sim/position_control.py.
            ParamDef("MPC_XY_P", 0.95, min=0.0, max=2.0, unit="1/s", description="horizontal position gain"),
            ParamDef("MPC_XY_VEL_P_ACC", 1.8, min=1.2, max=5.0, unit="m/s^2/(m/s)",
                     description="horizontal velocity P gain"),
            ParamDef("MPC_XY_VEL_I_ACC", 0.4, min=0.0, max=60.0, unit="1/s^2",
                     description="horizontal velocity I gain"),
            ParamDef("MPC_XY_VEL_D_ACC", 0.2, min=0.1, max=2.0, unit="s", description="horizontal velocity D gain"),
            ParamDef("MPC_TILTMAX_AIR", 45.0, min=20.0, max=89.0, unit="deg",
                     description="tilt limit in flight: offboard's only horizontal acceleration limit"),
            ParamDef("MPC_Z_VEL_MAX_UP", z.up_m_s, min=0.1, max=10.0, unit="m/s",
                     description="climb rate limit (PX4's 3 m/s, at most the mission's vehicle.max_climb_rate)"),
            ParamDef("MPC_Z_VEL_MAX_DN", z.down_m_s, min=0.1, max=10.0, unit="m/s",
                     description="descent rate limit (PX4's 1.5 m/s, at most the mission's vehicle.max_climb_rate)"),
            ParamDef("MPC_ACC_UP_MAX", z.accel_up_m_s2, min=0.1, max=15.0, unit="m/s^2",
                     description="upward acceleration limit (PX4's default)"),
            ParamDef("MPC_ACC_DOWN_MAX", z.accel_down_m_s2, min=0.1, max=15.0, unit="m/s^2",
                     description="downward acceleration limit (PX4's default)"),
            ParamDef("MPC_LAND_SPEED", 0.7, min=0.1, max=5.0, unit="m/s", description="landing descent rate"),
            ParamDef("SYS_FAILURE_EN", 0, INT32, 0, 1, description="accept MAV_CMD_INJECT_FAILURE (PX4's default, "
                     "0: refused with MAV_RESULT_DENIED); see sim/faults.py Injected"),
            ParamDef("GF_ACTION", 2, INT32, 0, 5, description="geofence breach action: 0 none, 1 warning, 2 hold, "
                     "3 RTL, 4 terminate, 5 land (PX4's default, 2)"),
            ParamDef("GF_MAX_VER_DIST", default_ceiling_m(mission), min=0.0, max=10000.0, unit="m",
                     description="geofence ceiling above home, 0: none (PX4's default is 0; the sim fences the "
                     "mission)"),
            ParamDef("PD_GRIPPER_EN", 0, INT32, 0, 1, description="the payload deliverer runs and answers DO_GRIPPER "
                     "(PX4's default 0: DO_GRIPPER goes unanswered)"),
            ParamDef("TRIG_MODE", 0, INT32, 0, 4, description="the camera trigger runs and answers DO_DIGICAM_CONTROL "
                     "and DO_SET_CAM_TRIGG_* (PX4's default 0: unanswered)"),
            ParamDef("MNT_MODE_IN", -1, INT32, -1, 4, description="the gimbal input runs and answers "
                     "DO_MOUNT_CONTROL (PX4's default -1: unanswered)"),
        ]

    def custom_mode(self, mode: str) -> int:
        main, sub = MODES[mode]
        return main << 16 | sub << 24

    def decode_mode(self, base_mode: float, custom: float, sub: float) -> str | None:
        if not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        main = int(custom)
        for name, (m, s) in MODES.items():
            if m == main and (m != 4 or s == int(sub)):
                return name
        return None

    def mode_names(self) -> list[str]:
        return list(MODES)

    def auto_mode(self, phase: AutopilotState, mode: str) -> str:
        if phase in (AutopilotState.ARMED,) or (phase == AutopilotState.LANDED and mode == "mission"):
            return mode  # a mission's landing stays in Mission mode
        if phase == AutopilotState.AUTO:
            return "mission"
        return {AutopilotState.DISARMED: "hold", AutopilotState.LANDED: "land"}.get(phase, str(phase))

    def auto_policy(self, p: ParamTable) -> AutoPolicy:
        return AutoPolicy(first_seq=0, acceptance_m=p["NAV_ACC_RAD"], item_radius=True,
                          vertical_acceptance_m=p["NAV_MC_ALT_RAD"], cruise_m_s=p["MPC_XY_CRUISE"],
                          land_speed_m_s=p["MPC_LAND_SPEED"], takeoff_min_alt_m=p["MIS_TAKEOFF_ALT"],
                          finished_text="Mission finished, ", takeoff_after_land=True)

    def limits(self, p: ParamTable) -> AirframeLimits:
        return AirframeLimits(p["MPC_XY_VEL_MAX"], p["MPC_ACC_HOR_MAX"], p["MPC_Z_VEL_MAX_UP"],
                              max_descent_m_s=p["MPC_Z_VEL_MAX_DN"], max_accel_up_m_s2=p["MPC_ACC_UP_MAX"],
                              max_accel_down_m_s2=p["MPC_ACC_DOWN_MAX"])

    def controller(self, p: ParamTable) -> PX4Control:
        return PX4Control(xy_p=p["MPC_XY_P"], vel_p=p["MPC_XY_VEL_P_ACC"], vel_i=p["MPC_XY_VEL_I_ACC"],
                          vel_d=p["MPC_XY_VEL_D_ACC"], vel_max_m_s=p["MPC_XY_VEL_MAX"],
                          tilt_max_rad=math.radians(p["MPC_TILTMAX_AIR"]), tau_s=position_control.PX4_TAU_S,
                          drag_per_s=position_control.PX4_DRAG_PER_S)

    def land_speed_m_s(self, p: ParamTable) -> float:
        return p["MPC_LAND_SPEED"]

    def takeoff_altitude_m(self, p: ParamTable, param7: float, home_alt_m: float) -> float:
        # PX4: NAV_TAKEOFF param 7 is AMSL; NaN (what MAVSDK sends) means MIS_TAKEOFF_ALT.
        return p["MIS_TAKEOFF_ALT"] if not math.isfinite(param7) else param7 - home_alt_m

    def preflight_disarm_s(self, p: ParamTable) -> float:
        return p["COM_DISARM_PRFLT"] if p["COM_DISARM_PRFLT"] > 0 else math.inf

    def land_disarm_s(self, p: ParamTable) -> float:
        return p["COM_DISARM_LAND"] if p["COM_DISARM_LAND"] >= 0 else math.inf

    def offboard_loss(self, p: ParamTable) -> tuple[float, str] | None:
        return p["COM_OF_LOSS_T"], OBL_ACTION[int(p["COM_OBL_RC_ACT"])]

    def fence_action(self, p: ParamTable) -> str | None:
        return GF_ACTION[int(p["GF_ACTION"])]

    def fence_ceiling_m(self, p: ParamTable) -> float:
        return p["GF_MAX_VER_DIST"] if p["GF_MAX_VER_DIST"] > 0 else math.inf

    def device_answer(self, command: int, p: list[float], params: ParamTable) -> DeviceAnswer | None:
        """PX4: a module's command is answered ACCEPTED while its module runs and not at all otherwise
        (MODULE_COMMANDS); the rest (DO_SET_SERVO, DO_SET_RELAY, DO_REPEAT_*, DO_PARACHUTE, DO_AUX_FUNCTION,
        IMAGE_START_CAPTURE) fall to Commander's default, UNSUPPORTED."""
        if command not in MODULE_COMMANDS:
            return None
        param = MODULE_COMMANDS[command]
        if param is None or params[param] == MODULE_OFF[param]:
            return DeviceAnswer(None)
        return DeviceAnswer(mavlink.MAV_RESULT_ACCEPTED)

    def default_streams(self, mission: Mission) -> dict[int, float]:
        # PX4 streams all of these unasked. The rates are PX4's onboard-link rates, with
        # ATTITUDE and GLOBAL_POSITION_INT lowered from ~95/50 Hz to 30 Hz: at speedup 20 every
        # Hz here costs 20 messages a second of wall time, and no client of ours needs more.
        return {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: 30.0,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 30.0,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
            mavlink.MAVLINK_MSG_ID_ALTITUDE: 10.0,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: 10.0,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
            mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: mission.sensor.rate_hz,
        }
