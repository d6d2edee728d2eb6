"""The mission held by the sim (sim/mission_store.py through sim/autopilot.py), both flavours: wired into the
autopilot's messages and clock, then over loopback UDP with pymavlink's own mission client (mavwp, driven by
hand as MAVProxy's wp module drives it) and with `companion mission upload` / `download`."""

from __future__ import annotations

import asyncio
import json
import math
import os

import pytest

os.environ["MAVLINK20"] = "1"  # mavwp builds MAVLink 2 MISSION_ITEMs (with mission_type)
from pymavlink import mavutil, mavwp  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from companion.commands.cli import main  # noqa: E402
from companion.sim.autopilot import Autopilot  # noqa: E402
from companion.sim.shell import SimShell  # noqa: E402
from companion.world import load  # noqa: E402
from companion.world.load import load_mission  # noqa: E402
from companion.world.mission import parse_mission  # noqa: E402
from tests.conftest import MISSIONS, free_port  # noqa: E402

GCS = (255, 190)
FIELD_HOME = (47.397742, 8.545594, 488.0)  # missions/qgc-field.*'s home: the sim is placed there
FLAVOURS = ["px4", "ardupilot"]


def world():
    return parse_mission({"name": "field", "start": [0, 0], "waypoints": [[50, 0]], "altitude": 10.0,
                          "world": {"bounds": [[-100, -100], [100, 100]]}})


def src(msg, ids=GCS):
    msg._header = M.MAVLink_header(msg.id, srcSystem=ids[0], srcComponent=ids[1])
    return msg


@pytest.mark.parametrize(("flavour", "request_type", "retry_s"), [("px4", "MISSION_REQUEST", 0.25),
                                                                   ("ardupilot", "MISSION_REQUEST", 1.0)])
def test_the_autopilot_routes_the_protocol_and_its_clock_re_requests(flavour, request_type, retry_s) -> None:
    ap = Autopilot(world(), flavour)
    ap.step(1.0)
    out = ap.handle(src(M.MAVLink_mission_count_message(1, 1, 2, 0)))
    assert [m.get_type() for m in out if m.get_type().startswith("MISSION")] == [request_type]  # a fresh link
    again = [m for m in ap.step(1.0 + retry_s + 0.01) if m.get_type() == request_type]
    assert [m.seq for m in again] == [0]
    out = ap.handle(src(M.MAVLink_mission_request_list_message(1, 1, 0)))
    if flavour == "px4":
        assert any("download request ignored" in m.text for m in out if m.get_type() == "STATUSTEXT")
    else:
        assert [(m.get_type(), m.type) for m in out] == [("MISSION_ACK", M.MAV_MISSION_DENIED)]


def test_px4_streams_mission_current_at_1_hz() -> None:
    ap = Autopilot(world(), "px4")
    current = [m for k in range(1, 61) for m in ap.step(k * 0.05) if m.get_type() == "MISSION_CURRENT"]  # as the shell
    assert len(current) == 3 and all(m.total == 65535 and m.mission_state == M.MISSION_STATE_NO_MISSION
                                     for m in current)


def test_ardupilot_streams_mission_current_with_its_extended_status() -> None:
    ap = Autopilot(world(), "ardupilot")
    ap.step(1.0)
    ap.handle(src(M.MAVLink_mission_count_message(1, 1, 3, 0)))
    for seq, (command, frame) in enumerate([(16, 0), (22, 3), (16, 3)]):  # home, a take-off, a waypoint
        out = ap.handle(src(M.MAVLink_mission_item_int_message(1, 1, seq, frame, command, 0, 1, 0, 0, 0, 0,
                                                               473977420, 85455940, 10.0, 0)))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_ACCEPTED]
    ap.handle(src(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_EXTENDED_STATUS, 2, 1)))
    current = [m for k in range(1, 21) for m in ap.step(1.0 + k * 0.05) if m.get_type() == "MISSION_CURRENT"]
    assert len(current) == 3 and all(m.total == 2 for m in current)  # 2 Hz for 1 s; home is not counted


def recv(m, kinds, timeout=10.0):
    msg = m.recv_match(type=kinds, blocking=True, timeout=timeout)
    assert msg is not None, f"no {kinds} within {timeout} s"
    return msg


def mavwp_upload(m, path, home_row: bool = True) -> mavwp.MAVWPLoader:
    """Upload a QGC WPL file to the vehicle on `m` as MAVProxy's `wp load` does, with pymavlink's own mission
    client: each request answered with the item it names, until the vehicle's ACK. Row 0 is home: sent as seq 0
    (ArduPilot's home, which it ignores), or, home_row False, left out (as QGC uploads to PX4)."""
    assert m.wait_heartbeat(timeout=10) is not None
    loader = mavwp.MAVWPLoader(m.target_system, m.target_component)
    loader.load(str(path))
    if not home_row:
        loader.remove(loader.wp(0))
    n = loader.count()
    m.waypoint_clear_all_send()
    assert recv(m, "MISSION_ACK").type == M.MAV_MISSION_ACCEPTED
    m.waypoint_count_send(n)
    while True:  # MAVProxy's wp module: answer each request with the item it names, until the ACK
        msg = recv(m, ["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"])
        if msg.get_type() == "MISSION_ACK":
            assert msg.type == M.MAV_MISSION_ACCEPTED
            return loader
        m.mav.send(loader.wp(msg.seq))


async def with_sim(flavour: str, side, home=FIELD_HOME, **core):
    port = free_port()
    sim = await SimShell.start(world(), flavour, out=[f"udpout:127.0.0.1:{port}"], speedup=1.0, home=home, **core)
    try:
        return await asyncio.to_thread(side, port, sim)
    finally:
        await sim.stop()


@pytest.mark.flight
@pytest.mark.parametrize("flavour", FLAVOURS)
async def test_pymavlink_mavwp_uploads_a_mission_and_downloads_it_back_item_for_item(flavour: str) -> None:
    def side(port: int, sim: SimShell) -> None:
        m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                       dialect="ardupilotmega")
        loader = mavwp_upload(m, MISSIONS / "qgc-field.waypoints")
        n = loader.count()
        m.waypoint_request_list_send()  # and `wp list`
        count = recv(m, "MISSION_COUNT").count
        assert count == n
        back = []
        for seq in range(count):
            m.waypoint_request_send(seq)
            back.append(recv(m, "MISSION_ITEM"))
            assert back[-1].seq == seq
        m.mav.mission_ack_send(m.target_system, m.target_component, M.MAV_MISSION_ACCEPTED)
        for want, got in zip(loader.wpoints, back, strict=True):
            assert (got.frame, got.command) == (want.frame, want.command)
            assert (got.param1, got.param2, got.param3, got.param4) == (want.param1, want.param2, want.param3,
                                                                        want.param4)
            # MISSION_ITEM's lat/lon are float32 both ways: 47.397742 is 47.3977432 on the wire (~0.4 m), which is
            # why MISSION_ITEM_INT exists; what came back is what went, to that float's resolution
            assert got.x == pytest.approx(want.x, abs=4e-6) and got.y == pytest.approx(want.y, abs=4e-6)
            assert got.z == pytest.approx(want.z)
        if flavour == "ardupilot":  # seq 0 was its own home all along (the row 0 uploaded is ignored)
            assert len(sim.autopilot.missions.lists[0]) == n - 1
        m.close()

    await with_sim(flavour, side)


def plan_items(path):
    return json.loads(path.read_text())["mission"]["items"]


@pytest.mark.flight
@pytest.mark.parametrize("flavour", FLAVOURS)
async def test_companion_mission_upload_and_download_round_trip_the_qgc_field_plan(flavour: str, tmp_path,
                                                                                   capsys) -> None:
    source = MISSIONS / "qgc-field.plan"

    def side(port: int, sim: SimShell) -> None:
        url = ["--connect", f"udpin://127.0.0.1:{port}"]
        assert main(["mission", "upload", str(source), *url]) == 0
        for name in ("back.plan", "back.waypoints", "back.json"):
            assert main(["mission", "download", str(tmp_path / name), *url]) == 0

    await with_sim(flavour, side)
    out = capsys.readouterr().out
    assert f"uploaded to system 1 ({'PX4' if flavour == 'px4' else 'ArduPilot'}): mission" in out
    sent, back = json.loads(source.read_text()), json.loads((tmp_path / "back.plan").read_text())
    assert back["mission"]["plannedHomePosition"] == sent["mission"]["plannedHomePosition"]
    assert len(back["mission"]["items"]) == len(sent["mission"]["items"])
    for want, got in zip(sent["mission"]["items"], back["mission"]["items"], strict=True):
        assert (got["command"], got["frame"]) == (want["command"], want["frame"])
        for k, (w, g) in enumerate(zip(want["params"], got["params"], strict=True)):
            if w is None and k == 3 and flavour == "ardupilot":
                assert g == 0.0  # ArduPilot stores no NaN: a null yaw comes back 0
            elif w is None:
                assert g is None
            else:
                assert g == pytest.approx(w, abs=1e-7)  # MISSION_ITEM_INT holds 1e-7 degrees
    fences = (sent["geoFence"], back["geoFence"])
    assert [c["inclusion"] for c in fences[1]["circles"]] == [c["inclusion"] for c in fences[0]["circles"]]
    for w, g in zip(fences[0]["polygons"] + fences[0]["circles"], fences[1]["polygons"] + fences[1]["circles"],
                    strict=True):
        assert _close(g, w), (g, w)
    assert (tmp_path / "back.waypoints").read_text().startswith("QGC WPL 110\n0\t1\t0\t16\t")
    flown = load_mission(tmp_path / "back.json")  # ours: the companion can fly what came back
    assert flown.altitude == pytest.approx(load_mission(source).altitude)
    assert len(flown.waypoints) == len(load_mission(source).waypoints)


def _close(got, want) -> bool:
    if isinstance(want, dict):
        return got.keys() == want.keys() and all(_close(got[k], want[k]) for k in want)
    if isinstance(want, list):
        return len(got) == len(want) and all(_close(g, w) for g, w in zip(got, want, strict=True))
    if isinstance(want, float | int) and not isinstance(want, bool):
        return math.isclose(got, want, abs_tol=1e-7)
    return got == want


@pytest.mark.parametrize(("argv", "message"), [
    (["mission", "upload", "missing.plan", "--connect", "udpin://127.0.0.1:9"], "missing.plan: no such file"),
    (["mission", "upload", str(MISSIONS / "qgc-field.plan"), "--connect", "carrier-pigeon://x:1"],
     "--connect: bad MAVLink URL"),
    (["mission", "download", "out.kml", "--connect", "udpin://127.0.0.1:9"], "OUT out.kml: cannot write file type"),
])
def test_bad_input_is_one_line_and_exit_code_2(argv, message, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("companion: error: ") and message in err and err.count("\n") == 1


def test_a_silent_link_is_exit_code_1_naming_what_was_awaited(capsys) -> None:
    port = free_port()
    code = main(["mission", "download", "out.plan", "--connect", f"udpin://127.0.0.1:{port}",
                 "--connect-timeout", "0.3"])
    assert code == 1
    assert capsys.readouterr().err == (f"companion: error: no autopilot heartbeat on udpin://127.0.0.1:{port} "
                                       "within 0.3 s\n")


@pytest.mark.flight
async def test_a_lossy_link_costs_retries_not_the_transfer(tmp_path, capsys) -> None:
    """PX4 recovers every loss of the protocol (its 250 ms re-request, its re-ACK of a repeated last item) and
    our client the rest (MISSION_COUNT, MISSION_REQUEST_LIST and each request again): 5 % of the frames up and
    10 % down lost, and the plan still comes back whole."""
    from companion.sim.faults import FaultPlan
    from companion.world.mission import Faults, LinkFaults

    lossy = FaultPlan(Faults(seed=5, uplink=LinkFaults(loss=0.05), downlink=LinkFaults(loss=0.1)))

    def side(port: int, sim: SimShell) -> None:
        url = ["--connect", f"udpin://127.0.0.1:{port}", "--timeout", "0.3"]
        assert main(["mission", "upload", str(MISSIONS / "qgc-field.plan"), *url]) == 0
        assert main(["mission", "download", str(tmp_path / "back.plan"), *url]) == 0
        faults = sim.stats()["faults"]
        assert faults["uplink"]["lost"] > 0 and faults["downlink"]["lost"] > 0  # frames were lost on the way

    await with_sim("px4", side, faults=lossy)
    assert [it["command"] for it in plan_items(tmp_path / "back.plan")] == [
        it["command"] for it in plan_items(MISSIONS / "qgc-field.plan")]


async def test_a_vehicle_that_only_listens_answers_once_it_hears_our_heartbeat(tmp_path) -> None:
    port = free_port()
    sim = await SimShell.start(world(), "ardupilot", out=[f"udpin:127.0.0.1:{port}"], speedup=1.0)
    try:
        code = await asyncio.to_thread(main, ["mission", "download", str(tmp_path / "v.waypoints"), "--connect",
                                              f"udpout://127.0.0.1:{port}", "--connect-timeout", "5"])
    finally:
        await sim.stop()
    assert code == 0
    assert (tmp_path / "v.waypoints").read_text().count("\n") == 2  # the header and home: an empty mission


@pytest.mark.flight
async def test_a_mission_of_ours_goes_up_about_a_home_and_comes_back_as_ours(tmp_path) -> None:
    source, origin = MISSIONS / "open-leg.json", "47.397742,8.545594,488"
    start = load.vehicle_lists(source, (47.397742, 8.545594, 488.0)).home  # the vehicle stands at the start

    def side(port: int, sim: SimShell) -> None:
        url = ["--connect", f"udpin://127.0.0.1:{port}"]
        assert main(["mission", "upload", str(source), "--home", origin, *url]) == 0
        assert main(["mission", "download", str(tmp_path / "back.json"), *url]) == 0

    await with_sim("px4", side, home=start)
    sent, back = load_mission(source), load_mission(tmp_path / "back.json")
    assert back.altitude == pytest.approx(sent.altitude)
    # the route about the same home: the waypoints where they were, to MISSION_ITEM_INT's 1e-7 degree (~1 cm)
    for (x0, y0), (x1, y1) in zip(sent.waypoints, back.waypoints, strict=True):
        assert math.hypot(x1 - x0 - back.start[0] + sent.start[0], y1 - y0 - back.start[1] + sent.start[1]) < 0.05


@pytest.mark.flight
async def test_a_signed_link_transfers_with_the_key(tmp_path) -> None:
    key = bytes(range(32))
    (tmp_path / "key").write_text(key.hex())

    def side(port: int, sim: SimShell) -> None:
        url = ["--connect", f"udpin://127.0.0.1:{port}", "--signing-key", str(tmp_path / "key")]
        assert main(["mission", "upload", str(MISSIONS / "qgc-field.waypoints"), *url]) == 0
        assert main(["mission", "download", str(tmp_path / "back.waypoints"), *url]) == 0

    await with_sim("ardupilot", side, signing_key=key)
    def rows(path):
        return [[float(f) for f in line.split()] for line in path.read_text().splitlines()[2:]]  # after home

    back, sent = rows(tmp_path / "back.waypoints"), rows(MISSIONS / "qgc-field.waypoints")
    assert len(back) == len(sent) == 6
    for got, want in zip(back, sent, strict=True):
        assert got[:8] == want[:8] and got[8:11] == pytest.approx(want[8:11], abs=1e-7)
