"""Lockstep: the built-in sim steps on only once the companion has answered its last position.

PX4 SITL runs in lockstep with its simulator: each sensor frame carries the simulated time, PX4 runs
every module for that step, and only then does the simulator step again, so a slow machine slows the
simulation down instead of changing its outcome. This is the same idea between our sim and the
companion: the sim sends LOCAL_POSITION_NED at time t and does not take another physics step until a
SET_POSITION_TARGET_LOCAL_NED arrives whose time_boot_ms (the tag of the position it answers) is t or
later. Sans-I/O: the shell tells the gate what it sent and received, with the vehicle and wall times,
and asks it how far the sim may advance now.

    gate = Lockstep(speedup=math.inf)             # or a cap: vehicle seconds per wall second
    gate.position_sent(time_boot_ms)              # after each LOCAL_POSITION_NED the sim sends
    gate.setpoint_received(time_boot_ms, t_s, sender, clock_ms)   # each SET_POSITION_TARGET_LOCAL_NED received
    t = gate.target(t_s, wall_s, offboard)        # the vehicle time the sim may step to now
    gate.waiting                                  # a position waits for its answer: step no further

Rules, in vehicle time unless said:
- In control: the autopilot is in OFFBOARD (GUIDED), or takes off (TAKEOFF), and setpoints came within
  STREAMING_S. Only then does the gate wait on answers. The companion in lockstep answers each position of the
  take-off (it asks for the take-off once it has answered one), so the sim waits for it from the climb's first
  position, and the companion's switch to OFFBOARD (sent ahead of the answer to the position it is for) lands at
  the same position of the same climb each time: the whole flight is then the same each time it is flown, however
  loaded the machine (the sim restarts its streams and its controller's cycle with the climb: autopilot.py).
  Before that (discovery and arming are MAVSDK calls, which answer no position) and after it (RTL, a failsafe's
  hold) nothing paces the sim but the wall clock, at `free_speedup` (a finite pace: MAVSDK's commands and retries
  run on the wall clock); none of it changes where the vehicle is when the climb begins.
- The autopilot's own take-off and landing (TAKEOFF; LAND, then landed until it disarms) run as fast as the
  machine allows (capped by `speedup`): nothing waits on the wall clock there. The command was answered when the
  autopilot entered the phase, and the companion waits for the altitude, the touchdown and the disarm in vehicle
  time. Each ends by itself in vehicle time (the altitude reached, the disarm), so a command whose answer was
  lost, sent again by MAVSDK on the wall clock, finds the vehicle holding at the free pace, as before. (PX4 with
  COM_DISARM_LAND -1 stays landed and armed: the companion's wait for the disarm then times out in vehicle time
  as before, sooner on the wall clock.) At the free pace the two were half the wall time of a paper-fig6 flight
  at --speedup max.
- On the ground and armed the pace is 1x: PX4 disarms 10 s after an arming without a take-off, and the
  take-off is a MAVSDK call on the wall clock (a parameter set, then a command, each with ~0.5 s
  timeouts and retries); at 1x a stall of the companion's machine costs no flight. It lasts one
  MAVSDK round trip, so it costs nothing worth measuring.
- Only the peer in control drives the gate: the first sender (the shell's key: the link and peer it came from
  and its system id) whose setpoints arrive while no other streams, for as long as it keeps streaming
  (STREAMING_S). A setpoint from anyone else still reaches the autopilot, but answers nothing here; and a tag
  ahead of the vehicle's clock (no position the sim sent carries it) answers nothing either. So one forged
  datagram (another system id, time_boot_ms 4294967295) can neither answer every position to come (the sim
  would run away from the companion, whose setpoints then arrive too late: the offboard-loss failsafe) nor
  take the turn from the companion. Refusals are counted (`refused`).
- The wall-clock guard: an answer that does not come within `guard_s` wall seconds lets the sim advance
  at 1x wall pace from then on (until an answer to the newest position comes), so a dead or stuck
  companion still trips the offboard-loss failsafe in vehicle time, as it would at real speed.
- While in control and answered, the sim runs up to `speedup` x wall (math.inf: as fast as the slower
  side allows). A pace never bursts to catch up time it lost waiting: it restarts from now.
"""

from __future__ import annotations

import math
from collections.abc import Hashable
from dataclasses import dataclass, field

GUARD_S = 0.5  # wall seconds the sim waits for an answer before it advances at 1x all the same
STREAMING_S = 1.0  # vehicle seconds: setpoints this recent mean the companion is streaming (PX4's COM_OF_LOSS_T)
FREE_SPEEDUP = 20.0  # the pace while the companion is not in control (paper-fig6 arms and takes off at 20x)
MAX_STEP_S = 0.25  # vehicle seconds a pace may run ahead in one go; beyond that the clock slips


@dataclass
class Lockstep:
    speedup: float = math.inf  # vehicle s per wall s at most, in control (math.inf: no cap)
    free_speedup: float = FREE_SPEEDUP  # pace while the companion is not in control (capped by speedup)
    guard_s: float = GUARD_S
    streaming_s: float = STREAMING_S
    max_step_s: float = MAX_STEP_S
    pending_ms: int | None = None  # time_boot_ms of the newest position sent
    answered_ms: int = -1  # the newest tag answered
    last_setpoint_t_s: float = -math.inf  # vehicle time the last setpoint arrived
    guard_trips: int = 0  # times the guard let the sim advance without an answer
    controller: Hashable | None = None  # the sender whose setpoints drive the gate (see the module docstring)
    refused: int = 0  # setpoints that answered nothing: from another sender while one streams, or tagged ahead
    slipped_s: float = 0.0  # vehicle seconds a pace could not keep up with
    _sent_wall_s: float = field(default=0.0, repr=False)  # wall time the newest position was sent
    _tripped: bool = field(default=False, repr=False)  # the guard's 1x pace runs until the newest is answered
    _anchor: tuple[float, float, float] | None = field(default=None, repr=False)  # (wall, vehicle t, pace)

    def __post_init__(self) -> None:
        if not (self.speedup > 0 and self.free_speedup > 0 and self.guard_s > 0):
            raise ValueError("lockstep: speedup, free_speedup and guard_s must be positive")

    # -- what the sim sends and receives ----------------------------------------------------------

    def position_sent(self, time_boot_ms: int, wall_s: float) -> None:
        """A LOCAL_POSITION_NED went out at wall_s: the guard's wait for its answer starts then."""
        self.pending_ms = int(time_boot_ms)
        if not self._tripped:
            self._sent_wall_s = wall_s

    def setpoint_received(self, time_boot_ms: int, t_s: float, sender: Hashable | None = None,
                          clock_ms: int | None = None) -> bool:
        """A setpoint answers every position up to its tag (the companion answers the newest it has), if it comes
        from the sender in control (or none streams: it takes control) and its tag is not ahead of the vehicle's
        clock (clock_ms: time_boot_ms now; None: not checked). False: it answered nothing."""
        if (clock_ms is not None and time_boot_ms > clock_ms) or (
                sender != self.controller and t_s - self.last_setpoint_t_s <= self.streaming_s):
            self.refused += 1
            return False
        self.controller = sender
        self.answered_ms = max(self.answered_ms, int(time_boot_ms))
        self.last_setpoint_t_s = t_s
        return True

    # -- the answer ------------------------------------------------------------------------------

    @property
    def answered(self) -> bool:
        return self.pending_ms is None or self.answered_ms >= self.pending_ms

    def in_control(self, t_s: float, offboard: bool) -> bool:
        """offboard: the autopilot flies a client's setpoints (OFFBOARD, GUIDED) or takes off while one streams
        (the shell's ANSWERED_PHASES)."""
        return offboard and t_s - self.last_setpoint_t_s <= self.streaming_s

    def waiting(self, t_s: float, offboard: bool) -> bool:
        """Whether the sim owes the companion a pause: in control, and the newest position unanswered."""
        return self.in_control(t_s, offboard) and not self.answered

    def target(self, t_s: float, wall_s: float, offboard: bool, armed_on_ground: bool = False,
               slow: bool = False, manoeuvre: bool = False) -> float:
        """The vehicle time the sim may advance to at wall_s (t_s: where it is now). slow: the wall's pace (1x)
        whatever else (the companion hears nothing of the vehicle: its clock runs on at 1x, as for a real one).
        manoeuvre: the autopilot takes off or lands by itself (see the module docstring)."""
        if slow and not self.waiting(t_s, offboard):
            self._tripped = False
            return self._paced(t_s, wall_s, 1.0)
        if not self.waiting(t_s, offboard):
            self._tripped = False
            if not self.in_control(t_s, offboard):
                if manoeuvre and not armed_on_ground:
                    if math.isinf(self.speedup):
                        self._anchor = None
                        return math.inf
                    return self._paced(t_s, wall_s, self.speedup)
                return self._paced(t_s, wall_s, 1.0 if armed_on_ground else min(self.speedup, self.free_speedup))
            if math.isinf(self.speedup):
                self._anchor = None
                return math.inf
            return self._paced(t_s, wall_s, self.speedup)
        if not self._tripped:
            if wall_s - self._sent_wall_s < self.guard_s:
                self._anchor = None  # a pace restarts from the answer: no burst to catch up the wait
                return t_s  # hold: the companion has the turn
            self._tripped = True  # the guard trips: 1x wall pace from now until the newest position is answered
            self.guard_trips += 1
            self._anchor = (wall_s, t_s, 1.0)
        return self._paced(t_s, wall_s, 1.0)

    def guard_due_s(self, wall_s: float) -> float | None:
        """Wall seconds until the guard trips on the current wait (None: no wait, or tripped already)."""
        if self.answered or self._tripped:
            return None
        return max(self._sent_wall_s + self.guard_s - wall_s, 0.0)

    def _paced(self, t_s: float, wall_s: float, pace: float) -> float:
        if self._anchor is None or self._anchor[2] != pace:
            self._anchor = (wall_s, t_s, pace)
        wall0, t0, _ = self._anchor
        target = t0 + (wall_s - wall0) * pace
        if target - t_s > self.max_step_s:  # behind (a stalled loop): slip the clock instead of bursting
            self.slipped_s += target - t_s - self.max_step_s
            target = t_s + self.max_step_s
            self._anchor = (wall_s, target, pace)
        return target
