"""What the flight machine does with the vehicle's frames: each heartbeat and position taken (the link heard, a
reboot, a mode change, the frame fixed, a jump, a touch of a true obstacle), the other news (home, readings,
texts), and the rule of each phase for a heartbeat and a position.

`FrameRules` is the part of `FlightMachine` (machine.py) that reacts to the vehicle: the machine's tables
`ON_NEWS`, `ON_HEARTBEAT` and `ON_POSITION` name its methods, which run on the machine's state and move it with
the machine's `_go` and `_fault`. The frames are decoded once, by `VehicleState` (vehicle.py); here they are
only read. Positions are the mission frame's (x north, y east, metres), times vehicle seconds.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.flight.offboard import ARDUPILOT_GUIDED, PX4_OFFBOARD
from companion.flight.requests import OFFBOARD_RETRY_S, OFFBOARD_TRIES
from companion.flight.vocabulary import GROUND, JUMP_WATCHED, Collision, Phase, Trigger

if TYPE_CHECKING:
    from companion.flight.guard import AutoGuard
    from companion.flight.navigator import Navigator
    from companion.flight.requests import Asked
    from companion.flight.truth import TrueObstacles
    from companion.flight.vehicle import VehicleState
    from companion.flight.vocabulary import FlightRecord, Landing, MachineOptions
    from companion.world.geometry import ObstacleClock
    from companion.world.mission import Mission

P, T = Phase, Trigger
CLIMBING_M = 0.5  # this far above the take-off point after a take-off request: the vehicle is taking off


class FrameRules:
    """The machine's rules for the vehicle's frames (a part of FlightMachine)."""

    phase: Phase
    mission: Mission
    options: MachineOptions
    vehicle: VehicleState
    nav: Navigator
    obstacles: TrueObstacles
    obstacle_clock: ObstacleClock
    record: FlightRecord
    streaming: bool
    guard: AutoGuard | None  # guarding the autopilot's own mission (guarding.py's phases)
    _asked: Asked
    _ready_setpoints: int
    _hold_at: tuple[float, float] | None
    takeoff_altitude_m: float  # the machine's: the mission's altitude, or a take-off's after a landing midway
    _hold_accepted: bool
    _landing_for: Landing | None

    def _heard(self, t: float) -> None:
        """A heartbeat or a position: the link is alive. After a silence the ticks did not catch (a vehicle whose
        clock ran on faster than ours), one longer than link_timeout_s is a lost link all the same."""
        silent_s = self.vehicle.heard(t, self.phase not in GROUND, self.options.link_timeout_s)
        if silent_s is not None:
            self._event(t, f"the link was silent for {silent_s:.1f} s")
            if silent_s > self.options.link_timeout_s:
                self._link_lost(t, silent_s, back=True)

    def _take_heartbeat(self, hb, t: float) -> bool | None:
        """A heartbeat of the autopilot's: whether the vehicle was armed before it, for the phase's rule (None:
        the flight ended on it, a lost link or a reboot)."""
        self._heard(t)
        if self.done:
            return None
        v = self.vehicle
        rebooted = v.reboot_shown(hb, t) if self.phase not in GROUND else None
        if rebooted is not None:
            self._reboot(t, rebooted)
            return None
        was_armed, mode_changed = v.take_heartbeat(hb)
        if mode_changed:
            # PX4 goes back to the mode last chosen when it disarms: OFFBOARD after our flights; it flies nothing
            why = (", disarmed: PX4 goes back to the last mode chosen when it disarms"
                   if v.flavour == "px4" and not v.armed and v.offboard else "")
            self._event(t, f"vehicle mode {v.mode}{why}")
        return was_armed

    def _take_position(self, msg, t: float) -> bool:
        """A position: whether the phase's rule runs on it (not before the frame is fixed, nor on an ending)."""
        self._heard(t)
        if self.done:
            return False
        v = self.vehicle
        jump = v.take_position(msg, t)
        self._check_positioned(t)
        if v.anchor is None:
            # armed before the frame is fixed: a vehicle `companion guard` found flying (the frame is fixed, and
            # anchored at its home, once it is positioned: guarding.py's _enter_wait_mission)
            if not v.armed or v.start_local is None:
                return False
            for note in v.anchor_here():
                self._event(t, note)
        v.place(int(msg.time_boot_ms))
        self.obstacle_clock.observe(t, v.altitude_m)
        if jump is not None and v.armed and self.phase in JUMP_WATCHED:
            # the estimate moved where the vehicle cannot have flown: everything the companion knows (its map, the
            # path) is anchored to the old one. Hold here, in the new estimate's frame (a target where the vehicle
            # says it is keeps it where it really is), and land: vertically, away from nothing it cannot see
            self._fault(t, f"the position jumped by {jump:.1f} m, further than the vehicle can fly (a GPS glitch or "
                           "an estimator reset): the obstacle map no longer lines up with it")
            return False
        if v.armed:
            self.record.airborne.append((t, v.position[0], v.position[1]))
            self._check_contact(t, v.position)
        return True

    # -- the other news -----------------------------------------------------------------------------

    def _on_home(self, msg, t: float) -> None:
        self._check_positioned(t)

    def _on_reading(self, msg, t: float) -> None:
        self.nav.read(t, *self.vehicle.reading, at=self.vehicle.position)
        if self._may(T.READINGS):
            self._readings_arrived(t)

    def _on_clock_back(self, msg, t: float) -> None:
        self._reboot(t, self.vehicle.rebooted)

    def _on_statustext(self, msg, t: float) -> None:
        severity, text = self.vehicle.statustext
        if len(self.record.statustexts) >= 1000:  # a vehicle (or a spoofer) that never stops talking: counted only
            self.record.dropped["STATUSTEXT"] += 1
            return
        self.record.statustexts.append((t, severity, text))
        if severity <= mavlink.MAV_SEVERITY_CRITICAL and self.vehicle.armed:
            self._say(f"vehicle {('EMERGENCY', 'ALERT', 'CRITICAL')[severity]}: {text}")

    def _check_found(self, t: float) -> None:
        if self._may(T.FOUND) and self._asked.connected and self.vehicle.heartbeat is not None:
            self._go(T.FOUND, t)
            self._check_positioned(t)

    def _check_positioned(self, t: float) -> None:
        if self._may(T.POSITIONED) and self.vehicle.positioned():
            self._go(T.POSITIONED, t)

    def _check_contact(self, t: float, pos: tuple[float, float], slack_m: float = 0.0) -> None:
        """The flown track against the mission's true obstacles, in every phase: a touch is a collision."""
        touched = self.obstacles.touched(pos, self.obstacle_time(t), slack_m, self.vehicle.altitude_m)
        if touched is not None:
            c = Collision(t, touched, pos[0], pos[1], self._activity())
            self.record.collisions.append(c)
            self._say(f"COLLISION: the vehicle touches {c.obstacle} at ({c.x_m:.1f}, {c.y_m:.1f}) while {c.phase}")

    def _activity(self) -> str:
        """What the vehicle is doing, in words, for messages."""
        if self.phase is P.LANDING and self._landing_for is None and self.options.on_finish == "rtl":
            return "returning to launch"
        if self.nav.returning and self.phase is P.FLYING:
            return f"returning to {self.nav.return_name}"
        return {P.FLYING: "flying the mission", P.HOLDING: "holding"}.get(self.phase, self.phase.value)

    # -- the endings a frame shows: a disarm in the air, a reboot -----------------------------------

    def _fell(self, t: float) -> None:
        """Disarmed in the air. Within one position step of a true obstacle that is a collision: the vehicle
        stops where it touched, before it reports the position that would show the touch."""
        track = self.record.airborne
        if len(track) >= 2 and not self.obstacles.in_contact:
            (_, x0, y0), (_, x1, y1) = track[-2], track[-1]
            self._check_contact(t, (x1, y1), slack_m=2.0 * math.dist((x0, y0), (x1, y1)))
        self._go(T.FELL, t)

    def _reboot(self, t: float, how: str) -> None:
        v = self.vehicle
        was = f"it was {v.altitude_m:.1f} m up" if v.armed and v.flew else "it was on the ground"
        self._go(T.REBOOTED, t, how=how, was=was)

    # -- heartbeats, by phase -----------------------------------------------------------------------

    def _heartbeat_connecting(self, t: float, was_armed: bool) -> None:
        self._check_found(t)

    def _heartbeat_selecting(self, t: float, was_armed: bool) -> None:
        if self.vehicle.armable_mode:
            self._go(T.MODE_OK, t)

    def _heartbeat_arming(self, t: float, was_armed: bool) -> None:
        if self.vehicle.armed:
            self._go(T.ARMED, t)

    def _heartbeat_airborne(self, t: float, was_armed: bool) -> None:
        if was_armed and not self.vehicle.armed:
            self._fell(t)

    def _heartbeat_starting_offboard(self, t: float, was_armed: bool) -> None:
        if self.vehicle.offboard and self._ready_setpoints > 0:
            self._go(T.OFFBOARD, t)
        else:
            self._heartbeat_airborne(t, was_armed)

    def _heartbeat_in_offboard(self, t: float, was_armed: bool) -> None:
        v = self.vehicle
        if was_armed and not v.armed:
            self._fell(t)
        elif not v.offboard and v.recently_silent(t):
            self._go(T.FAILSAFE, t, silent_s=v.silence.seconds)
        elif not v.offboard:
            self._go(T.FOREIGN_MODE, t)

    def _heartbeat_finishing(self, t: float, was_armed: bool) -> None:
        if self.vehicle.armed:
            self._holding(t)
        else:
            self._heartbeat_airborne(t, was_armed)

    def _heartbeat_landing(self, t: float, was_armed: bool) -> None:
        if not self.vehicle.armed:
            self._land_ended(t)

    def _holding(self, t: float) -> None:
        """`--on-finish hold`: finished when the autopilot shows a mode of its own (its hold), not before."""
        if self._hold_accepted and not self.vehicle.offboard:
            self._go(T.HOLD_OK, t)

    # -- positions, by phase ------------------------------------------------------------------------

    def _position_taking_off(self, pos: tuple[float, float], tag: int, t: float) -> None:
        if self._check_climbing(t):
            self._position_climbing(pos, tag, t)
            return
        self._answer_in_lockstep(pos, tag)
        if not self._takeoff_asked:
            # in lockstep the take-off is asked after this answer: the sim has heard us streaming by the time the
            # take-off reaches it, and waits for our answer from the climb's first position on
            self._ask_takeoff()

    def _position_climbing(self, pos: tuple[float, float], tag: int, t: float) -> None:
        alt = self.takeoff_altitude_m  # the mission's, or a take-off's after a landing at a waypoint
        if self.vehicle.altitude_m >= 0.9 * alt and self.guard is not None:
            self._go(T.GUARD, t)
        elif self.vehicle.altitude_m >= 0.9 * alt:
            self._go(T.AT_ALTITUDE, t)
            self._position_starting_offboard(pos, tag, t)
        else:
            self._answer_in_lockstep(pos, tag)

    def _answer_in_lockstep(self, pos: tuple[float, float], tag: int) -> None:
        """A sim in lockstep with us gets an answer to each position of the take-off too (READY: here, at the
        mission's altitude, which no autopilot flies before OFFBOARD): it then waits for us through the climb, so the
        switch to OFFBOARD reaches it at the same position of the same climb every time, and a flight in lockstep is
        the same flight each time it is flown, however slow this machine (sim/lockstep.py)."""
        if self.options.lockstep:
            self.streaming = True
            self._emit(pos, tag, "READY")

    def _position_starting_offboard(self, pos: tuple[float, float], tag: int, t: float) -> None:
        v, asked = self.vehicle, self._asked
        # the switch with the third READY (PX4 refuses OFFBOARD without setpoints before it), put ahead of its
        # answer: in lockstep the drive sends it just before (drive.py), so that the sim, waiting for the answer,
        # applies it at this position whatever its pace; otherwise it goes after the batch's answers, as ever
        if not v.offboard and self._ready_setpoints >= 2 and (asked.retry_t is None or t >= asked.retry_t) \
                and asked.tries < OFFBOARD_TRIES:
            self._switch_to_offboard(t)
        self._emit(pos, tag, "READY")
        self._ready_setpoints += 1
        if v.offboard:
            self._go(T.OFFBOARD, t)

    def _switch_to_offboard(self, t: float) -> None:
        asked = self._asked
        self._command(mavlink.MAV_CMD_DO_SET_MODE, *(ARDUPILOT_GUIDED if self.vehicle.flavour == "ardupilot"
                                                     else PX4_OFFBOARD))
        asked.tries += 1
        asked.retry_t = t + OFFBOARD_RETRY_S

    def _position_held(self, pos: tuple[float, float], tag: int, t: float) -> None:
        if self._hold_at is not None and self.streaming:
            self._emit(self._hold_at, tag, "HOLD")

    def _check_climbing(self, t: float) -> bool:
        """A take-off refused as it climbs: the refusal was a resend's, the first request went through."""
        alt, refused = self.vehicle.altitude_m, self._asked.takeoff_refused
        if refused is None or alt < CLIMBING_M:
            return False
        self._event(t, f"take-off refused ({refused}), but the vehicle is climbing ({alt:.1f} m): the answer to the "
                       "first request was lost")
        self._go(T.TAKEOFF_OK, t)
        return True
