"""The companion's clock (companion.link.clock.VehicleClock) times only the vehicle it flies.

Socket-free: frames are packed and decoded as the relay hands them over, with their source ids.
"""

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link.clock import VehicleClock


def frame(msg, sysid: int = 1, compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1):
    sender = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(sender)))


def heartbeat(sysid: int = 1):
    return frame(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                                   mavlink.MAV_STATE_ACTIVE, 3), sysid)


def attitude(boot_ms: int, sysid: int = 1, compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1):
    return frame(mavlink.MAVLink_attitude_message(boot_ms, 0, 0, 0, 0, 0, 0), sysid, compid)


def flying_at_101_s() -> VehicleClock:
    """System 1's autopilot, 101 s after its boot, heard for 2 s of wall time at 1x."""
    c = VehicleClock(1.0)
    c.observe(1000.0, heartbeat())
    for k in range(21):
        c.observe(1000.0 + 0.1 * k, attitude(99_000 + 100 * k))
    assert c.now(1002.0) == pytest.approx(2.0)
    return c


@pytest.mark.parametrize("sender", [(2, mavlink.MAV_COMP_ID_AUTOPILOT1), (1, mavlink.MAV_COMP_ID_CAMERA)],
                         ids=["another system's autopilot", "a camera of the same system"])
def test_a_frame_from_another_system_or_component_does_not_move_the_clock(sender):
    c = flying_at_101_s()
    c.observe(1002.05, attitude(1_000, *sender))  # an unsigned ATTITUDE whose boot time is 1.0 s
    assert c.now(1002.1) == pytest.approx(2.1)
    c.observe(1002.1, attitude(101_100))  # the vehicle's next frame: the time line runs on, no jump
    assert c.now(1002.1) == pytest.approx(2.1) and c.heard_s == pytest.approx(2.1)
    assert c.send_time(1002.2) == pytest.approx(2.1)


def test_the_clock_times_the_system_of_the_first_autopilot_heartbeat():
    c = VehicleClock(1.0)
    c.observe(10.0, attitude(50_000, sysid=2))  # before any heartbeat: nobody's clock yet
    assert c.heard_s == 0.0 and c.now(10.5) == pytest.approx(0.5)
    c.observe(10.5, heartbeat(sysid=3))
    c.observe(10.6, attitude(7_000, sysid=2))
    c.observe(10.7, attitude(20_000, sysid=3))
    assert c.sysid == 3 and c.heard_s == pytest.approx(0.7)
    c.observe(10.8, heartbeat(sysid=2))  # a second vehicle's heartbeat changes nothing
    c.observe(10.9, attitude(20_200, sysid=3))
    assert c.sysid == 3 and c.now(10.9) == pytest.approx(0.9)


def test_a_flight_in_lockstep_under_a_second_of_wall_time_reports_the_speed_it_reached():
    """paper-fig6 at 60x is 63 s of vehicle time in ~1 s of wall: a faster run's frames span less than the
    clock's MIN_SPAN_S, and its report said 1x (1 flight in 8 here)."""
    c = VehicleClock(1.0)  # in lockstep the clock runs on at 1x between frames
    c.observe(50.0, heartbeat())
    for k in range(631):  # 63 s of vehicle time, a frame every 0.1 s, in 0.9 s of wall time
        c.observe(50.0 + 0.9 * k / 630, attitude(100 * k))
    assert c.speedup == 1.0  # the live clock's: not measured yet
    assert c.measured_speedup == pytest.approx(70.0)
    lone = VehicleClock(1.0)
    lone.observe(1.0, heartbeat())
    lone.observe(1.0, attitude(5_000))
    assert lone.measured_speedup is None  # one frame measures nothing
