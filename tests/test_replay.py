"""`companion replay`: summary, --check as a regression test, --out pacing, damaged logs, mavlogdump.

Everything but the one `flight` test runs on the recorded flights in tests/data (PX4 paper-fig6 and
ArduPilot concave-trap, both flown by the real `companion fly` at 10x), so no flight is needed.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from companion import replay as rp
from companion.cli import main
from companion.mission import load_mission
from companion.tlog import TlogWriter, read_tlog

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
PAPER = DATA / "paper-fig6-px4.tlog"
TRAP = DATA / "concave-trap-ardupilot.tlog"
SHIPPED = [PAPER, TRAP]
REPORT_EXACT = ("waypoints_reached", "path_length_m", "min_clearance_m", "flight_time_s", "astar_runs",
                "cells_expanded", "mode_switches")


def replay_json(capsys, *args: str) -> tuple[int, dict]:
    capsys.readouterr()
    code = main(["replay", *map(str, args), "--json"])
    return code, json.loads(capsys.readouterr().out)


def copy_log(src: Path, dst_dir: Path, name: str | None = None, sidecar: bool = True) -> Path:
    dst = dst_dir / (name or src.name)
    shutil.copy(src, dst)
    if sidecar:
        shutil.copy(src.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def record_offsets(path: Path) -> list[int]:
    """Byte offset of every record (the file is clean: records follow each other)."""
    offsets, at = [], 0
    for rec in read_tlog(path):
        offsets.append(at)
        at += 8 + len(rec.frame)
    return offsets


def assert_reproduces(summary: dict, report: dict) -> None:
    """The replay's figures are the flight report's: exactly, except the two that depend on send timing."""
    flight, sp = summary["flight"], summary["setpoints"]
    for key in REPORT_EXACT:
        assert flight[key] == pytest.approx(report[key], abs=1e-3), key
    assert len(flight["holds"]) == report["holds"]
    # Which sends count as "in flight" depends on when the flight's thread changed phase: +-1 setpoint
    assert sp["rate_hz"] == pytest.approx(report["setpoint_rate_hz"], rel=0.03)
    assert sp["max_gap_s"] >= report["max_setpoint_gap_s"] - 1e-4


# ---------------------------------------------------------------------------------- the shipped logs


@pytest.mark.parametrize("log", SHIPPED, ids=lambda p: p.stem)
def test_check_passes_on_the_shipped_flights(log: Path, capsys) -> None:
    assert main(["replay", str(log), "--check"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"PASS {log}") and "within 1 mm" in out
    code, doc = replay_json(capsys, log, "--check")
    assert code == 0 and doc["check"]["ok"] and doc["check"]["checked"] > 1000
    assert doc["check"]["checked"] == doc["setpoints"]["sent"]  # every setpoint the companion sent


@pytest.mark.parametrize("log", SHIPPED, ids=lambda p: p.stem)
def test_summary_reproduces_the_flight_report(log: Path, capsys) -> None:
    code, s = replay_json(capsys, log)
    report = json.loads(log.with_suffix(".json").read_text())["report"]
    assert code == 0 and s["damage"] == [] and s["report_differences"] == {}
    assert_reproduces(s, report)
    assert s["vehicle"]["autopilot"] == {"px4": "PX4", "ardupilot": "ArduPilot"}[report["autopilot"]]
    assert s["mission"] == report["mission"] and s["speedup"] == report["speedup"]
    phases = [p["phase"] for p in s["phases"]]
    for a, b in [("armed", "take-off"), ("take-off", "at altitude"), ("at altitude", "offboard"),
                 ("offboard", "mission end"), ("mission end", "land"), ("land", "disarmed")]:
        assert phases.index(a) <= phases.index(b), (a, b, phases)


def test_summary_counts_what_pymavlink_reads(capsys) -> None:
    """Messages by type and direction agree with pymavlink's own reader of the same file."""
    _, s = replay_json(capsys, PAPER)
    seen: dict[tuple[str, str], int] = {}
    log = mavutil.mavlink_connection(str(PAPER))
    while (m := log.recv_match()) is not None:
        key = ("sent" if m._link == 3 else "received", m.get_type())
        seen[key] = seen.get(key, 0) + 1
    mine = {(d, k): v["count"] for d, kinds in s["messages"].items() for k, v in kinds.items()}
    assert mine == seen
    assert s["messages"]["received"]["LOCAL_POSITION_NED"]["rate_hz"] == pytest.approx(30, rel=0.05)


def test_modes_phases_and_statustexts(capsys) -> None:
    _, px4 = replay_json(capsys, PAPER)
    by = {m["to"]: m["by"] for m in px4["mode_changes"]}
    assert by["OFFBOARD"] == "the companion (component 196, DO_SET_MODE)"
    assert by["TAKEOFF"].startswith("MAVSDK for the companion (component 195, NAV_TAKEOFF")
    assert by["LAND"].startswith("MAVSDK for the companion (component 195, NAV_LAND")
    assert by["LOITER"] == "the vehicle itself, on disarming"
    # PX4 splits long STATUSTEXTs into chunks; they come back whole
    assert "Arming denied: system not ready (estimator settling)" in [t["text"] for t in px4["statustexts"]]
    _, ardu = replay_json(capsys, TRAP)
    assert ardu["vehicle"]["autopilot_id"] == 3
    assert [m["to"] for m in ardu["mode_changes"]] == ["GUIDED", "LAND"]


def test_plain_summary_and_plot(tmp_path: Path, capsys) -> None:
    assert main(["replay", str(PAPER), "--plot", str(tmp_path / "r.png")]) == 0
    out = capsys.readouterr().out
    for text in ("PX4 (autopilot 12)", "mission: paper-fig6", "mode changes:", "by the companion (component 196",
                 "waypoints 1/1", "min clearance", "longest gap", "statustexts:", "every figure reproduced"):
        assert text in out
    assert (tmp_path / "r.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["replay", str(TRAP), "--plot", str(tmp_path / "r.svg")]) == 0
    assert b"<svg" in (tmp_path / "r.svg").read_bytes()[:500]


def test_mavlogdump_reads_the_shipped_logs() -> None:
    tool = Path(sys.executable).parent / "mavlogdump.py"
    for log in SHIPPED:
        done = subprocess.run([sys.executable, str(tool), str(log)], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert len(done.stdout.splitlines()) == sum(1 for _ in read_tlog(log))


# -------------------------------------------------------------------------------- --check regression


def first_repulsion_tag(log: Path, monkeypatch) -> int:
    """The input at which APF's repulsion first pushes (the first moment a repulsion gain can matter).

    Found independently of --check's comparison: by watching the unmodified planner's repulsion term.
    """
    import companion.planner.hybrid as hybrid
    from companion.offboard import OffboardController

    current, found = {"tag": None}, []
    on_position, repulsion = OffboardController._on_position, hybrid.repulsion

    def spy_position(self, msg, t_s):
        current["tag"] = int(msg.time_boot_ms)
        return on_position(self, msg, t_s)

    def spy_repulsion(*args):
        f = repulsion(*args)
        if not found and (f[0] != 0 or f[1] != 0):
            found.append(current["tag"])
        return f

    monkeypatch.setattr(OffboardController, "_on_position", spy_position)
    monkeypatch.setattr(hybrid, "repulsion", spy_repulsion)
    loaded = rp.load_log(log)
    result = rp.analyse(loaded, rp.make_setup(loaded, None, None))
    monkeypatch.undo()
    assert result.divergence is None and found
    return found[0]


def first_difference_tag(log: Path, changed: Path) -> int:
    """Where the two planners, run side by side on the logged inputs, first differ by over the tolerance.

    An independent route to the answer: controller against controller, not the log against one.
    """
    from companion.offboard import OffboardController

    loaded = rp.load_log(log)
    setup = rp.make_setup(loaded, None, None)
    a = OffboardController(setup.mission, stale_after_s=setup.stale_after_s)
    b = OffboardController(load_mission(changed), stale_after_s=setup.stale_after_s)
    for rec in loaded.records:
        if rec.link == 3:
            continue
        t_s = (rec.t_us - setup.t0_us) * 1e-6 * setup.speedup
        sa, sb = a.handle(rec.msg, t_s), b.handle(rec.msg, t_s)
        if sa is not None and max(abs(sa.north_m - sb.north_m), abs(sa.east_m - sb.east_m)) > rp.TOLERANCE_M:
            return sa.tag_ms
    raise AssertionError("the planners never differ")


@pytest.mark.parametrize("gain", [{"repulsion_gain": 80.0}, {"attraction_gain": 3.0}], ids=lambda g: next(iter(g)))
def test_check_fails_where_a_changed_gain_first_matters(gain: dict, tmp_path: Path, capsys, monkeypatch) -> None:
    mission = json.loads(PAPER.with_suffix(".json").read_text())["flight"]["mission"]
    mission["planner"].update(gain)
    changed = tmp_path / "changed.json"
    changed.write_text(json.dumps(mission))
    pushed_tag = first_repulsion_tag(PAPER, monkeypatch)
    expected_tag = first_difference_tag(PAPER, changed)
    code, doc = replay_json(capsys, PAPER, "--check", "--mission", changed)
    assert code == 1 and not doc["check"]["ok"]
    div = doc["check"]["first_divergence"]
    assert div["tag_ms"] == expected_tag and div["input"]["time_boot_ms"] == expected_tag
    # APF steps along the normalised resultant, so neither gain matters before repulsion first pushes; a
    # push at the edge of d_0 is tiny, so the target moves by over 1 mm a few inputs (here < 0.5 s) later
    assert pushed_tag <= div["tag_ms"] < pushed_tag + 500
    assert div["got"]["mode"] == "APF" and not div["after_damage"]
    moved = max(abs(div["got"][k] - div["expected"][k]) for k in ("north_m", "east_m", "down_m"))
    assert moved > rp.TOLERANCE_M
    # the plain text names the moment, the input, what was sent and what the planner computes now
    assert main(["replay", str(PAPER), "--check", "--mission", str(changed)]) == 1
    out = capsys.readouterr().out
    assert out.startswith("FAIL") and f"time_boot_ms {expected_tag}" in out and "expected (sent)" in out


def test_check_a_folder_of_flights(tmp_path: Path, capsys) -> None:
    for log in SHIPPED:
        copy_log(log, tmp_path)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "junk.tlog").write_bytes(b"not a flight log at all" * 10)
    assert main(["replay", str(tmp_path), "--check"]) == 0  # one unusable log among good ones: still usable
    captured = capsys.readouterr()
    assert captured.out.count("PASS") == 2 and "junk.tlog: not a .tlog" in captured.err
    code, doc = replay_json(capsys, PAPER, TRAP, "--check")
    assert code == 0 and [d["check"]["ok"] for d in doc["logs"]] == [True, True]
    changed = tmp_path / "m.json"
    mission = json.loads(PAPER.with_suffix(".json").read_text())["flight"]["mission"]
    mission["planner"]["repulsion_gain"] = 80.0
    changed.write_text(json.dumps(mission))
    assert main(["replay", str(tmp_path / PAPER.name), "--check", "--mission", str(changed)]) == 1


def test_without_a_mission(tmp_path: Path, capsys) -> None:
    log = copy_log(PAPER, tmp_path, sidecar=False)
    code, s = replay_json(capsys, log)
    assert code == 0 and s["mission"] is None and any("no mission" in n for n in s["notes"])
    assert s["speedup"] == 10 and "estimated" in s["speedup_from"]
    ours = sum(1 for r in read_tlog(log) if r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
               and r.msg.get_srcComponent() == 196)
    assert s["vehicle"]["autopilot"] == "PX4" and s["setpoints"]["sent"] == ours > 1000
    assert s["flight"]["path_length_m"] > 100  # in local NED: map-free figures stay
    assert main(["replay", str(log), "--check"]) == 2
    assert "--check needs the mission" in capsys.readouterr().err
    # the mission given by hand is enough, with the speedup read off the vehicle's clock
    assert main(["replay", str(log), "--check", "--mission", str(ROOT / "missions" / "paper-fig6.json")]) == 0


def test_an_earlier_flight_in_the_same_file_is_left_out(tmp_path: Path, capsys) -> None:
    """`companion fly --log X` appends to an existing X: the sidecar's t0 tells this flight's records."""
    log = tmp_path / PAPER.name
    shutil.copy(PAPER.with_suffix(".json"), log.with_suffix(".json"))
    records = list(read_tlog(PAPER))
    with TlogWriter(log) as w:
        for rec in records[:3000]:
            w.write(rec.frame, rec.t_us - 3_600_000_000)  # the same frames an hour earlier
        for rec in records:
            w.write(rec.frame, rec.t_us)
    assert main(["replay", str(log), "--check"]) == 0
    code, s = replay_json(capsys, log)
    assert any("3000 records from before this flight" in n for n in s["notes"])
    assert s["report_differences"] == {}


# ------------------------------------------------------------------------------------------ damage


def test_log_cut_mid_frame(tmp_path: Path, capsys) -> None:
    log = copy_log(PAPER, tmp_path)
    offsets = record_offsets(PAPER)
    cut = offsets[5000] + 20  # inside record 5000: a killed writer
    log.write_bytes(PAPER.read_bytes()[:cut])
    assert main(["replay", str(log), "--check"]) == 0  # what is there still agrees
    out = capsys.readouterr().out
    assert f"at offset {offsets[5000]} (truncated), after record 5000" in out
    code, s = replay_json(capsys, log)
    assert code == 0 and s["records"] == 5000 and "truncated" in s["damage"][0]


def test_garbage_between_records(tmp_path: Path, capsys) -> None:
    log = copy_log(PAPER, tmp_path)
    data, at = PAPER.read_bytes(), record_offsets(PAPER)[4000]
    junk = bytes(range(256)) * 3  # magic bytes and all: the reader must resync past it
    log.write_bytes(data[:at] + junk + data[at:])
    assert main(["replay", str(log), "--check"]) == 0  # no record was lost, so the check still passes
    out = capsys.readouterr().out
    assert f"skipped {len(junk)} bytes at offset {at} (garbage), after record 4000" in out


def test_a_lost_input_is_reported_as_damage(tmp_path: Path, capsys) -> None:
    """Overwrite one position the planner answered in flight: the divergence says the log is damaged."""
    records, offsets = list(read_tlog(PAPER)), record_offsets(PAPER)
    k = next(i for i, r in enumerate(records) if r.msg.get_type() == "LOCAL_POSITION_NED" and i > 4000)
    data = bytearray(PAPER.read_bytes())
    data[offsets[k] + 8 : offsets[k] + 8 + len(records[k].frame)] = b"\x00" * len(records[k].frame)
    log = copy_log(PAPER, tmp_path)
    log.write_bytes(bytes(data))
    code, doc = replay_json(capsys, log, "--check")
    assert code == 1 and doc["check"]["first_divergence"]["after_damage"]
    assert main(["replay", str(log), "--check"]) == 1
    assert "the log is damaged before this point" in capsys.readouterr().out


@pytest.mark.parametrize("content, why", [(b"", "empty file"), (b"hello, this is not a log\n" * 40, "not a .tlog"),
                                          (bytes(range(256)) * 64, "not a .tlog")], ids=["empty", "text", "binary"])
def test_nothing_usable_exits_2(content: bytes, why: str, tmp_path: Path, capsys) -> None:
    log = tmp_path / "x.tlog"
    log.write_bytes(content)
    for extra in ([], ["--check"], ["--json"]):
        assert main(["replay", str(log), *extra]) == 2
        captured = capsys.readouterr()
        assert why in captured.err and "Traceback" not in captured.err


def test_missing_file_folder_and_bad_arguments(tmp_path: Path, capsys) -> None:
    assert main(["replay", str(tmp_path / "none.tlog")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["replay", str(tmp_path)]) == 2
    assert "no .tlog files" in capsys.readouterr().err
    assert main(["replay", str(PAPER), "--out", "tcp:127.0.0.1:5760"]) == 2
    assert main(["replay", str(PAPER), "--out", "udpout:127.0.0.1:14550", "--rate", "0"]) == 2
    assert main(["replay", str(PAPER), str(TRAP), "--plot", str(tmp_path / "p.png")]) == 2
    assert main(["replay", str(PAPER), "--mission", str(tmp_path / "none.json")]) == 2
    assert "Traceback" not in capsys.readouterr().err


# -------------------------------------------------------------------------------------------- --out


def test_out_streams_the_vehicle_frames_in_order_and_at_pace(capsys) -> None:
    """A pymavlink listener gets the vehicle's frames in log order, at their due times: median lateness
    under 50 ms, 95 % under 250 ms.

    Due time = (its log time - the first frame's) / rate after the first frame arrived. The tolerance is
    generous on purpose (a shared machine can stall a process for a moment; a stall delays the frames
    behind it, it does not reorder them), and a steady drift would still show in the span check.
    """
    rate = 5.0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    # the listener only stamps datagrams as they arrive (a plain socket: decoding every frame in the
    # receiving thread would measure the listener's speed, not the sender's pace); pymavlink decodes after
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    listener.bind(("127.0.0.1", port))
    listener.settimeout(0.2)
    arrivals: list[tuple[float, bytes]] = []
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            try:
                data = listener.recv(65536)
            except TimeoutError:
                continue
            arrivals.append((time.perf_counter(), data))

    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    try:
        assert main(["replay", str(PAPER), "--out", f"udpout:127.0.0.1:{port}", "--rate", str(rate)]) == 0
        time.sleep(0.3)
    finally:
        stop.set()
        thread.join(2)
        listener.close()
    assert "streamed" in capsys.readouterr().out
    codec = mavutil.mavlink.MAVLink(None)
    got = []
    for t, data in arrivals:
        for m in codec.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                got.append((t, bytes(m.get_msgbuf())))
    sent = [r for r in read_tlog(PAPER) if r.link != 3]  # only the vehicle's frames go out
    frames = [r.frame for r in sent]
    assert len(got) >= 0.99 * len(frames)  # loopback UDP: nothing should be lost, allow a stray drop
    it = iter(range(len(frames)))
    index = [next(i for i in it if frames[i] == frame) for _, frame in got]  # in order: a subsequence
    t_first = got[0][0] - (sent[index[0]].t_us - sent[0].t_us) * 1e-6 / rate
    late = [abs(t - t_first - (sent[i].t_us - sent[0].t_us) * 1e-6 / rate)
            for (t, _), i in zip(got, index, strict=True)]
    late.sort()
    assert late[len(late) // 2] < 0.05 and late[int(0.95 * (len(late) - 1))] < 0.25
    span = (sent[-1].t_us - sent[0].t_us) * 1e-6 / rate
    assert got[-1][0] - got[0][0] == pytest.approx(span, rel=0.05)


def test_stream_paces_by_the_log_clock() -> None:
    """The pacing logic itself, on a fake clock: each frame is sent at (its time - first) / rate."""
    loaded = rp.load_log(PAPER)
    now = [0.0]
    sends: list[float] = []

    class Sock:
        def __init__(self, *a) -> None: ...
        def __enter__(self): return self
        def __exit__(self, *a) -> None: ...
        def sendto(self, data, addr) -> None: sends.append(now[0])

    def sleep(s: float) -> None:
        now[0] += s

    real = rp.socket.socket
    rp.socket.socket = Sock  # type: ignore[misc]
    try:
        n, took = rp.stream(loaded.records[:400], "127.0.0.1", 9, 4.0, clock=lambda: now[0], sleep=sleep)
    finally:
        rp.socket.socket = real  # type: ignore[misc]
    vehicle = [r for r in loaded.records[:400] if r.link != 3]
    assert n == len(vehicle) == len(sends)
    assert sends == pytest.approx([(r.t_us - vehicle[0].t_us) * 1e-6 / 4.0 for r in vehicle], abs=1e-9)


# ------------------------------------------------------------------------------------ a fresh flight


@pytest.mark.flight
def test_replay_of_a_fresh_flight_reproduces_its_report(tmp_path: Path, capsys) -> None:
    log = tmp_path / "fresh.tlog"
    mission = ROOT / "missions" / "paper-fig6.json"
    done = subprocess.run([sys.executable, "-m", "companion.cli", "fly", str(mission), "--log", str(log),
                           "--speedup", "10"], capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads(log.with_suffix(".json").read_text())["report"]
    code, s = replay_json(capsys, log, "--check")
    assert code == 0 and s["check"]["ok"] and s["check"]["checked"] == s["setpoints"]["sent"]
    assert_reproduces(s, report)
    assert s["mission"] == load_mission(mission).name


def test_the_fly_commands_own_hold_is_not_a_divergence(tmp_path: Path, capsys) -> None:
    """On a timeout or Ctrl-C `companion fly` holds where the vehicle is (a wall-clock decision the log
    cannot replay); the check recognises that hold and carries on, and a planner change still fails."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from companion.offboard import OffboardController

    if not hasattr(OffboardController, "hold_here"):
        pytest.skip("this offboard.py has no hold_here")
    records = list(read_tlog(PAPER))
    positions = {r.msg.time_boot_ms: r.msg for r in records if r.msg.get_type() == "LOCAL_POSITION_NED"}
    ours = [i for i, r in enumerate(records) if r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
            and r.msg.get_srcComponent() == rp.COMPANION_COMPID]
    k = ours[len(ours) // 2]  # mid-flight, in offboard
    tag = records[k].msg.time_boot_ms
    here = positions[tag]
    codec = mavlink.MAVLink(None, srcSystem=1, srcComponent=rp.COMPANION_COMPID)
    hold = codec.set_position_target_local_ned_encode(tag, 1, 1, 1, 3576, here.x, here.y, records[k].msg.z,
                                                      0, 0, 0, 0, 0, 0, 0, 0)
    log = copy_log(PAPER, tmp_path)
    later = {i for i in ours if i > k}  # every setpoint after k becomes the shell's hold, as in the fly command
    with TlogWriter(log.with_suffix(".new")) as w:
        for i, rec in enumerate(records):
            w.write(bytes(hold.pack(codec)) if i in later else rec.frame, rec.t_us)
    log.with_suffix(".new").replace(log)
    meta = json.loads(log.with_suffix(".json").read_text())
    meta["report"]["failure"] = "the mission did not finish within 40 s of flight"
    log.with_suffix(".json").write_text(json.dumps(meta))
    code, doc = replay_json(capsys, log, "--check")
    assert code == 0 and doc["check"]["shell_hold_t_s"] is not None
    assert doc["flight"]["phase"] == "aborted" and doc["flight"]["waypoints_reached"] == 0
    assert main(["replay", str(log), "--check"]) == 0
    assert "the fly command's own hold" in capsys.readouterr().out
