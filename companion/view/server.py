"""The live view's shell: one page and a server-sent events stream, on the standard library's asyncio.

    flight machine's thread (or replay's)          event loop
    observe(machine) --at most 10 Hz of wall time--> publish: Picture.apply, then each client's queue
       Feed.step, json.dumps                                     |  bounded; full: its frames are dropped
                                                                 v  and it is sent a catch-up frame instead
    GET /        the page (page.html: canvas, no external script)
    GET /events  text/event-stream: the map frame, a catch-up frame, then the deltas, then "end"
    GET /state   the catch-up frame as JSON (for curl and scripts)

The flight never waits for a browser: `observe` hands its frame to the loop with call_soon_threadsafe and
returns, and `publish` only puts frames in queues that drop when full; each client's socket is written by
a task of its own. Several browsers can watch at once. Binds 127.0.0.1 unless told otherwise.

Why the standard library and not an HTTP framework (aiohttp, Starlette): the server answers three GETs and
one event stream, and its whole HTTP side is the `_handle` below. aiohttp would bring eight packages and
~0.3 s of import to every `companion fly --view` for that. What faces the network is bounded here instead:
a request head of at most MAX_HEAD_BYTES read within HEAD_TIMEOUT_S, at most MAX_CONNECTIONS at once (the
next is answered 503 and closed), a malformed request line is a 400, and anything but GET/HEAD a 405.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from importlib import resources
from typing import Any, TypeVar

from companion.view.feed import Feed, Picture, end_frame, view_of

DEFAULT_HOST = "127.0.0.1"
FRAME_INTERVAL_S = 0.1  # wall seconds between state frames at most 10 Hz: a page needs no more
CLIENT_QUEUE = 32  # frames a slow browser may lag behind before it is dropped to a catch-up frame
END_GRACE_S = 1.0  # wall seconds the last frames are given to reach the browsers before the server closes
MAX_CONNECTIONS = 64  # open connections at once; a flood of idle sockets cannot hold the event loop's memory
MAX_HEAD_BYTES = 8192  # a request head longer than this is dropped (browsers send well under 2 KiB)
HEAD_TIMEOUT_S = 10.0  # wall seconds a client has to send its request head
T = TypeVar("T")


class ViewError(Exception):
    """The view cannot start (a bad --view value, a port in use): one line for the user."""


def parse_address(text: str) -> tuple[str, int]:
    """--view [HOST:]PORT (HOST defaults to 127.0.0.1; [::1]:PORT for IPv6); ValueError with why."""
    host, sep, port = text.strip().rpartition(":")
    host = host.strip("[]") if sep else DEFAULT_HOST
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not host or not 0 <= number <= 65535:
        raise ValueError(f"{text!r}: expected [HOST:]PORT, e.g. 8080 or 127.0.0.1:8080 (0: any free port)")
    return host, number


def page() -> bytes:
    return resources.files("companion.view").joinpath("page.html").read_bytes()


def _sse(data: bytes) -> bytes:
    return b"data: " + data + b"\n\n"


def _dumps(frame: dict[str, Any]) -> bytes:
    return json.dumps(frame, separators=(",", ":"), allow_nan=False).encode()


class _Client:
    def __init__(self) -> None:
        self.queue: asyncio.Queue[bytes] = asyncio.Queue(CLIENT_QUEUE)
        self.resync = False  # frames were dropped for it: the next thing it gets is a catch-up frame
        self.dropped = 0


class ViewServer:
    """Serves one flight's frames to any number of browsers; see the module docstring."""

    def __init__(self, feed: Feed, host: str = DEFAULT_HOST, port: int = 0,
                 interval_s: float = FRAME_INTERVAL_S):
        self.feed, self.host, self.port, self.interval_s = feed, host, port, interval_s
        self.picture = Picture(feed.grid_shape)
        self._map = _sse(_dumps(feed.map_frame()))
        self._clients: set[_Client] = set()
        self._writers: set[asyncio.Task] = set()
        self._server: asyncio.Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._next_s = 0.0
        self._lock = threading.Lock()  # the feed is stepped by one thread at a time (a flight's, then the loop's)
        self.frames = 0  # state frames published
        self.dropped = 0  # frames dropped for slow clients, all clients together
        self.ended = False
        self._end = b""  # the end frame, once the flight is over

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    async def start(self) -> str:
        """Listen; returns the URL. ViewError when the address cannot be bound."""
        self._loop = asyncio.get_running_loop()
        try:
            self._server = await asyncio.start_server(self._handle, self.host, self.port, limit=MAX_HEAD_BYTES)
        except OSError as err:
            raise ViewError(f"--view {self.host}:{self.port}: cannot listen: {err.strerror or err}") from None
        self.port = self._server.sockets[0].getsockname()[1]
        return self.url

    # -- frames in (any thread) ---------------------------------------------------------------------

    def observe(self, machine: Any, force: bool = False) -> None:
        """The flight's observer: called between two inputs of the machine, on the thread that drives it.
        At most one frame per interval of wall time; the rest return at once."""
        now = time.monotonic()
        if (now < self._next_s and not force) or self._loop is None or self.ended:
            return
        self._next_s = now + self.interval_s
        try:
            with self._lock:
                frame = self.feed.step(view_of(machine))
            self._loop.call_soon_threadsafe(self.publish, frame, _dumps(frame))
        except Exception as err:  # noqa: BLE001 - a bug in the view must never end a flight: the view stops
            self.ended = True
            with contextlib.suppress(OSError):
                print(f"companion: live view stopped: {type(err).__name__}: {err}", file=sys.stderr)

    # -- frames out (the event loop) ----------------------------------------------------------------

    def publish(self, frame: dict[str, Any], data: bytes | None = None) -> None:
        self.picture.apply(frame)
        if frame.get("type") == "state":
            self.frames += 1
        message = _sse(data if data is not None else _dumps(frame))
        for client in self._clients:
            if client.resync:
                continue  # it gets the catch-up frame, which holds this one
            try:
                client.queue.put_nowait(message)
            except asyncio.QueueFull:
                client.resync = True
                client.dropped += 1
                self.dropped += 1

    async def finish(self, machine: Any | None, verdict: str = "") -> None:
        """The flight is over: its last state (whatever the rate limit), the end frame, then close."""
        await asyncio.sleep(0)  # frames the flight's thread handed over run first
        if machine is not None:
            self.observe(machine, force=True)
            await asyncio.sleep(0)
        self.ended = True
        self._end = _sse(_dumps(end_frame(machine._t if machine is not None else 0.0,
                                          machine.phase.value if machine is not None else "", verdict)))
        for client in self._clients:
            while client.queue.full():  # the end must get through: a lagging client catches up first
                client.queue.get_nowait()
                client.resync = True
            client.queue.put_nowait(self._end)
        if self._writers:
            await asyncio.wait(self._writers, timeout=END_GRACE_S)
        await self.close()

    async def close(self) -> None:
        for task in self._writers:
            task.cancel()
        await asyncio.gather(*self._writers, return_exceptions=True)
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), END_GRACE_S)
            self._server = None

    # -- HTTP ---------------------------------------------------------------------------------------

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        busy = len(self._writers) >= MAX_CONNECTIONS
        self._writers.add(task)
        try:
            if busy:
                await self._respond(writer, "503 Service Unavailable", b"too many connections\n", "text/plain", "GET")
                # read what the client sent (briefly): a socket closed with unread input is reset, and the
                # client would see the reset instead of the 503
                with contextlib.suppress(TimeoutError, ConnectionError):
                    await asyncio.wait_for(reader.read(MAX_HEAD_BYTES), 0.5)
                return
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
            request_line = head.split(b"\r\n", 1)[0].decode("latin-1").split(" ")
            method, target, version = (request_line + ["", "", ""])[:3]
            path = target.split("?", 1)[0]
            if len(request_line) != 3 or not target.startswith("/") or not version.startswith("HTTP/1."):
                await self._respond(writer, "400 Bad Request", b"bad request line\n", "text/plain", "GET")
            elif method not in ("GET", "HEAD"):
                await self._respond(writer, "405 Method Not Allowed", b"GET only\n", "text/plain", method)
            elif path in ("/", "/index.html"):
                await self._respond(writer, "200 OK", page(), "text/html; charset=utf-8", method)
            elif path == "/state":
                body = _dumps({"map": self.feed.map_frame(), "state": self.picture.frame(), "ended": self.ended,
                               "frames": self.frames})
                await self._respond(writer, "200 OK", body, "application/json", method)
            elif path == "/events" and method == "GET":
                await self._stream(writer)
            else:
                await self._respond(writer, "404 Not Found", b"not found\n", "text/plain", method)
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError, ConnectionError):
            pass
        finally:
            self._writers.discard(task)
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)

    @staticmethod
    async def _respond(writer: asyncio.StreamWriter, status: str, body: bytes, kind: str, method: str) -> None:
        writer.write(f"HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {len(body)}\r\n"
                     "Cache-Control: no-cache\r\nConnection: close\r\n\r\n".encode())
        if method != "HEAD":
            writer.write(body)
        await writer.drain()

    async def _stream(self, writer: asyncio.StreamWriter) -> None:
        writer.write(b"HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-cache\r\n"
                     b"Connection: keep-alive\r\nX-Accel-Buffering: no\r\n\r\nretry: 2000\n\n")
        writer.write(self._map)
        if (full := self.picture.frame()) is not None:
            writer.write(_sse(_dumps(full)))
        if self.ended:
            writer.write(self._end)
            await writer.drain()
            return
        client = _Client()
        self._clients.add(client)
        try:
            await writer.drain()
            message: bytes | None = None
            while message is not self._end:
                message = await client.queue.get()
                if client.resync:  # frames were dropped for it: everything so far instead, then on from here
                    while not client.queue.empty():
                        if client.queue.get_nowait() is self._end:
                            message = self._end
                    client.resync = False
                    writer.write(_sse(_dumps(self.picture.frame())))
                    if message is not self._end:
                        message = None
                if message is not None:
                    writer.write(message)
                await writer.drain()
        finally:
            self._clients.discard(client)


class ReplayStopped(Exception):
    """Raised into the replay's thread once the replay is interrupted."""


class Pacer:
    """Replay at `speedup` times the flight's vehicle time: called with each input's vehicle time on the thread
    that re-runs the machine, it sleeps that thread until the input is due. `stop()` (from any thread) ends
    the pacing."""

    def __init__(self, speedup: float):
        self.speedup = speedup
        self._origin: tuple[float, float] | None = None  # (wall, vehicle time) of the first input
        self._stop = threading.Event()

    def __call__(self, t_s: float) -> None:
        if self._origin is None:
            self._origin = (time.monotonic(), t_s)
        wall0, t0 = self._origin
        wait = wall0 + (t_s - t0) / self.speedup - time.monotonic()
        if wait > 0.002:
            self._stop.wait(wait)

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> None:
        self._stop.set()


async def serve_during(server: ViewServer, run: Callable[[Callable[..., None]], Awaitable[T]],
                       verdict: Callable[[T], tuple[Any, str]], quiet: bool = False, out: Any = None) -> T:
    """Start the view, print its URL, run the flight (or replay) with the view's observer, and end the view
    with the flight's last state and verdict. ViewError before anything runs if it cannot listen."""
    url = await server.start()
    if not quiet:
        with contextlib.suppress(OSError):
            print(f"live view: {url}", file=out or sys.stdout, flush=True)
    result: T | None = None
    try:
        result = await run(server.observe)
    finally:
        machine, text = verdict(result) if result is not None else (None, "interrupted")
        await server.finish(machine, text)
    return result


async def watch_flight(address: str, mission: Any, truth: bool, fly: Callable[..., Awaitable[Any]],
                       where: str = "") -> Any:
    """`companion fly --view`: the view on `address`, around `fly(observer)`; returns the flight."""
    host, port = parse_address(address)

    def verdict(flight: Any) -> tuple[Any, str]:
        r = flight.report
        text = "" if r is None else ("reached" if r.reached else r.ending) + (f": {r.reason}" if r.reason else "")
        return flight.machine, text

    feed = Feed(mission, truth, f"flight, {where}" if where else "flight")
    return await serve_during(ViewServer(feed, host, port), fly, verdict)


def watch_replay(address: str, log: Any, setup: Any, speedup: float, rerun: Callable[..., Any]) -> Any:
    """`companion replay --view`: the view on `address` while `rerun(log, setup, observe)` re-runs the flight on a
    thread of its own at `speedup` times its vehicle time; returns the re-run (complete: the summary needs it)."""
    host, port = parse_address(address)
    o = setup.options
    mission = setup.mission.with_known_map() if o.known_map else setup.mission
    truth = o.where == "the built-in sim" or o.virtual_sensor
    server = ViewServer(Feed(mission, truth, f"replay of {log.path.name} at {speedup:g}x"), host, port)
    pacer = Pacer(speedup)

    def observe(machine: Any, t_s: float) -> None:
        if pacer.stopped:
            raise ReplayStopped  # Ctrl-C: the re-run's thread ends here, not at the end of the log
        pacer(t_s)
        server.observe(machine)

    async def run(_observer: Callable[..., None]) -> Any:
        try:
            return await asyncio.to_thread(rerun, log, setup, observe)
        finally:
            pacer.stop()

    # on stderr, as replay --out says where it streams: stdout is the summary's (or --json's)
    return asyncio.run(serve_during(server, run, lambda r: (r.machine, _ending(r)), out=sys.stderr))


def _ending(r: Any) -> str:
    e = r.ending
    return "" if e is None else e.phase.value + (f": {e.reason}" if e.reason else "")
