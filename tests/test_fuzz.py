"""Hostile input at both ends, fuzzed from a seed (rerun a failure with the seed in its id), bounded by a count of
inputs, never by time.

The generator builds MAVLink 2 frames with valid CRCs of the message types each end handles, with field values
drawn to hurt (NaN, infinities, float32 extremes, huge coordinates, out-of-range enums, commands for other
systems), and mixes in random bytes, truncated frames, oversized garbage and frames with a flipped bit. The sim's
core takes them socket-free (fast: thousands of inputs); over loopback UDP a flood from hundreds of source ports
meets the sim's shell, and a fake vehicle sends the same mix to a real `companion fly` process.
"""

from __future__ import annotations

import asyncio
import math
import os
import random
import select
import signal
import socket
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.link.codec import codec, decode
from companion.sim.autopilot import Autopilot
from companion.sim.protocol import Protocol
from companion.sim.shell import MAX_PEERS, SimShell
from companion.world.mission import parse_mission
from tests.conftest import MISSIONS, ROOT, free_port

SEEDS = [1, 2]
FLOATS = [math.nan, math.inf, -math.inf, 0.0, -0.0, 3.4e38, -3.4e38, 1.4e-45, 1e9, -1e9, 1e6, 0.5, -1.0, 1.0,
          21196.0, 2989.0, 6.0, 4.0]

SIM_TYPES = [M.MAVLink_command_long_message, M.MAVLink_command_int_message,
             M.MAVLink_set_position_target_local_ned_message, M.MAVLink_param_set_message,
             M.MAVLink_param_request_read_message, M.MAVLink_param_request_list_message,
             M.MAVLink_request_data_stream_message, M.MAVLink_set_mode_message, M.MAVLink_timesync_message,
             M.MAVLink_ping_message, M.MAVLink_mission_request_list_message, M.MAVLink_heartbeat_message,
             M.MAVLink_set_position_target_global_int_message, M.MAVLink_manual_control_message]
COMPANION_TYPES = [M.MAVLink_heartbeat_message, M.MAVLink_local_position_ned_message, M.MAVLink_attitude_message,
                   M.MAVLink_home_position_message, M.MAVLink_obstacle_distance_message,
                   M.MAVLink_distance_sensor_message, M.MAVLink_statustext_message, M.MAVLink_sys_status_message,
                   M.MAVLink_extended_sys_state_message, M.MAVLink_command_ack_message,
                   M.MAVLink_global_position_int_message, M.MAVLink_timesync_message, M.MAVLink_altitude_message]
COMMANDS = [M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND, M.MAV_CMD_DO_SET_MODE,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_SET_MESSAGE_INTERVAL,
            M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_GET_HOME_POSITION, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 65535]
# the commands a NaN or an infinity in every parameter makes meaningless (PX4 reads a NaN in NAV_TAKEOFF, NAV_LAND
# and RTL as "the default", as MAVSDK sends them: those are valid)
NAN_REFUSED = [M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_DO_CHANGE_SPEED,
               M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_REQUEST_MESSAGE, 0, 65535]
INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
              "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
              "int64_t": (-2**63, 2**63 - 1)}


def _value(rng: random.Random, kind: str, name: str):
    if kind in ("float", "double"):
        return rng.choice(FLOATS) if rng.random() < 0.7 else rng.uniform(-1e4, 1e4)
    if kind == "char":
        return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 60)))
    lo, hi = INT_RANGES[kind]
    if name == "command":
        return rng.choice(COMMANDS)
    return rng.choice([lo, hi, 0, 1, rng.randint(lo, hi)])


def random_message(rng: random.Random, types: list, target: int | None = None) -> M.MAVLink_message:
    """A message of one of `types` with every field drawn by _value (arrays element by element)."""
    cls = rng.choice(types)
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    args = []
    for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = lengths.get(name, 0)
        if kind == "char":
            args.append(_value(rng, kind, name)[:n or 255])
        elif n:
            args.append([_value(rng, kind, name) for _ in range(n)])
        else:
            args.append(_value(rng, kind, name))
    msg = cls(*args)
    if target is not None and hasattr(msg, "target_system"):
        msg.target_system = target
    return msg


def frame(rng: random.Random, msg: M.MAVLink_message, sysid: int = 255, compid: int = 190) -> bytes:
    return msg.pack(M.MAVLink(None, srcSystem=sysid, srcComponent=compid))


def hostile_datagram(rng: random.Random, types: list, target: int | None = None) -> bytes:
    """One datagram: valid-CRC frames, random bytes, a truncated or bit-flipped frame, or oversized garbage."""
    roll = rng.random()
    good = frame(rng, random_message(rng, types, target), rng.randrange(256), rng.randrange(256))
    if roll < 0.5:
        return b"".join([good] + [frame(rng, random_message(rng, types, target)) for _ in range(rng.randrange(3))])
    if roll < 0.6:
        return good[:rng.randrange(1, len(good))]  # truncated
    if roll < 0.7:
        i = rng.randrange(len(good))
        return good[:i] + bytes([good[i] ^ (1 << rng.randrange(8))]) + good[i + 1:]  # a flipped bit: bad CRC
    if roll < 0.8:
        return b"\xfd\xff" + bytes(rng.randrange(256) for _ in range(rng.randrange(300, 3000)))  # oversized
    if roll < 0.9:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
    return good + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))) + good  # garbage between frames


def mission():
    return parse_mission({"name": "fuzz", "start": [50, 50], "waypoints": [[90, 50]],
                          "world": {"bounds": [[0, 0], [100, 100]],
                                    "obstacles": [{"type": "box", "min": [70, 40], "max": [75, 60]}]}})


def hovering(flavour: str) -> Autopilot:
    """Armed, taken off to 10 m and holding (GUIDED for ArduPilot), by the book."""
    ap = Autopilot(mission(), flavour, arm_delay_s=0.0, params={"MIS_TAKEOFF_ALT": 10.0} if flavour == "px4" else None)
    ap.step(0.1)

    def command(c, *p):
        p = list(p) + [0.0] * (7 - len(p))
        msg = M.MAVLink_command_long_message(1, 1, c, 0, *p)
        msg._header = M.MAVLink_header(msg.id, srcSystem=255, srcComponent=190)
        ap.handle(msg)

    if flavour == "ardupilot":
        command(M.MAV_CMD_DO_SET_MODE, 1, 4)
    command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10.0 if flavour == "ardupilot" else math.nan)
    ap.step(ap.t_s + 12.0)
    assert ap.phase in ("hold", "offboard") and ap.vehicle.altitude_m > 9.5
    return ap


def state(ap: Autopilot):
    return ap.phase, ap.mode, dict(ap.params.values), dict(ap.intervals), ap.speed_limit_m_s


# -- the sim's core, socket-free: thousands of inputs each ------------------------------------------------------

@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("seed", SEEDS)
def test_hostile_bytes_for_other_systems_and_bad_values_change_nothing(flavour, seed):
    """Frames for other system ids (anything in them), commands with a NaN or an infinity where a number is
    needed, out-of-range parameters, invalid or out-of-fence targets, and broken bytes: no state change."""
    rng = random.Random(seed)
    ap = hovering(flavour)
    proto, before, where = Protocol(ap), state(ap), ap.vehicle.position
    for k in range(700):
        roll = rng.random()
        if roll < 0.5:
            data = hostile_datagram(rng, SIM_TYPES, target=rng.randrange(2, 256))  # another system
        elif roll < 0.7:  # ours, with a NaN or an infinity in every parameter a command could use
            c = rng.choice(NAN_REFUSED)
            bad = rng.choice([math.nan, math.inf, -math.inf])
            data = frame(rng, M.MAVLink_command_long_message(1, 1, c, 0, *[bad] * 7))
        elif roll < 0.85:  # ours: a parameter out of its range or not finite
            name = rng.choice(ap.params.names).encode()
            value = rng.choice([math.nan, math.inf, -math.inf, 3.4e38, -3.4e38])
            data = frame(rng, M.MAVLink_param_set_message(1, 1, name, value, M.MAV_PARAM_TYPE_REAL32))
        else:  # ours: a target that is not finite, too fast, or outside the geofence
            x = rng.choice([math.nan, math.inf, 1e6, -3.4e38, 5000.0])
            data = frame(rng, M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, M.MAV_FRAME_LOCAL_NED, rng.choice([2552, 3576, 3520, 0]), x, 0.0, rng.choice([-10.0, -900.0]),
                rng.choice([0.0, 2000.0, math.nan]), 0.0, 0.0, 0, 0, 0, 0.0, 0.0))
        proto.receive(("fuzz", k % 7), data)
        ap.step(ap.t_s + 0.01)
    ap.step(ap.t_s + 5.0)
    assert state(ap) == before
    assert ap.truth.dropped["handler_error"] == 0, ap.truth.dropped
    assert math.dist(ap.vehicle.position, where) < 1.0 and ap.truth.collisions == []
    assert proto.stats.bad_frames > 0 and sum(ap.truth.dropped.values()) > 150
    assert len(ap.truth.statustexts) <= 1000  # refusals are answered once a second, not once a message


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("seed", SEEDS)
def test_random_frames_for_us_never_crash_the_sim_nor_grow_it_without_bound(flavour, seed):
    """Anything at all addressed to the vehicle (valid commands included, so the state may change): the sim never
    raises, the vehicle's state stays finite, and what it keeps stays bounded."""
    rng = random.Random(seed)
    ap = hovering(flavour)
    ap.truth.max_samples = 200
    proto = Protocol(ap)
    for k in range(700):
        proto.receive(("fuzz", k % 3), hostile_datagram(rng, SIM_TYPES, target=rng.choice([0, 1])))
        ap.step(ap.t_s + 0.02)
    ap.step(ap.t_s + 5.0)
    v = ap.vehicle
    assert all(map(math.isfinite, (*v.position, *v.velocity, v.yaw_rad)))
    assert ap.truth.dropped["handler_error"] == 0, ap.truth.dropped
    # what it keeps is bounded whatever came in: samples, events, the texts it rate-limits, one parser per peer
    assert len(ap.truth.samples) <= 200 and ap.truth.thinned > 0
    assert len(ap.truth.mode_changes) <= 4096 and len(ap.truth.statustexts) <= 4096
    assert len(ap._text_t_s) <= 257 and len(proto._rx) == 3


# -- over loopback --------------------------------------------------------------------------------------------

async def test_a_flood_from_many_source_ports_is_bounded_and_the_peer_flying_the_sim_keeps_its_link():
    rng = random.Random(7)
    port = free_port()
    sim = await SimShell.start(mission(), "px4", out=[f"udpin:127.0.0.1:{port}"], speedup=5.0, arm_delay_s=0.0)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.setblocking(False)
    socks: list[socket.socket] = []
    try:
        hello = frame(rng, M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        gcs.sendto(hello, ("127.0.0.1", port))
        await sim.sleep(1.0)
        before = state(sim.autopilot)
        sent = 0
        for k in range(400):  # 400 source ports, 3 datagrams each: for other systems, or broken
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            for _ in range(3):
                s.sendto(hostile_datagram(rng, SIM_TYPES, target=rng.randrange(2, 256)), ("127.0.0.1", port))
                sent += 1
            if k % 50 == 0:
                gcs.sendto(hello, ("127.0.0.1", port))
                await asyncio.sleep(0.01)
        await sim.sleep(1.0)
        while True:  # drain what the sim sent the ground station during the flood
            try:
                gcs.recv(65536)
            except BlockingIOError:
                break
        await sim.sleep(2.0)  # still served after it: heartbeats arrive
        heard = codec()
        frames = []
        while True:
            try:
                frames += decode(heard, gcs.recv(65536))
            except BlockingIOError:
                break
        stats = sim.stats()
        assert any(m.get_type() == "HEARTBEAT" for m in frames)
        assert stats["peers"] <= MAX_PEERS and stats["peers_refused"] > 0
        assert state(sim.autopilot) == before and sim.autopilot.truth.dropped["handler_error"] == 0
        assert sim._task is not None and not sim._task.done()  # the clock runs on
    finally:
        gcs.close()
        for s in socks:
            s.close()
        await sim.stop()


def test_a_sim_that_fails_exits_3_and_still_writes_its_truth(tmp_path, monkeypatch, capsys):
    from companion.commands import cli

    real = Autopilot._physics_step

    def failing(self):
        if self.t_s > 1.0:
            raise ZeroDivisionError("a bug in the sim")
        real(self)

    monkeypatch.setattr(Autopilot, "_physics_step", failing)
    truth = tmp_path / "truth.json"
    code = cli.main(["sim", "--out", f"udpout:127.0.0.1:{free_port()}", "--speedup", "10", "--duration", "30",
                     "--truth", str(truth)])
    err = capsys.readouterr().err
    assert code == 3 and "the sim failed: ZeroDivisionError: a bug in the sim" in err and "Traceback" not in err
    import json
    written = json.loads(truth.read_text())
    assert written["samples"] and written["samples"][-1]["t_s"] <= 1.0


def test_a_fake_vehicle_sending_hostile_frames_never_crashes_the_companion():
    """A real `companion fly` process against a fake PX4 whose every other frame is hostile: it ends by itself or
    on Ctrl-C, with one of its own exit codes, no traceback, and no control character of the vehicle's on the
    terminal."""
    rng = random.Random(11)
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "companion.commands.cli", "fly", str(MISSIONS / "paper-fig6.json"),
                             "--connect", f"udpin://127.0.0.1:{port}", "--no-log", "--connect-timeout", "10",
                             "--link-timeout", "2"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    px4 = M.MAVLink(None, srcSystem=1, srcComponent=1)
    first = b""
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 60)  # "connecting to ...": it listens now
        assert ready, "the companion printed nothing"
        first = proc.stdout.readline()
        sent = 0
        for k in range(1500):
            if k % 20 == 0:  # a plausible PX4, so the link locks to this sender
                hb = M.MAVLink_heartbeat_message(2, 12, 0x1D, 0x03040000, 3, 3)
                vehicle.sendto(hb.pack(px4), ("127.0.0.1", port))
                vehicle.sendto(M.MAVLink_statustext_message(
                    2, b"\x1b[2J\x1b]0;owned\x07\rCRIT evil\x1b[31m", 0, 0).pack(px4), ("127.0.0.1", port))
            msg = random_message(rng, COMPANION_TYPES)
            data = msg.pack(px4) if rng.random() < 0.6 else hostile_datagram(rng, COMPANION_TYPES)
            vehicle.sendto(data, ("127.0.0.1", port))
            sent += 1
            if k % 25 == 0:
                time.sleep(0.02)
        time.sleep(1.0)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=90)
    finally:
        vehicle.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    text = (first + out).decode(errors="replace")
    assert proc.returncode in (1, 2, 130), (proc.returncode, text[-2000:], err[-2000:])
    assert b"Traceback" not in err, err.decode(errors="replace")[-3000:]
    assert "\x1b]0;" not in text and "\x07" not in text and "\x1b[2J" not in text
    assert "Error in log callback" not in text
    assert b"\x1b" not in err  # neither the vehicle's bytes nor MAVSDK's own coloured log reach the terminal


def test_the_vehicles_statustext_reaches_the_terminal_without_control_characters():
    from companion.flight.vocabulary import Say
    from tests.test_flight import Vehicle

    v = Vehicle()
    v.armed = True
    v.heartbeat()
    hostile = b"\x1b[2J\x1b]0;owned\x07\rmotor \x1b[31mfailure\x00"
    said = v.feed(M.MAVLink_statustext_message(M.MAV_SEVERITY_CRITICAL, hostile, 0, 0))
    (line,) = [a.text for a in said if isinstance(a, Say)]
    assert "motor" in line and "failure" in line and all(c.isprintable() for c in line), repr(line)
    assert all(c.isprintable() for c in v.machine.record.statustexts[-1][2])
    for _ in range(500):  # a chunked text that never ends: kept to 40 chunks, then flushed
        v.feed(M.MAVLink_statustext_message(M.MAV_SEVERITY_INFO, b"x" * 50, 7, 0), dt=0.001)
    assert len(v.machine.vehicle._statustexts._chunks.get(7, [])) < 40 and len(v.machine.record.statustexts) < 20
