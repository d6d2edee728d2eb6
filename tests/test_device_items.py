"""A mission's hardware DO items (a gripper, a servo, a camera, a parachute, ...) reach the autopilot.

What a user relies on: when the mission reaches such an item the companion sends it once as COMMAND_LONG with the
item's parameters, without stopping the setpoint stream; the autopilot's COMMAND_ACK is logged and in the report;
a refusal or no answer after MAVSDK's tries is a warning and the flight goes on to its end. The built-in sim
answers each command as its flavour does (sim/px4.py, sim/ardupilot.py).
"""

import asyncio
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.commands.cli import main
from companion.flight.machine import MachineOptions, Phase
from companion.flight.report import SendStats, build_report
from companion.flight.requests import DEVICE_RETRY_S, DEVICE_TRIES, DeviceRequests
from companion.flight.shell import Flight, FlyOptions
from companion.flight.vocabulary import SendCommand, SendSetpoint
from companion.link.ids import COMPANION_COMPONENT
from companion.sim.autopilot import Autopilot
from companion.sim.shell import SimShell
from companion.world.load import load_mission
from companion.world.mission import DeviceCommand
from tests.conftest import MISSIONS, free_port
from tests.test_flight import Vehicle, mission, wire

GRIPPER, SERVO, PARACHUTE, AUX = M.MAV_CMD_DO_GRIPPER, M.MAV_CMD_DO_SET_SERVO, M.MAV_CMD_DO_PARACHUTE, \
    M.MAV_CMD_DO_AUX_FUNCTION
RELEASE = [1, 0, 0, 0, 0, 0, 0]  # gripper 1, GRIPPER_ACTION_RELEASE
FLAG_DOWN = [9, 1100, 0, 0, 0, 0, 0]  # servo output 9 to 1100 us

# -- the machine, fed by the scripted ideal vehicle of tests/test_flight.py ------------------------------------------


def delivery(*commands):
    """Two waypoints, a 3 s hold at the first, then `commands` (command, params) on the leg to the second."""
    leg = [{"kind": "command", "command": c, "params": p, "source": f"line {4 + k}"} for k, (c, p) in
           enumerate(commands)]
    return mission(waypoints=[[20, 0], [20, 10]], tasks=[{"hold": 3, "source": "line 3"}, {"leg": leg}],
                   world={"bounds": [[-10, -10], [40, 30]], "obstacles": []})


def fly(m, answer, limit=4000):
    """The flight to its last waypoint; `answer(command)` is the vehicle's MAV_RESULT for each COMMAND_LONG it
    gets (None: no COMMAND_ACK), fed back before the next position."""
    v = Vehicle(m=m, options=MachineOptions(known_map=True))
    v.offboard()
    seen = len(v.out)
    for _ in range(limit):
        if v.phase not in (Phase.FLYING, Phase.HOLDING):
            break
        v.fly_step()
        for a in v.out[seen:]:
            if isinstance(a, SendCommand) and a.command in (GRIPPER, SERVO) and \
                    (result := answer(a.command)) is not None:
                v.feed(M.MAVLink_command_ack_message(a.command, result, 0, 0, 255, COMPANION_COMPONENT), dt=0.01)
        seen = len(v.out)
    assert v.phase is Phase.FINISHING, v.said()
    return v


def sent(v, command):
    """The COMMAND_LONGs of `command` the machine sent, with the vehicle time each went out."""
    times, t = [], 0.0
    for a in v.out:
        if isinstance(a, SendSetpoint):
            t = a.setpoint.tag_ms / 1000
        if isinstance(a, SendCommand) and a.command == command:
            times.append((t, a.params))
    return times


def report_of(v):
    return build_report(v.machine, SendStats(), connect="scripted", speedup=1.0).device_commands


def test_a_device_command_goes_out_once_with_its_params_when_its_item_is_reached_and_its_ack_is_logged():
    v = fly(delivery((GRIPPER, RELEASE)), lambda c: M.MAV_RESULT_ACCEPTED)
    (t, params), = sent(v, GRIPPER)  # once: it was answered
    assert params == tuple(float(p) for p in RELEASE)
    (reached_t, _), = v.machine.nav.items.commands
    assert abs(t - reached_t) <= 0.06  # with the position that reached it (after the hold), not later
    assert "MAV_CMD_DO_GRIPPER (211) (line 4, after waypoint 1): accepted by the autopilot" in v.said()
    (r,) = report_of(v)
    assert (r.command, r.where, r.tries, r.result) == ("MAV_CMD_DO_GRIPPER (211)", "line 4, after waypoint 1", 1,
                                                       "ACCEPTED")
    assert r.params == [float(p) for p in RELEASE] and "WARNING" not in v.said()


@pytest.mark.parametrize("refusal", [M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED, M.MAV_RESULT_FAILED])
def test_a_refused_device_command_is_a_warning_and_the_flight_goes_on_to_its_end(refusal):
    v = fly(delivery((GRIPPER, RELEASE), (SERVO, FLAG_DOWN)),
            lambda c: refusal if c == GRIPPER else M.MAV_RESULT_ACCEPTED)
    name = M.enums["MAV_RESULT"][refusal].name.removeprefix("MAV_RESULT_")
    assert f"WARNING: MAV_CMD_DO_GRIPPER (211) (line 4, after waypoint 1) refused by the autopilot: {name}; the " \
           "flight goes on" in v.said()
    assert len(sent(v, GRIPPER)) == 1 and len(sent(v, SERVO)) == 1  # a refusal is an answer: not asked again
    assert [(r.command, r.result) for r in report_of(v)] == [("MAV_CMD_DO_GRIPPER (211)", name),
                                                             ("MAV_CMD_DO_SET_SERVO (183)", "ACCEPTED")]
    assert v.machine.record.waypoints_reached == 2  # flown on to the last waypoint, and finishing
    v.done(v.runs()[-1])
    v.land()
    assert v.machine.ending.phase is Phase.FINISHED and v.machine.ending.exit_code == 0


def test_a_lost_ack_is_asked_again_as_mavsdk_asks_then_reported_unanswered_and_the_setpoints_never_stop():
    v = fly(delivery((GRIPPER, RELEASE), (SERVO, FLAG_DOWN)), lambda c: None if c == GRIPPER else
            M.MAV_RESULT_ACCEPTED)
    tries = sent(v, GRIPPER)
    assert len(tries) == DEVICE_TRIES and all(p == tuple(float(x) for x in RELEASE) for _, p in tries)
    # each try again counts itself in COMMAND_LONG's confirmation, as MAVLink's command protocol asks
    assert [a.confirmation for a in v.out if isinstance(a, SendCommand) and a.command == GRIPPER] == \
        list(range(DEVICE_TRIES))
    gaps = [b - a for (a, _), (b, _) in zip(tries, tries[1:], strict=False)]
    assert all(abs(g - DEVICE_RETRY_S) <= 0.06 for g in gaps), gaps  # in vehicle time, MAVSDK's 0.5 s
    assert f"MAV_CMD_DO_GRIPPER (211) (line 4, after waypoint 1) unanswered after {DEVICE_TRIES} tries in 1.5 s" \
        in v.said()
    gripper, servo = report_of(v)
    assert (gripper.result, gripper.tries, servo.result, servo.tries) == ("unanswered", 3, "ACCEPTED", 1)
    # the stream went on while the answer was waited for: every position of those 1.5 s has its setpoint
    first, last = tries[0][0], tries[-1][0] + DEVICE_RETRY_S
    positions = {round(t * 1000) for t, *_ in v.machine.record.track if first <= t <= last}
    answered = {a.setpoint.tag_ms for a in v.out if isinstance(a, SendSetpoint)}
    assert len(positions) >= 10 and positions <= answered


def test_a_second_command_of_the_same_kind_waits_for_the_first_answer_which_names_only_the_command():
    answers = iter([None, None, None, M.MAV_RESULT_ACCEPTED])  # the first gripper command lost three times
    v = fly(delivery((GRIPPER, RELEASE), (GRIPPER, [1, 1, 0, 0, 0, 0, 0])),
            lambda c: next(answers, M.MAV_RESULT_ACCEPTED))
    release, grab = report_of(v)
    assert (release.result, release.tries, grab.result, grab.tries) == ("unanswered", 3, "ACCEPTED", 1)
    params = [p[1] for _, p in sent(v, GRIPPER)]
    assert params == [0.0, 0.0, 0.0, 1.0]  # the grab went out only once the release was given up


def test_an_in_progress_answer_stops_the_tries_and_the_final_answer_settles_the_command():
    requests = DeviceRequests([])
    requests.reached(10.0, DeviceCommand(kind="command", command=GRIPPER, params=RELEASE, source="line 4"),
                     "line 4, after waypoint 1")
    assert [s.command for s in requests.due(10.0)[0]] == [GRIPPER]

    def ack(result):
        return wire(M.MAVLink_command_ack_message(GRIPPER, result, 0, 0, 255, COMPANION_COMPONENT))
    assert requests.saw(ack(M.MAV_RESULT_IN_PROGRESS), 1, 10.2).result is None
    assert requests.due(10.0 + 4 * DEVICE_RETRY_S) == ([], [])  # the gripper is at it: not asked again, not given up
    assert requests.saw(ack(M.MAV_RESULT_ACCEPTED), 2, 12.0) is None  # another system's answer
    (r,) = requests.requests
    assert requests.saw(ack(M.MAV_RESULT_ACCEPTED), 1, 12.5) is r and (r.result, r.tries, r.answered_t_s) == \
        ("ACCEPTED", 1, 12.5)


# -- the built-in sim answers as each flavour does --------------------------------------------------------------------


def answer(flavour, command, params, **sim_params):
    """The sim's COMMAND_ACK result (None: no COMMAND_ACK) and its STATUSTEXTs, for one COMMAND_LONG."""
    autopilot = Autopilot(load_mission(MISSIONS / "delivery.plan"), flavour, params=sim_params)
    mav = M.MAVLink(None, srcSystem=255, srcComponent=COMPANION_COMPONENT)
    msg = mav.parse_buffer(M.MAVLink_command_long_message(1, 1, command, 0, *params).pack(mav))[0]
    out = autopilot.handle(msg, 0.0)
    acks = [m.result for m in out if m.get_type() == "COMMAND_ACK"]
    assert len(acks) <= 1 and all(m.target_component == COMPANION_COMPONENT for m in out
                                  if m.get_type() == "COMMAND_ACK")
    return (acks[0] if acks else None), [m.text for m in out if m.get_type() == "STATUSTEXT"]


@pytest.mark.parametrize("command, params, sim_params, result, texts", [
    # Commander leaves DO_GRIPPER to payload_deliverer, which runs with PD_GRIPPER_EN: without it no one answers
    (GRIPPER, RELEASE, {}, None, []),
    (GRIPPER, RELEASE, {"PD_GRIPPER_EN": 1}, M.MAV_RESULT_ACCEPTED, []),
    (M.MAV_CMD_DO_DIGICAM_CONTROL, [0, 0, 0, 0, 1, 0, 0], {"TRIG_MODE": 1}, M.MAV_RESULT_ACCEPTED, []),
    (M.MAV_CMD_DO_MOUNT_CONTROL, [-45, 0, 0, 0, 0, 0, 2], {}, None, []),
    # no handler on the autopilot: Commander's default
    (SERVO, FLAG_DOWN, {}, M.MAV_RESULT_UNSUPPORTED, []),
    (M.MAV_CMD_DO_SET_RELAY, [0, 1, 0, 0, 0, 0, 0], {}, M.MAV_RESULT_UNSUPPORTED, []),
    (PARACHUTE, [2, 0, 0, 0, 0, 0, 0], {}, M.MAV_RESULT_UNSUPPORTED, []),
    (M.MAV_CMD_IMAGE_START_CAPTURE, [0, 0, 1, 0, 0, 0, 0], {}, M.MAV_RESULT_UNSUPPORTED, []),
])
def test_px4_answers_device_commands_as_its_commander_and_modules_do(command, params, sim_params, result, texts):
    assert answer("px4", command, params, **sim_params) == (result, texts)


@pytest.mark.parametrize("command, params, sim_params, result, texts", [
    (GRIPPER, RELEASE, {}, M.MAV_RESULT_FAILED, []),  # no gripper fitted: GRIP_ENABLE 0
    (GRIPPER, RELEASE, {"GRIP_ENABLE": 1}, M.MAV_RESULT_ACCEPTED, []),
    (GRIPPER, [1, 5, 0, 0, 0, 0, 0], {"GRIP_ENABLE": 1}, M.MAV_RESULT_FAILED, []),  # no such action
    (SERVO, FLAG_DOWN, {}, M.MAV_RESULT_ACCEPTED, []),
    (SERVO, [3, 1500, 0, 0, 0, 0, 0], {}, M.MAV_RESULT_FAILED, ["ServoRelayEvent: Channel 3 is already in use"]),
    (M.MAV_CMD_DO_SET_RELAY, [0, 1, 0, 0, 0, 0, 0], {}, M.MAV_RESULT_ACCEPTED, []),
    (PARACHUTE, [2, 0, 0, 0, 0, 0, 0], {}, M.MAV_RESULT_ACCEPTED, ["Parachute: Not enabled"]),
    (PARACHUTE, [2, 0, 0, 0, 0, 0, 0], {"CHUTE_ENABLED": 1}, M.MAV_RESULT_ACCEPTED, []),
    (AUX, [41, 2, 0, 0, 0, 0, 0], {}, M.MAV_RESULT_ACCEPTED, []),
    (AUX, [41, 3, 0, 0, 0, 0, 0], {}, M.MAV_RESULT_DENIED, []),  # a switch has positions 0-2
    (M.MAV_CMD_DO_MOUNT_CONTROL, [-45, 0, 0, 0, 0, 0, 2], {}, M.MAV_RESULT_FAILED, []),  # no mount: MNT1_TYPE 0
    (M.MAV_CMD_IMAGE_START_CAPTURE, [0, 0, 1, 0, 0, 0, 0], {"CAM1_TYPE": 1}, M.MAV_RESULT_ACCEPTED, []),
])
def test_ardupilot_answers_device_commands_as_arducopter_does(command, params, sim_params, result, texts):
    assert answer("ardupilot", command, params, **sim_params) == (result, texts)


# -- the shipped delivery, flown against the built-in sim ------------------------------------------------------------


def test_the_delivery_example_is_the_same_mission_as_plan_and_as_waypoints_with_its_release_after_the_drop_hold():
    plan, waypoints = load_mission(MISSIONS / "delivery.plan"), load_mission(MISSIONS / "delivery.waypoints")
    assert all(math.dist(a, b) < 0.01 for a, b in zip(plan.waypoints, waypoints.waypoints, strict=True))
    for m in (plan, waypoints):
        assert m.altitudes == [15, 8, 15, 15] and m.tasks[1].hold == 5
        assert [(a.command, a.params) for a in m.tasks[2].leg] == [(GRIPPER, [1, 0, 0, 0, 0, 0, 0]),
                                                                  (SERVO, [9, 1100, 0, 0, 0, 0, 0])]


@pytest.mark.flight
@pytest.mark.parametrize("flavour, suffix, sim_params, results", [
    ("px4", ".plan", {}, ["unanswered", "UNSUPPORTED"]),  # PX4's defaults: no payload deliverer, no servo command
    ("ardupilot", ".waypoints", {"GRIP_ENABLE": 1}, ["ACCEPTED", "ACCEPTED"]),
])
async def test_the_delivery_flies_against_the_built_in_sim_and_reports_the_autopilots_answers(
        tmp_path, flavour, suffix, sim_params, results):
    m = load_mission(MISSIONS / f"delivery{suffix}")
    port = free_port()
    sim = await SimShell.start(m, flavour, out=[f"udpout:127.0.0.1:{port}"], speedup=20.0, lockstep=True,
                               arm_delay_s=1.0, params=sim_params)
    try:
        options = FlyOptions(url=f"udpin://127.0.0.1:{port}", speedup=None, lockstep=True, echo=False,
                             machine=MachineOptions(where="the built-in sim"), log=tmp_path / "delivery.tlog",
                             mission_file=f"delivery{suffix}")
        flight = Flight(m, options)
        code = await asyncio.wait_for(flight.run(), 300)
    finally:
        await sim.stop()
    report = flight.report
    assert code == 0 and report.reached and report.waypoints_reached == 4, report.reason
    assert [(r.command, r.result) for r in report.device_commands] == list(zip(
        ["MAV_CMD_DO_GRIPPER (211)", "MAV_CMD_DO_SET_SERVO (183)"], results, strict=True))
    assert [r.tries for r in report.device_commands] == [3 if r == "unanswered" else 1 for r in results]
    # sent after the 5 s hold over the drop point, at 8 m
    hold_end = max(t for t, text in flight.machine.record.events if "holding 5 s at waypoint 2" in text) + 5.0
    assert all(abs(r.reached_t_s - hold_end) < 0.5 for r in report.device_commands)
    assert main(["replay", str(tmp_path / "delivery.tlog"), "--check"]) == 0


@pytest.mark.flight
def test_the_delivery_guarded_on_px4_is_refused_at_upload_in_one_line_naming_the_servo_item(capsys):
    # real PX4 (mavlink_mission.cpp parse_mavlink_mission_item) has no DO_SET_SERVO among its mission commands:
    # MISSION_ACK MAV_MISSION_UNSUPPORTED at that item and the upload ends there, as the sim's PX4 flavour does.
    # The refusal is not tried again (a retry's answer, while the vehicle closed the first, could hide it)
    code = main(["fly", str(MISSIONS / "delivery.plan"), "--guard", "--speedup", "max", "--no-log", "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1, err
    assert "MAV_MISSION_UNSUPPORTED" in err[0] and "item 4 of 7 (MAV_CMD_DO_SET_SERVO (183))" in err[0]
    assert "DO_SET_ACTUATOR (187)" in err[0] and "Traceback" not in err[0]
