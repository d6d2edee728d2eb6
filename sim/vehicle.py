"""A kinematic multicopter: a point mass in local NED with a cascaded position controller.

Frame: local NED relative to the spawn point (north_m, east_m, down_m; down is minus altitude,
the ground is down_m = 0). The controller is ArduPilot's shape: a square-root position
controller (linear near the target, sqrt(2 a d) further out, so it brakes within the
acceleration limit) gives a desired velocity, clipped to the speed limits; a velocity P loop
gives an acceleration, clipped to max_acceleration. The vehicle therefore never teleports,
and overshoots a little, as real copters do. Pure: step(dt_s, command) only.

That is the default. An autopilot flavour gives the vehicle its own horizontal controller instead
(`controller`, sim/position_control.py: PX4's offboard loop, ArduPilot's GUIDED shaper, each
calibrated on its SITL); the vertical axis and the ground stay as here, within the flavour's vertical limits
(AirframeLimits: climb and descent rates, upward and downward accelerations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .position_control import CONTROL_HZ, ArduPilotControl, Output, PX4Control, Target

Vec3 = tuple[float, float, float]
Axes3 = tuple[float | None, float | None, float | None]  # a position target per axis; None: that axis free
GRAVITY = 9.80665


@dataclass
class Command:
    """What the autopilot asks of the vehicle for one step (NED, metres, m/s, radians)."""

    # None: velocity control only; an axis None (PX4's NaN "not set"): that axis follows the velocity alone
    position_ned: Axes3 | None = None
    velocity_ned: Vec3 = (0.0, 0.0, 0.0)  # feed-forward (or the whole command without position)
    yaw_rad: float | None = None  # None: keep the heading
    motors: bool = True  # False: disarmed, the vehicle falls and rests on the ground
    max_speed_m_s: float | None = None  # None: the vehicle's own limit


@dataclass
class AirframeLimits:
    max_speed_m_s: float = 5.0  # horizontal
    max_accel_m_s2: float = 3.0
    max_climb_m_s: float = 2.0  # vertical, up (and down, without max_descent_m_s)
    max_yaw_rate_rad_s: float = math.radians(90.0)
    # the flavour's vertical limits (MPC_Z_VEL_MAX_DN, MPC_ACC_UP_MAX / _DOWN_MAX; WPNAV_SPEED_DN, WPNAV_ACCEL_Z);
    # None: max_climb_m_s down, max_accel_m_s2 either way
    max_descent_m_s: float | None = None
    max_accel_up_m_s2: float | None = None
    max_accel_down_m_s2: float | None = None

    def climb_range(self) -> tuple[float, float]:
        """The vertical speed allowed, NED (down positive): (the fastest climb, negative; the fastest descent)."""
        down = self.max_climb_m_s if self.max_descent_m_s is None else self.max_descent_m_s
        return -self.max_climb_m_s, down

    def vertical_accel_range(self) -> tuple[float, float]:
        """The vertical acceleration allowed, NED: (the hardest upward, negative; the hardest downward)."""
        up = self.max_accel_m_s2 if self.max_accel_up_m_s2 is None else self.max_accel_up_m_s2
        down = self.max_accel_m_s2 if self.max_accel_down_m_s2 is None else self.max_accel_down_m_s2
        return -up, down


def sqrt_controller(error: float, p: float, accel: float) -> float:
    """Desired speed toward a target `error` metres away (ArduPilot's sqrt_controller)."""
    linear = accel / p  # below this distance the P term alone is gentler than the braking curve
    if abs(error) <= linear:
        return p * error
    return math.copysign(math.sqrt(2.0 * accel * (abs(error) - linear / 2.0)), error)


@dataclass
class Vehicle:
    limits: AirframeLimits
    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0
    vn: float = 0.0
    ve: float = 0.0
    vd: float = 0.0
    yaw_rad: float = 0.0
    an: float = 0.0  # last acceleration, for the attitude the autopilot reports
    ae: float = 0.0
    # Gains: position P (1/s) and velocity P (1/s). With these the closed loop is slightly
    # underdamped: a 20 m leg overshoots by a few centimetres and settles within a second or two.
    kp_pos: float = 1.0
    kp_vel: float = 3.5
    # None: the cascade below in all three axes; else the flavour's horizontal controller.
    controller: PX4Control | ArduPilotControl | None = None
    _control: Output | None = None  # the controller's last output, held between its updates
    _since_control_s: float = 0.0
    impact_m_s: float = 0.0  # the speed down at which the last step met the ground from the air (0: none)

    @property
    def position(self) -> Vec3:
        return (self.north_m, self.east_m, self.down_m)

    @property
    def velocity(self) -> Vec3:
        return (self.vn, self.ve, self.vd)

    @property
    def altitude_m(self) -> float:
        return -self.down_m

    @property
    def on_ground(self) -> bool:
        return self.down_m >= -1e-3 and self.vd >= -1e-3

    def stop(self) -> None:
        """Zero the velocity at once (a collision is physical: the vehicle stops where it hit)."""
        self.vn = self.ve = self.vd = self.an = self.ae = 0.0

    def restart_control(self) -> None:
        """The horizontal controller from scratch, its first update at the next step (then at CONTROL_HZ): its
        updates keep the same phase to whatever starts now (a take-off), however long the vehicle stood before."""
        if self.controller is not None:
            self.controller.reset(self)
        self._control, self._since_control_s = None, 0.0

    def step(self, dt_s: float, cmd: Command) -> None:
        lim = self.limits
        yaw_rate = None
        if cmd.motors and self.controller is None:
            an, ae, ad = self._controller(cmd)
        elif cmd.motors:
            ad = self._vertical(cmd)
            self._since_control_s += dt_s
            if self._control is None or self._since_control_s >= 1.0 / CONTROL_HZ - 1e-9:
                fn, fe, _ = cmd.velocity_ned
                pos = cmd.position_ned
                xy = None if pos is None or pos[0] is None or pos[1] is None else (pos[0], pos[1])
                self._control = self.controller.update(self._since_control_s, self, Target(
                    xy, (fn, fe), cmd.yaw_rad is None, cmd.max_speed_m_s))
                self._since_control_s = 0.0
            an, ae = self.controller.airframe.update(dt_s, self._control.accel, (self.vn, self.ve))
            yaw_rate = self._control.yaw_rate_rad_s
        else:
            # Motors off: a little air drag horizontally, free fall vertically.
            an, ae, ad = -0.5 * self.vn, -0.5 * self.ve, GRAVITY
            if self.controller is not None:
                self.controller.reset(self)
                self._control = None
        self.vn += an * dt_s
        self.ve += ae * dt_s
        self.vd += ad * dt_s
        # the attitude follows the thrust's acceleration: with a drag model that is the tilt, not the net
        flavoured = self.controller is not None and cmd.motors
        self.an, self.ae = self.controller.airframe.tilt_accel if flavoured else (an, ae)
        self.north_m += self.vn * dt_s
        self.east_m += self.ve * dt_s
        airborne = self.down_m < 0.0
        self.down_m += self.vd * dt_s
        self.impact_m_s = 0.0
        if self.down_m >= 0.0:  # the ground: no going below it, and friction holds a landed vehicle
            if airborne:
                self.impact_m_s = max(self.vd, 0.0)
            self.down_m = 0.0
            self.vd = min(self.vd, 0.0)
            if self.vd == 0.0:
                self.vn = self.ve = 0.0
        if cmd.motors and cmd.yaw_rad is None and yaw_rate is not None:  # the flavour's free-yaw policy
            self.yaw_rad = math.remainder(self.yaw_rad + yaw_rate * dt_s, math.tau)
        elif cmd.motors and cmd.yaw_rad is not None:
            err = math.remainder(cmd.yaw_rad - self.yaw_rad, math.tau)
            self.yaw_rad += max(-lim.max_yaw_rate_rad_s * dt_s, min(lim.max_yaw_rate_rad_s * dt_s, err))
            self.yaw_rad = math.remainder(self.yaw_rad, math.tau)

    def _controller(self, cmd: Command) -> Vec3:
        lim = self.limits
        vmax = lim.max_speed_m_s if cmd.max_speed_m_s is None else min(cmd.max_speed_m_s, lim.max_speed_m_s)
        fn, fe, fd = cmd.velocity_ned
        if cmd.position_ned is not None:
            pn, pe, pd = cmd.position_ned
            en = 0.0 if pn is None or pe is None else pn - self.north_m
            ee = 0.0 if pn is None or pe is None else pe - self.east_m
            ed = 0.0 if pd is None else pd - self.down_m
            dist = math.hypot(en, ee)
            speed = sqrt_controller(dist, self.kp_pos, lim.max_accel_m_s2)
            vn = fn + (speed * en / dist if dist > 1e-9 else 0.0)
            ve = fe + (speed * ee / dist if dist > 1e-9 else 0.0)
            vd = fd + sqrt_controller(ed, self.kp_pos, lim.max_accel_m_s2)
        else:
            vn, ve, vd = fn, fe, fd
        h = math.hypot(vn, ve)
        if h > vmax:
            vn, ve = vn * vmax / h, ve * vmax / h
        up, down = lim.climb_range()
        vd = max(up, min(down, vd))
        an, ae, ad = self.kp_vel * (vn - self.vn), self.kp_vel * (ve - self.ve), self.kp_vel * (vd - self.vd)
        a = math.sqrt(an * an + ae * ae + ad * ad)
        if a > lim.max_accel_m_s2:
            k = lim.max_accel_m_s2 / a
            an, ae, ad = an * k, ae * k, ad * k
        return an, ae, ad

    def _vertical(self, cmd: Command) -> float:
        """The vertical axis alone, as the cascade above (a flavour's controller does the horizontal)."""
        lim = self.limits
        accel_up, accel_down = lim.vertical_accel_range()
        vd = cmd.velocity_ned[2]
        if cmd.position_ned is not None and cmd.position_ned[2] is not None:
            vd += sqrt_controller(cmd.position_ned[2] - self.down_m, self.kp_pos, min(-accel_up, accel_down))
        up, down = lim.climb_range()
        vd = max(up, min(down, vd))
        return max(accel_up, min(accel_down, self.kp_vel * (vd - self.vd)))

    def attitude(self) -> tuple[float, float]:
        """(roll, pitch) in radians a real copter would need for the current acceleration."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        forward, right = c * self.an + s * self.ae, -s * self.an + c * self.ae
        return math.atan2(right, GRAVITY), -math.atan2(forward, GRAVITY)
