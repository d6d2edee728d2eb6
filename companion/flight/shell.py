"""The asyncio shell of `companion fly`: it pumps frames, time and MAVSDK calls to the FlightMachine.

    vehicle <--> Relay (link/relay.py) <--> MAVSDK: discovery, arm, take-off, land, hold, return
                   |  the vehicle's frames and the shell's own inputs (ticks, Ctrl-C, stdout closed,
                   |  MAVSDK results), in one queue, in the order the log keeps
                   v
             Drive (drive.py, pure; replay runs the same) --> FlightMachine (machine.py, pure)
                   --> setpoints, commands, MAVSDK actions, lines to print

The shell decides nothing: what to do on every frame, fault and ending is the machine's, and how its
inputs are fed, sends counted and the fallback endings worded is the drive loop's. It owns the
sockets, the clock, the signals, stdout and the one worker thread the machine runs on (A* must never
hold up the event loop, which streams the setpoints). Every input it gives the machine goes to the
log first (`journal.py`), so `companion replay --check` re-runs the flight from the log alone.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from companion.collector import start_up_spared
from companion.exitcode import ExitCode
from companion.flight import journal
from companion.flight.drive import Drive, report_speedup
from companion.flight.guard import MissionStep
from companion.flight.machine import FlightMachine
from companion.flight.offboard import Setpoint
from companion.flight.report import (
    FlightReport,
    FlightSetup,
    LinkReport,
    Sidecar,
    build_report,
    setpoints_text,
    takeover_lines,
)
from companion.flight.vocabulary import (
    IN_OFFBOARD,
    Action,
    ActionDone,
    Event,
    Interrupt,
    MachineOptions,
    Out,
    Outcome,
    OutputClosed,
    Run,
    Say,
    SendCommand,
    SendSetpoint,
    Tick,
)
from companion.link.clock import VehicleClock
from companion.link.ids import AUTOPILOT_COMPONENT
from companion.link.relay import LinkError, Relay, stamp, steady_time
from companion.link.tlog import TlogError, TlogWriter
from companion.outputs import Verbosity, clearance_text, verbosity_of, write_text_whole
from companion.world.mission import Mission, mission_dict

SETPOINT_HZ = 20.0  # in the vehicle's time; PX4 needs > 2 Hz, we keep well above
TICK_S = 0.25  # vehicle seconds between ticks: the resolution of every timeout
MAX_LATE_TICKS = 4
PIPED_PROGRESS_S = 5.0  # vehicle seconds between progress lines when stdout is not a terminal
# wall seconds the event loop may not run (suspended, starved of CPU, a long computation on its thread) before the
# flight says so: nothing is read or sent meanwhile, and an autopilot's offboard-loss failsafe (PX4's 1 s) may take
# the vehicle, which would otherwise read as its own doing
STALL_S, STALL_POLL_S = 0.5, 0.1
MAVSDK_SETTLE_S = 10.0  # wall seconds a running MAVSDK action is given to end before the shell leaves
MAVSDK_BIND_TRIES = 5  # picks of a loopback port for MAVSDK before a BIND_ERROR ends the flight
# wall seconds an action may take before the shell answers TIMEOUT for it: MAVSDK's own is 2 s (4 sends
# 0.5 s apart), so this only bounds an answer that never comes; the machine waits for the answer
ACTION_WALL_TIMEOUT_S = 10.0
CONNECT_POLL_S = 0.5  # wall seconds per MAVSDK discovery call, so Ctrl-C is never kept waiting
CONNECT_PROGRESS_S = 5.0  # wall seconds between the lines that say the companion still waits for the autopilot


@dataclass(frozen=True)
class FlyOptions:
    """How to fly: where the vehicle is, what to write, and the machine's own options."""

    url: str  # MAVSDK syntax: udpin://HOST:PORT, serial:///dev/ttyACM0:57600, ...
    machine: MachineOptions = field(default_factory=MachineOptions)
    speedup: float | None = None  # vehicle seconds per wall second when known (the built-in sim's speedup)
    # the vehicle steps on only once we answered its last position (the built-in sim in lockstep): its clock runs
    # on at 1x between frames, the pace of its wall-clock guard, and the report gives the speed measured
    lockstep: bool = False
    # the machine's batches on the event loop's own thread instead of a thread of its own: only for the built-in
    # sim in lockstep, which runs on this loop and waits for the answer anyway. The thread keeps the loop free to
    # stream setpoints while a long plan runs (a real vehicle, an external sim); here it is a hand-off each way a
    # batch, ~12 % of a paper-fig6 flight's wall time at --speedup max
    inline_machine: bool = False
    mission_file: str | None = None
    log: Path | None = None
    report: Path | None = None
    plot: Path | None = None
    connect_timeout_s: float = 15.0  # wall seconds for the autopilot's first heartbeat
    echo: bool = True  # print the flight's lines (bench and tests turn it off; the record keeps them)
    verbosity: Verbosity = Verbosity.NORMAL  # which of them: -q the summary, -v the planner's reasoning too
    faults: str = ""  # the faults the vehicle injects, as the summary names them ("" none, or not known)
    signing_key: bytes | None = field(default=None, repr=False)  # MAVLink 2 signing (link.py); never printed
    # what the vehicle saw of the link (the built-in sim's record: setpoint arrivals, frames refused), for the report
    vehicle_link: Callable[[], dict[str, Any]] | None = field(default=None, repr=False)
    # called with the machine after each batch of inputs, on the thread that drives it (the machine's, or the
    # loop's with inline_machine; the live view, companion/view/); it must return at once and never raise
    observer: Callable[[FlightMachine], None] | None = None
    # --guard: the mission the vehicle holds, as the guard reads it (guard.py's steps); the autopilot flies it
    guarded: list[MissionStep] | None = None


class DaemonExecutor(ThreadPoolExecutor):  # (asyncio takes a ThreadPoolExecutor only; none of its threads)
    """Runs each call on a daemon thread of its own, and never waits for one on shutdown.

    The mavsdk 4.x binding runs every blocking C call on the loop's default executor. A call that never
    returns (seen once: a take-off under load) would otherwise hold the process's exit for good, since
    asyncio joins the default executor's threads on close. MAVSDK calls are a handful per flight."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        future: Future = Future()

        def call() -> None:
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(fn(*args, **kwargs))
                except BaseException as err:  # noqa: BLE001 - handed to the awaiting coroutine
                    future.set_exception(err)

        threading.Thread(target=call, name="mavsdk-call", daemon=True).start()
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        pass


_MAVSDK_LOG_SINK = None  # the C callback must outlive every MAVSDK call


def _silence_mavsdk_log(logging_module) -> None:
    """MAVSDK's own log would flood the terminal. Its binding decodes each line as UTF-8 before a Python callback
    sees it, and a line it cannot decode (one holding a vehicle's raw STATUSTEXT bytes) goes to the terminal as it
    came, control characters and all: so the C callback is ours, and swallows every line undecoded."""
    global _MAVSDK_LOG_SINK
    try:
        _MAVSDK_LOG_SINK = logging_module.LogCallback(lambda *args: True)
        logging_module._cmavsdk_lib.mavsdk_log_subscribe(_MAVSDK_LOG_SINK, None)
    except AttributeError:  # another binding version: its own subscription, which decodes first
        logging_module.log_subscribe(lambda *args: True)


def _to_devnull(stream) -> None:
    """Point a standard stream's file descriptor at /dev/null: what was its terminal or pipe is gone."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, stream.fileno())
    os.close(devnull)


class Flight:
    def __init__(self, mission: Mission, options: FlyOptions):
        self.mission, self.options = mission, options
        self.machine = FlightMachine(mission, replace(options.machine, lockstep=options.lockstep),
                                     guarded=options.guarded)
        # the cells A* expanded: the plot's grey area and the live view's scan
        self.machine.planner.keep_scanned = options.plot is not None or options.observer is not None
        self.drive = Drive(self.machine)
        self.clock = VehicleClock(1.0 if options.lockstep else options.speedup)
        self.relay: Relay | None = None
        self.report: FlightReport | None = None
        self.exit_code: int | None = None
        self.planning_s = 0.0  # wall time in the machine (planner steps included)
        self.log_path = options.log
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="flight-machine")
        self._done = asyncio.Event()
        self._mav = None
        self._action = None  # MAVSDK's action plugin, once the autopilot is found
        self._tasks: list[asyncio.Task] = []
        self._last_send_wall = 0.0
        self._stdout_closed = False
        self._log: TlogWriter | None = None
        self._start_up_loaded: Callable[[], None] = lambda: None  # `run` sets it: the collector's start-up freeze
        self._log_error: str | None = None  # why the flight log stopped before the flight's end (disk full)
        self.stalls_s: list[float] = []  # wall seconds this process did not run, each over STALL_S (not in lockstep)
        self._plot_written: Path | None = None
        self._tty = options.echo and sys.stdout.isatty()
        self._progress_shown = False

    # -- the flight ---------------------------------------------------------------------------------

    async def run(self) -> int:
        """Fly; returns the exit code (also in `exit_code`; the report, once there was a flight, in `report`)."""
        with start_up_spared() as loaded:
            self._start_up_loaded = loaded
            self.exit_code = await self._run()
        return self.exit_code

    async def _run(self) -> int:
        writer = None
        if self.log_path is not None:
            try:
                if self.log_path.exists():
                    self.log_path.unlink()  # a new flight, a new log: never two flights in one file
                self.log_path.parent.mkdir(parents=True, exist_ok=True)
                writer = TlogWriter(self.log_path, on_error=self._log_stopped)
                self._write_sidecar()  # a disk too full for it is found before anything flies
            except (TlogError, OSError) as err:
                self._error(f"cannot write the flight log {self.log_path}: {err}; use --log FILE or --no-log")
                self._discard_log(writer)
                return ExitCode.BAD_INPUT
        self._log = writer
        try:
            self.relay = await Relay.open(self.options.url, writer, self.clock, signing_key=self.options.signing_key)
        except LinkError as err:
            self._error(str(err))
            self._discard_log(writer)
            return ExitCode.BAD_INPUT
        self.relay.on_notice = lambda text: self.say(f"warning: {text}", Verbosity.NORMAL)
        loop = asyncio.get_running_loop()
        for signum, handler in self._signal_handlers().items():
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(signum, handler)
        switch = sys.getswitchinterval()
        # A* runs on the machine's thread in pure Python: hand the GIL back to the event loop (which reads the
        # vehicle and streams the setpoints) every millisecond, not every 5 ms
        sys.setswitchinterval(min(switch, 0.001))
        try:
            try:
                await self._fly()
            except LinkError as err:  # before any command went to the vehicle: nothing was flown
                self._error(str(err))
                return ExitCode.FAILED
            finally:
                self._done.set()  # whatever ended the flight: no more inputs (a signal now changes nothing)
                sys.setswitchinterval(switch)
                await self._shutdown(writer)
            return self._finish()
        finally:
            # held until the report is written: a SIGTERM while it is (the flight has ended: `_input` takes no more)
            # must not kill the process before it says how the flight ended
            for signum in self._signal_handlers():
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.remove_signal_handler(signum)

    async def _fly(self) -> None:
        import mavsdk.logging  # noqa: PLC0415 - MAVSDK (and its gRPC) load when a flight starts, not with FlyOptions
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: PLC0415 - as mavsdk.logging

        _silence_mavsdk_log(mavsdk.logging)
        asyncio.get_running_loop().set_default_executor(DaemonExecutor())
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        async with Mavsdk(cfg) as mav:
            self._mav = mav
            # the start-up (numba, pydantic, MAVSDK, the mission, the sim) is made: frozen out of the collector's
            # way, a full collection in flight takes a few ms, not the 100 ms that stopped the setpoint stream
            self._start_up_loaded()
            await self._connect_mavsdk(mav)
            self._tasks = [asyncio.create_task(self._pump(), name="pump"),
                           asyncio.create_task(self._keepalive(), name="keepalive"),
                           asyncio.create_task(self._ticker(), name="ticker")]
            if self.options.echo:
                self._tasks.append(asyncio.create_task(self._progress(), name="progress"))
            if not self.options.lockstep:
                self._tasks.append(asyncio.create_task(self._watch_stalls(), name="stalls"))
            self._execute(self.drive.start())
            await self._done.wait()
            # A MAVSDK call still running (a take-off asked for just before a fault) runs on in a thread of its
            # own, and blocks for good once its Mavsdk is gone, and with it the process's exit: let it end
            # first (MAVSDK gives up on an unanswered command within ~2 s), then leave.
            actions = [t for t in self._tasks if t.get_name().startswith("mavsdk-") and not t.done()]
            if actions:
                await asyncio.wait(actions, timeout=MAVSDK_SETTLE_S)
            for task in self._tasks:
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)

    async def _connect_mavsdk(self, mav) -> None:
        """MAVSDK listens on the relay's loopback port. A port free when picked can be taken by another
        process before MAVSDK binds it (seen with three test workers): pick another, a few times."""
        from mavsdk.asyncio import MavsdkConnectionError  # noqa: PLC0415 - as in _fly

        for attempt in range(MAVSDK_BIND_TRIES):
            try:
                await mav.add_any_connection(self.relay.mavsdk_url)
                return
            except MavsdkConnectionError as err:
                if "BIND_ERROR" not in str(err) or attempt == MAVSDK_BIND_TRIES - 1:
                    raise LinkError(f"MAVSDK could not listen on {self.relay.mavsdk_url}: {err}") from None
                self.relay.pick_mavsdk_port()

    # -- inputs -------------------------------------------------------------------------------------

    def _log_stopped(self, why: str) -> None:
        """The disk refused the flight log (full, failing): the flight goes on without it, and says so once."""
        records = self._log.records if self._log is not None else 0
        self._log_error = f"written up to {self._vehicle_s():.1f} s of the flight ({records} records), then: {why}"
        self.say(f"warning: the flight log {self.log_path} could not be written on ({why}); the flight goes on "
                 "without it", Verbosity.NORMAL)

    def _signal_handlers(self) -> dict[int, Callable[[], None]]:
        """What each signal does in flight. Ctrl-C and SIGTERM (`kill`, systemd's or docker's stop) ask the flight
        to stop: it holds and lands, or hands the guarded mission back, then ends (130, 143). SIGHUP (the terminal
        hung up: an ssh session dropped) stops nothing: the terminal is gone, not the pilot's intent, so the flight
        goes on silently to its end as with a closed stdout; output to a file or a pipe goes on."""
        handlers = {signal.SIGINT: lambda: self._input(Interrupt),
                    signal.SIGTERM: lambda: self._input(lambda t: Interrupt(t, signal.SIGTERM))}
        if hasattr(signal, "SIGHUP"):
            handlers[signal.SIGHUP] = self._hung_up
        return handlers

    def _hung_up(self) -> None:
        """SIGHUP: writes to the gone terminal would fail (EIO) or block; they go to /dev/null from now on."""
        with contextlib.suppress(OSError, ValueError):
            if os.isatty(sys.stderr.fileno()):
                _to_devnull(sys.stderr)
        with contextlib.suppress(OSError, ValueError):
            if not self._stdout_closed and os.isatty(sys.stdout.fileno()):
                self._output_closed()

    def _input(self, make: Callable[[float], Event]) -> None:
        """A shell input for the machine, stamped with the vehicle's time now, logged and queued."""
        if self.relay is None or self._done.is_set():
            return
        t_us = stamp(steady_time(), journal.LINK_JOURNAL)
        event = make(journal.quantize(self.clock.now(t_us * 1e-6)))
        self.relay.note(event, t_us, journal.encode(event, event.t_s))

    async def _pump(self) -> None:
        """Hand the queue to the machine in batches (one thread hop each: no backlog at high speedup)."""
        loop = self._loop = asyncio.get_running_loop()
        queue = self.relay.queue
        while not self.machine.done:
            batch = [await queue.get()]
            while not queue.empty():
                batch.append(queue.get_nowait())
            try:
                actions = (self._feed(batch) if self.options.inline_machine
                           else await loop.run_in_executor(self._executor, self._feed, batch))
            except Exception as err:  # a bug in the logic: never leave a zombie setpoint stream behind
                await self._logic_died(err)
                return
            self._execute(actions)
        self._done.set()

    def _feed(self, batch: list) -> list[Out]:
        """On the machine's thread (the loop's with inline_machine): every frame and input in order (each frame's
        vehicle time was taken on arrival, by the relay: `VehicleClock.observe` then `.now` at its wall time, as
        replay does)."""
        t0 = time.perf_counter()
        # each answer goes out as it is computed, before the batch's actions (a mode switch to OFFBOARD needs the
        # setpoints that come before it): from the machine's thread through the loop, inline at once
        answer, command = (self._send_answer, self._send_command) if self.options.inline_machine else (
            lambda sp: self._loop.call_soon_threadsafe(self._send_answer, sp),
            lambda c: self._loop.call_soon_threadsafe(self._send_command, c))
        out = self.drive.feed_batch(batch, answer, command)
        self.planning_s += time.perf_counter() - t0
        if self.options.observer is not None:
            self.options.observer(self.machine)
        return out

    # -- outputs ------------------------------------------------------------------------------------

    def _execute(self, actions: list[Out]) -> None:
        last: Setpoint | None = None
        for a in actions:
            if isinstance(a, SendSetpoint):
                last = a.setpoint  # only the newest of a batch goes out: the others are superseded
            elif isinstance(a, SendCommand):
                self._send_command(a)
            elif isinstance(a, Run):
                t_us = stamp(steady_time(), journal.LINK_JOURNAL)
                self.relay.journal(journal.encode(a, self.clock.now(t_us * 1e-6)), t_us)
                self._tasks.append(asyncio.create_task(self._run_action(a), name=f"mavsdk-{a.action.name}"))
            elif isinstance(a, Say):
                self.say(a.text)
        if last is not None and self.drive.streaming:
            self._send_setpoint(last)
        if self.machine.done:
            self._done.set()

    def _send_command(self, a: SendCommand) -> None:
        self.relay.send(self.relay.codec.command_long_encode(self.machine.sysid or 1, AUTOPILOT_COMPONENT, a.command,
                                                             a.confirmation, *a.params))

    def _send_answer(self, sp: Setpoint) -> None:
        """On the event loop: a setpoint the machine just computed for a position (see _feed)."""
        if self.drive.streaming and not self._done.is_set():
            self._send_setpoint(sp)

    def _send_setpoint(self, sp: Setpoint) -> None:
        msg = self.relay.codec.set_position_target_local_ned_encode(
            target_system=self.machine.sysid or 1, target_component=AUTOPILOT_COMPONENT, **sp.fields())
        t_us = self.relay.send(msg)
        self._last_send_wall = time.monotonic()
        self.drive.sent(sp.tag_ms, t_us, self.clock.send_time(t_us * 1e-6))

    async def _keepalive(self) -> None:
        """Resend the current target whenever nothing went out for 1/SETPOINT_HZ of vehicle time."""
        while True:
            period = 1.0 / SETPOINT_HZ / self.clock.speedup
            # wake when the next one is due (not on a fixed poll): at 10x that is every 5 ms of wall time
            await asyncio.sleep(max(self._last_send_wall + period - time.monotonic(), 0.0005))
            m = self.machine
            if (self.drive.streaming and m.setpoint is not None
                    and time.monotonic() - self._last_send_wall >= 0.95 * period):
                # nothing new from the machine (positions late or lost): the last target again, but never its
                # velocity feed-forward, which would carry the vehicle on along a path nobody is checking
                self._send_setpoint(m.setpoint.held())

    async def _watch_stalls(self) -> None:
        """Say when this process itself did not run for STALL_S of wall time (kept in `stalls_s`). Not in
        lockstep: the sim then waits for the companion, so a stall costs only time."""
        last = time.monotonic()
        while True:
            await asyncio.sleep(STALL_POLL_S)
            now = time.monotonic()
            if (gap := now - last - STALL_POLL_S) > STALL_S:
                self.stalls_s.append(round(gap, 3))
                self.say(f"warning: the companion did not run for {gap:.1f} s of wall time (suspended, starved of "
                         "CPU, or a long computation): no frame was read and no setpoint sent meanwhile",
                         Verbosity.NORMAL)
            last = now

    async def _ticker(self) -> None:
        """Time passing, for the machine's timeouts. A tick that comes late means this process was stalled
        (a loaded machine): the vehicle's frames of that moment still wait in the socket, and a sim in this
        process stalled too, so that tick is skipped rather than taken for the vehicle's silence."""
        loop = asyncio.get_running_loop()
        skipped = 0
        while True:
            period = TICK_S / self.clock.speedup
            due = loop.time() + period
            await asyncio.sleep(period)
            if loop.time() - due > max(2 * period, 0.02) and skipped < MAX_LATE_TICKS:
                skipped += 1  # (never more than a few in a row: a machine that is always late still ticks)
                continue
            skipped = 0
            self._input(Tick)

    async def _run_action(self, run: Run) -> None:
        """One MAVSDK action; its outcome goes back to the machine as an input."""
        from mavsdk.asyncio.plugins.action import ActionAsync, ActionError  # noqa: PLC0415 - as in _fly

        outcome = Outcome.OK
        try:
            if run.action is Action.CONNECT:
                outcome = await self._discover(ActionAsync)
            elif self._action is None:
                outcome = Outcome.FAILED
            elif run.action is Action.TAKEOFF:
                with contextlib.suppress(ActionError):  # PX4 keeps it in MIS_TAKEOFF_ALT; ArduPilot in MAVSDK
                    await asyncio.wait_for(self._action.set_takeoff_altitude(run.altitude_m), ACTION_WALL_TIMEOUT_S)
                await asyncio.wait_for(self._action.takeoff(), ACTION_WALL_TIMEOUT_S)
            elif run.action in (Action.ARM, Action.LAND, Action.HOLD, Action.RTL):
                command = {Action.ARM: self._action.arm, Action.LAND: self._action.land, Action.HOLD: self._action.hold,
                           Action.RTL: self._action.return_to_launch}[run.action]
                await asyncio.wait_for(command(), ACTION_WALL_TIMEOUT_S)
        except TimeoutError:
            outcome = Outcome.TIMEOUT
        except ActionError as err:
            name = err.result.name
            outcome = Outcome.DENIED if "DENIED" in name else Outcome.TIMEOUT if "TIMEOUT" in name else Outcome.FAILED
        except asyncio.CancelledError:
            raise
        except Exception:
            outcome = Outcome.FAILED
        self._input(lambda t: ActionDone(t, run.action, outcome))

    async def _discover(self, action_plugin) -> Outcome:
        """Wait for the autopilot's heartbeat (MAVSDK's discovery); every CONNECT_PROGRESS_S, say so: a wait is
        never silent."""
        start = time.monotonic()
        deadline = start + self.options.connect_timeout_s
        said = start
        while not self._done.is_set():
            now = time.monotonic()
            wait = min(CONNECT_POLL_S, deadline - now)
            if wait <= 0:
                return Outcome.TIMEOUT
            if now - said >= CONNECT_PROGRESS_S:
                said = now
                self.say(f"waiting for an autopilot's heartbeat on {self.options.machine.where}: "
                         f"{deadline - now:.0f} s left (--connect-timeout {self.options.connect_timeout_s:g})",
                         Verbosity.NORMAL)
            system = await self._mav.first_autopilot(wait)
            if system is not None:
                self._action = action_plugin(system)
                return Outcome.OK
        return Outcome.FAILED

    async def _logic_died(self, err: Exception) -> None:
        """The machine raised (a bug): stop streaming at once, ask the autopilot to land, say so."""
        self.drive.crash(err)
        self.say(f"INTERNAL ERROR in the flight logic ({type(err).__name__}: {err}): setpoints stopped, landing",
                 Verbosity.QUIET)
        if self._action is not None and self.machine.armed:
            try:
                await asyncio.wait_for(self._action.land(), 10.0)
            except Exception as land_err:  # noqa: BLE001 - whatever it was, say it
                self.drive.crash(err, vehicle=f"unknown: the land command failed ({land_err})")
        elif not self.machine.armed:
            self.drive.crash(err, vehicle="on the ground, disarmed")
        self._done.set()

    # -- the user's terminal ------------------------------------------------------------------------

    def say(self, text: str, level: Verbosity | None = None) -> None:
        """A line for the user, printed when the verbosity asked for reaches its level (default: the level
        outputs.verbosity_of gives the flight's lines). Piped (not a terminal), every line is stamped with
        vehicle time, so a log of the console reads like the flight; on a terminal the progress line is
        cleared first. Before the vehicle is heard there is no vehicle time: the stamp says so."""
        if level is None:
            level = verbosity_of(text, len(self.mission.waypoints), self.options.machine.on_finish)
        if self._stdout_closed or not self.options.echo or level > self.options.verbosity:
            return
        try:
            if self._progress_shown:
                sys.stdout.write("\r\x1b[K")
                self._progress_shown = False
            heard = self.relay is not None and self.relay.frames_in > 0
            stamp_s = f"{self._vehicle_s():7.1f}" if heard else f"{'-':>7}"
            print(text if self._tty else f"[{stamp_s} s] {text}", flush=True)
        except (BrokenPipeError, OSError, ValueError):
            self._output_closed()

    def _vehicle_s(self) -> float:
        return self.clock.now(steady_time())

    def _output_closed(self) -> None:
        """stdout is gone (`| head`, a closed terminal): go on flying, silently; the log and report remain."""
        self._stdout_closed = True
        with contextlib.suppress(OSError):
            _to_devnull(sys.stdout)  # Python's final flush must not fail either
        self._input(OutputClosed)

    def _error(self, text: str) -> None:
        print(f"companion: error: {text}", file=sys.stderr)

    async def _progress(self) -> None:
        """Distance to go, mode and speed: on a terminal one line redrawn 4 times a second; piped, a
        stamped line every PIPED_PROGRESS_S of vehicle time (a log must not fill with \r redraws)."""
        last_line_s = -math.inf
        while True:
            await asyncio.sleep(0.25)
            m = self.machine
            if (m.phase not in IN_OFFBOARD or m.position is None or self._stdout_closed
                    or self.options.verbosity < Verbosity.NORMAL):
                continue
            k = min(m.planner.reached + 1, len(self.mission.waypoints))  # the vehicle's next waypoint
            togo = math.dist(m.position[:2], self.mission.waypoints[k - 1][:2])
            speed = math.hypot(*m.velocity)
            mode = m.record.track[-1][3] if m.record.track else ""
            line = (f"waypoint {k}/{len(self.mission.waypoints)}  to go {togo:6.1f} m  mode {mode:4}  "
                    f"speed {speed:4.1f} m/s")
            try:
                if self._tty:
                    sys.stdout.write(f"\r{line} ")
                    sys.stdout.flush()
                    self._progress_shown = True
                elif (now := self._vehicle_s()) - last_line_s >= PIPED_PROGRESS_S:
                    last_line_s = now
                    self.say(f"{m.phase.value}: {line}", Verbosity.NORMAL)
            except (BrokenPipeError, OSError, ValueError):
                self._output_closed()

    # -- the end ------------------------------------------------------------------------------------

    async def _shutdown(self, writer) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self.relay is not None:
            self.relay.close()
        self._executor.shutdown(wait=True)
        if writer is not None:
            writer.close()
            if self.relay is None or self.relay.frames_in == 0:
                self._discard_log(writer)

    def _discard_log(self, writer) -> None:
        """A flight that never heard the vehicle leaves no empty log behind."""
        if writer is not None and self.log_path is not None:
            writer.close()
            for path in (self.log_path, self.log_path.with_suffix(".json")):
                with contextlib.suppress(OSError):
                    path.unlink()
            self.log_path = None

    def _finish(self) -> int:
        m = self.machine
        self.drive.finish()
        self.report = build_report(
            m, self.drive.sends, connect=self.options.machine.where,
            speedup=report_speedup(self.clock, self.options.lockstep), mission_file=self.options.mission_file,
            planning_time_s=self.planning_s, foreign_datagrams=self.relay.foreign_datagrams if self.relay else 0,
            log=str(self.log_path) if self.log_path else None, log_error=self._log_error, link=self._link_report())
        self._write_outputs()
        self._summary()
        return self.report.exit_code

    def _link_report(self) -> LinkReport | None:
        if self.relay is None:
            return None
        h = self.relay.health
        vehicle = self.options.vehicle_link() if self.options.vehicle_link is not None else {}
        return LinkReport(signed=self.options.signing_key is not None, frames_received=h.frames,
                          frames_sent=self.relay.frames_out, sequence_gaps=dict(h.sequence_gaps),
                          frames_lost=sum(h.sequence_gaps.values()), invalid_frames=h.invalid,
                          rejected_unsigned=h.rejected, foreign_datagrams=self.relay.foreign_datagrams,
                          foreign_senders=h.foreign_senders, positions_over_rate=self.drive.positions_over_rate,
                          **vehicle)

    def _setup(self) -> FlightSetup:
        return FlightSetup(mission=mission_dict(self.mission), mission_file=self.options.mission_file,
                           rate=self.clock.given_speedup, lockstep=self.options.lockstep,
                           options=self.machine.options.to_json(),
                           guarded=None if self.options.guarded is None else
                           [(s.seq, s.command, s.point) for s in self.options.guarded])

    def _write_sidecar(self) -> None:
        if self.log_path is not None:
            doc = Sidecar(flight=self._setup(), report=self.report).model_dump(mode="json")
            if self.report is not None and self._report_is_sidecar():
                # `--log F.tlog --report F.json`: one file is both the report (its keys at the top) and the
                # sidecar replay needs ("flight", "report"); neither overwrites the other
                doc = {**doc["report"], **doc}
            write_text_whole(self.log_path.with_suffix(".json"), json.dumps(doc, indent=1) + "\n")

    def _report_is_sidecar(self) -> bool:
        path = self.options.report
        return (path is not None and self.log_path is not None
                and path.resolve() == self.log_path.with_suffix(".json").resolve())

    def _write_outputs(self) -> None:
        try:
            self._write_sidecar()
        except OSError as err:  # beside a log the disk stopped taking: the report and the plot are elsewhere
            self._error(f"could not write an output: {err}")
        try:
            if self.options.report is not None:
                path = self.options.report
                path.parent.mkdir(parents=True, exist_ok=True)
                if not self._report_is_sidecar():
                    write_text_whole(path, self.report.model_dump_json(indent=1) + "\n")
            if self.options.plot is not None and self.machine.record.track:
                from companion.plot import plot_flight  # noqa: PLC0415 - matplotlib: only when a figure is drawn

                self._plot_written = plot_flight(self.mission, self.machine, self.options.plot).resolve()
        except OSError as err:  # the log is written already; say what could not be, keep the exit code
            self._error(f"could not write an output: {err}")

    def _summary(self) -> None:
        """The flight's summary, at every verbosity; a flight that never left the ground has none (no path, no
        rate, no clearance to tell): only why, as an error, and the log if the vehicle was heard."""
        r, say = self.report, lambda text: self.say(text, Verbosity.QUIET)
        if not self.machine.record.airborne and not r.reached:
            if self.options.echo:  # (bench and tests read the report)
                self._error(f"{r.mission} not flown: {r.reason or r.ending}; vehicle: {r.vehicle_state}")
            if r.log:
                say(f"  log: {r.log}" + (f" (incomplete: {r.log_error})" if r.log_error else ""))
            return
        verdict = "REACHED" if r.reached else r.ending.upper()
        say(f"{r.mission} [{r.autopilot}, {r.speedup:.3g}x]: {verdict}"
            + (f" - {r.reason}" if r.reason else "") + f"; vehicle: {r.vehicle_state}")
        clearance = clearance_text(r.min_clearance_m, self.mission.inflation_m)
        collided = "yes" if r.collided else "no"
        say(f"  waypoints {r.waypoints_reached}/{r.waypoints}, path {r.path_length_m:.1f} m, "
            f"flight {r.flight_time_s:.1f} s, min clearance {clearance}, collided: {collided}")
        say(f"  {setpoints_text(r)}, A* runs {r.astar_runs}, cells expanded {r.cells_expanded}, "
            f"mode switches {r.mode_switches}")
        if r.guard is not None:
            say(f"  guard: {len(r.guard.takeovers)} takeover(s), {r.guard.in_mission_s:.1f} s in the mission, "
                f"{r.guard.under_companion_s:.1f} s under the companion; items reached {r.guard.items_reached}")
            for line in takeover_lines(r.guard):
                say(f"    {line}")
        if r.link is not None and r.link.signed:
            say(f"  link: signed (MAVLink 2), {r.link.rejected_unsigned} unsigned or badly signed frame(s) ignored")
        if self.options.faults:
            say(f"  faults injected: {self.options.faults}")
        dropped = sum(r.dropped.values())
        if dropped or r.foreign_datagrams:
            say(f"  dropped: {dropped} invalid frame(s) {dict(r.dropped)}, {r.foreign_datagrams} datagram(s) "
                "from other senders")
        if self.stalls_s:
            say(f"  the companion stalled {len(self.stalls_s)} time(s), the longest {max(self.stalls_s):.1f} s of wall "
                "time: nothing read or sent meanwhile")
        if r.log:
            say(f"  log: {r.log}" + (f" (incomplete: {r.log_error})" if r.log_error else ""))
        if self.options.report is not None:
            say(f"  report: {self.options.report}")
        if self._plot_written is not None:
            say(f"  plot: {self._plot_written}")
