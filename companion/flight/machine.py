"""FlightMachine: the whole flight of `companion fly` as one sans-I/O state machine.

Everything that decides what the companion does, from finding the autopilot to the vehicle's last disarm, is
decided here, as h11's `_state.py` keeps its rules in one place. The machine is handed events (each vehicle
frame with its arrival time, the results of the MAVSDK actions it asked for, and the shell's own inputs: time
passing, Ctrl-C, stdout closed) and hands back actions (setpoints to stream, commands to send, MAVSDK actions
to run, lines for the user). It reads no clock and no socket: times are the vehicle's (`VehicleClock`), so the
shell, the replay of a log and the tests drive the same machine the same way, and `replay --check` can re-fly
a whole flight.

Its four jobs, one module each: the vocabulary (vocabulary.py: the phases, where each trigger leads,
`TRANSITIONS`, and how each ending reads, `ENDING_TEXTS`), the vehicle's facts (vehicle.py, each frame decoded
once), the steering in FLY (navigator.py), and here the rules, as tables by phase: what a phase does on entry
(`ON_ENTRY`), on a heartbeat, a position, an answer and a deadline (`ON_HEARTBEAT`, `ON_POSITION`,
`ON_ANSWER`, `ON_DEADLINE`). As h2's `H2ConnectionStateMachine`, a transition the table lacks is a bug and
raises.

Link faults: a silence shorter than the vehicle's offboard-loss timeout leaves the flight as it was (the
keepalive repeats the last target, without its velocity). A silence after which the vehicle is in a mode of
its own (its failsafe took it) or one longer than `link_timeout_s` ends the flight LINK_LOST, and the
companion never grabs control back. Every setpoint is tagged with the `time_boot_ms` of the
LOCAL_POSITION_NED it answers, so a log says which input caused which setpoint.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.exitcode import ExitCode
from companion.flight.navigator import Navigator
from companion.flight.offboard import ARDUPILOT_GUIDED, PX4_HOLD, PX4_OFFBOARD, Setpoint, autopilot_name
from companion.flight.truth import TrueObstacles
from companion.flight.vehicle import VehicleState
from companion.flight.vocabulary import (
    ENDING_TEXTS,
    ENDINGS,
    FINISH_ACTION,
    GROUND,
    IN_OFFBOARD,
    JUMP_WATCHED,
    LANDED,
    LAST_SEEN,
    ON_GROUND,
    TRANSITIONS,
    Action,
    ActionDone,
    Collision,
    Ending,
    EndingText,
    Event,
    FlightRecord,
    Frame,
    Interrupt,
    MachineOptions,
    Out,
    Outcome,
    OutputClosed,
    Phase,
    Run,
    Say,
    SendCommand,
    SendSetpoint,
    Tick,
    Trigger,
)
from companion.link.ids import COMPANION_COMPONENT
from companion.world import geometry
from companion.world.mission import Mission

# the names the shell, the journal, the report, replay, the view and the tests import from here
__all__ = ["IN_OFFBOARD", "TRANSITIONS", "Action", "ActionDone", "Ending", "Event", "FlightMachine", "FlightRecord",
           "Frame", "Interrupt", "MachineOptions", "Out", "Outcome", "OutputClosed", "Phase", "Run", "Say",
           "SendCommand", "SendSetpoint", "Tick", "Trigger"]

P, T = Phase, Trigger
ARM_WAIT_S, RETRY_S, MODE_WAIT_S, READINGS_WAIT_S, HOME_WAIT_S = 60.0, 0.5, 5.0, 5.0, 30.0
ANSWER_GRACE_S = 5.0  # vehicle seconds after a late answer for the vehicle to show it (armed, a new mode)
OFFBOARD_TRIES, OFFBOARD_RETRY_S = 3, 2.0
CLIMBING_M = 0.5  # this far above the take-off point after a take-off request: the vehicle is taking off
TAKEOFF_CHECK_S = 3.0  # vehicle s to see a refused take-off climb all the same (its first answer was lost)
ARDUPILOT_STREAMS_HZ = ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0), (mavlink.MAVLINK_MSG_ID_ATTITUDE, 20.0),
                        (mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, 10.0), (mavlink.MAVLINK_MSG_ID_HOME_POSITION, 1.0))
# vehicle s between requests for the streams not seen yet, while a request of the last round went unanswered: a lost
# SET_MESSAGE_INTERVAL (or its lost answer) is asked again until it is answered or the stream flows, as MAVProxy and
# QGroundControl re-request theirs. Answered and not flowing is the vehicle's business (ArduPilot sends no
# LOCAL_POSITION_NED before its EKF has an origin): not asked again
STREAM_RETRY_S = 1.0
FINISH_SAYS = {"land": "landing ...", "hold": "holding", "rtl": "returning to launch ..."}  # return: where to
LANDED_TRIGGER = {P.FINISHED: T.DISARMED, P.FAILED: T.LANDED_AFTER_FAULT, P.INTERRUPTED: T.LANDED_AFTER_INTERRUPT}

# The machine's rules, by phase: the method each input runs there (by name: a test may watch one). Where a
# trigger leads and how each ending reads are the vocabulary's TRANSITIONS and ENDING_TEXTS.
ON_EVENT = {Frame: "_on_frame", ActionDone: "_on_action", Interrupt: "_on_interrupt",
            OutputClosed: "_on_output_closed"}
ON_ENTRY = {P.WAIT_POSITION: "_enter_wait_position", P.WAIT_READINGS: "_enter_wait_readings",
            P.SELECT_MODE: "_enter_select_mode", P.ARMING: "_enter_arming", P.TAKING_OFF: "_enter_taking_off",
            P.CLIMBING: "_enter_climbing", P.STARTING_OFFBOARD: "_enter_starting_offboard", P.FLYING: "_enter_flying",
            P.FINISHING: "_enter_finishing", P.LANDING: "_enter_landing"}
ON_NEWS = {"HEARTBEAT": "_on_heartbeat", "LOCAL_POSITION_NED": "_on_position", "HOME_POSITION": "_on_home",
           "READING": "_on_reading", "REBOOTED": "_on_clock_back", "STATUSTEXT": "_on_statustext"}
ON_HEARTBEAT = {P.CONNECTING: "_heartbeat_connecting", P.SELECT_MODE: "_heartbeat_selecting",
                P.ARMING: "_heartbeat_arming", P.TAKING_OFF: "_heartbeat_airborne", P.CLIMBING: "_heartbeat_airborne",
                P.STARTING_OFFBOARD: "_heartbeat_starting_offboard", P.FLYING: "_heartbeat_in_offboard",
                P.HOLDING: "_heartbeat_in_offboard", P.FINISHING: "_heartbeat_finishing",
                P.LANDING: "_heartbeat_landing"}
ON_POSITION = {P.TAKING_OFF: "_position_taking_off", P.CLIMBING: "_position_climbing",
               P.STARTING_OFFBOARD: "_position_starting_offboard", P.FLYING: "_fly", P.HOLDING: "_fly",
               P.FINISHING: "_position_held", P.LANDING: "_position_held"}
ON_ANSWER = {(P.CONNECTING, Action.CONNECT): "_answer_connect", (P.ARMING, Action.ARM): "_answer_arm",
             (P.TAKING_OFF, Action.TAKEOFF): "_answer_takeoff",
             **dict.fromkeys([(P.FINISHING, a) for a in (Action.LAND, Action.RTL, Action.HOLD)], "_answer_finish"),
             **dict.fromkeys([(P.LANDING, a) for a in (Action.LAND, Action.RTL, Action.HOLD)], "_answer_land")}
ON_RETRY = {P.ARMING: "_retry_arm", P.WAIT_POSITION: "_retry_home"}
ON_DEADLINE = {P.SELECT_MODE: "_mode_unchanged", P.WAIT_POSITION: "_no_position", P.WAIT_READINGS: "_no_readings",
               P.ARMING: "_not_armed", P.TAKING_OFF: "_not_taken_off", P.STARTING_OFFBOARD: "_not_offboard",
               P.LANDING: "_not_disarmed"}


class Wait(NamedTuple):
    until_s: float
    what: str


class Landing(NamedTuple):
    """The ending a landing the companion began leads to, and why it began (the ending's code is the table's)."""

    phase: Phase
    why: str


def _vehicle_fact(name: str) -> property:
    return property(lambda self: getattr(self.vehicle, name), doc=f"the vehicle's {name} (VehicleState)")


class FlightMachine:
    """One flight, from the first heartbeat to the ending: `start`, then `handle` each event in order."""

    def __init__(self, mission: Mission, options: MachineOptions | None = None):
        o = options or MachineOptions()
        self.mission = mission.with_known_map() if o.known_map else mission
        self.options = o
        self.timeout_s = math.inf if o.timeout_s is None else o.timeout_s
        self.obstacles = TrueObstacles(self.mission)
        self.truth = self.obstacles.scene  # the true obstacles, a moving one where it is at obstacle_time
        self.vehicle = VehicleState(self.mission, readings=not o.virtual_sensor)
        self.nav = Navigator(self.mission, o, self.obstacles)
        self.phase = Phase.CONNECTING
        self.record = FlightRecord()
        self.ending: Ending | None = None
        self.setpoint: Setpoint | None = None
        self.streaming = False
        self._t = 0.0
        self._mavsdk_ready = False
        self._deadline: Wait | None = None
        # actions sent and not answered yet, by action. MAVSDK resends a command whose answer is lost on its
        # own wall-clock timer and always answers (the shell bounds it in wall time too): at a speed-up its 2 s
        # are many vehicle seconds, so a phase's vehicle-time wait for its action does not run out while that
        # answer is due (`_check_time`); the answer decides
        self._unanswered: dict[Action, int] = {}
        self._retry_t: float | None = None
        self._tries = 0
        self._ready_setpoints = 0
        self._hold_at: tuple[float, float] | None = None
        self._landing_for: Landing | None = None
        self._last_refusal = "no answer"
        self._hold_accepted = False
        self._takeoff_refused: str | None = None  # the refusal of a take-off that may be a resend's
        self._out: list[Out] = []
        self._streams_unseen: dict[int, float] = {}  # ArduPilot: streams asked for (id -> Hz), no frame seen yet
        self._streams_asked_t = -math.inf
        self._stream_answers = 0  # COMMAND_ACKs of SET_MESSAGE_INTERVAL since the last round of requests

    sysid, autopilot, flavour = _vehicle_fact("sysid"), _vehicle_fact("autopilot"), _vehicle_fact("flavour")
    armed, mode, anchor = _vehicle_fact("armed"), _vehicle_fact("mode"), _vehicle_fact("anchor")
    position, altitude_m = _vehicle_fact("position"), _vehicle_fact("altitude_m")
    yaw_rad, velocity = _vehicle_fact("yaw_rad"), _vehicle_fact("velocity")

    @property
    def planner(self):
        return self.nav.planner

    @property
    def done(self) -> bool:
        return self.phase in ENDINGS

    def to_mission(self, north_m: float, east_m: float) -> tuple[float, float]:
        """A point of the vehicle's local NED in the mission frame (once the frame is fixed, before arming)."""
        return self.vehicle.to_mission(north_m, east_m)

    def obstacle_time(self, t: float) -> float:
        """The time a moving obstacle's motion counts in (the mission's t = 0 is the sim's start) for a time t of
        our time line: the autopilot's boot time, as its first position told it (our time line runs on from
        there without a jump)."""
        return t + (self.vehicle.epoch_s or 0.0)

    # -- the entry points ---------------------------------------------------------------------------

    def start(self, t_s: float) -> list[Out]:
        self._t = t_s
        self._record_phase(t_s)
        self._say(f"connecting to {self.options.where} ...")
        self._out.append(Run(Action.CONNECT))
        return self._flush()

    def handle(self, event: Event) -> list[Out]:
        """Take one event; returns what to do now, in order."""
        if self.done:
            return []
        t = event.t_s
        self._t = max(self._t, t)
        if self.nav.deferred is not None:
            self._plan_deferred()
            if self.done:
                return self._flush()
        self._react(ON_EVENT, type(event), event, t)
        if not self.done:
            self._check_time(t)
        return self._flush()

    # -- transitions and endings --------------------------------------------------------------------

    def _go(self, trigger: Trigger, t: float, **facts) -> None:
        """Take the table's transition; an ending reads as ENDING_TEXTS says, with these facts."""
        try:
            new = TRANSITIONS[self.phase, trigger]
        except KeyError:
            raise RuntimeError(f"no transition from {self.phase.name} on {trigger.name}") from None
        old, self.phase = self.phase, new
        self._deadline, self._retry_t, self._tries = None, None, 0
        self._record_phase(t)
        if new in ENDINGS:
            self._end(ENDING_TEXTS[old, trigger], t, facts)
        else:
            self._react(ON_ENTRY, new, t)

    def _react(self, table: dict, key, *args, default: str | None = None) -> None:
        """Run the method a rule table names for key, if it names one."""
        name = table.get(key, default)
        if name is not None:
            getattr(self, name)(*args)

    def _may(self, trigger: Trigger) -> bool:
        return (self.phase, trigger) in TRANSITIONS

    def _record_phase(self, t: float) -> None:
        self.record.phases.append((t, self.phase.value))

    def _end(self, text: EndingText, t: float, facts: dict) -> None:
        """The flight ends as `text` reads with the facts of now; a FINISHED flight that touched an obstacle or
        missed a waypoint did not do what it was asked (FAILED's code)."""
        v, cause = self.vehicle, self._landing_for.why if self._landing_for else None
        facts = {"mode": v.mode, "altitude_m": v.altitude_m, "landed": LANDED if v.flew else ON_GROUND,
                 "cause": cause, "then": f"{cause}; then " if cause else "", **facts}
        reason = cause if text.cause_first and cause else text.reason and text.reason.format(**facts)
        vehicle, code, phase = text.vehicle.format(**facts), facts.get("code", text.code), self.phase
        if phase is P.FINISHED and code == ExitCode.OK:
            missed = len(self.mission.waypoints) - self.record.waypoints_reached
            if self.record.collisions:
                c = self.record.collisions[0]
                reason = f"collided with {c.obstacle} at ({c.x_m:.1f}, {c.y_m:.1f}) while {c.phase}"
                code = ExitCode.FAILED
            elif missed > 0:
                reason, code = f"{missed} waypoint(s) not reached", ExitCode.FAILED
        self.ending = Ending(phase, reason, vehicle, code)
        self.streaming = False
        # the shell prints the verdict; the record keeps the ending beside the other events
        self.record.events.append((t, f"{phase.value}: {reason + '; ' if reason else ''}vehicle: {vehicle}"))

    def _fault(self, t: float, why: str, code: ExitCode = ExitCode.FAILED) -> None:
        """A fault. On the ground, or when the landing itself failed: the flight ends here. Armed: hold where it
        is, then land, then end."""
        if TRANSITIONS.get((self.phase, T.FAULT)) in ENDINGS:
            self._go(T.FAULT, t, why=why, code=code)
            return
        self._land_for(Landing(P.FAILED, why), f"{why}: holding, then landing")
        self._go(T.FAULT, t)

    def _on_interrupt(self, e: Interrupt, t: float) -> None:
        if TRANSITIONS.get((self.phase, T.INTERRUPT)) is P.LANDING:
            self._land_for(Landing(P.INTERRUPTED, "interrupted (Ctrl-C)"),
                           "interrupted: holding, then landing (Ctrl-C again leaves the landing to the autopilot)")
        self._go(T.INTERRUPT, t)

    def _land_for(self, landing: Landing, say: str) -> None:
        self._landing_for = landing
        if self.vehicle.armed:
            self._say(say)
            self._hold_here()
            self._out.append(Run(Action.LAND))

    def _land_ended(self, t: float) -> None:
        """Disarmed while landing: where the landing was heading (FINISHED, or the cause's ending)."""
        if not self.vehicle.low:
            self._fell(t)
            return
        self._go(LANDED_TRIGGER[self._landing_for.phase if self._landing_for else P.FINISHED], t)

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

    def _link_lost(self, t: float, silent_s: float, back: bool = False) -> None:
        """Nothing from the vehicle for silent_s (back: a frame came after it, too late)."""
        v = self.vehicle
        seen = "back" if back else "ground" if not v.armed or self.phase in GROUND else \
            "landing" if self.phase is P.LANDING and not self.streaming else v.flavour
        self._go(T.LINK_LOST, t, silent_s=silent_s, last_seen=LAST_SEEN[seen].format(mode=v.mode))

    # -- what each phase does on entry --------------------------------------------------------------

    def _enter_wait_position(self, t: float) -> None:
        v = self.vehicle
        name = autopilot_name(v.autopilot)
        self._say(f"found {'an' if name[0] in 'AEIOU' else 'a'} {name} autopilot (system {v.sysid})")
        if v.flavour == "ardupilot":  # ArduPilot streams nothing it was not asked for
            self._streams_unseen = dict(ARDUPILOT_STREAMS_HZ)
            self._ask_streams(t)
        self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        if self.mission.home is not None:  # placed on the map: the origin of the vehicle's local frame
            self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        if v.position is None:
            self._say("waiting for a position estimate ...")
        self._wait(t, self.options.position_wait_s + HOME_WAIT_S, "a position estimate and a home position")
        self._retry_t = t + 2.0

    def _enter_wait_readings(self, t: float) -> None:
        if self.options.known_map or self.options.virtual_sensor:
            self._go(T.READINGS, t)
        else:
            self._wait(t, READINGS_WAIT_S, "obstacle readings")

    def _enter_select_mode(self, t: float) -> None:
        v = self.vehicle
        refused = v.fix_frame()  # before arming: a vehicle outside the bounds is not armed
        if refused is not None:
            self._fault(t, refused)
            return
        if v.armable_mode:
            self._go(T.MODE_OK, t)
            return
        # PX4 returns to the mode last selected when it disarms and refuses to arm in OFFBOARD; from LAND,
        # MAVSDK's arm() would pick ArduPilot's BRAKE, which is not armable
        name, params = ("Hold", PX4_HOLD) if v.flavour == "px4" else ("GUIDED", ARDUPILOT_GUIDED)
        self._say(f"the vehicle is in {v.mode}: selecting {name} before arming")
        self._command(mavlink.MAV_CMD_DO_SET_MODE, *params)
        self._wait(t, MODE_WAIT_S, "an armable mode")

    def _enter_arming(self, t: float) -> None:
        self._say("arming ...")
        self._out.append(Run(Action.ARM))
        self._wait(t, ARM_WAIT_S, "the vehicle to arm")

    def _enter_taking_off(self, t: float) -> None:
        self._say(f"taking off to {self.mission.altitude:g} m ...")
        self._out.append(Run(Action.TAKEOFF, self.mission.altitude))
        self._wait(t, 30.0, "the take-off to be accepted")

    def _enter_climbing(self, t: float) -> None:
        m = self.mission
        self._wait(t, 3.0 * m.altitude / m.vehicle.max_climb_rate + 20.0, f"the mission altitude ({m.altitude:g} m)")

    def _enter_starting_offboard(self, t: float) -> None:
        self._say(f"at altitude {self.vehicle.altitude_m:.1f} m: ready for offboard control")
        self.streaming = True  # setpoints first, then the mode switch: PX4 refuses OFFBOARD without them
        self._ready_setpoints = 0
        self._wait(t, OFFBOARD_TRIES * OFFBOARD_RETRY_S + 1.0, "offboard mode")

    def _enter_flying(self, t: float) -> None:
        if self.record.fly_start_t is None:  # (not again when fresh readings end a hold)
            self.record.fly_start_t = t
            self.nav.start(t)
            self._say(f"offboard control in {self.vehicle.mode}: flying {len(self.mission.waypoints)} waypoint(s)")

    def _enter_finishing(self, t: float) -> None:
        pos, how = self.vehicle.position, self.options.on_finish
        self.record.fly_end_t = t
        self._say(f"last waypoint reached at ({pos[0]:.1f}, {pos[1]:.1f})")
        self._hold_at = pos
        if how == "rtl" and pos is not None and not self.nav.planner.memory.segment_free(pos, self.mission.start):
            sx, sy = self.mission.start
            self._event(t, f"WARNING: the straight line home from ({pos[0]:.1f}, {pos[1]:.1f}) to ({sx:.1f}, "
                           f"{sy:.1f}) crosses an obstacle the companion knows of; the autopilot's RTL flies that "
                           "line (use --on-finish return to fly back round it)")
        self._say(f"back at {self.nav.return_name}: landing ..." if how == "return" else FINISH_SAYS[how])
        self._out.append(Run(FINISH_ACTION[how]))
        self._wait(t, 10.0, f"the autopilot to accept {how}")

    def _enter_landing(self, t: float) -> None:
        # the hold setpoint goes on until the autopilot accepts the land (then it has the vehicle)
        m, v = self.mission, self.vehicle
        limit = 3.0 * max(v.altitude_m, m.altitude) / 0.7 + 30.0
        if self.options.on_finish == "rtl" and self._landing_for is None:
            limit += 2.0 * geometry.path_length([v.position or m.start, m.start]) / m.vehicle.max_speed
        self._wait(t, limit, "the vehicle to land and disarm")
        if not v.armed:
            self._land_ended(t)

    # -- frames -------------------------------------------------------------------------------------

    def _on_frame(self, e: Frame, t: float) -> None:
        if self._streams_unseen:
            self._streams_unseen.pop(e.msg.get_msgId(), None)
            if e.msg.get_type() == "COMMAND_ACK" and e.msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and \
                    e.msg.get_srcSystem() == self.vehicle.sysid and e.msg.target_component == COMPANION_COMPONENT:
                self._stream_answers += 1  # ours (MAVSDK asks for its own streams, and is answered as well)
        self._react(ON_NEWS, self.vehicle.take(e.msg, self.record.dropped), e.msg, t)

    def _on_output_closed(self, e: OutputClosed, t: float) -> None:
        self.record.output_closed_t = t

    def _heard(self, t: float) -> None:
        """A heartbeat or a position: the link is alive. After a silence the ticks did not catch (a vehicle whose
        clock ran on faster than ours), one longer than link_timeout_s is a lost link all the same."""
        silent_s = self.vehicle.heard(t, self.phase not in GROUND, self.options.link_timeout_s)
        if silent_s is not None:
            self._event(t, f"the link was silent for {silent_s:.1f} s")
            if silent_s > self.options.link_timeout_s:
                self._link_lost(t, silent_s, back=True)

    def _on_heartbeat(self, hb, t: float) -> None:
        self._heard(t)
        if self.done:
            return
        v = self.vehicle
        rebooted = v.reboot_shown(hb, t) if self.phase not in GROUND else None
        if rebooted is not None:
            self._reboot(t, rebooted)
            return
        was_armed, mode_changed = v.take_heartbeat(hb)
        if mode_changed:
            # PX4 goes back to the mode last chosen when it disarms: OFFBOARD after our flights; it flies nothing
            why = (", disarmed: PX4 goes back to the last mode chosen when it disarms"
                   if v.flavour == "px4" and not v.armed and v.offboard else "")
            self._event(t, f"vehicle mode {v.mode}{why}")
        self._react(ON_HEARTBEAT, self.phase, t, was_armed)

    def _on_position(self, msg, t: float) -> None:
        self._heard(t)
        if self.done:
            return
        v = self.vehicle
        jump = v.take_position(msg, t)
        self._check_positioned(t)
        if v.anchor is None:
            if not v.armed:
                return
            for note in v.anchor_here():
                self._event(t, note)
        v.place(int(msg.time_boot_ms))
        if jump is not None and v.armed and self.phase in JUMP_WATCHED:
            # the estimate moved where the vehicle cannot have flown: everything the companion knows (its map, the
            # path) is anchored to the old one. Hold here, in the new estimate's frame (a target where the vehicle
            # says it is keeps it where it really is), and land: vertically, away from nothing it cannot see
            self._fault(t, f"the position jumped by {jump:.1f} m, further than the vehicle can fly (a GPS glitch or "
                           "an estimator reset): the obstacle map no longer lines up with it")
            return
        if v.armed:
            self.record.airborne.append((t, v.position[0], v.position[1]))
            self._check_contact(t, v.position)
        self._react(ON_POSITION, self.phase, v.position, v.tag, t)

    def _on_home(self, msg, t: float) -> None:
        self._check_positioned(t)

    def _on_reading(self, msg, t: float) -> None:
        self.nav.read(t, *self.vehicle.reading, at=self.vehicle.position)
        if self._may(T.READINGS):
            self._go(T.READINGS, t)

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
        if self._may(T.FOUND) and self._mavsdk_ready and self.vehicle.heartbeat is not None:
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

    def _position_climbing(self, pos: tuple[float, float], tag: int, t: float) -> None:
        if self.vehicle.altitude_m >= 0.9 * self.mission.altitude:
            self._go(T.AT_ALTITUDE, t)
            self._position_starting_offboard(pos, tag, t)

    def _position_starting_offboard(self, pos: tuple[float, float], tag: int, t: float) -> None:
        v = self.vehicle
        self._emit(pos, tag, "READY")
        self._ready_setpoints += 1
        if self._ready_setpoints >= 3 and (self._retry_t is None or t >= self._retry_t) \
                and self._tries < OFFBOARD_TRIES and not v.offboard:
            mode = ARDUPILOT_GUIDED if v.flavour == "ardupilot" else PX4_OFFBOARD
            self._command(mavlink.MAV_CMD_DO_SET_MODE, *mode)
            self._tries += 1
            self._retry_t = t + OFFBOARD_RETRY_S
        elif v.offboard:
            self._go(T.OFFBOARD, t)

    def _position_held(self, pos: tuple[float, float], tag: int, t: float) -> None:
        if self._hold_at is not None and self.streaming:
            self._emit(self._hold_at, tag, "HOLD")

    def _check_climbing(self, t: float) -> bool:
        """A take-off refused as it climbs: the refusal was a resend's, the first request went through."""
        alt = self.vehicle.altitude_m
        if self._takeoff_refused is None or alt < CLIMBING_M:
            return False
        self._event(t, f"take-off refused ({self._takeoff_refused}), but the vehicle is climbing ({alt:.1f} m): the "
                       "answer to the first request was lost")
        self._go(T.TAKEOFF_OK, t)
        return True

    # -- the FLY phase: the navigator ---------------------------------------------------------------

    def _fly(self, pos: tuple[float, float], tag: int, t: float) -> None:
        nav = self.nav
        self.record.track.append((t, pos[0], pos[1], "HOLD" if self.phase is P.HOLDING else nav.planner.mode.value))
        nav.sense(t, pos, self.obstacle_time(t))
        stale = nav.stale(t)
        if stale is not None:
            if self._may(T.STALE):
                self._hold_at = pos
                self.record.holds.append((t, pos[0], pos[1]))
                self._event(t, f"obstacle readings stale ({stale}): holding at ({pos[0]:.1f}, {pos[1]:.1f})")
                self._go(T.STALE, t)
            self._emit(self._hold_at, tag, "HOLD")
            return
        if self._may(T.FRESH):
            self._event(t, "obstacle readings fresh again: resuming")
            self._go(T.FRESH, t)
        if nav.defer(t, pos):
            out = nav.planned
        elif (out := self._plan(t, pos)) is None:
            return
        steer = nav.steer(pos, self.vehicle.velocity, out, self.vehicle.flavour, self.vehicle.altitude_m,
                          self.vehicle.climb_m_s)
        self._emit(steer.target, tag, steer.mode, steer.velocity, steer.yaw_rad, steer.climb_m_s)
        self._check_done(out, pos, t)

    def _plan(self, t: float, pos: tuple[float, float]):
        """One planner step on the newest reading; None when the flight ended or lands because of it."""
        out, fault = self.nav.plan(t, pos, self.vehicle.yaw_rad)
        for t_s, text in out.events:
            self._event(t_s, text)
        self.record.waypoints_reached = min(out.waypoint_index, len(self.mission.waypoints))
        if fault is not None:
            self._fault(t, fault)
        return out if self.phase is P.FLYING else None

    def _plan_deferred(self) -> None:
        """The planner step a position left for later (see _fly), before anything else happens."""
        t, pos = self.nav.take_deferred()
        if self.phase is P.FLYING and (out := self._plan(t, pos)) is not None:
            self._check_done(out, pos, t)

    def _check_done(self, out, pos: tuple[float, float], t: float) -> None:
        if not self.nav.arrived(out, pos):
            return
        if self.options.on_finish == "return" and not self.nav.returning:
            self.record.waypoints_reached = len(self.mission.waypoints)
            (x, y), name = self.nav.return_target(pos, self.vehicle.flavour)
            self._event(t, f"last waypoint reached at ({pos[0]:.1f}, {pos[1]:.1f}): returning to {name} "
                           f"({x:.1f}, {y:.1f}) round what the planner knows")
            self.nav.head_back(t, (x, y), name)
        else:
            self._go(T.MISSION_DONE, t)

    # -- MAVSDK's answers, by phase and action ------------------------------------------------------

    def _awaited(self) -> Action | None:
        """The action whose answer this phase waits for."""
        return {P.ARMING: Action.ARM, P.TAKING_OFF: Action.TAKEOFF,
                P.FINISHING: FINISH_ACTION[self.options.on_finish]}.get(self.phase)

    def _on_action(self, e: ActionDone, t: float) -> None:
        if self._unanswered.get(e.action, 0) > 0:
            self._unanswered[e.action] -= 1
        if (e.outcome is Outcome.OK and e.action is self._awaited() and self._deadline is not None
                and t > self._deadline.until_s - ANSWER_GRACE_S):
            # accepted late (MAVSDK resent it): give the vehicle's heartbeat time to show what it did
            self._deadline = Wait(t + ANSWER_GRACE_S, self._deadline.what)
        self._react(ON_ANSWER, (self.phase, e.action), e, t)

    def _refusal(self, e: ActionDone) -> str:
        text = self._last_text(e.t_s - 5.0)
        return e.outcome.name if text is None else text

    def _last_text(self, since_t: float) -> str | None:
        """The autopilot's newest text since since_t: what it says of a refusal."""
        texts = [s for ts, _, s in self.record.statustexts if ts >= since_t]
        return texts[-1] if texts else None

    def _answer_connect(self, e: ActionDone, t: float) -> None:
        if e.outcome is Outcome.OK:
            self._mavsdk_ready = True
            self._check_found(t)
        else:
            self._fault(t, f"no autopilot answered on {self.options.where} (no HEARTBEAT from component 1): is it "
                           "running, and is the URL right?", ExitCode.BAD_INPUT)

    def _answer_arm(self, e: ActionDone, t: float) -> None:
        if e.outcome is not Outcome.OK:
            self._retry_t = t + RETRY_S  # ArduPilot refuses until its pre-arm checks pass: ask again
            self._last_refusal = self._refusal(e)

    def _answer_takeoff(self, e: ActionDone, t: float) -> None:
        if e.outcome is Outcome.OK:
            self._go(T.TAKEOFF_OK, t)
        elif self.vehicle.armed:
            # MAVSDK resends a command whose answer was lost (with the same confirmation, 0), and ArduPilot
            # refuses a take-off while taking off: the refusal may be the resend's, the first one climbing.
            # Watch for TAKEOFF_CHECK_S: climbing, it goes on; still on the ground, the refusal stands
            self._takeoff_refused = self._refusal(e)
            self._wait(t, TAKEOFF_CHECK_S, "the vehicle to climb")
            self._check_climbing(t)
        else:
            self._fault(t, f"take-off refused: {self._refusal(e)}")

    def _answer_finish(self, e: ActionDone, t: float) -> None:
        if e.outcome is not Outcome.OK:
            self._fault(t, f"{self.options.on_finish} refused: {self._refusal(e)}")
        elif e.action is Action.HOLD:
            self._hold_accepted = True  # holding once a heartbeat shows the new mode
            self._holding(t)
        else:
            self.streaming = False  # the autopilot has the vehicle now
            self._go(T.LANDING_OK, t)

    def _answer_land(self, e: ActionDone, t: float) -> None:
        if e.outcome is Outcome.OK:
            self.streaming = False
        else:
            self._fault(t, f"land refused: {self._refusal(e)}")

    # -- time: the link, retries, deadlines by phase ------------------------------------------------

    def _check_time(self, t: float) -> None:
        heard_t = self.vehicle.heard_t
        if heard_t is not None and t - heard_t > self.options.link_timeout_s:
            self._link_lost(t, t - heard_t)
            return
        if self._streams_unseen and t - self._streams_asked_t >= STREAM_RETRY_S and \
                self._stream_answers < len(ARDUPILOT_STREAMS_HZ):
            self._ask_streams(t)
        if self.phase in IN_OFFBOARD and t - self.record.fly_start_t > self.timeout_s:
            self._fault(t, f"the mission did not finish within {self.timeout_s:.0f} s of flight")
            return
        if self._retry_t is not None and t >= self._retry_t:
            self._react(ON_RETRY, self.phase, t)
        awaited = self._awaited()
        if awaited is not None and self._unanswered.get(awaited, 0) > 0:
            return  # the phase's action is still to be answered by MAVSDK; its outcome decides (`_on_action`)
        if self._deadline is not None and t > self._deadline.until_s:
            self._react(ON_DEADLINE, self.phase, t, default="_timed_out")

    def _ask_streams(self, t: float) -> None:
        self._streams_asked_t, self._stream_answers = t, len(ARDUPILOT_STREAMS_HZ) - len(self._streams_unseen)
        for msg_id, hz in self._streams_unseen.items():
            self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def _retry_arm(self, t: float) -> None:
        self._retry_t = None
        self._out.append(Run(Action.ARM))

    def _retry_home(self, t: float) -> None:
        self._retry_t = t + 2.0
        self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        if self.mission.home is not None and self.vehicle.origin_geo is None:
            self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)

    def _timed_out(self, t: float) -> None:
        self._fault(t, f"timed out waiting for {self._deadline.what}")

    def _mode_unchanged(self, t: float) -> None:  # try to arm all the same: the autopilot will say
        self._go(T.MODE_OK, t)

    def _no_position(self, t: float) -> None:
        v = self.vehicle
        missing = "a position estimate (LOCAL_POSITION_NED)" if v.position_local is None else \
            "a home position (HOME_POSITION)" if not v.home else \
            "a home position with a latitude and longitude (the mission has a home on the map: the vehicle " \
            "needs GPS to be placed on it)"
        self._fault(t, f"timed out waiting for {missing}")

    def _no_readings(self, t: float) -> None:
        self._fault(t, "no obstacle readings (OBSTACLE_DISTANCE or DISTANCE_SENSOR) arrive, so the companion will "
                       "not take off; fly with --known-map (every obstacle of the mission is known) or "
                       "--virtual-sensor (readings computed from the mission's world)", ExitCode.BAD_INPUT)

    def _not_armed(self, t: float) -> None:
        self._fault(t, f"arming refused: {self._last_refusal}")

    def _not_taken_off(self, t: float) -> None:
        if self._takeoff_refused is None:
            self._timed_out(t)
        else:
            self._fault(t, f"take-off refused: {self._takeoff_refused}")

    def _not_offboard(self, t: float) -> None:
        text = self._last_text(t - 10.0)
        self._fault(t, f"offboard mode refused: {'no answer' if text is None else text}")

    def _not_disarmed(self, t: float) -> None:
        self._deadline = None
        self._fault(t, f"the vehicle did not disarm within {t - self.record.phases[-1][0]:.0f} s of landing")

    # -- output -------------------------------------------------------------------------------------

    def _emit(self, target: tuple[float, float], tag: int, mode: str, velocity: tuple[float, float] = (0.0, 0.0),
              yaw_rad: float | None = None, climb_m_s: float = 0.0) -> None:
        (x0, y0), (x1, y1) = self.mission.world.bounds
        x, y = min(max(target[0], x0), x1), min(max(target[1], y0), y1)  # never outside the bounds
        north, east = self.vehicle.to_local(x, y)
        if yaw_rad is None and self.options.yaw_along_path and self.setpoint is not None:
            yaw_rad = self.setpoint.yaw_rad  # slow or holding: keep the last heading asked for
        self.setpoint = Setpoint(north, east, self.vehicle.anchor[2] - self.nav.altitude_target_m, tag, mode,
                                 velocity[0], velocity[1], self.options.feed_forward, yaw_rad, -climb_m_s)
        if self.streaming:
            self._out.append(SendSetpoint(self.setpoint))

    def _hold_here(self) -> None:
        """The companion's own safe fallback: the target is where the vehicle is, until the autopilot lands it."""
        v = self.vehicle
        if v.position is not None and v.anchor is not None and self.streaming:
            self._hold_at = v.position
            # tagged with the newest position: it answers that one (a lockstepped sim waits for the answer)
            self._emit(v.position, v.tag, "HOLD")

    def _command(self, command: int, *params: float) -> None:
        self._out.append(SendCommand(command, tuple(float(p) for p in params) + (0.0,) * (7 - len(params))))

    def _wait(self, t: float, seconds: float, what: str) -> None:
        self._deadline = Wait(t + seconds, what)

    def _event(self, t: float, text: str) -> None:
        self.record.events.append((t, text))
        self._out.append(Say(t, text))

    def _say(self, text: str) -> None:
        self._event(self._t, text)

    def _flush(self) -> list[Out]:
        out, self._out = self._out, []
        for o in out:
            if isinstance(o, Run):
                self._unanswered[o.action] = self._unanswered.get(o.action, 0) + 1
        return out
