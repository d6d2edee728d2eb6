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
(`ON_ENTRY`), and the rule that runs on a heartbeat, a position, an answer, a retry and a deadline
(`ON_HEARTBEAT`, `ON_POSITION`, `ON_ANSWER`, `ON_RETRY`, `ON_DEADLINE`). The rules the tables name are the one
class's methods, written down by what they answer: the vehicle's frames (frames.py), FLY (flying.py), MAVSDK's
answers, the retries and the deadlines (requests.py). As h2's `H2ConnectionStateMachine`, a transition the
table lacks is a bug and raises.

Link faults: a silence shorter than the vehicle's offboard-loss timeout leaves the flight as it was (the
keepalive repeats the last target, without its velocity). A silence after which the vehicle is in a mode of
its own (its failsafe took it) or one longer than `link_timeout_s` ends the flight LINK_LOST, and the
companion never grabs control back. Every setpoint is tagged with the `time_boot_ms` of the
LOCAL_POSITION_NED it answers, so a log says which input caused which setpoint.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.exitcode import ExitCode
from companion.flight.flying import FlyingRules
from companion.flight.frames import FrameRules
from companion.flight.guard import AutoGuard, MissionStep
from companion.flight.guarding import GuardRules
from companion.flight.navigator import Navigator
from companion.flight.offboard import ARDUPILOT_GUIDED, PX4_HOLD, Setpoint, autopilot_name
from companion.flight.requests import (
    ARM_WAIT_S,
    FINISH_ACCEPT_S,
    HOME_WAIT_S,
    MODE_WAIT_S,
    OFFBOARD_RETRY_S,
    OFFBOARD_TRIES,
    READINGS_WAIT_S,
    Asked,
    DeviceRequests,
    RequestRules,
    command_long,
)
from companion.flight.truth import TrueObstacles
from companion.flight.vehicle import SILENCE_S, VehicleState
from companion.flight.vocabulary import (
    ENDING_TEXTS,
    ENDINGS,
    FINISH_ACTION,
    GROUND,
    GUARDED,
    IN_OFFBOARD,
    LANDED,
    LAST_SEEN,
    ON_GROUND,
    TRANSITIONS,
    Action,
    ActionDone,
    Ending,
    EndingText,
    Event,
    FlightRecord,
    Frame,
    Interrupt,
    Landing,
    MachineOptions,
    Out,
    OutputClosed,
    Phase,
    Run,
    Say,
    SendSetpoint,
    Trigger,
)
from companion.link.ids import AUTOPILOT_COMPONENT
from companion.world import geometry
from companion.world.mission import Mission

P, T = Phase, Trigger
FINISH_SAYS = {"land": "landing ...", "hold": "holding", "rtl": "returning to launch ..."}  # return: where to
# A position estimate lost while the link lives (PX4 sends LOCAL_POSITION_NED only while its estimate is valid: its GPS
# off, or every fix rejected by EKF2): no valid position for POSITION_LOST_S while the autopilot is heard ends the
# flight as a fault (hold, land). A mode change of the vehicle's own when the newest position is older than
# POSITION_GAP_S (~7 periods of the 30 Hz stream both flavours send) is PX4's failsafe for that loss (offboardCheck:
# position offboard with no local position is an offboard loss; its Hold needs a position too: Descend)
POSITION_LOST_S = 1.0
POSITION_GAP_S = 0.25
POSITION_LOST_MODE = "LAND"  # PX4's Descend shows AUTO_LAND; ArduPilot's EKF failsafe (FS_EKF_ACTION 1) LAND
LANDED_UNSEEN = ("landed and disarmed (by the autopilot's landing: no position came after the loss, so its height "
                 "is the autopilot's word)")

# The machine's rules, by phase: the method each input runs there (by name: a test may watch one). Where a
# trigger leads and how each ending reads are the vocabulary's TRANSITIONS and ENDING_TEXTS.
ON_EVENT = {Frame: "_on_frame", ActionDone: "_on_action", Interrupt: "_on_interrupt",
            OutputClosed: "_on_output_closed"}
ON_ENTRY = {P.WAIT_POSITION: "_enter_wait_position", P.WAIT_READINGS: "_enter_wait_readings",
            P.SELECT_MODE: "_enter_select_mode", P.ARMING: "_enter_arming", P.TAKING_OFF: "_enter_taking_off",
            P.CLIMBING: "_enter_climbing", P.STARTING_OFFBOARD: "_enter_starting_offboard", P.FLYING: "_enter_flying",
            P.FINISHING: "_enter_finishing", P.LANDING: "_enter_landing", P.GUARDING: "_enter_guarding",
            P.TAKING_OVER: "_enter_taking_over", P.AVOIDING: "_enter_avoiding", P.HANDING_BACK: "_enter_handing_back",
            P.WAIT_MISSION: "_enter_wait_mission", P.LANDING_MIDWAY: "_enter_landing_midway"}
ON_NEWS = {"HEARTBEAT": "_on_heartbeat", "LOCAL_POSITION_NED": "_on_position", "HOME_POSITION": "_on_home",
           "READING": "_on_reading", "REBOOTED": "_on_clock_back", "STATUSTEXT": "_on_statustext"}
ON_HEARTBEAT = {P.CONNECTING: "_heartbeat_connecting", P.SELECT_MODE: "_heartbeat_selecting",
                P.ARMING: "_heartbeat_arming", P.TAKING_OFF: "_heartbeat_airborne", P.CLIMBING: "_heartbeat_airborne",
                P.STARTING_OFFBOARD: "_heartbeat_starting_offboard", P.FLYING: "_heartbeat_in_offboard_positioned",
                P.HOLDING: "_heartbeat_in_offboard_positioned", P.FINISHING: "_heartbeat_finishing_landed",
                P.LANDING: "_heartbeat_landing", P.GUARDING: "_heartbeat_guarding",
                P.TAKING_OVER: "_heartbeat_taking_over", P.AVOIDING: "_heartbeat_in_offboard",
                P.HANDING_BACK: "_heartbeat_handing_back", P.WAIT_MISSION: "_heartbeat_waiting_mission",
                P.LANDING_MIDWAY: "_heartbeat_landing_midway"}
ON_POSITION = {P.TAKING_OFF: "_position_taking_off", P.CLIMBING: "_position_climbing",
               P.STARTING_OFFBOARD: "_position_starting_offboard", P.FLYING: "_fly", P.HOLDING: "_fly",
               P.FINISHING: "_position_held", P.LANDING: "_position_held", P.GUARDING: "_position_guarding",
               P.TAKING_OVER: "_position_handing", P.AVOIDING: "_position_avoiding",
               P.HANDING_BACK: "_position_handing", P.LANDING_MIDWAY: "_position_held"}
ON_ANSWER = {(P.CONNECTING, Action.CONNECT): "_answer_connect", (P.ARMING, Action.ARM): "_answer_arm",
             (P.TAKING_OFF, Action.TAKEOFF): "_answer_takeoff",
             **dict.fromkeys([(P.FINISHING, a) for a in (Action.LAND, Action.RTL, Action.HOLD)], "_answer_finish"),
             **dict.fromkeys([(P.LANDING, a) for a in (Action.LAND, Action.RTL, Action.HOLD)], "_answer_land"),
             (P.LANDING_MIDWAY, Action.LAND): "_answer_land"}
ON_RETRY = {P.ARMING: "_retry_arm", P.WAIT_POSITION: "_retry_home"}
ON_DEADLINE = {P.SELECT_MODE: "_mode_unchanged", P.WAIT_POSITION: "_no_position", P.WAIT_READINGS: "_no_readings",
               P.ARMING: "_not_armed", P.TAKING_OFF: "_not_taken_off", P.STARTING_OFFBOARD: "_not_offboard",
               P.LANDING: "_not_disarmed", P.WAIT_MISSION: "_mission_not_flown", P.LANDING_MIDWAY: "_not_disarmed"}


def _vehicle_fact(name: str) -> property:
    return property(lambda self: getattr(self.vehicle, name), doc=f"the vehicle's {name} (VehicleState)")


class FlightMachine(FrameRules, FlyingRules, GuardRules, RequestRules):
    """One flight, from the first heartbeat to the ending: `start`, then `handle` each event in order. With
    `guarded` (the vehicle's mission as guard.py's steps) it guards the autopilot's own mission instead of flying
    the waypoints itself."""

    def __init__(self, mission: Mission, options: MachineOptions | None = None,
                 guarded: list[MissionStep] | None = None):
        o = options or MachineOptions()
        self.mission = mission.with_known_map() if o.known_map else mission
        self.options = o
        self.timeout_s = math.inf if o.timeout_s is None else o.timeout_s
        self.obstacles = TrueObstacles(self.mission)
        self.truth = self.obstacles.scene  # the true obstacles, a moving one where it is at obstacle_time
        self.obstacle_clock = geometry.ObstacleClock()  # fed each position's altitude (frames.py)
        self.vehicle = VehicleState(self.mission, readings=not o.virtual_sensor)
        self.nav = Navigator(self.mission, o, self.obstacles)
        self.guard = AutoGuard(self.mission, guarded, o.auto_speed_m_s) if guarded else None
        self._takeover = self._handback = None
        self._in_mission_seen = False
        self.phase = Phase.CONNECTING
        self.record = FlightRecord()
        self.devices = DeviceRequests(self.record.device_commands)  # the mission's device commands (requests.py)
        self.ending: Ending | None = None
        self.setpoint: Setpoint | None = None
        self.streaming = False
        self._t = 0.0
        self._asked = Asked()
        self._ready_setpoints = 0
        self._takeoff_asked = False  # TAKING_OFF: the take-off is asked (in lockstep only once a position is answered)
        self._hold_at: tuple[float, float] | None = None
        self._landing_for: Landing | None = None
        self._interrupt: Interrupt | None = None  # the newest stop asked (Ctrl-C, SIGTERM): its name and exit code
        self._hold_accepted = False
        self._position_t: float | None = None  # when the newest valid position arrived (our time line)
        self._position_lost = False
        self._foreign_mode_t: float | None = None  # a mode of the vehicle's own, its verdict pending
        self._out: list[Out] = []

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
        """The time a moving obstacle's motion counts in for a time t of our time line: seconds since the lift-off
        as the positions showed it (geometry.ObstacleClock; the built-in sim keeps the same clock)."""
        return self.obstacle_clock.time(t)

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
        self._asked.next_phase()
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
                 "armed": "armed" if v.armed else "disarmed",
                 "cause": cause, "then": f"{cause}; then " if cause else "",
                 "by": self._interrupt.by if self._interrupt else "Ctrl-C", **facts}
        reason = text.reason and text.reason.format(**facts)
        vehicle, code, phase = text.vehicle.format(**facts), facts.get("code", text.code), self.phase
        if code is ExitCode.INTERRUPTED and self._interrupt is not None:
            code = self._interrupt.code  # 130 after Ctrl-C, 143 after SIGTERM
        if phase is P.FINISHED and code == ExitCode.OK and (short := self.record.shortfall(self.mission)) is not None:
            reason, code = short, ExitCode.FAILED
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
        self._land_for(Landing(T.LANDED_AFTER_FAULT, why), f"{why}: holding, then landing")
        self._go(T.FAULT, t)

    def _on_interrupt(self, e: Interrupt, t: float) -> None:
        self._interrupt = e
        if self.phase in GUARDED:
            self._interrupt_guarding(t)
            return
        if TRANSITIONS.get((self.phase, T.INTERRUPT)) is P.LANDING:
            self._land_for(Landing(T.LANDED_AFTER_INTERRUPT, f"interrupted ({e.by})"),
                           f"interrupted ({e.by}): holding, then landing (Ctrl-C or SIGTERM again leaves the "
                           "landing to the autopilot)")
        self._go(T.INTERRUPT, t)

    def _land_for(self, landing: Landing, say: str) -> None:
        self._landing_for = landing
        if self.vehicle.armed:
            self._say(say)
            self._hold_here()
            self._out.append(Run(Action.LAND))

    def _land_ended(self, t: float) -> None:
        """Disarmed while landing: where the landing was heading (as asked, or the cause's ending). After a lost
        position estimate the newest height is from before the loss: the autopilot's disarm in its land is the word."""
        if not self.vehicle.low and not self._position_lost:
            self._fell(t)
            return
        facts = {"landed": LANDED_UNSEEN} if self._position_lost and not self.vehicle.low else {}
        self._go(self._landing_for.trigger if self._landing_for else T.DISARMED, t, **facts)

    def _positions_stopped(self, t: float) -> bool:
        """No valid position for POSITION_LOST_S while the autopilot was heard all along (no silence of the link
        since the newest position: after a blackout the first frame is late, not a lost estimate) and is heard
        still (one frame after the last position, then nothing, is the link going silent: PX4's injected MAVLink
        signal loss answers its command, then sends nothing)."""
        v = self.vehicle
        return (v.armed and self._position_t is not None and t - self._position_t > POSITION_LOST_S
                and v.heard_t is not None and v.heard_t > self._position_t and t - v.heard_t < SILENCE_S
                and (v.silence is None or v.silence.ended_t_s <= self._position_t))

    def _lose_position(self, t: float) -> None:
        """No valid position while the autopilot is heard: the estimate, not the link, is lost. Hold (the last
        target) and land: the autopilot lands on its altitude alone, as PX4's own failsafe does (Descend)."""
        age = t - self._position_t
        self._position_lost = True
        self._fault(t, f"the position estimate was lost: no valid position (LOCAL_POSITION_NED) for {age:.1f} s while "
                       "the autopilot is still heard (its GPS lost, or its estimator rejecting it)")

    def _link_lost(self, t: float, silent_s: float, back: bool = False) -> None:
        """Nothing from the vehicle for silent_s (back: a frame came after it, too late)."""
        v = self.vehicle
        seen = "back" if back else "watched" if self.phase is P.WAIT_MISSION else \
            "ground" if not v.armed or self.phase in GROUND else \
            "landing" if self.phase is P.LANDING and not self.streaming else \
            "mission" if self.phase is P.GUARDING else v.flavour
        self._go(T.LINK_LOST, t, silent_s=silent_s, last_seen=LAST_SEEN[seen].format(mode=v.mode))

    # -- what each phase does on entry --------------------------------------------------------------

    def _enter_wait_position(self, t: float) -> None:
        v = self.vehicle
        name = autopilot_name(v.autopilot)
        self._say(f"found {'an' if name[0] in 'AEIOU' else 'a'} {name} autopilot (system {v.sysid})")
        if v.flavour == "ardupilot":  # ArduPilot streams nothing it was not asked for
            self._out.extend(self._asked.streams.start(t, guarded=self.guard is not None))
        self._request_home(t, origin=self.mission.home is not None)
        if v.position is None:
            self._say("waiting for a position estimate ...")
        self._wait(t, self.options.position_wait_s + HOME_WAIT_S, "a position estimate and a home position")

    def _enter_wait_readings(self, t: float) -> None:
        if self.options.known_map or self.options.virtual_sensor:
            self._readings_arrived(t)
        else:
            self._wait(t, READINGS_WAIT_S, "obstacle readings")

    def _readings_arrived(self, t: float) -> None:
        """Readings (or none needed): on to arming, or watching only (`companion guard`) to wait for the mission."""
        self._go(T.WATCH if self.options.watch_only else T.READINGS, t)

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

    @property
    def takeoff_altitude_m(self) -> float:
        """The take-off's altitude: the mission's, or after a landing at a waypoint the take-off's that follows."""
        again = self.nav.relaunch_altitude_m()
        return float(self.mission.altitude) if again is None else float(again)

    def _enter_taking_off(self, t: float) -> None:
        self._say(f"taking off to {self.takeoff_altitude_m:g} m ...")
        self._takeoff_asked = False
        if not self.options.lockstep:  # in lockstep after the first answer (frames.py, _position_taking_off)
            self._ask_takeoff()
        self._wait(t, 30.0, "the take-off to be accepted")

    def _ask_takeoff(self) -> None:
        self._takeoff_asked = True
        self._out.append(Run(Action.TAKEOFF, self.takeoff_altitude_m))

    def _enter_climbing(self, t: float) -> None:
        alt = self.takeoff_altitude_m
        self._wait(t, 3.0 * alt / self.mission.vehicle.max_climb_rate + 20.0, f"the mission altitude ({alt:g} m)")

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
        elif self.nav.relaunch_altitude_m() is not None:  # up again after a landing at a waypoint
            self.nav.resume(t)
            self._say(f"offboard control in {self.vehicle.mode} again: flying on to waypoint "
                      f"{min(self.nav.planner.reached + 1, len(self.mission.waypoints))}")

    def _enter_landing_midway(self, t: float) -> None:
        """A landing at a waypoint, to take off again: the autopilot's LAND there (the hold setpoint goes on
        until it takes it), then the disarm it ends with on both autopilots (PX4's land detector and
        COM_DISARM_LAND, ArduCopter's LAND)."""
        v = self.vehicle
        self._say(f"landing at waypoint {self.nav.planner.reached} to take off again ...")
        self._hold_here()
        self._out.append(Run(Action.LAND))
        self._wait(t, 3.0 * max(v.altitude_m, 1.0) / 0.5 + 30.0, "the vehicle to land and disarm")

    def _heartbeat_landing_midway(self, t: float, was_armed: bool) -> None:
        if self.vehicle.armed:
            return
        if not self.vehicle.low:
            self._fell(t)
            return
        self._event(t, "landed and disarmed at the waypoint: arming to take off again")
        self._go(T.LANDED_MIDWAY, t)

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
        self._wait(t, FINISH_ACCEPT_S, f"the autopilot to accept {how}")

    def _enter_landing(self, t: float) -> None:
        # the hold setpoint goes on until the autopilot accepts the land (then it has the vehicle)
        m, v = self.mission, self.vehicle
        limit = 3.0 * max(v.altitude_m, m.altitude) / 0.7 + 30.0
        if self.options.on_finish == "rtl" and self._landing_for is None:
            limit += 2.0 * geometry.path_length([v.position or m.start, m.start]) / m.vehicle.max_speed
        self._wait(t, limit, "the vehicle to land and disarm")
        if not v.armed:
            self._land_ended(t)

    # -- frames: the rules are FrameRules' (frames.py) and in FLY FlyingRules' (flying.py) -----------

    def _heartbeat_finishing_landed(self, t: float, was_armed: bool) -> None:
        """FINISHING, a land (or RTL) asked: a vehicle that disarms on the ground has landed, answered or not.
        Under loss the land's COMMAND_ACK (and MAVSDK's resends) can be lost while the vehicle took the land: it
        landed and disarmed while the machine still waited for the answer, and that is the flight's end as asked,
        not a fall. A disarm in the air, or after a hold was asked, is what FrameRules says (a fall)."""
        v, asked = self.vehicle, FINISH_ACTION[self.options.on_finish]
        if was_armed and not v.armed and v.low and asked is not Action.HOLD:
            self._event(t, f"the vehicle landed and disarmed before the autopilot's answer to {asked.name.lower()} "
                           "came (lost on the link): it took the land")
            self.streaming = False
            self._go(T.LANDING_OK, t)  # LANDING's entry sees the disarm on the ground: FINISHED, landed
            return
        self._heartbeat_finishing(t, was_armed)

    def _on_frame(self, e: Frame, t: float) -> None:
        self._asked.streams.saw(e.msg, self.vehicle.sysid)
        self._device_answer(e.msg, t)
        news = self.vehicle.take(e.msg, self.record.dropped)
        if news is None and e.msg.get_srcSystem() == self.vehicle.sysid and \
                e.msg.get_srcComponent() == AUTOPILOT_COMPONENT:
            # any frame of the autopilot's (ATTITUDE, an invalid position) says the link lives: with no valid
            # position the heartbeats alone are 1 s apart, which read as silences of the link
            self._heard(t)
        self._react(ON_NEWS, news, e.msg, t)

    def _heartbeat_in_offboard_positioned(self, t: float, was_armed: bool) -> None:
        """FLYING / HOLDING: a mode of the vehicle's own while its positions have stopped is its failsafe for the
        lost position estimate (PX4's Descend), named as such; otherwise FrameRules' rule. PX4 stops the position
        stream and switches mode in one step, so the heartbeat showing the new mode may come before a position is
        missed: the setpoints stop at once, and the verdict waits for the next position (a mode someone else chose)
        or POSITION_GAP_S without one (the lost estimate)."""
        v = self.vehicle
        if not (v.armed and was_armed and not v.offboard and not v.recently_silent(t)):
            self._heartbeat_in_offboard(t, was_armed)
        elif self._position_t is None or (v.mode != POSITION_LOST_MODE and t - self._position_t <= POSITION_GAP_S):
            self._heartbeat_in_offboard(t, was_armed)  # not the failsafe's mode, and positions come: handed over
        elif t - self._position_t > POSITION_GAP_S:
            self._lose_position(t)
        elif self._foreign_mode_t is None:
            self._foreign_mode_t = t
            self.streaming = False  # not the companion's vehicle now, whatever the verdict

    def _foreign_mode_settled(self, t: float) -> bool:
        """A mode change waiting for its verdict (`_heartbeat_in_offboard_positioned`): settled now? A position
        came (someone else's mode: FrameRules' rule at the heartbeat's time), or none for POSITION_GAP_S."""
        if self._foreign_mode_t is None or self.phase not in IN_OFFBOARD:
            return False
        if self._position_t is not None and self._position_t > self._foreign_mode_t:
            self._heartbeat_in_offboard(t, True)
            if not self.done:  # back in offboard meanwhile: nothing ended, the stream goes on
                self._foreign_mode_t, self.streaming = None, True
            return self.done
        if t - self._position_t > POSITION_GAP_S:
            self._lose_position(t)
            return True
        return False

    def _on_output_closed(self, e: OutputClosed, t: float) -> None:
        self.record.output_closed_t = t

    def _on_heartbeat(self, hb, t: float) -> None:
        was_armed = self._take_heartbeat(hb, t)
        if was_armed is not None:
            self._react(ON_HEARTBEAT, self.phase, t, was_armed)

    def _on_position(self, msg, t: float) -> None:
        self._position_t = t
        if self._foreign_mode_settled(t):
            return
        if self._take_position(msg, t):
            self._react(ON_POSITION, self.phase, self.vehicle.position, self.vehicle.tag, t)

    # -- MAVSDK's answers and time passing: the rules are RequestRules' (requests.py) ---------------

    def _on_action(self, e: ActionDone, t: float) -> None:
        self._asked.answer(e, self._awaited())
        self._react(ON_ANSWER, (self.phase, e.action), e, t)

    def _check_time(self, t: float) -> None:
        heard_t, asked = self.vehicle.heard_t, self._asked
        if heard_t is not None and t - heard_t > self.options.link_timeout_s:
            self._link_lost(t, t - heard_t)
            return
        if self._foreign_mode_settled(t):
            return
        if self.phase in IN_OFFBOARD and self._positions_stopped(t):
            self._lose_position(t)
            return
        self._out.extend(asked.streams.due(t))
        self._ask_devices(t)
        if self.phase in IN_OFFBOARD and t - self.record.fly_start_t > self.timeout_s:
            self._fault(t, f"the mission did not finish within {self.timeout_s:.0f} s of flight")
            return
        if asked.retry_due(t):
            self._react(ON_RETRY, self.phase, t)
        if asked.overdue(t, self._awaited()):
            self._react(ON_DEADLINE, self.phase, t, default="_timed_out")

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
        self._out.append(command_long(command, *params))

    def _event(self, t: float, text: str) -> None:
        self.record.events.append((t, text))
        self._out.append(Say(t, text))

    def _say(self, text: str) -> None:
        self._event(self._t, text)

    def _flush(self) -> list[Out]:
        out, self._out = self._out, []
        self._asked.sent(out)
        return out
