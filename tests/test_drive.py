"""The drive loop (companion/flight/drive.py) that both `companion fly` and `companion replay` feed the machine through:
the answer to a position leaves at once, the report's send rate and latency are counted once per position, and
the two endings the machine never reaches (it raised; the flight stopped without an outcome) read the same
in a flight and in its replay."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import pytest

from companion.exitcode import ExitCode
from companion.flight.drive import NO_OUTCOME, Drive
from companion.flight.machine import FlightMachine
from companion.flight.offboard import Setpoint
from companion.flight.vocabulary import Ending, Frame, Phase, Say, SendCommand, SendSetpoint, Tick
from companion.replay.load import load_log, make_setup
from companion.replay.rerun import check_result, rerun

PAPER = Path(__file__).resolve().parent / "data" / "paper-fig6-px4.tlog"


@dataclass
class Position:  # the two fields of a LOCAL_POSITION_NED the drive loop reads
    time_boot_ms: int

    def get_type(self) -> str:
        return "LOCAL_POSITION_NED"


@dataclass
class Heartbeat:
    def get_type(self) -> str:
        return "HEARTBEAT"


@dataclass
class ScriptedMachine:
    """Answers each position with a setpoint for it (and a line), anything else with a line; ends on `end_on`."""

    phase: Phase = Phase.FLYING
    ending: Ending | None = None
    end_on: int | None = None
    handled: list = field(default_factory=list)

    @property
    def done(self) -> bool:
        return self.phase is Phase.FINISHED

    def handle(self, event) -> list:
        self.handled.append(event)
        if len(self.handled) == self.end_on:
            self.phase = Phase.FINISHED
        if isinstance(event, Frame) and isinstance(event.msg, Position):
            return [SendSetpoint(Setpoint(1.0, 2.0, -3.0, event.msg.time_boot_ms, "APF")), Say(event.t_s, "fix")]
        return [Say(event.t_s, "heard")]


def test_a_positions_answer_leaves_at_once_and_the_batch_stops_where_the_machine_ended():
    machine = ScriptedMachine(end_on=3)
    answered = []
    out = Drive(machine).feed_batch([(1_000, Heartbeat(), 0.1), (2_000, Position(100), 0.2), (3_000, Tick(0.3), 0.3),
                                     (4_000, Position(200), 0.4)], answered.append)
    assert [sp.tag_ms for sp in answered] == [100]  # sent from inside the batch, not returned with the rest
    assert out == [Say(0.1, "heard"), Say(0.2, "fix"), Say(0.3, "heard")]
    assert len(machine.handled) == 3  # nothing after the ending
    assert machine.handled[1] == Frame(0.2, Position(100))  # a frame's event carries its arrival's vehicle time


def test_latency_runs_from_a_positions_arrival_to_its_first_send_in_offboard():
    machine = ScriptedMachine()
    drive = Drive(machine)
    drive.feed(Position(100), 1.0, 1_000_000)
    drive.sent(100, 1_004_000, 1.004)
    drive.sent(100, 1_054_000, 1.054)  # the keepalive's resend of the same answer: a send, not a new latency
    drive.sent(100, 1_060_000, None)  # the clock cannot place it yet: not counted
    machine.phase = Phase.STARTING_OFFBOARD
    drive.sent(100, 1_070_000, 1.070)  # not in offboard: not the report's rate
    sends = drive.sends
    assert (sends.count, sends.first_s, sends.last_s) == (2, 1.004, 1.054) and sends.max_gap_s == pytest.approx(0.05)
    assert sends.latency.n == 1 and sends.latency.quantile(50) == pytest.approx(0.004)


def test_a_guard_takeovers_setpoints_count_and_the_missions_own_legs_do_not():
    # the report's p99 position-to-setpoint latency of a guarded flight (docs/sitl.md) is its takeovers', and so
    # is its rate: each takeover a stream of its own (test_guard), the mission flown in AUTO no gap in it
    machine = ScriptedMachine(phase=Phase.AVOIDING)
    machine.record = SimpleNamespace(takeovers=[[0.9, None, 0]])  # the takeover under way (what drive reads)
    drive = Drive(machine)
    drive.feed(Position(100), 1.0, 1_000_000)
    drive.sent(100, 1_006_000, 1.006)
    machine.phase = Phase.GUARDING  # the autopilot flies its mission: nothing of ours counts
    drive.feed(Position(200), 2.0, 2_000_000)
    drive.sent(200, 2_009_000, 2.009)
    sends = drive.sends
    assert sends.count == 1
    assert sends.latency.n == 1 and sends.latency.quantile(50) == pytest.approx(0.006)


def test_the_crash_ending_wins_and_a_flight_with_no_ending_says_so():
    assert Drive(ScriptedMachine()).finish() == NO_OUTCOME
    assert NO_OUTCOME == Ending(Phase.FAILED, "the flight ended without an outcome", "unknown", ExitCode.FAILED)
    machine = ScriptedMachine(ending=Ending(Phase.FINISHED, None, "landed", ExitCode.OK))
    drive = Drive(machine)
    drive.crash(KeyError("wp"), vehicle="on the ground, disarmed")
    assert drive.ended and drive.finish() == machine.ending == Ending(
        Phase.FAILED, "internal error in the flight logic: KeyError: 'wp'", "on the ground, disarmed", ExitCode.FAILED)


def test_replay_of_a_flight_whose_logic_raised_ends_it_there_as_the_flight_did(monkeypatch):
    handle, calls = FlightMachine.handle, []

    def raising(self, event):
        calls.append(event)
        if len(calls) == 400:
            raise ZeroDivisionError("float division by zero")
        return handle(self, event)

    monkeypatch.setattr(FlightMachine, "handle", raising)
    log = load_log(PAPER)
    r = rerun(log, make_setup(log, None, None))
    assert len(calls) == 400  # nothing is fed once the logic raised
    assert r.ending == Ending(Phase.FAILED, "internal error in the flight logic: ZeroDivisionError: float division "
                              "by zero", "landing under the autopilot's control", ExitCode.FAILED)
    assert r.crashed == r.ending.reason and r.end_index is not None
    check = check_result(r)
    assert not check["ok"] and check["ending"]["rerun"] == {"ending": "failed", "exit_code": 1}


@dataclass
class SwitchingMachine(ScriptedMachine):
    """Puts a command ahead of its answer to each position, as the switch to OFFBOARD does in lockstep."""

    options: SimpleNamespace = field(default_factory=lambda: SimpleNamespace(lockstep=True))

    def handle(self, event) -> list:
        self.handled.append(event)
        if isinstance(event, Frame) and isinstance(event.msg, Position):
            answer = SendSetpoint(Setpoint(1.0, 2.0, -3.0, event.msg.time_boot_ms, "READY"))
            return [SendCommand(176, (1.0,) * 7), answer]
        return []


@pytest.mark.parametrize("lockstep", [True, False])
def test_in_lockstep_a_command_put_ahead_of_a_positions_answer_leaves_just_before_it(lockstep):
    """A sim in lockstep steps on once the answer is in: a command sent after it would land wherever the sim had got
    to by then (at a --speedup cap: anywhere between two positions). Without lockstep the batch's commands go last."""
    machine = SwitchingMachine(options=SimpleNamespace(lockstep=lockstep))
    sent = []
    out = Drive(machine).feed_batch([(1_000, Position(100), 0.1)], lambda sp: sent.append(("answer", sp.tag_ms)),
                                    lambda c: sent.append(("command", c.command)))
    if lockstep:
        assert sent == [("command", 176), ("answer", 100)] and out == []
    else:
        assert sent == [("answer", 100)] and out == [SendCommand(176, (1.0,) * 7)]
