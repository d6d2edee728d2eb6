"""FlightMachine: the whole flight of `companion fly` as one sans-I/O state machine.

Everything that decides what the companion does, from finding the autopilot to the vehicle's last
disarm, lives in this file, as h11's `_state.py` keeps its rules in one place. The machine is handed
events (each vehicle frame with its arrival time, the results of the MAVSDK actions it asked for,
and the shell's own inputs: time passing, Ctrl-C, stdout closed) and hands back actions (setpoints
to stream, commands to send, MAVSDK actions to run, lines for the user). It reads no clock and no
socket: times are the vehicle's (`VehicleClock`), so the shell, the replay of a log and the tests
drive the same machine the same way, and `replay --check` can re-fly a whole flight.

The phases and what moves them (`TRANSITIONS`, below, is the complete list; any other pair is a bug
and raises):

    CONNECTING --autopilot found--> WAIT_POSITION --position and home--> WAIT_READINGS --readings-->
    SELECT_MODE --armable mode--> ARMING --armed--> TAKING_OFF --take-off accepted--> CLIMBING
    --at altitude--> STARTING_OFFBOARD --offboard mode--> FLYING <--stale / fresh readings--> HOLDING
    FLYING --last waypoint--> FINISHING --land / rtl accepted--> LANDING --disarmed--> FINISHED
                              FINISHING --hold accepted--> FINISHED

and the endings, each with what the vehicle is doing then (`Ending`):

    any phase, airborne: a fault (timeout, no progress, planner failed, refusal) --> LANDING, then FAILED
    any phase: Ctrl-C --> INTERRUPTED (on the ground) or LANDING, then INTERRUPTED; a second Ctrl-C
               while landing --> INTERRUPTED, the autopilot landing on its own
    FLYING / HOLDING / STARTING_OFFBOARD: a mode the companion did not ask for --> HANDED_OVER
    any phase: nothing from the vehicle for `link_timeout_s` --> LINK_LOST (streaming stops for good)
    FLYING / HOLDING: disarmed in the air --> FAILED
    any phase: the autopilot rebooted (its boot time went back, or it fell silent and came back disarmed or
               booting) --> FAILED; the companion never takes the vehicle back by itself
    airborne: the position jumped further than the vehicle can fly (a GPS glitch, an estimator reset) --> LANDING

Link faults: a silence shorter than the vehicle's offboard-loss timeout leaves the flight as it was (the
keepalive repeats the last target, without its velocity). A silence after which the vehicle is in a mode of
its own (its failsafe took it) or one longer than `link_timeout_s` ends the flight LINK_LOST, and the
companion never grabs control back.

The mission frame is anchored where the vehicle stood when it armed: mission point = local NED
position - take-off position + mission start. A mission with a `home` (a place on the map) is instead
placed where it is on the map: local NED is converted through latitude/longitude about the vehicle's global
origin (GPS_GLOBAL_ORIGIN, else derived from HOME_POSITION) to the mission's frame about its home
(companion/world/geodesy.py, PX4's projection), so it flies where it was drawn, wherever the vehicle armed.
Every setpoint is tagged with the `time_boot_ms` of the LOCAL_POSITION_NED it answers,
so a log says which input caused which setpoint.
"""

from __future__ import annotations

import enum
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Literal

from pymavlink.dialects.v20 import ardupilotmega as dialect

from companion.exitcode import ExitCode
from companion.flight.offboard import (
    ARDUPILOT_GUIDED,
    AUTOPILOT_COMPONENT,
    PX4_HOLD,
    PX4_OFFBOARD,
    Setpoint,
    autopilot_name,
    is_armed,
    is_autopilot_heartbeat,
    is_offboard_mode,
    mode_name,
    scan_from_distance_sensor,
    scan_from_obstacle_distance,
    scan_in_body_frame,
    valid_position,
    valid_yaw,
)
from companion.link.clock import REBOOT_S, TIMED
from companion.planner import Mode, Planner
from companion.planner.profile import TRACKING_LAG_S, Limits, SpeedProfile
from companion.world import geodesy, geometry
from companion.world.geometry import RangeScan
from companion.world.mission import Mission

mavlink = dialect
Finish = Literal["land", "hold", "rtl", "return"]


class Phase(enum.Enum):
    CONNECTING = "connecting"
    WAIT_POSITION = "wait-position"
    WAIT_READINGS = "wait-readings"
    SELECT_MODE = "select-mode"
    ARMING = "arming"
    TAKING_OFF = "taking-off"
    CLIMBING = "climbing"
    STARTING_OFFBOARD = "starting-offboard"
    FLYING = "flying"
    HOLDING = "holding"  # obstacle readings stale: hold in offboard until they are fresh
    FINISHING = "finishing"  # land, hold or return asked of the autopilot
    LANDING = "landing"  # the autopilot lands (or returns); waiting for the disarm
    # the endings
    FINISHED = "finished"
    FAILED = "failed"
    HANDED_OVER = "handed-over"
    LINK_LOST = "link-lost"
    INTERRUPTED = "interrupted"


ENDINGS = frozenset({Phase.FINISHED, Phase.FAILED, Phase.HANDED_OVER, Phase.LINK_LOST, Phase.INTERRUPTED})
AIRBORNE = frozenset({Phase.CLIMBING, Phase.STARTING_OFFBOARD, Phase.FLYING, Phase.HOLDING, Phase.FINISHING})
IN_OFFBOARD = frozenset({Phase.FLYING, Phase.HOLDING})


class Trigger(enum.Enum):
    FOUND = "the autopilot answered"
    POSITIONED = "a position estimate and a home position"
    READINGS = "obstacle readings arrive"
    MODE_OK = "an armable mode"
    ARMED = "armed"
    TAKEOFF_OK = "take-off accepted"
    AT_ALTITUDE = "at the mission altitude"
    OFFBOARD = "in offboard mode"
    STALE = "obstacle readings stale"
    FRESH = "obstacle readings fresh again"
    MISSION_DONE = "the last waypoint reached"
    LANDING_OK = "land or return accepted"
    HOLD_OK = "hold accepted"
    DISARMED = "disarmed"
    LANDED_AFTER_FAULT = "disarmed after the companion's own landing"
    LANDED_AFTER_INTERRUPT = "disarmed after the landing Ctrl-C asked for"
    FAULT = "a fault: the companion lands the vehicle"
    FAULT_GROUND = "a fault on the ground"
    FOREIGN_MODE = "a mode the companion did not ask for"
    FELL = "disarmed in the air"
    LINK_LOST = "nothing from the vehicle"
    REBOOTED = "the autopilot rebooted"
    INTERRUPT = "Ctrl-C"


P, T = Phase, Trigger
_GROUND = (P.CONNECTING, P.WAIT_POSITION, P.WAIT_READINGS, P.SELECT_MODE)
_ALIVE = tuple(p for p in Phase if p not in ENDINGS)
TRANSITIONS: dict[tuple[Phase, Trigger], Phase] = {
    (P.CONNECTING, T.FOUND): P.WAIT_POSITION,
    (P.WAIT_POSITION, T.POSITIONED): P.WAIT_READINGS,
    (P.WAIT_READINGS, T.READINGS): P.SELECT_MODE,
    (P.SELECT_MODE, T.MODE_OK): P.ARMING,
    (P.ARMING, T.ARMED): P.TAKING_OFF,
    (P.TAKING_OFF, T.TAKEOFF_OK): P.CLIMBING,
    (P.CLIMBING, T.AT_ALTITUDE): P.STARTING_OFFBOARD,
    (P.STARTING_OFFBOARD, T.OFFBOARD): P.FLYING,
    (P.FLYING, T.STALE): P.HOLDING,
    (P.HOLDING, T.FRESH): P.FLYING,
    (P.FLYING, T.MISSION_DONE): P.FINISHING,
    (P.FINISHING, T.LANDING_OK): P.LANDING,
    (P.FINISHING, T.HOLD_OK): P.FINISHED,
    (P.LANDING, T.DISARMED): P.FINISHED,
    (P.LANDING, T.LANDED_AFTER_FAULT): P.FAILED,
    (P.LANDING, T.LANDED_AFTER_INTERRUPT): P.INTERRUPTED,
    **{(p, T.FAULT_GROUND): P.FAILED for p in _GROUND},
    **{(p, T.FAULT): P.LANDING for p in (P.ARMING, P.TAKING_OFF, *AIRBORNE)},
    **{(p, T.FAULT): P.FAILED for p in (P.LANDING,)},
    **{(p, T.INTERRUPT): P.INTERRUPTED for p in (*_GROUND, P.LANDING)},
    **{(p, T.INTERRUPT): P.LANDING for p in (P.ARMING, P.TAKING_OFF, *AIRBORNE)},
    **{(p, T.FOREIGN_MODE): P.HANDED_OVER for p in IN_OFFBOARD},
    **{(p, T.FELL): P.FAILED for p in (P.TAKING_OFF, *AIRBORNE, P.LANDING)},
    **{(p, T.LINK_LOST): P.LINK_LOST for p in _ALIVE},
    **{(p, T.REBOOTED): P.FAILED for p in _ALIVE},
}


class Action(enum.IntEnum):
    """What the shell asks MAVSDK to do for the machine (the numbers are the log's record values)."""

    CONNECT = 1
    ARM = 2
    TAKEOFF = 3
    LAND = 4
    HOLD = 5
    RTL = 6


class Outcome(enum.IntEnum):
    OK = 0
    DENIED = 1
    TIMEOUT = 2
    FAILED = 3


# -- events in ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Frame:
    """A frame from the vehicle, decoded, and its arrival time (vehicle seconds)."""

    t_s: float
    msg: Any


@dataclass(frozen=True)
class Tick:
    """Time passes without a frame (the shell ticks a few times a vehicle second)."""

    t_s: float


@dataclass(frozen=True)
class ActionDone:
    t_s: float
    action: Action
    outcome: Outcome


@dataclass(frozen=True)
class Interrupt:
    t_s: float


@dataclass(frozen=True)
class OutputClosed:
    """The user's terminal is gone (a closed pipe): the flight goes on, silently, to its end."""

    t_s: float


Event = Frame | Tick | ActionDone | Interrupt | OutputClosed


# -- actions out --------------------------------------------------------------------------------

@dataclass(frozen=True)
class SendSetpoint:
    setpoint: Setpoint


@dataclass(frozen=True)
class SendCommand:
    """COMMAND_LONG to the autopilot, from the companion's own component."""

    command: int
    params: tuple[float, ...]


@dataclass(frozen=True)
class Run:
    """A MAVSDK action to run; its result comes back as ActionDone."""

    action: Action
    altitude_m: float | None = None


@dataclass(frozen=True)
class Say:
    t_s: float
    text: str


Out = SendSetpoint | SendCommand | Run | Say


@dataclass(frozen=True)
class Ending:
    """How the flight ended: the end phase, why, what the vehicle is doing now, the exit code."""

    phase: Phase
    reason: str | None
    vehicle: str
    exit_code: int


@dataclass(frozen=True)
class Collision:
    t_s: float
    obstacle: str
    x_m: float
    y_m: float
    phase: str


@dataclass
class FlightRecord:
    """What the report needs, gathered as the flight goes (mission frame, x north / y east)."""

    track: list[tuple[float, float, float, str]] = field(default_factory=list)  # t_s, x, y, mode in offboard
    airborne: list[tuple[float, float, float]] = field(default_factory=list)  # t_s, x, y while armed
    events: list[tuple[float, str]] = field(default_factory=list)
    phases: list[tuple[float, str]] = field(default_factory=list)  # t_s, phase entered
    holds: list[tuple[float, float, float]] = field(default_factory=list)  # t_s, x, y where it held
    collisions: list[Collision] = field(default_factory=list)
    statustexts: list[tuple[float, int, str]] = field(default_factory=list)
    dropped: Counter = field(default_factory=Counter)  # invalid frames by type
    waypoints_reached: int = 0
    fly_start_t: float | None = None
    fly_end_t: float | None = None
    output_closed_t: float | None = None


@dataclass(frozen=True)
class MachineOptions:
    """Everything that shapes the machine's decisions (and so must be the same when a log is replayed)."""

    known_map: bool = False
    virtual_sensor: bool = False
    on_finish: Finish = "land"
    timeout_s: float | None = None  # the whole mission, vehicle seconds in offboard; None: no limit
    stall_s: float = 60.0  # no progress toward the waypoint this long: the flight is stuck
    feed_forward: bool = True  # position + velocity setpoints (False: position only)
    yaw_along_path: bool = False  # turn the nose along the path (False: leave the heading alone)
    link_timeout_s: float = 3.0
    stale_after_s: float = 0.5
    position_wait_s: float = 120.0  # real ArduPilot has no position until its EKF uses GPS (~40 s)
    where: str = "the vehicle"  # for messages: the URL or "the built-in sim"

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


ARM_WAIT_S, RETRY_S, MODE_WAIT_S, READINGS_WAIT_S, HOME_WAIT_S = 60.0, 0.5, 5.0, 5.0, 30.0
FINISH_ACTION = {"land": Action.LAND, "hold": Action.HOLD, "rtl": Action.RTL, "return": Action.LAND}  # by --on-finish
ANSWER_GRACE_S = 5.0  # vehicle seconds after a late answer for the vehicle to show it (armed, a new mode)
OFFBOARD_TRIES, OFFBOARD_RETRY_S = 3, 2.0
PROGRESS_M = 2.0  # nearer the waypoint by this much, or a cell this wide not flown over, is progress
PLAN_PERIOD_S = 0.1  # the planner steps on every reading and at least this often (vehicle s)
GROUND_M = 1.0  # a disarm below this height above the take-off point is a landing
CLIMBING_M = 0.5  # this far above the take-off point after a take-off request: the vehicle is taking off
TAKEOFF_CHECK_S = 3.0  # vehicle s to see a refused take-off climb all the same (its first answer was lost)
SILENCE_S = 0.5  # vehicle seconds without a heartbeat or position that count as a silence of the link
RECENT_SILENCE_S = 3.0  # a mode change this soon after a silence is the vehicle's link-loss failsafe
REBOOT_GAP_S = 1.0  # silent this long, then disarmed: the autopilot rebooted
# the position may differ from where its last position and velocity put it by this much (m) plus what
# max_acceleration allows in the time between (a GPS glitch or an estimator reset jumps further)
JUMP_M = 2.0
JUMP_CHECK_S = 1.0  # positions further apart than this (vehicle s) are not compared: nothing to predict from
BOOTING = (mavlink.MAV_STATE_BOOT,)  # (UNINIT is 0, what a careless sender leaves in the field)


class FlightMachine:
    def __init__(self, mission: Mission, options: MachineOptions | None = None):
        o = options or MachineOptions()
        self.mission = mission.with_known_map() if o.known_map else mission
        self.options = o
        self.stale_after_s = math.inf if o.known_map else o.stale_after_s
        self.acceptance_m = max(self.mission.planner.step, 0.5)
        self.planner = Planner(self.mission, known_map=o.known_map, lookahead_m=self.mission.planner.lookahead,
                               acceptance_m=self.acceptance_m)
        # the true obstacles: --virtual-sensor readings and the collision check; a moving one where it is at the
        # vehicle's time (obstacle_time)
        self.truth = self.mission.scene()
        self._epoch_s: float | None = None  # the autopilot's boot time less our time line, at its first position
        self.timeout_s = math.inf if o.timeout_s is None else o.timeout_s
        v = self.mission.vehicle
        self.limits = Limits(v.max_speed, v.max_acceleration)
        self.phase = Phase.CONNECTING
        self.record = FlightRecord()
        self.ending: Ending | None = None
        self.setpoint: Setpoint | None = None
        self.streaming = False
        # what the machine knows of the vehicle
        self.sysid: int | None = None
        self.autopilot: int | None = None
        self.heartbeat = None
        self.armed = False
        self.mode = "?"
        self.anchor: tuple[float, float, float] | None = None  # local NED where the vehicle armed
        self.position: tuple[float, float] | None = None  # mission frame
        self.altitude_m = 0.0  # above the take-off point
        self.yaw_rad = 0.0
        self.velocity: tuple[float, float] = (0.0, 0.0)  # m/s, x north / y east
        self.scan: RangeScan | None = None
        self.scan_t: float | None = None
        self._scan_in_body = True
        self.home = False
        self.home_geo: tuple[float, float, float, float] | None = None  # HOME_POSITION: lat, lon deg, x, y m
        self.origin_geo: tuple[float, float] | None = None  # GPS_GLOBAL_ORIGIN: lat, lon deg
        self._geo: tuple[geodesy.Shift, geodesy.Shift] | None = None  # (local -> mission, mission -> local)
        self._t = 0.0
        self._heard_t: float | None = None  # last HEARTBEAT or position from the autopilot
        self._silence: tuple[float, float] | None = None  # (t_s it ended, seconds) of the last silence of the link
        self._boot_ms: int | None = None  # the autopilot's newest time_boot_ms
        self._last_fix: tuple[int, tuple[float, float], tuple[float, float]] | None = None  # boot ms, local xy, v
        self._mavsdk_ready = False
        self._deadline: tuple[float, str] | None = None  # (t_s, what it waited for)
        # actions sent and not answered yet, by action. MAVSDK resends a command whose answer is lost on its
        # own wall-clock timer and always answers (the shell bounds it in wall time too): at a speed-up its 2 s
        # are many vehicle seconds, so a phase's vehicle-time wait for its action does not run out while that
        # answer is due (`_check_retries`); the answer decides
        self._unanswered: dict[Action, int] = {}
        self._retry_t: float | None = None
        self._tries = 0
        self._ready_setpoints = 0
        self._hold_at: tuple[float, float] | None = None
        self._pending: tuple[Phase, str, int] | None = None  # the ending a landing leads to: phase, why, code
        self._best: tuple[int, float, float] | None = None  # (waypoint, distance, since t_s): progress
        self._in_contact = False
        self._visited: set[tuple[int, int]] = set()
        self._planned: tuple[float, Any] | None = None  # (t_s, PlannerOutput) of the planner's last step
        self._profile: SpeedProfile | None = None  # the speed profile along that output's path
        self._last_speed: float | None = None  # what the last setpoint in flight asked for, m/s
        self._tag = 0  # time_boot_ms of the newest position
        self._plan_due: tuple[float, tuple[float, float]] | None = None  # a planner step left for the next event
        self._flew = False  # ever above GROUND_M
        self._last_refusal = "no answer"
        self._chunks: dict[int, list[str]] = {}
        self._hold_accepted = False
        self._returning = False  # --on-finish return: the mission is done, the planner flies back to the start
        self._takeoff_refused: str | None = None  # the refusal of a take-off that may be a resend's
        self.position_local: tuple[float, float, float] | None = None
        self._out: list[Out] = []

    @property
    def done(self) -> bool:
        return self.phase in ENDINGS

    @property
    def flavour(self) -> str:
        return "ardupilot" if self.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA else "px4"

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
        if self._plan_due is not None:
            self._plan_deferred()
            if self.done:
                return self._flush()
        if isinstance(event, Frame):
            self._on_frame(event.msg, t)
        elif isinstance(event, ActionDone):
            self._on_action(event, t)
        elif isinstance(event, Interrupt):
            self._on_interrupt(t)
        elif isinstance(event, OutputClosed):
            self.record.output_closed_t = t
        if not self.done:
            self._check_time(t)
        return self._flush()

    # -- transitions --------------------------------------------------------------------------------

    def _go(self, trigger: Trigger, t: float) -> None:
        try:
            new = TRANSITIONS[self.phase, trigger]
        except KeyError:
            raise RuntimeError(f"no transition from {self.phase.name} on {trigger.name}") from None
        self.phase = new
        self._deadline, self._retry_t, self._tries = None, None, 0
        self._record_phase(t)
        self._enter(new, t)

    def _record_phase(self, t: float) -> None:
        self.record.phases.append((t, self.phase.value))

    def _enter(self, phase: Phase, t: float) -> None:
        """What each phase does on entry."""
        m = self.mission
        if phase is P.WAIT_POSITION:
            name = autopilot_name(self.autopilot)
            self._say(f"found {'an' if name[0] in 'AEIOU' else 'a'} {name} autopilot (system {self.sysid})")
            if self.flavour == "ardupilot":  # ArduPilot streams nothing it was not asked for
                for msg_id, hz in ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0),
                                   (mavlink.MAVLINK_MSG_ID_ATTITUDE, 20.0),
                                   (mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, 10.0),
                                   (mavlink.MAVLINK_MSG_ID_HOME_POSITION, 1.0)):
                    self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
            self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
            if m.home is not None:  # placed on the map: the origin of the vehicle's local frame
                self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
            if self.position is None:
                self._say("waiting for a position estimate ...")
            self._wait(t, self.options.position_wait_s + HOME_WAIT_S, "a position estimate and a home position")
            self._retry_t = t + 2.0
        elif phase is P.WAIT_READINGS:
            if self.options.known_map or self.options.virtual_sensor:
                self._go(T.READINGS, t)
                return
            self._wait(t, READINGS_WAIT_S, "obstacle readings")
        elif phase is P.SELECT_MODE:
            hb = self.heartbeat
            if self.flavour == "px4" and is_offboard_mode(hb):
                # PX4 returns to the mode last selected when it disarms, and refuses to arm in OFFBOARD
                self._say(f"the vehicle is in {self.mode}: selecting Hold before arming")
                self._command(mavlink.MAV_CMD_DO_SET_MODE, *PX4_HOLD)
            elif self.flavour == "ardupilot" and not is_offboard_mode(hb):
                # MAVSDK's arm() would pick BRAKE from LAND, which is not armable; GUIDED is
                self._say(f"the vehicle is in {self.mode}: selecting GUIDED before arming")
                self._command(mavlink.MAV_CMD_DO_SET_MODE, *ARDUPILOT_GUIDED)
            else:
                self._go(T.MODE_OK, t)
                return
            self._wait(t, MODE_WAIT_S, "an armable mode")
        elif phase is P.ARMING:
            self._say("arming ...")
            self._out.append(Run(Action.ARM))
            self._wait(t, ARM_WAIT_S, "the vehicle to arm")
        elif phase is P.TAKING_OFF:
            self._say(f"taking off to {m.altitude:g} m ...")
            self._out.append(Run(Action.TAKEOFF, m.altitude))
            self._wait(t, 30.0, "the take-off to be accepted")
        elif phase is P.CLIMBING:
            climb_s = 3.0 * m.altitude / m.vehicle.max_climb_rate + 20.0
            self._wait(t, climb_s, f"the mission altitude ({m.altitude:g} m)")
        elif phase is P.STARTING_OFFBOARD:
            self._say(f"at altitude {self.altitude_m:.1f} m: ready for offboard control")
            self.streaming = True  # setpoints first, then the mode switch: PX4 refuses OFFBOARD without them
            self._ready_setpoints = 0
            self._wait(t, OFFBOARD_TRIES * OFFBOARD_RETRY_S + 1.0, "offboard mode")
        elif phase is P.FLYING:
            if self.record.fly_start_t is None:
                self.record.fly_start_t = t
                self._best = (0, math.inf, t)
                self._say(f"offboard control in {self.mode}: flying {len(m.waypoints)} waypoint(s)")
        elif phase is P.FINISHING:
            self.record.fly_end_t = t
            self._say(f"last waypoint reached at ({self.position[0]:.1f}, {self.position[1]:.1f})")
            self._hold_at = self.position
            self._finish_action(t)
        elif phase is P.LANDING:
            # the hold setpoint goes on until the autopilot accepts the land (then it has the vehicle)
            limit = 3.0 * max(self.altitude_m, m.altitude) / 0.7 + 30.0
            if self.options.on_finish == "rtl" and self._pending is None:
                limit += 2.0 * geometry.path_length([self.position or m.start, m.start]) / m.vehicle.max_speed
            self._wait(t, limit, "the vehicle to land and disarm")
            if not self.armed:
                self._land_ended(t)

    def _finish_action(self, t: float) -> None:
        how = self.options.on_finish
        if how == "rtl" and self.position is not None and not self.planner.memory.segment_free(
                self.position, self.mission.start):
            sx, sy = self.mission.start
            self._event(t, f"WARNING: the straight line home from ({self.position[0]:.1f}, {self.position[1]:.1f}) "
                           f"to ({sx:.1f}, {sy:.1f}) crosses an obstacle the companion knows of; the autopilot's RTL "
                           "flies that line (use --on-finish return to fly back round it)")
        self._say({"land": "landing ...", "hold": "holding", "rtl": "returning to launch ...",
                   "return": "back at the start: landing ..."}[how])
        self._out.append(Run(FINISH_ACTION[how]))
        self._wait(t, 10.0, f"the autopilot to accept {how}")

    def _end(self, phase: Phase, reason: str | None, vehicle: str, code: int, t: float) -> None:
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

    def _fault(self, t: float, why: str, code: int = ExitCode.FAILED, ending: Phase = P.FAILED) -> None:
        """A fault. On the ground: end here. Armed: hold where it is, then land, then end."""
        if self.phase in _GROUND:
            self._go(T.FAULT_GROUND, t)
            self._end(P.FAILED, why, "on the ground, disarmed", code, t)
            return
        if self.phase is P.LANDING:  # the land itself failed: nothing more the companion can do
            self._go(T.FAULT, t)
            first = self._pending[1] + "; then " if self._pending else ""
            self._end(P.FAILED, first + why, "under the autopilot's control (its own failsafe once the setpoints "
                      "stop)", ExitCode.FAILED, t)
            return
        self._pending = (ending, why, code)
        if self.armed:
            self._say(f"{why}: holding, then landing")
            self._hold_here()
            self._out.append(Run(Action.LAND))
        self._go(T.FAULT, t)

    def _land_ended(self, t: float) -> None:
        """Disarmed while landing: where the landing was heading (FINISHED, or the fault's ending)."""
        low = self.anchor is None or self.altitude_m < GROUND_M
        phase, why, code = self._pending or (P.FINISHED, None, ExitCode.OK)
        if not low:
            self._fell(t)
            self._end(P.FAILED, why or f"the vehicle disarmed {self.altitude_m:.1f} m above the ground "
                      "(a collision, a kill switch or a failsafe)", f"disarmed {self.altitude_m:.1f} m up",
                      ExitCode.FAILED, t)
            return
        self._go({P.FINISHED: T.DISARMED, P.FAILED: T.LANDED_AFTER_FAULT,
                  P.INTERRUPTED: T.LANDED_AFTER_INTERRUPT}[phase], t)
        self._end(phase, why, "landed and disarmed" if self._flew else "on the ground, disarmed", code, t)

    # -- frames -------------------------------------------------------------------------------------

    def _on_frame(self, msg, t: float) -> None:
        kind = msg.get_type()
        if self.sysid is None and is_autopilot_heartbeat(msg):
            self.sysid, self.autopilot = msg.get_srcSystem(), int(msg.autopilot)  # the first autopilot heard
        if msg.get_srcSystem() != self.sysid:
            return
        if kind == "HEARTBEAT":
            if is_autopilot_heartbeat(msg, self.sysid):
                self._heard(t)
                if not self.done:
                    self._on_heartbeat(msg, t)
            return
        if msg.get_srcComponent() != AUTOPILOT_COMPONENT and kind != "OBSTACLE_DISTANCE":
            return  # a camera or gimbal of the same system: not the vehicle's state
        if kind in TIMED and self._rebooted(int(msg.time_boot_ms), t):
            return
        if kind == "LOCAL_POSITION_NED":
            if not valid_position(msg):
                self.record.dropped[kind] += 1
                return
            self._heard(t)
            if not self.done:
                self._on_position(msg, t)
        elif kind == "ATTITUDE":
            if valid_yaw(msg):
                self.yaw_rad = float(msg.yaw)
            else:
                self.record.dropped[kind] += 1
        elif kind == "HOME_POSITION":
            self.home = True
            if msg.latitude or msg.longitude:  # 0, 0: a home without GPS
                self.home_geo = (msg.latitude * 1e-7, msg.longitude * 1e-7, float(msg.x), float(msg.y))
            self._check_positioned(t)
        elif kind == "GPS_GLOBAL_ORIGIN":
            if msg.latitude or msg.longitude:
                self.origin_geo = (msg.latitude * 1e-7, msg.longitude * 1e-7)
        elif kind in ("OBSTACLE_DISTANCE", "DISTANCE_SENSOR") and not self.options.virtual_sensor:
            scan = scan_from_obstacle_distance(msg) if kind == "OBSTACLE_DISTANCE" else scan_from_distance_sensor(msg)
            if scan is None:
                if kind == "OBSTACLE_DISTANCE":  # a downward DISTANCE_SENSOR is no reading, not a bad one
                    self.record.dropped[kind] += 1
                return
            self.scan, self.scan_t, self._scan_in_body = scan, t, scan_in_body_frame(msg)
            if self.phase is P.WAIT_READINGS:
                self._go(T.READINGS, t)
        elif kind == "STATUSTEXT":
            self._on_statustext(msg, t)

    def _heard(self, t: float) -> None:
        """A heartbeat or a position: the link is alive. After a silence the ticks did not catch (a vehicle whose
        clock ran on faster than ours), one longer than link_timeout_s is a lost link all the same."""
        if self._heard_t is not None and t - self._heard_t > SILENCE_S and self.phase not in _GROUND:
            self._silence = (t, t - self._heard_t)
            self._event(t, f"the link was silent for {t - self._heard_t:.1f} s")
            if t - self._heard_t > self.options.link_timeout_s:
                self._link_lost(t, t - self._heard_t, back=True)
                return
        self._heard_t = t

    def _rebooted(self, boot_ms: int, t: float) -> bool:
        """The autopilot's clock went back further than any reordering explains: it restarted."""
        last, self._boot_ms = self._boot_ms, max(boot_ms, self._boot_ms or 0)
        if last is None or boot_ms >= last - REBOOT_S * 1e3:
            return False
        self._boot_ms = boot_ms
        self._reboot(t, f"its boot time went back from {last / 1e3:.1f} s to {boot_ms / 1e3:.1f} s")
        return True

    def _reboot(self, t: float, how: str) -> None:
        was = f"it was {self.altitude_m:.1f} m up" if self.armed and self._flew else "it was on the ground"
        self._go(T.REBOOTED, t)
        self._end(P.FAILED, f"the autopilot rebooted ({how}); the companion stopped streaming and will not take "
                  "the vehicle back", f"rebooted: disarmed, in its boot mode ({was} when it stopped)",
                  ExitCode.FAILED, t)

    def _on_statustext(self, msg, t: float) -> None:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
        # the vehicle's words reach the user's terminal: no control characters (an escape sequence, a bell, a
        # carriage return over the line before), whatever a faulty or hostile sender put there
        text = "".join(c if c.isprintable() else " " for c in text.rstrip("\x00"))  # same length: chunks stay whole
        if msg.id:  # MAVLink 2 chunks: a text longer than 50 characters comes in pieces with one id
            chunks = self._chunks.setdefault(msg.id, [])
            chunks.append(text)
            if len(text) == 50 and len(chunks) < 40 and len(self._chunks) < 64:  # bounded: a 2,000-character text
                return  # more to come
            text = "".join(self._chunks.pop(msg.id))
        if len(self.record.statustexts) >= 1000:  # a vehicle (or a spoofer) that never stops talking: counted only
            self.record.dropped["STATUSTEXT"] += 1
            return
        self.record.statustexts.append((t, int(msg.severity), text))
        if msg.severity <= mavlink.MAV_SEVERITY_CRITICAL and self.armed:
            self._say(f"vehicle {('EMERGENCY', 'ALERT', 'CRITICAL')[msg.severity]}: {text}")

    def _on_heartbeat(self, hb, t: float) -> None:
        armed, mode = is_armed(hb), mode_name(hb)
        was_armed, old_mode = self.armed, self.mode
        if self.phase not in _GROUND and self.heartbeat is not None:
            silent = self._silence is not None and self._silence[0] == t and self._silence[1] >= REBOOT_GAP_S
            if hb.system_status in BOOTING:
                self._reboot(t, "its heartbeat says it is booting")
                return
            if was_armed and not armed and silent:
                self._reboot(t, f"it fell silent for {self._silence[1]:.1f} s and came back disarmed")
                return
        self.armed, self.mode, self.heartbeat = armed, mode, hb
        if mode != old_mode:
            # PX4 goes back to the mode last chosen when it disarms: OFFBOARD after our flights; it flies nothing
            why = (", disarmed: PX4 goes back to the last mode chosen when it disarms"
                   if self.flavour == "px4" and not armed and is_offboard_mode(hb) else "")
            self._event(t, f"vehicle mode {mode}{why}")
        p = self.phase
        if p is P.CONNECTING:
            self._check_found(t)
        elif p is P.SELECT_MODE:
            if (self.flavour == "px4") != is_offboard_mode(hb):
                self._go(T.MODE_OK, t)
        elif p is P.ARMING and armed:
            self._go(T.ARMED, t)
        elif p is P.STARTING_OFFBOARD and is_offboard_mode(hb) and self._ready_setpoints > 0:
            self._go(T.OFFBOARD, t)
        elif p in IN_OFFBOARD or p is P.STARTING_OFFBOARD:
            if was_armed and not armed:
                self._fell(t)
                self._end(P.FAILED, "the vehicle disarmed in flight (a collision, a kill switch, a failsafe or an "
                          "autopilot reboot)", f"disarmed {self.altitude_m:.1f} m up", ExitCode.FAILED, t)
            elif p in IN_OFFBOARD and not is_offboard_mode(hb) and self._silence is not None \
                    and t - self._silence[0] <= RECENT_SILENCE_S:
                self._go(T.LINK_LOST, t)
                self._end(P.LINK_LOST, f"the link was silent for {self._silence[1]:.1f} s and the vehicle's failsafe "
                          f"took it (now in {mode}); the companion stopped streaming and will not take it back",
                          f"in {mode} under its own failsafe; offboard setpoints stopped", ExitCode.FAILED, t)
            elif p in IN_OFFBOARD and not is_offboard_mode(hb):
                self._go(T.FOREIGN_MODE, t)
                self._end(P.HANDED_OVER, f"the vehicle switched to {mode}, which the companion did not ask for",
                          f"in {mode} under the control of a pilot, a ground station or a failsafe; offboard "
                          "setpoints stopped", ExitCode.FAILED, t)
        elif p is P.FINISHING and armed:
            self._holding(t)
        elif p in (P.TAKING_OFF, P.CLIMBING, P.FINISHING) and was_armed and not armed:
            self._fell(t)
            self._end(P.FAILED, f"the vehicle disarmed while {p.value}", f"disarmed {self.altitude_m:.1f} m up",
                      ExitCode.FAILED, t)
        elif p is P.LANDING and not armed:
            self._land_ended(t)

    def _check_found(self, t: float) -> None:
        if self.phase is P.CONNECTING and self._mavsdk_ready and self.heartbeat is not None:
            self._go(T.FOUND, t)
            self._check_positioned(t)

    def _check_positioned(self, t: float) -> None:
        placed = self.mission.home is None or self.home_geo is not None  # a map mission needs the vehicle's lat/lon
        if self.phase is P.WAIT_POSITION and self.home and placed and self.position_local is not None:
            self._go(T.POSITIONED, t)

    def _place_on_map(self, t: float) -> None:
        """A mission with a home: the frames' conversion, fixed at arming from the vehicle's global origin."""
        h = self.mission.home
        if self.origin_geo is not None:
            origin = geodesy.Reference(*self.origin_geo)
        else:  # HOME_POSITION's x, y are home in the local frame: the origin is that far back from it
            lat, lon, x, y = self.home_geo
            origin = geodesy.Reference(*geodesy.Reference(lat, lon).reproject(-x, -y))
        home = geodesy.Reference(h.lat, h.lon)
        self._geo = (geodesy.Shift(origin, home), geodesy.Shift(home, origin))
        x, y = self.to_mission(self.anchor[0], self.anchor[1])
        sx, sy = self.mission.start
        self._event(t, f"the mission is placed on the map about its home ({h.lat:.7f}, {h.lon:.7f}); the vehicle "
                       f"armed at ({x:.1f}, {y:.1f}) in its frame, {math.dist((x, y), (sx, sy)):.1f} m from the start")
        (x0, y0), (x1, y1) = self.mission.world.bounds
        if not (x0 <= x <= x1 and y0 <= y <= y1):  # its setpoints are kept inside: it will fly to the edge first
            self._event(t, f"WARNING: the vehicle armed outside the mission's bounds {[[x0, y0], [x1, y1]]}")

    def to_mission(self, north_m: float, east_m: float) -> tuple[float, float]:
        """A point of the vehicle's local NED in the mission frame (once armed)."""
        if self._geo is not None:
            return self._geo[0](north_m, east_m)
        sx, sy = self.mission.start
        return north_m - self.anchor[0] + sx, east_m - self.anchor[1] + sy

    def to_local(self, x: float, y: float) -> tuple[float, float]:
        """A point of the mission frame in the vehicle's local NED (once armed)."""
        if self._geo is not None:
            return self._geo[1](x, y)
        sx, sy = self.mission.start
        return x - sx + self.anchor[0], y - sy + self.anchor[1]

    def _on_position(self, msg, t: float) -> None:
        local = (float(msg.x), float(msg.y), float(msg.z))
        if self._epoch_s is None:
            self._epoch_s = msg.time_boot_ms * 1e-3 - t
        jump = self._jumped(int(msg.time_boot_ms), (local[0], local[1]), (float(msg.vx), float(msg.vy)))
        self.position_local = local
        self.velocity = (float(msg.vx), float(msg.vy))
        if self.phase is P.WAIT_POSITION:
            self._check_positioned(t)
        if self.anchor is None:
            if not self.armed:
                return
            self.anchor = local
            if self.mission.home is not None:
                self._place_on_map(t)
        pos = self.to_mission(local[0], local[1])
        self.position, self.altitude_m = pos, self.anchor[2] - local[2]
        self._flew = self._flew or self.altitude_m >= GROUND_M
        tag = self._tag = int(msg.time_boot_ms)
        if jump is not None and self.armed and self.phase in (*AIRBORNE, P.TAKING_OFF):
            # the estimate moved where the vehicle cannot have flown: everything the companion knows (its map, the
            # path) is anchored to the old one. Hold here, in the new estimate's frame (a target where the vehicle
            # says it is keeps it where it really is), and land: vertically, away from nothing it cannot see
            self._fault(t, f"the position jumped by {jump:.1f} m, further than the vehicle can fly (a GPS glitch or "
                           "an estimator reset): the obstacle map no longer lines up with it")
            return
        if self.armed:
            self.record.airborne.append((t, pos[0], pos[1]))
            self._check_contact(t, pos)
        p = self.phase
        if p is P.TAKING_OFF:
            self._check_climbing(t)
            p = self.phase
        if p is P.CLIMBING and self.altitude_m >= 0.9 * self.mission.altitude:
            self._go(T.AT_ALTITUDE, t)
            p = self.phase
        if p is P.STARTING_OFFBOARD:
            self._emit(pos, tag, "READY")
            self._ready_setpoints += 1
            if self._ready_setpoints >= 3 and (self._retry_t is None or t >= self._retry_t) \
                    and self._tries < OFFBOARD_TRIES and not is_offboard_mode(self.heartbeat):
                p1, p2, p3 = ARDUPILOT_GUIDED if self.flavour == "ardupilot" else PX4_OFFBOARD
                self._command(mavlink.MAV_CMD_DO_SET_MODE, p1, p2, p3)
                self._tries += 1
                self._retry_t = t + OFFBOARD_RETRY_S
            elif is_offboard_mode(self.heartbeat):
                self._go(T.OFFBOARD, t)
        elif p in IN_OFFBOARD:
            self._fly(pos, tag, t)
        elif p in (P.FINISHING, P.LANDING) and self._hold_at is not None and self.streaming:
            self._emit(self._hold_at, tag, "HOLD")

    def _jumped(self, boot_ms: int, xy: tuple[float, float], v: tuple[float, float]) -> float | None:
        """How far this position lies from where the last one and its velocity put the vehicle, when that is more
        than the vehicle's acceleration allows (None: a plausible move, or nothing to compare with)."""
        last, self._last_fix = self._last_fix, (boot_ms, xy, v)
        if last is None:
            return None
        dt = (boot_ms - last[0]) * 1e-3
        if not 0.0 < dt <= JUMP_CHECK_S:
            return None
        (x0, y0), (vx, vy) = last[1], last[2]
        miss = math.hypot(xy[0] - x0 - vx * dt, xy[1] - y0 - vy * dt)
        return miss if miss > JUMP_M + self.mission.vehicle.max_acceleration * dt * dt else None

    def obstacle_time(self, t: float) -> float:
        """The time a moving obstacle's motion counts in (the mission's t = 0 is the sim's start) for a time t of
        our time line: the autopilot's boot time, as its first position told it (our time line runs on from
        there without a jump)."""
        return t + (self._epoch_s or 0.0)

    def _check_contact(self, t: float, pos: tuple[float, float], slack_m: float = 0.0) -> None:
        """The flown track against the mission's true obstacles, in every phase: a touch is a collision."""
        d, shape = self.truth.nearest(pos, self.obstacle_time(t))
        touching = shape is not None and d < self.mission.vehicle.radius + slack_m
        if touching and not self._in_contact:
            c = Collision(t, shape.name, pos[0], pos[1], self._activity())
            self.record.collisions.append(c)
            self._say(f"COLLISION: the vehicle touches {c.obstacle} at ({c.x_m:.1f}, {c.y_m:.1f}) while {c.phase}")
        self._in_contact = touching

    def _fell(self, t: float) -> None:
        """Disarmed in the air. Within one position step of a true obstacle that is a collision: the vehicle
        stops where it touched, before it reports the position that would show the touch."""
        track = self.record.airborne
        if len(track) >= 2 and not self._in_contact:
            (_, x0, y0), (_, x1, y1) = track[-2], track[-1]
            self._check_contact(t, (x1, y1), slack_m=2.0 * math.dist((x0, y0), (x1, y1)))
        self._go(T.FELL, t)

    def _activity(self) -> str:
        """What the vehicle is doing, in words, for messages."""
        if self.phase is P.LANDING and self._pending is None and self.options.on_finish == "rtl":
            return "returning to launch"
        if self._returning and self.phase is P.FLYING:
            return "returning to the start"
        return {P.FLYING: "flying the mission", P.HOLDING: "holding"}.get(self.phase, self.phase.value)

    # -- the FLY phase: the planner -----------------------------------------------------------------

    def _fly(self, pos: tuple[float, float], tag: int, t: float) -> None:
        mode = "HOLD" if self.phase is P.HOLDING else self.planner.mode.value
        self.record.track.append((t, pos[0], pos[1], mode))
        due = self._planned is None or t - self._planned[0] >= PLAN_PERIOD_S
        if self.options.virtual_sensor and due:
            s = self.mission.sensor
            # cast with bearings from north (yaw 0): a scan in the mission frame, never turned by the
            # vehicle's yaw (ArduPilot turns its nose along the path in GUIDED; PX4 keeps its heading)
            self.scan, self.scan_t, self._scan_in_body = (
                geometry.cast_scan(self.truth.near(pos, s.range, self.obstacle_time(t)), pos, 0.0, s.sectors, s.range,
                                   s.min_range), t, False)
        age = math.inf if self.scan_t is None else t - self.scan_t
        if age > self.stale_after_s:
            self._last_speed = None
            if self.phase is P.FLYING:
                self._hold_at = pos
                self.record.holds.append((t, pos[0], pos[1]))
                why = "none received yet" if self.scan_t is None else f"last {age:.2f} s ago"
                self._event(t, f"obstacle readings stale ({why}): holding at ({pos[0]:.1f}, {pos[1]:.1f})")
                self._go(T.STALE, t)
            self._emit(self._hold_at, tag, "HOLD")
            return
        if self.phase is P.HOLDING:
            self._event(t, "obstacle readings fresh again: resuming")
            self._go(T.FRESH, t)
        if self.scan is None and not due:
            # nothing new to plan on: the planner's last path, flown from this position (the planner runs
            # on every reading and at least every PLAN_PERIOD_S, the speed profile on every position)
            out = self._planned[1]
        elif self._profile is not None and self.phase is P.FLYING:
            # answer this position from the plan in hand and plan on the news before the next event: the
            # setpoint never waits for the planner (an A* run takes from a millisecond to tens of them); the
            # new plan flies from the next position on, 1/30 s later
            self._plan_due = (t, pos)
            out = self._planned[1]
        else:
            out = self._plan(t, pos)
            if out is None:
                return
        ref = self._profile.reference(pos, self.velocity, self.options.feed_forward, self._last_speed,
                                      TRACKING_LAG_S[self.flavour])
        self._last_speed = ref.speed_m_s if out.mode in (Mode.APF, Mode.ASTAR) else None
        self._emit(ref.position, tag, out.mode.value if out.mode in (Mode.APF, Mode.ASTAR) else "HOLD",
                   ref.velocity, ref.heading_rad if self.options.yaw_along_path and ref.speed_m_s > 0.5 else None)
        self._check_done(out, pos, t)

    def _plan(self, t: float, pos: tuple[float, float]):
        """One planner step on the newest reading; None when the flight ended or lands because of it."""
        out = self.planner.step(t, pos, self.yaw_rad if self._scan_in_body else 0.0, self.scan)
        self.scan = None  # each reading is fed once
        self._planned = (t, out)
        self._profile = SpeedProfile(out.path, self.limits, stops=out.stops)
        self._react(t, pos, out)
        return None if self.done or self.phase is P.LANDING else out

    def _plan_deferred(self) -> None:
        """The planner step a position left for later (see _fly), before anything else happens."""
        (t, pos), self._plan_due = self._plan_due, None
        if self.phase is P.FLYING:
            out = self._plan(t, pos)
            if out is not None:
                self._check_done(out, pos, t)

    def _check_done(self, out, pos: tuple[float, float], t: float) -> None:
        if self.phase is not P.FLYING:
            return
        if out.mode is Mode.DONE and math.dist(pos, self.planner.waypoints[-1]) <= self.acceptance_m:
            if self.options.on_finish == "return" and not self._returning:
                self._returning = True
                self.record.waypoints_reached = len(self.mission.waypoints)
                sx, sy = self.mission.start
                self._event(t, f"last waypoint reached at ({pos[0]:.1f}, {pos[1]:.1f}): returning to the start "
                               f"({sx:.1f}, {sy:.1f}) round what the planner knows")
                self.planner.extend([self.mission.start])
                self._best = (self.planner.wp, math.inf, t)
            else:
                self._go(T.MISSION_DONE, t)

    def _react(self, t: float, pos: tuple[float, float], out) -> None:
        """What a fresh planner output means for the flight: its events, progress, a failure."""
        for t_s, text in out.events:
            self._event(t_s, text)
        self.record.waypoints_reached = min(out.waypoint_index, len(self.mission.waypoints))
        if out.mode is Mode.FAILED:
            self._fault(t, f"the planner failed: {self.planner.stats.failure}")
            return
        self._watch_progress(t, pos, out.waypoint_index)

    def _watch_progress(self, t: float, pos: tuple[float, float], wp: int) -> None:
        """Stuck is what ends a flight early: for stall_s of vehicle time no waypoint reached, the planned
        distance left to the waypoint (the committed path, the A* path, then the straight line) not shortened
        by PROGRESS_M below its best, and no new ground flown over (a PROGRESS_M cell not flown over on this
        leg). A detour round a trap is progress; hovering or going round in circles is not."""
        if wp >= len(self.planner.waypoints):
            return
        d = self.planner.remaining_m(pos)
        cell = (math.floor(pos[0] / PROGRESS_M), math.floor(pos[1] / PROGRESS_M))
        k, best, since = self._best
        if wp != k:
            self._visited = set()
        new_ground = cell not in self._visited
        self._visited.add(cell)
        if wp != k or d < best - PROGRESS_M or new_ground:
            self._best = (wp, min(d, best) if wp == k else d, t)
        elif t - since > self.options.stall_s:
            self._fault(t, f"no progress toward waypoint {wp + 1} for {self.options.stall_s:g} s of flight "
                           f"({d:.0f} m of planned path left)")

    # -- MAVSDK results, Ctrl-C, time ---------------------------------------------------------------

    def _awaited(self) -> Action | None:
        """The action whose answer this phase waits for."""
        return {P.ARMING: Action.ARM, P.TAKING_OFF: Action.TAKEOFF,
                P.FINISHING: FINISH_ACTION[self.options.on_finish]}.get(self.phase)

    def _on_action(self, e: ActionDone, t: float) -> None:
        if self._unanswered.get(e.action, 0) > 0:
            self._unanswered[e.action] -= 1
        if (e.outcome is Outcome.OK and e.action is self._awaited() and self._deadline is not None
                and t > self._deadline[0] - ANSWER_GRACE_S):
            # accepted late (MAVSDK resent it): give the vehicle's heartbeat time to show what it did
            self._deadline = (t + ANSWER_GRACE_S, self._deadline[1])
        ok = e.outcome is Outcome.OK
        why = self._refusal(e)
        if e.action is Action.CONNECT:
            if ok:
                self._mavsdk_ready = True
                self._check_found(t)
            elif self.phase is P.CONNECTING:
                self._fault(t, f"no autopilot answered on {self.options.where} (no HEARTBEAT from component 1): "
                               "is it running, and is the URL right?", ExitCode.BAD_INPUT)
        elif e.action is Action.ARM and self.phase is P.ARMING and not ok:
            self._retry_t = t + RETRY_S  # ArduPilot refuses until its pre-arm checks pass: ask again
            self._last_refusal = why
        elif e.action is Action.TAKEOFF and self.phase is P.TAKING_OFF:
            if ok:
                self._go(T.TAKEOFF_OK, t)
            elif self.armed:
                # MAVSDK resends a command whose answer was lost (with the same confirmation, 0), and ArduPilot
                # refuses a take-off while taking off: the refusal may be the resend's, the first one climbing.
                # Watch for TAKEOFF_CHECK_S: climbing, it goes on; still on the ground, the refusal stands
                self._takeoff_refused = why
                self._wait(t, TAKEOFF_CHECK_S, "the vehicle to climb")
                self._check_climbing(t)
            else:
                self._fault(t, f"take-off refused: {why}")
        elif e.action in (Action.LAND, Action.RTL, Action.HOLD):
            if self.phase is P.FINISHING:
                if ok:
                    if e.action is Action.HOLD:
                        self._hold_accepted = True  # holding once a heartbeat shows the new mode
                        self._holding(t)
                    else:
                        self.streaming = False  # the autopilot has the vehicle now
                        self._go(T.LANDING_OK, t)
                else:
                    self._fault(t, f"{self.options.on_finish} refused: {why}")
            elif self.phase is P.LANDING:
                if ok:
                    self.streaming = False
                else:
                    self._fault(t, f"land refused: {why}")

    def _check_climbing(self, t: float) -> None:
        if self.phase is P.TAKING_OFF and self._takeoff_refused is not None and self.altitude_m >= CLIMBING_M:
            self._event(t, f"take-off refused ({self._takeoff_refused}), but the vehicle is climbing "
                           f"({self.altitude_m:.1f} m): the answer to the first request was lost")
            self._go(T.TAKEOFF_OK, t)

    def _holding(self, t: float) -> None:
        """`--on-finish hold`: finished when the autopilot shows a mode of its own (its hold), not before."""
        if self.phase is P.FINISHING and self._hold_accepted and not is_offboard_mode(self.heartbeat):
            self._go(T.HOLD_OK, t)
            self._end(P.FINISHED, None, f"holding in {self.mode} (the autopilot's own hold)", ExitCode.OK, t)

    def _refusal(self, e: ActionDone) -> str:
        texts = [s for ts, _, s in self.record.statustexts if ts >= e.t_s - 5.0]
        return texts[-1] if texts else e.outcome.name

    def _on_interrupt(self, t: float) -> None:
        if self.phase is P.LANDING:
            self._go(T.INTERRUPT, t)
            self._end(P.INTERRUPTED, "interrupted (Ctrl-C) again while landing",
                      "still landing under the autopilot's control", ExitCode.INTERRUPTED, t)
        elif self.phase in _GROUND:
            self._go(T.INTERRUPT, t)
            self._end(P.INTERRUPTED, "interrupted (Ctrl-C) before take-off", "on the ground, disarmed",
                      ExitCode.INTERRUPTED, t)
        else:
            self._pending = (P.INTERRUPTED, "interrupted (Ctrl-C)", ExitCode.INTERRUPTED)
            if self.armed:
                self._say("interrupted: holding, then landing (Ctrl-C again leaves the landing to the autopilot)")
                self._hold_here()
                self._out.append(Run(Action.LAND))
            self._go(T.INTERRUPT, t)

    def _check_time(self, t: float) -> None:
        if self._heard_t is not None and t - self._heard_t > self.options.link_timeout_s:
            self._link_lost(t, t - self._heard_t)
            return
        if self.phase in IN_OFFBOARD and t - self.record.fly_start_t > self.timeout_s:
            self._fault(t, f"the mission did not finish within {self.timeout_s:.0f} s of flight")
            return
        self._check_retries(t)

    def _link_lost(self, t: float, silent_s: float, back: bool = False) -> None:
        """Nothing from the vehicle for silent_s (back: a frame came after it, too late)."""
        airborne = self.armed and self.phase not in _GROUND
        self._go(T.LINK_LOST, t)
        if back:
            vehicle = f"heard again after the silence, last in {self.mode}; the companion does not take it back"
        elif not airborne:
            vehicle = "unknown (silent); last seen on the ground, disarmed"
        elif self.flavour == "ardupilot":  # GUIDED targets persist; FS_GCS_ENABLE is 0 by default
            vehicle = ("unknown (silent); last seen airborne in GUIDED: if it is alive it holds the last "
                       "target unless its GCS failsafe (FS_GCS_ENABLE) is set")
        else:
            vehicle = ("unknown (silent); last seen airborne: if it is alive PX4's offboard-loss failsafe "
                       "(COM_OBL_RC_ACT) has it")
        self._end(P.LINK_LOST, f"no heartbeat or position from the vehicle for {silent_s:.1f} s; "
                  "the companion stopped streaming and will not resume", vehicle, ExitCode.FAILED, t)

    def _check_retries(self, t: float) -> None:
        if self._retry_t is not None and t >= self._retry_t:
            if self.phase is P.ARMING:
                self._retry_t = None
                self._out.append(Run(Action.ARM))
            elif self.phase is P.WAIT_POSITION:
                self._retry_t = t + 2.0
                self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
                if self.mission.home is not None and self.origin_geo is None:
                    self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        awaited = self._awaited()
        if awaited is not None and self._unanswered.get(awaited, 0) > 0:
            return  # the phase's action is still to be answered by MAVSDK; its outcome decides (`_on_action`)
        if self._deadline is not None and t > self._deadline[0]:
            self._deadline_passed(t)

    def _deadline_passed(self, t: float) -> None:
        what = self._deadline[1]
        p = self.phase
        if p is P.SELECT_MODE:  # the mode did not change: try to arm all the same, the autopilot will say
            self._go(T.MODE_OK, t)
        elif p is P.WAIT_POSITION:
            missing = "a position estimate (LOCAL_POSITION_NED)" if self.position_local is None else \
                "a home position (HOME_POSITION)" if not self.home else \
                "a home position with a latitude and longitude (the mission has a home on the map: the vehicle " \
                "needs GPS to be placed on it)"
            self._fault(t, f"timed out waiting for {missing}")
        elif p is P.WAIT_READINGS:
            self._fault(t, "no obstacle readings (OBSTACLE_DISTANCE or DISTANCE_SENSOR) arrive, so the companion "
                           "will not take off; fly with --known-map (every obstacle of the mission is known) or "
                           "--virtual-sensor (readings computed from the mission's world)", ExitCode.BAD_INPUT)
        elif p is P.ARMING:
            self._fault(t, f"arming refused: {self._last_refusal}")
        elif p is P.TAKING_OFF and self._takeoff_refused is not None:
            self._fault(t, f"take-off refused: {self._takeoff_refused}")
        elif p is P.STARTING_OFFBOARD:
            texts = [s for ts, _, s in self.record.statustexts if ts >= t - 10.0]
            self._fault(t, f"offboard mode refused: {texts[-1] if texts else 'no answer'}")
        elif p is P.LANDING:
            self._deadline = None
            self._fault(t, f"the vehicle did not disarm within {t - self.record.phases[-1][0]:.0f} s of landing")
        else:
            self._fault(t, f"timed out waiting for {what}")

    # -- output -------------------------------------------------------------------------------------

    def _emit(self, target: tuple[float, float], tag: int, mode: str, velocity: tuple[float, float] = (0.0, 0.0),
              yaw_rad: float | None = None) -> None:
        (x0, y0), (x1, y1) = self.mission.world.bounds
        x, y = min(max(target[0], x0), x1), min(max(target[1], y0), y1)  # never outside the bounds
        north, east = self.to_local(x, y)
        if yaw_rad is None and self.options.yaw_along_path and self.setpoint is not None:
            yaw_rad = self.setpoint.yaw_rad  # slow or holding: keep the last heading asked for
        self.setpoint = Setpoint(north, east, self.anchor[2] - self.mission.altitude, tag, mode,
                                 velocity[0], velocity[1], self.options.feed_forward, yaw_rad)
        if self.streaming:
            self._out.append(SendSetpoint(self.setpoint))

    def _hold_here(self) -> None:
        """The companion's own safe fallback: the target is where the vehicle is, until the autopilot lands it."""
        if self.position is not None and self.anchor is not None and self.streaming:
            self._hold_at = self.position
            # tagged with the newest position: it answers that one (a lockstepped sim waits for the answer)
            self._emit(self.position, self._tag, "HOLD")

    def _command(self, command: int, *params: float) -> None:
        self._out.append(SendCommand(command, tuple(float(p) for p in params) + (0.0,) * (7 - len(params))))

    def _wait(self, t: float, seconds: float, what: str) -> None:
        self._deadline = (t + seconds, what)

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
