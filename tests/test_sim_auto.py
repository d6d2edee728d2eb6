"""The built-in sim flies its held mission in AUTO (ArduPilot) / Mission (PX4), as each flavour does
(sim/auto_mission.py through sim/autopilot.py): socket-free on the autopilot core in vehicle time, then once over
loopback UDP with pymavlink's mavwp. The control comes first: AUTO does no avoidance, so a leg through an obstacle
collides."""

from __future__ import annotations

import asyncio
import math
import os

import pytest

os.environ["MAVLINK20"] = "1"  # mavwp builds MAVLink 2 MISSION_ITEMs (with mission_type)
from pymavlink import mavutil, mavwp  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from companion.sim.auto_mission import AutoMission, AutoPolicy  # noqa: E402
from companion.sim.autopilot import Autopilot  # noqa: E402
from companion.sim.mission_store import StoredItem  # noqa: E402
from companion.sim.shell import SimShell  # noqa: E402
from companion.world import geodesy  # noqa: E402
from companion.world.load import load_mission  # noqa: E402
from companion.world.mission import parse_mission  # noqa: E402
from tests.conftest import MISSIONS, free_port  # noqa: E402

GCS = (255, 190)
FLAVOURS = ["px4", "ardupilot"]
NAN = math.nan
ALT = 10.0
WP, TAKEOFF, LAND, RTL, LOITER_TIME, LOITER_UNLIM, DELAY = 16, 22, 21, 20, 19, 17, 93
JUMP, SPEED, CAMERA = 177, 178, 2000  # DO_JUMP, DO_CHANGE_SPEED, IMAGE_START_CAPTURE (a DO item the sim passes over)


def world(obstacles: list | None = None):
    """200 m square, the vehicle spawned at its centre (mission frame x north, y east; local = world - 100)."""
    return parse_mission({"name": "auto", "start": [100, 100], "waypoints": [[150, 100]], "altitude": ALT,
                          "vehicle": {"max_speed": 5.0},
                          "world": {"bounds": [[0, 0], [200, 200]], "obstacles": obstacles or []}})


def src(msg, ids=GCS):
    msg._header = M.MAVLink_header(msg.id, srcSystem=ids[0], srcComponent=ids[1])
    return msg


def cmd(ap: Autopilot, command: int, *p: float) -> int:
    p = list(p) + [0.0] * (7 - len(p))
    out = ap.handle(src(M.MAVLink_command_long_message(1, 1, command, 0, *p)))
    (result,) = [m.result for m in out if m.get_type() == "COMMAND_ACK"]
    return result


def item(command: int, north: float = 0.0, east: float = 0.0, alt: float = ALT, p1: float = 0.0, p2: float = 0.0):
    """An item at a local point (m from home); frame 3 (relative altitude) for positional items, else 2."""
    return (command, north, east, alt, p1, p2)


def upload(ap: Autopilot, items: list[tuple]) -> None:
    """Through the mission protocol, as a ground station does (ArduPilot: a dummy home row 0 first)."""
    ref = geodesy.Reference(ap.home[0], ap.home[1])
    rows = ([item(WP, alt=0.0)] if ap.flavour.name == "ardupilot" else []) + items
    ap.handle(src(M.MAVLink_mission_count_message(1, 1, len(rows), 0)))
    out = []
    for seq, (command, north, east, alt, p1, p2) in enumerate(rows):
        lat, lon = ref.reproject(north, east)
        positional = command in (WP, TAKEOFF, LAND, LOITER_TIME, LOITER_UNLIM)
        frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if positional else M.MAV_FRAME_MISSION
        x, y = (round(lat * 1e7), round(lon * 1e7)) if positional else (0, 0)
        out = ap.handle(src(M.MAVLink_mission_item_int_message(1, 1, seq, frame, command, 0, 1, p1, p2, 0.0,
                                                               NAN if command in (WP, TAKEOFF, LAND) else 0.0, x, y,
                                                               alt if positional else 0.0, 0)))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_ACCEPTED]


def seq_of(ap: Autopilot, k: int) -> int:
    """The seq of the k-th item uploaded (ArduPilot's first item is 1: seq 0 is home)."""
    return k + (ap.flavour.name == "ardupilot")


def start(ap: Autopilot) -> None:
    """Each flavour's way into its mission from the ground. PX4: Mission mode, then arm (it takes off into it).
    ArduPilot: arm (not in AUTO, which refuses it), AUTO, then MISSION_START (its motors wait for auto_armed)."""
    ap.step(ap.t_s + 0.1)
    if ap.flavour.name == "px4":
        assert cmd(ap, M.MAV_CMD_DO_SET_MODE, 1, 4, 4) == M.MAV_RESULT_ACCEPTED and ap.mode == "mission"
        assert cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    else:
        assert cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert cmd(ap, M.MAV_CMD_DO_SET_MODE, 1, 3) == M.MAV_RESULT_ACCEPTED
        ap.step(ap.t_s + 2.0)
        assert ap.vehicle.on_ground  # AUTO entered on the ground: nothing moves before MISSION_START
        assert cmd(ap, M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED
    assert ap.phase == "auto" and ap.mode == ap.flavour.mission_mode


class Log:
    """What the autopilot sent and did, step by step in vehicle time (as the shell pumps it, 20 Hz)."""

    def __init__(self, ap: Autopilot) -> None:
        self.ap, self.reached, self.current, self.texts, self.states = ap, [], [], [], []
        self.track: list[tuple[float, float, float, float]] = []  # t, north, east, altitude

    def fly(self, until_s: float, stop=None) -> Log:
        ap = self.ap
        while ap.t_s < until_s - 1e-9:
            for m in ap.step(ap.t_s + 0.05):
                if m.get_type() == "MISSION_ITEM_REACHED":
                    self.reached.append((round(ap.t_s, 3), m.seq))
                elif m.get_type() == "MISSION_CURRENT":
                    if not self.current or self.current[-1] != m.seq:
                        self.current.append(m.seq)
                    if not self.states or self.states[-1] != m.mission_state:
                        self.states.append(m.mission_state)
                elif m.get_type() == "STATUSTEXT":
                    self.texts.append(m.text)
            v = ap.vehicle
            self.track.append((ap.t_s, v.north_m, v.east_m, v.altitude_m))
            if stop is not None and stop(self):
                break
        return self

    @property
    def seqs(self) -> list[int]:
        return [s for _, s in self.reached]

    def when(self, seq: int) -> float:
        return next(t for t, s in self.reached if s == seq)

    def first_within(self, north: float, east: float, radius_m: float) -> float:
        return next(t for t, n, e, _ in self.track if math.hypot(n - north, e - east) <= radius_m)


def autopilot(flavour: str, obstacles: list | None = None, **params: float) -> Autopilot:
    return Autopilot(world(obstacles), flavour, arm_delay_s=0.0, params=params or None)


# ---- the executor alone ------------------------------------------------------------------------------------------

class Point:
    """A vehicle that is wherever the test puts it (local NED about home)."""

    def __init__(self, north_m: float = 0.0, east_m: float = 0.0, down_m: float = -ALT) -> None:
        self.north_m, self.east_m, self.down_m = north_m, east_m, down_m

    @property
    def on_ground(self) -> bool:
        return self.down_m >= 0.0


def test_the_executor_targets_each_item_and_reports_it_reached_once_however_often_it_is_stepped() -> None:
    home = (47.397742, 8.545594, 488.0)
    ref = geodesy.Reference(home[0], home[1])
    points = [(30.0, 0.0, 10.0), (30.0, 40.0, 15.0), (-20.0, 10.0, 25.0)]
    items = []
    for north, east, alt in points:
        lat, lon = ref.reproject(north, east)
        items.append(StoredItem(M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, WP, 1, (0.0, 0.0, 0.0, NAN),
                                round(lat * 1e7), round(lon * 1e7), alt))
    items[2] = StoredItem(M.MAV_FRAME_GLOBAL_INT, WP, 1, (0.0, 0.0, 0.0, NAN), items[2].x, items[2].y,
                          home[2] + 25.0)  # AMSL: the same 25 m above home
    run = AutoMission(items, AutoPolicy(first_seq=0, acceptance_m=2.0, item_radius=True, vertical_acceptance_m=0.8,
                                        cruise_m_s=5.0, land_speed_m_s=0.7), home)
    vehicle, reached, t = Point(), [], 0.0
    run.enter(t, vehicle)
    for k, (north, east, alt) in enumerate(points):
        step = run.step(t, vehicle)
        assert step.current_seq == k and step.max_speed_m_s == 5.0
        assert step.position_ned == pytest.approx((north, east, -alt), abs=0.01)  # 1e-7 degrees is ~1 cm
        vehicle.north_m, vehicle.east_m, vehicle.down_m = step.position_ned  # it got there
        for _ in range(5):
            t += 0.1
            reached += run.step(t, vehicle).reached
    assert reached == [0, 1, 2] and run.finished


def test_a_take_off_without_a_position_climbs_where_the_vehicle_is() -> None:
    takeoff = StoredItem(M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, TAKEOFF, 1, (0.0, 0.0, 0.0, NAN), 0, 0, 12.0)
    policy = AutoPolicy(first_seq=0, acceptance_m=2.0, item_radius=True, vertical_acceptance_m=0.8, cruise_m_s=5.0,
                        land_speed_m_s=0.7, takeoff_min_alt_m=2.5)
    run = AutoMission([takeoff], policy, (47.397742, 8.545594, 488.0))
    vehicle = Point(3.0, -4.0, 0.0)
    run.enter(0.0, vehicle)
    step = run.step(0.0, vehicle)
    assert step.position_ned == (3.0, -4.0, -12.0) and step.climbing  # a null lat/lon (0/0 on the wire) is here
    vehicle.down_m = -11.5  # within NAV_MC_ALT_RAD of it: reached, and then there is nothing to fly to
    assert run.step(1.0, vehicle).reached == (0,) and run.finished


# ---- the control: AUTO does no avoidance ----------------------------------------------------------------------

@pytest.mark.parametrize("flavour", FLAVOURS)
def test_an_auto_flight_whose_leg_crosses_an_obstacle_collides_with_it(flavour: str) -> None:
    ap = autopilot(flavour, [{"type": "box", "min": [118, 95], "max": [124, 105], "name": "shed"}])
    upload(ap, [item(TAKEOFF), item(WP, 40, 0), item(LAND, 40, 0)])  # the leg runs north through the shed
    start(ap)
    log = Log(ap).fly(60.0, stop=lambda log: bool(log.ap.truth.collisions))
    (hit,) = ap.truth.collisions
    assert hit.obstacle == "shed" and 17.0 <= hit.north_m <= 19.0 and abs(hit.east_m) < 1.0
    assert hit.speed_m_s > 2.0  # flying the leg at the mission's speed, not creeping
    assert ap.phase == "disarmed" and seq_of(ap, 1) not in log.seqs  # the waypoint past it is never reached


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_the_shipped_long_wall_mission_flown_in_auto_flies_into_its_wall(flavour: str) -> None:
    mission = load_mission(MISSIONS / "long-wall.json")
    ap = Autopilot(mission, flavour, arm_delay_s=0.0)
    (goal,) = [(x - mission.start[0], y - mission.start[1]) for x, y in mission.waypoints]  # local: from the start
    upload(ap, [item(TAKEOFF, alt=mission.altitude), item(WP, *goal, alt=mission.altitude),
                item(LAND, *goal, alt=0.0)])
    start(ap)
    Log(ap).fly(90.0, stop=lambda log: bool(log.ap.truth.collisions))
    (hit,) = ap.truth.collisions
    assert hit.obstacle == "long wall" and 52.0 < hit.x_m < 54.0 and hit.y_m == pytest.approx(50.0, abs=0.5)


# ---- items flown in order ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("flavour", FLAVOURS)
def test_a_mission_is_flown_item_by_item_and_each_is_reported_reached_once_in_order(flavour: str) -> None:
    ap = autopilot(flavour)
    upload(ap, [item(TAKEOFF), item(WP, 30, 0), item(WP, 30, 30), item(WP, 0, 30), item(LAND, 0, 30)])
    start(ap)
    log = Log(ap).fly(120.0, stop=lambda log: log.ap.phase == "disarmed")
    assert log.seqs == [seq_of(ap, k) for k in range(5)]
    # MISSION_CURRENT follows the items; disarmed after the finished mission, both go back to the first item
    # (ArduPilot on every disarm, AP_Arming_Copter::disarm; PX4 once finished, MissionBase::checkMissionRestart)
    assert log.current == [seq_of(ap, k) for k in range(5)] + [seq_of(ap, 0)]
    assert log.states == [M.MISSION_STATE_ACTIVE, M.MISSION_STATE_COMPLETE, M.MISSION_STATE_NOT_STARTED]
    times = [t for t, _ in log.reached]
    assert times == sorted(times) and times[1] - times[0] > 4.0  # 30 m at 5 m/s takes time: no teleport
    assert ap.phase == "disarmed" and ap.vehicle.on_ground  # landed at the last item and disarmed itself
    assert math.hypot(ap.vehicle.north_m - 0, ap.vehicle.east_m - 30) < 1.0
    peak = max(math.hypot(n1 - n0, e1 - e0) / (t1 - t0)
               for (t0, n0, e0, _), (t1, n1, e1, _) in zip(log.track, log.track[1:], strict=False))
    assert 4.0 < peak < 5.5  # the legs at the mission speed (vehicle.max_speed 5 m/s)
    assert ap.truth.collisions == []


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_a_mission_is_refused_without_one_and_arducopter_will_not_start_auto_without_a_take_off(flavour) -> None:
    ap = autopilot(flavour)
    ap.step(0.1)
    mode = (1, 4, 4) if flavour == "px4" else (1, 3)
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, *mode) == M.MAV_RESULT_DENIED
    assert cmd(ap, M.MAV_CMD_MISSION_START, 0, 0) != M.MAV_RESULT_ACCEPTED
    assert ap.phase == "disarmed" and ap.mode != ap.flavour.mission_mode
    if flavour == "ardupilot":
        upload(ap, [item(WP, 30, 0)])
        assert cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        out = ap.handle(src(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)))
        assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_DENIED]
        assert "Auto: Missing Takeoff Cmd" in [m.text for m in out if m.get_type() == "STATUSTEXT"]
        assert ap.phase == "armed"


def test_arducopter_armed_in_auto_on_the_ground_waits_for_mission_start_then_disarms_after_disarm_delay() -> None:
    ap = autopilot("ardupilot")
    upload(ap, [item(TAKEOFF), item(WP, 30, 0)])
    ap.step(0.1)
    assert cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, 1, 3) == M.MAV_RESULT_ACCEPTED and ap.phase == "auto"
    log = Log(ap).fly(9.5)
    assert ap.phase == "auto" and ap.vehicle.on_ground and log.seqs == []  # no take-off without MISSION_START
    log.fly(11.0)
    assert ap.phase == "disarmed" and "Disarming: no takeoff after arming" in log.texts  # DISARM_DELAY 10 s


# ---- acceptance radius and hold ---------------------------------------------------------------------------------

@pytest.mark.parametrize(("flavour", "param2", "params", "radius"), [
    ("px4", 0.0, {}, 2.0),  # NAV_ACC_RAD, PX4's multicopter default
    ("px4", 8.0, {}, 8.0),  # the waypoint's own param2
    ("ardupilot", 8.0, {}, 2.0),  # ArduPilot drops param2: WPNAV_RADIUS
    ("ardupilot", 0.0, {"WPNAV_RADIUS": 600}, 6.0),
])
def test_a_waypoint_is_reached_at_its_acceptance_radius(flavour, param2, params, radius) -> None:
    ap = autopilot(flavour, **params)
    upload(ap, [item(TAKEOFF), item(WP, 40, 0, p2=param2), item(WP, 40, 40)])
    start(ap)
    log = Log(ap).fly(60.0, stop=lambda log: seq_of(ap, 1) in log.seqs)
    t = log.when(seq_of(ap, 1))
    at = next((n, e) for tt, n, e, _ in log.track if tt >= t)
    distance = math.hypot(at[0] - 40, at[1])
    assert radius - 0.6 < distance <= radius + 0.05  # reached as it entered the radius, not on top of the point


@pytest.mark.parametrize(("flavour", "hold_s", "held_s"), [("px4", 4.5, 4.5), ("ardupilot", 4.5, 4.0)])
def test_a_waypoint_hold_and_a_loiter_time_keep_the_vehicle_there_before_it_is_reached(flavour, hold_s,
                                                                                       held_s) -> None:
    ap = autopilot(flavour)
    upload(ap, [item(TAKEOFF), item(WP, 30, 0, p1=hold_s), item(LOITER_TIME, 30, 30, p1=hold_s),
                item(WP, 0, 0)])
    start(ap)
    log = Log(ap).fly(120.0, stop=lambda log: seq_of(ap, 3) in log.seqs)
    radius = ap.flavour.auto_policy(ap.params).acceptance_m
    for k, (north, east) in ((1, (30, 0)), (2, (30, 30))):
        waited = log.when(seq_of(ap, k)) - log.first_within(north, east, radius)
        assert waited == pytest.approx(held_s, abs=0.1)  # ArduPilot keeps whole seconds
        during = [math.hypot(n - north, e - east) for t, n, e, _ in log.track
                  if log.first_within(north, east, radius) + 1.5 <= t <= log.when(seq_of(ap, k))]
        assert during and max(during) < radius  # it stays there


# ---- DO items, loiters, delays ------------------------------------------------------------------------------------

@pytest.mark.parametrize("flavour", FLAVOURS)
def test_a_jump_is_taken_its_repeat_count_of_times(flavour: str) -> None:
    ap = autopilot(flavour)
    a, b, jump, c = (seq_of(ap, k) for k in (1, 2, 3, 4))
    upload(ap, [item(TAKEOFF), item(WP, 20, 0), item(WP, 20, 20), item(JUMP, p1=a, p2=2), item(WP, 0, 20)])
    start(ap)
    log = Log(ap).fly(240.0, stop=lambda log: c in log.seqs)
    assert log.seqs[1:] == [a, b, a, b, a, b, c]  # the loop flown three times: the jump taken twice
    assert jump not in log.seqs  # neither reports a jump reached


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_change_speed_a_delay_and_a_do_item_it_does_not_model(flavour: str) -> None:
    ap = autopilot(flavour)
    upload(ap, [item(TAKEOFF), item(SPEED, p1=1, p2=2.0), item(CAMERA), item(WP, 30, 0), item(DELAY, p1=3),
                item(WP, 30, 20)])
    start(ap)
    log = Log(ap).fly(120.0, stop=lambda log: seq_of(ap, 5) in log.seqs)
    speed, camera, delay = seq_of(ap, 1), seq_of(ap, 2), seq_of(ap, 4)
    want = [seq_of(ap, k) for k in range(6)]
    if flavour == "ardupilot":
        want.remove(camera)  # AP_Mission finishes a camera item itself: no MISSION_ITEM_REACHED
    assert log.seqs == want
    leg = [math.hypot(n1 - n0, e1 - e0) / (t1 - t0) for (t0, n0, e0, _), (t1, n1, e1, _)
           in zip(log.track, log.track[1:], strict=False) if log.when(speed) + 3 < t1 < log.when(seq_of(ap, 3))]
    assert leg and max(leg) < 2.3  # DO_CHANGE_SPEED's 2 m/s, not the 5 m/s cruise
    assert log.when(delay) - log.when(seq_of(ap, 3)) == pytest.approx(3.0, abs=0.1)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_an_unlimited_loiter_holds_until_the_current_item_is_moved_past_it(flavour: str) -> None:
    ap = autopilot(flavour)
    upload(ap, [item(TAKEOFF), item(LOITER_UNLIM, 20, 0), item(WP, 20, 20)])
    start(ap)
    log = Log(ap).fly(60.0)
    assert log.seqs == [seq_of(ap, 0)] and math.hypot(ap.vehicle.north_m - 20, ap.vehicle.east_m) < 1.0
    set_current(ap, seq_of(ap, 2))
    log.fly(90.0, stop=lambda log: seq_of(ap, 2) in log.seqs)
    assert log.seqs == [seq_of(ap, 0), seq_of(ap, 2)]


# ---- set current, mode changes and resume ----------------------------------------------------------------------------

def set_current(ap, seq: int) -> None:
    """The item to fly next, as a ground station sets it: MISSION_SET_CURRENT on PX4 (it has no
    DO_SET_MISSION_CURRENT), MAV_CMD_DO_SET_MISSION_CURRENT on ArduPilot."""
    if ap.flavour.name == "px4":
        out = ap.handle(src(M.MAVLink_mission_set_current_message(1, 1, seq)))
        assert [m.seq for m in out if m.get_type() == "MISSION_CURRENT"] == [seq]
    else:
        assert cmd(ap, M.MAV_CMD_DO_SET_MISSION_CURRENT, seq, 0) == M.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize("how", ["MISSION_SET_CURRENT", "DO_SET_MISSION_CURRENT"])
@pytest.mark.parametrize("flavour", FLAVOURS)
def test_set_current_in_flight_turns_the_vehicle_for_that_item_at_once(flavour: str, how: str) -> None:
    ap = autopilot(flavour)
    upload(ap, [item(TAKEOFF), item(WP, 40, 0), item(WP, 40, 40), item(WP, -30, 0)])
    start(ap)
    log = Log(ap).fly(60.0, stop=lambda log: log.ap.vehicle.north_m > 15.0)  # on the leg to item 1
    target = seq_of(ap, 3)
    if how == "MISSION_SET_CURRENT":
        out = ap.handle(src(M.MAVLink_mission_set_current_message(1, 1, target)))
        assert [m.seq for m in out if m.get_type() == "MISSION_CURRENT"] == [target]
    elif flavour == "px4":  # no module of PX4 handles the command (752ecd3): UNSUPPORTED, the item stays
        assert cmd(ap, M.MAV_CMD_DO_SET_MISSION_CURRENT, target, 0) == M.MAV_RESULT_UNSUPPORTED
        assert cmd(ap, M.MAV_CMD_MISSION_START, target, 0) == M.MAV_RESULT_ACCEPTED  # what PX4 takes instead
    else:
        assert cmd(ap, M.MAV_CMD_DO_SET_MISSION_CURRENT, target, 0) == M.MAV_RESULT_ACCEPTED
    log.fly(120.0, stop=lambda log: target in log.seqs)
    assert log.seqs == [seq_of(ap, 0), target]  # items 1 and 2 skipped
    assert max(n for _, n, _, _ in log.track) < 25.0  # it turned back well short of item 1


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_set_current_out_of_range_is_refused_and_changes_nothing(flavour: str) -> None:
    ap = autopilot(flavour)
    upload(ap, [item(TAKEOFF), item(WP, 40, 0)])
    start(ap)
    Log(ap).fly(ap.t_s + 3.0)
    before = ap.auto.seq
    result = cmd(ap, M.MAV_CMD_DO_SET_MISSION_CURRENT if flavour == "ardupilot" else M.MAV_CMD_MISSION_START, 7, 0)
    assert result == M.MAV_RESULT_DENIED
    assert ap.auto.seq == before and ap.phase == "auto"


@pytest.mark.parametrize(("flavour", "restart"), [("px4", 0), ("ardupilot", 0), ("ardupilot", 1)])
def test_a_mode_change_away_and_back_resumes_as_the_flavour_does(flavour: str, restart: int) -> None:
    ap = autopilot(flavour, **({"MIS_RESTART": restart} if flavour == "ardupilot" else {}))
    upload(ap, [item(TAKEOFF), item(WP, 30, 0), item(WP, 30, 30), item(WP, 0, 30)])
    start(ap)
    log = Log(ap).fly(90.0, stop=lambda log: log.ap.vehicle.east_m > 12.0)  # on the leg to item 2
    hold, auto = ((1, 4, 3), (1, 4, 4)) if flavour == "px4" else ((1, 5), (1, 3))
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, *hold) == M.MAV_RESULT_ACCEPTED and ap.phase == "hold"
    log.fly(ap.t_s + 5.0)
    assert log.states[-2:] == [M.MISSION_STATE_ACTIVE, M.MISSION_STATE_PAUSED]
    paused = (ap.vehicle.north_m, ap.vehicle.east_m)
    assert math.hypot(paused[0] - 30, paused[1] - 12) < 6.0  # held near where it was, not flying on
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, *auto) == M.MAV_RESULT_ACCEPTED and ap.phase == "auto"
    log.fly(ap.t_s + 60.0, stop=lambda log: seq_of(ap, 3) in log.seqs)
    first, second, third = seq_of(ap, 1), seq_of(ap, 2), seq_of(ap, 3)
    if restart:  # MIS_RESTART 1: from item 1 again (its take-off, then the first waypoint, again)
        assert log.seqs == [seq_of(ap, 0), first, seq_of(ap, 0), first, second, third]
    else:  # resumed at the item it was flying: the leg from where it held
        assert log.seqs == [seq_of(ap, 0), first, second, third]


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_the_rtl_item_returns_home_and_lands_as_each_flavour_does(flavour: str) -> None:
    ap = autopilot(flavour)
    upload(ap, [item(TAKEOFF), item(WP, 30, 10), item(RTL)])
    start(ap)
    log = Log(ap).fly(150.0, stop=lambda log: log.ap.phase == "disarmed")
    assert ap.phase == "disarmed" and math.hypot(ap.vehicle.north_m, ap.vehicle.east_m) < 1.0
    if flavour == "px4":  # Return mode takes over from Mission: the RTL item is not reported reached
        assert log.seqs == [0, 1] and any(c.mode == "rtl" for c in ap.truth.mode_changes)
    else:  # RTL inside AUTO, reached once landed
        assert log.seqs == [1, 2, 3] and all(c.mode == "auto" for c in ap.truth.mode_changes[-3:])


# ---- over the wire ------------------------------------------------------------------------------------------------

def recv(m, kinds, timeout=10.0):
    msg = m.recv_match(type=kinds, blocking=True, timeout=timeout)
    assert msg is not None, f"no {kinds} within {timeout} s"
    return msg


@pytest.mark.flight
@pytest.mark.parametrize("flavour", FLAVOURS)
async def test_pymavlink_uploads_with_mavwp_starts_the_mission_and_sees_every_item_reached(flavour: str) -> None:
    """mavwp uploads, then each flavour's own start: PX4 Mission mode and arm; ArduPilot arm, AUTO, MISSION_START.
    MISSION_ITEM_REACHED arrives for every item in order; PX4 lands and disarms, ArduPilot lands and disarms."""
    port = free_port()
    sim = await SimShell.start(world(), flavour, out=[f"udpout:127.0.0.1:{port}"], speedup=10.0, arm_delay_s=0.0)

    def side() -> list[int]:
        m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                       dialect="ardupilotmega")
        assert m.wait_heartbeat(timeout=10) is not None
        ref = geodesy.Reference(sim.autopilot.home[0], sim.autopilot.home[1])
        loader = mavwp.MAVWPLoader(m.target_system, m.target_component)
        rows = [(WP, 0, 0, 0.0)] if flavour == "ardupilot" else []  # ArduPilot's row 0: home, ignored
        rows += [(TAKEOFF, 0, 0, ALT), (WP, 25, 0, ALT), (WP, 25, 25, ALT), (LAND, 25, 25, 0.0)]
        for seq, (command, north, east, alt) in enumerate(rows):
            lat, lon = ref.reproject(north, east)
            loader.add(M.MAVLink_mission_item_message(m.target_system, m.target_component, seq, 3, command, 0, 1,
                                                      0, 0, 0, 0, lat, lon, alt))
        m.waypoint_count_send(loader.count())
        while (msg := recv(m, ["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"])).get_type() != "MISSION_ACK":
            m.mav.send(loader.wp(msg.seq))
        assert msg.type == M.MAV_MISSION_ACCEPTED
        if flavour == "ardupilot":
            m.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 4, 1)
            m.arducopter_arm()
            assert recv(m, "COMMAND_ACK").result == M.MAV_RESULT_ACCEPTED
            m.set_mode("AUTO")
            m.mav.command_long_send(1, 1, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
        else:
            m.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 4, 0, 0, 0, 0)
            m.arducopter_arm()
        reached, landed = [], False
        deadline_frames = 200_000
        while deadline_frames and not landed:
            deadline_frames -= 1
            msg = recv(m, ["MISSION_ITEM_REACHED", "HEARTBEAT"], timeout=20.0)
            if msg.get_type() == "MISSION_ITEM_REACHED":
                reached.append(msg.seq)
            elif reached and not msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED:
                landed = True
        m.close()
        return reached

    try:
        reached = await asyncio.wait_for(asyncio.to_thread(side), 120)
    finally:
        await sim.stop()
    first = 1 if flavour == "ardupilot" else 0
    assert reached == list(range(first, first + 4))
    v = sim.autopilot.vehicle
    assert v.on_ground and math.hypot(v.north_m - 25, v.east_m - 25) < 1.5 and not sim.truth.collisions


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_at_the_end_it_holds_there_and_only_arducopter_starts_a_completed_mission_over(flavour: str) -> None:
    ap = autopilot(flavour)
    upload(ap, [item(TAKEOFF), item(WP, 25, 0), item(WP, 25, 25)])
    start(ap)
    log = Log(ap).fly(90.0, stop=lambda log: seq_of(ap, 2) in log.seqs)
    log.fly(ap.t_s + 10.0)
    assert ap.phase == "auto" and ap.mode == ap.flavour.mission_mode  # still in the mission's mode, holding
    assert math.hypot(ap.vehicle.north_m - 25, ap.vehicle.east_m - 25) < 2.0 and ap.vehicle.altitude_m > 9.0
    assert ("Mission finished, loitering" in log.texts) == (flavour == "px4")
    hold, auto = ((1, 4, 3), (1, 4, 4)) if flavour == "px4" else ((1, 5), (1, 3))
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, *hold) == M.MAV_RESULT_ACCEPTED
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, *auto) == M.MAV_RESULT_ACCEPTED
    done = len(log.seqs)
    log.fly(ap.t_s + 30.0)
    if flavour == "px4":  # a finished mission stays finished in the air (MissionBase::on_activation)
        assert log.seqs[done:] == []
    else:  # AP_Mission::start_or_resume: a completed mission starts again at item 1
        assert log.seqs[done:][:2] == [1, 2]


def test_arducopter_taken_off_in_guided_then_switched_to_auto_passes_its_take_off_item_at_once() -> None:
    ap = autopilot("ardupilot")
    upload(ap, [item(TAKEOFF), item(WP, 30, 0)])
    ap.step(0.1)
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, 1, 4) == M.MAV_RESULT_ACCEPTED  # GUIDED
    assert cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert cmd(ap, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALT) == M.MAV_RESULT_ACCEPTED
    Log(ap).fly(12.0)
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, 1, 3) == M.MAV_RESULT_ACCEPTED  # AUTO, in the air: no MISSION_START
    log = Log(ap).fly(60.0, stop=lambda log: 2 in log.seqs)
    assert log.seqs == [1, 2] and log.when(1) < 12.2  # already at the take-off's altitude


def test_px4_mission_start_arms_and_flies_from_the_item_param1_names() -> None:
    ap = autopilot("px4")
    upload(ap, [item(TAKEOFF), item(WP, 30, 0), item(WP, 30, 30)])
    ap.step(0.1)
    assert cmd(ap, M.MAV_CMD_MISSION_START, 5) == M.MAV_RESULT_DENIED  # past the mission
    assert ap.phase == "disarmed"
    assert cmd(ap, M.MAV_CMD_MISSION_START, 2) == M.MAV_RESULT_ACCEPTED
    assert ap.phase == "auto" and ap.mode == "mission"  # armed and in Mission mode
    log = Log(ap).fly(60.0, stop=lambda log: 2 in log.seqs)
    assert log.seqs == [2]  # items 0 and 1 skipped
    climbed = next(t for t, _, _, alt in log.track if alt > 8.0)
    assert all(math.hypot(n, e) < 0.5 for t, n, e, _ in log.track if t <= climbed)  # straight up first


@pytest.mark.parametrize(("flavour", "resumed_at_m_s"), [("px4", 2.0), ("ardupilot", 5.0)])
def test_a_changed_speed_is_kept_on_resume_by_px4_and_dropped_by_arducopter(flavour, resumed_at_m_s) -> None:
    ap = autopilot(flavour)
    upload(ap, [item(TAKEOFF), item(SPEED, p1=1, p2=2.0), item(WP, 80, 0)])
    start(ap)
    log = Log(ap).fly(90.0, stop=lambda log: log.ap.vehicle.north_m > 10.0)
    hold, auto = ((1, 4, 3), (1, 4, 4)) if flavour == "px4" else ((1, 5), (1, 3))
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, *hold) == M.MAV_RESULT_ACCEPTED
    log.fly(ap.t_s + 5.0)
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, *auto) == M.MAV_RESULT_ACCEPTED
    resumed = ap.t_s
    log.fly(ap.t_s + 12.0)
    cruise = [math.hypot(n1 - n0, e1 - e0) / (t1 - t0) for (t0, n0, e0, _), (t1, n1, e1, _)
              in zip(log.track, log.track[1:], strict=False) if t0 > resumed + 6.0]
    assert max(cruise) == pytest.approx(resumed_at_m_s, abs=0.3)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_set_current_outside_auto_is_where_the_mission_resumes(flavour: str) -> None:
    ap = autopilot(flavour)
    upload(ap, [item(TAKEOFF), item(WP, 30, 0), item(WP, 30, 30), item(WP, 0, 30)])
    start(ap)
    log = Log(ap).fly(60.0, stop=lambda log: seq_of(ap, 1) in log.seqs)
    hold, auto = ((1, 4, 3), (1, 4, 4)) if flavour == "px4" else ((1, 5), (1, 3))
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, *hold) == M.MAV_RESULT_ACCEPTED
    out = ap.handle(src(M.MAVLink_mission_set_current_message(1, 1, seq_of(ap, 3))))
    assert [m.seq for m in out if m.get_type() == "MISSION_CURRENT"] == [seq_of(ap, 3)]
    log.fly(ap.t_s + 5.0)
    assert ap.phase == "hold" and seq_of(ap, 2) not in log.seqs  # it waits in hold: nothing flown meanwhile
    assert cmd(ap, M.MAV_CMD_DO_SET_MODE, *auto) == M.MAV_RESULT_ACCEPTED
    log.fly(ap.t_s + 40.0, stop=lambda log: seq_of(ap, 3) in log.seqs)
    assert log.seqs == [seq_of(ap, 0), seq_of(ap, 1), seq_of(ap, 3)]


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_a_mission_uploaded_in_flight_is_flown_from_the_same_seq(flavour: str) -> None:
    ap = autopilot(flavour)
    upload(ap, [item(TAKEOFF), item(WP, 40, 0), item(WP, 40, 40)])
    start(ap)
    log = Log(ap).fly(60.0, stop=lambda log: log.ap.vehicle.north_m > 10.0)  # on the leg to item 1
    upload(ap, [item(TAKEOFF), item(WP, -30, 0), item(WP, -30, -30)])  # the same seq is now elsewhere
    log.fly(ap.t_s + 60.0, stop=lambda log: seq_of(ap, 2) in log.seqs)
    assert log.seqs == [seq_of(ap, 0), seq_of(ap, 1), seq_of(ap, 2)]
    assert math.hypot(ap.vehicle.north_m + 30, ap.vehicle.east_m + 30) < 2.5  # at the new mission's item 2
    assert max(n for t, n, _, _ in log.track) < 25.0  # it turned for the new item 1, never reaching the old one


@pytest.mark.parametrize("flavour, options, again", [("px4", 0, True), ("ardupilot", 0, False),
                                                     ("ardupilot", 4, True)])
def test_a_land_then_a_take_off_mid_mission_flies_on_as_each_flavour_does(flavour: str, options: int,
                                                                          again: bool) -> None:
    """PX4 stays armed landed mid-mission and flies the take-off; ArduCopter disarms on touchdown unless
    MIS_OPTIONS bit 2 is set."""
    ap = autopilot(flavour, **({"MIS_OPTIONS": options} if flavour == "ardupilot" else {}))
    upload(ap, [item(TAKEOFF), item(WP, 20, 0), item(LAND, 20, 0, 0.0), item(TAKEOFF, 20, 0), item(WP, 20, 20),
                item(LAND, 20, 20, 0.0)])
    start(ap)
    log = Log(ap).fly(200.0, stop=lambda log: log.ap.phase == "disarmed")
    assert ap.phase == "disarmed"
    landed_midway = [t for t, n, e, alt in log.track if alt < 0.1 and math.hypot(n - 20, e) < 1.5 and t > 5]
    assert landed_midway
    at_second = math.hypot(ap.vehicle.north_m - 20, ap.vehicle.east_m - 20) < 1.5
    assert at_second is again
