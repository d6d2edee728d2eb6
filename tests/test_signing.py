"""MAVLink 2 signing: the sim takes only what the key signed, the companion signs what it (and MAVSDK) sends and
ignores the vehicle's unsigned frames, replays are refused, and the key never shows anywhere."""

import asyncio
import contextlib
import json
import socket
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.commands.cli import main
from companion.link.codec import codec, decode, enable_signing, encode, sign_frame, signing_timestamp
from companion.link.relay import Relay
from companion.link.signing import KEY_ENV, SigningKeyError, load_key
from companion.link.url import MavlinkUrl
from companion.sim.autopilot import Autopilot
from companion.sim.flavour import AutopilotState
from companion.sim.protocol import Protocol
from companion.sim.shell import SimShell
from companion.world.load import load_mission
from tests.conftest import MISSIONS, free_port

KEY = bytes(range(100, 132))
WRONG = bytes(range(32))
T0 = signing_timestamp(1.8e9)  # a fixed signing clock: the unit tests read no clock


def sim(key=KEY):
    ap = Autopilot(load_mission(MISSIONS / "paper-fig6.json"), "px4", arm_delay_s=0.0)
    ap.step(0.1)
    return ap, Protocol(ap, signing_key=key, signing_timestamp=T0)


def client(key, timestamp=T0 + 1, sysid=255, compid=190):
    mav = codec(sysid, compid)
    if key is not None:
        enable_signing(mav, key, 0, timestamp)
    return mav


def arm(p1=1.0, p2=0.0):
    return M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, p1, p2, 0, 0, 0, 0, 0)


def statustexts(frames):
    rx = codec()
    enable_signing(rx, KEY, 9, T0)
    return [m for f in frames for m in decode(rx, f) if m.get_type() == "STATUSTEXT"]


@pytest.mark.parametrize("key", [None, WRONG], ids=["unsigned", "wrong-key"])
def test_an_unsigned_or_wrong_key_client_cannot_arm_disarm_change_mode_set_a_parameter_or_move(key):
    ap, proto = sim()
    bad, good = client(key), client(KEY)
    said = proto.receive("gcs", encode(bad, arm()))
    assert ap.phase is AutopilotState.DISARMED and proto.stats.rejected == 1
    assert [m.text for m in statustexts(said)] == ["Signing: unsigned or badly signed MAVLink refused"]
    proto.receive("ok", encode(good, arm()))
    assert ap.phase is AutopilotState.ARMED  # the key holder can
    mode, param = ap.mode, ap.params["COM_OBL_RC_ACT"]
    attempts = [arm(0.0, 21196),  # force-disarm
                M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 5, 0, 0, 0, 0),  # AUTO.RTL
                M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 6.0, M.MAV_PARAM_TYPE_INT32),  # terminate
                M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, -1, 0, 0, 0, 0, 0)]
    out = []
    for msg in attempts:
        out += proto.receive("gcs", encode(bad, msg))
    assert ap.phase is AutopilotState.ARMED and ap.mode == mode and ap.params["COM_OBL_RC_ACT"] == param
    assert ap.intervals[M.MAVLINK_MSG_ID_HEARTBEAT] > 0
    assert statustexts(out) == [] and proto.stats.rejected == 5  # counted, said once only
    ap.phase, ap.setpoint = AutopilotState.OFFBOARD, None  # in offboard: a target from them goes nowhere
    proto.receive("gcs", encode(bad, M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3576, 50, 50, -10, 0, 0, 0, 0, 0, 0, 0, 0)))
    assert ap.setpoint is None and proto.stats.setpoints == 0


def test_replayed_signed_frames_are_refused_on_any_peer():
    ap, proto = sim()
    good = client(KEY)
    captured = encode(good, arm())
    proto.receive("a", captured)
    assert ap.phase is AutopilotState.ARMED
    proto.receive("a", encode(good, arm(0.0)))
    assert ap.phase is AutopilotState.DISARMED
    for peer in ("a", "another-port"):  # one signing state for every peer: a new address is no new stream
        proto.receive(peer, captured)
        assert ap.phase is AutopilotState.DISARMED
    assert proto.stats.rejected == 2
    old = client(KEY, timestamp=T0 - 120 * 100_000, sysid=254)  # a stream never heard, two minutes old
    proto.receive("b", encode(old, arm()))
    assert ap.phase is AutopilotState.DISARMED and proto.stats.rejected == 3


def test_a_forged_frame_with_a_huge_timestamp_does_not_lock_out_the_key_holder():
    ap, proto = sim()
    forged = client(WRONG, timestamp=2**48 - 10)  # same ids and link id as the genuine client below
    proto.receive("x", encode(forged, arm()))
    proto.receive("ok", encode(client(KEY), arm()))
    assert ap.phase is AutopilotState.ARMED and proto.stats.rejected == 1


def test_the_sim_signs_every_frame_it_sends():
    ap, proto = sim()
    frames = proto.step(2.0)
    assert frames and all(f[0] == 0xFD and f[2] & M.MAVLINK_IFLAG_SIGNED for f in frames)
    rx, wrong = codec(), codec()
    enable_signing(rx, KEY, 5, T0)
    enable_signing(wrong, WRONG, 5, T0)
    assert len([m for f in frames for m in decode(rx, f)]) == len(frames)
    assert [m for f in frames for m in decode(wrong, f)] == []


class Sink:
    def __init__(self):
        self.sent = []

    def sendto(self, data, addr):
        self.sent.append(data)


def relay(kind="udpout"):
    r = Relay(MavlinkUrl.parse(f"{kind}://127.0.0.1:9"), None, clock=lambda: 1.8e9, signing_key=KEY)
    r._mavsdk_transport, r._mavsdk_port = Sink(), 1
    return r


def test_the_relay_ignores_the_vehicles_unsigned_frames_and_passes_the_signed_ones():
    r = relay()
    vehicle, spoof = client(KEY, sysid=1, compid=1), client(None, sysid=1, compid=1)
    rtl = M.MAVLink_heartbeat_message(2, 12, 129, (4 << 16) | (5 << 24), 4, 3)
    r._on_vehicle_bytes(encode(spoof, rtl))
    assert r.queue.empty() and r._mavsdk_transport.sent == [] and r.health.rejected == 1
    r._on_vehicle_bytes(encode(vehicle, rtl))
    assert r.queue.qsize() == 1 and len(r._mavsdk_transport.sent) == 1 and r.health.frames == 1


def test_a_udpin_relay_locks_only_to_a_signed_heartbeat():
    r = relay("udpin")
    hb = M.MAVLink_heartbeat_message(2, 12, 129, 0, 4, 3)
    r._on_vehicle_datagram(encode(client(None, sysid=1, compid=1), hb), ("127.0.0.1", 5000))
    assert r.locked is None
    signed = encode(client(KEY, sysid=1, compid=1), hb)
    r._on_vehicle_datagram(signed, ("127.0.0.1", 5001))
    assert r.locked == (("127.0.0.1", 5001), 1) and r.queue.qsize() == 1  # and the frame still counted as fresh


def test_the_relay_signs_mavsdks_frames_keeping_their_ids_and_sequence_and_its_own():
    r = relay()
    sent = []
    r._vehicle_tx = sent.append
    mavsdk = codec(1, 195)
    mavsdk.seq = 77
    r._on_mavsdk(encode(mavsdk, arm()), ("127.0.0.1", 1))
    r.send(arm(0.0))
    rx = codec()
    enable_signing(rx, KEY, 0, T0)
    got = [m for f in sent for m in decode(rx, f)]
    assert [(m.get_srcSystem(), m.get_srcComponent()) for m in got] == [(1, 195), (1, 196)]
    assert got[0].get_seq() == 77 and got[0].param1 == 1.0 and got[1].param1 == 0.0
    v1 = bytes(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mavutil.mavlink.MAVLink(None, 1, 195),
                                                                   force_mavlink1=True))
    assert v1[0] == 0xFE and decode(rx, sign_frame(v1, r._signing))[0].get_type() == "HEARTBEAT"


# -- the key file ------------------------------------------------------------------------------------

SECRET = KEY.hex()


@pytest.mark.parametrize("content, fragment", [
    (SECRET[:-2], "it holds 62 character(s)"),
    (SECRET[:-1] + "g", "not hexadecimal"),
    (b"\xff" * 64, "it holds other bytes"),
])
def test_a_bad_key_file_is_refused_without_showing_its_content(content, fragment, tmp_path):
    path = tmp_path / "key"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(SigningKeyError) as err:
        load_key(path)
    assert fragment in str(err.value) and str(path) in str(err.value)
    assert SECRET[:16] not in str(err.value)


def test_the_key_file_comes_from_the_flag_or_the_environment(tmp_path):
    path = tmp_path / "key"
    path.write_text(f"  {SECRET.upper()}\n")
    assert load_key(path) == KEY and load_key(None, {KEY_ENV: str(path)}) == KEY and load_key(None, {}) is None
    with pytest.raises(SigningKeyError, match="no such file"):
        load_key(tmp_path / "none")
    with pytest.raises(SigningKeyError, match="not a regular file"):
        load_key(tmp_path)


def test_a_key_typed_on_the_command_line_is_never_echoed(capsys):
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "--no-log", "--signing-key", SECRET]) == 2
    err = capsys.readouterr().err
    assert "looks like a key itself" in err and SECRET not in err


def test_a_bad_key_file_exits_2_before_anything_flies(tmp_path, capsys):
    path = tmp_path / "key"
    path.write_text(SECRET[:40])
    assert main(["fly", str(MISSIONS / "paper-fig6.json"), "--no-log", "--signing-key", str(path)]) == 2
    err = capsys.readouterr().err
    assert "--signing-key" in err and SECRET[:40] not in err and "Traceback" not in err


# -- on the wire -------------------------------------------------------------------------------------

class Gcs:
    """A ground station speaking MAVLink 2 over UDP, signing as pymavlink's mavutil.setup_signing does (its fields
    on pymavlink's own MAVLinkSigning: key, sign_outgoing, link id, a timestamp from now)."""

    def __init__(self, port, key, sysid):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.2)
        self.addr = ("127.0.0.1", port)
        self.mav = M.MAVLink(self, sysid, 190)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key, self.mav.signing.sign_outgoing = key, True
            self.mav.signing.link_id = 3
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
            self.mav.signing.allow_unsigned_callback = lambda *_: False

    def write(self, data):
        self.sock.sendto(data, self.addr)

    def acks(self, listen_s=1.0):
        """The COMMAND_ACKs among what arrives in the next listen_s of wall time (the sim streams on meanwhile)."""
        got, end = [], time.monotonic() + listen_s
        with contextlib.suppress(OSError):
            while time.monotonic() < end:
                got += [m for m in self.mav.parse_buffer(self.sock.recv(65536)) or [] if m.get_type() == "COMMAND_ACK"]
        return got


@pytest.mark.flight
async def test_ground_stations_with_and_without_the_key_on_the_wire():
    mission = load_mission(MISSIONS / "paper-fig6.json")
    port = free_port()
    shell = await SimShell.start(mission, "px4", out=[f"udpin:127.0.0.1:{port}"], speedup=5.0, arm_delay_s=0.0,
                                 signing_key=KEY)
    gcss = [Gcs(port, None, 200), Gcs(port, WRONG, 201)]
    try:
        for g in gcss:
            g.mav.heartbeat_send(6, 8, 0, 0, 0)
            g.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0)
            g.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", 6.0, M.MAV_PARAM_TYPE_INT32)
        await shell.sleep(1.0)
        assert shell.autopilot.phase is AutopilotState.DISARMED and shell.autopilot.params["COM_OBL_RC_ACT"] == 0
        answered = [await asyncio.to_thread(g.acks) for g in gcss]
        assert shell.protocol.stats.rejected >= 6 and answered == [[], []]
        owner = Gcs(port, KEY, 255)
        gcss.append(owner)
        owner.mav.heartbeat_send(6, 8, 0, 0, 0)
        owner.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert await shell.wait_until(lambda ap: ap.phase is AutopilotState.ARMED, timeout_sim_s=5.0)
        acks = await asyncio.to_thread(owner.acks)  # it reads the sim's signed answer
        assert [a.result for a in acks if a.command == M.MAV_CMD_COMPONENT_ARM_DISARM] == [M.MAV_RESULT_ACCEPTED]
    finally:
        for g in gcss:
            g.sock.close()
        await shell.stop()


@pytest.mark.flight
def test_a_signed_flight_succeeds_and_the_key_never_shows(tmp_path, capsys):
    key_file = tmp_path / "signing.key"
    key_file.write_text(SECRET + "\n")
    log, report = tmp_path / "f.tlog", tmp_path / "r.json"
    code = main(["fly", str(MISSIONS / "wall-gap.json"), "--speedup", "10", "--signing-key", str(key_file),
                 "--log", str(log), "--report", str(report)])
    out = capsys.readouterr()
    doc = json.loads(report.read_text())
    assert code == 0 and doc["reached"] and doc["link"]["signed"], out.out[-2000:]
    assert doc["link"]["rejected_unsigned"] == 0 and doc["link"]["sim"]["rejected"] == 0
    raw = log.read_bytes() + log.with_suffix(".json").read_bytes() + report.read_bytes()
    text = out.out + out.err
    for form in (KEY, SECRET.encode(), SECRET.upper().encode(), KEY.hex(" ").encode()):
        assert form not in raw and form.decode("latin-1") not in text
    # on the wire both ways, signed: the vehicle's frames and the companion's (and MAVSDK's) own
    conn = mavutil.mavlink_connection(str(log))
    flags = {0: set(), 3: set()}
    while (m := conn.recv_match()) is not None:
        if m._link in flags:
            flags[m._link].add(bool(m.get_header().incompat_flags & M.MAVLINK_IFLAG_SIGNED))
    assert flags == {0: {True}, 3: {True}}
    assert main(["replay", str(log), "--check"]) == 0


def test_the_sim_refuses_a_bad_key_file_with_exit_2(tmp_path, capsys, monkeypatch):
    path = tmp_path / "key"
    path.write_text("not a key")
    monkeypatch.setenv(KEY_ENV, str(path))  # named by the environment instead of the flag
    assert main(["sim", "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert KEY_ENV in err and "not a key" not in err and "Traceback" not in err
