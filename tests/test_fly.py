"""`companion fly` end to end: the built-in sim on one side, the real companion on the other, loopback UDP.

Flights run in lockstep (as `companion fly` wires the built-in sim by default): in offboard the sim steps on
only once the companion has answered its last position, at most SPEEDUP x real time. Every check is on what the
sim's ground truth, the report and the log say, in vehicle time; no outcome depends on how fast this machine
is. Each flight that writes a log is re-checked with `companion replay --check`, whichever way it ended.
"""

import asyncio
import dataclasses
import errno
import gc
import json
import math
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.commands.cli import main
from companion.flight.shell import Flight, FlyOptions
from companion.flight.vocabulary import MachineOptions, Phase
from companion.planner import offline
from companion.sim.shell import SimShell
from companion.world import geometry
from companion.world.load import load_mission
from tests.conftest import MISSIONS, free_port
from tests.test_tlog import FillingDisk

SPEEDUP = 10.0  # a cap: in lockstep the sim runs no faster than this, and no faster than the companion answers


class Run:
    """One flight of the companion against an in-process built-in sim (as `companion fly` wires them)."""

    def __init__(self, name, tmp_path=None, flavour="px4", params=None, vehicle_port=None, lockstep=True, **machine):
        self.mission = load_mission(MISSIONS / f"{name}.json")
        self.name, self.flavour, self.params, self.tmp_path = name, flavour, params, tmp_path
        self.port = free_port()  # where the companion listens
        self.vehicle_port = vehicle_port or self.port  # where the sim sends (a proxy may sit between)
        self.log = tmp_path / f"{name}.tlog" if tmp_path else None
        self.lockstep = lockstep
        self.options = FlyOptions(url=f"udpin://127.0.0.1:{self.port}", speedup=None if lockstep else SPEEDUP,
                                  lockstep=lockstep, inline_machine=lockstep, echo=False,  # as fly_builtin
                                  machine=MachineOptions(where="the built-in sim", **machine), log=self.log,
                                  mission_file=str(MISSIONS / f"{name}.json"))
        self.sim = self.flight = self.task = None

    async def start(self):
        extra = {"params": self.params} if self.params else {}
        self.sim = await SimShell.start(self.mission, self.flavour, out=[f"udpout:127.0.0.1:{self.vehicle_port}"],
                                        speedup=SPEEDUP, arm_delay_s=1.0, lockstep=self.lockstep, **extra)
        self.flight = Flight(self.mission, self.options)
        self.task = asyncio.create_task(self.flight.run())
        return self

    async def wait_phase(self, *phases, timeout_s=120.0):
        await wait_for(lambda: self.flight.machine.phase in phases or self.task.done(), timeout_s)
        assert self.flight.machine.phase in phases, self.flight.machine.record.events[-5:]

    async def end(self, timeout_s=300.0):
        try:
            code = await asyncio.wait_for(self.task, timeout_s)
        finally:
            await self.sim.stop()
        assert code == self.flight.report.exit_code
        return self.flight.report

    def replay_check(self):
        assert main(["replay", str(self.log), "--check"]) == 0


async def wait_for(predicate, timeout_s=60.0):
    async def poll():
        while not predicate():
            await asyncio.sleep(0.02)
    await asyncio.wait_for(poll(), timeout_s)


class GroundStation:
    """A pymavlink ground station on a link of the sim's own (sysid 255, as QGroundControl)."""

    def __init__(self, port):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)

    async def connect(self):
        def hello():
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)
            return self.conn.wait_heartbeat(timeout=10)
        assert await asyncio.to_thread(hello) is not None

    def command(self, command, *params):
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, command, 0, *p)

    def close(self):
        self.conn.close()


async def with_gcs(run):
    port = free_port()
    await run.sim.add_link(f"udpin:127.0.0.1:{port}")
    gcs = GroundStation(port)
    await gcs.connect()
    return gcs


# -- the paper's missions and the trap, both flavours ---------------------------------------------

@pytest.mark.flight
# ArduPilot's paper-fig6 flies in every run in the reliability flights (20 % loss, a separate sim)
@pytest.mark.parametrize("name, flavour, lockstep", [
    ("paper-fig6", "px4", True), pytest.param("paper-fig6", "ardupilot", True, marks=pytest.mark.slow),
    # free on the wall clock, so its setpoint-gap check depends on the machine's speed: `slow`, run by hand
    pytest.param("paper-fig7", "px4", False, marks=pytest.mark.slow),
    # test_reliability flies ArduPilot's concave-trap (20 % loss) in every run
    pytest.param("concave-trap", "ardupilot", True, marks=pytest.mark.slow)])
async def test_missions_are_reached_without_collision_and_replay_agrees(name, flavour, lockstep, tmp_path):
    run = await Run(name, tmp_path, flavour, lockstep=lockstep).start()
    report = await run.end()
    assert report.exit_code == 0, report.reason
    assert report.reached and report.ending == "finished" and report.vehicle_state == "landed and disarmed"
    assert report.waypoints_reached == report.waypoints
    assert run.sim.truth.collisions == []
    assert report.min_clearance_m >= run.mission.vehicle.radius
    assert report.astar_runs >= 1  # the obstacle was met and passed with the local planner
    # a steady stream: well above the 2 Hz PX4 needs, never a gap as long as its COM_OF_LOSS_T (1 s), and the
    # sim's offboard-loss failsafe never fired (in the sim's own clock, which slips with a loaded machine)
    assert report.setpoint_rate_hz >= 10.0 and report.max_setpoint_gap_s < 1.0
    assert not any("offboard loss" in c.reason for c in run.sim.truth.mode_changes)
    if lockstep:
        assert 0 < report.speedup <= SPEEDUP * 1.1  # measured: the cap, or what the slower side allowed
    else:
        assert report.speedup == SPEEDUP  # given
    assert report.dropped == {} and report.foreign_datagrams == 0
    assert run.sim.truth.mode_changes[-1].to_phase == "disarmed"
    # on the wire: position + velocity feed-forward (type_mask 3520) in flight, the velocity along the path
    conn = mavutil.mavlink_connection(str(run.log))
    sent = []
    while (m := conn.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        sent.append(m)
    flying = [m for m in sent if math.hypot(m.vx, m.vy) > 0.0]
    assert {m.type_mask for m in flying} == {3520} and len(flying) > 0.5 * len(sent)
    assert max(math.hypot(m.vx, m.vy) for m in flying) > 0.8 * run.mission.vehicle.max_speed
    run.replay_check()


@pytest.mark.flight
@pytest.mark.slow
@pytest.mark.parametrize("name, flavour", [("long-wall", "px4"), ("u-trap", "ardupilot"), ("zigzag", "px4"),
                                           ("narrow-passage", "ardupilot"), ("open-leg", "px4")])
async def test_the_flight_quality_missions_are_reached_with_the_defaults(name, flavour, tmp_path):
    run = await Run(name, tmp_path, flavour).start()
    report = await run.end(timeout_s=600.0)
    assert report.exit_code == 0 and report.reached, report.reason
    assert run.sim.truth.collisions == [] and not report.collided
    m = run.mission
    assert report.min_clearance_m >= m.vehicle.radius + m.planner.safety_margin / 2
    if name == "open-leg":  # 300 m in the open: at max_speed most of the way
        assert report.max_speed_m_s >= 0.95 * m.vehicle.max_speed
        assert report.mean_speed_m_s >= 0.85 * m.vehicle.max_speed
    run.replay_check()


@pytest.mark.flight
async def test_report_agrees_with_the_sims_ground_truth_in_vehicle_time(tmp_path):
    run = await Run("wall-gap", tmp_path).start()
    report = await run.end()
    assert report.exit_code == 0
    offboard = [s for s in run.sim.truth.samples if s.phase == "offboard"]
    truth_track = [(s.x_m, s.y_m) for s in offboard]
    assert report.path_length_m == pytest.approx(geometry.path_length(truth_track), rel=0.05)
    assert report.min_clearance_m == pytest.approx(geometry.min_clearance(run.mission.shapes(), truth_track), abs=0.2)
    # the sim's clock, not the wall's: flight time in simulated seconds, from offboard to the last waypoint;
    # the sim stays in offboard until the land command arrives (one MAVSDK round trip later)
    truth_s = offboard[-1].t_s - offboard[0].t_s
    assert truth_s - 3.0 <= report.flight_time_s <= truth_s + 0.5
    assert math.dist(truth_track[-1], run.mission.waypoints[-1]) < 1.0
    sidecar = json.loads(run.log.with_suffix(".json").read_text())
    assert sidecar["report"] == report.model_dump(mode="json")
    conn = mavutil.mavlink_connection(str(run.log))  # pymavlink reads the log, journal records included
    kinds = set()
    while (m := conn.recv_match()) is not None:
        kinds.add(m.get_type())
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "OBSTACLE_DISTANCE", "SET_POSITION_TARGET_LOCAL_NED",
            "NAMED_VALUE_INT"} <= kinds



@pytest.mark.flight
@pytest.mark.slow  # 11 s; a second flight flies in every run (from where the first landed), Hold-first in SITL
async def test_a_second_flight_on_the_same_px4_selects_hold_first_and_is_reached_too(tmp_path):
    # PX4 goes back to OFFBOARD when it disarms after an offboard flight, and will not arm there unfed: the
    # companion must pick Hold before it arms, as it does on a real PX4 SITL that stays up between flights
    run = await Run("narrow-passage", tmp_path, on_finish="return").start()
    try:
        first = await asyncio.wait_for(run.task, 300.0)
        assert first == 0 and run.flight.report.reached
        assert run.sim.autopilot.phase == "disarmed" and run.sim.autopilot.mode == "offboard"
        said = [text for _, text in run.flight.machine.record.events]
        assert "vehicle mode OFFBOARD, disarmed: PX4 goes back to the last mode chosen when it disarms" in said
        machine = dataclasses.replace(run.options.machine, on_finish="land")
        options = dataclasses.replace(run.options, log=tmp_path / "second.tlog", machine=machine)
        second = Flight(run.mission, options)
        code = await asyncio.wait_for(second.run(), 300.0)
        assert code == 0, (second.report.reason, "\n".join(f"{t:.3f} {e}" for t, e in second.machine.record.events))
    finally:
        await run.sim.stop()
    assert second.report.reached and second.report.exit_code == 0, second.report.reason
    said = [text for _, text in second.machine.record.events]
    assert any("in OFFBOARD: selecting Hold before arming" in text for text in said), said
    assert run.sim.truth.collisions == []
    assert main(["replay", str(tmp_path / "second.tlog"), "--check"]) == 0


@pytest.mark.flight
@pytest.mark.slow  # 9 s; tests/test_sitl.py flies two flights in a row on real PX4 and ArduPilot
async def test_a_second_flight_from_where_the_first_landed_flies_the_mission_where_it_is(tmp_path):
    # the first lands on the last waypoint; the frame is the autopilot's local origin, not where the vehicle
    # arms, so the second takes off there, says so, and finds the mission where it was (it used to fly it
    # 133 m off, into the geofence). It is at its last waypoint already: it flies nothing more and lands.
    run = await Run("paper-fig6", tmp_path).start()
    try:
        assert await asyncio.wait_for(run.task, 300.0) == 0 and run.flight.report.reached
        goal = run.mission.waypoints[-1]
        options = dataclasses.replace(run.options, log=tmp_path / "second.tlog")
        second = Flight(run.mission, options)
        code = await asyncio.wait_for(second.run(), 300.0)
    finally:
        await run.sim.stop()
    events = [text for _, text in second.machine.record.events]
    assert code == 0 and second.report.reached, (second.report.reason, events)
    said = [re.search(r"armed at \(([-\d.]+), ([-\d.]+)\) in the mission's frame \(its start is the autopilot's "
                      r"local origin\), ([\d.]+) m from the start: the first leg flies from there", e) for e in events]
    x, y, off_m = (float(g) for g in next(m for m in said if m).groups())
    assert math.dist((x, y), goal) < 1.0 and abs(off_m - math.dist(goal, run.mission.start)) < 1.0
    assert not any("geofence" in text.lower() for _, _, text in second.machine.record.statustexts)
    assert run.sim.truth.collisions == []
    last = run.sim.truth.samples[-1]
    assert math.dist((last.x_m, last.y_m), goal) < 1.0  # landed where the mission's goal is, again
    assert main(["replay", str(tmp_path / "second.tlog"), "--check"]) == 0


@pytest.mark.flight
@pytest.mark.slow  # 8 s; plan and fly share the planner (test_planner, test_replay hold its paths in every run)
async def test_plan_previews_the_flight_the_same_way_round_the_box(tmp_path):
    # qgc-box.plan: the box is known, A* aims past it on the start-goal line. The flight fed each reading at
    # a position some 1/30 s after it was taken: the known box's returns were marked 0.3 m in front of it, a
    # "new obstacle" that blocked the path round it, and the replan cut the corner (144.8 m flown, 160.1 planned)
    mission = load_mission(MISSIONS / "qgc-box.plan")
    planned = offline.run_offline(mission)
    port = free_port()
    sim = await SimShell.start(mission, "px4", out=[f"udpout:127.0.0.1:{port}"], speedup=SPEEDUP, lockstep=True,
                               arm_delay_s=1.0)
    try:
        options = FlyOptions(url=f"udpin://127.0.0.1:{port}", speedup=None, lockstep=True, echo=False,
                             machine=MachineOptions(where="the built-in sim"), log=None,
                             mission_file="qgc-box.plan")
        flight = Flight(mission, options)
        code = await asyncio.wait_for(flight.run(), 300)
    finally:
        await sim.stop()
    assert code == 0 and flight.report.reached, flight.report.reason
    start_t, end_t = flight.machine.record.fly_start_t, flight.machine.record.fly_end_t
    flown = [(x, y) for t, x, y in flight.machine.record.airborne if start_t <= t <= end_t]
    assert abs(geometry.path_length(flown) - planned.path_length_m) < 2.0, (geometry.path_length(flown),
                                                                             planned.path_length_m)
    off_m = max(min(math.dist(p, q) for q in flown) for p in planned.path)
    assert off_m < 1.5, off_m  # every point of the preview flown over (the speed profile rounds its corners)


# -- lockstep -------------------------------------------------------------------------------------

@pytest.mark.flight
async def test_in_lockstep_at_full_speed_the_paper_mission_is_reached_with_a_setpoint_for_every_position(tmp_path):
    run = Run("paper-fig6", tmp_path)
    run.sim = await SimShell.start(run.mission, "px4", out=[f"udpout:127.0.0.1:{run.port}"], speedup=math.inf,
                                   arm_delay_s=1.0, lockstep=True)
    run.flight = Flight(run.mission, run.options)
    run.task = asyncio.create_task(run.flight.run())
    report = await run.end()
    assert report.exit_code == 0 and report.reached and run.sim.truth.collisions == [], report.reason
    # a setpoint for each 30 Hz position, in vehicle time, however fast this machine is (the margin: a stall of
    # this process longer than the sim's 0.5 s guard lets the vehicle's clock run on at 1x)
    assert report.setpoint_rate_hz >= 28.0 and report.max_setpoint_gap_s < 0.25
    assert not any("offboard loss" in c.reason for c in run.sim.truth.mode_changes)
    run.replay_check()


@pytest.mark.flight
async def test_in_lockstep_the_same_flight_is_flown_each_time():
    """Lockstep makes a flight a function of its mission, not of the machine or its load: the take-off and the switch
    to OFFBOARD (MAVSDK's and the companion's calls, on the wall clock) land at the same point of the same climb, and
    from there every setpoint answers the position it was computed for. So two flights at --speedup max are the same,
    position for position (the times to the millisecond of the position tags). (Before, paper-fig6 flew 40.8 to
    42.5 s from one run to the next on a loaded machine, forest 59 to 75 s.)"""
    tracks = []
    for speedup in (math.inf, math.inf):
        run = Run("paper-fig6")
        run.sim = await SimShell.start(run.mission, "px4", out=[f"udpout:127.0.0.1:{run.port}"], speedup=speedup,
                                       arm_delay_s=1.0, lockstep=True)
        run.flight = Flight(run.mission, run.options)
        run.task = asyncio.create_task(run.flight.run())
        report = await run.end()
        assert report.exit_code == 0 and report.reached, report.reason
        track = run.flight.machine.record.track
        tracks.append([(t - track[0][0], x, y, mode) for t, x, y, mode in track])
    first, second = tracks
    assert len(first) == len(second) > 500
    assert [p[1:] for p in first] == [p[1:] for p in second]
    assert max(abs(a[0] - b[0]) for a, b in zip(first, second, strict=True)) <= 0.0015


@pytest.mark.flight
async def test_in_lockstep_a_companion_that_stops_answering_trips_the_offboard_loss_failsafe(tmp_path):
    run = await Run("paper-fig6", tmp_path).start()
    await run.wait_phase(Phase.FLYING)
    await run.sim.sleep(2.0)
    run.flight._send_setpoint = lambda sp: None  # the companion lives on, but no setpoint leaves it any more
    report = await run.end()
    ap = run.sim.autopilot
    loss = [c for c in run.sim.truth.mode_changes if c.reason == "offboard loss failsafe"]
    assert loss and loss[0].to_phase == "hold", run.sim.truth.mode_changes
    # the sim waited for the answer, then its wall-clock guard let it run on, and PX4's failsafe fired after
    # COM_OF_LOSS_T (1 s) of vehicle time without a setpoint, as it would at real speed
    assert run.sim.lockstep.guard_trips >= 1
    # the truth file keeps times to 0.1 ms (round(t, 4)): a failsafe one step past 1 s can read as 9.2 - 8.2 there
    assert 1.0 - 1e-4 < loss[0].t_s - ap.last_setpoint_t_s <= 1.0 + 2 * ap.dt_s
    # the stall the sim waits out (its 0.5 s wall-clock guard) is also a silence to the companion (SILENCE_S is
    # 0.5 s): whether the stall read as one depends on this machine's pace, so either verdict is the truth here;
    # both leave the vehicle to the autopilot's failsafe, and both say so with exit 1
    assert report.exit_code == 1 and report.ending in ("handed-over", "link-lost") and not report.reached, \
        report.reason
    assert "failsafe" in report.reason or report.ending == "handed-over", report.reason


# -- in flight ------------------------------------------------------------------------------------

@pytest.mark.flight
@pytest.mark.slow  # 8 s; test_faults' sensor dropout holds and resumes in every run
async def test_stale_readings_hold_then_resume(tmp_path):
    run = await Run("paper-fig6", tmp_path).start()
    gcs = await with_gcs(run)
    try:
        await run.wait_phase(Phase.FLYING)
        await run.sim.sleep(3.0)
        gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, -1)
        await run.wait_phase(Phase.HOLDING, timeout_s=30)
        v, m = run.sim.autopilot.vehicle, run.flight.machine
        held = m.setpoint  # the hold target, in the vehicle's local frame
        t_hold = run.sim.t_s
        await run.sim.sleep(4.0)  # braking from up to 5 m/s overshoots the hold point by up to ~4 m
        for _ in range(2):  # then 4 s of simulated time more without readings: it stays at the hold point
            assert math.dist((v.north_m, v.east_m), (held.north_m, held.east_m)) < 1.0
            await run.sim.sleep(2.0)
        assert m.phase is Phase.HOLDING and m.setpoint.north_m == held.north_m and run.sim.t_s > t_hold + 7.5
        gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, 100_000)
        report = await run.end()
    finally:
        gcs.close()
    assert report.exit_code == 0 and report.holds >= 1
    events = [text for _, text in run.flight.machine.record.events]
    assert any("stale" in e for e in events) and any("fresh again" in e for e in events)
    run.replay_check()


@pytest.mark.flight
@pytest.mark.parametrize("flavour, mode_cmd", [
    ("px4", (M.MAV_CMD_DO_SET_MODE, 1 | 128, 4, 3)),  # PX4 AUTO.LOITER (Hold)
    ("ardupilot", (M.MAV_CMD_DO_SET_MODE, 1, 5)),  # ArduCopter LOITER
])
async def test_a_ground_station_mode_change_hands_the_vehicle_over(flavour, mode_cmd, tmp_path):
    run = await Run("paper-fig6", tmp_path, flavour).start()
    gcs = await with_gcs(run)
    try:
        await run.wait_phase(Phase.FLYING)
        await run.sim.sleep(2.0)
        gcs.command(*mode_cmd)
        code = await asyncio.wait_for(run.task, 60)
        sent_before = run.flight.relay.frames_out
        await run.sim.sleep(3.0)
        # the companion commanded nothing after that: still in the GCS's mode, airborne, no setpoints
        assert run.flight.relay.frames_out == sent_before
        assert run.sim.truth.mode_changes[-1].to_phase == "hold" and not run.sim.autopilot.vehicle.on_ground
        report = await run.end()
    finally:
        gcs.close()
    assert code == 1 and report.ending == "handed-over" and "LOITER" in report.reason and not report.reached
    run.replay_check()


@pytest.mark.flight
async def test_a_collision_during_the_autopilots_return_is_printed_and_fails_the_flight(tmp_path):
    run = await Run("paper-fig6", tmp_path, on_finish="rtl").start()
    report = await run.end()
    assert run.sim.truth.collisions, "the straight way home crosses the box"
    assert report.exit_code == 1 and not report.reached and report.collided
    assert report.ending == "failed" and "disarmed" in report.reason
    said = [text for _, text in run.flight.machine.record.events]
    assert any(t.startswith("WARNING: the straight line home") for t in said)  # said before the hand-over
    assert any(t.startswith("vehicle CRITICAL: Collision with") for t in said)
    run.replay_check()


@pytest.mark.flight
@pytest.mark.slow  # 12 s; the return is held socket-free by test_flight and test_console in every run
async def test_on_finish_return_flies_back_round_the_box_and_lands_at_the_start(tmp_path):
    run = await Run("paper-fig6", tmp_path, on_finish="return").start()
    report = await run.end()
    assert report.exit_code == 0 and report.reached and report.vehicle_state == "landed and disarmed"
    assert run.sim.truth.collisions == []  # where rtl flies straight through the box
    last = run.sim.truth.samples[-1]
    assert math.dist((last.x_m, last.y_m), run.mission.start) < 1.5
    assert report.path_length_m > 2 * 138.0  # out round the box and back round it
    run.replay_check()


@pytest.mark.flight
async def test_a_killed_vehicle_is_a_lost_link_within_three_seconds_of_vehicle_time(tmp_path):
    run = await Run("paper-fig6", tmp_path).start()
    await run.wait_phase(Phase.FLYING)
    await run.sim.sleep(2.0)
    await run.sim.stop()  # as a SIGKILL: not one more frame
    code = await asyncio.wait_for(run.task, 60)
    report = run.flight.report
    m = run.flight.machine
    assert code == 1 and report.ending == "link-lost" and "failsafe" in report.vehicle_state
    assert report.setpoint_rate_hz < 100  # the setpoints sent to the dead vehicle do not count
    silent = m.record.phases[-1][0] - m.vehicle.heard_t
    assert 3.0 < silent <= 3.0 + 0.25 + 0.1  # the timeout plus one tick
    run.replay_check()


@pytest.mark.flight
async def test_if_the_flight_logic_raises_the_stream_stops_at_once_and_the_vehicle_lands():
    run = await Run("paper-fig6").start()
    await run.wait_phase(Phase.FLYING)
    await run.sim.sleep(2.0)

    def broken(event):
        raise ZeroDivisionError("a bug in the flight logic")

    run.flight.machine.handle = broken
    try:
        code = await asyncio.wait_for(run.task, 60)
        report = run.flight.report
        assert code == 1 and report.ending == "failed" and "ZeroDivisionError" in report.reason
        assert report.vehicle_state == "landing under the autopilot's control"
        sent = run.flight.relay.frames_out
        assert await run.sim.wait_until(lambda ap: ap.vehicle.on_ground, timeout_sim_s=60)
        assert run.flight.relay.frames_out == sent  # no zombie stream: not one setpoint after the fault
        assert [c.to_phase for c in run.sim.truth.mode_changes][-2:] == ["land", "landed"] or \
            run.sim.truth.mode_changes[-1].to_phase in ("landed", "disarmed")
    finally:
        await run.sim.stop()


class RewritingProxy(asyncio.DatagramProtocol):
    """Between the sim and the companion: forwards both ways, and rewrites the Nth LOCAL_POSITION_NED from the
    vehicle with a NaN north (a faulty proxy or estimator)."""

    def __init__(self, companion_port, nth):
        self.companion = ("127.0.0.1", companion_port)
        self.nth, self.seen, self.vehicle = nth, 0, None
        self.codec = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        if addr == self.companion:
            if self.vehicle:
                self.transport.sendto(data, self.vehicle)
            return
        self.vehicle = addr
        out = b""
        for msg in self.parser.parse_buffer(data) or []:
            if msg.get_type() == "LOCAL_POSITION_NED":
                self.seen += 1
                if self.seen == self.nth:
                    msg.x = math.nan
                    out += msg.pack(self.codec)
                    continue
            out += msg.get_msgbuf()
        self.transport.sendto(out, self.companion)


@pytest.mark.flight
async def test_a_nan_position_is_dropped_counted_and_the_flight_goes_on(tmp_path):
    proxy_port = free_port()
    run = Run("paper-fig6", tmp_path, vehicle_port=proxy_port)
    loop = asyncio.get_running_loop()
    transport, proxy = await loop.create_datagram_endpoint(lambda: RewritingProxy(run.port, nth=600),
                                                           local_addr=("127.0.0.1", proxy_port))
    try:
        await run.start()
        report = await run.end()
    finally:
        transport.close()
    assert proxy.seen > 600
    assert report.exit_code == 0 and report.reached and report.dropped == {"LOCAL_POSITION_NED": 1}
    run.replay_check()


@pytest.mark.flight
async def test_foreign_datagrams_on_the_link_are_ignored_and_counted(tmp_path):
    run = await Run("paper-fig6", tmp_path).start()
    await run.wait_phase(Phase.FLYING)
    junk = M.MAVLink(None, srcSystem=1, srcComponent=1)
    fake = M.MAVLink_heartbeat_message(2, 12, 129, (4 << 16) | (5 << 24), 4, 3).pack(junk)  # "RTL", spoofed
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    try:
        for _ in range(40):  # bounded: 40 bursts of 100 datagrams, a spoofed heartbeat among junk
            for k in range(100):
                sock.sendto(fake if k == 0 else b"\xfd\x09junk" * 4, ("127.0.0.1", run.port))
                sent += 1
            await asyncio.sleep(0.01)
    finally:
        sock.close()
    report = await run.end()
    assert report.exit_code == 0 and report.reached
    # counted, as many as the socket buffer let through (the OS drops the rest); the spoofed RTL never seen
    assert 0 < report.foreign_datagrams <= sent
    assert not any("RTL" in text for _, text in run.flight.machine.record.events)


@pytest.mark.flight
async def test_without_readings_it_does_not_take_off(tmp_path):
    run = await Run("paper-fig6", tmp_path, "ardupilot", params={"SIM_PRX_ENABLE": 0}).start()
    report = await run.end(60)
    assert report.exit_code == 2 and "no obstacle readings" in report.reason and "--known-map" in report.reason
    assert report.vehicle_state == "on the ground, disarmed"
    assert all(c.to_phase != "armed" for c in run.sim.truth.mode_changes)
    run.replay_check()


@pytest.mark.flight
async def test_virtual_sensor_flies_the_sense_and_avoid_loop_without_readings():
    run = await Run("concave-trap", params={"SIM_PRX_ENABLE": 0}, virtual_sensor=True).start()
    report = await run.end()
    assert report.exit_code == 0 and report.reached and report.astar_runs >= 1, report.reason
    assert run.sim.truth.collisions == []


@pytest.mark.flight
@pytest.mark.slow  # 13 s; known obstacles are also flown by the qgc, fence and held-mission flights
async def test_known_map_flight_reaches_every_waypoint():
    run = await Run("survey-tour", known_map=True).start()
    report = await run.end()
    assert report.exit_code == 0 and report.waypoints_reached == 4 and not report.collided


# -- the command in a process of its own: signals and a closed stdout -----------------------------

def companion(*args, cwd):
    return subprocess.Popen([sys.executable, "-m", "companion.commands.cli", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.flight
@pytest.mark.parametrize(("signum", "by", "code"), [(signal.SIGINT, "Ctrl-C", 130), (signal.SIGTERM, "SIGTERM", 143)])
def test_ctrl_c_or_sigterm_in_flight_holds_lands_writes_the_report_and_exits_128_plus_the_signal(tmp_path, signum,
                                                                                                 by, code):
    """SIGTERM is `kill`, systemd's or docker's stop: the vehicle is landed, never left with its setpoints gone."""
    proc = companion("fly", str(MISSIONS / "paper-fig6.json"), "--speedup", "5", "--log", "f.tlog",
                     "--report", "r.json", cwd=tmp_path)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if "offboard control in" in line:
            proc.send_signal(signum)
            break
    rest, err = proc.communicate(timeout=120)
    out = "".join(lines) + rest
    assert proc.returncode == code, out + err
    assert f"interrupted ({by}): holding, then landing" in out and f"INTERRUPTED - interrupted ({by})" in out
    assert "vehicle: landed and disarmed" in out and "Traceback" not in out + err
    report = json.loads((tmp_path / "r.json").read_text())
    assert (report["ending"], report["exit_code"], report["reason"]) == ("interrupted", code, f"interrupted ({by})")
    assert main(["replay", str(tmp_path / "f.tlog"), "--check"]) == 0  # the journal names the signal


@pytest.mark.flight
def test_a_terminal_that_hangs_up_leaves_the_flight_flying_to_its_end(tmp_path):
    """SIGHUP (an ssh session dropped): the terminal is gone, not the pilot's intent. Its default would kill the
    process mid-air; the flight goes on silently, lands as the mission says, and the report is written."""
    import pty  # noqa: PLC0415 - POSIX only, as the test

    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "companion.commands.cli", "fly", str(MISSIONS / "paper-fig6.json"),
                             "--speedup", "5", "--no-log", "--report", "r.json"], cwd=tmp_path, stdin=slave,
                            stdout=slave, stderr=slave, start_new_session=True)
    os.close(slave)
    seen = b""
    try:
        while b"offboard control in" not in seen:
            ready, _, _ = select.select([master], [], [], 120)
            assert ready, seen.decode(errors="replace")
            seen += os.read(master, 4096)
    finally:
        os.close(master)  # the terminal is gone: a write to it now fails (EIO)
    proc.send_signal(signal.SIGHUP)
    assert proc.wait(timeout=300) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert (report["ending"], report["reached"], report["vehicle_state"]) == ("finished", True, "landed and disarmed")
    assert report["output_closed"] is not None


@pytest.mark.flight
def test_the_system_clock_stepping_in_flight_moves_neither_the_log_nor_the_report(tmp_path, monkeypatch):
    """NTP's first sync on a companion with no real-time clock steps time.time() by hours, maybe in flight: the
    flight's stamps run on from the monotonic clock. Here time.time() jumps an hour 0.5 s of wall time after the
    link opened: in flight whatever the machine's speed (the sim arms at 1x, on the wall clock)."""
    from companion.link import relay

    monkeypatch.setattr(relay, "_wall_anchor", None)  # anchored afresh in this flight
    opened, real_open, real_time = [], relay.Relay.open.__func__, time.time

    async def open_and_note(cls, *args, **kwargs):
        opened.append(time.monotonic())
        return await real_open(cls, *args, **kwargs)

    monkeypatch.setattr(relay.Relay, "open", classmethod(open_and_note))
    monkeypatch.setattr(time, "time", lambda: real_time() + (3600.0 if opened and time.monotonic() - opened[0] > 0.5
                                                              else 0.0))
    log = tmp_path / "f.tlog"
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "--speedup", "max", "-q", "--log", str(log),
                 "--report", str(tmp_path / "r.json")]) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["speedup"] > 1.0, report["speedup"]  # an hour more of wall time made it 0.018x
    stamps = [m._timestamp for m in iter(mavutil.mavlink_connection(str(log)).recv_msg, None)]
    assert len(stamps) > 1000 and max(b - a for a, b in zip(stamps, stamps[1:], strict=False)) < 5.0
    assert main(["replay", str(log), "--check"]) == 0


@pytest.mark.flight
def test_a_disk_that_fills_in_flight_stops_the_log_not_the_flight_and_the_report_says_where(tmp_path, monkeypatch,
                                                                                            capsys):
    """An SD card that fills mid-flight: every frame's log write raised in the link's callback (tracebacks, the
    vehicle's frames lost). Now the log stops at a whole record, the flight flies on, and both ends say so."""
    from companion.link import tlog

    monkeypatch.setattr(tlog, "os", FillingDisk(room=100_000))  # ~12 s of the flight
    log = tmp_path / "f.tlog"
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "--speedup", "max", "--log", str(log),
                 "--report", str(tmp_path / "r.json")]) == 0
    monkeypatch.undo()
    out, err = capsys.readouterr()
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["reached"] and report["vehicle_state"] == "landed and disarmed"
    assert report["log_error"].endswith("then: No space left on device"), report["log_error"]
    assert f"log: {log} (incomplete: written up to " in out and "the flight goes on without it" in out
    assert "Traceback" not in out + err
    reader = tlog.read_tlog(log)
    assert sum(1 for _ in reader) > 1000 and reader.clean  # whole records up to where the disk filled
    assert main(["replay", str(log), "--check"]) == 0  # what the log holds agrees; the ending is not compared
    assert "the log is incomplete, as the flight's report says (written up to" in capsys.readouterr().out


@pytest.mark.flight
async def test_a_companion_that_does_not_run_for_a_second_says_so():
    """A suspended laptop, a Pi starved of CPU: the vehicle's failsafe may take it, and without this the flight
    would read as the vehicle's doing. Against a sim that is not in lockstep (a real vehicle does not wait)."""
    run = await Run("paper-fig6", lockstep=False).start()
    await run.wait_phase(Phase.FLYING)
    time.sleep(1.0)  # the whole process stops: the loop, the companion, the in-process sim
    await wait_for(lambda: run.flight.stalls_s or run.task.done(), 60.0)
    assert run.flight.stalls_s and run.flight.stalls_s[0] >= 0.9
    report = await run.end()
    assert report.ending in ("finished", "handed-over", "link-lost"), report.reason  # what took it is named


@pytest.mark.flight
def test_the_start_up_is_frozen_out_of_the_collector_before_the_flight(monkeypatch):
    """~140,000 objects of numba, pydantic, MAVSDK and the sim live as long as the process; each full collection
    in flight traversed them all (50-100 ms with the event loop and the setpoint stream stopped; the figures are
    in docs/bench-flights.md)."""
    frozen = []
    real_fly = Flight._fly

    async def fly_and_look(self):
        task = asyncio.ensure_future(real_fly(self))
        while not task.done() and self.machine.phase.value != "flying":
            await asyncio.sleep(0.01)
        frozen.append(gc.get_freeze_count())
        await task

    monkeypatch.setattr(Flight, "_fly", fly_and_look)
    gc.unfreeze()
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "--speedup", "max", "-q", "--no-log"]) == 0
    assert frozen and frozen[0] > 50_000, frozen  # in flight, the start-up's objects are frozen


@pytest.mark.flight
def test_piped_output_is_stamped_with_vehicle_time_and_shows_progress_every_few_seconds(tmp_path):
    proc = companion("fly", str(MISSIONS / "paper-fig6.json"), "--speedup", "10", "--no-log", cwd=tmp_path)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, out + err
    lines = out.splitlines()[1:]  # the first says where the built-in sim listens, before any vehicle time
    while lines and lines[0].startswith("[      - s] "):  # before the vehicle is heard there is no vehicle time
        lines.pop(0)
    stamps = [re.match(r"^\[ *(\d+\.\d) s\] ", line) for line in lines]
    assert all(stamps), [line for line, m in zip(lines, stamps, strict=True) if not m]
    times = [float(m.group(1)) for m in stamps]
    assert times == sorted(times)
    progress = [t for t, line in zip(times, lines, strict=True) if "to go" in line and "speed" in line]
    assert len(progress) >= 4  # a 30 s flight
    assert min(b - a for a, b in zip(progress, progress[1:], strict=False)) >= 4.9
    assert "\r" not in out and not any(re.search(r"\] t=\d", line) for line in lines)  # one stamp a line


@pytest.mark.flight
def test_a_first_flight_prints_what_a_pilot_needs_in_at_most_25_lines(tmp_path):
    """Issue 22.5: a newcomer's first `companion fly missions/paper-fig6.json` (piped here) was 64 lines, 34 of
    them the planner's replans; the default is phases, what changes the plan, warnings and the summary."""
    proc = companion("fly", str(MISSIONS / "paper-fig6.json"), "--speedup", "max", "--no-log", cwd=tmp_path)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, out + err
    lines = out.splitlines()
    assert len(lines) <= 25, out
    text = [line.split("] ", 1)[-1] for line in lines]
    assert not [t for t in text if t.startswith(("A* run", "A* to local goal", "a new reading", "vehicle mode"))]
    for said in ("arming ...", "taking off to 10 m ...", "obstacle within one step ahead at", "APF again",
                 "landing ...", "paper-fig6 [px4,", "  waypoints 1/1, path"):
        assert any(t.startswith(said) or said in t for t in text), said
    assert sum("reached at" in t for t in text) == 1  # one arrival, told once
    assert [line for line in err.splitlines() if "the A* kernel" not in line] == []  # at most the compile notice


@pytest.mark.flight
def test_q_prints_the_summary_only_and_it_names_signing_and_the_faults(tmp_path, capsys):
    key = tmp_path / "key.hex"
    key.write_text("ab" * 32 + "\n")
    log = tmp_path / "f.tlog"
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "-q", "--speedup", "max", "--log", str(log),
                 "--signing-key", str(key), "--loss", "0.02", "--latency", "20"]) == 0
    out, err = capsys.readouterr()
    lines = [line.split("] ", 1)[-1] for line in out.splitlines()]
    assert lines[0].startswith("paper-fig6 [px4, ") and "REACHED" in lines[0], out
    assert lines[1].startswith("  waypoints 1/1, path ") and lines[2].startswith("  setpoints ")
    assert lines[3] == "  link: signed (MAVLink 2), 0 unsigned or badly signed frame(s) ignored"
    assert lines[4] == "  faults injected: uplink loss 2% latency 20 ms, downlink loss 2% latency 20 ms (seed 0)"
    assert lines[5:] == [f"  log: {log}"] and err == ""
    assert main(["replay", str(log)]) == 0  # and the replay's summary says the same of the link
    replayed = capsys.readouterr().out
    assert "  link: signed (MAVLink 2), as the flight's report says" in replayed
    assert "  faults injected: uplink loss 2% latency 20 ms, downlink loss 2% latency 20 ms (seed 0)" in replayed


@pytest.mark.flight
def test_v_prints_the_planners_reasoning_too(tmp_path, capsys):
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "-v", "--speedup", "max", "--no-log"]) == 0
    text = [line.split("] ", 1)[-1] for line in capsys.readouterr().out.splitlines()]
    assert any(t.startswith("A* run 1: obstacle within one step ahead") for t in text)
    assert "vehicle mode TAKEOFF" in text and any(t.startswith("waypoint 1/1 reached at") for t in text)
    assert not any(re.match(r"t=\d", t) for t in text)  # the planner's stamp gives way to the console's


@pytest.mark.flight
def test_waiting_for_an_autopilot_says_what_for_and_how_long_is_left(monkeypatch, tmp_path, capsys):
    from companion.flight import shell

    monkeypatch.setattr(shell, "CONNECT_PROGRESS_S", 0.5)  # every 5 s in use: a test need not wait that long
    url = f"udpin://127.0.0.1:{free_port()}"
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "--no-log", "--connect", url,
                 "--connect-timeout", "2"]) == 2
    out, err = capsys.readouterr()
    waits = [line for line in out.splitlines() if "waiting for an autopilot's heartbeat on " + url in line]
    assert waits and all(re.search(r": \d+ s left \(--connect-timeout 2\)$", line) for line in waits), out
    assert all(line.startswith("[      - s] ") for line in out.splitlines())  # no vehicle time before a vehicle
    assert err.startswith("companion: error: paper-fig6 not flown: no autopilot answered") and "setpoints" not in out


@pytest.mark.flight
def test_ctrl_c_while_connecting_exits_130_at_once(tmp_path):
    port = free_port()
    proc = companion("fly", str(MISSIONS / "paper-fig6.json"), "--connect", f"udpin://127.0.0.1:{port}",
                     "--connect-timeout", "600", "--log", "f.tlog", cwd=tmp_path)
    assert "connecting to" in proc.stdout.readline()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)  # far below the 600 s connect timeout it would otherwise wait
    assert proc.returncode == 130, out + err
    # a flight that never started: only why, as an error, and no summary of a flight that never happened
    assert "companion: error: paper-fig6 not flown: interrupted (Ctrl-C) before take-off" in err, err
    assert "setpoints" not in out and "Traceback" not in out + err
    assert not (tmp_path / "f.tlog").exists()  # no vehicle was heard: no empty log


@pytest.mark.flight
def test_a_closed_stdout_does_not_stop_the_flight(tmp_path):
    proc = companion("fly", str(MISSIONS / "paper-fig6.json"), "--speedup", "10", "--report", "r.json",
                     "--log", "f.tlog", cwd=tmp_path)
    for _ in range(3):
        proc.stdout.readline()
    proc.stdout.close()  # as `| head -n 3`
    _, err = proc.communicate(timeout=300)
    report = json.loads((tmp_path / "r.json").read_text())
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert report["reached"] and report["output_closed"] and report["vehicle_state"] == "landed and disarmed"
    assert main(["replay", str(tmp_path / "f.tlog"), "--check"]) == 0


# -- bad input: exit 2 before anything starts (no sockets) -------------------------------------

def test_bad_mission_exits_2_before_anything_flies(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    doc = json.loads((MISSIONS / "paper-fig6.json").read_text())
    doc["waypoints"] = [[74, 30]]  # inside the box
    bad.write_text(json.dumps(doc))
    assert main(["fly", str(bad), "--no-log"]) == 2
    captured = capsys.readouterr()
    assert "$.waypoints[0]" in captured.err and "built-in sim" not in captured.out


@pytest.mark.parametrize("args, fragment", [
    (["--connect", "udp:/nowhere"], "bad MAVLink URL"),
    (["--timeout", "0"], "--timeout 0: must be a positive number"),
    (["--timeout", "-5"], "--timeout -5: must be a positive number"),
    (["--connect-timeout", "-1"], "--connect-timeout -1: must be a positive number"),
    (["--link-timeout", "nan"], "--link-timeout nan: must be a positive number"),
    (["--speedup", "0"], "--speedup 0: must be in (0, 100]"),
    (["--connect", "udpin://127.0.0.1:14540", "--speedup", "5"], "--speedup applies to the built-in sim only"),
    (["--speedup", "max", "--no-lockstep"], "--speedup max needs the lockstep"),
    (["--speedup", "500"], "--speedup 500: must be in (0, 100] or max"),
    (["--connect", "udpin://127.0.0.1:14540", "--no-lockstep"], "--no-lockstep applies to the built-in sim only"),
    (["--report", "{file}/r.json"], "cannot write there"),  # a "folder" that is a file
    (["--plot", "flight.gif"], "cannot write file type '.gif'"),
])
def test_bad_arguments_are_refused_before_anything_flies(args, fragment, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    args = [a.format(file=tmp_path / "file") for a in args]
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "--no-log", *args]) == 2
    captured = capsys.readouterr()
    assert fragment in captured.err and "built-in sim" not in captured.out and "Traceback" not in captured.err


@pytest.mark.parametrize("speedup", ["fast", "inf", "nan"])
def test_a_speedup_that_is_no_number_is_refused_by_the_parser(speedup, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["fly", str(MISSIONS / "paper-fig6.json"), "--no-log", "--speedup", speedup])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "a number of times real time, or max" in err and "Traceback" not in err


def test_an_unwritable_logs_folder_is_refused_with_a_hint(tmp_path, capsys, monkeypatch):
    (tmp_path / "logs").write_text("")  # `logs` is a file, so no log can go in it
    monkeypatch.chdir(tmp_path)
    assert main(["fly", str(MISSIONS / "paper-fig6.json")]) == 2
    err = capsys.readouterr().err
    assert "--no-log" in err and "--log" in err


@pytest.mark.flight
def test_no_autopilot_on_the_link_exits_2_and_leaves_no_log(tmp_path, capsys):
    port = free_port()
    log = tmp_path / "f.tlog"
    code = main(["fly", str(MISSIONS / "paper-fig6.json"), "--log", str(log), "--connect",
                 f"udpin://127.0.0.1:{port}", "--connect-timeout", "1.5"])
    assert code == 2
    out, err = capsys.readouterr()
    assert err.startswith("companion: error: paper-fig6 not flown: no autopilot answered") and err.count("\n") == 1
    assert "setpoints" not in out and "[    0.0 s]" not in out  # no summary, no vehicle time that never was
    assert not log.exists() and not log.with_suffix(".json").exists()



def test_a_mavsdk_call_that_never_returns_does_not_hold_the_exit():
    import threading

    from companion.flight.shell import DaemonExecutor

    executor, release = DaemonExecutor(), threading.Event()
    future = executor.submit(release.wait)  # a C call blocked for good
    executor.shutdown(wait=True)  # what asyncio does on close: it must not wait for that call
    assert not future.done()
    assert all(t.daemon for t in threading.enumerate() if t.name == "mavsdk-call")
    release.set()
    assert future.result(timeout=5) is True


class TakenPorts:
    """Loopback ports held by another process's socket (no SO_REUSEADDR): MAVSDK's bind on one fails."""

    def __init__(self, count):
        self.sockets = []
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            self.sockets.append(s)
        self.ports = [s.getsockname()[1] for s in self.sockets]

    def close(self):
        for s in self.sockets:
            s.close()


def pick_taken_first(monkeypatch, taken):
    """The relay's port picks return the taken ports first, as if another process bound each in between."""
    from companion.link import relay

    picks, real = iter(taken.ports), relay.Relay.pick_mavsdk_port

    def pick(self):
        real(self)
        self._mavsdk_port = next(picks, self._mavsdk_port)

    monkeypatch.setattr(relay.Relay, "pick_mavsdk_port", pick)


@pytest.mark.flight
async def test_a_mavsdk_port_taken_before_mavsdk_binds_it_is_picked_again(monkeypatch, tmp_path):
    taken = TakenPorts(2)
    pick_taken_first(monkeypatch, taken)
    try:
        run = await Run("paper-fig6", tmp_path).start()
        report = await run.end()
    finally:
        taken.close()
    assert report.exit_code == 0 and report.reached, report.reason
    assert run.flight.relay.mavsdk_url.rsplit(":", 1)[1] not in map(str, taken.ports)


@pytest.mark.flight
def test_the_built_in_sims_port_cannot_be_taken_before_the_flight_binds_it(monkeypatch, tmp_path):
    """Another socket that tries the port the flight will listen on, once the sim sends there and before the
    flight's link binds it, finds it taken (the pick and the bind were apart: it could have had it, and the flight
    would have ended at once, exit 2, 'cannot open udpin://...: Address already in use')."""
    start, tried = SimShell.start, []

    async def start_and_try_its_port(*args, **kwargs):
        port = int(kwargs["out"][0].rsplit(":", 1)[1])
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            other.bind(("127.0.0.1", port))
            tried.append(other)  # taken: held for the whole flight, as another process would
        except OSError as err:
            other.close()
            tried.append(err.errno)
        return await start(*args, **kwargs)

    monkeypatch.setattr(SimShell, "start", start_and_try_its_port)
    try:
        code = main(["fly", str(MISSIONS / "paper-fig6.json"), "--speedup", "max", "-q",
                     "--log", str(tmp_path / "f.tlog")])
    finally:
        for s in tried:
            if isinstance(s, socket.socket):
                s.close()
    assert tried == [errno.EADDRINUSE] and code == 0


@pytest.mark.flight
def test_a_mavsdk_port_taken_every_time_ends_before_take_off_with_why(monkeypatch, tmp_path, capsys):
    from companion.flight import shell

    taken = TakenPorts(shell.MAVSDK_BIND_TRIES)
    pick_taken_first(monkeypatch, taken)
    try:
        code = main(["fly", str(MISSIONS / "paper-fig6.json"), "--speedup", "max", "--log", str(tmp_path / "f.tlog")])
    finally:
        taken.close()
    out, err = capsys.readouterr()
    assert code == 1
    last = f"udpin://127.0.0.1:{taken.ports[-1]}"
    assert f"companion: error: MAVSDK could not listen on {last}: Connection failed: BIND_ERROR" in err, err
    assert "Traceback" not in out + err and "setpoints" not in out
