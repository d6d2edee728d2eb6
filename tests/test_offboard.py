"""OffboardController without sockets: phases, stale-reading hold, takeover abort, frames and bounds."""

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import geometry
from companion.mission import load_mission
from companion.offboard import OffboardController, Phase, is_offboard_mode
from tests.conftest import MISSIONS

mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_OFFBOARD = 6 << 16


def msg(m):
    """Round-trip through the codec, as the relay hands them over (source ids set)."""
    return mav.parse_buffer(m.pack(mav))[0]


def heartbeat(custom_mode, armed=True, autopilot=12):
    base = 1 | (128 if armed else 0)
    return msg(mavlink.MAVLink_heartbeat_message(2, autopilot, base, custom_mode, 4, 3))


def position(t_ms, north, east, down):
    return msg(mavlink.MAVLink_local_position_ned_message(t_ms, north, east, down, 0, 0, 0))


def obstacle_distance(shapes, mission_xy, mission):
    scan = geometry.cast_scan(shapes, mission_xy, 0.0, 72, mission.sensor.range)
    f = scan.to_obstacle_distance()
    return msg(mavlink.MAVLink_obstacle_distance_message(0, 0, f["distances"], f["increment"], f["min_distance"],
                                                         f["max_distance"], f["increment_f"], f["angle_offset"], 12))


class Flight:
    """A scripted vehicle: local NED origin 3 m north, 4 m east of where it arms (so the anchor matters)."""

    def __init__(self, name="paper-fig6"):
        self.mission = load_mission(MISSIONS / f"{name}.json")
        self.c = OffboardController(self.mission)
        self.t_ms = 0
        self.n, self.e = 3.0, 4.0
        self.d = 0.0

    def feed(self, m, dt_ms=50):
        self.t_ms += dt_ms
        return self.c.handle(m, self.t_ms / 1000)

    def mission_xy(self):
        sx, sy = self.mission.start
        return self.n - 3.0 + sx, self.e - 4.0 + sy

    def pos(self, with_scan=True):
        if with_scan:
            self.feed(obstacle_distance(self.mission.shapes(), self.mission_xy(), self.mission), 0)
        self.t_ms += 50
        return self.feed(position(self.t_ms, self.n, self.e, self.d), 0)

    def to_offboard(self):
        self.feed(heartbeat(PX4_HOLD, armed=False))
        self.feed(heartbeat(PX4_HOLD))
        assert self.c.phase is Phase.CLIMB
        self.pos()  # anchors where it armed
        self.d = -self.mission.altitude
        sp = self.pos()
        assert self.c.phase is Phase.READY and sp.mode == "READY"
        self.feed(heartbeat(PX4_OFFBOARD))
        assert self.c.phase is Phase.FLY


def test_phases_and_the_mission_frame_anchor():
    f = Flight()
    f.to_offboard()
    sp = f.pos()
    # mission start (0, 99) is local (3, 4): the target leads toward the goal, at the mission altitude
    assert sp.down_m == pytest.approx(-f.mission.altitude)
    target_mission = (sp.north_m - 3.0 + 0.0, sp.east_m - 4.0 + 99.0)
    assert 0.5 <= math.dist(target_mission, f.mission.start) <= f.mission.planner.lookahead + 1e-6
    assert target_mission[0] > 0 and target_mission[1] < 99  # toward (99, 10)
    assert sp.tag_ms == f.t_ms  # tagged with the position it answers


def test_stale_readings_hold_in_place_then_resume():
    f = Flight()
    f.to_offboard()
    f.pos()
    for _ in range(12):  # 0.6 s of positions without a reading
        sp = f.pos(with_scan=False)
    assert f.c.phase is Phase.HOLD and sp.mode == "HOLD"
    assert (sp.north_m, sp.east_m) == pytest.approx((f.n, f.e))
    assert len(f.c.record.holds) == 1
    sp = f.pos()
    assert f.c.phase is Phase.FLY and sp.mode == "APF"


def test_a_mode_change_nobody_asked_for_ends_offboard_control():
    f = Flight()
    f.to_offboard()
    f.pos()
    f.feed(heartbeat(PX4_HOLD))
    assert f.c.phase is Phase.ABORTED
    assert "LOITER" in f.c.record.abort_reason and "did not ask for" in f.c.record.abort_reason
    assert not f.c.streaming  # hand back control: no more setpoints
    assert f.pos() is None


def test_disarm_in_flight_aborts():
    f = Flight()
    f.to_offboard()
    f.feed(heartbeat(PX4_OFFBOARD, armed=False))
    assert f.c.phase is Phase.ABORTED and "disarmed" in f.c.record.abort_reason


def test_messages_from_another_system_are_ignored():
    f = Flight()
    f.feed(heartbeat(PX4_HOLD))
    other = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    m = other.parse_buffer(mavlink.MAVLink_heartbeat_message(2, 12, 1, PX4_OFFBOARD, 4, 3).pack(other))[0]
    f.feed(m)
    assert f.c.sysid == 1 and f.c.phase is Phase.CLIMB


def test_flying_to_the_goal_with_an_ideal_vehicle_finishes():
    f = Flight()
    f.to_offboard()
    (x0, y0), (x1, y1) = f.mission.world.bounds
    for _ in range(3000):
        sp = f.pos()
        if f.c.phase is Phase.FINISHED:
            break
        # setpoints never leave the mission's bounds
        mx, my = sp.north_m - 3.0, sp.east_m - 4.0 + 99.0
        assert x0 <= mx <= x1 and y0 <= my <= y1
        # the ideal vehicle moves 1 m toward the target per update
        dn, de = sp.north_m - f.n, sp.east_m - f.e
        d = math.hypot(dn, de)
        k = min(1.0, 1.0 / d) if d > 0 else 0
        f.n += dn * k
        f.e += de * k
    assert f.c.phase is Phase.FINISHED
    assert f.c.record.waypoints_reached == 1
    assert math.dist(f.mission_xy(), f.mission.waypoints[-1]) <= f.c.acceptance_m


def test_offboard_modes_of_both_flavours():
    assert is_offboard_mode(heartbeat(PX4_OFFBOARD))
    assert not is_offboard_mode(heartbeat(PX4_HOLD))
    assert is_offboard_mode(heartbeat(4, autopilot=3))  # ArduPilot GUIDED
    assert not is_offboard_mode(heartbeat(5, autopilot=3))  # LOITER


def test_distance_sensor_feeds_its_own_sector():
    f = Flight()
    ds = msg(mavlink.MAVLink_distance_sensor_message(0, 20, 1200, 450, 0, 0, 2, 0))  # 4.5 m, facing east
    f.feed(ds)
    r = f.c.scan.ranges_m
    assert r[18] == pytest.approx(4.5) and math.isnan(r[0])
