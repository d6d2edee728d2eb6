"""The flight machine's vocabulary: its phases and triggers, the table of where each trigger leads and how
each ending reads, the events it is handed, the actions it hands back, its options and the flight's record.

The phases and what moves them (`TRANSITIONS` is the complete list; any other pair is a bug and raises):

    CONNECTING --autopilot found--> WAIT_POSITION --position and home--> WAIT_READINGS --readings-->
    SELECT_MODE --armable mode--> ARMING --armed--> TAKING_OFF --take-off accepted--> CLIMBING
    --at altitude--> STARTING_OFFBOARD --offboard mode--> FLYING <--stale / fresh readings--> HOLDING
    FLYING --last waypoint--> FINISHING --land / rtl accepted--> LANDING --disarmed--> FINISHED
                              FINISHING --hold accepted--> FINISHED
    FLYING --a waypoint to land at and take off again from--> LANDING_MIDWAY --disarmed there--> SELECT_MODE
    (and on as at the start: arming, the take-off to the mission's next altitude, offboard, FLYING again)

and, guarding the autopilot's own mission (companion/flight/guard.py decides when):

    CLIMBING --at altitude, guarding--> GUARDING --the mission's path blocked--> TAKING_OVER --offboard mode-->
    AVOIDING --past the obstacle, the path clear--> HANDING_BACK --back in the mission's mode--> GUARDING
    GUARDING --disarmed on the ground (the autopilot landed at its mission's end)--> FINISHED
    GUARDING --its last item reached, the autopilot holding there in its mission's mode--> FINISHED

and, guarding a mission someone else started (`companion guard`: the companion never arms, uploads or starts):

    WAIT_READINGS --readings, watching only--> WAIT_MISSION --armed, in AUTO / Mission mode--> GUARDING
    WAIT_MISSION: not so within `mission_wait_s`, or Ctrl-C --> FAILED / INTERRUPTED, the vehicle as it was

and the endings, each with what the vehicle is doing then (`ENDING_TEXTS`, by phase and trigger):

    any phase, airborne: a fault (timeout, no progress, planner failed, refusal) --> LANDING, then FAILED
    any phase: Ctrl-C or SIGTERM --> INTERRUPTED (on the ground) or LANDING, then INTERRUPTED; a second one
               while landing --> INTERRUPTED, the autopilot landing on its own
    FLYING / HOLDING: a mode the companion did not ask for --> HANDED_OVER
    GUARDING and a takeover: a mode the companion did not ask for --> HANDED_OVER (streaming stops at once)
    GUARDING: Ctrl-C --> INTERRUPTED, the vehicle flying its mission on, unguarded; during a takeover: handed
              back to the mission if nothing blocks its path, else the autopilot's hold asked, then INTERRUPTED
    any phase: nothing from the vehicle for `link_timeout_s` --> LINK_LOST (streaming stops for good)
    FLYING / HOLDING: the vehicle's failsafe took it right after a silence of the link --> LINK_LOST
    airborne: disarmed in the air --> FAILED
    any phase: the autopilot rebooted (its boot time went back, or it fell silent and came back disarmed or
               booting) --> FAILED; the companion never takes the vehicle back by itself
    airborne: the position jumped further than the vehicle can fly (a GPS glitch, an estimator reset) --> LANDING
"""

from __future__ import annotations

import enum
import signal
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

from companion.exitcode import ExitCode
from companion.flight.offboard import Setpoint
from companion.planner.output import Thinned  # the flight record's tracks are thinned as the planner's trace is

if TYPE_CHECKING:
    from companion.world.mission import Mission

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
    LANDING_MIDWAY = "landing-midway"  # the autopilot lands at a waypoint of the mission, to take off again
    # guarding the autopilot's own mission
    GUARDING = "guarding"  # the autopilot flies its mission (AUTO / Mission mode); the companion watches its path
    TAKING_OVER = "taking-over"  # the path is blocked: hold setpoints streaming, offboard mode asked
    AVOIDING = "avoiding"  # the planner flies round the obstacle to the rejoin point
    HANDING_BACK = "handing-back"  # the mission's current item set, its mode asked; holding until it takes
    WAIT_MISSION = "wait-mission"  # `companion guard`: waiting for the vehicle to be armed and flying its mission
    # the endings
    FINISHED = "finished"
    FAILED = "failed"
    HANDED_OVER = "handed-over"
    LINK_LOST = "link-lost"
    INTERRUPTED = "interrupted"


ENDINGS = frozenset({Phase.FINISHED, Phase.FAILED, Phase.HANDED_OVER, Phase.LINK_LOST, Phase.INTERRUPTED})
AIRBORNE = frozenset({Phase.CLIMBING, Phase.STARTING_OFFBOARD, Phase.FLYING, Phase.HOLDING, Phase.FINISHING})
IN_OFFBOARD = frozenset({Phase.FLYING, Phase.HOLDING})
GROUND = frozenset({Phase.CONNECTING, Phase.WAIT_POSITION, Phase.WAIT_READINGS, Phase.SELECT_MODE})
ALIVE = frozenset(p for p in Phase if p not in ENDINGS)
TAKEN_OVER = frozenset({Phase.TAKING_OVER, Phase.AVOIDING, Phase.HANDING_BACK})  # the companion has the vehicle
GUARDED = TAKEN_OVER | {Phase.GUARDING}
JUMP_WATCHED = AIRBORNE | GUARDED | {Phase.TAKING_OFF}  # where a jump of the position lands the vehicle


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
    LANDED_AFTER_INTERRUPT = "disarmed after the landing Ctrl-C or SIGTERM asked for"
    FAULT = "a fault: the companion lands the vehicle (on the ground, or while landing: the flight ends)"
    FOREIGN_MODE = "a mode the companion did not ask for"
    FAILSAFE = "the vehicle's failsafe took it after a silence of the link"
    FELL = "disarmed in the air"
    LINK_LOST = "nothing from the vehicle"
    REBOOTED = "the autopilot rebooted"
    INTERRUPT = "Ctrl-C or SIGTERM"
    GUARD = "at the mission altitude, guarding the autopilot's mission"
    BLOCKED = "the mission's path is blocked ahead"
    REJOINED = "past the obstacle, the mission's path clear"
    IN_MISSION = "back in the mission's mode"
    WATCH = "obstacle readings arrive, watching only (a mission someone else started)"
    LAND_MIDWAY = "a waypoint to land at and take off again from"
    LANDED_MIDWAY = "disarmed on the ground at the mission's landing, to take off again"


P, T = Phase, Trigger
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
    **{(p, T.FAULT): P.FAILED for p in (*GROUND, P.LANDING)},
    **{(p, T.FAULT): P.LANDING for p in (P.ARMING, P.TAKING_OFF, *AIRBORNE)},
    **{(p, T.INTERRUPT): P.INTERRUPTED for p in (*GROUND, P.LANDING)},
    **{(p, T.INTERRUPT): P.LANDING for p in (P.ARMING, P.TAKING_OFF, *AIRBORNE)},
    **{(p, T.FOREIGN_MODE): P.HANDED_OVER for p in IN_OFFBOARD},
    **{(p, T.FAILSAFE): P.LINK_LOST for p in IN_OFFBOARD},
    **{(p, T.FELL): P.FAILED for p in (P.TAKING_OFF, *AIRBORNE, P.LANDING)},
    **{(p, T.LINK_LOST): P.LINK_LOST for p in ALIVE},
    **{(p, T.REBOOTED): P.FAILED for p in ALIVE},
    # guarding the autopilot's mission
    (P.CLIMBING, T.GUARD): P.GUARDING,
    (P.GUARDING, T.BLOCKED): P.TAKING_OVER,
    (P.TAKING_OVER, T.OFFBOARD): P.AVOIDING,
    (P.AVOIDING, T.REJOINED): P.HANDING_BACK,
    (P.HANDING_BACK, T.IN_MISSION): P.GUARDING,
    (P.GUARDING, T.DISARMED): P.FINISHED,
    (P.AVOIDING, T.FAILSAFE): P.LINK_LOST,
    (P.GUARDING, T.MISSION_DONE): P.FINISHED,
    (P.WAIT_READINGS, T.WATCH): P.WAIT_MISSION,
    (P.WAIT_MISSION, T.GUARD): P.GUARDING,
    (P.WAIT_MISSION, T.FAULT): P.FAILED,
    (P.WAIT_MISSION, T.INTERRUPT): P.INTERRUPTED,
    **{(p, T.FAULT): P.LANDING for p in GUARDED},
    **{(p, T.INTERRUPT): P.INTERRUPTED for p in GUARDED},
    **{(p, T.FOREIGN_MODE): P.HANDED_OVER for p in GUARDED},
    **{(p, T.FELL): P.FAILED for p in GUARDED},
    # a landing at a waypoint, and the take-off again (a NAV_LAND then a NAV_TAKEOFF mid-mission)
    (P.FLYING, T.LAND_MIDWAY): P.LANDING_MIDWAY,
    (P.LANDING_MIDWAY, T.LANDED_MIDWAY): P.SELECT_MODE,
    (P.LANDING_MIDWAY, T.FAULT): P.LANDING,
    (P.LANDING_MIDWAY, T.INTERRUPT): P.LANDING,
    (P.LANDING_MIDWAY, T.FELL): P.FAILED,
}


@dataclass(frozen=True)
class EndingText:
    """How an ending reads: why (None: as asked) and what the vehicle is doing then, templates over the facts the
    machine hands in, and the exit code."""

    reason: str | None
    vehicle: str
    code: ExitCode = ExitCode.FAILED


ON_GROUND = "on the ground, disarmed"
LANDED = "landed and disarmed"
DISARMED_UP = "disarmed {altitude_m:.1f} m up"
UNTOUCHED = "as it was, {armed} in {mode}: the companion sent it nothing"  # `companion guard` before its mission
# what the vehicle is doing once the link is lost: it is not heard, so what it was last seen doing
LAST_SEEN = {
    "back": "heard again after the silence, last in {mode}; the companion does not take it back",
    "ground": "unknown (silent); last seen on the ground, disarmed",
    # GUIDED targets persist; FS_GCS_ENABLE is 0 by default
    "ardupilot": "unknown (silent); last seen airborne in GUIDED: if it is alive it holds the last target unless its "
                 "GCS failsafe (FS_GCS_ENABLE) is set",
    "px4": "unknown (silent); last seen airborne: if it is alive PX4's offboard-loss failsafe (COM_OBL_RC_ACT) has it",
    # guarding: the autopilot flies its own mission, no offboard stream to lose
    "mission": "unknown (silent); last seen flying its mission in {mode}: if it is alive it flies on, unguarded",
    # `companion guard` before its mission: the companion sent it nothing
    "watched": "unknown (silent); last seen in {mode}, not yet guarded: the companion sent it nothing",
    # the autopilot took the landing (LAND, RTL): no offboard stream to lose, it lands on by itself
    "landing": "unknown (silent); last seen landing in {mode}: if it is alive it lands on under the autopilot",
}
# the guard phases in which a mode switch of the companion's is on its way (guarding.GuardRules._yield_to_pilot)
SWITCHED_TO = {Phase.TAKING_OVER: "the offboard mode", Phase.HANDING_BACK: "the mission's mode"}


def _asked_again(phase: Phase) -> str:
    to = SWITCHED_TO.get(phase)
    return f"; {{mode}} asked again after the companion's own switch to {to}, which may still have been on its way" \
        if to else ""


ENDING_TEXTS: dict[tuple[Phase, Trigger], EndingText] = {
    (P.FINISHING, T.HOLD_OK): EndingText(None, "holding in {mode} (the autopilot's own hold)", ExitCode.OK),
    (P.LANDING, T.DISARMED): EndingText(None, "{landed}", ExitCode.OK),
    (P.LANDING, T.LANDED_AFTER_FAULT): EndingText("{cause}", "{landed}"),
    (P.LANDING, T.LANDED_AFTER_INTERRUPT): EndingText("{cause}", "{landed}", ExitCode.INTERRUPTED),
    (P.LANDING, T.FAULT): EndingText("{then}{why}", "under the autopilot's control (its own failsafe once the "
                                     "setpoints stop)"),
    (P.LANDING, T.INTERRUPT): EndingText("interrupted ({by}) again while landing",
                                         "still landing under the autopilot's control", ExitCode.INTERRUPTED),
    # a landing begun for a cause (a fault, Ctrl-C) says both: "interrupted (SIGTERM); then the vehicle disarmed ..."
    (P.LANDING, T.FELL): EndingText("{then}the vehicle disarmed {altitude_m:.1f} m above the ground (a collision, a "
                                    "kill switch or a failsafe)", DISARMED_UP),
    **{(p, T.FAULT): EndingText("{why}", ON_GROUND) for p in GROUND},
    **{(p, T.INTERRUPT): EndingText("interrupted ({by}) before take-off", ON_GROUND, ExitCode.INTERRUPTED)
       for p in GROUND},
    **{(p, T.FELL): EndingText("the vehicle disarmed in flight (a collision, a kill switch, a failsafe or an "
                               "autopilot reboot)", DISARMED_UP) for p in (P.STARTING_OFFBOARD, *IN_OFFBOARD)},
    **{(p, T.FELL): EndingText(f"the vehicle disarmed while {p.value}", DISARMED_UP)
       for p in (P.TAKING_OFF, P.CLIMBING, P.FINISHING)},
    **{(p, T.FOREIGN_MODE): EndingText("the vehicle switched to {mode}, which the companion did not ask for",
                                       "in {mode} under the control of a pilot, a ground station or a failsafe; "
                                       "offboard setpoints stopped") for p in IN_OFFBOARD},
    **{(p, T.FAILSAFE): EndingText("the link was silent for {silent_s:.1f} s and the vehicle's failsafe took it (now "
                                   "in {mode}); the companion stopped streaming and will not take it back",
                                   "in {mode} under its own failsafe; offboard setpoints stopped")
       for p in IN_OFFBOARD},
    **{(p, T.LINK_LOST): EndingText("no heartbeat or position from the vehicle for {silent_s:.1f} s; the companion "
                                    "stopped streaming and will not resume", "{last_seen}") for p in ALIVE},
    **{(p, T.REBOOTED): EndingText("the autopilot rebooted ({how}); the companion stopped streaming and will not "
                                   "take the vehicle back", "rebooted: disarmed, in its boot mode ({was} when it "
                                   "stopped)") for p in ALIVE},
    (P.GUARDING, T.DISARMED): EndingText(None, "{landed} at its mission's end", ExitCode.OK),
    (P.GUARDING, T.MISSION_DONE): EndingText(None, "holding at its mission's last item in {mode} (the autopilot's "
                                             "own hold)", ExitCode.OK),
    (P.WAIT_MISSION, T.FAULT): EndingText("{why}", UNTOUCHED),
    (P.WAIT_MISSION, T.INTERRUPT): EndingText("interrupted ({by}) before the vehicle flew its mission", UNTOUCHED,
                                              ExitCode.INTERRUPTED),
    (P.AVOIDING, T.FAILSAFE): EndingText("the link was silent for {silent_s:.1f} s and the vehicle's failsafe took it "
                                         "during a takeover (now in {mode}); the companion stopped streaming and will "
                                         "not take it back", "in {mode} under its own failsafe; offboard setpoints "
                                         "stopped"),
    **{(p, T.INTERRUPT): EndingText("interrupted ({by}) while guarding", "{left}", ExitCode.INTERRUPTED)
       for p in GUARDED},
    **{(p, T.FOREIGN_MODE): EndingText("the vehicle switched to {mode}, which the companion did not ask for, while "
                                       f"{p.value}", "in {mode} under the control of a pilot, a ground station or a "
                                       "failsafe; the guard stopped (no setpoints, no takeover)" + _asked_again(p))
       for p in GUARDED},
    **{(p, T.FELL): EndingText(f"the vehicle disarmed in flight while {p.value} (a collision, a kill switch or a "
                               "failsafe)", DISARMED_UP) for p in GUARDED},
    (P.LANDING_MIDWAY, T.FELL): EndingText("the vehicle disarmed {altitude_m:.1f} m above the ground while landing "
                                           "at a waypoint (a collision, a kill switch or a failsafe)", DISARMED_UP),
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
    """The user asked the flight to stop: Ctrl-C (SIGINT) or SIGTERM (`kill`, a service manager's stop)."""

    t_s: float
    signum: int = signal.SIGINT

    @property
    def by(self) -> str:
        """How the stop was asked, as the texts name it."""
        return "Ctrl-C" if self.signum == signal.SIGINT else signal.Signals(self.signum).name

    @property
    def code(self) -> ExitCode:
        """128 + the signal, as shells report a process the signal ended."""
        return ExitCode.TERMINATED if self.signum == signal.SIGTERM else ExitCode.INTERRUPTED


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
    confirmation: int = 0  # MAVLink's count of the tries before this one (0: the first transmission)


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


class Landing(NamedTuple):
    """A landing the companion began: the trigger its disarm fires (where that leads, and how it reads, are the
    tables'), and why it began."""

    trigger: Trigger
    why: str


@dataclass(frozen=True)
class Collision:
    t_s: float
    obstacle: str
    x_m: float
    y_m: float
    phase: str


# A position at 30 Hz kept for a whole flight grew the companion by ~25 MiB per vehicle hour (two ~150-byte tuples
# each). 2**13 samples are 4.5 minutes at 30 Hz, the whole of every shipped mission; beyond, a track keeps every
# other sample (every 4th, ...), at most this many: ~2 MiB for both tracks. (2**15 was ~7.5 MiB, reached after 18
# vehicle minutes: most of an hour's RSS growth, docs/soak-hour.md.)
TRACK_KEPT = 2**13
EVENTS_KEPT = 1000  # events (and holds) kept: the first half and the newest; the log has them all


class Capped(list):
    """At most `limit` items: the first half of them, and the newest. `dropped` counts those left out (a quarter
    of the limit at a time, so appending stays cheap)."""

    def __init__(self, limit: int) -> None:
        super().__init__()
        self.limit, self.dropped = limit, 0

    def append(self, item: Any) -> None:
        super().append(item)
        if len(self) > self.limit:
            head, gone = self.limit // 2, self.limit // 4
            del self[head:head + gone]
            self.dropped += gone


@dataclass
class FlightRecord:
    """What the report needs, gathered as the flight goes (mission frame, x north / y east). Bounded whatever the
    flight's length: every position, event and text is in the log as it comes (the journal); here the tracks keep
    at most TRACK_KEPT samples and the events EVENTS_KEPT (see `Thinned` and `Capped`)."""

    track: list[tuple[float, float, float, str]] = field(default_factory=lambda: Thinned(TRACK_KEPT))  # t_s, x, y,
    # mode in offboard
    airborne: list[tuple[float, float, float]] = field(default_factory=lambda: Thinned(TRACK_KEPT))  # t_s, x, y armed
    events: list[tuple[float, str]] = field(default_factory=lambda: Capped(EVENTS_KEPT))
    phases: list[tuple[float, str]] = field(default_factory=list)  # t_s, phase entered
    holds: list[tuple[float, float, float]] = field(default_factory=lambda: Capped(EVENTS_KEPT))  # t_s, x, y held
    collisions: list[Collision] = field(default_factory=list)
    statustexts: list[tuple[float, int, str]] = field(default_factory=list)
    dropped: Counter = field(default_factory=Counter)  # invalid frames by type
    waypoints_reached: int = 0
    leg_ends_t: list[float] = field(default_factory=list)  # t_s each waypoint was reached at (flying the waypoints)
    device_commands: list = field(default_factory=list)  # requests.py's DeviceRequest: each device command reached
    # --guard: each takeover's (t_s it began, t_s the vehicle was back in its mission or None, cells A* expanded)
    takeovers: list[list] = field(default_factory=list)
    fly_start_t: float | None = None
    fly_end_t: float | None = None
    output_closed_t: float | None = None

    def shortfall(self, mission: Mission) -> str | None:
        """Why a flight that finished as asked did not do what it was asked: it touched an obstacle, or it missed
        a waypoint (None: it did not fall short)."""
        if self.collisions:
            c = self.collisions[0]
            return f"collided with {c.obstacle} at ({c.x_m:.1f}, {c.y_m:.1f}) while {c.phase}"
        missed = len(mission.waypoints) - self.waypoints_reached
        return f"{missed} waypoint(s) not reached" if missed > 0 else None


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
    # `companion guard`: the vehicle's mission is someone else's (a ground station uploaded and started it): the
    # machine never arms, takes off or starts it, it waits up to mission_wait_s for the vehicle to fly it, then guards
    watch_only: bool = False
    mission_wait_s: float = 60.0
    # guarding: the speed the autopilot flies its mission at, as it says (WPNAV_SPEED, MPC_XY_CRUISE), m/s; the
    # guard watches as far ahead as the faster of it and vehicle.max_speed brakes in (None: not said)
    auto_speed_m_s: float | None = None
    where: str = "the vehicle"  # for messages: the URL or "the built-in sim"
    # the vehicle is a sim in lockstep with us (the built-in one, or `companion sim --lockstep`): each position of the
    # take-off is answered too (and the take-off asked after the first answer), so that the sim waits for us through
    # the climb and hands over to offboard at the same position every time (False in logs recorded before: they
    # replay as they flew)
    lockstep: bool = False

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


FINISH_ACTION = {"land": Action.LAND, "hold": Action.HOLD, "rtl": Action.RTL, "return": Action.LAND}  # by --on-finish
