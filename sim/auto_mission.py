"""The AUTO (ArduPilot) / Mission (PX4) executor: the held mission's items flown one by one, no I/O.

    run = AutoMission(items, policy, home)          # items as a download gives them (ArduPilot: seq 0 is home)
    run.enter(t_s, vehicle)                          # AUTO entered (or re-entered: resume as the flavour does)
    step = run.step(t_s, vehicle)                    # -> the position target, MISSION_ITEM_REACHED seqs, requests

Pure: time and the vehicle's state in, a position target (local NED about home, m, m/s) and what to send out.
The target goes to the sim's own position controller (sim/position_control.py, through sim/vehicle.py's
Command), so a leg is the straight line the controller flies toward the item, at the mission speed, and nothing
in here looks at obstacles: an AUTO flight through an obstacle collides, as a real autopilot's would.

What each flavour does, from its source (see also /work/shared/notes/missions.md, sections 1 and 2):

PX4 (`src/modules/navigator/mission_base.cpp`, `mission.cpp`, `mission_block.cpp`, `navigator_main.cpp`):
- seq 0 is the first item. Every item becomes current in turn, DO items included (MISSION_CURRENT shows them),
  and each is reported by MISSION_ITEM_REACHED once done (MissionBase::set_mission_item_reached; PX4 repeats it
  at 1 Hz up to 10 times, the sim sends it once).
- NAV_WAYPOINT: reached within param2 if > 0, else NAV_ACC_RAD (2 m on a multicopter), horizontally, and within
  NAV_MC_ALT_RAD (0.8 m) vertically (MissionBlock::is_mission_item_reached_or_completed); then param1 s of hold.
- NAV_TAKEOFF: straight up to the item's altitude, at least MIS_TAKEOFF_ALT above home (Mission::
  calculate_takeoff_altitude: fmaxf(takeoff_alt, home + MIS_TAKEOFF_ALT)), reached 0.8 m short of it; then the
  item's lat/lon is flown to as a waypoint (in the air a take-off is a plain waypoint).
- NAV_LOITER_TIME: param1 s once there; NAV_LOITER_UNLIM: hover there for ever (never reached); NAV_DELAY: param1
  s where it is. NAV_LAND: to the item's lat/lon at the current altitude if further than the acceptance radius,
  then down at MPC_LAND_SPEED; reached on touchdown; with a NAV_TAKEOFF next it stays armed, landed mid-mission
  (Commander::handleAutoDisarm), and takes off again. NAV_RETURN_TO_LAUNCH: commander switches to Return mode,
  which ends the mission (the sim's RTL phase; the item is not reported reached).
- DO_JUMP: param1 is the target seq, param2 the repeats (the jump is taken that many times; the counters reset
  when the mission completes). DO_CHANGE_SPEED: param2 > 0 sets the cruise speed, anything else restores
  MPC_XY_CRUISE (Navigator::run), and is replayed on resume (MissionBase::replayCachedSpeedChangeItems). Other
  DO and CONDITION items are passed over at once (reported reached): the sim models no camera, gimbal, servo or
  ROI. (PX4's feasibility check refuses CONDITION items; the sim does not.)
- After the last item: "Mission finished, loitering" (or "landed"): it holds there, still in Mission mode.
- Leaving Mission keeps the current item; re-entering resumes it (MissionBase::on_activation), from where the
  vehicle is. MISSION_SET_CURRENT and MAV_CMD_DO_SET_MISSION_CURRENT (param2 1 resets the jump counters) move
  the current item, at once in Mission mode, else as the resume point (Navigator::run). Disarmed with the
  mission finished, it starts again at 0 (MissionBase::checkMissionRestart).

ArduPilot Copter (`ArduCopter/mode_auto.cpp`, `libraries/AP_Mission/AP_Mission.cpp`):
- seq 0 is home; the first item is 1. MISSION_CURRENT shows the nav item only. MISSION_ITEM_REACHED is sent when
  a nav item completes and for the DO/CONDITION items ModeAuto verifies itself (CHANGE_SPEED, SET_HOME, ROI,
  CONDITION_*), not for the ones AP_Mission finishes (SERVO, RELAY, GRIPPER, JUMP, ...)
  (GCS::send_mission_item_reached_message from ModeAuto::verify_command_callback).
- NAV_WAYPOINT: param2 is dropped at upload; reached within WPNAV_RADIUS (2 m) of the vehicle in 3-D, then param1
  whole seconds of hold (do_nav_wp, verify_nav_wp). A zero lat/lon is "here", a zero altitude "the current one"
  (loc_from_cmd). NAV_TAKEOFF: straight up from where it is to the altitude, lat/lon ignored (takeoff_start,
  verify_takeoff). NAV_LOITER_TIME: param1 whole s once there; NAV_LOITER_UNLIM: for ever; NAV_DELAY: param1 s.
  NAV_LAND: to a non-zero lat/lon at the current altitude, then down at LAND_SPEED (do_land); reached on
  touchdown, when it disarms (verify_land), unless MIS_OPTIONS bit 2 is set and the next NAV item is a
  NAV_TAKEOFF: then it stays armed and takes off again (AP_Mission::continue_after_land_check_for_takeoff).
  NAV_RETURN_TO_LAUNCH: RTL inside AUTO: home at the current altitude, then down (the sim's RTL, flown by the
  executor); reached once landed (verify_RTL).
- DO_JUMP: param1 target seq, param2 repeats, -1 for ever (AP_Mission::get_next_cmd); the counters reset on every
  disarm and when set-current moves to 0. DO_CHANGE_SPEED: param1 0/1 (horizontal) with param2 > 0 sets the
  speed (do_change_speed), until AUTO is entered again (ModeAuto::init resets the speeds); climb and descent
  speeds (param1 2, 3) are not modelled. Other DO items pass at once.
- After the last item: loiter there in AUTO (ModeAuto::exit_mission: loiter_start), or disarm if landed.
- Leaving AUTO stops the mission (ModeAuto::exit); re-entering resumes the current nav item, restarted from where
  the vehicle is (AP_Mission::resume), with MIS_RESTART 0 (the default); MIS_RESTART 1 starts again at item 1 with
  the jump counters reset (AP_Mission::start_or_resume). A completed mission starts over.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.world import geodesy

from .mission_store import StoredItem

M = mavlink
Vec3 = tuple[float, float, float]

TAKEOFF, WAYPOINT, LOITER_UNLIM, LOITER_TIME, RTL, LAND, DELAY = (
    M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TIME,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_DELAY)
JUMP, CHANGE_SPEED = M.MAV_CMD_DO_JUMP, M.MAV_CMD_DO_CHANGE_SPEED
# Navigation items the sim does not model (circles, splines, loiter-to-altitude, payload place): flown as a
# plain waypoint to their point, which is where each of them goes first.
NAV_AS_WAYPOINT = frozenset({M.MAV_CMD_NAV_LOITER_TURNS, M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_NAV_SPLINE_WAYPOINT,
                             M.MAV_CMD_NAV_PAYLOAD_PLACE})
NAV_COMMANDS = frozenset({TAKEOFF, WAYPOINT, LOITER_UNLIM, LOITER_TIME, RTL, LAND, DELAY}) | NAV_AS_WAYPOINT
# ArduPilot: the DO/CONDITION items ModeAuto verifies itself, and so reports reached
AP_REACHED_DO = frozenset({CHANGE_SPEED, M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_SET_ROI, M.MAV_CMD_NAV_ROI,
                           M.MAV_CMD_CONDITION_DELAY, M.MAV_CMD_CONDITION_CHANGE_ALT, M.MAV_CMD_CONDITION_DISTANCE,
                           M.MAV_CMD_CONDITION_YAW})
RELATIVE_FRAMES = frozenset({M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                             M.MAV_FRAME_GLOBAL_TERRAIN_ALT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})  # flat world
MAX_ITEMS_A_STEP = 256  # DO items and jumps taken in one step at most (a jump loop with no nav item in it)
LANDED_ALT_M = 0.05


@dataclass(frozen=True)
class AutoPolicy:
    """What a flavour decides about flying its mission (sim/px4.py and sim/ardupilot.py build one)."""

    first_seq: int  # PX4 0; ArduPilot 1 (seq 0 is home)
    acceptance_m: float  # NAV_ACC_RAD / WPNAV_RADIUS
    item_radius: bool  # PX4: a waypoint's param2 > 0 is its acceptance radius
    vertical_acceptance_m: float | None  # PX4 NAV_MC_ALT_RAD; None: ArduPilot's 3-D distance within the radius
    cruise_m_s: float  # MPC_XY_CRUISE / WPNAV_SPEED
    land_speed_m_s: float
    takeoff_min_alt_m: float = 0.0  # PX4 MIS_TAKEOFF_ALT
    takeoff_lat_lon: bool = True  # PX4 flies to the take-off item's lat/lon; ArduPilot goes straight up
    zero_is_here: bool = False  # ArduPilot: lat/lon 0 is the current position, altitude 0 the current altitude
    whole_seconds: bool = False  # ArduPilot keeps hold and loiter times in whole seconds
    reached_do: frozenset[int] | None = None  # DO items reported reached (None: all of them, PX4)
    current_shows_do: bool = True  # PX4: MISSION_CURRENT names DO items too; ArduPilot only nav items
    rtl_in_auto: bool = False  # ArduPilot flies RTL inside AUTO; PX4 switches to Return mode
    restart_on_entry: bool = False  # ArduPilot MIS_RESTART 1
    jump_forever: bool = False  # ArduPilot: a DO_JUMP repeat count of -1 jumps for ever
    speed_kept_on_entry: bool = True  # PX4 replays a DO_CHANGE_SPEED on resume; ArduPilot's ModeAuto::init drops it
    finished_text: str | None = None  # PX4 says "Mission finished, loitering"
    # landed by a NAV_LAND whose next NAV item is a NAV_TAKEOFF: it stays armed and takes off again. PX4 does
    # (no auto-disarm landed mid-mission: PX4:src/modules/commander/Commander.cpp handleAutoDisarm); ArduCopter
    # only with MIS_OPTIONS bit 2 (AP:libraries/AP_Mission/AP_Mission.cpp continue_after_land_check_for_takeoff),
    # else it disarms on touchdown (mode_auto.cpp verify_land) and the disarm resets the mission
    takeoff_after_land: bool = False


class VehicleState(Protocol):
    """What the executor reads of the vehicle (local NED about home, m, m/s)."""

    north_m: float
    east_m: float
    down_m: float

    @property
    def on_ground(self) -> bool: ...


@dataclass(frozen=True)
class AutoStep:
    """One step's result: the target for the position controller and what to tell the ground station."""

    position_ned: Vec3
    velocity_ned: Vec3
    max_speed_m_s: float
    current_seq: int  # what MISSION_CURRENT shows
    reached: tuple[int, ...] = ()  # MISSION_ITEM_REACHED, in order
    request: str | None = None  # "rtl": leave for the flavour's Return mode; "touchdown": the landing is done
    texts: tuple[str, ...] = ()
    landing: bool = False
    climbing: bool = False


@dataclass
class AutoMission:
    items: list[StoredItem]
    policy: AutoPolicy
    home: tuple[float, float, float]  # lat, lon deg, alt m AMSL: the local frame's origin
    seq: int = field(init=False)
    finished: bool = field(default=False, init=False)
    jumps: dict[int, int] = field(default_factory=dict, init=False)  # DO_JUMP seq -> times taken
    speed_m_s: float | None = field(default=None, init=False)  # DO_CHANGE_SPEED
    _target: Vec3 = field(default=(0.0, 0.0, 0.0), init=False)
    _started: bool = field(default=False, init=False)  # the current item's start state is set
    _arrived_t_s: float | None = field(default=None, init=False)
    _item_t_s: float = field(default=0.0, init=False)
    _stage: str = field(default="", init=False)  # within an item: "climb", "fly", "descend"; "hold" when finished
    _climb_to: float = field(default=0.0, init=False)  # m above home: the climb before a waypoint from the ground
    _takeoff_point: Vec3 | None = field(default=None, init=False)  # PX4: where a take-off goes once up
    _pending: list[int] = field(default_factory=list, init=False)
    _texts: list[str] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        self.seq = self.policy.first_seq
        self._ref = geodesy.Reference(self.home[0], self.home[1])

    # ---- what the autopilot tells it ----------------------------------------------------------

    def replace_items(self, items: list[StoredItem]) -> None:
        """A new upload: the current item restarts (ArduPilot's mis_change_detector; PX4 keeps the index)."""
        self.items = items
        if self.seq >= len(self.items):
            self.seq = self.policy.first_seq
        self._started = False

    def enter(self, t_s: float, vehicle: VehicleState) -> None:
        """AUTO / Mission entered: resume the current item from where the vehicle is, as each flavour does."""
        if self.policy.restart_on_entry or (self.finished and not self.policy.finished_text):
            self.restart()  # ArduPilot: MIS_RESTART 1, or a completed mission, starts over
        if not self.policy.speed_kept_on_entry:
            self.speed_m_s = None
        self._target = (vehicle.north_m, vehicle.east_m, vehicle.down_m)
        self._started = False

    def restart(self) -> None:
        self.seq, self.finished, self._started = self.policy.first_seq, False, False
        self.jumps.clear()

    def set_current(self, seq: int, reset_jumps: bool = False) -> bool:
        """The next item to fly is seq (MISSION_SET_CURRENT, DO_SET_MISSION_CURRENT): False if out of range."""
        if not self.policy.first_seq <= seq < len(self.items):
            return False
        if reset_jumps:
            self.jumps.clear()
        self.seq, self.finished, self._started = seq, False, False
        return True

    def disarmed(self) -> None:
        """ArduPilot resets its mission on every disarm (AP_Arming_Copter::disarm); PX4 one it finished or whose
        last item it was on (MissionBase::checkMissionRestart)."""
        if not self.policy.finished_text or self.finished or self.seq >= len(self.items) - 1:
            self.restart()

    # ---- flying -------------------------------------------------------------------------------

    @property
    def item(self) -> StoredItem | None:
        return self.items[self.seq] if self.policy.first_seq <= self.seq < len(self.items) else None

    def step(self, t_s: float, vehicle: VehicleState) -> AutoStep:
        """Advance the mission to time t_s for the vehicle as it is now."""
        request = None
        for _ in range(MAX_ITEMS_A_STEP):
            item = self.item
            if self.finished or item is None:
                self._finish(vehicle)
                break
            if not self._started:
                self._start(t_s, item, vehicle)
            done, request = self._verify(t_s, item, vehicle)
            if not done:
                break
            self._advance(item)
            if request is not None:
                break
        reached, self._pending = tuple(self._pending), []
        texts, self._texts = tuple(self._texts), []
        landing = self._stage == "descend"
        speed = self.speed_m_s or self.policy.cruise_m_s
        if landing:  # as the sim's LAND: hold the point, the vertical flies the descent rate
            pos, vel = (self._target[0], self._target[1], vehicle.down_m), (0.0, 0.0, self.policy.land_speed_m_s)
        else:
            pos, vel = self._target, (0.0, 0.0, 0.0)
        return AutoStep(pos, vel, speed, self.shown_seq(), reached, request, texts, landing, self._stage == "climb")

    def shown_seq(self) -> int:
        """MISSION_CURRENT's seq: ArduPilot shows the nav item being flown, PX4 any item."""
        if self.policy.current_shows_do or self.item is None or self.item.command in NAV_COMMANDS:
            return self.seq
        return next((k for k in range(self.seq, len(self.items)) if self.items[k].command in NAV_COMMANDS),
                    self.seq)

    def _point(self, item: StoredItem, vehicle: VehicleState) -> Vec3:
        """The item's position in local NED about home."""
        if self.policy.zero_is_here and item.x == 0 and item.y == 0:
            north, east = vehicle.north_m, vehicle.east_m
        else:
            north, east = self._ref.project(item.x * 1e-7, item.y * 1e-7)
        if self.policy.zero_is_here and item.z == 0.0:
            return (north, east, vehicle.down_m)
        alt = item.z if item.frame in RELATIVE_FRAMES else item.z - self.home[2]
        return (north, east, -alt)

    def _start(self, t_s: float, item: StoredItem, vehicle: VehicleState) -> None:
        self._started, self._arrived_t_s, self._item_t_s = True, None, t_s
        here = (vehicle.north_m, vehicle.east_m, vehicle.down_m)
        cmd, p = item.command, self.policy
        self._stage = "fly"
        if cmd == TAKEOFF:
            point = self._point(item, vehicle)
            if item.x == 0 and item.y == 0:
                # no position: a take-off whose lat/lon a plan left null (MISSION_ITEM_INT carries it as 0/0);
                # PX4 would read lat 0, lon 0, but QGC always fills in a take-off's position, so read it as here
                point = (here[0], here[1], point[2])
            alt = max(-point[2], p.takeoff_min_alt_m)
            self._target = (here[0], here[1], -alt)
            self._takeoff_point = (point[0], point[1], -alt) if p.takeoff_lat_lon else None
            self._stage = "climb"
        elif cmd in (WAYPOINT, LOITER_TIME, LOITER_UNLIM) or cmd in NAV_AS_WAYPOINT:
            self._target = self._point(item, vehicle)
            if vehicle.on_ground or -vehicle.down_m < p.takeoff_min_alt_m * 0.5:
                # PX4 inserts a take-off when the mission starts on the ground without one (Mission::
                # set_mission_items: _need_takeoff): straight up first
                self._climb_to = max(-self._target[2], p.takeoff_min_alt_m)
                self._target, self._stage = (here[0], here[1], -self._climb_to), "climb"
        elif cmd == LAND:
            point = self._point(item, vehicle)
            away = math.hypot(point[0] - here[0], point[1] - here[1])
            at_here = p.zero_is_here and item.x == 0 and item.y == 0
            if at_here:
                self._target, self._stage = here, "descend"
            elif away <= p.acceptance_m:  # close enough to descend now, held over the item's point on the way
                self._target, self._stage = (point[0], point[1], here[2]), "descend"
            else:
                self._target = (point[0], point[1], here[2])
        elif cmd == RTL:  # ArduPilot's RTL inside AUTO (PX4 leaves for Return mode in _verify)
            self._target = (0.0, 0.0, min(here[2], -2.0))

    def _arrived(self, item: StoredItem, vehicle: VehicleState) -> bool:
        p = self.policy
        dn, de, dd = (self._target[0] - vehicle.north_m, self._target[1] - vehicle.east_m,
                      self._target[2] - vehicle.down_m)
        radius = item.params[1] if p.item_radius and item.command == WAYPOINT and item.params[1] > 0 else p.acceptance_m
        if p.vertical_acceptance_m is None:
            return math.sqrt(dn * dn + de * de + dd * dd) <= radius
        return math.hypot(dn, de) <= radius and abs(dd) <= p.vertical_acceptance_m

    def _seconds(self, s: float) -> float:
        return float(int(s)) if self.policy.whole_seconds else s

    def _verify(self, t_s: float, item: StoredItem, vehicle: VehicleState) -> tuple[bool, str | None]:
        """(the item is done, a request for the autopilot)."""
        cmd, p = item.command, self.policy
        if cmd not in NAV_COMMANDS:
            return True, None  # DO and CONDITION items: at once
        if self._stage == "climb":
            if cmd == TAKEOFF:
                target_alt = -self._target[2]
                margin = min(p.vertical_acceptance_m or 0.1, target_alt / 2)  # PX4: 0.8 m short, or half
                if -vehicle.down_m < target_alt - margin:
                    return False, None
                if self._takeoff_point is None:
                    return True, None
                self._target, self._stage = self._takeoff_point, "fly"  # PX4: then a waypoint to its lat/lon
            else:
                if -vehicle.down_m < self._climb_to - (p.vertical_acceptance_m or 0.1):
                    return False, None
                self._stage = "fly"
                self._target = self._point(item, vehicle)
            # up: on to the same item's horizontal part, checked now (it may be there already)
        if cmd == RTL and not p.rtl_in_auto:
            return False, "rtl"
        if cmd == DELAY:
            return t_s - self._item_t_s >= self._seconds(max(item.params[0], 0.0)), None
        if self._stage == "descend":
            if vehicle.on_ground and -vehicle.down_m <= LANDED_ALT_M:
                if cmd == LAND and p.takeoff_after_land and self._next_nav() == TAKEOFF:
                    return True, None  # landed mid-mission: still armed, on to the take-off
                return True, "touchdown"
            return False, None
        if self._arrived_t_s is None:
            if not self._arrived(item, vehicle):
                return False, None
            self._arrived_t_s = t_s
            if cmd in (LAND, RTL):
                self._stage = "descend"
                return False, None
        if cmd == LOITER_UNLIM:
            return False, None
        hold = item.params[0] if cmd in (WAYPOINT, LOITER_TIME) else 0.0
        return t_s - self._arrived_t_s >= self._seconds(max(hold, 0.0)), None

    def _next_nav(self) -> int | None:
        """The command of the next NAV item after the current one (None: none)."""
        for it in self.items[self.seq + 1:]:
            if it.command in NAV_COMMANDS:
                return it.command
        return None

    def _advance(self, item: StoredItem) -> None:
        """The current item is done: report it, run what it does, and move to the next."""
        cmd, p = item.command, self.policy
        done_seq = self.seq
        if cmd == JUMP:
            target, repeats = int(item.params[0]), int(item.params[1])
            taken = self.jumps.get(done_seq, 0)
            if (p.jump_forever and repeats == -1) or taken < repeats:
                self.jumps[done_seq] = taken + 1
                self.seq, self._started = target, False
                return
            self.seq, self._started = self.seq + 1, False
            return
        if cmd == CHANGE_SPEED:
            horizontal = p.reached_do is None or int(item.params[0]) in (0, 1)
            if item.params[1] > 0 and horizontal:
                self.speed_m_s = item.params[1]
            elif p.reached_do is None:  # PX4: anything else restores the default cruise speed
                self.speed_m_s = None
        if cmd in NAV_COMMANDS or p.reached_do is None or cmd in p.reached_do:
            self._pending.append(done_seq)
        self.seq, self._started = self.seq + 1, False
        if self.seq >= len(self.items):
            self.finished = True
            self.seq = len(self.items) - 1  # MISSION_CURRENT stays on the last item
            if p.finished_text:
                self._texts.append(p.finished_text + ("landed" if cmd in (LAND, RTL) else "loitering"))
            self.jumps.clear()  # both reset the jump counters when the mission completes

    def _finish(self, vehicle: VehicleState) -> None:
        """Nothing left to fly: hold where the last item left the vehicle."""
        if self._stage != "hold":
            if self._stage == "descend":  # a landing that did not end on the ground: hold where it got to
                self._target = (vehicle.north_m, vehicle.east_m, vehicle.down_m)
            self._stage = "hold"
