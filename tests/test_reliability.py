"""Issue 23, items 3, 4, 8 and 9: the flight under loss and over long flights, fed socket-free where it can be
(the machine takes synthetic frames, vehicle time only); the loopback flights run the built-in sim in lockstep."""

import asyncio
import json
import math
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.exitcode import ExitCode
from companion.flight.drive import ARRIVALS_KEPT, OFFBOARD_BURST, OFFBOARD_MAX_HZ, Drive, PositionGate
from companion.flight.report import LATENCY_BIN_RATIO, LATENCY_MIN_S, LatencyHistogram, SendStats
from companion.flight.requests import STREAM_RETRY_S
from companion.flight.shell import Flight, FlyOptions
from companion.flight.vocabulary import EVENTS_KEPT, TRACK_KEPT, Action, MachineOptions, Phase, Thinned, Tick
from companion.link.codec import codec, decode, encode
from companion.link.ids import COMPANION_COMPONENT
from companion.link.relay import LinkHealth
from companion.sim.shell import KNOCK_S, MAX_PEERS, PeerTable
from companion.world.load import load_mission
from companion.world.mission import Faults, FaultWindow, LinkFaults
from tests.conftest import MISSIONS, ROOT, free_port
from tests.test_faults import inject, start
from tests.test_flight import PX4_LAND, Vehicle, wire


def intervals_asked(v, since=0):
    return [int(c.params[0]) for c in v.commands()[since:] if c.command == M.MAV_CMD_SET_MESSAGE_INTERVAL]


# -- item 4: ArduPilot streams only what is asked, and a request can be lost --------------------------


def test_an_ardupilot_stream_not_seen_is_asked_again_until_it_flows_and_then_no_more():
    v = Vehicle(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    v.connect()
    first = intervals_asked(v)
    assert M.MAVLINK_MSG_ID_ATTITUDE in first and M.MAVLINK_MSG_ID_LOCAL_POSITION_NED in first
    n = len(v.commands())
    v.position()  # LOCAL_POSITION_NED flows; nothing else yet (those requests were lost)
    v.event(Tick, STREAM_RETRY_S)
    again = intervals_asked(v, n)
    assert M.MAVLINK_MSG_ID_LOCAL_POSITION_NED not in again
    assert M.MAVLINK_MSG_ID_ATTITUDE in again and M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE in again
    n = len(v.commands())
    v.event(Tick, STREAM_RETRY_S / 2)
    assert intervals_asked(v, n) == []  # once a second, not on every tick
    v.event(Tick, STREAM_RETRY_S / 2)
    assert M.MAVLINK_MSG_ID_ATTITUDE in intervals_asked(v, n)
    v.home()
    v.scan()
    v.feed(M.MAVLink_attitude_message(0, 0, 0, 0.5, 0, 0, 0))
    n = len(v.commands())
    for _ in range(5):
        v.event(Tick, STREAM_RETRY_S)
    assert intervals_asked(v, n) == []  # every stream flows: asked no more
    assert v.phase is not Phase.FAILED


def ack():
    return M.MAVLink_command_ack_message(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_ACCEPTED, 0, 0, 1,
                                         COMPANION_COMPONENT)


def test_an_ardupilot_stream_request_that_was_answered_is_not_asked_again():
    """ArduPilot answers SET_MESSAGE_INTERVAL and then may send nothing for a while (no LOCAL_POSITION_NED before its
    EKF has an origin): answered is arrived, so the request is not repeated (a shipped log replays as it flew)."""
    v = Vehicle(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    v.connect()
    mavsdks = M.MAVLink_command_ack_message(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_ACCEPTED, 0, 0, 245,
                                            M.MAV_COMP_ID_PATHPLANNER)
    v.feed(mavsdks, dt=0.01)
    v.heartbeat(dt=STREAM_RETRY_S)
    assert len(intervals_asked(v)) == 8  # MAVSDK's answer is not ours: all four asked again
    for _ in range(4):
        v.feed(ack(), dt=0.01)
    n = len(v.commands())
    for _ in range(5):
        v.heartbeat(dt=STREAM_RETRY_S)
    assert intervals_asked(v, n) == []
    v2 = Vehicle(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    v2.connect()
    v2.feed(ack(), dt=0.01)
    n = len(v2.commands())
    v2.heartbeat(dt=STREAM_RETRY_S)  # one answer of four: the other three requests (or answers) were lost
    assert sorted(intervals_asked(v2, n)) == sorted(intervals_asked(v2)[:4])  # all four asked again


def test_px4_is_never_asked_for_streams():
    v = Vehicle()
    v.connect()
    for _ in range(5):
        v.event(Tick, STREAM_RETRY_S)
    assert intervals_asked(v) == []


# Both flavours reach under 5 % and 20 % loss each way (issue 23 item 4). The default run flies ArduPilot, which lost
# a stream request and then never started (or flew with no ATTITUDE, its yaw 0, into a box), at 20 % loss on one seed
# of each mission (~8 s a flight: the suite stays under 10 minutes); the matrix of both flavours, both losses and 10
# seeds (seeds 2 and 3 of these among them) is `slow`.
IN_EVERY_RUN = [("ardupilot", "concave-trap", 0.2, 1)]  # paper-fig6 at 20 % flies in every run against a separate sim
LOSS_MATRIX = [(f, name, loss, seed) for f in ("px4", "ardupilot") for name in ("paper-fig6", "concave-trap")
               for loss in (0.05, 0.2) for seed in range(1, 11)]


@pytest.mark.flight
@pytest.mark.parametrize("flavour, name, loss, seed", IN_EVERY_RUN + [
    pytest.param(*r, marks=pytest.mark.slow) for r in LOSS_MATRIX if r not in IN_EVERY_RUN])
async def test_both_flavours_reach_under_loss(flavour, name, loss, seed):
    lossy = LinkFaults(loss=loss)
    run = await start(name, None, flavour, Faults(seed=seed, uplink=lossy, downlink=lossy))
    report = await run.end(timeout_s=300.0)
    assert report.exit_code == 0 and report.reached, report.reason
    assert run.sim.truth.collisions == [] and not report.collided
    assert run.sim.autopilot.faults.stats()["downlink"]["lost"] > 0


# ... and against a separate sim (`companion sim --lockstep` in a process of its own, as `fly --connect` flies it),
# where 2 of 10 seeds once ended on the ground: one ArduPilot flight in the default run, the matrix of both flavours,
# both losses and 10 seeds `slow` (tools/loss_matrix.py flies both matrices and writes docs/loss-matrix.md)
# (it was slow for a while: a land whose answer was lost after the vehicle took it ended "the vehicle disarmed
# while finishing", FAILED with the vehicle landed; test_a_land_whose_answer_is_lost_... holds the fix)
SEPARATE_IN_EVERY_RUN = [("ardupilot", "paper-fig6", 0.2, 1)]


@pytest.mark.flight
@pytest.mark.parametrize("flavour, name, loss, seed", SEPARATE_IN_EVERY_RUN + [
    pytest.param(*r, marks=pytest.mark.slow) for r in LOSS_MATRIX if r not in SEPARATE_IN_EVERY_RUN])
async def test_both_flavours_reach_under_loss_against_a_separate_sim(flavour, name, loss, seed, tmp_path):
    port, truth_file = free_port(), tmp_path / "truth.json"
    sim = subprocess.Popen([sys.executable, "-m", "companion.commands.cli", "sim", "--mission",
                            str(MISSIONS / f"{name}.json"), "--autopilot", flavour, "--out", f"udpout:127.0.0.1:{port}",
                            "--lockstep", "--speedup", "max", "--loss", str(loss), "--fault-seed", str(seed),
                            "--truth", str(truth_file), "-q"], cwd=ROOT, stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True)
    try:
        flight = Flight(load_mission(MISSIONS / f"{name}.json"), FlyOptions(
            url=f"udpin://127.0.0.1:{port}", lockstep=True, echo=False,
            machine=MachineOptions(where="a separate companion sim")))
        code = await asyncio.wait_for(flight.run(), 300.0)
    finally:
        sim.terminate()  # SIGTERM: the sim stops and writes its truth
        _, err = sim.communicate(timeout=60)
    report, truth = flight.report, json.loads(truth_file.read_text())
    assert code == 0 and report.reached, report.reason
    assert truth["collisions"] == [] and not report.collided and report.link.frames_lost > 0, err


# -- item 3: a blackout longer than the offboard-loss timeout, in the built-in lockstep sim -----------------


@pytest.mark.flight
@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_a_10_s_blackout_is_noticed_after_the_link_timeout_in_vehicle_time(flavour):
    """After PX4's failsafe takes the vehicle the sim left lockstep for its free pace, while the companion, hearing
    nothing, ran its clock on at 1x: the 10 s were noticed only when they ended ("silent for 1.2 s" at 20x)."""
    run = await start("paper-fig6", None, flavour)
    await run.wait_phase(Phase.FLYING)
    await run.sim.sleep(3.0)
    t0 = run.sim.t_s + 0.05
    inject(run, blackouts=[FaultWindow(at=t0, duration=10.0)])
    report = await ends_link_lost_within_the_timeout(run, t0)
    timeout_s = MachineOptions().link_timeout_s
    assert "no heartbeat or position" in report.reason and f"vehicle for {timeout_s:.0f}." in report.reason


async def ends_link_lost_within_the_timeout(run, t0: float):
    """The flight runs to its end: a lost link (exit 1), said within the link timeout of the silence that began at
    t0, in the vehicle's time, not after the silence ended; its report."""
    code = await asyncio.wait_for(run.task, 120)
    ended_t_s = run.sim.t_s
    report = run.flight.report
    await run.sim.stop()
    timeout_s = MachineOptions().link_timeout_s
    assert code == 1 and report.ending == "link-lost", report.reason
    assert t0 + timeout_s <= ended_t_s <= t0 + timeout_s + 1.0, (t0, ended_t_s)
    return report


@pytest.mark.flight
async def test_an_injected_mavlink_signal_loss_in_lockstep_is_noticed_after_the_link_timeout_in_vehicle_time():
    """PX4's MAV_CMD_INJECT_FAILURE mavlink_signal OFF silences the vehicle as a blackout does: the lockstep sim
    must then keep the companion's 1x pace too (it ran free, and the silence was noticed only when OK ended it)."""
    run = await start("paper-fig6", None, "px4")
    await run.wait_phase(Phase.FLYING)
    await run.sim.sleep(3.0)
    t0 = run.sim.t_s
    injected = run.sim.autopilot.faults.injected
    assert injected.inject(M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL, M.FAILURE_TYPE_OFF, t0) == M.MAV_RESULT_ACCEPTED
    await ends_link_lost_within_the_timeout(run, t0)


# -- item 9: the small ones -----------------------------------------------------------------------------


@pytest.mark.parametrize("autopilot, mode", [(M.MAV_AUTOPILOT_PX4, PX4_LAND), (M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                                               M.COPTER_MODE_LAND)])
def test_a_vehicle_silent_while_the_autopilot_lands_it_is_said_to_land_on_not_to_be_in_a_failsafe(autopilot, mode):
    v = Vehicle(autopilot=autopilot)
    v.offboard()
    v.fly_to_end()
    assert Action.LAND in v.runs()
    v.done(Action.LAND)
    v.mode = mode
    v.heartbeat()
    assert v.phase is Phase.LANDING and not v.machine.streaming
    while not v.machine.done:
        v.event(Tick, 0.25)
    e = v.machine.ending
    assert e.phase is Phase.LINK_LOST and e.exit_code == ExitCode.FAILED
    assert "last seen landing in LAND" in e.vehicle and "lands on" in e.vehicle and "failsafe" not in e.vehicle


def test_a_frame_overtaken_on_the_way_is_not_counted_lost():
    """At 50 +/- 20 ms of jitter frames arrive out of order: each was counted lost when a newer one came first
    (frames_lost x1.9). Late is not lost; lost is lost; a duplicate is neither."""
    health, rx, autopilot = LinkHealth(), codec(), codec(1, 1)
    frames = [encode(autopilot, M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)) for _ in range(600)]
    order = list(range(600))
    for k in range(0, 598, 3):  # every third pair swapped, across the sequence's wrap (at 256 and 512)
        order[k], order[k + 1] = order[k + 1], order[k]
    lost = set(range(10, 600, 50))  # and 12 lost outright
    arrived = [frames[k] for k in order if k not in lost] + [frames[599]]  # the last one twice
    for f in arrived:
        for m in decode(rx, f):
            health.seen(m)
    assert health.sequence_gaps == {"1/1": len(lost)}


# -- item 8: the flight record is bounded ------------------------------------------------------------------


def test_an_hour_of_flight_keeps_a_bounded_record():
    """60 vehicle minutes fed to the machine as synthetic frames (10 Hz positions, one reading every 4 s: a resume
    and a hold each time; no stall watch, the vehicle stays put): the record's tracks and events stop
    growing at their bounds, with the first sample, the newest and the whole flight's span kept."""
    v = Vehicle(options=MachineOptions(stall_s=1e9))
    v.offboard()
    start_t, hz = v.t, 10
    for k in range(60 * 60 * hz):
        if k % hz == 0:
            v.heartbeat(dt=0.0)
        if k % (4 * hz) == 0:
            v.scan()
            v.t -= 0.05  # (a scan comes with the position, not 50 ms before it)
        v.position(dt=1 / hz)
        v.out.clear()  # (the test's own list of outputs; the shell keeps none)
    assert v.phase in (Phase.FLYING, Phase.HOLDING), v.machine.record.events[-3:]
    rec = v.machine.record
    assert v.t - start_t >= 3599.9
    assert len(rec.track) <= TRACK_KEPT + 1 and len(rec.airborne) <= TRACK_KEPT + 1
    assert rec.track.thinned > 0 and len(rec.track) + rec.track.thinned >= 60 * 60 * hz
    assert rec.track[0][0] <= start_t + 1.0 and rec.track[-1][0] == rec.airborne[-1][0] >= v.t - 1e-6
    assert len(rec.events) <= EVENTS_KEPT and len(rec.holds) <= EVENTS_KEPT and rec.events.dropped > 500
    assert rec.events[0][0] < start_t and rec.events[-1][0] > v.t - 4.5  # the flight's start and its newest


def test_a_thinned_track_keeps_the_first_the_newest_and_one_stride_between():
    for n in range(1, 200):
        track = Thinned(8)
        for k in range(n):
            track.append(k)
        assert track[0] == 0 and track[-1] == n - 1 and track == sorted(track) and len(track) <= 9
        assert all(k % track.stride == 0 for k in track[:-1]) and len(track) + track.thinned == n


def test_a_ground_station_that_keeps_knocking_gets_a_place_among_16_beating_peers_and_a_flood_does_not():
    table = PeerTable(max_peers=MAX_PEERS)
    beaters = [("beater", k) for k in range(MAX_PEERS)]
    flood = iter(("flood", k) for k in range(100_000))
    in_at = None
    for step in range(300):  # 30 wall seconds in 0.1 s steps
        now = step * 0.1
        if step % 10 == 0:
            for k, b in enumerate(beaters):
                table.heard(b, k, now + k * 1e-3)  # every one beats at 1 Hz, for good
        if step < 40:  # a flood first: 300 newcomers a second, three datagrams each, then gone
            for _ in range(30):
                port = next(flood)
                assert not any(table.heard(port, 0, now) for _ in range(3))
        if step >= 50 and step % 10 == 5:  # a new ground station from t = 5 s, beating at 1 Hz
            if table.heard("gcs", 99, now) and in_at is None:
                in_at = now
    assert table.refused >= 40 * 30 * 3 and all(b[0] == "beater" for b in table.evicted)  # the flood took no place
    assert in_at is not None and 5.0 + KNOCK_S <= in_at <= 5.0 + KNOCK_S + 1.0
    assert len(table) == MAX_PEERS and len(table.evicted) >= 1


def test_positions_never_answered_are_not_kept_for_good():
    """A position's arrival is kept until its first answer; on the ground and while landing none goes out."""
    v = Vehicle()
    drive = Drive(v.machine)
    for k in range(30 * 600):  # ten minutes of positions on the ground
        drive.feed(wire(M.MAVLink_local_position_ned_message(k * 33, 0, 0, 0, 0, 0, 0)), k / 30, k * 33_000)
    assert len(drive._arrivals) <= ARRIVALS_KEPT


# -- item 6: the setpoint stream has its own rate, whatever the telemetry's ------------------------------------


def offboard_through_the_drive(position_hz, seconds=5.0, foreign_per_position=0):
    """`seconds` of vehicle time in offboard with positions at `position_hz`, fed as the shell feeds them (through
    the drive loop, each answer sent at once at its position's time); a reading every 0.1 s, a heartbeat every 1 s;
    after each, `foreign_per_position` positions from system 2 tagged a millisecond apart just before the next.
    Returns the drive and the tags of the vehicle's positions fed."""
    foreign = codec(2, 1)
    v = Vehicle(options=MachineOptions(stall_s=1e9))
    v.offboard()
    drive = Drive(v.machine)
    t0, fed = v.t, []
    now = {"t": t0}

    def send(sp):
        drive.sent(sp.tag_ms, int(now["t"] * 1e6) + 500, now["t"] + 0.0005)

    for k in range(int(seconds * position_hz)):
        t = t0 + k / position_hz
        if int(t * 10) != int((t - 1 / position_hz) * 10):
            v.t = t
            v.scan()
            if int(t) != int(t - 1 / position_hz):
                v.heartbeat(dt=0.0)
        now["t"] = v.t = t
        tag = int(round(t * 1000))
        x, y, z = v.local
        drive.feed_batch([(int(t * 1e6), wire(M.MAVLink_local_position_ned_message(tag, x, y, z, 0, 0, 0)), t)], send)
        fed.append(tag)
        for j in range(1, foreign_per_position + 1):
            ahead = tag + round(1000 / position_hz) - j
            [msg] = decode(codec(), encode(foreign, M.MAVLink_local_position_ned_message(ahead, 50, 50, -9, 0, 0, 0)))
            drive.feed_batch([(int(t * 1e6) + j, msg, t)], send)
    assert v.phase in (Phase.FLYING, Phase.HOLDING), v.machine.record.events[-3:]
    return drive, fed


def test_a_flood_of_positions_is_answered_at_the_offboard_streams_own_rate_not_the_telemetrys():
    """Issue 23.6: a peer's SET_MESSAGE_INTERVAL took LOCAL_POSITION_NED to ~300 Hz and the companion answered each
    one (a planner step and a setpoint each, p99 latency 43 ms). The stream stays within OFFBOARD_MAX_HZ (60 Hz, 1.2 x
    the 50 Hz cap PX4 gives an onboard position stream), and at its bound: it thins the flood, it does not stop."""
    drive, fed = offboard_through_the_drive(300.0)
    rate = drive.sends.rate_hz
    assert OFFBOARD_MAX_HZ * 0.95 <= rate <= OFFBOARD_MAX_HZ * 1.02, rate
    assert drive.positions_over_rate >= len(fed) * 0.75  # the machine planned for one position in five
    assert drive.sends.max_gap_s <= 2.5 / OFFBOARD_MAX_HZ


@pytest.mark.parametrize("position_hz", [30.0, 50.0])
def test_an_autopilot_at_its_own_stream_cap_has_every_position_answered(position_hz):
    """PX4's 30 Hz and the 50 Hz cap: every position answered (a lockstepped sim waits for each answer)."""
    drive, fed = offboard_through_the_drive(position_hz)
    assert drive.positions_over_rate == 0 and drive.sends.count == len(fed)


def test_another_systems_positions_do_not_spend_the_vehicles_share_of_the_stream():
    """A router may carry another vehicle's LOCAL_POSITION_NED (the machine ignores them): ten of them tagged just
    before each of the vehicle's own must not take its answers (one gate for all senders answered one in three)."""
    drive, fed = offboard_through_the_drive(30.0, foreign_per_position=10)
    assert drive.sends.count == len(fed)


def test_the_gate_starts_again_when_the_vehicles_clock_does_and_reordered_positions_refill_nothing():
    gate = PositionGate()
    assert all(gate.admit(1000 + k) for k in range(OFFBOARD_BURST))  # a burst, back to back
    assert not gate.admit(1003) and not gate.admit(990)  # nothing left; one overtaken on the way refills nothing
    assert gate.admit(1003 + round(1000 / OFFBOARD_MAX_HZ))  # one period on: one more
    assert gate.admit(10) and gate.admit(11)  # a reboot's clock (back by 1 s or more): a new gate


# -- item 8: the send and latency statistics are bounded -------------------------------------------------------


@pytest.mark.parametrize("q", [0, 1, 50, 90, 99, 99.9, 100])
def test_a_latency_quantile_from_the_histogram_is_numpys_percentile_within_half_a_percent(q):
    rng = np.random.default_rng(7)
    # what a flight measures: most answers in a few ms, a long tail (a planner step, a loaded machine), a few stalls
    samples = np.concatenate([rng.lognormal(np.log(0.003), 0.5, 20000), rng.uniform(0.02, 0.2, 300),
                              [1.5, 4e-7, 0.0]])
    hist = LatencyHistogram()
    for s in rng.permutation(samples):
        hist.add(float(s))
    exact = float(np.percentile(samples, q))
    assert abs(hist.quantile(q) - exact) <= max(exact * (LATENCY_BIN_RATIO ** 0.5 - 1), LATENCY_MIN_S)
    assert hist.n == len(samples) and hist.max_s == 1.5 and hist.min_s == 0.0


def test_three_hours_of_sends_and_latencies_take_no_more_memory_than_one():
    """The statistics were two lists of samples, ~7 MiB per vehicle hour at 30 Hz; now their memory is constant."""
    def grown(seconds):
        tracemalloc.start()
        stats = SendStats()
        before = tracemalloc.get_traced_memory()[0]
        for k in range(int(seconds * 10)):  # (10 Hz: under tracemalloc every sample costs ~30 us)
            stats.sent(k / 10)
            stats.latency.add(0.002 + (k % 97) * 1e-4)
        size = tracemalloc.get_traced_memory()[0] - before
        tracemalloc.stop()
        return size, stats
    hour, stats = grown(3600)
    three_hours, _ = grown(3 * 3600)
    # the bins are allocated up front (15 KiB); a count past 256 is an int object of its own, one per bin at most
    assert three_hours <= hour + 1024 and hour < 64 * 1024
    assert stats.count == 36000 and stats.rate_hz == pytest.approx(10.0) and stats.max_gap_s == pytest.approx(0.1)


# -- the finish under loss: a land whose answer was lost, and the vehicle lands all the same --------------------


@pytest.mark.parametrize("autopilot, land_mode", [(M.MAV_AUTOPILOT_PX4, PX4_LAND),
                                                  (M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.COPTER_MODE_LAND)])
def test_a_land_whose_answer_is_lost_and_the_vehicle_lands_is_a_finished_flight(autopilot, land_mode):
    """At 20 % loss against a separate sim the COMMAND_ACK of the land was lost while the vehicle took it: it landed
    and disarmed while the machine still waited in FINISHING for MAVSDK's answer, and the flight ended FAILED "the
    vehicle disarmed while finishing". Asked to land, landed and disarmed on the ground is the flight's end."""
    v = Vehicle(autopilot=autopilot)
    v.offboard()
    v.fly_to_end()
    assert v.phase is Phase.FINISHING and v.runs()[-1] is Action.LAND  # asked; no answer comes
    v.mode = land_mode
    v.heartbeat()
    v.land()
    e = v.machine.ending
    assert e is not None and (e.phase, e.exit_code, e.vehicle) == (Phase.FINISHED, ExitCode.OK, "landed and disarmed")
    assert e.reason is None and v.machine.done


def test_a_disarm_in_the_air_while_finishing_is_still_a_fall():
    v = Vehicle()
    v.offboard()
    v.fly_to_end()
    assert v.phase is Phase.FINISHING
    v.armed = False  # 10 m up: not a landing
    v.heartbeat()
    e = v.machine.ending
    assert e.phase is Phase.FAILED and "disarmed while finishing" in e.reason and "m up" in e.vehicle


# -- a lost position estimate (PX4's GPS off or wrong): named as such, not as a silent link ----------------------


def _position_stops(v, seconds, attitude_hz=20, mode_at=None, mode=None):
    """`seconds` of vehicle time in which the autopilot still beats (1 Hz) and sends ATTITUDE, but no valid
    position: its estimator reports none (PX4 sends only a valid LOCAL_POSITION_NED). With mode_at, its heartbeat
    shows `mode` from then (its failsafe)."""
    start = v.t
    for k in range(1, int(seconds * attitude_hz) + 1):
        t = start + k / attitude_hz
        if mode_at is not None and t - start >= mode_at:
            v.mode = mode
        if k % attitude_hz == 0 or (mode_at is not None and abs(t - start - mode_at) < 0.5 / attitude_hz):
            v.heartbeat(dt=t - v.t)
        else:
            v.feed(M.MAVLink_attitude_message(int(t * 1000), 0, 0, 0, 0, 0, 0), dt=t - v.t)
        if v.machine.done or v.phase is Phase.LANDING:
            return


def test_positions_that_stop_while_the_autopilot_beats_are_a_lost_position_estimate_and_it_lands():
    v = Vehicle()
    v.offboard()
    for _ in range(20):
        v.fly_step()
    assert v.phase is Phase.FLYING
    lost_at = v.t
    _position_stops(v, 3.0)
    assert v.phase is Phase.LANDING and v.runs()[-1] is Action.LAND
    events = [text for t, text in v.machine.record.events if t > lost_at]
    assert not any("silent" in e for e in events), events  # the link was never silent: ATTITUDE and heartbeats came
    assert any("position estimate was lost" in e for e in events), events
    assert v.t - lost_at <= 1.5
    v.done(Action.LAND)
    v.mode = PX4_LAND
    v.heartbeat()
    v.armed = False  # it lands with no position reported: its last one is still 10 m up
    v.heartbeat()
    e = v.machine.ending
    assert e.phase is Phase.FAILED and e.exit_code == ExitCode.FAILED and "position estimate was lost" in e.reason
    assert e.vehicle.startswith("landed and disarmed") and "m up" not in e.vehicle


def test_a_failsafe_descend_as_the_positions_stop_is_named_the_lost_position_not_a_mode_nobody_asked_for():
    v = Vehicle()
    v.offboard()
    for _ in range(20):
        v.fly_step()
    _position_stops(v, 2.0, mode_at=0.4, mode=PX4_LAND)  # PX4's Descend shows 0.4 s after the last position
    assert v.phase is Phase.LANDING, v.machine.record.events[-3:]
    assert "position estimate was lost" in v.said() and "did not ask for" not in v.said()


def test_a_land_chosen_by_someone_else_while_the_positions_come_is_still_handed_over():
    v = Vehicle()
    v.offboard()
    for _ in range(5):
        v.fly_step()
    v.mode = PX4_LAND  # a ground station's LAND: positions go on
    v.heartbeat(dt=0.01)
    assert not v.machine.streaming  # the setpoints stop at once
    v.position(dt=0.03)
    e = v.machine.ending
    assert e.phase is Phase.HANDED_OVER and "LAND" in e.reason and "position" not in e.reason


# -- item 1's Done-when, measured: the ArduPilot flavour halts within GUID_TIMEOUT plus its braking ----------------


def test_ardupilot_halts_within_guid_timeout_and_its_braking_once_the_setpoints_stop():
    """The fault matrix's kill row read "still +9.7 s": the vehicle halts GUID_TIMEOUT (3 s) plus its braking at
    WPNAV_ACCEL after the last target, past the point the moved-on target had reached, and then flies back to that
    point (ArduCopter's posvelaccel_control_run keeps guided_pos_target_cm and zeroes only the velocity and
    acceleration), where it settles: the 9.7 s are the way back, at a walking pace, not a vehicle flying on."""
    from tests.test_sim_core import flying, setpoint
    ap = flying("ardupilot", alt=5.0)
    start = ap.t_s
    for k in range(50):  # 5 s of a target moving north at 5 m/s, at 10 Hz; then nothing (the companion killed)
        ap.step(start + 0.1 * k)
        setpoint(ap, 5.0 * 0.1 * k, 0.0, -5.0, mask=3520, vel=(5.0, 0.0, 0.0))
    last_t, speed = ap.t_s, math.hypot(ap.vehicle.vn, ap.vehicle.ve)
    timeout_s, accel = ap.params["GUID_TIMEOUT"], ap.params["WPNAV_ACCEL"] / 100.0
    halted = None
    trace = []
    while ap.t_s < last_t + 15.0:
        ap.step(ap.t_s + 0.02)
        v = math.hypot(ap.vehicle.vn, ap.vehicle.ve)
        trace.append((ap.t_s - last_t, v, ap.vehicle.north_m))
        if halted is None and ap.t_s - last_t > timeout_s and v < 0.2:
            halted = ap.t_s - last_t
    braking_s = speed / accel + accel / (ap.params["PSC_JERK_XY"])  # v / a, plus the jerk-limited ramp to a
    assert halted is not None and halted <= timeout_s + braking_s + 0.3, (halted, speed)
    assert max(v for t, v, _ in trace if t > halted) < 0.6 * speed  # after the halt: the way back, slower
    assert ap.phase == "offboard" and trace[-1][1] < 0.05  # settled, in GUIDED


def test_a_blackout_that_ends_with_a_frame_before_the_first_position_is_not_a_lost_position_estimate():
    v = Vehicle()
    v.offboard()
    for _ in range(10):
        v.fly_step()
    v.feed(M.MAVLink_attitude_message(int((v.t + 2.0) * 1000), 0, 0, 0, 0, 0, 0), dt=2.0)  # 2 s of nothing, then this
    v.event(Tick, 0.05)
    assert "position estimate was lost" not in v.said() and v.phase is Phase.FLYING


def test_one_frame_after_the_last_position_then_silence_is_a_lost_link_not_a_lost_position_estimate():
    # the fault matrix's PX4 mavlink_signal OFF: the injection's ACK came after the last position, then nothing;
    # the companion named a lost estimate at +1.4 s and asked a land, where the link had gone silent
    v = Vehicle()
    v.offboard()
    for _ in range(10):
        v.fly_step()
    v.feed(M.MAVLink_attitude_message(int((v.t + 0.03) * 1000), 0, 0, 0, 0, 0, 0), dt=0.03)
    for _ in range(40):
        v.event(Tick, 0.1)
        if v.machine.done:
            break
    e = v.machine.ending
    assert e is not None and e.phase is Phase.LINK_LOST, e
    assert "position estimate was lost" not in v.said() and Action.LAND not in v.runs()


@pytest.mark.parametrize("answered_first", [False, True])
def test_a_land_refused_because_the_vehicle_has_landed_is_a_landing_not_a_fault(answered_first):
    """The loss matrix, PX4 concave-trap at 20 % against a separate sim, seed 10: the land went through, its answer
    was lost, and a resend was refused "vehicle is landed": FAILED "land refused", the vehicle landed and disarmed.
    On the ground is what the land asked for."""
    from companion.flight.vocabulary import Outcome
    v = Vehicle()
    v.offboard()
    v.fly_to_end()
    assert v.phase is Phase.FINISHING
    if answered_first:
        v.done(Action.LAND)
        assert v.phase is Phase.LANDING
    v.mode = PX4_LAND
    v.heartbeat()
    while v.local[2] < 0:
        v.local[2] = min(v.local[2] + 2.0, 0.0)
        v.position()
    v.statustext("land refused: vehicle is landed", M.MAV_SEVERITY_WARNING)
    v.done(Action.LAND, Outcome.DENIED)
    assert v.machine.ending is None and v.phase is Phase.LANDING
    v.armed = False
    v.heartbeat()
    e = v.machine.ending
    assert (e.phase, e.exit_code, e.vehicle) == (Phase.FINISHED, ExitCode.OK, "landed and disarmed"), e


def test_an_offboard_mode_request_lost_three_times_is_asked_again_until_it_goes_through():
    """The loss matrix, PX4 paper-fig6 at 20 % against a separate sim, seed 2, ended "offboard mode refused: no
    answer" (not reproduced on a second run: the loss falls by wall-clock order); three DO_SET_MODE all lost is a way
    there, 0.2^3 = 0.8 % of flights at 20 % loss."""
    from tests.test_flight import PX4_OFFBOARD
    v = Vehicle()
    v.climb()
    assert v.phase is Phase.STARTING_OFFBOARD
    asked = 0
    while asked < 4 and v.phase is Phase.STARTING_OFFBOARD:
        v.position(dt=0.05)
        v.scan()
        if v.t % 1.0 < 0.05:
            v.heartbeat(dt=0.0)
        asked = len([c for c in v.commands() if c.command == M.MAV_CMD_DO_SET_MODE])
    assert asked == 4 and v.phase is Phase.STARTING_OFFBOARD, (asked, v.machine.record.events[-2:])
    v.mode = PX4_OFFBOARD  # the fourth went through
    v.heartbeat()
    assert v.phase is Phase.FLYING
