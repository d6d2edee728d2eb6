"""Links that outlive their connection: a serial device that goes away and comes back (SerialLink: fake ports,
then a real pty under pyserial, its far end closed as a cable pulled and opened again), and a TCP link whose
connection drops (the relay connects again; loopback)."""

from __future__ import annotations

import asyncio
import os
import sys
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link.relay import Relay
from companion.link.serial_link import SerialLink


def wait_for(condition, what: str, within_s: float = 20.0) -> None:
    """A thread's work, waited for: the bound only keeps a broken test from hanging, it times nothing."""
    deadline = time.monotonic() + within_s
    while not condition():
        assert time.monotonic() < deadline, f"never: {what}"
        time.sleep(0.005)


class FakePort:
    """pyserial's Serial as the link uses it; `pull()` is the cable coming out (EIO from then on)."""

    def __init__(self, chunks: list[bytes]):
        self.chunks, self.written, self.gone, self.closed = list(chunks), [], threading.Event(), False

    def pull(self) -> None:
        self.gone.set()

    def read(self, n: int) -> bytes:
        if self.gone.is_set() or self.closed:
            raise OSError(5, "Input/output error")
        if self.chunks:
            return self.chunks.pop(0)
        time.sleep(0.001)
        return b""

    def write(self, data: bytes) -> None:
        if self.gone.is_set() or self.closed:
            raise OSError(5, "Input/output error")
        self.written.append(data)

    def close(self) -> None:
        self.closed = True


def test_a_device_that_goes_away_is_opened_again_and_writes_meanwhile_are_dropped_not_raised():
    first, second = FakePort([b"a1", b"a2"]), FakePort([b"b1"])
    opened, back = [], threading.Event()

    def open_port():  # the constructor's open; then the link's: no such device until `back`
        if not opened:
            opened.append(first)
            return first
        if not back.is_set():
            raise OSError(2, "No such file or directory")
        opened.append(second)
        return second

    got, notices = [], []
    link = SerialLink(open_port, got.append, notices.append)
    try:
        link.write(b"to-a")
        wait_for(lambda: got == [b"a1", b"a2"], "the first port's bytes")
        first.pull()
        link.write(b"lost")  # fails on the pulled port (or finds it closed): dropped, never raised
        wait_for(lambda: not link.up, "the loss seen")
        back.set()
        wait_for(lambda: got == [b"a1", b"a2", b"b1"], "the second port's bytes")
        link.write(b"to-b")
        assert first.closed and first.written == [b"to-a"] and second.written == [b"to-b"]
        assert link.reopened == 1 and link.dropped_writes == 1
        assert len(notices) == 2 and notices[0].startswith("serial link lost (") and "again" in notices[0]
        assert notices[1] == "serial link back after 1 dropped frame(s) so far"
    finally:
        link.close()
    link._thread.join(timeout=20)
    assert not link._thread.is_alive() and second.closed


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a pty standing in for a USB serial device")
def test_a_real_serial_device_pulled_and_plugged_back_under_the_same_name_is_read_again(tmp_path):
    import pty  # noqa: PLC0415 - POSIX only, as the test
    import tty  # noqa: PLC0415

    import serial  # noqa: PLC0415 - pyserial, a dependency of serial links

    name = tmp_path / "ttyACM0"  # as /dev/serial/by-id/... names a device whatever its number

    def plug() -> tuple[int, int]:
        master, slave = pty.openpty()
        tty.setraw(slave)
        if name.is_symlink():
            name.unlink()
        name.symlink_to(os.ttyname(slave))
        return master, slave

    master, slave = plug()
    got, notices = bytearray(), []
    link = SerialLink(lambda: serial.Serial(str(name), 57600, timeout=0.05), got.extend, notices.append)
    try:
        os.write(master, b"before")
        wait_for(lambda: bytes(got) == b"before", "bytes before the pull")
        os.close(master)  # the cable out: the device's reads and writes fail (EIO)
        os.close(slave)
        name.unlink()
        wait_for(lambda: not link.up, "the pull seen")
        link.write(b"x" * 10)  # no exception while away
        assert link.dropped_writes >= 1
        master, slave = plug()  # back, under the same name
        wait_for(lambda: link.up, "the device opened again")
        os.write(master, b"after")
        wait_for(lambda: bytes(got) == b"beforeafter", "bytes after the plug")
        link.write(b"hello")
        wait_for(lambda: os.read(master, 64) == b"hello", "a write reaching the device again")
        assert notices[0].startswith("serial link lost (") and notices[1].startswith("serial link back after ")
    finally:
        link.close()
        os.close(master)
        os.close(slave)


async def test_a_tcp_link_whose_connection_drops_connects_again_and_hears_the_vehicle_on_it():
    """ArduPilot SITL restarted, a network bridge dropped: before, the relay read nothing more after the first
    connection's end and every write went to a closed socket (asyncio's "socket.send() raised exception")."""
    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    connections: asyncio.Queue = asyncio.Queue()
    server = await asyncio.start_server(lambda r, w: connections.put_nowait((r, w)), "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    relay = await Relay.open(f"tcpout://127.0.0.1:{port}", None)
    notices = []
    relay.on_notice = notices.append
    try:
        _, first = await asyncio.wait_for(connections.get(), 20)
        first.write(vehicle.heartbeat_encode(2, 12, 0, 0, 4).pack(vehicle))
        t_us, msg, _ = await asyncio.wait_for(relay.queue.get(), 20)
        assert msg.get_type() == "HEARTBEAT"
        server.close()  # no new connection until the vehicle is back
        await server.wait_closed()
        first.close()  # the connection drops
        async def lost() -> None:
            while not notices:
                await asyncio.sleep(0.01)

        await asyncio.wait_for(lost(), 20)
        relay.send(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))  # between two connections: dropped
        assert relay.dropped_writes == 1
        server = await asyncio.start_server(lambda r, w: connections.put_nowait((r, w)), "127.0.0.1", port)
        reader, second = await asyncio.wait_for(connections.get(), 20)  # the relay connected again
        second.write(vehicle.attitude_encode(5, 0.1, 0.2, 0.3, 0, 0, 0).pack(vehicle))
        t_us, msg, _ = await asyncio.wait_for(relay.queue.get(), 20)
        assert msg.get_type() == "ATTITUDE"
        relay.send(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
        assert (await asyncio.wait_for(reader.read(64), 20))[0] == mavlink.PROTOCOL_MARKER_V2  # it reaches the vehicle
        assert notices == ["tcp link lost (closed by the other end): connecting again every 0.2 s",
                           "tcp link back after 1 dropped frame(s) so far"]
        second.close()
    finally:
        relay.close()
        server.close()
