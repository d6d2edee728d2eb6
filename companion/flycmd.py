"""`companion fly`: the asyncio shell that flies a mission over MAVLink.

    mission, --connect URL --> Relay (link.py) <--> MAVSDK: find, arm, take off, land
                                 |  vehicle frames, in order       ^ setpoints, mode commands
                                 v                                 |
                           OffboardController (offboard.py, pure) --+

Without --connect it starts the built-in sim (sim/) on loopback ports of its own and flies
against it: the only place the companion knows a simulator exists. Every step of the sequence
has a timeout in the vehicle's time (wall time x speedup) and a clear message when it fails.
On any fault after take-off the vehicle is left holding or landing, never without a command,
except when someone else took it over: then the companion stops streaming and says who has it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import inspect
import json
import math
import os
import signal
import socket
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion import geometry
from companion.mission import Mission, load_mission, mission_dict

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
SETPOINT_HZ = 20.0  # in the vehicle's time; PX4 needs > 2 Hz, we keep well above
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_SET_MESSAGE_INTERVAL = 511
PX4_OFFBOARD = (129, 6)  # DO_SET_MODE p1 = custom mode enabled | armed, p2 = PX4 main mode OFFBOARD
PX4_HOLD = (1, 4, 3)  # p2 = PX4 main mode AUTO, p3 = sub mode LOITER (Hold)
ARDUPILOT_GUIDED = (1, 4)
POSITION_WAIT_S = 120.0  # vehicle seconds from discovery to the first LOCAL_POSITION_NED


class Interrupted(Exception):
    """Ctrl-C: the vehicle is brought down safely before the command exits with 130."""


class FlightError(Exception):
    """A step of the sequence failed; `code` is the exit code, the message says what and why."""

    def __init__(self, message: str, code: int = EXIT_FAILED):
        super().__init__(message)
        self.code = code


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fly", help="fly a mission over MAVLink (default: against the built-in sim)")
    p.add_argument("mission", help="mission file (JSON)")
    p.add_argument("--connect", metavar="URL",
                   help="vehicle link, MAVSDK syntax (udpin://0.0.0.0:14540, serial:///dev/ttyACM0:57600); "
                        "default: start the built-in sim")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4",
                   help="flavour of the built-in sim (a real vehicle tells its own)")
    p.add_argument("--speedup", type=float, default=None,
                   help="built-in sim only: simulated time / wall time (default 5; 1 with --connect)")
    sensing = p.add_mutually_exclusive_group()
    sensing.add_argument("--known-map", action="store_true", help="every obstacle of the mission is known")
    sensing.add_argument("--virtual-sensor", action="store_true",
                         help="compute range readings from the mission's world and the reported position")
    logs = p.add_mutually_exclusive_group()
    logs.add_argument("--log", metavar="FILE.tlog", help="flight log path (default logs/<time>_<mission>.tlog)")
    logs.add_argument("--no-log", action="store_true", help="do not write a flight log")
    p.add_argument("--report", metavar="FILE.json", help="write the flight report as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="draw the flown path over the map")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="give up the mission after S seconds of vehicle time in offboard (default from the path)")
    p.add_argument("--on-finish", choices=["land", "hold", "rtl"], default="land")
    p.add_argument("--connect-timeout", type=float, default=15.0, metavar="S",
                   help="how long to wait for the autopilot's first heartbeat, wall seconds (default 15)")
    p.add_argument("--arm-delay", type=float, default=None, metavar="S", help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    mission = load_mission(args.mission)  # bad input exits 2 here, before anything starts
    if args.speedup is not None and not (0 < args.speedup <= 100):
        print(f"companion: error: --speedup {args.speedup}: must be in (0, 100]", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.connect and args.speedup not in (None, 1.0):
        print("companion: error: --speedup applies to the built-in sim only; a real vehicle runs in real time",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    problem = _unwritable_outputs(args)
    if problem:
        print(f"companion: error: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return asyncio.run(Flight(mission, args).run())


def _unwritable_outputs(args: argparse.Namespace) -> str | None:
    """Refuse before take-off what could not be written after landing: nothing of a flight is lost."""
    if args.plot and Path(args.plot).suffix.lower() not in (".png", ".svg", ".pdf"):
        return f"--plot {args.plot}: the file must end in .png, .svg or .pdf"
    for flag, path in (("--report", args.report), ("--plot", args.plot), ("--log", args.log)):
        if not path:
            continue
        folder = Path(path).resolve().parent
        existing = next((p for p in (folder, *folder.parents) if p.exists()), None)
        if existing is None or not existing.is_dir() or not os.access(existing, os.W_OK):
            return f"{flag} {path}: cannot write there (check the folder)"
    return None


@dataclass
class SendStats:
    """Setpoints sent while flying, in vehicle time; and position-to-setpoint latency in wall time."""

    times_s: list[float] = field(default_factory=list)
    latency_s: list[float] = field(default_factory=list)

    def rate_hz(self) -> float:
        if len(self.times_s) < 2:
            return 0.0
        return (len(self.times_s) - 1) / (self.times_s[-1] - self.times_s[0])

    def max_gap_s(self) -> float:
        return max((b - a for a, b in zip(self.times_s, self.times_s[1:], strict=False)), default=0.0)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Flight:
    def __init__(self, mission: Mission, args: argparse.Namespace):
        self.mission = mission.with_known_map() if args.known_map else mission
        self.args = args
        self.speedup = args.speedup or (1.0 if args.connect else 5.0)
        self.sim = None
        self.relay = None
        self.controller = None
        self.sends = SendStats()
        self.log_path: Path | None = None
        self.interrupted = asyncio.Event()
        self.streaming = False
        self._last_send_wall = 0.0
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
        self._tasks: list[asyncio.Task] = []
        self._tty = sys.stdout.isatty()
        self._progress_shown = False
        self.failure: str | None = None
        self.t0_us = int(time.time() * 1e6)
        self.sim_params: dict[str, float] | None = None  # parameters for the built-in sim (tests, faults)
        self.planning_s = 0.0  # wall time spent in the controller (planner steps included)
        self._sent = 0
        self._have_position = False
        self._action = self._tel = None  # MAVSDK plugins, once the autopilot is found

    # -- the sequence --------------------------------------------------------------------------

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(signal.SIGINT, self.interrupted.set)
        code = EXIT_FAILED
        try:
            code = await self._fly()
        except FlightError as err:
            self.failure = str(err)
            self.say(f"FAILED: {err}")
            code = err.code
        except (asyncio.CancelledError, Interrupted):
            code = EXIT_INTERRUPTED
        finally:
            await self._shutdown()
        report = self.report(code)
        self._write_outputs(report)
        self._summary(report)
        return code

    async def _fly(self) -> int:
        from companion.link import LinkError, Relay
        from companion.offboard import OffboardController
        from companion.tlog import TlogError, TlogWriter, default_log_path

        writer = None
        if not self.args.no_log:
            self.log_path = Path(self.args.log) if self.args.log else default_log_path("logs", self.mission.name,
                                                                                       time.time())
            if self.args.log and self.log_path.exists():
                self.log_path.unlink()  # a new flight, a new log: never two flights in one file
            try:
                writer = TlogWriter(self.log_path)
            except (TlogError, OSError) as err:
                raise FlightError(f"cannot write the flight log {self.log_path}: {err}", EXIT_BAD_INPUT) from None
        url = self.args.connect
        if url is None:
            url = await self._start_sim()
        try:
            self.relay = await Relay.open(url, writer)
        except LinkError as err:
            raise FlightError(str(err), EXIT_BAD_INPUT) from None
        self.controller = OffboardController(self.mission, known_map=self.args.known_map,
                                             virtual_sensor=self.args.virtual_sensor,
                                             stale_after_s=math.inf if self.args.known_map else 0.5)
        self.controller.on_event = lambda t, text: self.say(text)
        self._write_meta()
        self._tasks = [asyncio.create_task(self._consume(), name="consume"),
                       asyncio.create_task(self._keepalive(), name="keepalive")]
        if self._tty:
            self._tasks.append(asyncio.create_task(self._progress(), name="progress"))

        import mavsdk.logging
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        mavsdk.logging.log_subscribe(lambda *a: True)  # MAVSDK's own log would flood the terminal
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        async with Mavsdk(cfg) as mav:
            await mav.add_any_connection(self.relay.mavsdk_url)
            return await self._sequence(mav)

    async def _sequence(self, mav) -> int:
        try:
            return await self._steps(mav)
        except Interrupted:
            self.failure = "interrupted (Ctrl-C)"
            if self.controller.armed and self._action is not None:
                self.say("interrupted: holding, then landing")
                self.interrupted.clear()  # the landing below must be waited for
                await self._safe_land(self._action, self._tel)
            else:
                self.say("interrupted")
            return EXIT_INTERRUPTED

    async def _steps(self, mav) -> int:
        from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        from companion.offboard import MAV_AUTOPILOT_ARDUPILOTMEGA, Phase

        c = self.controller
        where = self.args.connect or "the built-in sim"
        self.say(f"connecting to {where} ...")
        system = await mav.first_autopilot(self.args.connect_timeout)
        if system is None:
            raise FlightError(f"no autopilot answered on {where} (no HEARTBEAT from component 1): is it "
                              "running, and is the URL right?", EXIT_BAD_INPUT)
        tel, action = TelemetryAsync(system), ActionAsync(system)
        self._tel, self._action = tel, action
        await self._wait(lambda: self._autopilot_type is not None, 10.0, "the autopilot's heartbeat")
        self.flavour = "ardupilot" if self._autopilot_type == MAV_AUTOPILOT_ARDUPILOTMEGA else "px4"
        self.say(f"found a {self.flavour} autopilot (system {self._sysid})")
        if self.flavour == "ardupilot":  # ArduPilot streams nothing it was not asked for
            for msg_id, hz in ((32, 30.0), (30, 20.0), (330, 10.0), (242, 1.0)):
                self._command(MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

        # ArduPilot sends LOCAL_POSITION_NED only once its EKF has a position (SITL: ~30-40 s after boot;
        # a real vehicle: a GPS fix), so a fresh start takes a while; PX4 SIH has one within seconds
        if not self._have_position:
            self.say("waiting for a position estimate ...")
        await self._wait(lambda: self._have_position, POSITION_WAIT_S, "a position estimate (LOCAL_POSITION_NED)")
        await self._wait(lambda: _finite_home(tel), 30.0, "a home position")
        if not (self.args.known_map or self.args.virtual_sensor):
            ok = await self._wait(self._readings_fresh, 5.0, None)
            if not ok:
                raise FlightError("no obstacle readings (OBSTACLE_DISTANCE or DISTANCE_SENSOR) arrive, so the "
                                  "companion will not take off; fly with --known-map (every obstacle of the "
                                  "mission is known) or --virtual-sensor (readings computed from the mission's "
                                  "world)", EXIT_BAD_INPUT)

        await self._arming_mode()
        self.say("arming ...")
        deadline = time.monotonic() + self._wall(60.0)
        while True:
            try:
                await action.arm()
                break
            except ActionError as err:
                if self.interrupted.is_set():
                    raise Interrupted from None
                if time.monotonic() > deadline:
                    why = self._last_statustext() or err.result.name
                    raise FlightError(f"arming refused: {why}") from None
                await asyncio.sleep(max(self._wall(0.5), 0.05))
        await self._wait(lambda: c.phase is not Phase.WAIT_ARM, 10.0, "the armed state")
        self.say(f"taking off to {self.mission.altitude:g} m ...")
        with contextlib.suppress(ActionError):  # PX4 keeps it in MIS_TAKEOFF_ALT; ArduPilot in MAVSDK
            await action.set_takeoff_altitude(self.mission.altitude)
        try:
            await action.takeoff()
        except ActionError as err:
            raise FlightError(f"take-off refused: {self._last_statustext() or err.result.name}") from None
        climb = self.mission.altitude / self.mission.vehicle.max_climb_rate
        # past CLIMB, not just READY: ArduPilot is in GUIDED already, so the controller can go from READY
        # to FLY in one batch of frames (a position, then a heartbeat) without the shell ever seeing READY
        await self._wait(lambda: c.phase not in (Phase.WAIT_ARM, Phase.CLIMB), 3 * climb + 20.0,
                         f"the mission altitude ({self.mission.altitude:g} m)")

        # offboard: setpoints first, then the mode switch (PX4 refuses OFFBOARD without a stream)
        self.streaming = True
        await self._wait(lambda: self._sent >= 3, 5.0, "the first setpoints to go out")
        p1, p2 = ARDUPILOT_GUIDED if self.flavour == "ardupilot" else PX4_OFFBOARD
        for _ in range(3):
            self._command(MAV_CMD_DO_SET_MODE, p1, p2)
            if await self._wait(lambda: c.phase in (Phase.FLY, Phase.ABORTED), 2.0, None):
                break
        if c.phase is not Phase.FLY:
            raise FlightError(f"offboard mode refused: {self._last_statustext() or 'no answer'}")

        limit = self.args.timeout or self._default_timeout()
        done = await self._wait(lambda: c.phase in (Phase.FINISHED, Phase.ABORTED), limit, None)
        if not done:
            self.failure = f"the mission did not finish within {limit:.0f} s of flight"
            self.say(f"FAILED: {self.failure}; holding, then landing")
            await self._safe_land(action, tel)
            return EXIT_FAILED
        if c.phase is Phase.ABORTED:
            self.failure = c.record.abort_reason
            if c.record.abort_reason.startswith("the planner failed"):
                await self._safe_land(action, tel)
            else:
                self.streaming = False  # someone else has the vehicle: hand it over, command nothing
                self.say(f"offboard control handed back; the vehicle is in {c.mode}")
            return EXIT_FAILED
        return await self._finish(action, tel)

    async def _arming_mode(self) -> None:
        """Select a mode the vehicle can be armed in for the take-off before asking to arm.

        PX4 goes back to the mode last selected (OFFBOARD, after a companion flight) when it disarms
        after landing, and refuses to arm in OFFBOARD without a setpoint stream: select Hold.
        ArduPilot stays in LAND after landing; MAVSDK's arm() then selects BRAKE, which is not
        armable either ("Arm: BRAKE mode not armable"): select GUIDED, which ArduPilot accepts on
        the ground and arms in once its EKF has a position (which we waited for).
        """
        from companion.offboard import is_offboard_mode

        hb = self.controller.heartbeat
        if hb is None:
            return
        if self.flavour == "px4" and is_offboard_mode(hb):
            self.say(f"the vehicle is in {self.controller.mode}: selecting Hold before arming")
            self._command(MAV_CMD_DO_SET_MODE, *PX4_HOLD)
            await self._wait(lambda: not is_offboard_mode(self.controller.heartbeat), 5.0, None)
        elif self.flavour == "ardupilot" and not is_offboard_mode(hb):
            self.say(f"the vehicle is in {self.controller.mode}: selecting GUIDED before arming")
            self._command(MAV_CMD_DO_SET_MODE, *ARDUPILOT_GUIDED)
            await self._wait(lambda: is_offboard_mode(self.controller.heartbeat), 5.0, None)

    async def _finish(self, action, tel) -> int:
        from mavsdk.asyncio.plugins.action import ActionError

        how = self.args.on_finish
        self.say({"land": "landing ...", "hold": "holding", "rtl": "returning to launch ..."}[how])
        try:
            if how == "hold":
                await action.hold()
                self.streaming = False
                return EXIT_OK
            await (action.land() if how == "land" else action.return_to_launch())
        except ActionError as err:
            self.say(f"{how} refused ({err.result.name}): holding with offboard setpoints")
            return EXIT_FAILED
        self.streaming = False
        landed = await self._wait(lambda: _disarmed(tel), self._land_timeout(), None)
        self.say("landed and disarmed" if landed else "WARNING: the vehicle did not disarm in time")
        return EXIT_OK if landed else EXIT_FAILED

    async def _safe_land(self, action, tel) -> None:
        """Hold where it is (offboard setpoints at the current position), then land."""
        from mavsdk.asyncio.plugins.action import ActionError

        # the stream goes on, with a target where the vehicle is; on the planner's thread, never beside it
        await asyncio.get_running_loop().run_in_executor(self._executor, self.controller.hold_here)
        try:
            await action.land()
            self.streaming = False
            landed = await self._wait(lambda: _disarmed(tel), self._land_timeout(), None)
            self.say("landed and disarmed" if landed else "WARNING: the vehicle did not disarm in time")
        except ActionError as err:
            self.say(f"land refused ({err.result.name}): still holding on offboard setpoints")

    # -- tasks ---------------------------------------------------------------------------------

    @property
    def _sysid(self) -> int | None:
        return self.controller.sysid if self.controller else None

    @property
    def _autopilot_type(self) -> int | None:
        return self.controller.autopilot_type if self.controller else None


    async def _consume(self) -> None:
        """Feed the vehicle's frames to the controller in arrival order; send what it computes.

        The controller runs on one worker thread (A* must never hold up the event loop, which
        streams the setpoints), and takes every frame that queued up meanwhile in one go: a
        thread round trip per frame would let a backlog grow at high speedup.
        """
        loop = asyncio.get_running_loop()
        queue = self.relay.queue
        while True:
            batch = [await queue.get()]
            while not queue.empty():
                batch.append(queue.get_nowait())
            setpoint, cause_t_us = await loop.run_in_executor(self._executor, self._handle_batch, batch)
            if setpoint is not None and self.streaming and self.controller.streaming:
                self._send_setpoint(setpoint, cause_t_us)

    def _handle_batch(self, batch: list) -> tuple:
        """On the planner thread: every frame in order; returns the last setpoint and its cause's time."""
        t0 = time.perf_counter()
        last, cause = None, None
        for t_us, msg in batch:
            t_s = (t_us - self.t0_us) * 1e-6 * self.speedup  # vehicle time since the link opened
            if msg.get_type() == "LOCAL_POSITION_NED":
                self._have_position = True
            setpoint = self.controller.handle(msg, t_s)
            if setpoint is not None:
                last, cause = setpoint, t_us
        self.planning_s += time.perf_counter() - t0
        return last, cause


    async def _keepalive(self) -> None:
        """Resend the current target whenever nothing went out for 1/SETPOINT_HZ of vehicle time."""
        period = 1.0 / SETPOINT_HZ / self.speedup
        while True:
            await asyncio.sleep(period / 2)
            c = self.controller
            if (self.streaming and c.streaming and c.setpoint is not None
                    and time.monotonic() - self._last_send_wall >= period):
                self._send_setpoint(c.setpoint, None)

    def _send_setpoint(self, sp, cause_t_us: int | None) -> None:
        from companion.offboard import Phase

        fields = sp.fields()
        msg = self.relay.codec.set_position_target_local_ned_encode(
            target_system=self._sysid or 1, target_component=1, **fields)
        t_us = self.relay.send(msg)
        self._last_send_wall = time.monotonic()
        self._sent += 1
        if self.controller.phase in (Phase.FLY, Phase.HOLD):
            self.sends.times_s.append((t_us - self.t0_us) * 1e-6 * self.speedup)
            if cause_t_us is not None:
                self.sends.latency_s.append((t_us - cause_t_us) * 1e-6)

    def _command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        msg = self.relay.codec.command_long_encode(self._sysid or 1, 1, command, 0, *p)
        self.relay.send(msg)

    async def _progress(self) -> None:
        from companion.offboard import Phase

        while True:
            await asyncio.sleep(0.25)
            c = self.controller
            if c.phase not in (Phase.FLY, Phase.HOLD) or c.position is None:
                continue
            k = min(c.planner.wp + 1, len(self.mission.waypoints))
            togo = math.dist(c.position, self.mission.waypoints[k - 1])
            speed = _speed(c.record.track)
            line = (f"\rwaypoint {k}/{len(self.mission.waypoints)}  to go {togo:6.1f} m  "
                    f"mode {('HOLD' if c.phase is Phase.HOLD else c.planner.mode.value):4}  "
                    f"speed {speed:4.1f} m/s  setpoints {self.sends.rate_hz():5.1f} Hz ")
            sys.stdout.write(line)
            sys.stdout.flush()
            self._progress_shown = True

    # -- helpers -------------------------------------------------------------------------------

    async def _start_sim(self) -> str:
        from sim.shell import SimShell

        port = free_udp_port()
        extra: dict[str, Any] = {} if self.args.arm_delay is None else {"arm_delay_s": self.args.arm_delay}
        if self.sim_params:
            extra["params"] = dict(self.sim_params)
        self.sim = await SimShell.start(self.mission, self.args.autopilot, out=[f"udpout:127.0.0.1:{port}"],
                                        speedup=self.speedup, **extra)
        self.say(f"built-in sim: {self.args.autopilot} at {self.speedup:g}x speed on 127.0.0.1:{port}")
        return f"udpin://127.0.0.1:{port}"

    def _vehicle_now(self) -> float:
        return (time.time() * 1e6 - self.t0_us) * 1e-6 * self.speedup

    def _readings_fresh(self) -> bool:
        t = self.controller.scan_t
        return t is not None and self._vehicle_now() - t < 1.0

    def _wall(self, vehicle_s: float) -> float:
        return vehicle_s / self.speedup

    async def _wait(self, predicate, vehicle_s: float, what: str | None) -> bool:
        """Wait until predicate() holds (it may be a coroutine function, e.g. a MAVSDK getter), for vehicle_s
        of vehicle time; on time-out raise naming `what`, or return False without one."""
        deadline = time.monotonic() + self._wall(vehicle_s)
        while not await _holds(predicate):
            if self.interrupted.is_set():
                raise Interrupted
            if time.monotonic() > deadline:
                if what is None:
                    return False
                raise FlightError(f"timed out after {vehicle_s:g} s waiting for {what}")
            await asyncio.sleep(min(0.02, self._wall(0.1)))
        return True

    def _default_timeout(self) -> float:
        straight = geometry.path_length([self.mission.start, *self.mission.waypoints])
        return 4.0 * straight / self.mission.vehicle.max_speed + 60.0

    def _land_timeout(self) -> float:
        return 3.0 * self.mission.altitude / 0.7 + 30.0

    def _last_statustext(self) -> str | None:
        texts = self.controller.record.statustexts if self.controller else []
        return texts[-1][2] if texts else None

    def say(self, text: str) -> None:
        if self._progress_shown:
            sys.stdout.write("\r\x1b[K")
            self._progress_shown = False
        print(text, flush=True)

    async def _shutdown(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if self.relay is not None:
            self.relay.close()
            if self.relay.log is not None:
                self.relay.log.close()
        if self.sim is not None:
            await self.sim.stop()
        self._executor.shutdown(wait=True)

    # -- results -------------------------------------------------------------------------------

    def report(self, code: int) -> dict[str, Any]:
        c = self.controller
        rec = c.record if c else None
        track = [(x, y) for _, x, y, _ in rec.track] if rec else []
        truth = self.mission.shapes()
        clearance = geometry.min_clearance(truth, track)
        collisions = list(self.sim.truth.collisions) if self.sim else []
        stats = c.planner.stats if c else None
        lat = sorted(self.sends.latency_s)
        # a real vehicle (SITL has no world) collides in the report only by the flown track's clearance
        collided = bool(collisions) or (bool(track) and clearance < self.mission.vehicle.radius)
        out = {
            "mission": self.mission.name, "mission_file": str(self.args.mission),
            "autopilot": getattr(self, "flavour", self.args.autopilot), "speedup": self.speedup,
            "connect": self.args.connect or "built-in sim",
            "exit_code": code,
            "reached": code == EXIT_OK and bool(c) and c.phase.value == "finished" and not collided,
            "waypoints_reached": rec.waypoints_reached if rec else 0, "waypoints": len(self.mission.waypoints),
            "collided": collided,
            "collisions": [f"{k.obstacle} at ({k.x_m:.2f}, {k.y_m:.2f})" for k in collisions],
            "min_clearance_m": None if math.isinf(clearance) else round(clearance, 3),
            "path_length_m": round(geometry.path_length(track), 3),
            "flight_time_s": round((rec.fly_end_t or (rec.track[-1][0] if rec.track else 0.0))
                                   - (rec.fly_start_t or 0.0), 3) if rec and rec.fly_start_t else 0.0,
            "setpoint_rate_hz": round(self.sends.rate_hz(), 2),
            "max_setpoint_gap_s": round(self.sends.max_gap_s(), 4),
            "latency_p50_ms": round(statistics.median(lat) * 1e3, 3) if lat else None,
            "latency_p99_ms": round(lat[int(0.99 * (len(lat) - 1))] * 1e3, 3) if lat else None,
            "astar_runs": stats.astar_runs if stats else 0, "cells_expanded": stats.cells_expanded if stats else 0,
            "planning_time_s": None, "mode_switches": stats.mode_switches if stats else 0,
            "holds": len(rec.holds) if rec else 0,
            "failure": self.failure, "log": str(self.log_path) if self.log_path else None,
            "known_map": self.args.known_map, "virtual_sensor": self.args.virtual_sensor,
        }
        if c is not None:
            out["planning_time_s"] = round(self.planning_s, 4)
        return out

    def _write_meta(self) -> None:
        """Beside the log: what replay needs to rebuild the flight logic exactly (mission, speedup, flags)."""
        if self.log_path is None:
            return
        meta = {"mission": mission_dict(self.mission), "mission_file": str(self.args.mission),
                "speedup": self.speedup, "t0_us": self.t0_us, "known_map": self.args.known_map,
                "virtual_sensor": self.args.virtual_sensor, "stale_after_s": self.controller.stale_after_s}
        meta_path = self.log_path.with_suffix(".json")
        meta_path.write_text(json.dumps({"flight": meta}, indent=1, allow_nan=True))

    def _write_outputs(self, report: dict[str, Any]) -> None:
        try:
            self._write_files(report)
        except OSError as err:  # the log is written already; say what could not be, keep the exit code
            print(f"companion: error: could not write an output: {err}", file=sys.stderr)

    def _write_files(self, report: dict[str, Any]) -> None:
        report_path = Path(self.args.report) if self.args.report else None
        if self.log_path is not None and self.controller is not None:
            meta_path = self.log_path.with_suffix(".json")
            with contextlib.suppress(OSError, ValueError):
                doc = json.loads(meta_path.read_text())
                doc["report"] = report
                if report_path is not None and report_path.resolve() == meta_path.resolve():
                    # `--log F.tlog --report F.json`: one file is both the report (its keys at the top)
                    # and the sidecar replay needs ("flight", "report"); neither overwrites the other
                    doc = {**report, "flight": doc["flight"], "report": report}
                    report_path = None
                meta_path.write_text(json.dumps(doc, indent=1))
        if report_path is not None:
            Path(self.args.report).parent.mkdir(parents=True, exist_ok=True)
            Path(self.args.report).write_text(json.dumps(report, indent=1) + "\n")
        if self.args.plot and self.controller is not None and self.controller.record.track:
            from companion.plot import plot_flight

            plot_flight(self.mission, self.controller, self.args.plot)

    def _summary(self, r: dict[str, Any]) -> None:
        verdict = "REACHED" if r["reached"] else "NOT REACHED"
        print(f"{r['mission']} [{r['autopilot']}, {r['speedup']:g}x]: {verdict}"
              + (f" - {r['failure']}" if r["failure"] else ""))
        clearance = "n/a" if r["min_clearance_m"] is None else f"{r['min_clearance_m']:.2f} m"
        print(f"  waypoints {r['waypoints_reached']}/{r['waypoints']}, path {r['path_length_m']:.1f} m, "
              f"flight {r['flight_time_s']:.1f} s, min clearance {clearance}, collided: "
              f"{'yes' if r['collided'] else 'no'}")
        print(f"  setpoints {r['setpoint_rate_hz']:.1f} Hz (max gap {r['max_setpoint_gap_s']:.3f} s), "
              f"A* runs {r['astar_runs']}, cells expanded {r['cells_expanded']}, mode switches {r['mode_switches']}")
        if r["log"]:
            print(f"  log: {r['log']}")
        if self.args.report:
            print(f"  report: {self.args.report}")


async def _holds(predicate) -> bool:
    result = predicate()
    return bool(await result) if inspect.isawaitable(result) else bool(result)


async def _finite_home(tel) -> bool:
    home = await tel.home()
    return math.isfinite(home.latitude_deg)


async def _disarmed(tel) -> bool:
    return not await tel.armed()


def _speed(track: list[tuple[float, float, float, str]]) -> float:
    if len(track) < 6:
        return 0.0
    (t0, x0, y0, _), (t1, x1, y1, _) = track[-6], track[-1]
    return math.hypot(x1 - x0, y1 - y0) / max(t1 - t0, 1e-6)
