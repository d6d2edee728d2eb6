"""What the flight machine asks of the vehicle and how long it waits: MAVSDK's answers to its actions, the
retries, the deadlines by phase, ArduPilot's streams asked for until they are answered, and the mission's device
commands (a gripper, servo, camera, ...: `DeviceRequests`) sent as COMMAND_LONG and settled by their COMMAND_ACK.

`RequestRules` is the part of `FlightMachine` (machine.py) that answers to these: the machine's tables
`ON_ANSWER`, `ON_RETRY` and `ON_DEADLINE` name its methods, which run on the machine's state and move it with
the machine's `_go` and `_fault`. `Asked` is what has been asked and not yet settled; `StreamRequests` the
ArduPilot streams asked for and not seen yet. Times are vehicle seconds (the machine's time line).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.exitcode import ExitCode
from companion.flight.vocabulary import FINISH_ACTION, Action, ActionDone, Outcome, Phase, Run, SendCommand, Trigger
from companion.link.ids import COMPANION_COMPONENT
from companion.world.items import command_name

if TYPE_CHECKING:
    from companion.flight.guard import AutoGuard
    from companion.flight.navigator import Navigator
    from companion.flight.vehicle import VehicleState
    from companion.flight.vocabulary import FlightRecord, MachineOptions, Out
    from companion.world.mission import DeviceCommand, Mission

P, T = Phase, Trigger
ARM_WAIT_S, RETRY_S, MODE_WAIT_S, READINGS_WAIT_S, HOME_WAIT_S = 60.0, 0.5, 5.0, 5.0, 30.0
ANSWER_GRACE_S = 5.0  # vehicle seconds after a late answer for the vehicle to show it (armed, a new mode)
# six tries: each DO_SET_MODE can be lost; at 20 % loss three are all lost in 0.2^3 = 0.8 % of flights (one flight
# of the loss matrix ended "offboard mode refused: no answer"), six in 0.006 %; the vehicle hovers in its hold meanwhile
OFFBOARD_TRIES, OFFBOARD_RETRY_S = 6, 2.0
TAKEOFF_CHECK_S = 3.0  # vehicle s to see a refused take-off climb all the same (its first answer was lost)
ARDUPILOT_STREAMS_HZ = ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0), (mavlink.MAVLINK_MSG_ID_ATTITUDE, 20.0),
                        (mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, 10.0), (mavlink.MAVLINK_MSG_ID_HOME_POSITION, 1.0))
# vehicle s between requests for the streams not seen yet, while a request of the last round went unanswered: a lost
# SET_MESSAGE_INTERVAL (or its lost answer) is asked again until it is answered or the stream flows, as MAVProxy and
# QGroundControl re-request theirs. Answered and not flowing is the vehicle's business (ArduPilot sends no
# LOCAL_POSITION_NED before its EKF has an origin): not asked again
STREAM_RETRY_S = 1.0
# rounds of MAVSDK's own resends a land or a finish is asked before it is given up: on a lossy link a TIMEOUT is
# as often a lost answer as a lost command, and asking again is harmless (the vehicle holds its setpoint, or is
# already landing); at 20 % loss each way one round is lost ~5 % of the time, three ~0.01 %
FINAL_ASKS = 3
FINISH_ACCEPT_S = 10.0  # vehicle s for the autopilot to accept the finish (land, RTL, hold), each time it is asked


# A mission's device command (a gripper, servo, camera, ...) is sent as MAVSDK's MavlinkCommandSender sends a
# command: up to DEVICE_TRIES times, DEVICE_RETRY_S apart while no COMMAND_ACK comes (MAVSDK:src/mavsdk/core/
# mavlink_command_sender.h DEFAULT_RETRIES 3; its default timeout 0.5 s, mavsdk_impl.h DEFAULT_TIMEOUT_S), so
# one unanswered DEVICE_TRIES * DEVICE_RETRY_S = 1.5 s of vehicle time after it first went out is given up
DEVICE_TRIES, DEVICE_RETRY_S = 3, 0.5
UNANSWERED = "unanswered"  # a device command's result when no COMMAND_ACK came for any of its tries


def command_long(command: int, *params: float) -> SendCommand:
    """A COMMAND_LONG of the companion's, its seven parameters padded with zeros."""
    return SendCommand(command, tuple(float(p) for p in params) + (0.0,) * (7 - len(params)))


class Wait(NamedTuple):
    until_s: float
    what: str


class StreamRequests:
    """ArduPilot streams nothing it was not asked for: the streams asked for with SET_MESSAGE_INTERVAL and no
    frame of seen yet, asked again every STREAM_RETRY_S while a request of the last round is unanswered."""

    def __init__(self) -> None:
        self.unseen: dict[int, float] = {}  # message id -> Hz
        self.asked_t = -math.inf
        self.answers = 0  # COMMAND_ACKs of SET_MESSAGE_INTERVAL since the last round of requests
        self.asked = len(ARDUPILOT_STREAMS_HZ)  # the streams of the first round

    def start(self, t_s: float, guarded: bool = False) -> list[SendCommand]:
        """guarded: MISSION_CURRENT too. ArduPilot sends it only in its EXTENDED_STATUS group (SRn_EXTSTAT, 0 on
        SITL's link) or in answer to a set-current: without it the guard took the vehicle to fly to item 1, the
        take-off, and handed back there (docs/sitl.md)."""
        self.unseen = dict(ARDUPILOT_STREAMS_HZ) | ({mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 2.0} if guarded else {})
        self.asked = len(self.unseen)
        return self._ask(t_s)

    def saw(self, msg, sysid: int | None) -> None:
        """A frame from the link: its stream flows, or it is the vehicle's answer to one of our requests."""
        if not self.unseen:
            return
        self.unseen.pop(msg.get_msgId(), None)
        if msg.get_type() == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and \
                msg.get_srcSystem() == sysid and msg.target_component == COMPANION_COMPONENT:
            self.answers += 1  # ours (MAVSDK asks for its own streams, and is answered as well)

    def due(self, t_s: float) -> list[SendCommand]:
        """The requests to send again now (none while every request of the last round was answered)."""
        if self.unseen and t_s - self.asked_t >= STREAM_RETRY_S and self.answers < self.asked:
            return self._ask(t_s)
        return []

    def _ask(self, t_s: float) -> list[SendCommand]:
        self.asked_t, self.answers = t_s, self.asked - len(self.unseen)
        return [command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
                for msg_id, hz in self.unseen.items()]


def result_name(result: int) -> str:
    """ACCEPTED, DENIED, ...: a MAV_RESULT as pymavlink names it, without its prefix."""
    known = mavlink.enums["MAV_RESULT"].get(result)
    return known.name.removeprefix("MAV_RESULT_") if known is not None else f"MAV_RESULT {result}"


@dataclass
class DeviceRequest:
    """One device command of the mission: when the mission reached it, its tries, and the autopilot's answer."""

    command: DeviceCommand
    name: str  # pymavlink's MAV_CMD name and its number: MAV_CMD_DO_GRIPPER (211)
    where: str  # its item in the mission file, and the waypoints reached before it
    reached_t_s: float
    sent_t_s: float | None = None  # its last try
    tries: int = 0
    in_progress: bool = False  # answered IN_PROGRESS: the final answer is waited for, not asked again
    result: str | None = None  # ACCEPTED, DENIED, UNSUPPORTED, FAILED, ..., UNANSWERED; None: not settled
    answered_t_s: float | None = None

    def send(self, t_s: float) -> SendCommand:
        self.sent_t_s, self.tries = t_s, self.tries + 1
        # a try again says so (COMMAND_LONG's confirmation, 1-255), as MAVSDK's and QGroundControl's resends do
        return replace(command_long(self.command.command, *self.command.params), confirmation=min(self.tries - 1, 255))


class DeviceRequests:
    """The mission's device commands, each sent as COMMAND_LONG once the mission reaches it and settled by the
    vehicle's COMMAND_ACK or by DEVICE_TRIES tries unanswered. A COMMAND_ACK names only the command, so one of a
    command is in flight at a time (MAVSDK queues a second of the same command behind the first); the others
    go on. `requests` is the flight record's list (FlightRecord.device_commands), in the order reached."""

    def __init__(self, requests: list[DeviceRequest]) -> None:
        self.requests = requests

    def reached(self, t_s: float, command: DeviceCommand, where: str) -> None:
        self.requests.append(DeviceRequest(command, command_name(command.command), where, t_s))

    def saw(self, msg, sysid: int | None, t_s: float) -> DeviceRequest | None:
        """A frame: the request it settles (or shows in progress), None: not an answer to one of ours."""
        if msg.get_type() != "COMMAND_ACK" or msg.get_srcSystem() != sysid or \
                getattr(msg, "target_component", 0) not in (0, COMPANION_COMPONENT):
            return None
        flying = next((r for r in self.requests if r.result is None and r.tries and r.command.command == msg.command),
                      None)
        if flying is None:
            return None
        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
            flying.in_progress = True
        else:
            flying.result, flying.answered_t_s = result_name(msg.result), t_s
        return flying

    def due(self, t_s: float) -> tuple[list[SendCommand], list[DeviceRequest]]:
        """The COMMAND_LONGs to send now (first tries and tries again), and the requests given up unanswered."""
        sends: list[SendCommand] = []
        given_up: list[DeviceRequest] = []
        busy: set[int] = set()
        for r in self.requests:
            if r.result is not None or r.command.command in busy:
                continue
            busy.add(r.command.command)
            if r.tries == 0:
                sends.append(r.send(t_s))
            elif not r.in_progress and t_s - r.sent_t_s >= DEVICE_RETRY_S:
                if r.tries < DEVICE_TRIES:
                    sends.append(r.send(t_s))
                else:
                    r.result = UNANSWERED
                    busy.discard(r.command.command)
                    given_up.append(r)
        if given_up:  # the next of a command given up goes out now, not a step later
            more, _ = self.due(t_s)
            sends += more
        return sends, given_up


@dataclass
class Asked:
    """What the machine has asked of the vehicle and not yet settled. `deadline`, `retry_t` and `tries` are the
    phase's own (a new phase starts them afresh, `next_phase`)."""

    deadline: Wait | None = None  # the phase's wait; past it, ON_DEADLINE's rule runs
    retry_t: float | None = None  # when the phase asks again (ON_RETRY)
    tries: int = 0
    # actions sent and not answered yet, by action. MAVSDK resends a command whose answer is lost on its own
    # wall-clock timer and always answers (the shell bounds it in wall time too): at a speed-up its 2 s are many
    # vehicle seconds, so a phase's vehicle-time wait for its action does not run out while that answer is due
    # (`overdue`); the answer decides
    unanswered: Counter = field(default_factory=Counter)
    connected: bool = False  # MAVSDK's connect succeeded
    last_refusal: str = "no answer"  # of arming
    takeoff_refused: str | None = None  # the refusal of a take-off that may be a resend's
    streams: StreamRequests = field(default_factory=StreamRequests)

    def next_phase(self) -> None:
        self.deadline, self.retry_t, self.tries = None, None, 0

    def sent(self, out: list[Out]) -> None:
        """The actions handed to the shell: each is unanswered until its ActionDone."""
        self.unanswered.update(o.action for o in out if isinstance(o, Run))

    def answer(self, e: ActionDone, awaited: Action | None) -> None:
        """MAVSDK's answer to an action. The phase's own, accepted late (MAVSDK resent it): the vehicle's heartbeat
        gets ANSWER_GRACE_S to show what it did (armed, a new mode)."""
        if self.unanswered[e.action] > 0:
            self.unanswered[e.action] -= 1
        if (e.outcome is Outcome.OK and e.action is awaited and self.deadline is not None
                and e.t_s > self.deadline.until_s - ANSWER_GRACE_S):
            self.deadline = Wait(e.t_s + ANSWER_GRACE_S, self.deadline.what)

    def retry_due(self, t_s: float) -> bool:
        return self.retry_t is not None and t_s >= self.retry_t

    def overdue(self, t_s: float, awaited: Action | None) -> bool:
        """The phase's wait ran out, and the action it waits for is not still to be answered by MAVSDK (its
        outcome decides then)."""
        if awaited is not None and self.unanswered[awaited] > 0:
            return False
        return self.deadline is not None and t_s > self.deadline.until_s


class RequestRules:
    """The machine's rules for MAVSDK's answers, its retries and its deadlines (a part of FlightMachine)."""

    phase: Phase
    mission: Mission
    options: MachineOptions
    vehicle: VehicleState
    record: FlightRecord
    streaming: bool
    _asked: Asked
    _hold_accepted: bool
    _out: list[Out]
    nav: Navigator
    devices: DeviceRequests
    guard: AutoGuard | None

    def _ask_devices(self, t: float) -> None:
        """The device commands the mission reached since the last event (the navigator's ItemRunner.commands) and
        the tries now due go out; one given up is a warning, never an end: the setpoints go on meanwhile. Guarding
        the autopilot's own mission (guarding.py), the autopilot does its DO items itself: none is sent twice."""
        items, devices = self.nav.items, self.devices
        for t_s, command in items.commands[len(devices.requests):] if self.guard is None else ():
            devices.reached(t_s, command, f"{command.source}, after waypoint {items.reached}")
        sends, given_up = devices.due(t)
        self._out.extend(sends)
        for r in given_up:
            self._event(t, f"WARNING: {r.name} ({r.where}) unanswered after {r.tries} tries in "
                           f"{r.tries * DEVICE_RETRY_S:g} s: the autopilot may not have done it; the flight goes on")

    def _device_answer(self, msg, t: float) -> None:
        """A COMMAND_ACK of the vehicle's: the answer to a device command logged; a refusal is a warning."""
        r = self.devices.saw(msg, self.vehicle.sysid, t)
        if r is None or r.result is None:
            return
        if r.result == "ACCEPTED":
            self._event(t, f"{r.name} ({r.where}): accepted by the autopilot")
        else:
            self._event(t, f"WARNING: {r.name} ({r.where}) refused by the autopilot: {r.result}; the flight goes on")

    def _awaited(self) -> Action | None:
        """The action whose answer this phase waits for."""
        return {P.ARMING: Action.ARM, P.TAKING_OFF: Action.TAKEOFF,
                P.FINISHING: FINISH_ACTION[self.options.on_finish]}.get(self.phase)

    def _refusal(self, e: ActionDone) -> str:
        text = self._last_text(e.t_s - 5.0)
        return e.outcome.name if text is None else text

    def _last_text(self, since_t: float) -> str | None:
        """The autopilot's newest text since since_t: what it says of a refusal."""
        texts = [s for ts, _, s in self.record.statustexts if ts >= since_t]
        return texts[-1] if texts else None

    def _answer_connect(self, e: ActionDone, t: float) -> None:
        if e.outcome is Outcome.OK:
            self._asked.connected = True
            self._check_found(t)
        else:
            self._fault(t, f"no autopilot answered on {self.options.where} (no HEARTBEAT from component 1): is it "
                           "running, and is the URL right?", ExitCode.BAD_INPUT)

    def _answer_arm(self, e: ActionDone, t: float) -> None:
        if e.outcome is not Outcome.OK:
            self._asked.retry_t = t + RETRY_S  # ArduPilot refuses until its pre-arm checks pass: ask again
            self._asked.last_refusal = self._refusal(e)

    def _answer_takeoff(self, e: ActionDone, t: float) -> None:
        if e.outcome is Outcome.OK:
            self._go(T.TAKEOFF_OK, t)
        elif self.vehicle.armed:
            # MAVSDK resends a command whose answer was lost (with the same confirmation, 0), and ArduPilot
            # refuses a take-off while taking off: the refusal may be the resend's, the first one climbing.
            # Watch for TAKEOFF_CHECK_S: climbing, it goes on; still on the ground, the refusal stands
            self._asked.takeoff_refused = self._refusal(e)
            self._wait(t, TAKEOFF_CHECK_S, "the vehicle to climb")
            self._check_climbing(t)
        else:
            self._fault(t, f"take-off refused: {self._refusal(e)}")

    def _landed_anyway(self, e: ActionDone) -> bool:
        """A land (or RTL) refused while the vehicle is on the ground, armed or not: an earlier ask went through and
        its answer was lost (a resend is refused "vehicle is landed"): the vehicle did what was asked."""
        return e.action is not Action.HOLD and self.vehicle.flew and self.vehicle.low

    def _answer_finish(self, e: ActionDone, t: float) -> None:
        if e.outcome is not Outcome.OK and self._landed_anyway(e):
            self._event(t, f"{e.action.name.lower()} refused ({self._refusal(e)}), but the vehicle is on the ground: "
                           "an earlier ask went through and its answer was lost")
            self.streaming = False
            self._go(T.LANDING_OK, t)
        elif e.outcome is not Outcome.OK:
            if not self._asked_again(e):
                self._fault(t, f"{self.options.on_finish} refused: {self._refusal(e)}")
        elif e.action is Action.HOLD:
            self._hold_accepted = True  # holding once a heartbeat shows the new mode
            self._holding(t)
        else:
            self.streaming = False  # the autopilot has the vehicle now
            self._go(T.LANDING_OK, t)

    def _answer_land(self, e: ActionDone, t: float) -> None:
        if e.outcome is Outcome.OK or self._landed_anyway(e):
            self.streaming = False  # (landed anyway: the disarm is waited for as after an answer)
        elif not self._asked_again(e):
            self._fault(t, f"land refused: {self._refusal(e)}")

    def _asked_again(self, e: ActionDone) -> bool:
        """A land or finish that went unanswered (TIMEOUT, not a refusal) is asked again, FINAL_ASKS rounds."""
        if e.outcome is not Outcome.TIMEOUT or self._asked.tries + 1 >= FINAL_ASKS:
            return False
        self._asked.tries += 1
        self._out.append(Run(e.action))
        if self.phase is P.FINISHING and self._asked.deadline is not None:  # the new ask gets the phase's wait
            self._wait(e.t_s, FINISH_ACCEPT_S, self._asked.deadline.what)
        return True

    # -- retries and deadlines, by phase -----------------------------------------------------------

    def _wait(self, t: float, seconds: float, what: str) -> None:
        self._asked.deadline = Wait(t + seconds, what)

    def _retry_arm(self, t: float) -> None:
        self._asked.retry_t = None
        self._out.append(Run(Action.ARM))

    def _retry_home(self, t: float) -> None:
        self._request_home(t, origin=self.mission.home is not None and self.vehicle.origin_geo is None)

    def _request_home(self, t: float, origin: bool) -> None:
        """HOME_POSITION asked for, and with `origin` GPS_GLOBAL_ORIGIN (a mission placed on the map needs the
        origin of the vehicle's local frame); asked again in 2 s while WAIT_POSITION lasts."""
        self._asked.retry_t = t + 2.0
        self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        if origin:
            self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)

    def _timed_out(self, t: float) -> None:
        self._fault(t, f"timed out waiting for {self._asked.deadline.what}")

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
        self._fault(t, f"arming refused: {self._asked.last_refusal}")

    def _not_taken_off(self, t: float) -> None:
        if self._asked.takeoff_refused is None:
            self._timed_out(t)
        else:
            self._fault(t, f"take-off refused: {self._asked.takeoff_refused}")

    def _not_offboard(self, t: float) -> None:
        text = self._last_text(t - 10.0)
        self._fault(t, f"offboard mode refused: {'no answer' if text is None else text}")

    def _not_disarmed(self, t: float) -> None:
        self._asked.deadline = None
        self._fault(t, f"the vehicle did not disarm within {t - self.record.phases[-1][0]:.0f} s of landing")
