"""The lockstep gate (sim/lockstep.py), socket-free: it is handed vehicle and wall times and says how far the sim
may advance, and whose answers count. Every check counts vehicle time; the wall times are made up."""

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.link.codec import codec, encode
from companion.sim.autopilot import Autopilot
from companion.sim.flavour import AutopilotState
from companion.sim.lockstep import Lockstep
from companion.sim.shell import SimShell
from companion.world.mission import parse_mission


def in_control(gate: Lockstep, t_s: float = 10.0) -> Lockstep:
    """A gate whose companion streams: a setpoint just arrived and the sim is in offboard."""
    gate.setpoint_received(int(t_s * 1000), t_s)
    return gate


def test_in_control_it_advances_only_once_the_last_position_is_answered():
    gate = in_control(Lockstep())
    assert gate.target(10.0, 0.0, offboard=True) == math.inf  # answered: on to the next position at once
    gate.position_sent(10_033, 0.0)
    assert gate.waiting(10.033, offboard=True)
    assert gate.target(10.033, 0.01, offboard=True) == 10.033  # held where it is
    assert gate.target(10.033, 0.3, offboard=True) == 10.033  # still held: the guard is 0.5 s of wall time
    gate.setpoint_received(10_000, 10.033)  # an answer to an older position does not count
    assert gate.waiting(10.033, offboard=True)
    gate.setpoint_received(10_033, 10.033)
    assert not gate.waiting(10.033, offboard=True)
    assert gate.target(10.033, 0.31, offboard=True) == math.inf


def test_an_answer_to_a_later_position_answers_the_earlier_ones_too():
    gate = in_control(Lockstep())
    gate.position_sent(10_033, 0.0)
    gate.setpoint_received(10_066, 10.033)  # (a companion answers the newest position it has)
    assert not gate.waiting(10.033, offboard=True)


def test_a_cap_paces_the_answered_sim_on_the_wall_clock_and_never_bursts_after_a_wait():
    gate = in_control(Lockstep(speedup=20.0))
    assert gate.target(10.0, 100.0, offboard=True) == pytest.approx(10.0)  # the pace starts from now
    assert gate.target(10.0, 100.01, offboard=True) == pytest.approx(10.2)  # 20 x 10 ms
    gate.position_sent(10_200, 100.01)
    assert gate.target(10.2, 100.3, offboard=True) == 10.2  # 0.29 s of wall time waiting for the answer
    gate.setpoint_received(10_200, 10.2)
    assert gate.target(10.2, 100.3, offboard=True) == pytest.approx(10.2)  # from the answer on, not before
    assert gate.target(10.2, 100.31, offboard=True) == pytest.approx(10.4)


def test_the_guard_lets_the_sim_advance_at_1x_when_no_answer_comes_and_the_failsafe_can_fire():
    gate = in_control(Lockstep(guard_s=0.5))
    gate.position_sent(10_033, 5.0)  # the wait begins (wall 5.0)
    t = 10.033
    assert gate.target(t, 5.0, offboard=True) == t
    assert gate.target(t, 5.49, offboard=True) == t
    assert gate.guard_due_s(5.49) == pytest.approx(0.01)
    assert gate.target(t, 5.5, offboard=True) == pytest.approx(t)  # the guard trips: 1x from now
    assert gate.guard_trips == 1 and gate.guard_due_s(5.5) is None
    assert gate.target(t, 5.6, offboard=True) == pytest.approx(t + 0.1)
    gate.position_sent(10_066, 5.6)  # stepping on at 1x, the sim sends the next positions: no new hold
    assert gate.target(10.066, 5.65, offboard=True) == pytest.approx(t + 0.15)
    # the sim steps on at 1x; once no setpoint came for STREAMING_S of vehicle time the companion is no
    # longer in control (PX4's offboard-loss failsafe fires then) and the sim runs at its free pace
    t2 = 10.0 + gate.streaming_s + 0.01
    assert not gate.in_control(t2, offboard=True)
    assert not gate.waiting(t2, offboard=True)
    assert gate.guard_trips == 1


def test_the_guard_ends_when_the_newest_position_is_answered():
    gate = in_control(Lockstep(guard_s=0.5))
    gate.position_sent(10_033, 0.0)
    gate.target(10.033, 0.0, offboard=True)
    gate.target(10.033, 0.6, offboard=True)  # tripped
    gate.position_sent(10_066, 0.63)  # the sim stepped on at 1x and sent the next position
    gate.setpoint_received(10_066, 10.066)
    assert gate.target(10.066, 0.7, offboard=True) == math.inf
    gate.position_sent(10_100, 0.71)
    assert gate.target(10.1, 0.71, offboard=True) == 10.1  # a new wait: held again, its own guard
    assert gate.guard_due_s(0.71) == pytest.approx(0.5)


def test_before_offboard_it_does_not_wait_but_runs_on_the_wall_clock_at_a_finite_pace():
    gate = Lockstep(speedup=math.inf, free_speedup=20.0)
    gate.position_sent(1_000, 50.0)  # positions stream from boot; nobody answers them before offboard
    assert not gate.waiting(1.0, offboard=False)
    assert gate.target(1.0, 50.0, offboard=False) == pytest.approx(1.0)
    assert gate.target(1.0, 50.01, offboard=False) == pytest.approx(1.2)
    # streaming setpoints in Hold (before the switch to OFFBOARD) do not gate either
    gate.setpoint_received(1_000, 1.0)
    assert not gate.waiting(1.2, offboard=False)


def test_armed_on_the_ground_it_runs_at_1x_so_a_slow_take_off_call_does_not_disarm_the_vehicle():
    gate = Lockstep(speedup=math.inf, free_speedup=20.0)
    gate.target(3.0, 10.0, offboard=False, armed_on_ground=True)
    assert gate.target(3.0, 10.1, offboard=False, armed_on_ground=True) == pytest.approx(3.1)


def test_a_numeric_speedup_caps_the_free_pace_too():
    gate = Lockstep(speedup=5.0, free_speedup=20.0)
    gate.target(0.0, 0.0, offboard=False)
    assert gate.target(0.0, 0.01, offboard=False) == pytest.approx(0.05)


def test_the_autopilots_own_take_off_and_landing_run_as_fast_as_the_machine_allows_within_a_cap():
    gate = Lockstep(speedup=math.inf, free_speedup=20.0)
    assert gate.target(3.0, 10.0, offboard=False, manoeuvre=True) == math.inf  # the shell steps on at once
    capped = Lockstep(speedup=5.0, free_speedup=20.0)
    capped.target(3.0, 10.0, offboard=False, manoeuvre=True)
    assert capped.target(3.0, 10.04, offboard=False, manoeuvre=True) == pytest.approx(3.2)
    # armed on the ground (a take-off asked, not begun) and the wall's pace (a blackout) still win
    assert gate.target(3.0, 10.0, offboard=False, armed_on_ground=True, manoeuvre=True) == pytest.approx(3.0)
    assert gate.target(3.0, 10.1, offboard=False, slow=True, manoeuvre=True) == pytest.approx(3.1)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_the_sim_asks_the_gate_for_the_unbounded_pace_in_take_off_and_landing_only(flavour):
    """The shell's wiring, socket-free: the gate hears manoeuvre in TAKEOFF, LAND and LANDED, and in no other
    phase, and the shell then steps its whole step cap in one go."""
    mission = parse_mission({"name": "t", "start": [50, 50], "waypoints": [[90, 50]], "altitude": 5.0,
                             "world": {"bounds": [[0, 0], [100, 100]], "obstacles": []}})
    shell = SimShell(Autopilot(mission, flavour, arm_delay_s=0.0), speedup=math.inf, lockstep=True)
    asked, real = [], shell.lockstep.target
    shell.lockstep.target = lambda *a, **kw: asked.append(kw["manoeuvre"]) or real(*a, **kw)
    for phase in AutopilotState:
        shell.autopilot.phase, before = phase, shell.autopilot.t_s
        target = shell._advance(0.0)
        own = phase in (AutopilotState.TAKEOFF, AutopilotState.LAND, AutopilotState.LANDED)
        assert asked[-1] is own, phase
        if own:
            assert target == math.inf and shell.autopilot.t_s == pytest.approx(before + 0.25), phase


def test_offboard_without_setpoints_is_not_control():
    gate = Lockstep()
    gate.position_sent(5_000, 0.0)
    assert not gate.waiting(5.0, offboard=True)  # ArduPilot enters GUIDED at the end of its take-off


@pytest.mark.parametrize("bad", [{"speedup": 0.0}, {"free_speedup": -1.0}, {"guard_s": 0.0}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError):
        Lockstep(**bad)


def test_a_forged_tag_ahead_of_the_vehicle_clock_answers_nothing():
    # issue 23.5: one datagram tagged 4294967295 answered every position to come, and the sim ran away from
    # the companion until PX4's offboard-loss failsafe fired
    gate = Lockstep()
    assert gate.setpoint_received(10_000, 10.0, "companion", clock_ms=10_000)
    gate.position_sent(10_033, 0.0)
    assert not gate.setpoint_received(4_294_967_295, 10.033, "companion", clock_ms=10_033)
    assert gate.waiting(10.033, offboard=True) and gate.refused == 1
    assert gate.setpoint_received(10_033, 10.033, "companion", clock_ms=10_033)
    gate.position_sent(10_066, 0.01)
    assert gate.waiting(10.066, offboard=True)  # the next position waits for its own answer


def test_only_the_sender_in_control_drives_the_gate_until_it_stops_streaming():
    gate = Lockstep()
    gate.setpoint_received(10_000, 10.0, ("link", 1), clock_ms=10_000)
    gate.position_sent(10_033, 0.0)
    assert not gate.setpoint_received(10_033, 10.033, ("link", 200), clock_ms=10_033)  # another system id
    assert not gate.setpoint_received(10_033, 10.033, ("other link", 1), clock_ms=10_033)  # another peer
    assert gate.waiting(10.033, offboard=True) and gate.controller == ("link", 1) and gate.refused == 2
    assert gate.setpoint_received(10_033, 10.033, ("link", 1), clock_ms=10_033)
    assert not gate.waiting(10.033, offboard=True)
    # the companion died: once its setpoints stopped for STREAMING_S, whoever streams now is in control
    t = 10.033 + gate.streaming_s + 0.01
    assert gate.setpoint_received(int(t * 1000), t, ("other link", 1), clock_ms=int(t * 1000))
    assert gate.controller == ("other link", 1)


def test_the_sim_keys_the_gate_by_link_peer_and_system_id_and_bounds_tags_by_its_clock():
    # the shell's wiring, socket-free: bytes handed to its protocol as the links would
    mission = parse_mission({"name": "t", "start": [50, 50], "waypoints": [[90, 50]], "altitude": 5.0,
                             "world": {"bounds": [[0, 0], [100, 100]], "obstacles": []}})
    ap = Autopilot(mission, "px4", arm_delay_s=0.0)
    ap.step(10.0)
    shell = SimShell(ap, speedup=math.inf, lockstep=True)
    gate = shell.lockstep

    def setpoint(sysid: int, tag_ms: int) -> bytes:
        return encode(codec(sysid, 196), M.MAVLink_set_position_target_local_ned_message(
            tag_ms, 1, 1, M.MAV_FRAME_LOCAL_NED, 3576, 0, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0))

    companion, stranger = ("udpin", ("127.0.0.1", 14540)), ("udpin", ("127.0.0.1", 40000))
    shell.protocol.receive(companion, setpoint(1, 10_000))
    assert gate.controller == (companion, 1) and gate.answered_ms == 10_000
    shell.protocol.receive(stranger, setpoint(200, 4_294_967_295))  # the probe of issue 23.5
    shell.protocol.receive(stranger, setpoint(200, 10_000))
    shell.protocol.receive(companion, setpoint(1, 10_001))  # ahead of the clock, even from the companion
    assert gate.answered_ms == 10_000 and gate.refused == 3 and gate.controller == (companion, 1)
    assert shell.stats()["lockstep_refused"] == 3
    assert shell.protocol.stats.setpoints == 4  # the autopilot itself still hears them all
