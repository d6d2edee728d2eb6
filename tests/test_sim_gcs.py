"""pymavlink as a ground station against the sim over loopback UDP (both flavours): heartbeat,
mode mapping, the parameter protocol, arming; ArduPilot's pre-arm refusal and silent streams;
PX4's offboard-loss failsafe and its OBSTACLE_DISTANCE stream. The blocking pymavlink side runs
in a thread while the sim runs on the test's event loop."""

from __future__ import annotations

import asyncio
import os
import socket
import time

import pytest

os.environ["MAVLINK20"] = "1"  # the sim speaks MAVLink 2 (OBSTACLE_DISTANCE needs it)
from pymavlink import mavutil  # noqa: E402

from companion.link.url import MavlinkUrl  # noqa: E402
from companion.sim.autopilot import Autopilot  # noqa: E402
from companion.sim.shell import TCP_QUEUE_BYTES, SimShell, _Link  # noqa: E402
from companion.world.mission import parse_mission  # noqa: E402
from tests.conftest import free_port

SPEEDUP = 5.0


def world():
    return parse_mission({"name": "post", "start": [50, 50], "waypoints": [[90, 50]], "altitude": 5.0,
                          "world": {"bounds": [[0, 0], [100, 100]],
                                    "obstacles": [{"type": "circle", "center": [58, 50], "radius": 1.0}]}})


def gcs(port: int):
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                   dialect="ardupilotmega")
    assert m.wait_heartbeat(timeout=10) is not None
    return m


def recv(m, kind: str | list[str], timeout: float = 10.0, cond=None):
    msg = m.recv_match(type=kind, blocking=True, timeout=timeout, condition=cond)
    assert msg is not None, f"no {kind} within {timeout} s"
    return msg


def command(m, cmd: int, *p: float):
    p = list(p) + [0.0] * (7 - len(p))
    m.mav.command_long_send(m.target_system, m.target_component, cmd, 0, *p)
    return recv(m, "COMMAND_ACK", cond=f"COMMAND_ACK.command=={cmd}")


async def with_sim(flavour: str, gcs_side, **core):
    port = free_port()
    sim = await SimShell.start(world(), flavour, out=[f"udpout:127.0.0.1:{port}"], speedup=SPEEDUP, **core)
    try:
        return await asyncio.to_thread(gcs_side, port, sim)
    finally:
        await sim.stop()


@pytest.mark.parametrize(("flavour", "param", "value"), [("px4", "COM_OF_LOSS_T", 2.0),
                                                        ("ardupilot", "WPNAV_SPEED", 750.0)])
async def test_pymavlink_ground_station(flavour: str, param: str, value: float) -> None:
    def side(port: int, sim: SimShell) -> None:
        m = gcs(port)
        assert m.target_system == 1
        mapping = m.mode_mapping()
        if flavour == "ardupilot":
            assert m.flightmode == "STABILIZE"
            assert [mapping[k] for k in ("GUIDED", "LAND", "BRAKE", "RTL", "LOITER")] == [4, 9, 17, 6, 5]
            m.set_mode("GUIDED")  # the SET_MODE message, answered with COMMAND_ACK 11
            recv(m, "HEARTBEAT", cond="HEARTBEAT.custom_mode==4")
        else:
            assert m.flightmode in ("LOITER", "HOLD")  # PX4's Hold is AUTO.LOITER
            assert mapping["OFFBOARD"][1:] == (6, 0) and mapping["LAND"][1:] == (4, 6)
        m.param_fetch_all()
        count, deadline = len(sim.autopilot.params.names), time.monotonic() + 10
        while len(m.params) < count and time.monotonic() < deadline:
            m.recv_match(type="PARAM_VALUE", blocking=True, timeout=1)
        assert set(m.params) == set(sim.autopilot.params.names)
        m.param_set_send(param, value)
        echo = recv(m, "PARAM_VALUE", cond=f"PARAM_VALUE.param_id=='{param}'")
        assert echo.param_value == value and sim.autopilot.params[param] == value
        deadline = time.monotonic() + 10
        while sim.autopilot.ready is False and time.monotonic() < deadline:
            time.sleep(0.05)
        m.arducopter_arm()
        m.motors_armed_wait()
        m.arducopter_disarm()
        m.motors_disarmed_wait()

    await with_sim(flavour, side, arm_delay_s=1.0)


async def test_ardupilot_refuses_to_arm_early_and_is_silent_until_asked() -> None:
    def side(port: int, sim: SimShell) -> None:
        m = gcs(port)
        ack = command(m, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == mavutil.mavlink.MAV_RESULT_DENIED
        text = recv(m, "STATUSTEXT")
        assert text.text.startswith("PreArm:")
        seen = set()
        end = time.monotonic() + 1.0  # 5 s of simulated time
        while time.monotonic() < end:
            msg = m.recv_match(blocking=True, timeout=0.2)
            if msg is not None:
                seen.add(msg.get_type())
        assert seen <= {"HEARTBEAT", "STATUSTEXT"}
        m.mav.request_data_stream_send(1, 1, mavutil.mavlink.MAV_DATA_STREAM_ALL, 10, 1)
        recv(m, "LOCAL_POSITION_NED", timeout=5)  # once the start-up delay has passed
        od = recv(m, "OBSTACLE_DISTANCE")
        assert od.distances[0] == 700  # the post 8 m north, radius 1 m
        assert sim.autopilot.ready
        ack = command(m, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED

    await with_sim("ardupilot", side, arm_delay_s=8.0)


@pytest.mark.flight
async def test_px4_offboard_loss_failsafe_over_the_wire() -> None:
    def side(port: int, sim: SimShell) -> None:
        mav = mavutil.mavlink
        m = gcs(port)
        od = recv(m, "OBSTACLE_DISTANCE")  # PX4 flavour: streamed unasked
        assert od.distances[0] == 700 and len(od.distances) == 72 and od.max_distance == 1500
        m.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 3.0, mav.MAV_PARAM_TYPE_REAL32)
        recv(m, "PARAM_VALUE", cond="PARAM_VALUE.param_id=='MIS_TAKEOFF_ALT'")
        while command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result != mav.MAV_RESULT_ACCEPTED:
            time.sleep(0.1)
        assert command(m, mav.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7).result == mav.MAV_RESULT_ACCEPTED
        hold = f"HEARTBEAT.custom_mode=={4 << 16 | 3 << 24}"
        recv(m, "HEARTBEAT", cond=hold, timeout=10)
        for _ in range(10):  # stream setpoints, switch to OFFBOARD while streaming
            m.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 2552, 2.0, 0, -3.0,
                                                     0, 0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.02)
        assert command(m, mav.MAV_CMD_DO_SET_MODE, 129, 6).result == mav.MAV_RESULT_ACCEPTED
        # ... and stop: the failsafe holds after COM_OF_LOSS_T (1 s) of simulated time.
        text = recv(m, "STATUSTEXT", cond="'offboard' in STATUSTEXT.text.lower()", timeout=5)
        assert text.severity == mav.MAV_SEVERITY_CRITICAL
        recv(m, "HEARTBEAT", cond=hold, timeout=5)
        change = sim.truth.mode_changes[-1]
        assert change.reason == "offboard loss failsafe" and change.to_phase == "hold"
        # the truth rounds its times to 0.1 ms: the step that fired (more than 1 s after) may read as 1.0 s
        assert 1.0 - 1e-4 < change.t_s - sim.autopilot.last_setpoint_t_s <= 1.0 + 2 * sim.autopilot.dt_s

    await with_sim("px4", side, arm_delay_s=0.5)


async def test_tcp_listen_link_serves_a_client() -> None:
    port = free_port()
    sim = await SimShell.start(world(), "ardupilot", out=[f"tcpin:127.0.0.1:{port}"], speedup=SPEEDUP)

    def side() -> None:
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, dialect="ardupilotmega")
        assert m.wait_heartbeat(timeout=10) is not None
        assert m.mode_mapping()["GUIDED"] == 4
        m.close()

    try:
        await asyncio.to_thread(side)
    finally:
        await sim.stop()


class TcpPeer:
    """What the sim sees of a TCP client (an asyncio StreamWriter): its queue fills unless the client reads."""

    def __init__(self, reads: bool) -> None:
        self.reads, self.queued_bytes, self.datagrams, self.bytes = reads, 0, 0, 0
        self.transport = self

    def get_write_buffer_size(self) -> int:
        return self.queued_bytes

    def write(self, data: bytes) -> None:
        self.datagrams += 1
        self.bytes += len(data)
        if not self.reads:
            self.queued_bytes += len(data)

    def close(self) -> None:
        pass


def test_a_tcp_client_that_does_not_read_loses_datagrams_and_the_sim_stays_bounded() -> None:
    # issue 23.7: two clients that never read grew `companion sim --out tcpin:...` by ~8.6 MiB a wall minute;
    # socket-free: the shell's delivery, with its clock stepped by hand (60 s of vehicle time)
    shell = SimShell(Autopilot(world(), "px4", arm_delay_s=0.0), speedup=20.0)
    link = _Link(MavlinkUrl.parse("tcpin:127.0.0.1:5760"))
    shell.links.append(link)
    stuck, other, reader = TcpPeer(reads=False), TcpPeer(reads=False), TcpPeer(reads=True)
    for key, peer in (("stuck", stuck), ("other", other), ("reader", reader)):
        assert link.peers.fixed(key, peer)
    for k in range(1, 601):
        shell._send(shell.protocol.step(0.1 * k))
    assert stuck.queued_bytes <= TCP_QUEUE_BYTES and other.queued_bytes <= TCP_QUEUE_BYTES
    assert shell.stats()["slow_peer_drops"] == link.slow_peer_drops > 0
    assert link.slow_peer_drops == 2 * reader.datagrams - stuck.datagrams - other.datagrams  # counted, each one
    assert reader.bytes == shell.protocol.stats.bytes_out  # the client that reads gets every frame


async def test_stop_ends_the_lockstep_clock_even_as_an_answer_wakes_it() -> None:
    # Python 3.11's asyncio.wait_for loses a cancel that lands as the awaited event fires: the clock task,
    # waiting for an answer, then ran on (a step a guard, its links open) and stop() awaited it for good.
    # Here the clock waits for an answer and the answer's wake-up comes with the stop, in one loop turn.
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.setblocking(False)
    sim = await SimShell.start(world(), "px4", out=[f"udpout:127.0.0.1:{listener.getsockname()[1]}"],
                               speedup=SPEEDUP, lockstep=True)
    advance = sim._advance

    def waiting_for_an_answer(wall_s: float) -> float:
        target = advance(wall_s)
        sim._waiting = True
        return target

    sim._advance = waiting_for_an_answer
    for _ in range(3):
        await asyncio.sleep(sim.tick_s)
    clock = sim._task
    sim._wake.set()
    try:
        stop = asyncio.ensure_future(sim.stop())
        await asyncio.wait([stop], timeout=5.0)  # a bound on a hang, not on speed (wait() cancels nothing)
        assert stop.done() and clock.done()
        while True:  # what was sent before the stop
            try:
                listener.recv(65536)
            except BlockingIOError:
                break
        await asyncio.sleep(0.5)  # a guard's time: a clock left running would step and send
        with pytest.raises(BlockingIOError):
            listener.recv(65536)
    finally:
        listener.close()
        clock.cancel()  # (a hung clock, on failure)
