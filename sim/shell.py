"""The asyncio shell around the sans-I/O sim: sockets and the clock live here and only here.

In-process use (tests, `companion fly`), on the caller's event loop:

    sim = await SimShell.start(mission, autopilot="px4", out=["udpout:127.0.0.1:14540"], speedup=10)
    ...                                  # MAVSDK: "udpin://127.0.0.1:14540"
    sim.truth                            # sim.truth.samples / .collisions / .mode_changes
    sim.t_s, sim.autopilot               # simulated time now; the core (phase, vehicle, params)
    await sim.sleep(2.0)                 # wait 2 s of *simulated* time
    await sim.stop()

Links are URLs in the pymavlink/MAVProxy style: `udpout:HOST:PORT` (send there, answer whoever
replies), `udpin:HOST:PORT` (listen, answer every sender), `tcpin:HOST:PORT` (serve TCP clients),
`tcpout:HOST:PORT`; MAVSDK's `udpin://...` spelling and pymavlink's `udp:` (udpin) and `tcp:` (tcpout)
work too (`companion.link.url`). Every frame goes to every peer of every link, as PX4 and ArduPilot do.

Clock: simulated time = wall time x speedup, stepped every few milliseconds of wall time in the
core's fixed 400 Hz steps. If the machine cannot keep up, simulated time slips (it never bursts
to catch up), and `stats()` reports the speedup reached.

Lockstep (`lockstep=True`, sim/lockstep.py): while a client flies the vehicle in OFFBOARD (GUIDED), or streams while
the vehicle takes off, the sim takes no step past a LOCAL_POSITION_NED until a SET_POSITION_TARGET_LOCAL_NED tagged
with its time_boot_ms (or a later one) arrives, with a wall-clock guard for a client that died; speedup is then a
cap, and math.inf means as fast as the slower side allows. `companion fly` uses it with the sim it starts; any
client that tags its setpoints so can.

The MAVSDK pitfall: MAVSDK resends an offboard setpoint every 50 ms of *wall* time. At speedup N
that is every 50 N ms of simulated time, against PX4's COM_OF_LOSS_T of 1 s: at N = 20 the
offboard-loss failsafe fires between two setpoints. `start()` warns when the gap exceeds half
the timeout; a client flying at high speedup must send its own setpoints at a simulated-time
rate (`mavsdk_setpoint_gap_s` tells it the gap it would get from MAVSDK).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link.codec import signing_timestamp
from companion.link.udp import UdpEndpoint
from companion.link.url import MavlinkUrl
from companion.world.mission import Mission

from .autopilot import Autopilot, Msg
from .faults import DelayLine
from .flavour import AutopilotState
from .lockstep import Lockstep
from .protocol import Protocol
from .truth import Truth

log = logging.getLogger("sim")
MAVSDK_RESEND_S = 0.05  # MAVSDK's offboard resend period, wall clock
MAX_STEP_S = 0.25  # simulated seconds per tick at most (or 5 ticks' worth); beyond that the clock slips
DEAF_S = 0.2  # lockstep, link faults on: no position delivered for this long (vehicle s) and the sim runs at 1x
# lockstep: the autopilot's own take-off and landing, run as fast as the machine allows (sim/lockstep.py)
OWN_MANOEUVRES = (AutopilotState.TAKEOFF, AutopilotState.LAND, AutopilotState.LANDED)
# lockstep: where a client that streams setpoints is waited for at each position: in OFFBOARD (GUIDED), and in the
# take-off too, so that the handover to OFFBOARD (the companion's setpoints, then its mode switch) falls at the same
# position each time, not where the sim had got to when the wall clock delivered them
ANSWERED_PHASES = (AutopilotState.OFFBOARD, AutopilotState.TAKEOFF)


DATAGRAM_BYTES = 1200  # frames joined into one datagram up to this size (below any MTU: no IP fragments)


def _pack(frames: list[bytes], limit: int, tags: list[int | None] | None = None) -> Iterable[tuple[bytes, list[int]]]:
    """Whole frames joined into datagrams of at most `limit` bytes (a longer frame goes alone), each with the
    tags of the frames in it (tags[i]: the time_boot_ms of a LOCAL_POSITION_NED, or None)."""
    batch: list[bytes] = []
    held: list[int] = []
    size = 0
    for i, f in enumerate(frames):
        if batch and size + len(f) > limit:
            yield b"".join(batch), held
            batch, held, size = [], [], 0
        batch.append(f)
        if tags is not None and tags[i] is not None:
            held.append(tags[i])
        size += len(f)
    if batch:
        yield b"".join(batch), held


LINK_KINDS = ("udpin", "udpout", "tcpin", "tcpout")  # no serial: the sim is a network peer only
_PEER = {"udpout": ("udpin", "sending UDP to"), "udpin": ("udpout", "listening on UDP"),
         "tcpin": ("tcpout", "serving TCP on"), "tcpout": ("tcpin", "connecting TCP to")}


def connect_hint(url: MavlinkUrl) -> str:
    """How a user's tools reach a link: the MAVSDK URL and a pymavlink line."""
    kind, doing = _PEER[url.kind]
    listens = kind in ("udpin", "tcpin")  # the user's side listens where the sim sends, on every interface
    near = "127.0.0.1" if url.host == "0.0.0.0" else url.host
    peer = MavlinkUrl(kind, "0.0.0.0" if listens else near, url.port)
    return (f"{doing} {url.host}:{url.port}: MAVSDK '{peer.mavsdk}', "
            f"pymavlink mavutil.mavlink_connection('{peer}')")


MAX_PEERS = 16  # per link: every frame goes to every peer, so each one costs a send per frame
# A TCP peer's output waiting in the sim (beyond what the kernel's socket buffer holds) is bounded by this: a client
# that does not read loses whole datagrams, counted per link (`slow_peer_drops`), as an autopilot's telemetry skips
# a message when the link's transmit buffer has no room for it (ArduPilot's comm_get_txspace check before each
# send, PX4's "TX buffer full" drop); without it two clients that never read grew the sim by ~8.6 MiB a minute.
# 64 KiB is half a second of the sim's output at 20x, and a reading client never comes near it.
TCP_QUEUE_BYTES = 64 * 1024
PEER_TIMEOUT_S = 10.0  # wall seconds of silence and a learned UDP peer is forgotten (MAVLink peers beat at 1 Hz)
# A newcomer refused while the table is full that still knocks this many wall seconds after its first try (a ground
# station beats at 1 Hz; a flood's source port sends a few datagrams and is gone) takes the place of the learned peer
# heard least recently: 16 peers that keep beating no longer lock every new ground station out
KNOCK_S = 2.0


class PeerTable:
    """Whom a link sends to, bounded (sans-I/O: the shell hands in the time).

    A UDP peer is learned from its first datagram and forgotten after PEER_TIMEOUT_S without one; a configured
    one (udpout's address) and a TCP connection stay until removed. At most MAX_PEERS: while the table is full a
    newcomer is refused (its datagrams dropped and counted, not parsed), so a flood from thousands of source ports
    can neither multiply every frame the sim sends nor push out the peers already flying it. A newcomer that keeps
    knocking for KNOCK_S takes the place of the learned peer heard least recently (`evicted`; the shell forgets its
    parser): a flood's ports do not keep knocking, a ground station does.
    """

    def __init__(self, max_peers: int = MAX_PEERS, timeout_s: float = PEER_TIMEOUT_S) -> None:
        self.max_peers, self.timeout_s = max_peers, timeout_s
        self._peers: dict[Hashable, Any] = {}  # key -> UDP address or TCP writer
        self._heard: dict[Hashable, float] = {}  # learned peers only: key -> when last heard
        self.refused = 0  # datagrams (or connections) from newcomers while full
        self.expired = 0  # peers forgotten for silence
        self.evicted: list[Hashable] = []  # learned peers that gave their place to a knocking newcomer
        self._knocking: dict[Hashable, tuple[float, float]] = {}  # refused newcomers -> first and last knock

    def __len__(self) -> int:
        return len(self._peers)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._peers

    def values(self) -> list[Any]:
        return list(self._peers.values())

    def fixed(self, key: Hashable, peer: Any) -> bool:
        """A peer that never times out (a configured address, a TCP connection); False if the table is full."""
        if key not in self._peers and len(self._peers) >= self.max_peers:
            self.refused += 1
            return False
        self._peers[key] = peer
        return True

    def heard(self, key: Hashable, peer: Any, now_s: float) -> bool:
        """A datagram from key: True if it is (now) a peer, False if refused (the table is full)."""
        if key in self._peers:
            if key in self._heard:
                self._heard[key] = now_s
            return True
        if len(self._peers) >= self.max_peers:
            self.expire(now_s)
            if len(self._peers) >= self.max_peers:
                first_s = self._knock(key, now_s)
                if first_s is None or now_s - first_s < KNOCK_S or not self._heard:
                    self.refused += 1
                    return False
                victim = min(self._heard, key=self._heard.__getitem__)
                self.pop(victim)
                self.evicted.append(victim)
        self._knocking.pop(key, None)
        self._peers[key], self._heard[key] = peer, now_s
        return True

    def _knock(self, key: Hashable, now_s: float) -> float | None:
        """A refused newcomer knocks: when it first knocked (None: not remembered, too many knock at once). One that
        stopped knocking for KNOCK_S is forgotten when room is needed."""
        if key not in self._knocking and len(self._knocking) >= 4 * self.max_peers:
            for k in [k for k, (_, last_s) in self._knocking.items() if now_s - last_s > KNOCK_S]:
                del self._knocking[k]
            if len(self._knocking) >= 4 * self.max_peers:
                return None
        first_s = self._knocking.get(key, (now_s, now_s))[0]
        self._knocking[key] = (first_s, now_s)
        return first_s

    def expire(self, now_s: float) -> list[Hashable]:
        """Forget the learned peers silent for longer than timeout_s; returns their keys."""
        gone = [k for k, t in self._heard.items() if now_s - t > self.timeout_s]
        for k in gone:
            self.pop(k)
        self.expired += len(gone)
        return gone

    def pop(self, key: Hashable, default: Any = None) -> Any:
        self._heard.pop(key, None)
        return self._peers.pop(key, default)

    def clear(self) -> None:
        self._peers.clear()
        self._heard.clear()


@dataclass
class _Link:
    url: MavlinkUrl
    transport: Any = None
    server: Any = None
    peers: PeerTable = field(default_factory=PeerTable)
    slow_peer_drops: int = 0  # datagrams dropped for a TCP peer whose queue was full (TCP_QUEUE_BYTES)


def _on_datagram(shell: SimShell, link: _Link) -> Callable[[bytes, Any], None]:
    def received(data: bytes, addr: Any) -> None:
        key = (link.url, addr)
        if not link.peers.heard(key, addr, time.monotonic()):  # learn whoever talks to us, up to MAX_PEERS
            return
        while link.peers.evicted:
            shell.protocol.forget(link.peers.evicted.pop())
        shell._send(shell.protocol.receive(key, data))
        shell._resume()  # the answer a waiting sim needed: step on here, without a turn of the loop
    return received


LOCAL_POSITION_NED = "LOCAL_POSITION_NED"
_POSITION_ID = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED


class SimShell:
    def __init__(self, autopilot: Autopilot, speedup: float = 1.0, tick_s: float = 0.004,
                 lockstep: bool = False, signing_key: bytes | None = None) -> None:
        if not speedup > 0 or (math.isinf(speedup) and not lockstep):
            raise ValueError("speedup must be positive (and finite unless in lockstep)")
        self.autopilot = autopilot
        self.speedup, self.tick_s = float(speedup), tick_s
        self.lockstep: Lockstep | None = None
        if lockstep:
            self.lockstep = Lockstep(speedup=self.speedup, max_step_s=self._max_step(self.speedup))
        # signing timestamps are wall time (MAVLink's rule: they must be near the peers' clocks); nothing else is
        self.protocol = Protocol(autopilot, on_message=self._heard if lockstep else None, signing_key=signing_key,
                                 signing_timestamp=signing_timestamp(time.time()))
        self._late_out = DelayLine()  # datagrams the downlink's latency holds: (datagram, position tags in it)
        self._delivered_t_s = 0.0  # vehicle time a position last went out to the companion
        self._wake = asyncio.Event()  # set when an answer lets a waiting sim step on
        self.waited_wall_s = 0.0  # lockstep: wall time spent waiting for the companion's answers
        self._waiting = False  # lockstep: the newest position sent waits for its answer
        self._wait_began = 0.0
        self._stepped_to = 0.0
        self._stopped = False  # stop() began: an answer arriving now must not step the sim (a SIGKILL sends nothing)
        self.links: list[_Link] = []
        self._swept_s = 0.0
        self.slipped_s = 0.0  # simulated time lost because the machine could not keep up
        self._task: asyncio.Task[None] | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._wall0 = self._cpu0 = 0.0
        self._sim0 = 0.0

    @classmethod
    async def start(cls, mission: Mission, autopilot: str = "px4",
                    out: Iterable[str] = ("udpout:127.0.0.1:14540",), speedup: float = 1.0, sysid: int = 1,
                    lockstep: bool = False, signing_key: bytes | None = None, **core: Any) -> SimShell:
        """Build the core (extra keywords go to Autopilot: arm_delay_s, params, home, faults), open the links, run.
        lockstep: step in lockstep with a client in offboard (see the module docstring); speedup is a cap.
        signing_key: 32 bytes; take only frames signed with it, sign every frame sent (sim/protocol.py)."""
        urls = [MavlinkUrl.parse(url, allowed=LINK_KINDS) for url in out]  # all checked before one opens
        shell = cls(Autopilot(mission, autopilot, sysid=sysid, **core), speedup, lockstep=lockstep,
                    signing_key=signing_key)
        for url in urls:
            await shell.add_link(url)
        gap = shell.mavsdk_setpoint_gap_s
        loss = shell.autopilot.flavour.offboard_loss(shell.autopilot.params)
        if not lockstep and loss is not None and gap > loss[0] / 2:
            log.warning("speedup %g: MAVSDK's 20 Hz wall-clock setpoints arrive every %.2f s of simulated time, "
                        "against an offboard-loss timeout of %.2f s; send setpoints at a simulated-time rate "
                        "or lower the speedup", speedup, gap, loss[0])
        shell._wall0, shell._cpu0, shell._sim0 = time.monotonic(), time.process_time(), shell.autopilot.t_s
        shell._task = asyncio.create_task(shell._run(), name="sim-clock")
        return shell

    @property
    def truth(self) -> Truth:
        return self.autopilot.truth

    @property
    def t_s(self) -> float:
        return self.autopilot.t_s

    @property
    def mavsdk_setpoint_gap_s(self) -> float:
        """Simulated seconds between MAVSDK's wall-clock setpoint resends at this speedup."""
        return MAVSDK_RESEND_S * self.speedup

    def describe(self) -> str:
        ap = self.autopilot
        pace = f"speedup {self.speedup:g}x" if math.isfinite(self.speedup) else "speedup max"
        if self.lockstep is not None:
            pace += " in lockstep"
        if self.protocol.signing:
            pace += ", MAVLink 2 signing on"
        if (f := ap.faults.faults) != type(f)():
            pace += f", faults: {f.model_dump_json(exclude_defaults=True)}"
        lines = [f"sim: {ap.flavour.name} autopilot, sysid {ap.sysid}, mission {ap.mission.name!r}, "
                 f"{pace}, spawn at {ap.world.spawn} (local NED 0,0), home {ap.home[0]:.7f}, {ap.home[1]:.7f}, "
                 f"{ap.home[2]:g} m AMSL"]
        lines += ["  " + connect_hint(link.url) for link in self.links]
        return "\n".join(lines)

    async def add_link(self, url: str | MavlinkUrl) -> None:
        """Open one more link (a URL as in start()); ValueError if it is not a network URL."""
        if isinstance(url, str):
            url = MavlinkUrl.parse(url, allowed=LINK_KINDS)
        link = _Link(url)
        kind, host, port = url.kind, url.host, url.port
        if kind == "udpout":
            # every datagram waiting is read at each turn of the loop: a client's setpoints are never
            # queued up behind each other (see companion/link/udp.py)
            link.transport = await UdpEndpoint.open(("0.0.0.0", 0), _on_datagram(self, link))
            link.peers.fixed((url, (host, port)), (host, port))
        elif kind == "udpin":
            link.transport = await UdpEndpoint.open((host, port), _on_datagram(self, link))
        elif kind == "tcpin":
            link.server = await asyncio.start_server(lambda r, w: self._serve_tcp(link, r, w), host, port)
        else:
            self._tasks.append(asyncio.create_task(self._tcp_out(link)))
        self.links.append(link)

    async def _serve_tcp(self, link: _Link, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        key = (link.url, writer.get_extra_info("peername"))
        if not link.peers.fixed(key, writer):
            writer.close()  # MAX_PEERS connections already
            return
        try:
            while data := await reader.read(4096):
                self._send(self.protocol.receive(key, data))
                self._resume()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            link.peers.pop(key, None)
            self.protocol.forget(key)
            writer.close()

    async def _tcp_out(self, link: _Link) -> None:
        while True:  # connect, serve, and reconnect every second when the other side goes away
            try:
                reader, writer = await asyncio.open_connection(link.url.host, link.url.port)
            except OSError:
                await asyncio.sleep(1.0)
                continue
            await self._serve_tcp(link, reader, writer)

    def _send(self, frames: list[bytes], tags: list[int | None] | None = None) -> None:
        """Send frames through the downlink's faults; tags (per frame) name the positions among them, which the
        lockstep gate waits to see answered once they are delivered (a lost one is never waited for)."""
        now = time.monotonic()
        if now - self._swept_s >= 1.0:  # silent UDP peers are forgotten, and their parsers with them
            self._swept_s = now
            for link in self.links:
                for key in link.peers.expire(now):
                    self.protocol.forget(key)
        if not frames:
            return
        # several frames to a datagram, as PX4 and ArduPilot fill theirs: a datagram costs a system call on each
        # side (and one more where the companion's relay hands it on to MAVSDK), a frame only its bytes
        downlink, t = self.autopilot.faults.downlink, self.autopilot.t_s
        for datagram, held in _pack(frames, DATAGRAM_BYTES, tags):
            delay = downlink.decide(t) if downlink.active else 0.0
            if delay is None:
                continue  # lost on the way
            if delay > 0:
                self._late_out.push(t + delay, (datagram, held))
            else:
                self._deliver(datagram, held)

    def _deliver(self, datagram: bytes, tags: list[int]) -> None:
        for link in self.links:
            for addr_or_writer in list(link.peers.values()):
                if link.transport is not None:
                    link.transport.sendto(datagram, addr_or_writer)  # (a full UDP socket drops it there)
                elif addr_or_writer.transport.get_write_buffer_size() + len(datagram) > TCP_QUEUE_BYTES:
                    link.slow_peer_drops += 1
                else:
                    addr_or_writer.write(datagram)
        if tags and self.lockstep is not None:
            self._delivered_t_s = self.autopilot.t_s
            wall = asyncio.get_running_loop().time()
            for tag in tags:
                self.lockstep.position_sent(tag, wall)

    def _release(self) -> None:
        """What the link's latency held and is due by now, both ways (to the step's resolution)."""
        t = self.autopilot.t_s + self.autopilot.dt_s * 0.5
        if self.protocol.next_release_s() is not None:
            self._send(self.protocol.release(t))
        for datagram, tags in self._late_out.pop_due(t):
            self._deliver(datagram, tags)

    def _next_release_s(self) -> float | None:
        due = [d for d in (self.protocol.next_release_s(), self._late_out.next_due_s()) if d is not None]
        return min(due) if due else None

    def _max_step(self, speedup: float) -> float:
        return MAX_STEP_S if math.isinf(speedup) else max(MAX_STEP_S, 5 * self.tick_s * speedup)

    async def _run(self) -> None:
        if self.lockstep is not None:
            await self._run_lockstep(self.lockstep)
            return
        loop = asyncio.get_running_loop()
        wall0, sim0 = loop.time(), self.autopilot.t_s
        max_step = self._max_step(self.speedup)
        while not self._stopped:  # (a cancel can be lost: see _run_lockstep)
            now = loop.time()
            target = sim0 + (now - wall0) * self.speedup
            if target - self.autopilot.t_s > max_step:  # behind: slip the clock instead of bursting
                self.slipped_s += target - self.autopilot.t_s - max_step
                target = self.autopilot.t_s + max_step
                wall0, sim0 = now, target
            self._send(self.protocol.step(target))
            self._release()
            await asyncio.sleep(self.tick_s)

    def _heard(self, peer: Hashable, msg: Msg) -> None:
        """Every message a client sends, before the autopilot takes it: the lockstep gate's answers, keyed by the
        link and peer they came from and their system id, and bounded by the vehicle's clock."""
        if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and getattr(msg, "target_system", 0) in (
                0, self.autopilot.sysid):
            self.lockstep.setpoint_received(msg.time_boot_ms, self.autopilot.t_s, (peer, msg.get_srcSystem()),
                                            clock_ms=int(self.autopilot.boot_s * 1e3))

    def _resume(self) -> None:
        """After a client's bytes were handled: if the sim was waiting for them, take its next steps now (the
        autopilot has applied the answer by then), and let the clock task know."""
        if self._waiting and not self._stopped and self.lockstep is not None and not self.lockstep.waiting(
                self.autopilot.t_s, self.autopilot.phase in ANSWERED_PHASES):
            wall = asyncio.get_running_loop().time()
            self.waited_wall_s += wall - self._wait_began
            self._waiting = False
            self._advance(wall)
            if not self._waiting:
                self._wake.set()  # a pace to keep (a cap, the free pace): the clock task's turn

    def _advance(self, wall_s: float) -> float:
        """Step up to where the gate allows, but never past the next position while the companion is in control,
        and send what the steps produced. Returns the gate's target."""
        gate, ap = self.lockstep, self.autopilot
        answered = ap.phase in ANSWERED_PHASES  # the gate's `offboard`: OFFBOARD, or a take-off a client streams in
        # a reboot, or positions lost on the way for a while (a blackout): the companion hears nothing, and its clock
        # runs on at 1x, as it would for a real vehicle; so does the sim then, in any mode (after PX4's offboard-loss
        # Hold too: at the free pace a 10 s blackout passed in the companion's 0.5 s, noticed only when it ended)
        # (an injected MAVLink signal loss, INJECT_FAILURE mavlink_signal OFF, silences the link as a blackout does)
        silenced = ap.faults.link_active or ap.faults.injected.mavlink_signal_off
        deaf = silenced and ap.t_s - self._delivered_t_s > DEAF_S
        target = gate.target(ap.t_s, wall_s, answered, armed_on_ground=ap.phase is AutopilotState.ARMED,
                             slow=ap.rebooting or deaf, manoeuvre=ap.phase in OWN_MANOEUVRES)
        # never hold the loop for long (the sockets wait), and stop at the step that sends the next position:
        # in control, that position must be answered before the sim steps on; and at the next late datagram
        end = min(target, ap.t_s + MAX_STEP_S)
        if gate.in_control(ap.t_s, answered) and (due := ap.next_due_s(_POSITION_ID)) is not None:
            end = min(end, due)
        if (late := self._next_release_s()) is not None:
            end = min(end, max(late, ap.t_s))
        msgs = ap.step(end)
        tags = [m.time_boot_ms if m.get_type() == LOCAL_POSITION_NED else None for m in msgs]
        self._send(self.protocol.encode(msgs), tags)
        self._release()
        waiting = gate.waiting(ap.t_s, answered)
        if waiting and not self._waiting:
            self._wait_began = wall_s
        self._waiting = waiting
        self._stepped_to = end
        return target

    async def _run_lockstep(self, gate: Lockstep) -> None:
        """The clock task: steps the sim where no answer is awaited (the free and capped paces, the guard's 1x),
        and otherwise sleeps until an answer (which steps the sim itself, in _resume) or the guard is due."""
        loop = asyncio.get_running_loop()
        # until stopped, not just until cancelled: Python 3.11's asyncio.wait_for loses a cancel that lands as
        # the awaited event fires (fixed in 3.12), and this task waits on an event every step. A lost cancel
        # left the clock stepping once a guard (0.5 s) with its links open, and stop() awaiting it for good
        while not self._stopped:
            target = self._advance(loop.time())
            if self._waiting:
                # answers step the sim themselves (_resume); this task wakes for the guard (its 1x pace is
                # stepped every tick), or when an answer leaves a pace to keep
                due = gate.guard_due_s(loop.time())
                self._wake.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(self.tick_s if due is None else max(due, 1e-3)):
                        await self._wake.wait()
            elif math.isinf(target) or self._stepped_to < target:
                await asyncio.sleep(0)  # in control and answered: on to the next position at once
            else:
                await asyncio.sleep(self.tick_s)

    async def sleep(self, sim_s: float) -> None:
        """Wait for sim_s seconds of simulated time."""
        await self.wait_until(lambda ap, end=self.t_s + sim_s: ap.t_s >= end, timeout_sim_s=math.inf)

    async def wait_until(self, condition: Callable[[Autopilot], bool], timeout_sim_s: float = 60.0) -> bool:
        """Poll a condition on the core every tick; False if timeout_sim_s of simulated time passed first."""
        end = self.t_s + timeout_sim_s
        while not condition(self.autopilot):
            if self.t_s >= end or (self._task is not None and self._task.done()):
                return False
            await asyncio.sleep(self.tick_s)
        return True

    def stats(self) -> dict[str, Any]:
        """Measured since start: speedup reached, CPU used by this process, frames per wall second."""
        wall = max(time.monotonic() - self._wall0, 1e-9)
        s = self.protocol.stats
        return {"rejected": s.rejected, "invalid": s.invalid, "lost_in": s.lost_in, "setpoints": s.setpoints,
                "faults": self.autopilot.faults.stats(),
                "sim_s": self.t_s - self._sim0, "wall_s": wall, "speedup": (self.t_s - self._sim0) / wall,
                "cpu_s": time.process_time() - self._cpu0, "frames_in_per_s": s.frames_in / wall,
                "frames_out_per_s": s.frames_out / wall, "frames_in": s.frames_in, "frames_out": s.frames_out,
                "slipped_s": self.slipped_s + (self.lockstep.slipped_s if self.lockstep else 0.0),
                "peers": sum(len(link.peers) for link in self.links),
                "peers_refused": sum(link.peers.refused for link in self.links),
                "peers_expired": sum(link.peers.expired for link in self.links),
                "slow_peer_drops": sum(link.slow_peer_drops for link in self.links),
                "bad_frames": s.bad_frames, "refused_messages": sum(self.autopilot.truth.dropped.values()),
                **({"guard_trips": self.lockstep.guard_trips, "waited_wall_s": self.waited_wall_s,
                    "lockstep_refused": self.lockstep.refused}
                   if self.lockstep else {})}

    async def stop(self) -> None:
        """Stop the clock and the links; re-raises what ended a task of the sim's, if anything did (a bug)."""
        self._stopped = True
        tasks = [task for task in [self._task, *self._tasks] if task is not None]
        for task in tasks:
            task.cancel()
        ends: list = []
        try:
            # their ends, cancelled or not; a cancel of stop() itself still propagates (gather re-raises it)
            ends = await asyncio.gather(*tasks, return_exceptions=True)
        finally:
            for link in self.links:
                if link.transport is not None:
                    link.transport.close()
                if link.server is not None:
                    link.server.close()
                for peer in link.peers.values():
                    if isinstance(peer, asyncio.StreamWriter):
                        peer.close()
                link.peers.clear()
            self._task, self._tasks = None, []
        for end in ends:
            if isinstance(end, Exception):  # (a CancelledError is no Exception)
                raise end
