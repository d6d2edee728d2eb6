"""VehicleState: each frame decoded once into the facts the flight machine decides on."""

import math
from collections import Counter

from pymavlink.dialects.v20 import ardupilotmega as M

from companion.flight.vehicle import VehicleState
from tests.test_flight import PX4_HOLD, PX4_OFFBOARD, mission

ARMED = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED


def frame(msg, system=1, component=1):
    mav = M.MAVLink(None, srcSystem=system, srcComponent=component)
    return mav.parse_buffer(msg.pack(mav))[0]


def heartbeat(autopilot=M.MAV_AUTOPILOT_PX4, mode=PX4_HOLD, base=M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, status=4,
              **ids):
    return frame(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, autopilot, base, mode, status, 3), **ids)


def position(boot_ms, x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0, **ids):
    return frame(M.MAVLink_local_position_ned_message(boot_ms, x, y, z, vx, vy, 0.0), **ids)


def test_the_first_autopilot_heard_is_the_vehicle_and_nothing_else_speaks_for_it():
    v, dropped = VehicleState(mission()), Counter()
    assert v.take(heartbeat(system=7, component=M.MAV_COMP_ID_CAMERA), dropped) is None  # a camera: no autopilot
    assert v.take(heartbeat(system=1), dropped) == "HEARTBEAT" and v.sysid == 1
    assert v.take(heartbeat(system=2), dropped) is None  # a second autopilot is not ours
    assert v.take(position(100, system=2), dropped) is None
    assert v.take(position(100, system=1, component=M.MAV_COMP_ID_CAMERA), dropped) is None  # a gimbal's position
    assert v.take(position(100), dropped) == "LOCAL_POSITION_NED"


def test_offboard_and_armable_mode_are_read_per_autopilot():
    px4, ardupilot = VehicleState(mission()), VehicleState(mission())
    px4.take_heartbeat(heartbeat(mode=PX4_OFFBOARD))
    assert px4.flavour == "px4" and px4.offboard and not px4.armable_mode  # PX4 refuses to arm in OFFBOARD
    px4.take_heartbeat(heartbeat(mode=PX4_HOLD))
    assert not px4.offboard and px4.armable_mode
    ardupilot.take(heartbeat(M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.COPTER_MODE_LAND), Counter())
    ardupilot.take_heartbeat(heartbeat(M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.COPTER_MODE_LAND))
    assert ardupilot.flavour == "ardupilot" and not ardupilot.armable_mode  # LAND: MAVSDK would pick BRAKE
    was_armed, changed = ardupilot.take_heartbeat(heartbeat(M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.COPTER_MODE_GUIDED,
                                                            ARMED))
    assert ardupilot.offboard and ardupilot.armable_mode and ardupilot.armed and not was_armed and changed


def test_a_boot_time_that_goes_back_is_a_reboot_and_a_small_reordering_is_not():
    v, dropped = VehicleState(mission()), Counter()
    v.take(heartbeat(), dropped)
    assert v.take(position(60_000), dropped) == "LOCAL_POSITION_NED"
    assert v.take(position(58_000), dropped) == "LOCAL_POSITION_NED"  # 2 s back: a late frame
    assert v.take(position(1_000), dropped) == "REBOOTED"
    assert v.rebooted == "its boot time went back from 60.0 s to 1.0 s"


def test_a_heartbeat_shows_a_reboot_when_booting_or_disarmed_after_a_silence():
    v = VehicleState(mission())
    assert v.reboot_shown(heartbeat(status=M.MAV_STATE_BOOT), 0.0) is None  # nothing to compare with yet
    v.take_heartbeat(heartbeat(base=ARMED))
    assert v.reboot_shown(heartbeat(status=M.MAV_STATE_BOOT), 1.0) == "its heartbeat says it is booting"
    assert v.heard(1.0, True, 3.0) is None and v.heard(2.5, True, 3.0) == 1.5  # a 1.5 s silence, heard again
    assert v.reboot_shown(heartbeat(), 2.5) == "it fell silent for 1.5 s and came back disarmed"
    assert v.reboot_shown(heartbeat(base=ARMED), 2.5) is None and v.recently_silent(5.5)


def test_a_silence_longer_than_the_link_timeout_is_not_hearing_the_vehicle_again():
    v = VehicleState(mission())
    v.heard(0.0, True, 3.0)
    assert v.heard(0.3, True, 3.0) is None  # not a silence
    assert v.heard(5.0, True, 3.0) == 4.7 and v.heard_t == 0.3  # the link was lost: the last time heard stays
    assert v.heard(9.0, False, 3.0) is None and v.heard_t == 9.0  # on the ground, silences are not counted


def test_a_position_further_than_the_vehicle_can_fly_is_a_jump():
    v = VehicleState(mission())
    assert v.take_position(position(1000, 0.0, 0.0, vx=2.0), 1.0) is None
    assert v.take_position(position(1100, 0.2, 0.0, vx=2.0), 1.1) is None  # where 2 m/s puts it
    jump = v.take_position(position(1200, 10.0, 0.0, vx=2.0), 1.2)
    assert jump is not None and math.isclose(jump, 9.6, abs_tol=1e-3)
    assert v.take_position(position(5000, 50.0, 0.0), 5.0) is None  # 3.8 s later: nothing to predict from


def home(x=0.0, y=0.0):
    return frame(M.MAVLink_home_position_message(0, 0, 0, x, y, 0, [1, 0, 0, 0], 0, 0, 0))


def test_the_mission_frame_is_anchored_at_the_autopilots_local_origin_heights_where_the_vehicle_armed():
    v, dropped = VehicleState(mission(start=[1, 2])), Counter()
    v.take(heartbeat(), dropped)
    v.take(home(), dropped)
    v.take_position(position(1000, 0.0, 0.0, -0.5), 1.0)
    assert v.fix_frame() is None
    assert v.anchor_here() == []  # at the start: nothing to say
    v.take_position(position(1100, 2.0, 0.0, -10.5), 1.1)
    v.place(1100)
    assert v.position == (3.0, 2.0) and v.altitude_m == 10.0 and v.flew and not v.low and v.tag == 1100
    assert v.to_local(*v.to_mission(7.0, 8.0)) == (7.0, 8.0)


def test_a_vehicle_that_landed_elsewhere_flies_the_mission_where_it_is_from_where_it_stands():
    # after a flight to (20, 0) the autopilot's home is there too (it moves its home where it arms), its local
    # origin is not: the mission stays where it was, and the vehicle flies it from where it stands
    v, dropped = VehicleState(mission()), Counter()
    v.take(heartbeat(), dropped)
    v.take(home(20.0, 0.0), dropped)
    v.take_position(position(1000, 20.0, 0.0), 1.0)
    assert v.fix_frame() is None
    notes = v.anchor_here()
    v.place(1000)
    assert v.position == (20.0, 0.0) and v.to_local(0.0, 0.0) == (0.0, 0.0)
    assert notes == ["the vehicle armed at (20.0, 0.0) in the mission's frame (its start is the autopilot's local "
                     "origin), 20.0 m from the start: the first leg flies from there"]


def test_a_vehicle_outside_the_missions_bounds_is_refused_before_arming_with_where_it_is():
    v, dropped = VehicleState(mission()), Counter()
    v.take(heartbeat(), dropped)
    v.take(home(), dropped)
    v.take_position(position(1000, 500.0, 0.0), 1.0)
    refused = v.fix_frame()
    assert refused.startswith("the vehicle stands at (500.0, 0.0) in the mission's frame, 500.0 m from its start "
                              "(0, 0) and outside its bounds"), refused


def test_a_long_statustext_is_joined_from_its_chunks_without_control_characters():
    v, dropped = VehicleState(mission()), Counter()
    v.take(heartbeat(), dropped)
    first = "x" * 49 + "\x1b"  # an escape sequence reaches no terminal
    assert v.take(frame(M.MAVLink_statustext_message(2, first.encode(), 9, 0)), dropped) is None  # more to come
    assert v.take(frame(M.MAVLink_statustext_message(2, b"end", 9, 1)), dropped) == "STATUSTEXT"
    assert v.statustext == (2, "x" * 49 + " end")


def test_invalid_frames_are_counted_and_not_taken():
    v, dropped = VehicleState(mission()), Counter()
    v.take(heartbeat(), dropped)
    assert v.take(position(1000, math.nan), dropped) is None
    assert v.take(frame(M.MAVLink_attitude_message(1000, 0, 0, math.nan, 0, 0, 0)), dropped) is None
    assert dropped == {"LOCAL_POSITION_NED": 1, "ATTITUDE": 1} and v.position_local is None
