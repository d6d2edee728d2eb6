"""The sim's sans-I/O core: no sockets, no clocks. Messages are pymavlink objects handed in at
simulated times; what comes back is checked."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.sim.autopilot import FORCE_DISARM, MAX_STREAM_HZ, Autopilot
from companion.sim.protocol import Protocol, codec, decode, encode
from companion.sim.shell import PeerTable
from companion.sim.truth import Sample, Truth
from companion.sim.vehicle import AirframeLimits, Command, Vehicle
from companion.world.mission import parse_mission

NAN = math.nan
GCS = (255, 190)
MAVSDK = (1, 195)  # MAVSDK's companion identity shares the autopilot's sysid


def mission(obstacles: list | None = None, altitude: float = 10.0, **world):
    return parse_mission({"name": "t", "start": [50, 50], "waypoints": [[90, 50]], "altitude": altitude,
                          "world": {"bounds": [[0, 0], [100, 100]], "obstacles": obstacles or [], **world}})


def src(msg, ids=GCS):
    msg._header = M.MAVLink_header(msg.id, srcSystem=ids[0], srcComponent=ids[1])
    return msg


def cmd(ap: Autopilot, command: int, *p: float, ids=GCS, target: int = 1) -> list:
    p = list(p) + [0.0] * (7 - len(p))
    return ap.handle(src(M.MAVLink_command_long_message(target, 1, command, 0, *p), ids))


def ack(out: list):
    acks = [m for m in out if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1, out
    return acks[0].result


def texts(out: list) -> list[str]:
    return [m.text for m in out if m.get_type() == "STATUSTEXT"]


def setpoint(ap: Autopilot, n: float, e: float, d: float, mask: int = 2552, vel=(0.0, 0.0, 0.0)) -> list:
    return ap.handle(src(M.MAVLink_set_position_target_local_ned_message(
        int(ap.t_s * 1000), 1, 1, M.MAV_FRAME_LOCAL_NED, mask, n, e, d, *vel, 0, 0, 0, 0.0, 0.0), MAVSDK))


def flying(flavour: str = "px4", alt: float = 10.0, **kw) -> Autopilot:
    """An autopilot armed, taken off to alt and holding (GUIDED for ArduPilot)."""
    ap = Autopilot(mission(kw.pop("obstacles", None), alt, **kw.pop("world", {})), flavour, arm_delay_s=0.0, **kw)
    ap.step(0.1)
    if flavour == "ardupilot":
        assert ack(cmd(ap, M.MAV_CMD_DO_SET_MODE, 1, 4)) == M.MAV_RESULT_ACCEPTED
    assert ack(cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == M.MAV_RESULT_ACCEPTED
    if flavour == "px4":
        ap.params.set("MIS_TAKEOFF_ALT", alt)
        assert ack(cmd(ap, M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7)) == M.MAV_RESULT_ACCEPTED
    else:
        assert ack(cmd(ap, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt)) == M.MAV_RESULT_ACCEPTED
    ap.step(ap.t_s + alt / 2.0 + 3.0)
    assert ap.phase == ("hold" if flavour == "px4" else "offboard")
    return ap


def offboard(ap: Autopilot, n: float, e: float, d: float) -> None:
    setpoint(ap, n, e, d)
    if ap.flavour.name == "px4":
        assert ack(cmd(ap, M.MAV_CMD_DO_SET_MODE, 129, 6, NAN, ids=MAVSDK)) == M.MAV_RESULT_ACCEPTED
    assert ap.phase == "offboard"


# ---- vehicle -----------------------------------------------------------------------------------

def test_vehicle_respects_limits_and_settles_with_a_small_overshoot() -> None:
    v = Vehicle(AirframeLimits(max_speed_m_s=5.0, max_accel_m_s2=3.0, max_climb_m_s=2.0))
    v.down_m = -10.0
    top_speed, peak, dt = 0.0, 0.0, 1 / 400
    prev = v.velocity
    for _ in range(400 * 15):
        v.step(dt, Command((20.0, 0.0, -10.0)))
        top_speed = max(top_speed, math.hypot(v.vn, v.ve))
        accel = math.dist(v.velocity, prev) / dt
        assert accel <= 3.0 + 1e-6
        prev, peak = v.velocity, max(peak, v.north_m)
    assert top_speed <= 5.0 + 1e-9 and top_speed > 4.9
    assert 20.0 <= peak < 20.3  # it overshoots, a little
    assert abs(v.north_m - 20.0) < 0.01


# ---- heartbeat, commands, the state table ------------------------------------------------------

def test_px4_heartbeat_modes_and_a_fresh_heartbeat_after_a_change() -> None:
    ap = Autopilot(mission(), "px4", arm_delay_s=0.0)
    hb = [m for m in ap.step(1.0) if m.get_type() == "HEARTBEAT"][0]
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.custom_mode == 0x03040000 and hb.base_mode == 0x1D
    out = cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, *[NAN] * 6, ids=MAVSDK)
    assert [m.get_type() for m in out] == ["COMMAND_ACK", "HEARTBEAT"]
    assert out[1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


def test_every_command_gets_an_ack_with_a_reason_when_denied() -> None:
    ap = Autopilot(mission(), "px4", arm_delay_s=0.0)
    ap.step(0.5)
    assert ack(cmd(ap, 31999)) == M.MAV_RESULT_UNSUPPORTED
    out = cmd(ap, M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7)
    assert ack(out) == M.MAV_RESULT_DENIED and "disarmed" in texts(out)[0]
    out = cmd(ap, M.MAV_CMD_DO_SET_MODE, 1, 6)  # OFFBOARD without setpoints, disarmed
    assert ack(out) == M.MAV_RESULT_DENIED and texts(out)
    ci = src(M.MAVLink_command_int_message(1, 1, 0, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0))
    assert ack(ap.handle(ci)) == M.MAV_RESULT_ACCEPTED and ap.phase == "armed"


def test_messages_for_another_system_are_ignored_but_a_shared_sysid_is_not() -> None:
    ap = Autopilot(mission(), "px4", arm_delay_s=0.0)
    ap.step(0.5)
    assert cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=7) == []
    assert ack(cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, ids=MAVSDK)) == M.MAV_RESULT_ACCEPTED


def test_px4_offboard_needs_a_streaming_setpoint_and_mavsdks_sequence_works() -> None:
    ap = flying("px4")
    assert ack(cmd(ap, M.MAV_CMD_DO_SET_MODE, 129, 6, NAN)) == M.MAV_RESULT_DENIED
    setpoint(ap, 0.0, 0.0, -10.0)  # one setpoint, then start(): accepted, as on PX4
    assert ack(cmd(ap, M.MAV_CMD_DO_SET_MODE, 129, 6, NAN)) == M.MAV_RESULT_ACCEPTED
    assert ap.flavour.custom_mode(ap.mode) == 6 << 16
    for _ in range(15):  # streaming at 10 Hz keeps it in OFFBOARD
        setpoint(ap, 5.0, 0.0, -10.0)
        ap.step(ap.t_s + 0.1)
    assert ap.phase == "offboard" and ap.vehicle.north_m > 1.0


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("bad", [{"n": math.inf}, {"d": math.nan}, {"vel": (math.nan, 0.0, 0.0), "mask": 3527},
                                 {"vel": (2000.0, 0.0, 0.0), "mask": 3527}], ids=["inf", "nan z", "nan vx", "fast"])
def test_an_invalid_setpoint_is_refused_the_vehicle_stops_where_it_is_and_the_sim_flies_on(bad, flavour) -> None:
    ap = flying(flavour)
    offboard(ap, 30.0, 0.0, -10.0)
    for _ in range(20):
        setpoint(ap, 30.0, 0.0, -10.0)
        ap.step(ap.t_s + 0.1)
    args = {"n": 3.0, "e": 0.0, "d": -10.0, **bad}
    out = setpoint(ap, args["n"], args["e"], args["d"], mask=args.get("mask", 2552),
                   vel=args.get("vel", (0.0, 0.0, 0.0)))
    assert any(t.startswith("Setpoint refused") for t in texts(out)), texts(out)
    assert sum(ap.truth.dropped.values()) == 1
    there = ap.vehicle.north_m
    ap.step(ap.t_s + 3.0)  # one physics step used to end the sim here ("cannot convert float NaN to integer")
    # stopped within its braking distance instead of flying on to 30 m (or to the bad target), still offboard
    assert there < ap.vehicle.north_m < there + 8.0 < 30.0 and abs(ap.vehicle.vn) < 0.5
    assert abs(ap.vehicle.down_m + 10.0) < 0.3
    # no state change: still under external control (PX4's offboard-loss failsafe holds once no setpoint comes)
    assert ap.phase == ("hold" if flavour == "px4" else "offboard")


def test_px4_reads_a_nan_as_not_set_per_axis() -> None:
    ap = flying("px4")
    offboard(ap, 0.0, 0.0, -10.0)
    # z position NaN, vz given (type_mask 3520: position + velocity): hold x/y, climb on the velocity
    for _ in range(20):
        out = setpoint(ap, 0.0, 0.0, NAN, mask=3520, vel=(0.0, 0.0, -1.0))
        ap.step(ap.t_s + 0.1)
    assert texts(out) == [] and ap.vehicle.altitude_m > 11.5 and abs(ap.vehicle.north_m) < 0.3
    assert not ap.truth.dropped


def test_ardupilot_refuses_a_nan_in_any_field_it_uses() -> None:
    ap = flying("ardupilot")
    out = setpoint(ap, 0.0, 0.0, NAN, mask=3520, vel=(0.0, 0.0, -1.0))
    assert "Setpoint refused: not finite" in texts(out) and ap.truth.dropped["setpoint_not_finite"] == 1


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("target", [(10_000.0, 0.0, -10.0), (0.0, -80.0, -10.0), (0.0, 0.0, -5000.0)],
                         ids=["10 km north", "out west", "z -5000"])
def test_a_target_outside_the_geofence_is_refused_and_the_vehicle_holds(flavour, target) -> None:
    ap = flying(flavour)
    offboard(ap, 0.0, 0.0, -10.0)
    for _ in range(30):
        out = setpoint(ap, *target)
        ap.step(ap.t_s + 0.1)
    assert ap.truth.dropped["setpoint_outside_fence"] == 30
    assert sum("outside the geofence" in t or "ceiling" in t for t in texts(out)) <= 1  # once a second at most
    v = ap.vehicle
    assert abs(v.north_m) < 0.5 and abs(v.east_m) < 0.5 and abs(v.altitude_m - 10.0) < 0.5
    assert ap.phase in ("offboard", "hold") and not ap.truth.collisions  # PX4 holds by its offboard-loss failsafe


@pytest.mark.parametrize(("flavour", "action"), [("px4", "hold"), ("ardupilot", "rtl")])
def test_momentum_out_of_the_fence_runs_the_flavours_fence_action(flavour, action) -> None:
    ap = flying(flavour)  # the spawn is at x=50 of [0, 100]; the fence ends 5 m beyond, 55 m north
    offboard(ap, 0.0, 0.0, -10.0)
    out = []
    for _ in range(300):  # a velocity target north (no position: nothing to refuse beforehand)
        ap.handle(src(M.MAVLink_set_position_target_local_ned_message(
            int(ap.t_s * 1000), 1, 1, M.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, 5.0, 0, 0, 0, 0, 0, 0, 0), MAVSDK))
        out += ap.step(ap.t_s + 0.1)
        if ap.phase != "offboard":
            break
    assert ap.phase == action and ap.truth.mode_changes[-1].reason == "geofence breach"
    assert any(t.startswith("Geofence breached") for t in texts(out))
    assert 54.0 < ap.vehicle.north_m < 60.0 and ap.truth.dropped["fence_breach"] == 1


DIAMOND = {"type": "polygon", "points": [[50, 0], [100, 50], [50, 100], [0, 50]]}  # its bounding box: the bounds
POND = {"type": "circle", "center": [50, 80], "radius": 10}


def _fly_north_until_breach(ap, every_step: bool) -> float:
    """The vehicle time of the fence breach of a velocity target north at 5 m/s; every_step: the fence tested in
    full at each physics step (the reference), else as the sim does, skipped within the last test's slack."""
    if every_step:
        ap._outside_fence_now = lambda v: ap.outside_fence(v.north_m, v.east_m, v.down_m)
    offboard(ap, 0.0, 0.0, -10.0)
    for _ in range(300):
        ap.handle(src(M.MAVLink_set_position_target_local_ned_message(
            int(ap.t_s * 1000), 1, 1, M.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, 5.0, 1.0, 0, 0, 0, 0, 0, 0), MAVSDK))
        ap.step(ap.t_s + 0.1)
        if ap.truth.dropped["fence_breach"]:
            return ap.truth.mode_changes[-1].t_s
    raise AssertionError("no breach")


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("world", [{}, {"fence": DIAMOND, "exclusions": [POND]}], ids=["bounds", "diamond and pond"])
def test_the_fence_tested_within_its_slack_breaches_at_the_same_step_as_tested_every_step(flavour, world) -> None:
    skipped, every = flying(flavour, world=world), flying(flavour, world=world)
    assert _fly_north_until_breach(skipped, False) == _fly_north_until_breach(every, True)
    assert skipped.vehicle.position == every.vehicle.position


@pytest.mark.parametrize(("flavour", "action"), [("px4", "hold"), ("ardupilot", "rtl")])
def test_a_smaller_fence_margin_breaches_at_the_next_physics_step(flavour, action) -> None:
    """The slack of the last test is the parameters' of then: a vehicle standing 2 m beyond the bounds, inside
    the margin's 5 m, breaches at once when the margin becomes 0, though it has not moved."""
    ap = flying(flavour)  # the spawn is at x=50 of [0, 100]: the bounds end 50 m north, the fence 55 m
    offboard(ap, 52.0, 0.0, -10.0)
    for _ in range(250):
        setpoint(ap, 52.0, 0.0, -10.0)
        ap.step(ap.t_s + 0.1)
    assert ap.truth.dropped["fence_breach"] == 0 and abs(ap.vehicle.north_m - 52.0) < 0.2
    ap.params.set("SIM_FENCE_MARGIN", 0.0)
    ap.step(ap.t_s + 0.01)
    assert ap.truth.dropped["fence_breach"] == 1 and ap.phase == action


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_the_geofence_is_the_missions_inclusion_polygon_and_its_exclusion_zones(flavour) -> None:
    """Not the fence's bounding box: a target in the box's corner, outside the diamond, is refused; one inside
    an exclusion zone too, though no obstacle stands there (the sensor sees none, nothing collides with it)."""
    ap = flying(flavour, world={"fence": DIAMOND, "exclusions": [POND]})
    offboard(ap, 0.0, 0.0, -10.0)
    for (north, east), why in [((30.0, 30.0), "7.07 m outside the geofence (the fence polygon)"),
                               ((0.0, 30.0), "10.00 m inside exclusion zone 0 (circle)")]:
        out = setpoint(ap, north, east, -10.0)
        assert why in "".join(texts(out)), texts(out)  # one STATUSTEXT in 50-character chunks
    assert ap.truth.dropped["setpoint_outside_fence"] == 2
    assert not any("Setpoint refused" in t for t in texts(setpoint(ap, 20.0, 20.0, -10.0)))  # inside: flown to
    assert ap.world.collision(0.0, 30.0, 10.0, ap.t_s) is None
    assert min(ap.world.scan(0.0, 20.0, 10.0, 0.0, ap.t_s).ranges_m) == math.inf  # the pond is 10 m off


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_sim_fence_margin_is_room_beyond_the_fence_and_zero_is_the_autopilots_own_test(flavour) -> None:
    ap = flying(flavour, world={"fence": DIAMOND})
    offboard(ap, 0.0, 0.0, -10.0)
    just_out = 25.0 + 1.0 / math.sqrt(2.0)  # (75.7, 75.7) is 1 m outside the diamond's north-east edge
    assert not texts(setpoint(ap, just_out, just_out, -10.0))
    ap.params.set("SIM_FENCE_MARGIN", 0.0)
    ap.step(ap.t_s + 1.1)  # past the once-a-second limit on a refusal's text
    assert "1.00 m outside the geofence" in "".join(texts(setpoint(ap, just_out, just_out, -10.0)))


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_a_forced_disarm_in_the_air_falls_and_the_impact_is_a_crash(flavour) -> None:
    ap = flying(flavour)
    assert ack(cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_DISARM)) == M.MAV_RESULT_ACCEPTED
    assert ap.phase == "disarmed"
    out = ap.step(ap.t_s + 3.0)
    (crash,) = ap.truth.collisions
    assert crash.obstacle == "ground" and crash.speed_m_s > 12.0  # sqrt(2 g 10 m) = 14 m/s
    assert ap.vehicle.on_ground and any("Collision with ground" in t for t in texts(out))


def test_a_landing_is_no_crash() -> None:
    ap = flying("px4")
    assert ack(cmd(ap, M.MAV_CMD_NAV_LAND, *[NAN] * 7)) == M.MAV_RESULT_ACCEPTED
    ap.step(ap.t_s + 30.0)
    assert ap.vehicle.on_ground and ap.truth.collisions == []


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize(("command", "params"), [
    (M.MAV_CMD_COMPONENT_ARM_DISARM, (NAN, FORCE_DISARM)),
    (M.MAV_CMD_COMPONENT_ARM_DISARM, (7.0,)),
    (M.MAV_CMD_DO_SET_MODE, (NAN, 4)),
    (M.MAV_CMD_DO_SET_MODE, (1, 1e30)),
    (M.MAV_CMD_DO_SET_MODE, (1, math.inf)),
    (M.MAV_CMD_DO_CHANGE_SPEED, (1, NAN)),
    (M.MAV_CMD_SET_MESSAGE_INTERVAL, (M.MAVLINK_MSG_ID_HEARTBEAT, -1)),
    (M.MAV_CMD_SET_MESSAGE_INTERVAL, (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, NAN)),
    (M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 1e9)),
], ids=["disarm nan", "arm 7", "mode nan", "mode 1e30", "mode inf", "speed nan", "heartbeat -1", "interval nan",
        "takeoff 1e9"])
def test_a_command_with_a_bad_parameter_is_denied_and_changes_nothing(flavour, command, params) -> None:
    ap = flying(flavour)
    before = (ap.phase, ap.mode, dict(ap.params.values), dict(ap.intervals), ap.speed_limit_m_s, ap.takeoff_alt_m)
    out = cmd(ap, command, *params)
    assert ack(out) in (M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED) and texts(out)
    assert (ap.phase, ap.mode, dict(ap.params.values), dict(ap.intervals), ap.speed_limit_m_s,
            ap.takeoff_alt_m) == before
    hb = [m for m in ap.step(ap.t_s + 2.5) if m.get_type() == "HEARTBEAT"]
    assert len(hb) >= 2 and ap.phase == before[0]


@pytest.mark.parametrize("value", [NAN, math.inf, -1e30, 99.0])
def test_a_param_set_out_of_range_or_not_finite_is_refused_and_echoes_the_value_held(value) -> None:
    ap = flying("px4")
    out = ap.handle(src(M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", value, M.MAV_PARAM_TYPE_REAL32)))
    (echo,) = [m for m in out if m.get_type() == "PARAM_VALUE"]
    assert ap.params["COM_OBL_RC_ACT"] == 0 and struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 0
    assert any("refused" in t for t in texts(out)) and ap.truth.dropped["param_out_of_range"] == 1


def test_a_flood_of_refusals_is_answered_by_one_text_a_second() -> None:
    ap = flying("px4")
    out = []
    for _ in range(200):  # 200 refused commands in one second: 200 ACKs, 1 STATUSTEXT
        out += cmd(ap, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, -1)
    assert sum(m.get_type() == "COMMAND_ACK" for m in out) == 200 and len(texts(out)) == 1
    assert ap.truth.dropped["command_denied"] == 200


@pytest.mark.parametrize(("action", "phase"), [(0, "hold"), (4, "land")])
def test_px4_offboard_loss_runs_com_obl_rc_act_after_com_of_loss_t(action: int, phase: str) -> None:
    ap = flying("px4", params={"COM_OBL_RC_ACT": action, "COM_OF_LOSS_T": 1.5})
    offboard(ap, 3.0, 0.0, -10.0)
    last = ap.t_s
    ap.step(last + 1.45)
    assert ap.phase == "offboard"  # not before COM_OF_LOSS_T
    out = ap.step(last + 1.6)
    assert ap.phase == phase
    assert any("offboard" in t.lower() for t in texts(out))


def test_ardupilot_refuses_to_arm_before_its_start_up_delay() -> None:
    ap = Autopilot(mission(), "ardupilot", arm_delay_s=4.0)
    ap.step(1.0)
    out = cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack(out) == M.MAV_RESULT_DENIED and texts(out)[0].startswith("PreArm:")
    ap.step(4.0)
    assert ack(cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == M.MAV_RESULT_ACCEPTED


def test_ardupilot_disarms_when_no_takeoff_follows_arming() -> None:
    ap = Autopilot(mission(), "ardupilot", arm_delay_s=0.0)
    ap.step(0.1)
    cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ap.step(9.9)
    assert ap.phase == "armed"
    ap.step(10.2)
    assert ap.phase == "disarmed"


def test_ardupilot_streams_nothing_but_heartbeat_until_asked() -> None:
    ap = Autopilot(mission(), "ardupilot", arm_delay_s=0.0)
    assert {m.get_type() for m in ap.step(5.0)} == {"HEARTBEAT"}
    ap.handle(src(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 1)))
    kinds = [m.get_type() for m in ap.step(6.0)]
    assert 9 <= kinds.count("LOCAL_POSITION_NED") <= 11 and "GLOBAL_POSITION_INT" in kinds
    assert ack(cmd(ap, M.MAV_CMD_SET_MESSAGE_INTERVAL, 330, 200_000)) == M.MAV_RESULT_ACCEPTED
    assert [m.get_type() for m in ap.step(6.99)].count("OBSTACLE_DISTANCE") == 5  # (7.0 is the sixth's step)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_a_peer_cannot_ask_for_a_stream_faster_than_max_stream_hz(flavour: str) -> None:
    # issue 23.6: SET_MESSAGE_INTERVAL at 1 us raised the output from ~130 to ~4,000 frames/s (400 Hz per stream)
    ap = Autopilot(mission(), flavour, arm_delay_s=0.0)
    ap.step(1.0)
    ids = [M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_VFR_HUD]
    for msg_id in ids:
        assert ack(cmd(ap, M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1)) == M.MAV_RESULT_ACCEPTED  # capped
    capped = ["LOCAL_POSITION_NED", "ATTITUDE", "VFR_HUD"]
    if flavour == "ardupilot":  # (PX4 has no legacy stream groups)
        ap.handle(src(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_EXTRA3, 65535, 1)))
        capped.append("OBSTACLE_DISTANCE")
    ap.step(2.0)
    kinds = [m.get_type() for m in ap.step(4.0)]  # 2 s of vehicle time
    for name in capped:
        assert 2 * MAX_STREAM_HZ - 2 <= kinds.count(name) <= 2 * MAX_STREAM_HZ + 1, name
    assert len(kinds) <= 2 * (len(ids) + 8) * MAX_STREAM_HZ


def test_ardupilot_takes_off_in_guided_only_and_holds_position_targets() -> None:
    ap = Autopilot(mission(), "ardupilot", arm_delay_s=0.0)
    ap.step(0.1)
    cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    out = cmd(ap, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5)
    assert ack(out) == M.MAV_RESULT_DENIED and "GUIDED" in texts(out)[0]
    ap = flying("ardupilot", alt=5.0)
    assert ap.mode == "guided" and ap.flavour.custom_mode(ap.mode) == 4
    setpoint(ap, 6.0, -4.0, -5.0, mask=3576)
    ap.step(ap.t_s + 10.0)
    assert math.dist(ap.vehicle.position, (6.0, -4.0, -5.0)) < 0.05


def test_ardupilot_velocity_targets_time_out() -> None:
    ap = flying("ardupilot", alt=5.0)
    setpoint(ap, 0, 0, 0, mask=0b110111000111, vel=(1.0, 0.0, 0.0))  # velocity only
    ap.step(ap.t_s + 2.0)
    assert ap.vehicle.vn > 0.9
    ap.step(ap.t_s + 5.0)
    assert abs(ap.vehicle.vn) < 0.05


def test_ardupilot_stops_at_a_position_velocity_target_guid_timeout_after_the_last_one() -> None:
    # mode_guided.cpp posvelaccel_control_run: after GUID_TIMEOUT without a target the velocity and acceleration
    # targets are zeroed; the position target, moved on by the velocity until then, is where the vehicle stops
    ap = flying("ardupilot", alt=5.0)
    start = ap.t_s
    for k in range(50):  # 5 s of a target moving north at 5 m/s, at 10 Hz, then the companion dies
        ap.step(start + 0.1 * k)
        n = 5.0 * 0.1 * k
        setpoint(ap, n, 0.0, -5.0, mask=3520, vel=(5.0, 0.0, 0.0))
    last_n, last_t = n, ap.t_s
    ap.step(last_t + 2.5)
    assert ap.vehicle.vn > 4.0  # within GUID_TIMEOUT the target flies on
    ap.step(last_t + 10.0)
    assert ap.phase == "offboard" and math.hypot(ap.vehicle.vn, ap.vehicle.ve) < 0.05
    # where the moved-on target was at the timeout (3 s at 5 m/s), not 10 s (50 m) on
    assert abs(ap.vehicle.north_m - (last_n + 5.0 * 3.0)) < 1.0


def test_px4_offboard_loss_still_holds_a_position_velocity_target_after_com_of_loss_t() -> None:
    ap = flying("px4", alt=5.0)
    offboard(ap, 0.0, 0.0, -5.0)
    setpoint(ap, 0.0, 0.0, -5.0, mask=3520, vel=(5.0, 0.0, 0.0))
    last = ap.t_s
    ap.step(last + 0.95)
    assert ap.phase == "offboard"
    ap.step(last + 1.05)  # COM_OF_LOSS_T 1 s, COM_OBL_RC_ACT 0: Hold where it is
    assert ap.phase == "hold"
    ap.step(last + 10.0)
    assert math.hypot(ap.vehicle.vn, ap.vehicle.ve) < 0.05


def test_land_then_auto_disarm_and_px4_mode_sequence() -> None:
    ap = flying("px4", alt=3.0)
    assert ack(cmd(ap, M.MAV_CMD_NAV_LAND, *[NAN] * 7)) == M.MAV_RESULT_ACCEPTED
    ap.step(ap.t_s + 3.0 / 0.7 + 1.0)
    assert ap.phase == "landed"
    ap.step(ap.t_s + 2.1)
    assert ap.phase == "disarmed" and ap.mode == "hold" and ap.vehicle.on_ground
    assert [c.mode for c in ap.truth.mode_changes] == ["hold", "takeoff", "hold", "land", "land", "hold"]



def test_px4_goes_back_to_offboard_when_it_disarms_after_an_offboard_flight_and_will_not_arm_there_unfed() -> None:
    # as real PX4 does (UserModeIntention::onDisarm): the last mode chosen that does not prevent arming
    # (Land does), so a second flight must select Hold first, or stream setpoints before arming
    ap = flying("px4", alt=3.0)
    offboard(ap, 0.0, 0.0, -3.0)
    assert ack(cmd(ap, M.MAV_CMD_NAV_LAND, *[NAN] * 7)) == M.MAV_RESULT_ACCEPTED
    ap.step(ap.t_s + 3.0 / 0.7 + 3.1)
    assert ap.phase == "disarmed" and ap.mode == "offboard" and ap.vehicle.on_ground
    hb = ap.build(M.MAVLINK_MSG_ID_HEARTBEAT)
    assert hb.custom_mode == 6 << 16 and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    out = cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack(out) == M.MAV_RESULT_DENIED and "No offboard signal" in texts(out)[0] and ap.phase == "disarmed"
    assert ack(cmd(ap, M.MAV_CMD_DO_SET_MODE, 29, 4, 3)) == M.MAV_RESULT_ACCEPTED and ap.mode == "hold"
    assert ack(cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == M.MAV_RESULT_ACCEPTED and ap.phase == "armed"
    assert ack(cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 0)) == M.MAV_RESULT_ACCEPTED
    assert ap.mode == "hold"  # the last mode chosen is Hold now


def test_px4_armed_in_offboard_with_setpoints_streaming_flies_to_them() -> None:
    ap = flying("px4", alt=3.0)
    offboard(ap, 0.0, 0.0, -3.0)
    assert ack(cmd(ap, M.MAV_CMD_NAV_LAND, *[NAN] * 7)) == M.MAV_RESULT_ACCEPTED
    ap.step(ap.t_s + 3.0 / 0.7 + 3.1)
    assert ap.phase == "disarmed" and ap.mode == "offboard"
    setpoint(ap, 0.0, 0.0, -4.0)
    assert ack(cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == M.MAV_RESULT_ACCEPTED
    assert ap.phase == "offboard"
    for _ in range(40):
        setpoint(ap, 0.0, 0.0, -4.0)
        ap.step(ap.t_s + 0.25)
    assert abs(ap.vehicle.altitude_m - 4.0) < 0.3


# ---- parameters ----------------------------------------------------------------------------------

def test_parameters_list_read_set_with_types_kept() -> None:
    ap = Autopilot(mission(), "px4")
    out = [m for m in ap.handle(src(M.MAVLink_param_request_list_message(1, 1))) if m.get_type() == "PARAM_VALUE"]
    assert len(out) == len(ap.params.names) and {m.param_count for m in out} == {len(out)}
    out = ap.handle(src(M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 2.5, M.MAV_PARAM_TYPE_REAL32)))
    assert out[0].param_id == "COM_OF_LOSS_T" and out[0].param_value == 2.5 and ap.params["COM_OF_LOSS_T"] == 2.5
    wire = struct.unpack("<f", struct.pack("<i", 4))[0]  # PX4 sends INT32 bytewise
    out = ap.handle(src(M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", wire, M.MAV_PARAM_TYPE_INT32)))
    assert ap.params["COM_OBL_RC_ACT"] == 4 and out[0].param_type == M.MAV_PARAM_TYPE_INT32
    out = ap.handle(src(M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 99.0, M.MAV_PARAM_TYPE_REAL32)))
    assert ap.params["COM_OF_LOSS_T"] == 2.5 and any(m.get_type() == "PARAM_VALUE" for m in out)
    out = ap.handle(src(M.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1)))
    assert out[0].param_value == 2.5


# ---- small protocol duties -------------------------------------------------------------------------

def test_timesync_ping_mission_list_and_autopilot_version() -> None:
    ap = Autopilot(mission(), "px4")
    ap.step(1.0)
    out = ap.handle(src(M.MAVLink_timesync_message(0, 12345)))
    assert out[0].tc1 == int(1e9) and out[0].ts1 == 12345
    out = ap.handle(src(M.MAVLink_ping_message(777, 3, 0, 0)))
    assert (out[0].time_usec, out[0].seq, out[0].target_system) == (777, 3, 255)
    out = ap.handle(src(M.MAVLink_mission_request_list_message(1, 1, 0)))
    assert out[0].get_type() == "MISSION_COUNT" and out[0].count == 0
    out = cmd(ap, M.MAV_CMD_REQUEST_MESSAGE, 148)
    assert ack(out) == M.MAV_RESULT_ACCEPTED
    version = [m for m in out if m.get_type() == "AUTOPILOT_VERSION"][0]
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED


def test_protocol_bytes_in_frames_out() -> None:
    ap = Autopilot(mission(), "px4", arm_delay_s=0.0)
    proto, gcs, rx = Protocol(ap), codec(*GCS), codec()
    proto.step(0.5)
    frames = proto.receive("gcs", encode(gcs, M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
    msgs = [m for f in frames for m in decode(rx, f)]
    assert [m.get_type() for m in msgs] == ["COMMAND_ACK", "HEARTBEAT"] and msgs[0].get_srcComponent() == 1
    assert proto.receive("gcs", b"\x00garbage\xfd\x01") == []


# ---- world: sensor and collisions ----------------------------------------------------------------

def test_obstacle_shows_at_the_right_sector_and_range() -> None:
    obstacles = [{"type": "circle", "center": [60, 50], "radius": 1.0, "name": "north post"},
                 {"type": "circle", "center": [50, 57], "radius": 1.0, "name": "east post"},
                 {"type": "circle", "center": [40, 50], "radius": 1.0, "height": 5.0, "name": "low wall"}]
    ap = Autopilot(mission(obstacles), "px4")
    ap.vehicle.down_m = -10.0
    od = ap.build(M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE)
    assert od.frame == M.MAV_FRAME_BODY_FRD and od.increment == 5 and od.max_distance == 1500
    assert od.distances[0] == 900 and od.distances[18] == 600  # north 9 m, east 6 m
    assert od.distances[36] == 1501  # the low wall south is below the vehicle: not seen
    ap.vehicle.yaw_rad = math.radians(90)  # facing east: north is now on the left (270 deg)
    od = ap.build(M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE)
    assert od.distances[0] == 600 and od.distances[54] == 900


def test_a_target_inside_an_obstacle_ends_in_a_collision_record() -> None:
    ap = flying("px4", obstacles=[{"type": "box", "min": [58, 45], "max": [62, 55], "name": "shed"}])
    offboard(ap, 10.0, 0.0, -10.0)  # the shed spans 8..12 m north of the spawn point
    out = []
    for _ in range(100):
        setpoint(ap, 10.0, 0.0, -10.0)
        out += ap.step(ap.t_s + 0.1)
    (hit,) = ap.truth.collisions
    assert hit.obstacle == "shed" and 57.4 <= hit.x_m <= 57.6 and abs(hit.y_m - 50) < 0.01
    assert ap.phase == "disarmed"
    crit = [m.text for m in out if m.get_type() == "STATUSTEXT" and m.severity == M.MAV_SEVERITY_CRITICAL]
    assert crit and "shed" in crit[0] and "x=57.5" in crit[0]
    ap.step(ap.t_s + 5.0)
    assert ap.vehicle.on_ground and len(ap.truth.collisions) == 1


def test_runs_are_deterministic() -> None:
    def run():
        ap = flying("px4")
        offboard(ap, 7.0, 3.0, -8.0)
        for _ in range(30):
            setpoint(ap, 7.0, 3.0, -8.0)
            ap.step(ap.t_s + 0.1)
        return ap.truth.samples
    assert run() == run()


# ---- bounded memory --------------------------------------------------------------------------------------------

def test_ground_truth_keeps_at_most_max_samples_coarser_in_the_past_exact_at_the_end() -> None:
    truth = Truth("px4", "t", (0.0, 0.0), max_samples=1000)
    for k in range(36_000):  # an hour at 10 Hz
        truth.add_sample(Sample(k / 10, 0, 0, -10, 0, 0, 0, 0, "offboard", "offboard"))
    t = [s.t_s for s in truth.samples]
    assert len(t) <= 1000 and truth.thinned == 36_000 - len(t)
    assert t == sorted(t) and t[0] == 0.0 and t[-1] == 3599.9  # the whole flight,
    assert t[-1] - t[-250] < 25.0  # the last stretch at the full rate


def test_the_autopilot_records_a_long_flight_within_the_bound() -> None:
    ap = flying("px4")
    ap.truth.max_samples = 100
    ap.step(ap.t_s + 60.0)
    assert len(ap.truth.samples) <= 100 and ap.truth.samples[0].t_s < 0.01 and ap.truth.samples[-1].t_s > 60.0


def test_the_peer_table_is_bounded_refuses_newcomers_when_full_and_forgets_the_silent() -> None:
    table = PeerTable(max_peers=3, timeout_s=10.0)
    assert table.fixed("configured", ("127.0.0.1", 14540))
    assert table.heard("a", 1, 0.0) and table.heard("b", 2, 1.0)
    assert not table.heard("c", 3, 2.0) and table.refused == 1  # full: the flood's newcomer is dropped
    assert table.heard("a", 1, 9.0)  # a known peer is always served
    assert table.heard("c", 3, 11.5)  # b silent for 10.5 s: forgotten, room for c
    assert len(table) == 3 and "b" not in table and table.expired == 1
    assert table.expire(1000.0) == ["a", "c"] and "configured" in table  # a configured peer never times out


def test_a_moving_obstacle_that_runs_into_a_hovering_vehicle_is_a_collision() -> None:
    # a 1 m post 30 m west of the spawn point (50, 50), coming east at 1.5 m/s: it reaches the vehicle's disc
    # (1 m + 0.5 m) (30 - 1.5) / 1.5 = 19 s after the lift-off (its time's origin), while the vehicle holds where it
    # took off
    ap = flying("px4", obstacles=[{"type": "circle", "center": [50, 20], "radius": 1.0, "name": "cart",
                                   "motion": {"velocity": [0, 1.5]}}])
    lift_off = ap.world.clock.origin_s
    assert lift_off is not None and ap.t_s < lift_off + 18.0 and ap.truth.collisions == []
    while ap.t_s < lift_off + 25.0 and not ap.truth.collisions:
        ap.step(ap.t_s + 0.1)
    (hit,) = ap.truth.collisions
    assert hit.obstacle == "cart" and 18.9 <= hit.t_s - lift_off <= 19.1
    assert hit.speed_m_s < 0.1  # hovering, not flying into it
    assert abs(hit.x_m - 50.0) < 0.05 and abs(hit.y_m - 50.0) < 0.05


@pytest.mark.parametrize("seed", range(4))
def test_the_collision_test_skipped_within_its_slack_finds_every_contact_the_full_test_finds(seed) -> None:
    """The 400 Hz collision test is skipped within the slack of the last clear one (sim/sensor.py): along a
    random walk past, into and over obstacles with tops, at changing altitudes, it answers as the full test."""
    from companion.sim.sensor import TrueWorld  # noqa: PLC0415

    world = mission([{"type": "box", "min": [60, 45], "max": [64, 60], "height": 12.0},
                     {"type": "circle", "center": [40, 40], "radius": 3.0, "height": 6.0},
                     {"type": "polygon", "points": [[50, 62], [58, 70], [46, 72]]}])
    skipping, full = TrueWorld(world), TrueWorld(world)
    rng = np.random.default_rng(seed)
    north, east, alt, heading, climb = 0.0, 0.0, 8.0, 0.3, 0.0
    contacts = 0
    for _ in range(20_000):  # 1/400 s steps at 6 m/s, turning every so often
        if rng.random() < 0.01:  # a turn toward one of the obstacles (local north, east of its middle) or anywhere
            to = [(12.0, 2.0), (-10.0, -10.0), (1.0, 18.0)][rng.integers(3)]
            heading = (math.atan2(to[1] - east, to[0] - north) if rng.random() < 0.6
                       else rng.uniform(0.0, 2.0 * math.pi))
            climb = rng.uniform(-1.5, 1.5)
        north, east = north + 0.015 * math.cos(heading), east + 0.015 * math.sin(heading)
        alt = min(max(alt + climb / 400.0, 0.5), 15.0)
        if not (-45.0 < north < 45.0 and -45.0 < east < 45.0):
            heading += math.pi
        full._clear = None  # the reference: the full test at every step
        got, want = skipping.collision(north, east, alt, 0.0), full.collision(north, east, alt, 0.0)
        assert got == want, (north, east, alt)
        contacts += want is not None
    assert contacts > 0  # the walk did touch something: the comparison covered contacts too


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_the_streams_start_again_with_the_take_off_so_its_frames_sample_the_same_climb_whenever_it_came(flavour):
    """A take-off is a MAVSDK call: it reaches the sim wherever the wall clock had it. The frames of the climb (when
    each goes out after the take-off began, and what it says) are the same whenever it came, to the physics step, and
    so is the flight from a setpoint at the same step of it (the 100 Hz controller's cycle starts with the climb): so
    the companion, answering them, switches to OFFBOARD at the same point of the same climb, and flies on the same."""
    STREAMED = ("LOCAL_POSITION_NED", "OBSTACLE_DISTANCE")

    def climb(on_ground_s: float) -> list:
        ap = Autopilot(mission(), flavour, arm_delay_s=0.0)
        ap.step(0.1)
        for msg_id, hz in ((M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0), (M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, 10.0)):
            ap.step(ap.t_s + on_ground_s / 7.0)  # each request whenever it came (MAVSDK's and the companion's)
            assert ack(cmd(ap, M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)) == M.MAV_RESULT_ACCEPTED
        if flavour == "ardupilot":
            assert ack(cmd(ap, M.MAV_CMD_DO_SET_MODE, 1, 4)) == M.MAV_RESULT_ACCEPTED
        assert ack(cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == M.MAV_RESULT_ACCEPTED
        ap.step(ap.t_s + on_ground_s)
        if flavour == "px4":
            ap.params.set("MIS_TAKEOFF_ALT", 10.0)
        takeoff = [NAN] * 7 if flavour == "px4" else [0, 0, 0, 0, 0, 0, 10.0]
        assert ack(cmd(ap, M.MAV_CMD_NAV_TAKEOFF, *takeoff)) == M.MAV_RESULT_ACCEPTED
        start, frames = ap.steps, []
        while ap.steps - start < 3200:  # 7 s of the climb and hold, then 1 s flown sideways (the controller)
            if ap.steps - start == 2800:
                offboard(ap, 5.0, 3.0, -10.0)
            frames += [(ap.steps - start, m.get_type(), getattr(m, "x", None), getattr(m, "z", None))
                       for m in ap.step(ap.t_s + ap.dt_s) if m.get_type() in STREAMED]
        return frames

    first = climb(0.5)
    assert {kind for _, kind, _, _ in first} == {"LOCAL_POSITION_NED", "OBSTACLE_DISTANCE"}
    assert max(x for _, kind, x, _ in first if kind == "LOCAL_POSITION_NED") > 0.1  # it flew sideways
    for later in (0.5025, 0.5333, 1.2371):  # an odd step later, a third of a frame, anywhere
        assert climb(later) == first, later
