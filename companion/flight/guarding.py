"""The guard phases' rules: while the autopilot flies its own mission (GUARDING), each position goes to the guard
(guard.py) with MISSION_CURRENT and the obstacle memory; a block ahead takes the vehicle over (TAKING_OVER: hold
setpoints streaming, then the offboard mode asked), the planner flies round (AVOIDING), and past the obstacle the
mission is handed back (HANDING_BACK: its current item set, then its mode asked) until the vehicle is back in it.

`GuardRules` is the part of `FlightMachine` (machine.py) that guards: its tables name these methods for the guard
phases. The pilot stays in charge: a mode the companion did not ask for ends the guard at once (HANDED_OVER); a
lost link ends it as in `fly`; Ctrl-C while the companion has the vehicle hands it back if nothing blocks the
mission's path, else asks the autopilot to hold. Positions are the mission frame's (x north, y east, metres),
times vehicle seconds.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.flight.guard import AutoGuard, HandBack, TakeOver
from companion.flight.offboard import (
    ARDUPILOT_AUTO,
    ARDUPILOT_GUIDED,
    PX4_MISSION,
    PX4_OFFBOARD,
    is_mission_mode,
    mode_params,
)
from companion.flight.requests import MODE_WAIT_S
from companion.flight.vocabulary import Action, Phase, Run, Trigger

if TYPE_CHECKING:
    from companion.flight.navigator import Navigator
    from companion.flight.requests import Asked
    from companion.flight.vehicle import VehicleState
    from companion.flight.vocabulary import FlightRecord, MachineOptions
    from companion.world.mission import Mission

P, T = Phase, Trigger
# a last item of these ends the mission on the ground: the guard ends at the disarm, not when it is reached
LANDING_ITEMS = frozenset({mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                           mavlink.MAV_CMD_NAV_VTOL_LAND})
HELD_M_S = 0.5  # slower than this at the last item (m/s, 3D): the autopilot holds there, its mission done


class GuardRules:
    """The machine's rules in GUARDING, TAKING_OVER, AVOIDING and HANDING_BACK (a part of FlightMachine)."""

    phase: Phase
    mission: Mission
    vehicle: VehicleState
    nav: Navigator
    record: FlightRecord
    streaming: bool
    guard: AutoGuard | None
    _takeover: TakeOver | None
    _handback: HandBack | None
    _in_mission_seen: bool
    _hold_at: tuple[float, float] | None
    _asked: Asked
    options: MachineOptions

    def _mission_mode(self) -> tuple[float, ...]:
        return ARDUPILOT_AUTO if self.vehicle.flavour == "ardupilot" else PX4_MISSION

    def _mission_mode_name(self) -> str:
        return "AUTO" if self.vehicle.flavour == "ardupilot" else "Mission mode"

    def _hand_back_to(self, seq: int) -> None:
        """The item first, then the mode: both autopilots resume a stopped mission at its current item
        (guard.py says where each does it). PX4 has no MAV_CMD_DO_SET_MISSION_CURRENT (Commander answers
        UNSUPPORTED: measured on PX4 SIH, docs/sitl.md), so it would resume at the item it left at; its
        MAV_CMD_MISSION_START with param1 = seq sets the item (Navigator::run) and selects Mission (Commander;
        arming an armed vehicle changes nothing): both in one command."""
        if self.vehicle.flavour != "ardupilot":
            self._command(mavlink.MAV_CMD_MISSION_START, float(seq))
            return
        self._command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, float(seq))
        self._command(mavlink.MAV_CMD_DO_SET_MODE, *self._mission_mode())

    # -- on entry ---------------------------------------------------------------------------------------------

    def _enter_guarding(self, t: float) -> None:
        self.streaming = False
        rec, v = self.record, self.vehicle
        if rec.fly_start_t is None:
            rec.fly_start_t = t
        if rec.takeovers and rec.takeovers[-1][1] is None:  # back from a takeover
            rec.takeovers[-1][1:] = [t, self.nav.planner.stats.cells_expanded - rec.takeovers[-1][2]]
        self._in_mission_seen = v.heartbeat is not None and is_mission_mode(v.heartbeat)
        if not self._in_mission_seen:  # at the take-off's altitude: the mission starts (again) from its item
            self._command(mavlink.MAV_CMD_DO_SET_MODE, *self._mission_mode())
            self._wait(t, MODE_WAIT_S, "the mission's mode")  # a refusal is a fault: hold, then land
        g, m = self.guard, self.mission
        first = len(rec.takeovers) == 0 and rec.fly_start_t == t
        if first and g.cruise_m_s > m.vehicle.max_speed:
            # the autopilot flies its legs at its own speed, not the mission's (ArduCopter SITL: WPNAV_SPEED 10 m/s)
            self._say(f"the autopilot flies its mission at up to {g.cruise_m_s:g} m/s (its WPNAV_SPEED / "
                      f"MPC_XY_CRUISE), faster than the mission's max_speed {m.vehicle.max_speed:g} m/s: the guard "
                      f"watches for that speed; its takeovers fly at {m.vehicle.max_speed:g} m/s")
        self._say(f"guarding the mission ({len(g.steps)} items): the autopilot flies it, the companion "
                  f"takes over only where its path is blocked within {g.watch_m():.1f} m")
        if first and (short_m := g.sensor_short_by_m()) > 0:
            # on ArduCopter SITL at its default WPNAV_SPEED, 10 m/s, a guarded flight with a 15 m sensor hit the
            # box (docs/sitl.md): the obstacle was sensed after the braking distance had gone by
            self._say(f"WARNING: the sensor's range ({m.sensor.range:g} m) ends {short_m:.1f} m short of the watch "
                      f"distance plus the inflation at {g.cruise_m_s:g} m/s: an obstacle is first seen too late to "
                      f"take over at the braking distance; keep the autopilot's mission speed (WPNAV_SPEED / "
                      f"MPC_XY_CRUISE) at or below {g.speed_sensed_in_time_m_s():.1f} m/s, or give a sensor of "
                      f"longer range")

    def _enter_wait_mission(self, t: float) -> None:
        """`companion guard`: the mission is someone else's. The frame is fixed as before arming (a vehicle found
        armed counts its heights from its home, where it armed); then wait for it to be armed and in its mission's
        mode, which the companion never asks for."""
        v = self.vehicle
        refused = v.fix_frame()
        if refused is not None:
            self._fault(t, refused.replace("not arming", "not guarding"))
            return
        if v.armed and v.anchor is None:
            v.anchor_at_home()
        self._say(f"waiting for the vehicle to fly its mission (armed, in {self._mission_mode_name()}): the companion "
                  "neither arms it nor starts the mission")
        self._wait(t, self.options.mission_wait_s, "the vehicle to fly its mission")
        self._heartbeat_waiting_mission(t, v.armed)

    def _heartbeat_waiting_mission(self, t: float, was_armed: bool) -> None:
        v = self.vehicle
        if v.armed and v.heartbeat is not None and is_mission_mode(v.heartbeat):
            self._go(T.GUARD, t)

    def _mission_not_flown(self, t: float) -> None:
        v = self.vehicle
        self._asked.deadline = None
        state = "armed" if v.armed else "disarmed"
        self._fault(t, f"the vehicle did not fly its mission within {self.options.mission_wait_s:g} s (it is {state} "
                       f"in {v.mode}): start it from the ground station (arm, then {self._mission_mode_name()}) and "
                       "run `companion guard` again, or wait longer (--wait S)")

    def _enter_taking_over(self, t: float) -> None:
        d = self._takeover
        b = d.blocked
        self._event(t, f"the mission's path is blocked {b.distance_m:.1f} m ahead at ({b.at[0]:.1f}, {b.at[1]:.1f}) "
                       f"by {b.by}: taking over, to rejoin the mission at ({d.rejoin[0]:.1f}, {d.rejoin[1]:.1f}) "
                       f"on the leg to item {d.rejoin_seq}")
        self.record.takeovers.append([t, None, self.nav.planner.stats.cells_expanded])
        self.streaming = True  # setpoints first, then the mode switch: PX4 refuses OFFBOARD without them
        self._hold_here()
        self._command(mavlink.MAV_CMD_DO_SET_MODE, *(ARDUPILOT_GUIDED if self.vehicle.flavour == "ardupilot"
                                                     else PX4_OFFBOARD))
        self._wait(t, MODE_WAIT_S, "offboard mode for the takeover")

    def _enter_avoiding(self, t: float) -> None:
        self._hold_at = None
        self.nav.retarget(t, self.vehicle.position, self.guard.avoidance_route())

    def _enter_handing_back(self, t: float) -> None:
        d = self._handback
        self._event(t, f"past the obstacle at ({d.at[0]:.1f}, {d.at[1]:.1f}), the mission's path clear: handing back "
                       f"to the mission at item {d.seq}")
        self._hold_here()
        self._hand_back_to(d.seq)
        self._wait(t, MODE_WAIT_S, "the mission's mode for the hand-back")

    # -- heartbeats -------------------------------------------------------------------------------------------

    def _heartbeat_guarding(self, t: float, was_armed: bool) -> None:
        v = self.vehicle
        if was_armed and not v.armed:
            self._guard_disarmed(t)
        elif is_mission_mode(v.heartbeat):
            self._in_mission_seen = True
            self._asked.deadline = None  # no more waiting: the vehicle flies its mission for as long as it takes
        elif self._in_mission_seen:  # the mission was the vehicle's, and someone else took it from there
            self._go(T.FOREIGN_MODE, t)

    def _heartbeat_taking_over(self, t: float, was_armed: bool) -> None:
        v = self.vehicle
        if was_armed and not v.armed:
            self._fell(t)
        elif v.offboard:
            self._go(T.OFFBOARD, t)
        elif not is_mission_mode(v.heartbeat):  # still in the mission until the switch takes; anything else is not ours
            self._yield_to_pilot(t)

    def _heartbeat_handing_back(self, t: float, was_armed: bool) -> None:
        v = self.vehicle
        if was_armed and not v.armed:
            self._fell(t)
        elif is_mission_mode(v.heartbeat):
            self._go(T.IN_MISSION, t)
        elif not v.offboard:
            self._yield_to_pilot(t)

    def _yield_to_pilot(self, t: float) -> None:
        """A mode not ours while the companion's own mode switch (the takeover's offboard, the hand-back's mission)
        may still be on its way: the two crossed, and the pilot's landed first. The pilot's mode is asked once
        more, on the link the switch went out on, so it lands after the switch whatever the order was; in the
        pilot's mode already it changes nothing. Without it the late switch wins: OFFBOARD with no setpoints,
        or the mission flown on, against what the pilot chose."""
        self._command(mavlink.MAV_CMD_DO_SET_MODE, *mode_params(self.vehicle.heartbeat))
        self._go(T.FOREIGN_MODE, t)

    def _guard_disarmed(self, t: float) -> None:
        """Disarmed while the autopilot flew its mission: on the ground, its mission ended in a landing; never off
        the ground (`companion guard` found it armed in its mission's mode on the ground, and it disarmed there, as
        ArduPilot's AUTO does without MISSION_START), its mission was not flown."""
        if not self.vehicle.low:
            self._fell(t)
            return
        if not self.vehicle.flew:
            self._fault(t, "the vehicle disarmed on the ground before it took off: its mission was not flown")
            return
        self.record.fly_end_t = t
        self.record.waypoints_reached = self._waypoints_flown()
        self._go(T.DISARMED, t)

    def _waypoints_flown(self) -> int:
        """The mission's waypoints the vehicle said it reached (MISSION_ITEM_REACHED); from one that says none, those
        before the item it was last at (all of them at the last item)."""
        steps, seq = self.guard.steps, self.vehicle.mission_current
        if self.vehicle.items_reached:
            at = {s.seq: s for s in steps}
            flown = [at[k] for k in set(self.vehicle.items_reached) if k in at]
            return min(sum(s.point is not None and s.command != mavlink.MAV_CMD_NAV_TAKEOFF for s in flown),
                       len(self.mission.waypoints))
        if seq is None:
            return 0
        if seq >= steps[-1].seq:
            return len(self.mission.waypoints)
        flown = [s for s in steps if s.seq < seq and s.point is not None and s.command != mavlink.MAV_CMD_NAV_TAKEOFF]
        return min(len(flown), len(self.mission.waypoints))

    # -- positions --------------------------------------------------------------------------------------------

    def _look(self, pos: tuple[float, float], t: float):
        """The newest reading into the memory, then the guard's decision on it."""
        nav, v = self.nav, self.vehicle
        nav.sense(t, pos, self.obstacle_time(t))
        nav.remember(pos, v.yaw_rad)
        seq = v.mission_current if v.mission_current is not None else self.guard.steps[0].seq
        return self.guard.step(t, seq, pos, v.velocity, nav.planner.memory)

    def _mission_held(self) -> bool:
        """The vehicle reported its last item reached, and holds there (its mission's end, not a landing)."""
        v, last = self.vehicle, self.guard.steps[-1]
        return (bool(v.items_reached) and v.items_reached[-1] == last.seq and last.command not in LANDING_ITEMS
                and math.hypot(*v.velocity, v.climb_m_s) < HELD_M_S)

    def _position_guarding(self, pos: tuple[float, float], tag: int, t: float) -> None:
        self.record.track.append((t, pos[0], pos[1], "AUTO"))
        if self._mission_held():
            self.record.fly_end_t = t
            self.record.waypoints_reached = self._waypoints_flown()
            self._go(T.MISSION_DONE, t)
            return
        decision = self._look(pos, t)
        if isinstance(decision, TakeOver):
            self._takeover = decision
            self._go(T.BLOCKED, t)

    def _position_handing(self, pos: tuple[float, float], tag: int, t: float) -> None:
        """Taking over or handing back: hold setpoints while the mode switch takes, the memory kept up to date.
        Taking over, the hold is where the vehicle is now: the autopilot flies its mission on until the switch
        takes, and a hold where the takeover began would pull it back along the leg."""
        self.nav.sense(t, pos, self.obstacle_time(t))
        self.nav.remember(pos, self.vehicle.yaw_rad)
        if self.phase is P.TAKING_OVER:
            self._hold_at = pos
        self._position_held(pos, tag, t)

    def _position_avoiding(self, pos: tuple[float, float], tag: int, t: float) -> None:
        nav = self.nav
        nav.sense(t, pos, self.obstacle_time(t))
        stale = nav.stale(t)
        self.record.track.append((t, pos[0], pos[1], "HOLD" if stale else nav.planner.mode.value))
        if stale is not None:  # as FLY holds: nothing to plan round on (it goes on when they are fresh)
            if self._hold_at is None:
                self._hold_at = pos
                self.record.holds.append((t, pos[0], pos[1]))
                self._event(t, f"obstacle readings stale ({stale}) during the takeover: holding at "
                               f"({pos[0]:.1f}, {pos[1]:.1f})")
            self._emit(self._hold_at, tag, "HOLD")
            return
        self._hold_at = None
        out, fault = nav.plan(t, pos, self.vehicle.yaw_rad)
        for t_s, text in out.events:
            self._event(t_s, text)
        if fault is not None:
            self._fault(t, fault)
            return
        steer = nav.steer(pos, self.vehicle.velocity, out, self.vehicle.flavour)
        self._emit(steer.target, tag, steer.mode, steer.velocity, steer.yaw_rad)
        decision = self.guard.step(t, self.guard.resume_seq, pos, self.vehicle.velocity, nav.planner.memory)
        if isinstance(decision, HandBack):
            self._handback = decision
            self._go(T.REJOINED, t)

    # -- Ctrl-C -----------------------------------------------------------------------------------------------

    def _interrupt_guarding(self, t: float) -> None:
        """Ctrl-C: in the mission, the vehicle flies on; taken over, handed back if nothing blocks the mission's
        path from here, else the autopilot's own hold asked (the companion streams nothing once it has ended)."""
        v = self.vehicle
        if self.phase is P.GUARDING:
            self._go(T.INTERRUPT, t, left=f"flying its mission on in {v.mode}, unguarded")
            return
        blocked = self.guard.blocked_ahead(v.position, v.velocity, self.nav.planner.memory)
        if blocked is None:
            seq = self.guard.resume_seq
            self._hand_back_to(seq)
            left = f"handed back to its mission at item {seq} (its mode asked), unguarded"
        else:
            self._out.append(Run(Action.HOLD))
            left = (f"holding under the autopilot's hold (asked): {blocked.by} blocks the mission's path "
                    f"{blocked.distance_m:.1f} m ahead")
        self._go(T.INTERRUPT, t, left=left)
