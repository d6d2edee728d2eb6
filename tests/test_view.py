"""The live view (`--view`): the feed without sockets, the server over loopback, and the page in a real browser.

The feed is checked against the planner's own state (what the page is sent is what the planner knows); the
server against a reader that reads and one that does not; the page by Chromium headless, skipped where no
chromium binary is installed (`apt-get install chromium`).
"""

import asyncio
import json
import math
import re
import shutil
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from companion.commands.cli import main
from companion.flight.vocabulary import Capped, Thinned
from companion.planner import Planner
from companion.view import server as view
from companion.view.feed import Feed, Picture, ScanReader, view_of_planner
from companion.world import geometry
from companion.world.load import load_mission
from tests.conftest import MISSIONS, ROOT
from tests.test_design import imports

LOG = ROOT / "tests" / "data" / "paper-fig6-px4.tlog"


def fly_ideal(mission, feed, steps=None):
    """The planner flown by an ideal vehicle that senses the mission's world (as `companion plan` does), one feed
    frame a step; returns the planner and the frames."""
    planner = Planner(mission, max_advances=1, keep_scanned=True)
    truth = mission.shapes()
    pos = tuple(map(float, mission.start))
    s = mission.sensor
    frames, track = [], [(0.0, *pos)]
    for n in range(1, (steps or 4000) + 1):
        scan = geometry.cast_scan(truth, pos, 0.0, s.sectors, s.range, s.min_range)
        out = planner.step(n * 0.1, pos, 0.0, scan)
        frames.append(feed.step(view_of_planner(n * 0.1, planner, out, pos, track=track)))
        pos = out.target
        track.append((n * 0.1, *pos))
        if planner.done:
            break
    return planner, frames


def cells(frames, key):
    """The cells the page holds after these frames: each frame's cleared ones erased, its new ones added."""
    held = set()
    for f in frames:
        if f["type"] == "state":
            held -= set(f.get("cleared", {}).get(key, []))
            held |= set(f["cells"][key])
    return held


def scanned_cells(frames):
    return {k for f in frames if f["type"] == "state" for k in f["scan"]["new"]}


# -- the feed, socket-free ------------------------------------------------------------------------

def test_a_planner_step_frame_has_the_path_the_new_memory_cells_and_the_vehicle():
    mission = load_mission(MISSIONS / "paper-fig6.json")
    feed = Feed(mission, truth=True)
    planner = Planner(mission, max_advances=1)
    pos = (66.0, 40.0)  # in front of the box, which the sensor sees from here
    scan = geometry.cast_scan(mission.shapes(), pos, 0.0, 72, mission.sensor.range, mission.sensor.min_range)
    out = planner.step(1.0, pos, 0.0, scan)
    frame = feed.step(view_of_planner(1.0, planner, out, pos, yaw_rad=0.3))
    assert frame["type"] == "state" and frame["t"] == 1.0
    assert (frame["vehicle"]["x"], frame["vehicle"]["y"], frame["vehicle"]["yaw"]) == (66.0, 40.0, 0.3)
    assert frame["path"] == [[round(x, 2), round(y, 2)] for x, y in out.path] and len(frame["path"]) >= 2
    assert frame["setpoint"]["x"] == round(out.target[0], 2)
    sensed = np.flatnonzero(planner.memory.hits.occupied).tolist()
    assert sensed and frame["cells"]["hits"] == sensed  # every cell the memory holds, as flat indices
    assert set(np.flatnonzero(planner.memory.inflated.occupied)) == set(frame["cells"]["inflated"])
    # on the map frame's grid: the flat index of a hit cell gives back a point the memory holds
    grid = feed.map_frame()["grid"]
    i, j = divmod(sensed[0], grid["shape"][1])
    centre = (grid["origin"][0] + (i + 0.5) * grid["cell"], grid["origin"][1] + (j + 0.5) * grid["cell"])
    assert planner.memory.hits.occupied[planner.memory.hits.cell_of(centre)]
    # the same reading again: nothing new to send, the small state again
    out = planner.step(1.1, pos, 0.0, scan)
    again = feed.step(view_of_planner(1.1, planner, out, pos))
    assert again["cells"] == {"hits": [], "inflated": []} and again["vehicle"]["x"] == 66.0
    assert again["seq"] == frame["seq"] + 1


def test_cells_the_memory_forgets_are_sent_as_cleared_and_the_page_and_the_catch_up_drop_them():
    mission = load_mission(MISSIONS / "paper-fig6.json")
    feed, picture = Feed(mission, truth=True), Picture(Feed(mission, truth=True).grid_shape)
    planner = Planner(mission, max_advances=1)
    pos = (10.0, 90.0)  # open space: nothing within range
    real = geometry.cast_scan(mission.shapes(), pos, 0.0, 72, mission.sensor.range, mission.sensor.min_range)
    # two neighbouring sectors: an isolated return is not marked before the next scan has one near it (memory.py)
    phantom = geometry.RangeScan((6.0, 6.0) + real.ranges_m[2:], real.increment_rad, real.max_m, real.min_m)
    frames = []
    for n, sc in enumerate([phantom, real, real, real], start=1):
        out = planner.step(n * 0.1, pos, 0.0, sc)
        frames.append(feed.step(view_of_planner(n * 0.1, planner, out, pos)))
        picture.apply(frames[-1])
    added, cleared = frames[0]["cells"], frames[2]["cleared"]
    assert len(added["hits"]) == 2 and added["inflated"]  # the phantom's two cells and their discs, sent ...
    assert frames[1]["cleared"] == {"hits": [], "inflated": []}  # ... held after one scan seeing through it ...
    assert cleared["hits"] == added["hits"] and sorted(cleared["inflated"]) == sorted(added["inflated"])  # ... gone
    assert frames[3]["cleared"] == {"hits": [], "inflated": []} and not planner.memory.hits.any()
    full = picture.frame()
    assert full["cells"] == {"hits": [], "inflated": []} and cells(frames, "hits") == set()


def test_over_a_whole_flight_the_frames_carry_every_memory_cell_every_scanned_cell_and_the_events():
    mission = load_mission(MISSIONS / "paper-fig6.json")
    feed = Feed(mission, truth=True)
    planner, frames = fly_ideal(mission, feed)
    assert planner.stats.astar_runs >= 1
    assert cells(frames, "hits") == set(np.flatnonzero(planner.memory.hits.occupied))
    assert scanned_cells(frames) == set(np.flatnonzero(planner.stats.scanned))
    assert frames[-1]["scan"]["count"] == planner.stats.cells_expanded
    assert frames[-1]["stats"]["astar_runs"] == planner.stats.astar_runs
    # a hit cell is sent once each time it becomes occupied: never while the page already holds it, and
    # cleared only while it does
    held = set()
    for f in frames:
        assert not held & set(f["cells"]["hits"]) and set(f["cleared"]["hits"]) <= held
        held = (held - set(f["cleared"]["hits"])) | set(f["cells"]["hits"])
    # the A* plan beyond the committed path is shown while A* flies
    assert any(f["plan"] for f in frames if f["mode"] == "A*")
    assert not any(f["plan"] for f in frames if f["mode"] == "APF")
    # the track, thinned to TRACK_STEP_M, still starts at the start and ends at the goal
    track = [p for f in frames for p in f["track"]]
    assert track[0] == list(mission.start) and math.dist(track[-1], mission.waypoints[-1]) < 0.6


def test_a_browser_that_joins_late_gets_everything_so_far_in_one_catch_up_frame():
    mission = load_mission(MISSIONS / "paper-fig6.json")
    feed = Feed(mission, truth=True)
    events = []
    picture = Picture(feed.grid_shape)
    planner, frames = fly_ideal(mission, feed)
    for f in frames:
        picture.apply(f)
        events += f["events"]
    full = picture.frame()
    assert full["full"] is True and full["seq"] == frames[-1]["seq"]
    assert set(full["cells"]["hits"]) == cells(frames, "hits") == set(np.flatnonzero(planner.memory.hits.occupied))
    assert set(full["scan"]["new"]) == scanned_cells(frames)
    assert full["track"] == [p for f in frames for p in f["track"]]
    assert full["vehicle"] == frames[-1]["vehicle"] and full["path"] == frames[-1]["path"]
    assert full["events"] == events[-60:]
    assert Picture(feed.grid_shape).frame() is None  # nothing yet: the page shows the map alone


def test_the_map_shows_known_obstacles_always_and_the_others_only_where_they_are_the_truth():
    mission = load_mission(MISSIONS / "survey-tour.json")
    known = {o.name for o in mission.world.obstacles if o.known}
    assert known and len(known) < len(mission.world.obstacles)
    real = Feed(mission, truth=False).map_frame()  # a real vehicle: the mission's unknown obstacles are guesses
    assert {o["name"] for o in real["obstacles"]} == known and all(o["known"] for o in real["obstacles"])
    sim = Feed(mission, truth=True).map_frame()  # the built-in sim: they are its world
    assert len(sim["obstacles"]) == len(mission.world.obstacles)
    assert {o["name"] for o in sim["obstacles"] if not o["known"]} == {"container stack"}
    assert sim["bounds"] == [list(p) for p in mission.world.bounds] and sim["waypoints"] == [
        list(w) for w in mission.waypoints]
    forest = load_mission(MISSIONS / "forest.json")
    below = [o for o in Feed(forest, truth=True).map_frame()["obstacles"] if o["below"]]
    assert len(below) == sum(1 for o in forest.world.obstacles if o.height is not None and o.height < forest.altitude)
    assert below and all(o["shape"] == "circle" and o["radius"] > 0 for o in below)
    json.dumps(sim, allow_nan=False)


def test_the_scan_is_read_as_a_list_of_cells_a_mask_or_a_count():
    reader = ScanReader((10, 20), 0.5)
    got = reader.read(SimpleNamespace(scanned=[(0, 1), (2, 3)], cells_expanded=2))
    assert got == {"count": 2, "shape": [10, 20], "cell": 0.5, "new": [1, 43]}
    assert reader.read(SimpleNamespace(scanned=[(0, 1), (2, 3), (9, 19)], cells_expanded=3))["new"] == [199]
    # a coarse mask (one cell of it per 2 x 2 of the grid): its own shape and cell size, and only what is new
    mask = np.zeros((5, 10), dtype=bool)
    mask[1, 2] = True
    coarse = ScanReader((10, 20), 0.5)
    first = coarse.read(SimpleNamespace(scanned_mask=mask, cells_expanded=7))
    assert first == {"count": 7, "shape": [5, 10], "cell": 1.0, "new": [12]}
    mask = mask.copy()
    mask[4, 9] = True
    assert coarse.read(SimpleNamespace(scanned_mask=mask, cells_expanded=9))["new"] == [49]
    # the planner's own form: no mask before the first A* run, then a full-size one on the memory's grid
    planner_like = ScanReader((10, 20), 0.5)
    assert planner_like.read(SimpleNamespace(scanned=None, cells_expanded=0)) == {
        "count": 0, "shape": [10, 20], "cell": 0.5, "new": []}
    full = np.zeros((10, 20), dtype=bool)
    full[2, 3] = full[9, 19] = True
    assert planner_like.read(SimpleNamespace(scanned=full, cells_expanded=5)) == {
        "count": 5, "shape": [10, 20], "cell": 0.5, "new": [43, 199]}
    # a count only
    assert ScanReader((10, 20), 0.5).read(SimpleNamespace(scanned=12))["count"] == 12
    assert ScanReader((10, 20), 0.5).read(SimpleNamespace(cells_expanded=5, scanned=None))["new"] == []


def test_the_feed_is_sans_io():
    for name in ("feed.py",):
        found = {m.split(".")[0] for m in imports(ROOT / "companion" / "view" / name)}
        assert not found & {"asyncio", "socket", "time", "threading", "select", "mavsdk"}, found


@pytest.mark.parametrize("text, expected", [("8080", ("127.0.0.1", 8080)), ("0.0.0.0:80", ("0.0.0.0", 80)),
                                            ("[::1]:9000", ("::1", 9000)), ("localhost:0", ("localhost", 0))])
def test_view_addresses(text, expected):
    assert view.parse_address(text) == expected


@pytest.mark.parametrize("text", ["abc", "127.0.0.1:", "70000", ":80"])
def test_a_bad_view_address_is_one_line_and_exit_2(text, capsys):
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "--no-log", "--view", text]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--view" in err and "[HOST:]PORT" in err and "Traceback" not in err
    assert main(["replay", str(LOG), "--view", text]) == 2
    assert "--view" in capsys.readouterr().err


def test_a_view_port_in_use_is_one_line_and_exit_2_before_anything_flies(capsys):
    import socket

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        assert main(["fly", str(MISSIONS / "paper-fig6.json"), "--no-log", "--view", str(port)]) == 2
        out, err = capsys.readouterr()
        assert f"--view 127.0.0.1:{port}: cannot listen" in err and err.count("\n") == 1
        assert "built-in sim" not in out  # nothing started
        assert main(["replay", str(LOG), "--view", str(port)]) == 2


# -- the server over loopback ---------------------------------------------------------------------

async def http_get(port, path, method="GET"):
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"{method} {path} HTTP/1.1\r\nHost: x\r\n\r\n".encode())
    await writer.drain()
    data = await asyncio.wait_for(reader.read(), 10)
    writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    return head.decode(), body


class SseReader:
    """A browser's EventSource, as far as the tests need it: every `data:` line of /events, parsed."""

    def __init__(self, port, read=True):
        self.port, self.read, self.frames = port, read, []
        self.task = None

    async def open(self):
        import socket

        sock = socket.socket()
        if not self.read:  # a browser that does not keep up: little room in its socket either
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.connect(("127.0.0.1", self.port))
        self.reader, self.writer = await asyncio.open_connection(sock=sock, limit=2 ** 24)
        self.writer.write(b"GET /events HTTP/1.1\r\nHost: x\r\nAccept: text/event-stream\r\n\r\n")
        await self.writer.drain()
        self.head = (await self.reader.readuntil(b"\r\n\r\n")).decode()
        if self.read:
            self.task = asyncio.create_task(self.read_all())
        return self

    async def read_all(self):
        while line := await self.reader.readline():
            if line.startswith(b"data: "):
                self.frames.append(json.loads(line[6:]))
                if self.frames[-1]["type"] == "end":
                    return

    def close(self):
        self.writer.close()


async def test_the_page_is_served_and_other_requests_are_refused():
    mission = load_mission(MISSIONS / "paper-fig6.json")
    server = view.ViewServer(Feed(mission, truth=True))
    url = await server.start()
    assert url == f"http://127.0.0.1:{server.port}/"
    try:
        head, body = await http_get(server.port, "/")
        assert head.startswith("HTTP/1.1 200") and "text/html" in head and f"Content-Length: {len(body)}" in head
        assert b"EventSource(\"/events\")" in body and b"<canvas" in body
        assert not re.search(rb"<script[^>]+src=|<link[^>]+href=\"?https?:", body)  # nothing from the internet
        assert (await http_get(server.port, "/nothing"))[0].startswith("HTTP/1.1 404")
        assert (await http_get(server.port, "/", "POST"))[0].startswith("HTTP/1.1 405")
        head, body = await http_get(server.port, "/state")
        doc = json.loads(body)
        assert doc["map"]["mission"] == "paper-fig6" and doc["state"] is None and doc["frames"] == 0
    finally:
        await server.close()


async def raw_request(port, data: bytes) -> bytes:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(data)
    await writer.drain()
    try:
        return await reader.read()
    finally:
        writer.close()


async def test_a_malformed_request_an_oversized_head_and_a_connection_flood_are_refused():
    """What faces the network is bounded: a broken request line is a 400, an oversized head is dropped, and past
    MAX_CONNECTIONS open sockets the next is answered 503 while the page still serves once they close."""
    server = view.ViewServer(Feed(load_mission(MISSIONS / "paper-fig6.json"), truth=True))
    await server.start()
    idle = []
    try:
        assert (await raw_request(server.port, b"GARBAGE\r\n\r\n")).startswith(b"HTTP/1.1 400")
        assert (await raw_request(server.port, b"GET nohost HTTP/1.1\r\n\r\n")).startswith(b"HTTP/1.1 400")
        assert (await raw_request(server.port, b"GET / HTTP/1.1\r\nX: " + b"a" * 20000 + b"\r\n\r\n")) == b""
        for _ in range(view.MAX_CONNECTIONS):
            idle.append(await asyncio.open_connection("127.0.0.1", server.port))
        for _ in range(500):  # the server accepts them on its own loop turns
            if len(server._writers) == view.MAX_CONNECTIONS:
                break
            await asyncio.sleep(0.01)
        assert len(server._writers) == view.MAX_CONNECTIONS
        assert (await raw_request(server.port, b"GET / HTTP/1.1\r\n\r\n")).startswith(b"HTTP/1.1 503")
        for _, writer in idle:
            writer.close()
        idle = []
        for _ in range(100):  # the server notices the closed sockets on its own loop turns
            await asyncio.sleep(0.01)
            if len(server._writers) == 0:
                break
        assert (await http_get(server.port, "/"))[0].startswith("HTTP/1.1 200")
    finally:
        for _, writer in idle:
            writer.close()
        await server.close()


async def test_a_browser_that_does_not_read_never_holds_up_the_others_and_catches_up_in_one_frame():
    mission = load_mission(MISSIONS / "paper-fig6.json")
    feed = Feed(mission, truth=True)
    server = view.ViewServer(feed)
    await server.start()
    _, frames = fly_ideal(mission, feed)  # the frames of a whole flight, published as fast as they come
    frames = [{**f, "pad": "x" * 20000} for f in frames]  # 6 MB: more than any socket buffer holds
    fast = await SseReader(server.port).open()
    slow = await SseReader(server.port, read=False).open()
    assert "text/event-stream" in fast.head
    await asyncio.sleep(0.05)
    for f in frames:
        server.publish(f)
        assert all(c.queue.qsize() <= view.CLIENT_QUEUE for c in server._clients)
        await asyncio.sleep(0)  # the loop turns as a flight's would
    finish = asyncio.create_task(server.finish(None, "reached"))
    await asyncio.wait_for(fast.task, 10)
    assert fast.frames[0]["type"] == "map" and fast.frames[-1] == {"type": "end", "t": 0.0, "phase": "",
                                                                   "verdict": "reached"}
    assert cells(fast.frames, "hits") == cells(frames, "hits")
    assert server.dropped > 0  # the slow one lagged: its frames were dropped, not queued without bound
    # the slow one reads at last: the map, then a catch-up frame with all it missed, then the end
    slow.task = asyncio.create_task(slow.read_all())
    await asyncio.wait_for(slow.task, 10)
    await finish
    kinds = [f["type"] for f in slow.frames]
    assert kinds[0] == "map" and kinds[-1] == "end" and len(slow.frames) < len(frames)
    assert any(f.get("full") for f in slow.frames)
    assert cells(slow.frames, "hits") == cells(frames, "hits")
    assert scanned_cells(slow.frames) == scanned_cells(frames)
    fast.close()
    slow.close()


async def test_a_view_that_fails_stops_with_one_line_and_never_raises_into_the_flight(capsys):
    server = view.ViewServer(Feed(load_mission(MISSIONS / "paper-fig6.json"), truth=True))
    await server.start()
    try:
        server.observe(SimpleNamespace(phase=None))  # not a flight machine: the feed cannot read it
        err = capsys.readouterr().err
        assert err.startswith("companion: live view stopped: ") and err.count("\n") == 1
        assert server.ended
        server.observe(SimpleNamespace(phase=None))  # stopped: not tried again
        assert capsys.readouterr().err == ""
    finally:
        await server.close()


@pytest.mark.flight
async def test_a_loopback_flight_streams_the_map_then_live_frames_to_two_browsers(tmp_path):
    from dataclasses import replace

    from companion.commands.builtin import fly_builtin
    from companion.flight.shell import FlyOptions
    from companion.flight.vocabulary import MachineOptions

    mission = load_mission(MISSIONS / "paper-fig6.json")
    server = view.ViewServer(Feed(mission, truth=True, source="fly"))
    options = FlyOptions(url="", machine=MachineOptions(where="the built-in sim"), echo=False)
    readers = []
    flights = []

    async def fly(observer):
        # two browsers, one from the start and one that joins in flight
        readers.append(await SseReader(server.port).open())
        flight = asyncio.create_task(fly_builtin(mission, replace(options, observer=observer), "px4", math.inf,
                                                 quiet=True, arm_delay_s=1.0))
        while not any(f.get("phase") == "flying" for f in readers[0].frames):
            await asyncio.sleep(0.05)
        head, body = await http_get(server.port, "/")  # the page, while it flies
        assert head.startswith("HTTP/1.1 200") and b"<canvas" in body
        readers.append(await SseReader(server.port).open())
        flights.append(await flight)
        return flights[0]

    def verdict(flight):
        return flight.machine, "reached" if flight.report.reached else flight.report.ending

    flight = await asyncio.wait_for(view.serve_during(server, fly, verdict, quiet=True), 300)
    assert flight.report.reached and flight.report.exit_code == 0
    for reader in readers:
        await asyncio.wait_for(reader.task, 10)
        reader.close()
    first, late = readers
    assert first.frames[0]["type"] == "map" and first.frames[0]["mission"] == "paper-fig6"
    states = [f for f in first.frames if f["type"] == "state"]
    assert first.frames[-1] == {"type": "end", "t": states[-1]["t"], "phase": "finished", "verdict": "reached"}
    times = [f["t"] for f in states]
    assert times == sorted(times) and len(states) >= 5
    flying = [f for f in states if f["phase"] == "flying"]
    assert len({(f["vehicle"]["x"], f["vehicle"]["y"]) for f in flying}) >= 3  # it moves, live
    assert any(f["path"] for f in flying) and any(f["setpoint"] for f in flying)
    assert max(f["scan"]["count"] for f in states) == flight.machine.planner.stats.cells_expanded > 0
    memory = set(np.flatnonzero(flight.machine.planner.memory.hits.occupied))
    assert cells(first.frames, "hits") == memory  # the whole obstacle memory reached the page
    assert late.frames[0]["type"] == "map" and late.frames[1]["full"] and cells(late.frames, "hits") == memory
    assert [e[1] for f in first.frames if f["type"] == "state" for e in f["events"]] == [
        text for _, text in flight.machine.record.events]


@pytest.mark.flight
async def test_a_live_view_without_plot_is_sent_every_cell_a_star_expanded():
    """Issue 22, item 3: the view draws the A* scan in every mode, not only when --plot also keeps it."""
    from companion.commands.builtin import fly_builtin
    from companion.flight.shell import FlyOptions
    from companion.flight.vocabulary import MachineOptions
    from companion.view.feed import view_of

    mission = load_mission(MISSIONS / "paper-fig6.json")
    feed, frames = Feed(mission, truth=True, source="fly"), []
    picture = Picture(feed.grid_shape)

    def observe(machine):  # what ViewServer.observe does, without the socket and the 10 Hz pacing
        frames.append(feed.step(view_of(machine)))
        picture.apply(frames[-1])

    options = FlyOptions(url="", machine=MachineOptions(where="the built-in sim"), echo=False, observer=observe)
    flight = await asyncio.wait_for(fly_builtin(mission, options, "px4", math.inf, quiet=True, arm_delay_s=1.0), 300)
    assert flight.report.reached and options.plot is None
    stats = flight.machine.planner.stats
    assert stats.astar_runs > 0 and frames[-1]["scan"]["count"] == stats.cells_expanded > 0
    assert stats.scanned is not None, "the planner kept no scan: the page draws no A* cells"
    expanded = set(np.flatnonzero(stats.scanned))
    assert scanned_cells(frames) == expanded  # every cell A* expanded reached the page ...
    assert set(picture.frame()["scan"]["new"]) == expanded  # ... and a browser that joins late (and /state)


def companion(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "companion", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def view_url(proc):
    line = proc.stderr.readline()  # replay says where it serves on stderr, as it does for --out
    m = re.match(r"live view: (http://127\.0\.0\.1:\d+/)", line)
    assert m, line + proc.stderr.read()
    return m.group(1)


def test_replay_view_streams_the_logged_flight_and_then_prints_the_summary():
    proc = companion("replay", str(LOG), "--view", "0", "--speedup", "20", "--json")
    try:
        url = view_url(proc)
        port = int(url.rsplit(":", 1)[1].strip("/"))

        async def watch():
            reader = await SseReader(port).open()
            await asyncio.wait_for(reader.task, 60)
            reader.close()
            return reader.frames

        frames = asyncio.run(watch())
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out)  # stdout is the summary's alone
    assert summary["usable"] and summary["ending"]["phase"] == "finished" and not summary["report_differences"]
    assert frames[0]["type"] == "map" and frames[0]["source"].startswith("replay of paper-fig6-px4.tlog at 20x")
    assert frames[-1]["type"] == "end" and frames[-1]["phase"] == "finished"
    states = [f for f in frames if f["type"] == "state"]
    assert any(f["phase"] == "flying" for f in states)
    # the whole flight, to its ending (the log runs on a little while the shell closes the link)
    assert states[-1]["t"] == pytest.approx(summary["phases"][-1]["t_s"], abs=0.1)
    # paced by the flight's vehicle time: 64 s at 20x is about 32 frames at 10 Hz, not a burst
    assert len(states) >= 15
    assert len(cells(frames, "hits")) > 50 and states[-1]["scan"]["count"] > 0


def test_ctrl_c_during_a_replay_view_exits_130_without_a_traceback():
    import signal

    proc = companion("replay", str(LOG), "--view", "0")  # at 1x: a minute, unless interrupted
    try:
        view_url(proc)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err
    assert "ending:" not in out  # no summary of a replay that did not run to its end


# -- the page in a real browser -------------------------------------------------------------------

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (apt-get install chromium)")
def test_chromium_draws_the_replayed_flight(tmp_path):
    # a browser's first start on a machine (fonts, profile) took over two minutes once here, right after it
    # was installed: start it once on a blank page first, so the timed part below measures the page
    subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path / 'warm'}",
                    "--dump-dom", "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
    proc = companion("replay", str(LOG), "--view", "0", "--speed", "3")  # 30 s of flight in 10 s: room for a slow start
    try:
        url = view_url(proc) + "?until=30"  # the page stops following at 30 s of vehicle time: a still of it

        def chromium(*args, profile):
            # --virtual-time-budget: the page's timers run on once the stream is closed (by ?until)
            return subprocess.Popen([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                                     f"--user-data-dir={tmp_path / profile}", "--window-size=1200,800",
                                     "--virtual-time-budget=2000", *args, url],
                                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)

        shot = tmp_path / "view.png"
        browsers = [chromium("--dump-dom", profile="a"), chromium(f"--screenshot={shot}", profile="b")]
        dom = browsers[0].communicate(timeout=120)[0]
        browsers[1].communicate(timeout=120)
    finally:
        proc.kill()
    body = re.search(r"<body([^>]*)>", dom)
    assert body, dom[:500]
    attrs = dict(re.findall(r'data-(\w+)="([^"]*)"', body.group(1)))
    assert int(attrs["frames"]) >= 2 and attrs["phase"] == "flying" and attrs["ended"] == "still"
    assert int(attrs["hits"]) > 0 and int(attrs["scan"]) > 0  # the box was sensed and A* ran by 30 s
    title = re.search(r"<title>([^<]*)</title>", dom).group(1)
    assert title.startswith("paper-fig6 · flying · ")
    assert re.search(r'id="t">3\d\.\d s<', dom)
    # the screenshot shows the drawing: the sensed cells' red and the scan's blue are on the canvas
    from matplotlib import image

    pixels = (image.imread(shot)[..., :3] * 255).round().astype(int)
    assert pixels.shape[:2] == (800, 1200)
    red = np.all(np.abs(pixels - [200, 30, 40]) <= 8, axis=-1).sum()
    assert red > 50
    blue = (pixels[..., 2] > pixels[..., 0] + 40) & (pixels[..., 2] > 200)
    assert blue.sum() > 200


def test_the_live_view_draws_a_moving_obstacle_where_it_is_at_each_frames_time():
    mission = load_mission(MISSIONS / "moving-crossing.json")
    feed = Feed(mission, truth=True)
    motion = mission.world.obstacles[0].motion  # back and forth on x = 30 m, y = -half .. half
    half, speed = motion.path[1][1], motion.speed
    (item,) = feed.map_frame()["obstacles"]
    assert item["moving"] and item["center"] == [30.0, -half] and item["way"] == [[30.0, -half], [30.0, half]]
    planner = Planner(mission, max_advances=1)
    out = planner.step(0.1, mission.start, 0.0, None)
    turn = 2 * half / speed  # when it turns at the east end
    for t, dy in ((0.0, 0.0), (turn / 2, half), (turn, 2 * half), (turn * 1.5, half)):  # from where the map drew it
        frame = feed.step(view_of_planner(t, planner, out, mission.start))
        assert frame["moving"] == [[0.0, dy]], t
    assert "moving" not in Feed(mission, truth=False).map_frame()["obstacles"]  # never known: not drawn
    fig6 = load_mission(MISSIONS / "paper-fig6.json")
    still = Planner(fig6, max_advances=1)
    assert "moving" not in Feed(fig6, truth=True).step(
        view_of_planner(0.1, still, still.step(0.1, fig6.start, 0.0, None), fig6.start))


def test_the_view_reads_a_thinned_record_by_time_and_count_not_by_position():
    """The flight record is bounded (a track of TRACK_KEPT samples whose stride doubles, events whose middle goes):
    after ~18 minutes it thinned and a view reading it by index drew nothing more. Here the record thins within a
    second of flight: every new point and every new event still reaches the page, in order, once."""
    mission = load_mission(MISSIONS / "paper-fig6.json")
    planner = Planner(mission, max_advances=1)
    pos = tuple(map(float, mission.start))
    s = mission.sensor
    out = planner.step(0.0, pos, 0.0, geometry.cast_scan(mission.shapes(), pos, 0.0, s.sectors, s.range, s.min_range))
    track, events = Thinned(8), Capped(8)
    flown, said = [], []
    feed, picture = Feed(mission, truth=True), Picture(Feed(mission, truth=True).grid_shape)
    sent_track, sent_events = [], []
    for n in range(600):
        t, p = n * 0.1, (pos[0] + 0.3 * n, pos[1])  # 0.3 m a step: every point beyond TRACK_STEP_M
        track.append((t, *p))
        flown.append([round(p[0], 2), round(p[1], 2)])
        for k in range(n % 3):  # none, one or two events a frame
            events.append((t, f"event {n}.{k}"))
            said.append([round(t, 2), f"event {n}.{k}"])
        frame = feed.step(view_of_planner(t, planner, out, p, track=track, events=events))
        picture.apply(frame)
        sent_track += frame["track"]
        sent_events += frame["events"]
        assert frame["track"] == [flown[-1]]  # the newest point, at once
    assert track.thinned > 500 and events.dropped > 500  # the record did thin
    assert sent_track == flown and sent_events == said
    assert picture.frame()["events"] == said[-60:]


def test_the_live_view_shows_a_guarded_flights_legs_current_item_watched_path_and_each_takeover():
    from companion.flight.vocabulary import Phase
    from companion.view.feed import view_of
    from tests.test_guard import box_mission, positioned, watching

    v = watching(box_mission())  # the box across the only leg, to (80, 0); found flying its mission, 10 m up
    v.armed, v.mode, v.local = True, v.mission_mode, [0.0, 0.0, -10.0]
    positioned(v)
    v.step()
    feed, picture = Feed(v.m, truth=True), Picture(Feed(v.m, truth=True).grid_shape)
    g = feed.step(view_of(v.machine))["guard"]
    assert g["items"] == [[0, 80.0, 0.0]] and g["current"] == 0 and g["takeovers"] == [] and g["resume"] is None
    # the path the guard watches: from the vehicle along the leg, its watch distance long
    (x0, y0), (x1, y1) = g["watched"][0], g["watched"][-1]
    assert (x0, y0) == pytest.approx(v.mission_xy(), abs=0.01) and y1 == 0.0
    assert x1 - x0 == pytest.approx(v.machine.guard.watch_m(math.hypot(*v.velocity)), abs=0.05)
    v.fly_until(lambda: v.phase is Phase.AVOIDING)
    frame = feed.step(view_of(v.machine))
    picture.apply(frame)
    (k,) = frame["guard"]["takeovers"]
    assert k["ended"] is None and k["to"] is None and frame["guard"]["resume"] == 0 and frame["guard"]["watched"] == []
    assert k["began"][0] < k["blocked"][0] < 40.0 < k["rejoin"][0] and k["by"].startswith("an obstacle sensed")
    assert picture.frame()["guard"] == frame["guard"]  # a browser that joins now is sent it too
    v.fly_until(lambda: v.phase is Phase.GUARDING)
    frame = feed.step(view_of(v.machine))
    (k,) = frame["guard"]["takeovers"]
    assert k["to"] == 0 and k["ended"][0] > 50.0  # handed back past the box, to the waypoint
    # the autopilot flies again: no planner path, A* plan nor setpoint of the takeover's is drawn as if flown
    assert frame["path"] == [] and frame["plan"] == [] and frame["setpoint"] is None
    mission = load_mission(MISSIONS / "paper-fig6.json")  # an offboard flight has no guard block
    planner = Planner(mission, max_advances=1)
    out = planner.step(0.1, mission.start, 0.0, None)
    assert "guard" not in Feed(mission, truth=True).step(view_of_planner(0.1, planner, out, mission.start))


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (apt-get install chromium)")
def test_chromium_draws_a_guarded_flight_its_legs_current_item_and_takeover(tmp_path):
    subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path / 'warm'}",
                    "--dump-dom", "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
    # the wall is met ~15 s in (vehicle time), the takeover lasts ~40 s: a still at 25 s is in it
    proc = companion("fly", str(MISSIONS / "long-wall.json"), "--guard", "--view", "0", "--speedup", "2", "--no-log",
                     cwd=tmp_path)
    try:
        line = proc.stdout.readline()  # fly says where it serves on stdout, before the sim's line
        m = re.match(r"live view: (http://127\.0\.0\.1:\d+/)", line)
        assert m, line + proc.stderr.read()
        url = m.group(1) + "?until=25"
        shot = tmp_path / "guard.png"
        browsers = [subprocess.Popen([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                                      f"--user-data-dir={tmp_path / profile}", "--window-size=1200,800",
                                      "--virtual-time-budget=3000", *args, url],
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
                    for profile, args in (("a", ["--dump-dom"]), ("b", [f"--screenshot={shot}"]))]
        dom = browsers[0].communicate(timeout=300)[0]
        browsers[1].communicate(timeout=300)
    finally:
        proc.kill()
    attrs = dict(re.findall(r'data-(\w+)="([^"]*)"', re.search(r"<body([^>]*)>", dom).group(1)))
    assert attrs["ended"] == "still" and attrs["phase"] == "avoiding" and attrs["takeovers"] == "1"
    assert re.search(r'id="item">#1 \(items #0 to #2\), resumes at #1', dom)
    assert re.search(r'id="takes">1: under the companion since \d+\.\d s \(an obstacle sensed at', dom)
    # the picture: the current item's orange ring (more orange than the setpoint's cross alone) and the takeover's
    # red marker and label (a colour nothing else on the page has); the legs share the waypoints' blue
    from matplotlib import image

    pixels = (image.imread(shot)[..., :3] * 255).round().astype(int)
    for rgb, at_least in (([0xe6, 0x7e, 0x00], 150), ([0xc0, 0x39, 0x2b], 30)):
        assert np.all(np.abs(pixels - rgb) <= 10, axis=-1).sum() >= at_least, rgb
