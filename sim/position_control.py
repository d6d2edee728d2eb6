"""Per-flavour horizontal position control: how PX4 and ArduPilot turn a target into an acceleration.

Pure: `update(dt_s, state, target)` (the controller, at CONTROL_HZ) and `airframe.update(dt_s, accel, velocity)`
(the vehicle's response, every physics step) only, no I/O. Frame: local NED, metres, m/s, m/s^2, radians. The
vertical axis stays the sim's simple one (vehicle.py); these controllers shape the horizontal plane,
which is where the two autopilots differ in flight, and the yaw when the setpoint leaves it free.

Both end in the same airframe model: the vehicle cannot change its acceleration at once (it has to
tilt first), so the acceleration it gets follows the commanded one through a first-order lag,

    a' = (a_cmd - a) / tau,

less a linear air drag, a = a_tilt - k v, with tau and k fitted per flavour to the SITL tracks
(tools/calibrate_sitl.py, docs/calibration.md; class Airframe). The lag is what makes a stiff controller
overshoot a sharp turn; the drag is what its integrator has to hold against in cruise.

PX4 (offboard, src/modules/mc_pos_control/PositionControl/PositionControl.cpp): in OFFBOARD the
trajectory setpoint goes straight into PositionControl, with no flight task in between, so no
MPC_ACC_HOR or MPC_JERK_* shaping applies; only the tilt limit bounds the acceleration:

    v_sp = constrainXY(MPC_XY_P * (p_sp - p), v_ff, MPC_XY_VEL_MAX)   (position part first)
    a_sp = MPC_XY_VEL_P_ACC * (v_sp - v) + I - MPC_XY_VEL_D_ACC * dv/dt,  I' = MPC_XY_VEL_I_ACC * (v_sp - v)
    |a_sp| <= g * tan(MPC_TILTMAX_AIR), tracking anti-windup on I as PX4 does

A position-only target moving at 5 m/s is therefore followed at least 5 / MPC_XY_P = 5.3 m behind (more
while the integrator builds up against the drag); with the feed-forward the vehicle flies the target's
speed and overshoots a 90-degree corner by the distance it needs to turn its velocity with the lagged
acceleration (about 2 m at 5 m/s on the SIH quadrotor). The yaw is held when the setpoint
ignores it (PositionControl: a NaN yaw is the current yaw).

ArduPilot (GUIDED, ArduCopter/mode_guided.cpp pos_control_run / posvelaccel_control_run, AC_PosControl,
AP_Math/control.cpp): the target is not chased directly. A desired kinematic state (p_d, v_d, a_d)
is shaped toward it, jerk-limited (shape_pos_vel_accel_xy):

    v_t = limit(sqrt_controller(p_t - p_d, 0.5 j / a, 0.5 a), WPNAV_SPEED) + v_ff
    a_t = limit(sqrt_controller(v_t - v_d, j / a, j), WPNAV_ACCEL);   a_d moves toward a_t at most j per s
    (the limit with ArduPilot's corner rule: sideways at most WPNAV_ACCEL / sqrt(2) when mostly along v_t)

(j = PSC_JERK_XY, a = WPNAV_ACCEL), and the vehicle tracks that desired state with
PSC_POSXY_P and the PSC_VELXY PID plus the desired acceleration as feed-forward. A position + velocity
target is moved on by its velocity between messages, as ArduPilot does, until GUID_TIMEOUT without a new
one zeroes the velocity (sim/autopilot.py, as posvelaccel_control_run does): the target then stays where
it has moved to, and the vehicle stops there. With the yaw ignored GUIDED
uses the default auto-yaw (WP_YAW_BEHAVIOR 2, LOOK_AT_NEXT_WP), which is AC_PosControl's yaw: the
direction of the desired velocity once it exceeds 5 % of the speed limit (calculate_yaw_and_rate_yaw),
reached through the attitude controller's yaw shaping, modelled here as a square-root controller
(fitted gain) limited to ATC_ACCEL_Y_MAX and to the heading slew limit ATC_SLEW_YAW.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

Vec2 = tuple[float, float]
GRAVITY = 9.80665

# The controllers run at this rate, the airframe at the physics rate: PX4's mc_pos_control runs at the local
# position rate (~100 Hz); ArduPilot's at 400 Hz, which would cost the sim four times as much: at 100 Hz the
# calibration's tracks moved by at most 0.02 m RMS.
CONTROL_HZ = 100.0

# Fitted to the SITL tracks by tools/calibrate_sitl.py (docs/calibration.md); everything else is a parameter.
PX4_TAU_S = 0.3  # PX4 SIH quadrotor: acceleration lag, s
PX4_DRAG_PER_S = 1.0  # PX4 SIH quadrotor: linear drag, 1/s (SIH_KDV / SIH_MASS)
AP_TAU_S = 0.15  # ArduCopter SITL "+" frame: acceleration lag, s
AP_DRAG_PER_S = 0.5  # ArduCopter SITL: linear drag, 1/s
AP_YAW_P = 4.5  # 1/s, the attitude controller's yaw shaping gain, nose along the path


class State(Protocol):
    """What a controller reads of the vehicle (local NED, m, m/s, rad)."""

    north_m: float
    east_m: float
    vn: float
    ve: float
    yaw_rad: float


@dataclass(frozen=True)
class Target:
    """The horizontal part of a command: position (None: velocity only), velocity feed-forward, yaw."""

    position: Vec2 | None
    velocity: Vec2
    yaw_free: bool  # True: the setpoint ignores yaw
    max_speed_m_s: float | None = None  # DO_CHANGE_SPEED


@dataclass(frozen=True)
class Output:
    accel: Vec2  # the commanded acceleration, m/s^2 (what the airframe is asked for)
    yaw_rate_rad_s: float | None  # None: the vehicle's own yaw handling (hold, or the commanded yaw)


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt_s: float = 0.0) -> float:
    """ArduPilot's sqrt_controller (AP_Math/control.cpp): P near the target, sqrt(2 a d) further out.

    linear_dist = a / p^2; within it the output is p * error, beyond it
    sign(error) * sqrt(2 a (|error| - linear_dist / 2)) (same value and slope at the joint). With dt,
    the output never covers more than the error in one step (no chatter at the target)."""
    if second_ord_lim <= 0.0 or p == 0.0:
        out = error * p
    else:
        linear = second_ord_lim / (p * p)
        if abs(error) > linear:
            out = math.copysign(math.sqrt(2.0 * second_ord_lim * (abs(error) - linear / 2.0)), error)
        else:
            out = error * p
    if dt_s > 0.0:
        out = max(-abs(error) / dt_s, min(abs(error) / dt_s, out))
    return out


def sqrt_controller_2d(error: Vec2, p: float, second_ord_lim: float, dt_s: float = 0.0) -> Vec2:
    """The vector form: the same law along the error's direction."""
    n = math.hypot(*error)
    if n < 1e-12:
        return (0.0, 0.0)
    k = sqrt_controller(n, p, second_ord_lim, dt_s) / n
    return (error[0] * k, error[1] * k)


def limit_length(v: Vec2, limit: float) -> Vec2:
    n = math.hypot(*v)
    if limit > 0.0 and n > limit:
        return (v[0] * limit / n, v[1] * limit / n)
    return v


def constrain_xy(v0: Vec2, v1: Vec2, max_len: float) -> Vec2:
    """PX4 ControlMath::constrainXY: v0 + s * v1 with the largest s in [0, 1] that keeps |.| <= max_len;
    if v0 alone is too long, v0 cut to max_len. PX4 gives the position part (v0) the priority over the
    feed-forward (v1), so a vehicle far off its path heads back first."""
    total = (v0[0] + v1[0], v0[1] + v1[1])
    if math.hypot(*total) <= max_len:
        return total
    if math.hypot(*v0) >= max_len:
        return limit_length(v0, max_len)
    # |v0 + s v1|^2 = max^2: a s^2 + b s + c = 0 with a = |v1|^2, b = 2 v0.v1, c = |v0|^2 - max^2 (< 0)
    a = v1[0] ** 2 + v1[1] ** 2
    b = 2.0 * (v0[0] * v1[0] + v0[1] * v1[1])
    c = v0[0] ** 2 + v0[1] ** 2 - max_len ** 2
    s = (-b + math.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)
    return (v0[0] + s * v1[0], v0[1] + s * v1[1])


CORNER_ACCELERATION_RATIO = 1.0 / math.sqrt(2.0)  # AP_Math/control.cpp


def _corner_limit(accel: Vec2, vel_dir: Vec2, a_max: float) -> Vec2:
    """ArduPilot's shape_vel_accel_xy limit: mostly along the velocity, the sideways part gets at most
    a_max / sqrt(2) and the along part what is left; mostly sideways, the whole is cut to a_max."""
    n = math.hypot(*vel_dir)
    if n < 1e-12:
        return limit_length(accel, a_max)
    u = (vel_dir[0] / n, vel_dir[1] / n)
    along = accel[0] * u[0] + accel[1] * u[1]
    cross = (accel[0] - along * u[0], accel[1] - along * u[1])
    if along * along <= cross[0] ** 2 + cross[1] ** 2:
        return limit_length(accel, a_max)
    cross = limit_length(cross, CORNER_ACCELERATION_RATIO * a_max)
    along_max = math.sqrt(max(0.0, a_max * a_max - cross[0] ** 2 - cross[1] ** 2))
    along = max(-along_max, min(along_max, along))
    return (cross[0] + along * u[0], cross[1] + along * u[1])


@dataclass
class Airframe:
    """What the airframe makes of a commanded horizontal acceleration (m/s^2, NED).

    The thrust vector tilts with time constant tau_s, so the acceleration it gives lags the command:
    a_tilt' = (a_cmd - a_tilt) / tau_s; air drag, linear in the velocity, takes drag_per_s * v off it
    (PX4's SIH quadrotor: SIH_KDV / SIH_MASS = 1.0 / s). The autopilot's integrator then has to hold the
    tilt that balances the drag in cruise, which is why a real vehicle lags a moving target more than
    its position gain alone says."""

    tau_s: float
    drag_per_s: float = 0.0
    tilt_accel: Vec2 = (0.0, 0.0)  # from the thrust vector
    accel: Vec2 = (0.0, 0.0)  # net: tilt - drag (dv/dt)

    def update(self, dt_s: float, cmd: Vec2, velocity: Vec2) -> Vec2:
        k = 1.0 if self.tau_s <= 0.0 else min(1.0, dt_s / self.tau_s)
        tn, te = self.tilt_accel
        tn += (cmd[0] - tn) * k
        te += (cmd[1] - te) * k
        self.tilt_accel = (tn, te)
        self.accel = (tn - self.drag_per_s * velocity[0], te - self.drag_per_s * velocity[1])
        return self.accel

    def reset(self) -> None:
        self.tilt_accel = self.accel = (0.0, 0.0)


@dataclass
class PX4Control:
    """PX4 offboard position control (see the module docstring); gains from PX4's parameters."""

    xy_p: float = 0.95  # MPC_XY_P, 1/s
    vel_p: float = 1.8  # MPC_XY_VEL_P_ACC, (m/s^2)/(m/s)
    vel_i: float = 0.4  # MPC_XY_VEL_I_ACC, 1/s^2
    vel_d: float = 0.2  # MPC_XY_VEL_D_ACC, s
    vel_max_m_s: float = 12.0  # MPC_XY_VEL_MAX
    tilt_max_rad: float = math.radians(45.0)  # MPC_TILTMAX_AIR
    tau_s: float = 0.2  # fitted: the airframe's acceleration lag
    drag_per_s: float = 0.0  # fitted: the airframe's linear drag
    airframe: Airframe = field(init=False)
    integral: Vec2 = (0.0, 0.0)

    def __post_init__(self) -> None:
        self.airframe = Airframe(self.tau_s, self.drag_per_s)

    def reset(self, state: State) -> None:
        """Motors off: nothing carried over (PositionControl resets its integrals when not flying)."""
        self.integral = (0.0, 0.0)
        self.airframe.reset()

    def update(self, dt_s: float, s: State, t: Target) -> Output:
        vmax = self.vel_max_m_s if t.max_speed_m_s is None else min(self.vel_max_m_s, t.max_speed_m_s)
        if t.position is not None:
            v_pos = (self.xy_p * (t.position[0] - s.north_m), self.xy_p * (t.position[1] - s.east_m))
            v_sp = constrain_xy(v_pos, t.velocity, vmax)
        else:
            v_sp = limit_length(t.velocity, vmax)
        err = (v_sp[0] - s.vn, v_sp[1] - s.ve)
        a_prev = self.airframe.accel  # dv/dt, for the D term on the measurement
        a_sp = (self.vel_p * err[0] + self.integral[0] - self.vel_d * a_prev[0],
                self.vel_p * err[1] + self.integral[1] - self.vel_d * a_prev[1])
        a_out = limit_length(a_sp, GRAVITY * math.tan(self.tilt_max_rad))
        # PX4's tracking anti-windup: while the tilt limit cuts the demand, the integrator is driven to
        # unsaturate it (err - 2 / vel_p * (a_sp - a_produced)).
        if math.hypot(*a_sp) > math.hypot(*a_out):
            arw = 2.0 / self.vel_p
            err = (err[0] - arw * (a_sp[0] - a_out[0]), err[1] - arw * (a_sp[1] - a_out[1]))
        self.integral = (self.integral[0] + self.vel_i * err[0] * dt_s, self.integral[1] + self.vel_i * err[1] * dt_s)
        return Output(a_out, None)  # yaw free: PX4 holds the current heading


@dataclass
class ArduPilotControl:
    """ArduPilot GUIDED position control (see the module docstring); gains from ArduPilot's parameters."""

    speed_m_s: float = 10.0  # WPNAV_SPEED / 100
    accel_m_s2: float = 2.5  # WPNAV_ACCEL / 100
    jerk_m_s3: float = 5.0  # PSC_JERK_XY
    pos_p: float = 1.0  # PSC_POSXY_P
    vel_p: float = 2.0  # PSC_VELXY_P (cm units are the same ratio)
    vel_i: float = 1.0  # PSC_VELXY_I
    vel_d: float = 0.25  # PSC_VELXY_D
    angle_max_rad: float = math.radians(30.0)  # ANGLE_MAX
    tau_s: float = 0.2  # fitted: the airframe's acceleration lag
    drag_per_s: float = 0.0  # fitted: the airframe's linear drag
    yaw_p: float = 4.5  # fitted: the attitude controller's yaw shaping (1/s)
    yaw_accel_rad_s2: float = math.radians(270.0)  # ATC_ACCEL_Y_MAX
    yaw_rate_max_rad_s: float = math.radians(60.0)  # ATC_SLEW_YAW: a heading command's rate limit
    airframe: Airframe = field(init=False)
    pd: Vec2 | None = None  # the shaped desired state (None: start from the vehicle's on the next update)
    vd: Vec2 = (0.0, 0.0)
    ad: Vec2 = (0.0, 0.0)
    integral: Vec2 = (0.0, 0.0)
    _target_in: Vec2 | None = None  # the last target as given, to see a new one
    _target: Vec2 | None = None  # ... and as moved on by its velocity since
    _yaw_target: float | None = None

    def __post_init__(self) -> None:
        self.airframe = Airframe(self.tau_s, self.drag_per_s)

    def reset(self, state: State) -> None:
        """Start the shaper again from the vehicle's state on the next update (init_xy_controller)."""
        self.pd, self._target_in, self._yaw_target = None, None, None
        self.airframe.reset()

    def update(self, dt_s: float, s: State, t: Target) -> Output:
        if self.pd is None:  # AC_PosControl::init_xy_controller: desired = current
            self.pd, self.vd, self.ad = (s.north_m, s.east_m), (s.vn, s.ve), self.airframe.accel
            self.integral = (0.0, 0.0)
        vmax = self.speed_m_s if t.max_speed_m_s is None else min(self.speed_m_s, t.max_speed_m_s)
        a_max, j_max = self.accel_m_s2, self.jerk_m_s3
        # the desired state moves on with its own acceleration (update_pos_vel_accel_xy)
        pd, vd, ad = self.pd, self.vd, self.ad
        pd = (pd[0] + vd[0] * dt_s + 0.5 * ad[0] * dt_s * dt_s, pd[1] + vd[1] * dt_s + 0.5 * ad[1] * dt_s * dt_s)
        vd = (vd[0] + ad[0] * dt_s, vd[1] + ad[1] * dt_s)
        if t.position is not None:
            if t.position != self._target_in:
                self._target_in, self._target = t.position, t.position
            else:  # a position + velocity target moves on by its velocity (until GUID_TIMEOUT zeroes it)
                self._target = (self._target[0] + t.velocity[0] * dt_s, self._target[1] + t.velocity[1] * dt_s)
            err = (self._target[0] - pd[0], self._target[1] - pd[1])
            v_t = limit_length(sqrt_controller_2d(err, 0.5 * j_max / a_max, 0.5 * a_max, dt_s), vmax)
            v_t = (v_t[0] + t.velocity[0], v_t[1] + t.velocity[1])
        else:
            self._target_in = None
            v_t = limit_length(t.velocity, vmax)
        a_t = _corner_limit(sqrt_controller_2d((v_t[0] - vd[0], v_t[1] - vd[1]), j_max / a_max, j_max, dt_s), v_t,
                            a_max)
        step = limit_length((a_t[0] - ad[0], a_t[1] - ad[1]), j_max * dt_s)  # shape_accel_xy: jerk limit
        ad = (ad[0] + step[0], ad[1] + step[1])
        self.pd, self.vd, self.ad = pd, vd, ad
        # tracking the desired state: position P -> velocity PID -> acceleration, plus the feed-forwards
        v_cmd = (vd[0] + self.pos_p * (pd[0] - s.north_m), vd[1] + self.pos_p * (pd[1] - s.east_m))
        err = (v_cmd[0] - s.vn, v_cmd[1] - s.ve)
        a_prev = self.airframe.accel
        self.integral = (self.integral[0] + self.vel_i * err[0] * dt_s, self.integral[1] + self.vel_i * err[1] * dt_s)
        a_cmd = (ad[0] + self.vel_p * err[0] + self.integral[0] + self.vel_d * (ad[0] - a_prev[0]),
                 ad[1] + self.vel_p * err[1] + self.integral[1] + self.vel_d * (ad[1] - a_prev[1]))
        a_out = limit_length(a_cmd, GRAVITY * math.tan(self.angle_max_rad))
        return Output(a_out, self._yaw_rate(s, vmax) if t.yaw_free else None)

    def _yaw_rate(self, s: State, vmax: float) -> float | None:
        """LOOK_AT_NEXT_WP: face the desired velocity once it is above 5 % of the speed limit."""
        if math.hypot(*self.vd) > 0.05 * vmax:
            self._yaw_target = math.atan2(self.vd[1], self.vd[0])
        if self._yaw_target is None:
            return None
        err = math.remainder(self._yaw_target - s.yaw_rad, math.tau)
        rate = sqrt_controller(err, self.yaw_p, self.yaw_accel_rad_s2)
        return max(-self.yaw_rate_max_rad_s, min(self.yaw_rate_max_rad_s, rate))
