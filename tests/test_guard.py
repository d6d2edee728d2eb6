"""The guard's decisions (companion/flight/guard.py) on missions flown by an ideal vehicle: in AUTO it flies the
mission's straight legs at max_speed, as the autopilot would; taken over, it flies the planner's committed path.
Socket-free; time is the vehicle's (0.1 s steps, the sensor's 10 Hz)."""

from __future__ import annotations

import math
import signal
from types import SimpleNamespace

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.exitcode import ExitCode
from companion.flight.guard import AutoGuard, HandBack, MissionStep, TakeOver, mission_steps
from companion.flight.machine import FlightMachine
from companion.flight.truth import TrueObstacles
from companion.flight.vocabulary import Action, Interrupt, MachineOptions, Phase, Tick
from companion.planner import Planner
from companion.planner.memory import ObstacleMemory
from companion.world import geodesy, qgc
from companion.world.geometry import Vec
from companion.world.mission import Mission, parse_mission
from tests.test_flight import M, Vehicle

HOME = {"lat": 47.397742, "lon": 8.545594, "alt": 488.0}
WAYPOINT, CHANGE_SPEED = mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_DO_CHANGE_SPEED
DT_S = 0.1


def box(x0: float, y0: float, x1: float, y1: float, name: str, known: bool = False) -> dict:
    return {"type": "box", "min": [x0, y0], "max": [x1, y1], "name": name, "known": known}


def guarded(route: list[Vec | int], obstacles: list[dict], sensor_range_m: float = 30.0,
            first_seq: int = 0, fence: dict | None = None) -> tuple[Mission, list[MissionStep]]:
    """A mission of waypoints (points) and DO_CHANGE_SPEED items (ints: the speed) as the vehicle holds it, and
    its steps as the guard reads them (through mission_steps, from the items' latitudes and longitudes)."""
    points = [p for p in route if not isinstance(p, int)]
    xs, ys = [0.0] + [p[0] for p in points], [0.0] + [p[1] for p in points]
    bounds = [[min(xs) - 30, min(ys) - 40], [max(xs) + 30, max(ys) + 40]]
    mission = parse_mission({"name": "guarded", "home": HOME, "start": [0, 0], "waypoints": [list(p) for p in points],
                             "world": {"bounds": bounds, "obstacles": obstacles,
                                       **({"fence": fence} if fence else {})},
                             "sensor": {"range": sensor_range_m}}, "test")
    ref = geodesy.Reference(HOME["lat"], HOME["lon"])
    items = []
    for k, p in enumerate(route):
        if isinstance(p, int):
            items.append(qgc.Item(f"seq {k}", False, CHANGE_SPEED, 2, (1.0, float(p), -1.0, 0.0, 0.0, 0.0, 0.0)))
        else:
            lat, lon = ref.reproject(*p)
            items.append(qgc.Item(f"seq {k}", False, WAYPOINT, 3, (0.0, 0.0, 0.0, 0.0, lat, lon, 10.0)))
    return mission, mission_steps(items, mission, first_seq)


class Flight:
    """The guard watching an ideal vehicle: the autopilot's own mission in AUTO, the planner under a takeover."""

    def __init__(self, mission: Mission, steps: list[MissionStep]):
        self.mission, self.steps = mission, steps
        self.guard = AutoGuard(mission, steps)
        self.planner = Planner(mission, lookahead_m=mission.planner.lookahead)
        self.truth = TrueObstacles(mission)
        self.pos: Vec = (0.0, 0.0)
        self.velocity: Vec = (0.0, 0.0)
        self.current = 0  # index into steps: the autopilot's current item
        self.auto = True
        self.reached: list[int] = []  # seqs in the order the autopilot reached (or ran) them
        self.track: list[tuple[float, float, float]] = []
        self.decisions: list[TakeOver | HandBack] = []
        self.memory_at_takeover: list[ObstacleMemory] = []

    def fly(self, limit_s: float = 300.0) -> Flight:
        t = 0.0
        while self.current < len(self.steps) and t < limit_s:
            self.planner.memory.add_scan(self.pos, 0.0, self.truth.scan(self.pos, t))
            decision = self.guard.step(t, self.steps[self.current].seq, self.pos, self.velocity, self.planner.memory)
            if isinstance(decision, TakeOver):
                self.auto = False
                self.planner.retarget(self.pos, self.guard.avoidance_route())
            elif isinstance(decision, HandBack):
                self.auto = True
                self.current = next(k for k, s in enumerate(self.steps) if s.seq == decision.seq)
            if decision is not None:
                self.decisions.append(decision)
            self._fly_auto() if self.auto else self._fly_planner(t)
            t += DT_S
            self.track.append((t, *self.pos))
        return self

    def _move_along(self, path: list[Vec], distance_m: float) -> None:
        start, left = self.pos, distance_m
        for a, b in zip(path, path[1:], strict=False):
            d = math.dist(a, b)
            if d >= left:
                f = left / d if d else 0.0
                self.pos = (a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f)
                break
            left -= d
            self.pos = b
        self.velocity = ((self.pos[0] - start[0]) / DT_S, (self.pos[1] - start[1]) / DT_S)

    def _fly_auto(self) -> None:
        step = self.steps[self.current]
        if step.point is None:  # the autopilot runs a DO item at once and goes on
            self.reached.append(step.seq)
            self.current += 1
            return
        self._move_along([self.pos, step.point], self.mission.vehicle.max_speed * DT_S)
        if math.dist(self.pos, step.point) <= self.guard.acceptance_m:
            self.reached.append(step.seq)
            self.current += 1

    def _fly_planner(self, t: float) -> None:
        out = self.planner.step(t, self.pos)
        self._move_along(list(out.path), self.mission.vehicle.max_speed * DT_S)

    @property
    def takeovers(self) -> list[TakeOver]:
        return [d for d in self.decisions if isinstance(d, TakeOver)]

    @property
    def handbacks(self) -> list[HandBack]:
        return [d for d in self.decisions if isinstance(d, HandBack)]

    def clearance_m(self) -> float:
        return self.mission.scene().min_clearance(self.track)


def crosses(mission: Mission, a: Vec, b: Vec) -> bool:
    """The straight leg a-b passes through one of the mission's obstacles (what AUTO alone would fly into)."""
    n = 200
    return any(s.distance((a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n)) < 0
               for s in mission.shapes() for k in range(n + 1))


def test_the_predicted_path_runs_from_the_vehicle_to_the_current_item_then_on_along_the_legs():
    mission, steps = guarded([(40.0, 0.0), 3, (40.0, 40.0), (0.0, 40.0)], [])
    guard = AutoGuard(mission, steps)
    path = guard.predicted_path((10.0, 5.0), current_seq=0, length_m=80.0)
    assert [p.at for p in path[:3]] == [(10.0, 5.0), pytest.approx((40.0, 0.0)), pytest.approx((40.0, 40.0))]
    assert [p.seq for p in path] == [0, 0, 2, 3]  # the DO item (seq 1) goes nowhere: no leg ends at it
    assert path[-1].s_m == pytest.approx(80.0)  # cut at the length asked for, on the leg to seq 3
    assert path[-1].at[1] == pytest.approx(40.0) and 0.0 < path[-1].at[0] < 40.0
    # heading for the DO item (PX4's MISSION_CURRENT on it for a moment): the path goes on to the next waypoint
    assert guard.predicted_path((40.0, 0.0), current_seq=1)[1].at == pytest.approx((40.0, 40.0))


def test_a_known_box_on_the_leg_is_taken_over_at_the_watch_distance_with_the_rejoin_point_past_it():
    mission, steps = guarded([(100.0, 0.0)], [box(50, -5, 60, 5, "the box", known=True)])
    guard = AutoGuard(mission, steps)
    memory = Planner(mission, lookahead_m=mission.planner.lookahead).memory
    watch = guard.watch_m()
    assert watch >= guard.braking_m() + mission.planner.lookahead
    decision, x = None, 0.0
    while decision is None and x < 50.0:
        decision = guard.step(x / 5.0, 0, (x, 0.0), (5.0, 0.0), memory)
        x += 0.5
    assert isinstance(decision, TakeOver)
    assert decision.blocked.by == "the box"
    # the block is where the leg meets the box's inflation, first seen within the watch distance, not nearer
    # than braking + lookahead
    assert decision.blocked.at[0] == pytest.approx(50.0 - mission.inflation_m, abs=memory.cell_size)
    assert guard.braking_m() + mission.planner.lookahead <= decision.blocked.distance_m <= watch
    assert decision.rejoin[0] > 60.0 + mission.inflation_m and decision.rejoin[1] == pytest.approx(0.0)
    assert decision.rejoin_seq == 0


def test_open_space_and_a_box_beside_the_leg_give_no_takeover():
    # the box's side is 3 m off the leg: beyond the inflation (radius + margin, 1.5 m, and half a cell)
    mission, steps = guarded([(100.0, 0.0), (100.0, 60.0)], [box(40, 3, 60, 13, "beside the leg")])
    assert not crosses(mission, (0.0, 0.0), (100.0, 0.0))
    flight = Flight(mission, steps).fly()
    assert flight.decisions == []
    assert flight.reached == [0, 1]


def test_a_leg_through_a_box_is_taken_over_once_flown_round_and_handed_back_at_the_current_item():
    mission, steps = guarded([(100.0, 0.0), (100.0, 50.0)], [box(45, -6, 55, 6, "the box")])
    assert crosses(mission, (0.0, 0.0), (100.0, 0.0))  # AUTO alone would fly into it
    flight = Flight(mission, steps).fly()
    guard = flight.guard
    assert len(flight.takeovers) == 1 and len(flight.handbacks) == 1
    takeover, handback = flight.takeovers[0], flight.handbacks[0]
    assert takeover.blocked.distance_m >= guard.braking_m() + mission.planner.lookahead
    assert takeover.blocked.at[0] < 45.0 and takeover.rejoin[0] > takeover.blocked.at[0]
    # the rejoin point at the takeover lies past the face then sensed; the one reached, past the box's far side
    assert handback.rejoin[0] > 55.0 + mission.inflation_m and handback.at[0] >= handback.rejoin[0] - 0.5
    assert handback.seq == 0  # the waypoint beyond the box is still ahead: the mission resumes at it
    assert flight.reached == [0, 1]
    assert flight.clearance_m() >= mission.vehicle.radius


def test_a_sensed_box_inside_a_fence_is_named_as_sensed_not_as_the_fence():
    # the outside of a fence is a known shape whose box holds everything: what blocks is what is near the block
    # (the downloaded mission of `companion guard` always has its fence: the report said "outside the fence")
    fence = {"type": "polygon", "points": [[-30, -40], [130, -40], [130, 40], [-30, 40]]}
    mission, steps = guarded([(100.0, 0.0)], [box(45, -6, 55, 6, "the box")], fence=fence)
    flight = Flight(mission, steps).fly()
    assert flight.takeovers and flight.takeovers[0].blocked.by.startswith("an obstacle sensed at (")
    assert flight.reached == [0]


def test_two_boxes_on_two_legs_give_two_takeovers():
    mission, steps = guarded([(100.0, 0.0), (100.0, 100.0)],
                             [box(45, -6, 55, 6, "first"), box(94, 45, 106, 55, "second")])
    flight = Flight(mission, steps).fly()
    assert [t.rejoin_seq for t in flight.takeovers] == [0, 1]
    assert [h.seq for h in flight.handbacks] == [0, 1]
    assert flight.reached == [0, 1]
    assert flight.clearance_m() >= mission.vehicle.radius


def test_a_waypoint_passed_under_the_companion_hands_back_at_the_do_item_after_it():
    # the box stands on the leg after the corner (seq 0): seen before the corner, taken over there; the planner
    # flies through the corner and round the box, the rejoin point on the leg to seq 2, past the DO item (seq 1)
    mission, steps = guarded([(40.0, 0.0), 3, (40.0, 100.0)], [box(34, 6, 46, 16, "the box")])
    assert crosses(mission, (40.0, 0.0), (40.0, 100.0))
    flight = Flight(mission, steps).fly()
    assert len(flight.takeovers) == 1 and len(flight.handbacks) == 1
    assert flight.takeovers[0].rejoin_seq == 2 and flight.takeovers[0].blocked.seq == 2
    assert flight.handbacks[0].seq == 1  # no later than the DO item, and not back to the waypoint passed
    assert flight.reached == [1, 2]  # the autopilot ran the DO item, then flew on
    assert flight.clearance_m() >= mission.vehicle.radius


def test_the_steps_of_an_ardupilot_mission_count_from_seq_1_and_a_return_flies_to_the_start():
    mission, steps = guarded([(40.0, 0.0), 3], [], first_seq=1)
    rtl = qgc.Item("seq 3", False, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, 2, (0.0,) * 7)
    steps = steps + mission_steps([rtl], mission, first_seq=3)
    assert [(s.seq, s.point is None) for s in steps] == [(1, False), (2, True), (3, False)]
    assert steps[0].point == pytest.approx((40.0, 0.0), abs=1e-6) and steps[2].point == (0.0, 0.0)
    path = AutoGuard(mission, steps).predicted_path((40.0, 0.0), current_seq=2)
    assert [p.seq for p in path] == [3, 3] and path[-1].at == (0.0, 0.0)


def test_a_sensor_shorter_than_the_watch_distance_is_said():
    short, _ = guarded([(100.0, 0.0)], [], sensor_range_m=15.0)
    long, steps = guarded([(100.0, 0.0)], [], sensor_range_m=30.0)
    guard = AutoGuard(short, steps)
    assert guard.sensor_short_by_m() == pytest.approx(guard.watch_m() + short.inflation_m - 15.0)
    assert AutoGuard(long, steps).sensor_short_by_m() == 0.0


# -- the guard phases of the flight machine, fed by a scripted vehicle ----------------------------------------

PX4_MISSION_MODE, PX4_OFFBOARD_MODE, PX4_POSCTL = (4 << 16) | (4 << 24), 6 << 16, 3 << 16


PX4, ARDUPILOT = M.MAV_AUTOPILOT_PX4, M.MAV_AUTOPILOT_ARDUPILOTMEGA


class GuardedVehicle(Vehicle):
    """test_flight's scripted vehicle flying its own mission: in its mission's mode (PX4 Mission, ArduPilot AUTO)
    it flies the legs at max_speed to the current item (a DO item run at once), in its offboard mode (OFFBOARD,
    GUIDED) it is at the newest setpoint; it obeys the mode and current-item commands the machine sends."""

    def __init__(self, m: Mission, steps: list[MissionStep], autopilot: int = PX4,
                 options: MachineOptions | None = None):
        super().__init__(autopilot=autopilot, m=m)
        px4 = autopilot == PX4
        self.mission_mode = PX4_MISSION_MODE if px4 else M.COPTER_MODE_AUTO
        self.offboard_mode = PX4_OFFBOARD_MODE if px4 else M.COPTER_MODE_GUIDED
        if not px4:  # ArduPilot's mission starts at seq 1, after home
            steps = [MissionStep(s.seq + 1, s.command, s.point) for s in steps]
        self.steps = steps
        self.machine = FlightMachine(m, options or MachineOptions(), guarded=steps)
        self.out = list(self.machine.start(0.0))
        self.current = 0
        self._obeyed = 0
        self.ignores_modes = False

    def home(self):
        """Home where the mission's is, at the local origin (the vehicle booted at the mission's start)."""
        lat, lon = int(HOME["lat"] * 1e7), int(HOME["lon"] * 1e7)
        self.feed(M.MAVLink_gps_global_origin_message(lat, lon, 488000))
        return self.feed(M.MAVLink_home_position_message(lat, lon, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))

    def to_guarding(self) -> None:
        self.take_off()
        while self.phase is Phase.CLIMBING:
            self.local[2] -= 1.0
            self.position()
            self.scan()
        assert self.phase is Phase.GUARDING

    def obey(self) -> None:
        for c in self.commands()[self._obeyed:]:
            if c.command == M.MAV_CMD_DO_SET_MODE and not self.ignores_modes:
                p1, p2 = int(c.params[1]), int(c.params[2])
                self.mode = p1 << 16 | p2 << 24 if self.autopilot == PX4 else p1
            elif c.command == M.MAV_CMD_DO_SET_MISSION_CURRENT and self.autopilot != PX4:  # PX4: UNSUPPORTED
                self.current = next(k for k, s in enumerate(self.steps) if s.seq == int(c.params[0]))
            elif c.command == M.MAV_CMD_MISSION_START and self.autopilot == PX4 and c.params[0] >= 0:
                self.current = next(k for k, s in enumerate(self.steps) if s.seq == int(c.params[0]))
                if not self.ignores_modes:
                    self.mode = self.mission_mode
        self._obeyed = len(self.commands())

    def step(self) -> None:
        self.obey()
        self.heartbeat(dt=0.0)
        if self.machine.done:
            return
        if self.mode == self.mission_mode and self.current < len(self.steps):
            s = self.steps[self.current]
            if s.point is None:
                self.current += 1
            else:
                x, y = self.mission_xy()
                d = math.dist((x, y), s.point)
                f = min(1.0, self.m.vehicle.max_speed * 0.05 / d) if d else 1.0
                self.local[0] += (s.point[0] - x) * f
                self.local[1] += (s.point[1] - y) * f
                self.velocity = ((s.point[0] - x) * f / 0.05, (s.point[1] - y) * f / 0.05)
                if math.dist(self.mission_xy(), s.point) <= 0.5:
                    self.current += 1
            self.feed(M.MAVLink_mission_current_message(self.steps[min(self.current, len(self.steps) - 1)].seq),
                      dt=0.0)
            self.scan()
            self.position()
        elif self.mode == self.offboard_mode:
            self.fly_step()
        else:
            self.scan()
            self.position()

    def fly_until(self, done, limit: int = 4000) -> None:
        for _ in range(limit):
            if done() or self.machine.done:
                return
            self.step()
        raise AssertionError("the guarded flight did not get there")

    def phases(self) -> list[str]:
        return [p for _, p in self.machine.record.phases]


def box_mission() -> tuple[Mission, list[MissionStep]]:
    return guarded([(80.0, 0.0)], [box(40, -6, 50, 6, "the box")])


def test_a_sensor_that_sees_less_far_than_the_watch_distance_is_warned_of_when_the_guard_starts():
    # on ArduCopter SITL at its default WPNAV_SPEED a guarded flight with a 15 m sensor hit the box (docs/sitl.md)
    for sensor_range_m, warned in ((15.0, True), (30.0, False)):
        m, steps = guarded([(80.0, 0.0)], [box(40, -6, 50, 6, "the box")], sensor_range_m=sensor_range_m)
        v = GuardedVehicle(m, steps, PX4)
        v.machine = FlightMachine(m, MachineOptions(), guarded=v.steps)
        v.out = list(v.machine.start(0.0))
        v.to_guarding()
        said = v.said()
        assert ("WARNING: the sensor's range (15 m) ends" in said) is warned, said
        # the speed named is the one at which the 15 m would do (3.1 m/s: the last test holds the root)
        fast = AutoGuard(m, steps).speed_sensed_in_time_m_s()
        assert (f"keep the autopilot's mission speed (WPNAV_SPEED / MPC_XY_CRUISE) at or below {fast:.1f} m/s"
                in said) is warned
        assert 0 < fast < m.vehicle.max_speed or not warned


def test_an_autopilot_that_flies_its_mission_faster_than_max_speed_is_watched_for_at_its_speed():
    # ArduCopter SITL flies AUTO legs at WPNAV_SPEED, 10 m/s by default, whatever the mission's max_speed says
    m, steps = guarded([(80.0, 0.0)], [box(40, -6, 50, 6, "the box")], sensor_range_m=30.0)
    ours, theirs = AutoGuard(m, steps), AutoGuard(m, steps, auto_speed_m_s=10.0)
    assert ours.cruise_m_s == m.vehicle.max_speed == 5.0 and theirs.cruise_m_s == 10.0
    assert theirs.braking_m() == pytest.approx(4.0 * ours.braking_m())  # v^2 / 2a
    assert AutoGuard(m, steps, auto_speed_m_s=3.0).watch_m() == ours.watch_m()  # a slower one: ours still
    # the 30 m sensor is enough at 5 m/s, not at 10: the guard says so, with the speed it watches for
    v = GuardedVehicle(m, steps, PX4)
    v.machine = FlightMachine(m, MachineOptions(auto_speed_m_s=10.0), guarded=v.steps)
    v.out = list(v.machine.start(0.0))
    v.to_guarding()
    said = v.said()
    assert "the autopilot flies its mission at up to 10 m/s" in said, said
    assert f"within {theirs.watch_m():.1f} m" in said
    assert "WARNING: the sensor's range (30 m) ends" in said and "at 10 m/s" in said
    # and the speed it names is the one whose watch distance the 30 m just covers
    fast = theirs.speed_sensed_in_time_m_s()
    edge = AutoGuard(m, steps, auto_speed_m_s=fast)
    assert edge.watch_m() + m.inflation_m == pytest.approx(m.sensor.range)


@pytest.mark.parametrize("autopilot", [PX4, ARDUPILOT])
def test_the_machine_takes_over_at_a_box_and_hands_back_to_the_mission_then_it_lands_at_its_end(autopilot):
    m, steps = box_mission()
    v = GuardedVehicle(m, steps, autopilot)
    v.machine = FlightMachine(m, MachineOptions(), guarded=v.steps)
    v.out = list(v.machine.start(0.0))
    v.to_guarding()
    assert v.commands()[-1].command == M.MAV_CMD_DO_SET_MODE
    v.obey()
    assert v.mode == v.mission_mode  # the mission's mode asked at the take-off's altitude
    v.fly_until(lambda: v.phase is Phase.AVOIDING)
    assert v.mode == v.offboard_mode and "taking over" in v.said()
    v.fly_until(lambda: v.phase is Phase.GUARDING)
    # the item first, then the mode: ArduPilot's DO_SET_MISSION_CURRENT, then AUTO; PX4 answers that command
    # UNSUPPORTED (measured on SIH), its MISSION_START param1 = seq does both
    hand_back = M.MAV_CMD_MISSION_START if autopilot == PX4 else M.MAV_CMD_DO_SET_MISSION_CURRENT
    set_current = [c for c in v.commands() if c.command == hand_back]
    assert [c.params[0] for c in set_current] == [v.steps[0].seq]  # the waypoint past the box: still ahead
    assert v.commands()[-1].command == (hand_back if autopilot == PX4 else M.MAV_CMD_DO_SET_MODE)
    assert not [c for c in v.commands() if c.command == M.MAV_CMD_DO_SET_MISSION_CURRENT] or autopilot != PX4
    assert v.mode == v.mission_mode and not v.machine.streaming
    n = len(v.setpoints())
    v.fly_until(lambda: v.current >= len(v.steps))
    assert len(v.setpoints()) == n  # nothing streamed while the autopilot flies its mission
    v.land()
    e = v.machine.ending
    assert (e.phase, e.exit_code) == (Phase.FINISHED, ExitCode.OK), e
    assert v.phases()[-6:] == ["guarding", "taking-over", "avoiding", "handing-back", "guarding", "finished"]
    assert not v.machine.record.collisions


def test_a_mission_with_nothing_on_its_legs_is_flown_without_a_takeover():
    v = GuardedVehicle(*guarded([(80.0, 0.0)], [box(40, 4, 50, 14, "beside the leg")]))
    v.to_guarding()
    v.fly_until(lambda: v.current >= len(v.steps))
    v.land()
    assert v.machine.ending.phase is Phase.FINISHED and "taking-over" not in v.phases()
    assert v.setpoints() == [] or all(s.mode == "HOLD" for s in v.setpoints())


def test_a_mode_change_by_someone_else_during_a_takeover_ends_the_guard_at_once():
    v = GuardedVehicle(*box_mission())
    v.to_guarding()
    v.fly_until(lambda: v.phase is Phase.AVOIDING)
    v.step()
    v.mode = PX4_POSCTL  # the pilot takes the sticks
    v.heartbeat()
    e = v.machine.ending
    assert e.phase is Phase.HANDED_OVER and "while avoiding" in e.reason and not v.machine.streaming
    n = len(v.out)
    v.step()
    assert v.out[n:] == []  # the companion sends nothing more


@pytest.mark.parametrize("autopilot", [PX4, ARDUPILOT])
@pytest.mark.parametrize("phase", [Phase.TAKING_OVER, Phase.HANDING_BACK])
def test_a_pilot_mode_that_crosses_the_companions_own_switch_is_the_mode_the_vehicle_ends_in(autopilot, phase):
    # the companion's switch (the takeover's offboard, the hand-back's mission) is sent; the pilot's mode lands
    # first, then the companion's late switch: the vehicle must end in the pilot's mode, not in the companion's
    v = GuardedVehicle(*box_mission(), autopilot)
    v.to_guarding()
    v.fly_until(lambda: v.phase is phase)
    pilot = PX4_POSCTL if autopilot == PX4 else M.COPTER_MODE_LOITER
    v.mode = pilot
    v.heartbeat()
    e = v.machine.ending
    assert e.phase is Phase.HANDED_OVER and not v.machine.streaming, e
    assert "asked again after the companion's own switch" in e.vehicle, e.vehicle
    v.obey()  # the companion's own switch lands now, late, and then what it sent after it
    assert v.mode == pilot


def test_a_lost_link_ends_as_in_fly_saying_what_the_vehicle_was_last_seen_doing():
    v = GuardedVehicle(*box_mission())
    v.to_guarding()
    v.fly_until(lambda: v.phase is Phase.AVOIDING)
    v.event(Tick, 3.5)
    e = v.machine.ending
    assert e.phase is Phase.LINK_LOST and "offboard-loss failsafe" in e.vehicle and not v.machine.streaming
    w = GuardedVehicle(*box_mission())
    w.to_guarding()
    w.step()
    w.event(Tick, 3.5)
    e = w.machine.ending
    assert e.phase is Phase.LINK_LOST and "flying its mission" in e.vehicle and "unguarded" in e.vehicle


def test_ctrl_c_while_guarding_leaves_the_mission_flying_and_sigterm_during_a_takeover_holds_if_still_blocked():
    v = GuardedVehicle(*box_mission())
    v.to_guarding()
    v.step()
    v.event(Interrupt)
    e = v.machine.ending
    assert (e.phase, e.exit_code) == (Phase.INTERRUPTED, ExitCode.INTERRUPTED) and "flying its mission on" in e.vehicle
    w = GuardedVehicle(*box_mission())
    w.to_guarding()
    w.fly_until(lambda: w.phase is Phase.AVOIDING)
    w.event(Interrupt, 0.0, signal.SIGTERM)  # the box still blocks the mission's path: the autopilot's hold
    e = w.machine.ending
    assert e.phase is Phase.INTERRUPTED and "blocks the mission's path" in e.vehicle and w.runs()[-1] is Action.HOLD
    assert (e.exit_code, e.reason) == (ExitCode.TERMINATED, "interrupted (SIGTERM) while guarding")
    assert not [c for c in w.commands() if c.command == M.MAV_CMD_DO_SET_MISSION_CURRENT]


def test_ctrl_c_during_a_takeover_past_the_obstacle_hands_back_to_the_mission():
    v = GuardedVehicle(*box_mission())
    v.to_guarding()
    v.fly_until(lambda: v.phase is Phase.AVOIDING)
    # on round the box until the mission's path from where the vehicle is would be clear (the guard's own test)
    guard, memory = v.machine.guard, v.machine.nav.planner.memory
    v.fly_until(lambda: guard.blocked_ahead(v.mission_xy(), v.velocity, memory) is None)
    assert v.phase is Phase.AVOIDING
    v.event(Interrupt)
    e = v.machine.ending
    assert e.phase is Phase.INTERRUPTED and "handed back to its mission at item 0" in e.vehicle
    assert v.commands()[-1].command == M.MAV_CMD_MISSION_START and v.commands()[-1].params[0] == 0  # PX4's
    assert Action.HOLD not in v.runs()


def test_a_takeover_the_autopilot_refuses_is_a_fault_that_lands():
    v = GuardedVehicle(*box_mission())
    v.to_guarding()
    v.fly_until(lambda: v.phase is Phase.TAKING_OVER)
    v.ignores_modes = True  # the vehicle refuses the switch: it stays in its mission
    v.fly_until(lambda: v.phase is not Phase.TAKING_OVER, limit=200)
    assert v.phase is Phase.LANDING and "timed out waiting for offboard mode for the takeover" in v.said()
    assert v.runs()[-1] is Action.LAND


def test_stale_readings_during_a_takeover_hold_where_the_vehicle_is():
    v = GuardedVehicle(*box_mission())
    v.to_guarding()
    v.fly_until(lambda: v.phase is Phase.AVOIDING)
    for _ in range(3):
        v.fly_step()
    here = v.mission_xy()
    for _ in range(20):  # positions without readings: 1 s
        v.position()
    held = v.setpoints()[-1]
    assert held.mode == "HOLD" and (held.north_m, held.east_m) == pytest.approx(tuple(v.local[:2]), abs=0.3)
    assert "readings stale" in v.said() and math.dist(here, v.mission_xy()) < 1.0
    assert v.phase is Phase.AVOIDING


def test_the_setpoint_rate_of_a_guarded_flight_is_over_its_takeovers_not_the_whole_flight():
    # the companion streams only while it has the vehicle: two takeovers at 20 Hz, 40 s of the mission between
    from companion.flight.drive import Drive

    mission, steps = box_mission()
    m = FlightMachine(mission, MachineOptions(), guarded=steps)
    drive = Drive(m)
    m.phase = Phase.GUARDING
    drive.sent(0, 0, 1.0)  # (nothing is streamed in the mission: were it, it would not count)
    for began in (10.0, 60.0):
        m.phase = Phase.AVOIDING
        m.record.takeovers.append([began, None, 0])
        for k in range(101):  # 5 s at 20 Hz
            drive.sent(0, 0, began + k * 0.05)
        m.phase = Phase.GUARDING
    s = drive.sends
    assert s.count == 202 and s.streams == 2
    assert s.rate_hz == pytest.approx(20.0) and s.max_gap_s == pytest.approx(0.05)
    # one stream (offboard) is counted as before: over its span
    from companion.flight.report import SendStats

    assert SendStats.of([0.0, 0.5, 1.0]).rate_hz == pytest.approx(2.0)


# -- `companion guard`: watching only, the mission someone else's -----------------------------------------------

NEVER_SENT = (M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_MISSION_START, M.MAV_CMD_NAV_TAKEOFF)


def watching(mission: tuple[Mission, list[MissionStep]], wait_s: float = 60.0) -> GuardedVehicle:
    return GuardedVehicle(*mission, options=MachineOptions(watch_only=True, mission_wait_s=wait_s))


def positioned(v: GuardedVehicle) -> None:
    v.connect()
    v.home()
    v.position()
    v.scan()


def sent_nothing_of_its_own(v: GuardedVehicle) -> bool:
    return not [c for c in v.commands() if c.command in NEVER_SENT] and v.runs() == [Action.CONNECT]


def test_a_vehicle_found_flying_its_mission_is_guarded_from_there_never_armed_nor_started():
    v = watching(box_mission())
    v.armed, v.mode, v.local = True, v.mission_mode, [0.0, 0.0, -10.0]  # someone else's mission, 10 m up
    positioned(v)
    assert v.phase is Phase.GUARDING and sent_nothing_of_its_own(v)
    assert v.phases()[-3:] == ["wait-readings", "wait-mission", "guarding"]
    v.position()
    assert v.machine.altitude_m == pytest.approx(10.0)  # heights from its home, where it armed
    v.fly_until(lambda: v.phase is Phase.AVOIDING)  # the same guard as `fly --guard`'s: the box taken over
    v.fly_until(lambda: v.phase is Phase.GUARDING)
    # handed back at the item it left (PX4: MISSION_START param1 = seq, the item and the mode in one command)
    assert [c.params[0] for c in v.commands() if c.command == M.MAV_CMD_MISSION_START] == [0]
    v.fly_until(lambda: v.current >= len(v.steps))
    v.land()
    e = v.machine.ending
    assert (e.phase, e.exit_code) == (Phase.FINISHED, ExitCode.OK) and not v.machine.record.collisions
    assert Action.ARM not in v.runs() and Action.TAKEOFF not in v.runs()


def test_a_mission_started_while_the_guard_waits_is_guarded_and_one_never_started_fails_saying_what_to_do():
    v = watching(box_mission(), wait_s=20.0)
    positioned(v)
    assert v.phase is Phase.WAIT_MISSION and "waiting for the vehicle to fly its mission" in v.said()
    for _ in range(20):  # 10 s on the ground, disarmed in Hold: the guard waits, sending nothing of its own
        v.heartbeat(dt=0.5)
    assert v.phase is Phase.WAIT_MISSION
    v.armed, v.mode = True, v.mission_mode  # the ground station starts it
    v.heartbeat()
    assert v.phase is Phase.GUARDING and sent_nothing_of_its_own(v)
    w = watching(box_mission(), wait_s=20.0)
    positioned(w)
    for _ in range(50):
        w.heartbeat(dt=0.5)
    e = w.machine.ending
    assert (e.phase, e.exit_code) == (Phase.FAILED, ExitCode.FAILED), e
    assert "did not fly its mission within 20 s (it is disarmed in LOITER)" in e.reason
    assert "start it from the ground station (arm, then Mission mode)" in e.reason
    assert e.vehicle == "as it was, disarmed in LOITER: the companion sent it nothing" and sent_nothing_of_its_own(w)


def test_ctrl_c_or_a_lost_link_while_the_guard_waits_leave_the_vehicle_as_it_was():
    v = watching(box_mission())
    positioned(v)
    v.event(Interrupt)
    e = v.machine.ending
    assert (e.phase, e.exit_code) == (Phase.INTERRUPTED, ExitCode.INTERRUPTED)
    assert "before the vehicle flew its mission" in e.reason and "the companion sent it nothing" in e.vehicle
    w = watching(box_mission())
    w.armed = True
    positioned(w)
    w.event(Tick, 3.5)
    e = w.machine.ending
    assert e.phase is Phase.LINK_LOST and "not yet guarded: the companion sent it nothing" in e.vehicle


def test_a_mission_that_ends_holding_at_its_last_item_finishes_the_guard():
    v = watching(guarded([(80.0, 0.0)], [box(40, 4, 50, 14, "beside the leg")]))
    v.armed, v.mode, v.local = True, v.mission_mode, [0.0, 0.0, -10.0]
    positioned(v)
    v.fly_until(lambda: v.current >= len(v.steps))
    v.step()
    assert v.phase is Phase.GUARDING  # arrived, not yet said so
    v.feed(M.MAVLink_mission_item_reached_message(v.steps[-1].seq))
    v.step()
    assert v.phase is Phase.GUARDING  # still moving: the autopilot has not settled into its hold
    v.velocity = (0.0, 0.0)
    v.step()
    e = v.machine.ending
    assert (e.phase, e.exit_code) == (Phase.FINISHED, ExitCode.OK), e
    assert e.vehicle == "holding at its mission's last item in MISSION (the autopilot's own hold)"
    assert v.machine.record.waypoints_reached == 1 and sent_nothing_of_its_own(v)


def test_the_report_gives_each_takeover_where_why_how_long_its_cells_and_where_and_to_which_item_it_handed_back():
    from companion.flight.report import SendStats, build_report, takeover_lines

    v = watching(box_mission())
    v.armed, v.mode, v.local = True, v.mission_mode, [0.0, 0.0, -10.0]
    positioned(v)
    v.fly_until(lambda: v.phase is Phase.AVOIDING)
    v.fly_until(lambda: v.phase is Phase.GUARDING)
    v.fly_until(lambda: v.current >= len(v.steps))
    v.land()
    r = build_report(v.machine, SendStats(), connect="test", speedup=1.0)
    (k,) = r.guard.takeovers
    face = 40.0 - v.m.inflation_m  # where the leg meets the box's inflation, as the sensor found the box (cells)
    assert k.at[0] == pytest.approx(face, abs=2 * v.machine.nav.planner.memory.cell_size)
    assert k.blocked_by.startswith("an obstacle sensed at (")
    assert k.began_at[0] < k.at[0] and k.began_at[0] == pytest.approx(k.at[0] - k.blocked_ahead_m, abs=0.5)
    assert k.duration_s > 0 and k.cells_expanded > 0
    assert k.handed_back_to == 0 and k.handed_back_at[0] > 50.0 + v.m.inflation_m  # past the box, to the waypoint
    assert r.guard.under_companion_s == pytest.approx(k.duration_s) and r.guard.in_mission_s > 0
    (line,) = takeover_lines(r.guard)
    assert f"taken over at ({k.began_at[0]:.1f}, {k.began_at[1]:.1f}) for {k.duration_s:.1f} s" in line
    assert f"({k.cells_expanded} cells expanded), handed back at ({k.handed_back_at[0]:.1f}" in line
    assert line.endswith("to item 0")


def test_a_vehicle_that_disarms_on_the_ground_in_its_mission_mode_before_taking_off_did_not_fly_it():
    # ArduPilot in AUTO on the ground without MISSION_START disarms after a while: no mission's end
    v = watching(box_mission())
    v.armed, v.mode = True, v.mission_mode
    positioned(v)
    assert v.phase is Phase.GUARDING
    v.position()
    v.armed = False
    v.heartbeat()
    e = v.machine.ending
    assert (e.phase, e.exit_code) == (Phase.FAILED, ExitCode.FAILED), e
    assert "before it took off: its mission was not flown" in e.reason and e.vehicle == "on the ground, disarmed"
    assert Action.LAND not in v.runs() and sent_nothing_of_its_own(v)


def test_the_summary_says_over_what_time_a_guarded_flights_setpoints_were_counted():
    from companion.flight.report import GuardReport, Takeover, setpoints_text

    def report(guard):
        return SimpleNamespace(setpoint_rate_hz=30.24, max_setpoint_gap_s=0.265, guard=guard)

    took = Takeover(t_s=15.0, began_at=(29.3, 0.0), at=(42.1, 0.0), blocked_by="a sensed obstacle",
                    blocked_ahead_m=12.8, rejoin=(46.7, 0.0), duration_s=28.7, cells_expanded=7834, handed_back_to=1,
                    handed_back_at=(48.4, 46.2))
    guarded = GuardReport(takeovers=[took], items_reached=[0, 1, 2], in_mission_s=43.6, under_companion_s=28.7)
    assert setpoints_text(report(guarded)) == ("setpoints 30.2 Hz over the 28.7 s under the companion (its takeovers; "
                                               "max gap 0.265 s)")
    assert setpoints_text(report(guarded.model_copy(update={"takeovers": [], "under_companion_s": 0.0}))) == (
        "setpoints: none (the autopilot flew the whole mission itself)")
    assert setpoints_text(report(None)) == "setpoints 30.2 Hz (max gap 0.265 s)"  # offboard, as before


def test_an_ardupilot_guard_flight_asks_for_mission_current_which_arducopter_streams_only_when_asked():
    # without it real ArduCopter SITL sent MISSION_CURRENT only in answer to a set-current: the guard took the
    # vehicle to fly to the take-off (seq 1), handed back there and took over again every 7 s (docs/sitl.md)
    from companion.flight.requests import StreamRequests

    asked = [int(c.params[0]) for c in StreamRequests().start(0.0, guarded=True)]
    assert M.MAVLINK_MSG_ID_MISSION_CURRENT in asked and M.MAVLINK_MSG_ID_LOCAL_POSITION_NED in asked
    assert M.MAVLINK_MSG_ID_MISSION_CURRENT not in [int(c.params[0]) for c in StreamRequests().start(0.0)]
    v = GuardedVehicle(*box_mission(), autopilot=ARDUPILOT)
    v.to_guarding()
    intervals = [int(c.params[0]) for c in v.commands() if c.command == M.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert M.MAVLINK_MSG_ID_MISSION_CURRENT in intervals
