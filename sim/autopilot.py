"""The autopilot: one state machine for both flavours, MAVLink messages in and out, no I/O.

    ap = Autopilot(mission, "px4")          # or "ardupilot"
    out = ap.handle(msg)                    # a decoded pymavlink message -> messages to send
    out = ap.step(t_s)                      # advance simulated time to t_s -> messages to send

Everything that changes the phase is in TRANSITIONS below: (phase, event) -> next phase. Events
come from commands (arm, takeoff, land, a mode change), from the vehicle (reached, touchdown,
collision) and from timers (idle_timeout, the offboard-loss failsafe). A pair that is not in the
table is refused: the command gets DENIED and a STATUSTEXT saying why. A flavour supplies mode
numbers, parameters, streams and guards (sim/px4.py, sim/ardupilot.py), never a second machine.

What a real autopilot refuses, the sim refuses, and nothing refused changes the vehicle's state (its
phase, mode, arming or parameters): a command with a NaN where a number is needed or an enum out of range
is DENIED with a STATUSTEXT; a PARAM_SET outside the declared range is refused (and PARAM_VALUE echoes the
value held); HEARTBEAT cannot be silenced with SET_MESSAGE_INTERVAL. SET_POSITION_TARGET_LOCAL_NED follows
each flavour: PX4 reads a NaN in a field the type_mask uses as "not set" for that axis (its idiom, see
mavlink_receiver.cpp and PositionControl), ArduPilot refuses a NaN velocity or one above 1000 m/s
(sane_vel_or_acc_vector); an infinity, and a target left with an axis it cannot control, is invalid in
both. An invalid target makes the vehicle stop and hold where it is, in the same mode (PX4's "Failsafe:
stop and wait", ArduPilot's "input is not valid so stop"), and does not count as a setpoint for the
offboard-loss timer. Refusals are counted in `truth.dropped` by reason; their STATUSTEXT is sent at most
once a second for the same text, so a flood of bad messages is not answered by a flood of text.

The geofence is the mission's, as the autopilots hold and test it (Mission.geofence_breach): its inclusion
polygon or circle (without one, its world bounds) and its exclusion zones, each with SIM_FENCE_MARGIN of room
for an overshoot (0: the autopilots' own test), under a ceiling (PX4 GF_MAX_VER_DIST, ArduPilot FENCE_ALT_MAX).
A fence is no wall: the sim's sensor does not see it and nothing collides with it. A position target outside
it is refused as above (ArduPilot's GUIDED refuses a destination outside the fence; PX4 would fly toward it
until its geofence fired). A vehicle carried out
of it by momentum, or by a velocity target, runs the flavour's fence action once per breach: PX4 GF_ACTION
(default 2, Hold), ArduPilot FENCE_ACTION (default 1, RTL). A vehicle that meets the ground faster than
CRASH_SPEED_M_S (a disarm in the air, a dive) is recorded as a collision with "ground".

Time: simulated seconds since boot, advanced in fixed steps (400 Hz by default), so a run is
deterministic given the messages handed in and the simulated times they arrive at. Frames: local
NED relative to the spawn point (the mission's start), as PX4 and ArduPilot report it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.world import geodesy, geometry
from companion.world.mission import Mission

from .ardupilot import ArduPilot
from .auto_mission import AutoMission, AutoStep
from .faults import FaultPlan
from .flavour import AutopilotState, Flavour
from .mission_store import MISSION, MissionStore
from .params import INT32, ParamDef, ParamError, ParamTable
from .px4 import PX4
from .sensor import Contact, TrueWorld
from .truth import Impact, ModeChange, Sample, Truth
from .vehicle import Command, Vehicle

M = mavlink
Msg = mavlink.MAVLink_message
FLAVOURS: dict[str, type[Flavour]] = {"px4": PX4, "ardupilot": ArduPilot}
FORCE_DISARM = 21196  # COMPONENT_ARM_DISARM param 2: disarm even in the air
FORCE_ARM = 2989  # ... and arm skipping the pre-arm checks (ArduPilot's magic)
MAX_TARGET_SPEED_M_S = 1000.0  # ArduPilot's sane_vel_or_acc_vector: a faster velocity target is no target
CRASH_SPEED_M_S = 3.0  # meeting the ground faster than this is a crash (PX4 lands at 0.7 m/s; a free fall from 0.5 m)
# A peer may ask for a stream at most this fast (SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM; faster is accepted
# and capped, as both autopilots do). ArduPilot's stream-rate parameters SRn_* range 0-50 Hz, and PX4's onboard
# link streams a position at 50 Hz at most (GLOBAL_POSITION_INT, HIGHRES_IMU, as measured in its SIH SITL).
# Their hard limits are higher: ArduPilot caps an interval at 0.8 x SCHED_LOOP_RATE (GCS_MAVLINK::
# cap_message_interval: 320 Hz on a 400 Hz Copter), PX4 at its mavlink instance's main loop (MAVLINK_MIN_INTERVAL
# 1.5 ms: 667 Hz, less when update_rate_mult scales the streams to the link's data rate). At those a single peer
# raised the sim's output from ~130 to ~4,000 frames per second (issue 23.6), each costing the companion a parse.
MAX_STREAM_HZ = 50.0
# a stream's frame goes out at the first step at or past its time, within this share of a step: a frame due exactly at
# a step (10 Hz is every 40th) goes out at that step whatever the float rounding of where the stream started
DUE_SLACK_STEPS = 1e-6
TEXT_REPEAT_S = 1.0  # the same refusal's STATUSTEXT at most this often (the ACK still answers every command)
PREARM_BIT = M.MAV_SYS_STATUS_PREARM_CHECK  # MAVSDK's "armable" follows this health bit
SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
           | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS)

P = AutopilotState
AIRBORNE = (P.TAKEOFF, P.HOLD, P.OFFBOARD, P.LAND, P.RTL, P.AUTO)
ON_GROUND = (P.DISARMED, P.ARMED, P.LANDED)
TRANSITIONS: dict[tuple[AutopilotState, str], AutopilotState] = {
    (P.DISARMED, "arm"): P.ARMED,
    (P.ARMED, "arm"): P.ARMED,
    (P.ARMED, "disarm"): P.DISARMED,
    (P.LANDED, "disarm"): P.DISARMED,
    (P.ARMED, "idle_timeout"): P.DISARMED,  # COM_DISARM_PRFLT / DISARM_DELAY
    (P.LANDED, "idle_timeout"): P.DISARMED,  # COM_DISARM_LAND / land detector
    (P.ARMED, "takeoff"): P.TAKEOFF,
    (P.LANDED, "takeoff"): P.TAKEOFF,
    (P.ARMED, "offboard"): P.OFFBOARD,  # PX4 takes off toward an offboard setpoint
    (P.ARMED, "auto"): P.AUTO,  # the mission's take-off (PX4: armed in Mission; ArduPilot: MISSION_START)
    (P.AUTO, "touchdown"): P.LANDED,  # the mission's LAND (or ArduPilot's RTL inside AUTO) is done
    (P.AUTO, "disarm"): P.DISARMED,  # ArduPilot on the ground in AUTO, before MISSION_START
    (P.TAKEOFF, "reached"): P.HOLD,  # PX4 holds by itself at altitude (ArduPilot overrides)
    (P.RTL, "home"): P.LAND,
    (P.LAND, "touchdown"): P.LANDED,
    **{(p, "hold"): P.HOLD for p in AIRBORNE},
    **{(p, "offboard"): P.OFFBOARD for p in AIRBORNE},
    **{(p, "land"): P.LAND for p in (P.TAKEOFF, P.HOLD, P.OFFBOARD, P.RTL, P.LAND, P.AUTO)},
    **{(p, "auto"): P.AUTO for p in AIRBORNE},
    **{(p, "rtl"): P.RTL for p in AIRBORNE},
    **{(p, "kill"): P.DISARMED for p in AIRBORNE},  # forced disarm or a terminate failsafe
    **{(p, "collision"): P.DISARMED for p in (*AIRBORNE, P.ARMED, P.LANDED)},
}

# Parameters of the sim itself, in both flavours.
SIM_PARAMS = [
    ParamDef("SIM_ARM_DELAY", 0.0, min=0.0, max=600.0, unit="s",
             description="simulated time after boot before arming is allowed (pre-arm checks)"),
    ParamDef("SIM_PRX_ENABLE", 1, INT32, 0, 1,
             description="the 360-degree range sensor: 1 fitted (OBSTACLE_DISTANCE), 0 none (a vehicle without one)"),
    ParamDef("SIM_FENCE_MARGIN", 5.0, min=0.0, max=1000.0, unit="m",
             description="room for an overshoot: a breach is this far outside the mission's inclusion fence (or "
             "world bounds) or inside an exclusion zone; 0: the autopilots' own test"),
]


class SimFailure(RuntimeError):
    """The simulation itself broke (a bug, not bad input): the shell stops and reports it."""


@dataclass
class PositionTarget:
    """One SET_POSITION_TARGET_LOCAL_NED, decoded (local NED, m, m/s, rad); finite wherever not None.
    A position axis None is free (it follows the velocity); a velocity axis not given is 0."""

    position_ned: tuple[float | None, float | None, float | None] | None
    velocity_ned: tuple[float, float, float] | None
    yaw_rad: float | None
    t_s: float


def printable(text: str, limit: int = 60) -> str:
    """Text from a client, safe to repeat in a STATUSTEXT (no control characters, bounded)."""
    return "".join(c if c.isprintable() else "?" for c in text[:limit])


def as_int(x: float, default: int = 0) -> int:
    """A command parameter as an int; MAVSDK sends NaN for "unused" (PX4 style)."""
    return int(x) if math.isfinite(x) else default


def statustext(severity: int, text: str) -> list[Msg]:
    """STATUSTEXT, split into 50-character chunks (MAVLink 2 chunking) when longer."""
    data = text.encode("utf-8", "replace")
    if len(data) <= 50:
        return [M.MAVLink_statustext_message(severity, data)]
    chunk_id = (hash(text) & 0x7FFF) or 1
    return [M.MAVLink_statustext_message(severity, data[i:i + 50], chunk_id, k)
            for k, i in enumerate(range(0, len(data), 50))]


def _place(mission: Mission, home: tuple[float, float, float] | None) -> tuple[tuple[float, float, float], TrueWorld]:
    """The sim's home (lat, lon, AMSL alt: the origin of its local NED, where it spawns) and its world.

    A mission without a home of its own is placed with its start at the sim's home. A mission with one is
    where it is on the map: by default the sim spawns at its start; given a home, the sim spawns there, and
    the world is the mission's frame seen from it (through lat/lon, as the vehicle's EKF would see it)."""
    if mission.home is None:
        return home, TrueWorld(mission)
    mission_ref = geodesy.Reference(mission.home.lat, mission.home.lon)
    if home is None:
        home = (*mission_ref.reproject(*mission.start), mission.home.alt)
    # on MAVLink's grid (1e-7 degree, mm), so the HOME_POSITION and GPS_GLOBAL_ORIGIN it sends are exact
    home = (round(home[0] * 1e7) / 1e7, round(home[1] * 1e7) / 1e7, round(home[2] * 1e3) / 1e3)
    shift = geodesy.Shift(geodesy.Reference(home[0], home[1]), mission_ref)
    return home, TrueWorld(mission, shift.affine())  # the 400 Hz collision check: affine, within a millimetre


class Autopilot:
    def __init__(self, mission: Mission, flavour: str | Flavour = "px4", sysid: int = 1, compid: int = 1,
                 step_hz: float = 400.0, arm_delay_s: float | None = None,
                 params: dict[str, float] | None = None,
                 home: tuple[float, float, float] | None = None, faults: FaultPlan | None = None) -> None:
        self.flavour = FLAVOURS[flavour]() if isinstance(flavour, str) else flavour
        self.mission, self.sysid, self.compid = mission, sysid, compid
        self.home, self.world = _place(mission, home or (None if mission.home else self.flavour.home))
        self.params = ParamTable(self.flavour.params(mission) + SIM_PARAMS, self.flavour.bytewise_params)
        self.params.set("SIM_ARM_DELAY", self.flavour.arm_delay_s if arm_delay_s is None else arm_delay_s)
        for name, value in (params or {}).items():
            self.params.set(name, value)
        self.table = TRANSITIONS | self.flavour.transitions
        self.vehicle = Vehicle(self.flavour.limits(self.params), controller=self.flavour.controller(self.params))
        self.dt_s = 1.0 / step_hz
        self.steps = 0  # time is steps * dt_s: no drift from summing floats
        self.phase, self.mode, self.phase_t_s = P.DISARMED, self.flavour.boot_mode, 0.0
        self.mode_after_disarm = self.flavour.boot_mode  # see Flavour.disarm_returns_to
        self.setpoint: PositionTarget | None = None
        self.last_setpoint_t_s = -math.inf
        self.hold_ned = self.vehicle.position
        self.takeoff_alt_m = 0.0
        self.speed_limit_m_s: float | None = None  # DO_CHANGE_SPEED
        self.auto: AutoMission | None = None  # the mission flown in AUTO / Mission (sim/auto_mission.py)
        self.auto_armed = False  # ArduPilot: AUTO on the ground waits for this (MISSION_START, a take-off)
        self._auto_step: AutoStep | None = None
        self._auto_version = 0
        self.crashed = False
        self.intervals = dict.fromkeys(self.flavour.default_streams(mission), 0.0)
        for mid, hz in self.flavour.default_streams(mission).items():
            self.intervals[mid] = 1.0 / hz
        self.due = dict.fromkeys(self.intervals, 0.0)
        self.truth = Truth(self.flavour.name, mission.name, self.world.spawn)
        self.missions = MissionStore(self.flavour.name, sysid, compid, self.home)  # what it holds: sim/mission_store.py
        # the sim's own faults (sim/faults.py): the sensor's, a GPS glitch, a reboot; the shell applies the link's
        self.faults = faults or FaultPlan(mission.faults)
        self.boot_t_s = 0.0  # simulated time of the last boot: time_boot_ms counts from here
        self.silent_until_s = 0.0  # rebooting: nothing goes out, nothing is heard until then
        self._text_t_s: dict[str, float] = {}  # a refusal's text -> when it was last sent
        self._fence_breached = False
        # the last full fence test that passed: (where, in the mission frame; how far from there no breach can
        # be; the parameters' version then; the ceiling then)
        self._fence_clear: tuple[tuple[float, float], float, int, float] | None = None
        self._limits_version = -1  # the parameters' version the vehicle's limits were last read at
        self._next_sample_t_s = 0.0
        self._last_heartbeat: tuple[int, int, int] | None = None
        self._out: list[Msg] = []

    # ---- time -----------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        return self.steps * self.dt_s

    @property
    def boot_s(self) -> float:
        """Time since the autopilot (re)booted: what time_boot_ms says."""
        return self.t_s - self.boot_t_s

    @property
    def rebooting(self) -> bool:
        return self.t_s < self.silent_until_s

    @property
    def ready(self) -> bool:
        """Pre-arm checks pass (the EKF would have settled): arming allowed, PREARM bit set."""
        return self.boot_s >= self.params["SIM_ARM_DELAY"]

    def step(self, t_s: float) -> list[Msg]:
        """Advance simulated time to t_s in fixed steps; the messages those steps produced."""
        while self.t_s + self.dt_s * 0.5 <= t_s:
            self._physics_step()
        self._emit(self.missions.tick(self.t_s))
        return self._flush()

    def next_due_s(self, msg_id: int) -> float | None:
        """The simulated time of the step that sends the next msg_id of a stream (None: not streamed)."""
        interval = self.intervals.get(msg_id, 0.0)
        if not interval > 0.0:
            return None
        # sent at the first step at or past due
        k = max(math.ceil(self.due[msg_id] / self.dt_s - DUE_SLACK_STEPS), self.steps + 1)
        return k * self.dt_s

    def _flush(self) -> list[Msg]:
        if self.rebooting:  # a restarting autopilot sends nothing
            self._out = []
            return []
        state = self._heartbeat_state()
        if state != self._last_heartbeat:  # a state change: a fresh HEARTBEAT at once
            self._emit(self.build(M.MAVLINK_MSG_ID_HEARTBEAT))
        out, self._out = self._out, []
        if self.faults.injected.mavlink_signal_off:  # an injected MAVLink signal loss: only its ACKs go out
            return [m for m in out if m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_INJECT_FAILURE]
        return out

    def _emit(self, msgs: Msg | list[Msg] | None) -> None:
        if msgs is None:
            return
        for m in msgs if isinstance(msgs, list) else [msgs]:
            if m.get_type() == "HEARTBEAT":
                self._last_heartbeat = (m.base_mode, m.custom_mode, m.system_status)
            elif m.get_type() == "STATUSTEXT" and m.chunk_seq == 0:
                self.truth.add_event("statustexts", (round(self.t_s, 4), m.severity, m.text.decode()
                                                     if isinstance(m.text, bytes) else m.text))
            self._out.append(m)

    def _say(self, severity: int, text: str) -> None:
        self._emit(statustext(severity, text))

    def _refuse(self, reason: str, text: str | None, severity: int = M.MAV_SEVERITY_WARNING) -> None:
        """Count a refusal by reason, and say why (see _warn)."""
        self.truth.dropped[reason] += 1
        if text is not None:
            self._warn(text, severity)

    def _warn(self, text: str, severity: int = M.MAV_SEVERITY_WARNING) -> None:
        """A STATUSTEXT, unless the same text went out less than TEXT_REPEAT_S ago."""
        last = self._text_t_s.get(text)
        if last is None or self.t_s - last >= TEXT_REPEAT_S:
            if len(self._text_t_s) > 256:  # a client can make up texts (parameter names): keep the table small
                self._text_t_s.clear()
            self._text_t_s[text] = self.t_s
            self._say(severity, text)

    def _physics_step(self) -> None:
        v = self.vehicle
        if self._limits_version != self.params.version:  # a PARAM_SET takes effect at once
            v.limits, self._limits_version = self.flavour.limits(self.params), self.params.version
        v.step(self.dt_s, self._command())
        self.steps += 1
        t = self.t_s
        if not all(map(math.isfinite, (v.north_m, v.east_m, v.down_m, v.vn, v.ve, v.vd, v.yaw_rad))):
            raise SimFailure(f"the vehicle's state is not finite at t={t:.3f} s: {v.position}, {v.velocity}")
        self.world.clock.observe(t, v.altitude_m)
        if not self.crashed and (self.phase != P.DISARMED or v.altitude_m > 0.0 or v.impact_m_s > 0.0):
            # a vehicle falling with its motors off hits obstacles and the ground too
            contact = self.world.collision(v.north_m, v.east_m, v.altitude_m, t)
            if contact is not None:
                self._collide(contact)
            elif v.impact_m_s > CRASH_SPEED_M_S:
                self._collide(Contact("ground", self.world.to_world(v.north_m, v.east_m), 0.0), v.impact_m_s)
        self._fence(t)
        self._timers(t)
        if (reboot := self.faults.reboot_due(t)) is not None:
            self._reboot(reboot.duration)
        if t >= self._next_sample_t_s:
            self._sample(t)
        for mid, interval in self.intervals.items():
            if interval > 0.0 and t >= self.due[mid] - DUE_SLACK_STEPS * self.dt_s:
                self.due[mid] = max(self.due[mid] + interval, t)  # no burst after a pause
                self._emit(self.build(mid))

    def _sample(self, t: float) -> None:
        v = self.vehicle
        x, y = self.world.to_world(v.north_m, v.east_m)
        self.truth.add_sample(Sample(round(t, 4), v.north_m, v.east_m, v.down_m, x, y, v.yaw_rad,
                                     math.hypot(v.vn, v.ve), str(self.phase), self.mode))
        if self.phase in AIRBORNE:
            c = self.world.clearance_m(v.north_m, v.east_m, v.altitude_m, t)
            self.truth.min_clearance_m = min(self.truth.min_clearance_m, c)
        self._next_sample_t_s += 1.0 / self.truth.sample_hz

    # ---- the state machine -----------------------------------------------------------------

    def fire(self, event: str, reason: str, mode: str | None = None) -> str | None:
        """Apply an event; returns None when done, or why it was refused."""
        nxt = self.table.get((self.phase, event))
        if nxt is None:
            return f"{event} refused: vehicle is {self.phase}"
        why = self._guard(event)
        if why:
            return why
        new_mode = mode or self.flavour.auto_mode(nxt, self.mode)
        if nxt == P.DISARMED and self.flavour.disarm_returns_to is not None:
            new_mode = self.mode_after_disarm
        if nxt == self.phase:  # e.g. GUIDED again while in GUIDED: keep targets, maybe rename
            self.mode = new_mode
            return None
        self.truth.add_event("mode_changes", ModeChange(round(self.t_s, 4), str(self.phase), str(nxt), new_mode,
                                                        reason))
        prev, self.phase, self.mode, self.phase_t_s = self.phase, nxt, new_mode, self.t_s
        self._enter(prev)
        return None

    def _guard(self, event: str) -> str | None:
        f = self.flavour
        if event == "arm" and self.phase == P.DISARMED:
            if not self.ready and not self._force:
                return ("PreArm: Need Position Estimate" if f.name == "ardupilot"
                        else "Arming denied: system not ready (estimator settling)")
            if getattr(f, "unarmable_modes", ()) and self.mode in f.unarmable_modes:
                return f"Arm: Mode {self.mode.upper()} not armable"
            if self.mode == "offboard" and f.offboard_needs_setpoints and not self._setpoints_streaming():
                return "Arming denied: No offboard signal (mode OFFBOARD, no setpoints streaming)"
        if event == "takeoff":
            if f.takeoff_modes is not None and self.mode not in f.takeoff_modes:
                return f"Takeoff refused: mode {self.mode.upper()}, needs {'/'.join(sorted(f.takeoff_modes)).upper()}"
            if not (math.isfinite(self.takeoff_alt_m) and self.takeoff_alt_m > 0.0):
                return "Takeoff refused: altitude must be above home"
            if self.takeoff_alt_m > self.ceiling_m:
                return (f"Takeoff refused: altitude {self.takeoff_alt_m:.1f} m is above the geofence ceiling "
                        f"{self.ceiling_m:.1f} m")
        if event == "auto" and (why := self._auto_refusal()):
            return why
        if event == "offboard" and f.offboard_needs_setpoints and not self._setpoints_streaming():
            return "Offboard refused: no setpoints streaming (send SET_POSITION_TARGET first)"
        return None

    def _auto_refusal(self) -> str | None:
        """Why the mission mode cannot be entered now (ModeAuto::init; PX4's auto_mission_available), or None."""
        items = self.missions.held(MISSION)[self.flavour.auto_policy(self.params).first_seq:]
        if not items:
            return f"Mode change refused: {self.flavour.mission_mode.upper()} needs a mission (none is held)"
        if self.flavour.name == "ardupilot" and self.phase == P.ARMED:
            first_nav = next((i.command for i in items if i.command < M.MAV_CMD_NAV_LAST), None)
            if first_nav != M.MAV_CMD_NAV_TAKEOFF:
                return "Auto: Missing Takeoff Cmd"
        return None

    def _auto_executor(self) -> AutoMission:
        """The mission executor, built on first use and given the held items again after an upload."""
        if self.auto is None:
            self.auto = AutoMission(self.missions.held(MISSION), self.flavour.auto_policy(self.params), self.home)
            self.auto.set_current(self.missions.current_seq)  # a set-current before AUTO is the start point
            self._auto_version = self.missions.version
        elif self._auto_version != self.missions.version:
            self.auto.replace_items(self.missions.held(MISSION))
            self._auto_version = self.missions.version
        return self.auto

    @property
    def _auto_waiting(self) -> bool:
        """ArduPilot in AUTO on the ground before MISSION_START or a take-off (Copter::update_auto_armed)."""
        return self.flavour.name == "ardupilot" and not self.auto_armed and self.vehicle.on_ground

    def _auto_command(self) -> Command:
        """One step of the mission in AUTO: its target for the position controller, its messages out."""
        v, run = self.vehicle, self._auto_executor()
        if self._auto_waiting:
            return Command(velocity_ned=(0.0, 0.0, 0.5))  # ArduPilot's motors wait for auto_armed (MISSION_START)
        step = self._auto_step = run.step(self.t_s, v)
        self.missions.current_seq = step.current_seq
        self.missions.mission_state = M.MISSION_STATE_COMPLETE if run.finished else M.MISSION_STATE_ACTIVE
        self._emit([M.MAVLink_mission_item_reached_message(seq) for seq in step.reached])
        for text in step.texts:
            self._say(M.MAV_SEVERITY_INFO, text)
        if step.request == "rtl":  # PX4: the RTL item hands over to Return mode, which ends the mission
            self.fire("rtl", "mission RTL item", "rtl")
        elif step.request == "touchdown":
            self.fire("touchdown", "mission landed")
        return Command(step.position_ned, step.velocity_ned, max_speed_m_s=step.max_speed_m_s)

    def _setpoints_streaming(self) -> bool:
        """PX4: a setpoint came within COM_OF_LOSS_T (what OFFBOARD needs, to enter it or to arm in it)."""
        loss = self.flavour.offboard_loss(self.params)
        return loss is not None and self.t_s - self.last_setpoint_t_s <= loss[0]

    def _enter(self, prev: AutopilotState) -> None:
        v = self.vehicle
        if self.phase == P.AUTO:
            self._auto_executor().enter(self.t_s, v)
        elif prev == P.AUTO and self.auto is not None and not self.auto.finished:
            self.missions.mission_state = M.MISSION_STATE_PAUSED  # left mid-mission: resumed on re-entry
        if self.phase == P.DISARMED:
            self.auto_armed = False
            if self.auto is not None:
                self.auto.disarmed()
                self.missions.current_seq, self.missions.mission_state = self.auto.shown_seq(), None
        if self.phase == P.ARMED:
            self.crashed = False
            if prev == P.DISARMED:  # a new flight: its moving obstacles count from its own lift-off
                self.world.clock = geometry.ObstacleClock()
        elif self.phase == P.TAKEOFF:
            self.hold_ned = (v.north_m, v.east_m, -self.takeoff_alt_m)
            if prev in (P.ARMED, P.LANDED):
                # every stream and the position controller's cycle start again with the climb: its frames then
                # sample the same climb, and the controller updates at the same steps of it, whenever the wall clock
                # let the take-off (a MAVSDK call) and the stream requests arrive; so a flight in lockstep is the
                # same flight each time it is flown (sim/lockstep.py)
                self.due = dict.fromkeys(self.intervals, self.t_s)
                v.restart_control()
        elif self.phase in (P.HOLD, P.OFFBOARD, P.LAND, P.RTL):
            # Hold where the take-off was heading, or where the vehicle is now.
            self.hold_ned = self.hold_ned if prev == P.TAKEOFF else v.position
            if self.phase == P.RTL:
                self.hold_ned = (0.0, 0.0, min(v.down_m, -2.0))
            if self.phase == P.OFFBOARD and not self.flavour.offboard_needs_setpoints:
                self.setpoint = None  # ArduPilot: entering GUIDED holds until the first target

    def _timers(self, t: float) -> None:
        v, f = self.vehicle, self.flavour
        age = t - self.phase_t_s
        if self.phase == P.ARMED and age >= f.preflight_disarm_s(self.params):
            self._say(M.MAV_SEVERITY_INFO, "Disarming: no takeoff after arming")
            self.fire("idle_timeout", "no takeoff after arming")
        elif self.phase == P.AUTO and self._auto_waiting and age >= f.preflight_disarm_s(self.params):
            # ArduPilot's AUTO on the ground waiting for MISSION_START disarms as any landed mode does
            self._say(M.MAV_SEVERITY_INFO, "Disarming: no takeoff after arming")
            self.fire("disarm", "no takeoff after arming")
        elif self.phase == P.LANDED and age >= f.land_disarm_s(self.params):
            self.fire("idle_timeout", "landed")
        elif self.phase == P.TAKEOFF and v.altitude_m >= self.takeoff_alt_m - 0.1:
            self.fire("reached", "take-off altitude reached")
        elif self.phase == P.LAND and v.on_ground:
            self.fire("touchdown", "touchdown")
        elif self.phase == P.RTL and math.hypot(v.north_m, v.east_m) < 0.5:
            self.fire("home", "home reached")
        elif self.phase in (P.OFFBOARD, P.HOLD) and f.name == "px4" and not self.faults.injected.estimate_valid(t):
            # PX4's commander: offboard position control with an invalid local position is an offboard loss
            # (HealthAndArmingChecks/checks/offboardCheck.cpp), and its action, Hold, needs a position, as the Hold it
            # would be in does: the mode fallback without one is Descend, a land on the altitude estimate alone
            self._say(M.MAV_SEVERITY_CRITICAL, "Failsafe: no valid local position, action descend")
            self.fire("land", "position estimate lost: descend")
        elif self.phase == P.OFFBOARD:
            loss = f.offboard_loss(self.params)
            if loss is not None and t - self.last_setpoint_t_s > loss[0]:
                self._say(M.MAV_SEVERITY_CRITICAL, f"Failsafe: offboard signal lost, action {loss[1]}")
                self.fire(loss[1], "offboard loss failsafe", None)
            sp, timeout = self.setpoint, f.velocity_timeout_s(self.params)
            if sp and sp.velocity_ned and any(sp.velocity_ned) and timeout is not None and t - sp.t_s > timeout:
                # a stale velocity target becomes a zero one (mode_guided.cpp velaccel_control_run and
                # posvelaccel_control_run zero the velocity and acceleration targets after GUID_TIMEOUT): without a
                # position the vehicle brakes where it is; with one, the controller's target, moved on by the
                # velocity until now, moves no further and the vehicle stops there, not where the message said
                self.setpoint = replace(sp, velocity_ned=(0.0, 0.0, 0.0))

    def _reboot(self, silent_s: float) -> None:
        """A restart: the motors stop (in the air the vehicle falls), nothing is heard or sent for silent_s,
        then it is back as after power-on: disarmed, its boot mode, default streams, no targets, a new boot time.
        Parameters are kept (they live in flash)."""
        t = self.t_s
        self.truth.add_event("mode_changes", ModeChange(round(t, 4), str(self.phase), str(P.DISARMED),
                                                        self.flavour.boot_mode, "autopilot reboot"))
        self.phase, self.mode, self.phase_t_s = P.DISARMED, self.flavour.boot_mode, t
        self.mode_after_disarm = self.flavour.boot_mode
        self.boot_t_s, self.silent_until_s = t, t + silent_s  # powered on now, heard once it has booted
        self.setpoint, self.last_setpoint_t_s, self.speed_limit_m_s, self.takeoff_alt_m = None, -math.inf, None, 0.0
        self.auto, self.auto_armed = None, False  # the mission is kept (in storage), where it was flown is not
        self.hold_ned = self.vehicle.position
        self.vehicle.controller = self.flavour.controller(self.params)
        streams = self.flavour.default_streams(self.mission)
        self.intervals = {mid: 1.0 / hz for mid, hz in streams.items()}
        self.due = dict.fromkeys(self.intervals, t + silent_s)
        self._last_heartbeat = None
        self._out = []

    def announce(self, severity: int, text: str) -> list[Msg]:
        """A STATUSTEXT of the sim's own (the protocol's: signing), as messages to send now."""
        self._say(severity, text)
        return self._flush()

    # ---- the geofence -------------------------------------------------------------------------

    @property
    def ceiling_m(self) -> float:
        """The geofence's ceiling above home, m (inf: none)."""
        return self.flavour.fence_ceiling_m(self.params) if self.flavour.fence_enabled(self.params) else math.inf

    def outside_fence(self, north_m: float | None, east_m: float | None, down_m: float | None) -> str | None:
        """Why a point (local NED; None: that axis not given) lies outside the geofence, or None."""
        if not self.flavour.fence_enabled(self.params):
            return None
        if north_m is not None and east_m is not None:
            why = self.mission.geofence_breach(self.world.to_world(north_m, east_m), self.params["SIM_FENCE_MARGIN"])
            if why is not None:
                return why
        if down_m is not None and -down_m > self.ceiling_m:
            return f"altitude {-down_m:.6g} m is above the geofence ceiling {self.ceiling_m:g} m"
        return None

    def _outside_fence_now(self, v: Vehicle) -> str | None:
        """`outside_fence` for the vehicle where it is, asked at every physics step: within the slack of the last
        full test (`Mission.geofence_slack_m`), with the same parameters, only the ceiling is tested again."""
        point = self.world.to_world(v.north_m, v.east_m)
        clear = self._fence_clear
        if (clear is not None and clear[2] == self.params.version and math.dist(point, clear[0]) < clear[1]
                and -v.down_m <= clear[3]):
            return None
        why = self.outside_fence(v.north_m, v.east_m, v.down_m)
        self._fence_clear = None if why is not None or not self.flavour.fence_enabled(self.params) else \
            (point, self.mission.geofence_slack_m(point, self.params["SIM_FENCE_MARGIN"]), self.params.version,
             self.ceiling_m)
        return why

    def _fence(self, t: float) -> None:
        """A breach by momentum (or a velocity target): the flavour's fence action, once until back inside."""
        if self.phase not in (P.TAKEOFF, P.HOLD, P.OFFBOARD, P.AUTO) or self.crashed:
            self._fence_breached = False
            return
        v = self.vehicle
        why = self._outside_fence_now(v)
        if why is None:
            self._fence_breached = False
            return
        if self._fence_breached:
            return
        self._fence_breached = True
        self.truth.dropped["fence_breach"] += 1
        event = self.flavour.fence_action(self.params)
        self._say(M.MAV_SEVERITY_CRITICAL, f"Geofence breached: {why}; action {event or 'warn only'}")
        if event is not None:
            self.fire(event, "geofence breach")

    def _collide(self, contact: Contact, speed: float | None = None) -> None:
        v = self.vehicle
        if speed is None:
            speed = math.sqrt(v.vn ** 2 + v.ve ** 2 + v.vd ** 2)
        self.truth.collisions.append(Impact(round(self.t_s, 4), contact.obstacle, contact.point[0],
                                               contact.point[1], v.north_m, v.east_m, v.altitude_m, speed))
        v.stop()
        self.crashed = True
        self._say(M.MAV_SEVERITY_CRITICAL, f"Collision with {contact.obstacle} at x={contact.point[0]:.1f} "
                  f"y={contact.point[1]:.1f} alt={v.altitude_m:.1f} m, {speed:.1f} m/s: disarmed")
        if self.phase != P.DISARMED:
            self.fire("collision", f"collision with {contact.obstacle}")

    def _command(self) -> Command:
        v = self.vehicle
        if self.phase == P.DISARMED:
            return Command(motors=False)
        if self.phase in (P.ARMED, P.LANDED):
            return Command(velocity_ned=(0.0, 0.0, 0.5))  # idle on the ground
        if self.phase == P.LAND:
            return Command((self.hold_ned[0], self.hold_ned[1], v.down_m),
                           (0.0, 0.0, self.flavour.land_speed_m_s(self.params)))
        if self.phase == P.AUTO:
            return self._auto_command()
        if self.phase == P.OFFBOARD and self.setpoint is not None:
            sp = self.setpoint
            pos = sp.position_ned
            if pos is not None and pos[2] is None:
                # an axis with no position target flies its velocity: on the vertical (the sim's own
                # cascade) a target at the vehicle's own height, plus the feed-forward, is exactly that
                pos = (pos[0], pos[1], v.down_m)
            return Command(pos, sp.velocity_ned or (0.0, 0.0, 0.0), sp.yaw_rad,
                           max_speed_m_s=self.speed_limit_m_s)
        return Command(self.hold_ned, max_speed_m_s=self.speed_limit_m_s)

    # ---- messages in ---------------------------------------------------------------------

    def handle(self, msg: Msg, t_s: float | None = None) -> list[Msg]:
        """One decoded message in (at the current simulated time, or first advanced to t_s)."""
        if t_s is not None:
            self.step(t_s)
        if self.rebooting:
            return []
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.sysid):
            return []  # addressed to another system
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid:
            return []  # our own echo (MAVSDK shares sysid 1, but never compid 1)
        kind = msg.get_type()
        handler = self._on_mission if kind.startswith("MISSION_") else getattr(self, "_on_" + kind.lower(), None)
        if handler is not None:
            try:
                handler(msg)
            except (ArithmeticError, ValueError, TypeError, KeyError, IndexError) as err:
                # a field no check foresaw: the message is dropped and counted (the fuzz tests require zero),
                # the vehicle flies on as it was
                self._refuse("handler_error", f"{kind} ignored: {type(err).__name__}")
        return self._flush()

    def _reply_to(self, msg: Msg) -> tuple[int, int]:
        return msg.get_srcSystem(), msg.get_srcComponent()

    def _on_command_long(self, msg: Msg) -> None:
        if getattr(msg, "target_component", 0) not in (0, self.compid):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command_in(msg, msg.command, p)

    def _on_command_int(self, msg: Msg) -> None:
        if getattr(msg, "target_component", 0) not in (0, self.compid):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command_in(msg, msg.command, p)

    def _command_in(self, msg: Msg, command: int, p: list[float]) -> None:
        after: list[Msg] = []
        try:
            result, why, after = self._run_command(command, p)
        except (ValueError, OverflowError) as err:  # NaN where a number was needed, and the like
            result, why = M.MAV_RESULT_DENIED, f"command {command}: {err}"
        if result is None:  # the module that would answer is not running: no one answers
            self.truth.dropped["command_unanswered"] += 1
            return
        sysid, compid = self._reply_to(msg)
        self._emit(M.MAVLink_command_ack_message(command, result, 0, 0, sysid, compid))
        if result != M.MAV_RESULT_ACCEPTED:
            self.truth.dropped["command_" + ("denied" if result == M.MAV_RESULT_DENIED else "unsupported")] += 1
        if why:
            self._warn(why, M.MAV_SEVERITY_WARNING if result == M.MAV_RESULT_DENIED else M.MAV_SEVERITY_INFO)
        self._emit(after)

    def _run_command(self, command: int, p: list[float]) -> tuple[int | None, str | None, list[Msg]]:
        """(MAV_RESULT or None for no answer at all, a reason to print, messages to send after the ACK)."""
        ok, denied = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]) or round(p[0]) not in (0, 1):  # PX4: "Unsupported ARM_DISARM param"
                return denied, f"Unsupported ARM_DISARM param: {p[0]:.3f}", []
            self._force = as_int(p[1]) in (FORCE_ARM, FORCE_DISARM)
            if round(p[0]) == 1:
                why = self.fire("arm", "arm command")
                if why is None and self.mode == "offboard" and self.flavour.offboard_needs_setpoints:
                    self.fire("offboard", "armed in offboard")  # PX4 takes off toward the setpoint
                elif why is None and self.mode == self.flavour.mission_mode:
                    self.fire("auto", "armed in mission", self.mode)  # PX4 takes off into its mission
            elif self.phase in AIRBORNE and not (self.phase == P.AUTO and self.vehicle.on_ground):
                why = self.fire("kill", "forced disarm") if as_int(p[1]) == FORCE_DISARM else (
                    "Disarm refused: vehicle is flying (force with param2 21196)")
            elif self.phase == P.DISARMED:
                why = None
            else:
                why = self.fire("disarm", "disarm command")
            self._force = False
            return (denied, why, []) if why else (ok, None, [])
        if command == M.MAV_CMD_NAV_TAKEOFF:
            before, self.takeoff_alt_m = self.takeoff_alt_m, self.flavour.takeoff_altitude_m(self.params, p[6],
                                                                                             self.home[2])
            why = self.fire("takeoff", "takeoff command", "takeoff" if self.flavour.name == "px4" else None)
            if why:
                self.takeoff_alt_m = before  # a refused command changes nothing
            else:
                self.auto_armed = True  # ArduPilot's Mode::do_user_takeoff sets it
            return self._result(why)
        if command == M.MAV_CMD_NAV_LAND:
            return self._result(self.fire("land", "land command", "land"))
        if command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._result(self.fire("rtl", "rtl command", "rtl"))
        if command == M.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return denied, f"Mode change refused: mode {p[0]}/{p[1]} is not a number", []
            return self._result(self._set_mode(p[0], p[1], p[2] if math.isfinite(p[2]) else 0.0))
        if command == M.MAV_CMD_DO_CHANGE_SPEED:  # param2: m/s, -1 no change, -2 the default (MAVLink)
            if p[1] == -2.0:
                self.speed_limit_m_s = None
            elif p[1] != -1.0:
                if not (math.isfinite(p[1]) and p[1] > 0):
                    return denied, f"Speed change refused: {p[1]} m/s", []
                self.speed_limit_m_s = p[1]  # above the vehicle's own limit it changes nothing
            return ok, None, []
        if command == M.MAV_CMD_MISSION_START:
            return self._mission_start(p)
        if command == M.MAV_CMD_DO_SET_MISSION_CURRENT and self.flavour.name == "px4":
            # no module of PX4 handles it (none at 752ecd3, the SIH build of docs/sitl.md): Commander's default
            # answer, and the item stays; PX4 takes MISSION_SET_CURRENT, or MISSION_START with param1 = seq
            return M.MAV_RESULT_UNSUPPORTED, None, []
        if command == M.MAV_CMD_DO_SET_MISSION_CURRENT:
            return self._set_mission_current(p)
        if command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return denied, f"Message interval refused: {p[0]}, {p[1]} us", []
            return self._set_interval(as_int(p[0], -1), p[1])
        if command == M.MAV_CMD_REQUEST_MESSAGE:
            reply = self.build(as_int(p[0], -1))
            return (ok, None, [reply]) if reply else (M.MAV_RESULT_UNSUPPORTED, None, [])
        if command == M.MAV_CMD_GET_HOME_POSITION:
            return ok, None, [self.build(M.MAVLINK_MSG_ID_HOME_POSITION)]
        if command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return ok, None, [self.build(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)]
        if command == M.MAV_CMD_INJECT_FAILURE and "SYS_FAILURE_EN" in self.params:  # PX4's; ArduPilot has none
            if not self.params["SYS_FAILURE_EN"]:  # PX4's mavlink_receiver.cpp: DENIED unless enabled
                return denied, "Failure injection disabled (SYS_FAILURE_EN 0)", []
            # PX4 rounds each parameter: int(p + 0.5); the instance (param3) is ignored, the sim has one of each
            unit, kind = as_int(p[0] + 0.5, -1), as_int(p[1] + 0.5, -1)
            return self.faults.injected.inject(unit, kind, self.t_s), None, []
        if (device := self.flavour.device_answer(command, p, self.params)) is not None:
            return device.result, device.text, []  # a gripper, servo, camera, ... (sim/px4.py, sim/ardupilot.py)
        return M.MAV_RESULT_UNSUPPORTED, None, []

    _force = False

    def _mission_start(self, p: list[float]) -> tuple[int, str | None, list[Msg]]:
        """MAV_CMD_MISSION_START. PX4 (Commander::handle_command, Navigator::run): param1 the first item (-1: the
        current one), switches to Mission and arms. ArduPilot (GCS_MAVLINK_Copter::handle_MAV_CMD_MISSION_START):
        param1 and param2 must be 0; sets AUTO and auto_armed (it does not arm)."""
        denied, mode = M.MAV_RESULT_DENIED, self.flavour.mission_mode
        if self.flavour.name == "ardupilot":
            if p[0] != 0.0 or p[1] != 0.0:
                return denied, "Mission start refused: param1 and param2 must be 0", []
            why = self._set_mode_named(mode)
            if why:
                return M.MAV_RESULT_FAILED, why, []
            self.auto_armed = True
            return M.MAV_RESULT_ACCEPTED, None, []
        count = len(self.missions.held(MISSION))
        if not count:
            return denied, "Mission start denied! No valid mission", []
        if not (math.isfinite(p[0]) and -1 <= p[0] < count):
            return denied, f"Mission start denied: item {p[0]} of {count}", []
        if p[0] >= 0:
            self._auto_executor().set_current(int(p[0]))
        self.mode_after_disarm = mode  # chosen, as a mode command would: a disarm comes back to it
        if self.phase == P.DISARMED:
            why = self.fire("arm", "mission start")
            if why:
                return denied, why, []
        if self.phase == P.ARMED or self.phase in AIRBORNE:
            why = self.fire("auto", "mission start", mode)
            if why:
                return denied, why, []
        return M.MAV_RESULT_ACCEPTED, None, []

    def _set_mission_current(self, p: list[float]) -> tuple[int, str | None, list[Msg]]:
        """ArduPilot's MAV_CMD_DO_SET_MISSION_CURRENT (PX4 answers it UNSUPPORTED, see `_command`): param1 the
        item, param2 1 resets the jump counters (GCS_MAVLINK::handle_command_do_set_mission_current): an item past
        the count DENIED; MISSION_CURRENT follows the ACK. In AUTO the vehicle turns for the item at once; else it
        is where the mission resumes."""
        if not (math.isfinite(p[0]) and math.isfinite(p[1])) or p[1] not in (0.0, 1.0) or p[0] < 0:
            return M.MAV_RESULT_DENIED, f"Set mission current refused: {p[0]}, {p[1]}", []
        count, run = len(self.missions.held(MISSION)), self._auto_executor()
        seq = int(p[0])
        if seq >= count:
            return M.MAV_RESULT_DENIED, f"Set mission current refused: item {seq} of {count}", []
        seq = max(seq, 1)  # AP_Mission::set_current_cmd: 0 is home, item 1 flies
        if not run.set_current(seq, reset_jumps=p[1] == 1.0):
            return M.MAV_RESULT_FAILED, f"Set mission current failed: item {seq} of {count}", []
        self.missions.current_seq = run.shown_seq()
        return M.MAV_RESULT_ACCEPTED, None, [self.missions.current_message()]

    def _result(self, why: str | None) -> tuple[int, str | None, list[Msg]]:
        return (M.MAV_RESULT_DENIED, why, []) if why else (M.MAV_RESULT_ACCEPTED, None, [])

    def _set_mode(self, base: float, custom: float, sub: float) -> str | None:
        mode = self.flavour.decode_mode(base, custom, sub)
        if mode is None:
            return f"Mode change refused: unknown mode {int(custom)}/{int(sub)}"
        return self._set_mode_named(mode)

    def _set_mode_named(self, mode: str) -> str | None:
        if mode == self.flavour.mission_mode and (why := self._auto_refusal()):
            return why
        if self.phase == P.ARMED and mode == self.flavour.mission_mode:
            why = self.fire("auto", "mode command", mode)  # armed on the ground: into the mission's take-off
        elif self.phase in ON_GROUND and mode in self.flavour.ground_modes:
            if mode != self.mode:
                self.truth.mode_changes.append(ModeChange(round(self.t_s, 4), str(self.phase), str(self.phase),
                                                          mode, "mode command"))
            self.mode = mode
            why = None
        else:
            event = self.flavour.mode_event.get(mode)
            if event is None:
                return f"Mode change refused: {mode.upper()} is not simulated"
            why = self.fire(event, "mode command", mode)
        if why is None and mode in (self.flavour.disarm_returns_to or ()):
            self.mode_after_disarm = mode
        return why

    def _on_set_mode(self, msg: Msg) -> None:
        """The SET_MODE message (pymavlink's set_mode for ArduPilot); answered like the real ones,
        with a COMMAND_ACK whose command is the message id 11."""
        custom = msg.custom_mode
        if self.flavour.name == "px4":  # main << 16 | sub << 24, as in the heartbeat
            why = self._set_mode(msg.base_mode, (custom >> 16) & 0xFF, (custom >> 24) & 0xFF)
        else:
            why = self._set_mode(msg.base_mode, custom, 0)
        sysid, compid = self._reply_to(msg)
        result = M.MAV_RESULT_DENIED if why else M.MAV_RESULT_ACCEPTED
        self._emit(M.MAVLink_command_ack_message(M.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, sysid, compid))
        if why:
            self.truth.dropped["command_denied"] += 1
            self._warn(why)

    def _set_interval(self, msg_id: int, interval_us: float) -> tuple[int, str | None, list[Msg]]:
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:  # PX4 and ArduPilot keep their heartbeat: a GCS must see them
            return M.MAV_RESULT_DENIED, "Interval refused: HEARTBEAT stays at 1 Hz", []
        if self.build(msg_id) is None and msg_id not in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                                          M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            return M.MAV_RESULT_UNSUPPORTED, None, []
        if interval_us < 0:
            self.intervals[msg_id] = 0.0  # -1: stop it
        elif interval_us == 0:  # 0: the default rate (what this flavour streams, else 4 Hz)
            hz = self.flavour.default_streams(self.mission).get(msg_id, 4.0)
            self.intervals[msg_id] = 1.0 / hz
        else:
            self.intervals[msg_id] = max(interval_us * 1e-6, 1.0 / MAX_STREAM_HZ)
        self.due[msg_id] = self.t_s
        return M.MAV_RESULT_ACCEPTED, None, []

    def _on_request_data_stream(self, msg: Msg) -> None:
        for mid in self.flavour.stream_group(msg.req_stream_id):
            on = msg.start_stop and msg.req_message_rate > 0
            self.intervals[mid] = 1.0 / min(msg.req_message_rate, MAX_STREAM_HZ) if on else 0.0
            self.due[mid] = self.t_s

    def _on_set_position_target_local_ned(self, msg: Msg) -> None:
        self.truth.setpoints.arrived(self.t_s, self.phase == P.OFFBOARD)  # what the vehicle saw of the stream
        if self.flavour.name == "ardupilot" and self.phase != P.OFFBOARD:
            return  # ArduPilot takes targets in GUIDED only (and looks at nothing else first)
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            self._refuse_target("setpoint_frame", f"Setpoint refused: frame {msg.coordinate_frame}, only LOCAL_NED (1)")
            return
        sp, reason, why = self._read_target(msg)
        if reason:
            self._refuse_target(reason, f"Setpoint refused: {why}")
            return
        if sp is None:
            return  # acceleration-only or attitude targets are not simulated
        if sp.position_ned is not None and (off := self._estimate_offset()) != (0.0, 0.0, 0.0):
            # the target is in the estimate's frame, which a GPS glitch shifted: the vehicle's is the true one
            sp = replace(sp, position_ned=tuple(None if p is None else p - o
                                                for p, o in zip(sp.position_ned, off, strict=True)))
        if sp.position_ned is not None and (out := self.outside_fence(*sp.position_ned)):
            self._refuse_target("setpoint_outside_fence", f"Setpoint refused: {out}")
            return
        self.setpoint = sp
        self.last_setpoint_t_s = self.t_s

    def _read_target(self, msg: Msg) -> tuple[PositionTarget | None, str | None, str | None]:
        """(the setpoint, None, None), (None, None, None) when nothing in it is simulated, or (None, reason, why)."""
        mask, f = msg.type_mask, self.flavour
        raw_pos, raw_vel = (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)
        if f.setpoint_mask_per_axis:  # PX4: bit i ignores position axis i, bit 3 + i velocity axis i
            pos = [None if mask & (1 << i) else raw_pos[i] for i in range(3)]
            vel = [None if mask & (8 << i) else raw_vel[i] for i in range(3)]
        else:  # ArduPilot: any bit of a group ignores the group
            pos = [None] * 3 if mask & 0b111 else list(raw_pos)
            vel = [None] * 3 if mask & 0b111000 else list(raw_vel)
        used = [x for x in pos + vel if x is not None]
        if not used:
            return None, None, None
        if any(math.isinf(x) for x in used) or (not f.nan_is_unset and any(math.isnan(x) for x in used)):
            return None, "setpoint_not_finite", "not finite"
        if f.nan_is_unset:  # PX4: a NaN is "not set", as if the type_mask ignored it
            pos = [None if x is not None and math.isnan(x) else x for x in pos]
            vel = [None if x is not None and math.isnan(x) else x for x in vel]
        if any(x is not None and abs(x) > MAX_TARGET_SPEED_M_S for x in vel):
            return None, "setpoint_out_of_range", f"velocity above {MAX_TARGET_SPEED_M_S:g} m/s"
        # PositionControl::_inputValid: every axis has a target, and x and y come in pairs
        if ((pos[0] is None) != (pos[1] is None) or (vel[0] is None) != (vel[1] is None)
                or (pos[0] is None and vel[0] is None) or (pos[2] is None and vel[2] is None)):
            return None, "setpoint_incomplete", "an axis has no target"
        yaw = None if mask & 0x400 or not math.isfinite(msg.yaw) else msg.yaw  # no yaw: keep the heading
        position = None if pos == [None, None, None] else (pos[0], pos[1], pos[2])
        velocity = None if vel == [None, None, None] else tuple(0.0 if x is None else x for x in vel)
        return PositionTarget(position, velocity, yaw, self.t_s), None, None

    def _refuse_target(self, reason: str, why: str) -> None:
        """A refused target is no setpoint (the offboard-loss timer runs on); a vehicle under external control stops
        and holds where it is (PX4's "Failsafe: stop and wait", ArduPilot's "input is not valid so stop")."""
        self._refuse(reason, why)
        if self.phase == P.OFFBOARD:
            self.setpoint = PositionTarget(None, (0.0, 0.0, 0.0), None, self.t_s)

    def _on_param_request_list(self, msg: Msg) -> None:
        for name in self.params.names:
            self._emit(self._param_value(name))

    def _on_param_request_read(self, msg: Msg) -> None:
        name = msg.param_id if msg.param_index < 0 else None
        if name is None and 0 <= msg.param_index < len(self.params.names):
            name = self.params.names[msg.param_index]
        if name in self.params:
            self._emit(self._param_value(name))

    def _on_param_set(self, msg: Msg) -> None:
        name = msg.param_id
        if name not in self.params:
            self._refuse("param_unknown", f"Param set refused: unknown parameter {printable(name)}")
            return
        try:
            self.params.set(name, self.params.from_wire(name, msg.param_value, msg.param_type))
            if name in self.flavour.controller_params:  # takes effect at once; its shaping state starts again
                self.vehicle.controller = self.flavour.controller(self.params)
            if self.auto is not None:  # the mission's radius and speeds, at once too
                self.auto.policy = self.flavour.auto_policy(self.params)
        except ParamError as err:
            self._refuse("param_out_of_range", f"Param set refused: {err}")
        self._emit(self._param_value(name))  # echo the value now held, changed or not

    def _param_value(self, name: str) -> Msg:
        return M.MAVLink_param_value_message(name.encode(), self.params.wire_value(name),
                                             self.params.defs[name].type, len(self.params.names),
                                             self.params.index(name))

    def _on_mission(self, msg: Msg) -> None:
        out = self.missions.handle(msg, self.t_s)
        self._emit(out)
        if msg.get_type() == "MISSION_SET_CURRENT" and any(m.get_type() == "MISSION_CURRENT" for m in out):
            # taken: in AUTO the vehicle turns for it at once, else the mission resumes there (ArduPilot: seq 0
            # is item 1 and resets the jump counters, AP_Mission::set_current_cmd)
            self._auto_executor().set_current(self.missions.current_seq, reset_jumps=msg.seq == 0)

    def _on_timesync(self, msg: Msg) -> None:
        if msg.tc1 == 0:  # a request: answer with our time, echoing theirs
            self._emit(M.MAVLink_timesync_message(int(self.boot_s * 1e9), msg.ts1))

    def _on_ping(self, msg: Msg) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            sysid, compid = self._reply_to(msg)
            self._emit(M.MAVLink_ping_message(msg.time_usec, msg.seq, sysid, compid))

    # ---- messages out --------------------------------------------------------------------

    def _heartbeat_state(self) -> tuple[int, int, int]:
        armed = self.phase != P.DISARMED
        base = self.flavour.base_mode | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        status = M.MAV_STATE_ACTIVE if armed else M.MAV_STATE_STANDBY
        return base, self.flavour.custom_mode(self.mode), status

    def landed_state(self) -> int:
        return {P.TAKEOFF: M.MAV_LANDED_STATE_TAKEOFF, P.LAND: M.MAV_LANDED_STATE_LANDING,
                P.HOLD: M.MAV_LANDED_STATE_IN_AIR, P.OFFBOARD: M.MAV_LANDED_STATE_IN_AIR,
                P.RTL: M.MAV_LANDED_STATE_IN_AIR, P.AUTO: self._auto_landed_state()}.get(self.phase,
                                                                        M.MAV_LANDED_STATE_ON_GROUND)

    def _auto_landed_state(self) -> int:
        step = self._auto_step
        if step is None or self.phase != P.AUTO:
            return M.MAV_LANDED_STATE_IN_AIR
        if step.landing:
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_TAKEOFF if step.climbing else M.MAV_LANDED_STATE_IN_AIR

    def _estimate_offset(self) -> tuple[float, float, float]:
        """(n, e, d) m the position estimate is off the truth now (GPS jumps and injected GPS faults)."""
        return self.faults.position_offset(self.t_s, self.vehicle.position, self.home[0])

    def lat_lon(self) -> tuple[float, float]:
        """Degrees: the local position about home (the EKF origin), by PX4's projection (companion/world/geodesy.py)."""
        dn, de, _ = self._estimate_offset()  # a GPS glitch moves the estimate, not the vehicle
        return geodesy.Reference(self.home[0], self.home[1]).reproject(self.vehicle.north_m + dn,
                                                                       self.vehicle.east_m + de)

    def build(self, msg_id: int) -> Msg | None:
        """A message of this id describing the current state, or None if the sim has no such message."""
        v, t = self.vehicle, self.boot_s
        ms, us = int(t * 1e3), int(t * 1e6)
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            base, custom, status = self._heartbeat_state()
            return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, self.flavour.autopilot_type, base, custom,
                                               status, 3)
        if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            health = SENSORS | (PREARM_BIT if self.ready else 0)
            return M.MAVLink_sys_status_message(SENSORS | PREARM_BIT, SENSORS | PREARM_BIT, health, 200, 16000, -1,
                                                100, 0, 0, 0, 0, 0, 0)
        if msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state())
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            roll, pitch = v.attitude()
            return M.MAVLink_attitude_message(ms, roll, pitch, v.yaw_rad, 0.0, 0.0, 0.0)
        if msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            if not self.ready and not self.flavour.position_before_ready or \
                    not self.faults.injected.estimate_valid(self.t_s):
                return None  # ArduPilot: no position before the EKF origin is set; PX4 sends only a valid one
            if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                dn, de, dd = self._estimate_offset()
                return M.MAVLink_local_position_ned_message(ms, v.north_m + dn, v.east_m + de, v.down_m + dd,
                                                            v.vn, v.ve, v.vd)
            lat, lon = self.lat_lon()
            hdg = int(round(math.degrees(v.yaw_rad) * 100)) % 36000
            return M.MAVLink_global_position_int_message(
                ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((self.home[2] + v.altitude_m) * 1e3)),
                int(round(v.altitude_m * 1e3)), int(round(v.vn * 100)), int(round(v.ve * 100)),
                int(round(v.vd * 100)), hdg)
        if msg_id == M.MAVLINK_MSG_ID_ALTITUDE:
            amsl = self.home[2] + v.altitude_m
            return M.MAVLink_altitude_message(us, amsl, amsl, v.altitude_m, v.altitude_m, math.nan, v.altitude_m)
        if msg_id == M.MAVLINK_MSG_ID_VFR_HUD:
            speed = math.hypot(v.vn, v.ve)
            heading = int(round(math.degrees(v.yaw_rad))) % 360
            return M.MAVLink_vfr_hud_message(speed, speed, heading, 50 if self.phase in AIRBORNE else 0,
                                             self.home[2] + v.altitude_m, -v.vd)
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:  # home is the spawn point: the local origin
            lat, lon, alt = self.home
            return M.MAVLink_home_position_message(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                   int(round(alt * 1e3)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                                   0.0, 0.0, 0.0, us)
        if msg_id == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:  # the origin of LOCAL_POSITION_NED: the same point
            lat, lon, alt = self.home
            return M.MAVLink_gps_global_origin_message(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                       int(round(alt * 1e3)), us)
        if msg_id == M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE:
            if not self.params["SIM_PRX_ENABLE"]:
                return None
            scan = self.world.sensed(self.t_s, v.north_m, v.east_m, v.altitude_m, v.yaw_rad, self.faults.sensor)
            if scan is None:
                return None  # a sensor dropout: no reading at all
            f = scan.to_obstacle_distance()
            return M.MAVLink_obstacle_distance_message(us, M.MAV_DISTANCE_SENSOR_LASER, f["distances"], f["increment"],
                                                       f["min_distance"], f["max_distance"], f["increment_f"],
                                                       f["angle_offset"], M.MAV_FRAME_BODY_FRD)
        if msg_id == M.MAVLINK_MSG_ID_MISSION_CURRENT:
            return self.missions.current_message()
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return M.MAVLink_autopilot_version_message(
                self.flavour.capabilities, self.flavour.flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                0, 0, 0x53494D0000 + self.sysid)
        return None
