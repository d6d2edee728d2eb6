"""The drive loop: how frames and inputs reach the flight machine, for the fly shell and for replay alike.

    fly shell (asyncio: a batch from the relay's queue)  --\
                                                            >--> Drive --> FlightMachine --> outputs
    replay (a log, record by record)                     --/       |
                                                                   +--> arrivals, send and latency statistics,
                                                                        the crash and no-outcome endings

Both feed the same inputs in the same order, so replay re-flies what the flight flew: the one place that
turns a vehicle frame into the machine's event, remembers when each position arrived, counts the setpoints
sent in offboard (the report's rate and latency) and words the two endings the machine itself never reaches.
Sans-I/O: every time (the frame's vehicle time, the wall time of an arrival or a send) comes in as an argument.

The offboard stream has a rate of its own, whatever the telemetry's (issue 23.6): the machine answers each
position it is fed with a setpoint, so the positions it is fed are bounded to OFFBOARD_MAX_HZ of the vehicle's
time (`PositionGate`, on the positions' own time_boot_ms, so replay skips the same ones). A peer that asks the
autopilot for LOCAL_POSITION_NED at 300 Hz then costs the companion the parse of each frame, not a planner step
and a setpoint for each.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from companion.exitcode import ExitCode
from companion.flight.machine import FlightMachine
from companion.flight.offboard import Setpoint
from companion.flight.report import SendStats
from companion.flight.vocabulary import (
    IN_OFFBOARD,
    TAKEN_OVER,
    Ending,
    Event,
    Frame,
    Out,
    Phase,
    SendCommand,
    SendSetpoint,
)
from companion.link.clock import VehicleClock

CRASH_VEHICLE = "landing under the autopilot's control"  # what the shell does once the machine raised
NO_OUTCOME = Ending(Phase.FAILED, "the flight ended without an outcome", "unknown", ExitCode.FAILED)


ARRIVALS_KEPT = 256  # positions waiting for their first answer: 8 s at 30 Hz, far more than an answer takes
# The setpoint stream's bound, in vehicle time: 1.2 x the fastest position stream PX4 gives an onboard link (50 Hz,
# as sim/autopilot.py's MAX_STREAM_HZ caps it), so an autopilot streaming at its own cap is answered every time (a
# lockstepped sim waits for each answer). Beyond it positions go to the log, not to the machine.
OFFBOARD_MAX_HZ = 60.0
OFFBOARD_BURST = 3  # positions answered back to back at most: tags bunched by the autopilot's scheduler
REBOOT_BACK_S = 1.0  # a position this much older than the newest is a new boot's clock: the gate starts again
GATES_KEPT = 16  # senders of positions a gate is kept for (the vehicle, and a few others on a router)


@dataclass
class PositionGate:
    """A token bucket on the positions' time_boot_ms: at most `max_hz` a vehicle second in the long run, `burst`
    back to back. Reordered positions (a little older than the newest) refill nothing; a clock that went back by
    more than REBOOT_BACK_S (the autopilot rebooted) starts the gate again."""

    max_hz: float = OFFBOARD_MAX_HZ
    burst: float = OFFBOARD_BURST
    tokens: float = OFFBOARD_BURST
    newest_ms: int | None = None
    skipped: int = 0  # positions beyond the rate, not fed to the machine

    def admit(self, time_boot_ms: int) -> bool:
        if self.newest_ms is None or time_boot_ms < self.newest_ms - REBOOT_BACK_S * 1e3:
            self.newest_ms, self.tokens = time_boot_ms, self.burst
        elif time_boot_ms > self.newest_ms:
            self.tokens = min(self.burst, self.tokens + (time_boot_ms - self.newest_ms) * 1e-3 * self.max_hz)
            self.newest_ms = time_boot_ms
        if self.tokens < 1.0:
            self.skipped += 1
            return False
        self.tokens -= 1.0
        return True


def is_position(msg: Any) -> bool:
    return msg.get_type() == "LOCAL_POSITION_NED"


def report_speedup(clock: VehicleClock, lockstep: bool) -> float:
    """The flight's speedup for its report: the clock's rate, or in lockstep the speed the vehicle reached (its
    clock runs at 1x between frames, the pace of its guard)."""
    return (clock.measured_speedup or clock.speedup) if lockstep else clock.speedup


class Drive:
    """One flight's drive loop around its machine; `feed` raises whatever the machine raises (see `crash`)."""

    def __init__(self, machine: FlightMachine) -> None:
        self.machine = machine
        self.sends = SendStats()
        self.crashed: Ending | None = None  # the machine raised: the flight's ending, whatever the machine says
        # one gate per sender (system, component): another system's positions, which the machine ignores, must not
        # spend the vehicle's own (a flood of them tagged just ahead would starve its answers)
        self._gates: dict[tuple[int, int], PositionGate] = {}
        # time_boot_ms of a position -> its arrival (wall us), until its first answer goes out (then it is dropped:
        # a long flight must not keep one entry per position)
        self._arrivals: dict[int, int] = {}
        self._stream: int | None = None  # the stream the last send counted was of (sent)

    @property
    def streaming(self) -> bool:
        """Setpoints go out: the machine streams, and has not raised (then not one more leaves)."""
        return self.machine.streaming and self.crashed is None

    @property
    def ended(self) -> bool:
        """The machine ended, or raised (which ends a flight too): nothing more is fed to it."""
        return self.machine.done or self.crashed is not None

    def start(self) -> list[Out]:
        return self.machine.start(0.0)

    def feed(self, item: Any, t_s: float, t_us: int) -> list[Out]:
        """One input, in the order the log keeps: a shell input (an Event, stamped already) or a vehicle frame,
        decoded, that arrived at wall time `t_us` (microseconds), vehicle time `t_s`."""
        if isinstance(item, Event):
            return self.machine.handle(item)
        if is_position(item):
            if not self._gate(item).admit(int(item.time_boot_ms)):
                return []
            self._arrivals[int(item.time_boot_ms)] = t_us
            if len(self._arrivals) > ARRIVALS_KEPT:  # positions never answered (on the ground, landing): the oldest
                del self._arrivals[next(iter(self._arrivals))]
        return self.machine.handle(Frame(t_s, item))

    def feed_batch(self, batch: Iterable[tuple[int, Any, float]], answer: Callable[[Setpoint], None],
                   command: Callable[[SendCommand], None] | None = None) -> list[Out]:
        """A batch of `(t_us, item, t_s)` in order, up to the machine's end. The answer to a position goes to
        `answer` at once, not after the rest of the batch; everything else is returned, in order. In lockstep a
        command the machine put before the answer goes to `command` just before it: the sim, waiting for the
        answer, has it then, and applies it at that position whatever its pace (frames.py, the switch to
        OFFBOARD)."""
        out: list[Out] = []
        for t_us, item, t_s in batch:
            got = self.feed(item, t_s, t_us)
            answers = [a for a in got if isinstance(a, SendSetpoint)]
            if answers and not isinstance(item, Event) and is_position(item):
                first = got.index(answers[0])
                ahead = [a for a in got[:first] if isinstance(a, SendCommand)] \
                    if command is not None and self.machine.options.lockstep else []
                for a in ahead:
                    command(a)
                answer(answers[-1].setpoint)
                got = [a for a in got if not isinstance(a, SendSetpoint) and not any(a is c for c in ahead)]
            out += got
            if self.machine.done:
                break
        return out

    @property
    def positions_over_rate(self) -> int:
        """Positions beyond the stream's bound, of every sender: logged, not fed to the machine."""
        return sum(g.skipped for g in self._gates.values())

    def _gate(self, msg: Any) -> PositionGate:
        key = (getattr(msg, "get_srcSystem", lambda: 0)(), getattr(msg, "get_srcComponent", lambda: 0)())
        if key not in self._gates:
            if len(self._gates) >= GATES_KEPT:  # senders come and go: the oldest goes first
                del self._gates[next(iter(self._gates))]
            self._gates[key] = PositionGate()
        return self._gates[key]

    def sent(self, tag_ms: int, t_us: int, sent_s: float | None) -> None:
        """A setpoint answering position `tag_ms` went out at wall time `t_us` (us), vehicle time `sent_s` (None
        while the clock cannot tell): counted while the companion has the vehicle (offboard, or a guard's takeover),
        its latency on its first send."""
        m = self.machine
        if sent_s is None or not (m.phase in IN_OFFBOARD or m.phase in TAKEN_OVER):
            return
        # guarding, each takeover is a stream of its own: the mission flown between two is no gap in it
        stream = len(m.record.takeovers) if m.phase in TAKEN_OVER else 0
        self.sends.sent(sent_s, new_stream=stream != self._stream)
        self._stream = stream
        if (arrived := self._arrivals.pop(tag_ms, None)) is not None:
            self.sends.latency.add((t_us - arrived) * 1e-6)

    def crash(self, err: Exception, vehicle: str = CRASH_VEHICLE) -> Ending:
        """The machine raised `err` (a bug in the flight logic): the flight's ending, and what the vehicle does."""
        self.crashed = Ending(Phase.FAILED, f"internal error in the flight logic: {type(err).__name__}: {err}",
                              vehicle, ExitCode.FAILED)
        return self.crashed

    def finish(self) -> Ending:
        """The flight is over: the machine's ending, unless it raised; without either, no outcome."""
        m = self.machine
        if self.crashed is not None:
            m.ending = self.crashed
        elif m.ending is None:
            m.ending = NO_OUTCOME
        return m.ending
