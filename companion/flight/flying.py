"""The FLY phase's rules: each position through the navigator (navigator.py) to a setpoint, a hold while the
obstacle readings are stale, and at the last waypoint the finish (or, with `--on-finish return`, the way back).

`FlyingRules` is the part of `FlightMachine` (machine.py) that flies: `ON_POSITION` names `_fly` for FLYING and
HOLDING, and the machine runs `_plan_deferred` before any other event. Positions are the mission frame's (x
north, y east, metres), times vehicle seconds.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from companion.flight.vocabulary import Phase, Trigger

if TYPE_CHECKING:
    from companion.flight.navigator import Navigator
    from companion.flight.vehicle import VehicleState
    from companion.flight.vocabulary import FlightRecord, MachineOptions
    from companion.planner import PlannerOutput
    from companion.world.mission import Mission

P, T = Phase, Trigger


class FlyingRules:
    """The machine's rules in FLYING and HOLDING (a part of FlightMachine)."""

    phase: Phase
    mission: Mission
    options: MachineOptions
    vehicle: VehicleState
    nav: Navigator
    record: FlightRecord
    _hold_at: tuple[float, float] | None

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

    def _plan(self, t: float, pos: tuple[float, float]) -> PlannerOutput | None:
        """One planner step on the newest reading; None when the flight ended or lands because of it."""
        out, fault = self.nav.plan(t, pos, self.vehicle.yaw_rad)
        for t_s, text in out.events:
            self._event(t_s, text)
        self.record.waypoints_reached = min(out.waypoint_index, len(self.mission.waypoints))
        ends = self.record.leg_ends_t
        ends.extend([t] * (self.record.waypoints_reached - len(ends)))
        if fault is not None:
            self._fault(t, fault)
        return out if self.phase is P.FLYING else None

    def _plan_deferred(self) -> None:
        """The planner step a position left for later (see _fly), before anything else happens."""
        t, pos = self.nav.take_deferred()
        if self.phase is P.FLYING and (out := self._plan(t, pos)) is not None:
            self._check_done(out, pos, t)

    def _check_done(self, out: PlannerOutput, pos: tuple[float, float], t: float) -> None:
        if self.nav.landing_due(pos) is not None:  # a landing at a waypoint, to take off again
            self._go(T.LAND_MIDWAY, t)
            return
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
