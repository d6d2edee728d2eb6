"""The mission protocol's two ends against each other, in memory: the companion's client
(companion/link/mission_transfer.py) and the sim's store (sim/mission_store.py), both flavours, every frame
through the MAVLink 2 codec. What a lossy link does to a transfer: a lost request, a duplicate item, an item out
of sequence, a silent vehicle, an error ACK, a busy vehicle, a lost final ACK."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.link.codec import codec, decode, encode
from companion.link.mission_transfer import (
    FENCE,
    MISSION,
    RALLY,
    MissionDownload,
    MissionItem,
    MissionUpload,
    command_name,
)
from companion.sim.mission_store import MissionStore

VEHICLE, GCS, OTHER_GCS = (1, 1), (255, 190), (254, 190)
HOME = (47.397742, 8.545594, 488.0)
FLAVOURS = ["px4", "ardupilot"]


def wire(msg, ids):
    """msg as the other end decodes it, sent by ids."""
    return decode(codec(), encode(codec(*ids), msg))[0]


def waypoint(k: int, command: int = M.MAV_CMD_NAV_WAYPOINT, frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
    return MissionItem(command, frame, (0.0, 0.0, 0.0, math.nan), 473977420 + 1000 * k, 85455940 + 700 * k,
                       10.0 + k)


def mission(n: int = 5, flavour: str = "px4") -> list[MissionItem]:
    items = [waypoint(k) for k in range(n)]
    if flavour == "ardupilot":  # seq 0 is home: any decodable item, ignored
        items.insert(0, MissionItem(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL, (0.0,) * 4, 0, 0, 0.0))
    return items


def run(transfer, store, drop=lambda msg, up: False, dt_s: float = 0.05, until_s: float = 120.0,
        ids=GCS) -> float:
    """Exchange messages until the transfer is done; `drop(msg, up)` loses one on the way. Returns the time."""
    t = 0.0
    up = transfer.start(t)
    while not transfer.done and t < until_s:
        down = []
        for m in up:
            if not drop(m, True):
                down += store.handle(wire(m, ids), t)
        up = []
        for m in down:
            if not drop(m, False):
                up += transfer.handle(wire(m, VEHICLE), t)
        t += dt_s
        for m in store.tick(t):
            if not drop(m, False):
                up += transfer.handle(wire(m, VEHICLE), t)
        up += transfer.tick(t)
    for m in up:  # the download's final ACK
        store.handle(wire(m, ids), t)
    return t


def upload(store, items, mission_type=MISSION, **kw) -> MissionUpload:
    up = MissionUpload(items, mission_type, VEHICLE, GCS)
    run(up, store, **kw)
    return up


def download(store, mission_type=MISSION, **kw) -> MissionDownload:
    down = MissionDownload(mission_type, VEHICLE, GCS)
    run(down, store, **kw)
    return down


def same(a: MissionItem, b: MissionItem) -> bool:
    """The same item, as a vehicle gives it back (PX4 names the _INT frames in _INT mode, ArduPilot never does;
    ArduPilot stores no NaN)."""
    frames = {5: 0, 6: 3, 11: 10}
    params = [(x, y) for x, y in zip(a.params, b.params, strict=True)]
    return (a.command, frames.get(a.frame, a.frame), a.x, a.y, a.z) == (b.command, frames.get(b.frame, b.frame),
                                                                        b.x, b.y, b.z) and all(
        x == y or (math.isnan(x) and (math.isnan(y) or y == 0.0)) for x, y in params)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_a_mission_fence_and_rally_upload_and_come_back_item_for_item(flavour: str) -> None:
    store = MissionStore(flavour, *VEHICLE, HOME)
    fence = [MissionItem(M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_FRAME_GLOBAL, (4.0, 0, 0, 0),
                         473977420 + dx, 85455940 + dy, 0.0) for dx, dy in ((0, 0), (9000, 0), (9000, 9000), (0, 9000))]
    rally = [MissionItem(M.MAV_CMD_NAV_RALLY_POINT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, (0.0,) * 4, 473980000,
                         85460000, 15.0)]
    sent = {MISSION: mission(6, flavour), FENCE: fence, RALLY: rally}
    for kind, items in sent.items():
        up = upload(store, items, kind)
        assert up.done and up.error is None, up.error
    for kind, items in sent.items():
        down = download(store, kind)
        assert down.error is None, down.error
        assert len(down.items) == len(items)
        got, want = down.items, items
        if flavour == "ardupilot" and kind == MISSION:  # home comes back where the dummy went
            assert (got[0].command, got[0].x, got[0].y, got[0].z) == (16, 473977420, 85455940, 488.0)
            got, want = got[1:], want[1:]
        assert all(same(w, g) for w, g in zip(want, got, strict=True)), (want, got)
    assert store.transfer is None  # PX4: our final ACK ended its download


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_a_lost_item_request_is_made_again_by_the_vehicle(flavour: str) -> None:
    store, lost = MissionStore(flavour, *VEHICLE, HOME), []

    def drop(msg, up):
        if not up and msg.get_type().startswith("MISSION_REQUEST") and msg.seq == 2 and not lost:
            lost.append(msg)
            return True
        return False

    items = mission(5, flavour)
    t = run(MissionUpload(items, MISSION, VEHICLE, GCS), store, drop)
    assert lost and len(store.held(MISSION)) == len(items)
    retry = 0.25 if flavour == "px4" else 1.0  # PX4 re-requests every 250 ms, ArduPilot after 1 s
    assert retry <= t < retry + 1.0


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_a_duplicate_item_is_ignored_and_the_upload_goes_on(flavour: str) -> None:
    store = MissionStore(flavour, *VEHICLE, HOME)
    items = mission(4, flavour)
    up = MissionUpload(items, MISSION, VEHICLE, GCS)
    out = store.handle(wire(up.start(0.0)[0], GCS), 0.0)
    item0 = up.handle(wire(out[0], VEHICLE), 0.0)[0]
    out = store.handle(wire(item0, GCS), 0.0)  # -> request 1
    again = store.handle(wire(item0, GCS), 0.0)  # item 0 twice
    if flavour == "px4":
        assert again == []  # PX4 ignores it; its retry timer asks again
    else:
        assert [(m.get_type(), m.type) for m in again] == [("MISSION_ACK", M.MAV_MISSION_INVALID_SEQUENCE)]
        assert up.handle(wire(again[0], VEHICLE), 0.0) == [] and not up.done  # recoverable
    t = 0.0
    while not up.done:
        nxt = []
        for m in out:
            nxt += store.handle(wire(m, GCS), t) if m.get_type().startswith("MISSION_ITEM") else []
            nxt += up.handle(wire(m, VEHICLE), t) if not m.get_type().startswith("MISSION_ITEM") else []
        out, t = nxt, t + 0.05
    assert up.error is None and len(store.held(MISSION)) == len(items)


def test_ardupilot_answers_an_item_out_of_sequence_and_waits_for_the_right_one() -> None:
    store = MissionStore("ardupilot", *VEHICLE, HOME)
    store.handle(wire(M.MAVLink_mission_count_message(1, 1, 3, MISSION), GCS), 0.0)
    out = store.handle(wire(waypoint(2).message(VEHICLE, 2, MISSION), GCS), 0.1)
    assert [(m.get_type(), m.type) for m in out] == [("MISSION_ACK", M.MAV_MISSION_INVALID_SEQUENCE)]
    assert store.transfer is not None and store.transfer.seq == 0


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_a_download_ignores_an_item_it_did_not_ask_for(flavour: str) -> None:
    store = MissionStore(flavour, *VEHICLE, HOME)
    upload(store, mission(4, flavour))
    down = MissionDownload(MISSION, VEHICLE, GCS)
    count = store.handle(wire(down.start(0.0)[0], GCS), 0.0)[0]
    request0 = down.handle(wire(count, VEHICLE), 0.0)[0]
    item0 = store.handle(wire(request0, GCS), 0.0)[0]
    request1 = down.handle(wire(item0, VEHICLE), 0.0)
    assert down.handle(wire(item0, VEHICLE), 0.0) == []  # item 0 again: a duplicate
    assert down.ignored == 1 and len(down.items) == 1
    run_rest = request1
    t = 0.0
    while not down.done:
        replies = [r for m in run_rest for r in store.handle(wire(m, GCS), t)]
        run_rest = [s for r in replies for s in down.handle(wire(r, VEHICLE), t)]
        t += 0.05
    assert down.error is None and len(down.items) == store.count(MISSION)


def test_a_silent_vehicle_ends_the_upload_after_the_retries() -> None:
    up = MissionUpload(mission(3), MISSION, VEHICLE, GCS)
    sent = up.start(0.0)
    k = 0
    while not up.done:
        k += 1
        t = k * 0.01
        sent += up.tick(t)
    assert [m.get_type() for m in sent] == ["MISSION_COUNT"] * 5  # sent again after each timeout
    assert up.error == ("mission upload failed: no answer to MISSION_COUNT after 5 tries (1.5 s each): is the "
                        "vehicle listening?")
    assert 7.5 <= t < 7.6  # 5 timeouts of 1.5 s


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_a_download_that_loses_every_answer_for_one_item_names_it(flavour: str) -> None:
    store = MissionStore(flavour, *VEHICLE, HOME)
    upload(store, mission(6, flavour))
    down = download(store, drop=lambda m, up: not up and m.get_type() == "MISSION_ITEM_INT" and m.seq == 3)
    assert down.done and down.items[:3] and len(down.items) == 3
    count = 7 if flavour == "ardupilot" else 6  # ArduPilot's count includes home
    assert down.error == (f"mission download failed: item 3 of {count} did not arrive after 5 requests (0.25 s each); "
                          "3 item(s) came")


@pytest.mark.parametrize(("flavour", "item", "result"), [
    ("px4", waypoint(1, M.MAV_CMD_NAV_LOITER_TURNS), "MAV_MISSION_UNSUPPORTED"),  # PX4 flies no circle
    ("px4", waypoint(1, frame=M.MAV_FRAME_GLOBAL_TERRAIN_ALT), "MAV_MISSION_UNSUPPORTED_FRAME"),
    ("ardupilot", MissionItem(M.MAV_CMD_DO_CHANGE_SPEED, 2, (1.0, math.nan, 0, 0), 0, 0, 0.0),
     "MAV_MISSION_INVALID_PARAM2"),
    ("ardupilot", MissionItem(M.MAV_CMD_DO_JUMP, 2, (0.0, 2.0, 0, 0), 0, 0, 0.0), "MAV_MISSION_ERROR"),
])
def test_an_error_ack_ends_the_upload_naming_the_item(flavour: str, item: MissionItem, result: str) -> None:
    store = MissionStore(flavour, *VEHICLE, HOME)
    items = mission(4, flavour)
    items[2] = item
    up = upload(store, items)
    assert up.error is not None and up.error.startswith(f"mission upload failed: the vehicle answered {result} (")
    assert up.error.endswith(f"at item 2 of {len(items)} ({command_name(item.command)})")
    assert store.transfer is None  # the vehicle ended it too


@pytest.mark.parametrize(("flavour", "result"), [("px4", "MAV_MISSION_ERROR"), ("ardupilot", "MAV_MISSION_DENIED")])
def test_a_second_ground_station_is_refused_while_one_uploads(flavour: str, result: str) -> None:
    store = MissionStore(flavour, *VEHICLE, HOME)
    store.handle(wire(M.MAVLink_mission_count_message(1, 1, 3, MISSION), OTHER_GCS), 0.0)
    up = MissionUpload(mission(3, flavour), MISSION, VEHICLE, GCS)
    run(up, store, until_s=1.0)
    assert up.error is not None and up.error.startswith(f"mission upload failed: the vehicle answered {result}")
    assert up.error.endswith("at MISSION_COUNT")


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_more_items_than_the_vehicle_holds_is_no_space(flavour: str) -> None:
    store = MissionStore(flavour, *VEHICLE, HOME)
    fence = [MissionItem(5003, 0, (10.0, 0, 0, 0), 473977420, 85455940, 0.0)] * 100  # PX4 64, the sim's AP 84
    up = upload(store, fence, FENCE)
    assert up.error is not None and "MAV_MISSION_NO_SPACE" in up.error


def test_px4_gives_up_an_upload_after_5_s_of_silence_and_keeps_the_mission_it_had() -> None:
    store = MissionStore("px4", *VEHICLE, HOME)
    upload(store, mission(3))
    before = store.held(MISSION)
    store.handle(wire(M.MAVLink_mission_count_message(1, 1, 4, MISSION), GCS), 10.0)
    store.handle(wire(waypoint(9).message(VEHICLE, 0, MISSION), GCS), 10.1)
    requests = [m for k in range(1, 60) for m in store.tick(10.1 + k * 0.1) if m.get_type().startswith("MISSION_RE")]
    assert len(requests) >= 15 and {m.seq for m in requests} == {1}  # every 250 ms, the item still awaited
    assert store.transfer is None and store.statustexts[-1] == "Operation timeout"
    assert store.held(MISSION) == before  # atomic: the half upload is dropped


def test_ardupilot_cancels_an_upload_8_s_after_the_last_item_and_keeps_what_came() -> None:
    store = MissionStore("ardupilot", *VEHICLE, HOME)
    upload(store, mission(4, "ardupilot"))
    store.handle(wire(M.MAVLink_mission_count_message(1, 1, 5, MISSION), GCS), 10.0)
    for seq in (0, 1):
        store.handle(wire(waypoint(20 + seq).message(VEHICLE, seq, MISSION), GCS), 10.0)
    out = [m for k in range(1, 100) for m in store.tick(10.0 + k * 0.1)]
    cancel = [m for m in out if m.get_type() == "MISSION_ACK"]
    assert [m.type for m in cancel] == [M.MAV_MISSION_OPERATION_CANCELLED]
    assert "Mission upload timeout" in store.statustexts
    held = store.held(MISSION)  # truncated to the count at once, written as it came: a mixed mission
    assert len(held) == 5 and held[1].x == waypoint(21).x and held[2].x == waypoint(1).x


def test_px4_acks_the_last_item_again_when_our_ack_was_lost() -> None:
    store, dropped = MissionStore("px4", *VEHICLE, HOME), []

    def drop(msg, up):
        if not up and msg.get_type() == "MISSION_ACK" and not dropped:
            dropped.append(msg)
            return True
        return False

    up = upload(store, mission(3), drop=drop)
    assert dropped and up.done and up.error is None


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_clear_all_and_an_empty_upload_empty_the_list(flavour: str) -> None:
    store = MissionStore(flavour, *VEHICLE, HOME)
    upload(store, mission(3, flavour))
    out = store.handle(wire(M.MAVLink_mission_clear_all_message(1, 1, MISSION), GCS), 1.0)
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_ACCEPTED]
    assert download(store).items == ([] if flavour == "px4" else [download(store).items[0]])
    upload(store, mission(3, flavour))
    assert upload(store, []).error is None and store.lists[MISSION] == []
    current = store.current_message()
    assert (current.total, current.mission_state) == ((65535 if flavour == "px4" else 0),
                                                      M.MISSION_STATE_NO_MISSION)


def test_px4_asks_in_the_old_form_until_the_partner_sends_int_and_answers_int_frames_after() -> None:
    store = MissionStore("px4", *VEHICLE, HOME)
    first = store.handle(wire(M.MAVLink_mission_count_message(1, 1, 2, MISSION), GCS), 0.0)
    assert [m.get_type() for m in first] == ["MISSION_REQUEST"]  # `_int_mode` starts false on a fresh link
    second = store.handle(wire(waypoint(0).message(VEHICLE, 0, MISSION), GCS), 0.0)
    assert [m.get_type() for m in second] == ["MISSION_REQUEST_INT"]  # it flipped with the _INT item
    store.handle(wire(waypoint(1, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT).message(VEHICLE, 1, MISSION), GCS), 0.0)
    down = download(store)
    assert [it.frame for it in down.items] == [M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT] * 2  # named _INT in _INT mode


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_hostile_mission_messages_break_nothing_and_a_clean_transfer_works_after(flavour: str) -> None:
    """Random MISSION_* messages from two ground stations (every field drawn as tests/test_fuzz.py draws them,
    seq and count mostly small so the transfers really start): the store never raises, everything it sends
    encodes, and once its timeouts have passed our client uploads and downloads as if nothing had happened."""
    import random

    from tests.test_fuzz import random_message

    types = [M.MAVLink_mission_count_message, M.MAVLink_mission_item_int_message, M.MAVLink_mission_item_message,
             M.MAVLink_mission_request_int_message, M.MAVLink_mission_request_message,
             M.MAVLink_mission_request_list_message, M.MAVLink_mission_ack_message,
             M.MAVLink_mission_clear_all_message]
    rng, store, t = random.Random(19), MissionStore(flavour, *VEHICLE, HOME), 0.0
    for _ in range(3000):
        msg = random_message(rng, types, target=1)
        msg.target_component = rng.choice([0, 1, 190, 77])
        for name in ("seq", "count"):
            if hasattr(msg, name) and rng.random() < 0.8:
                setattr(msg, name, rng.randrange(4))
        if hasattr(msg, "mission_type") and rng.random() < 0.8:
            msg.mission_type = rng.choice([MISSION, FENCE, RALLY])
        t += rng.choice([0.0, 0.01, 0.3, 2.0])
        for out in store.handle(wire(msg, rng.choice([GCS, OTHER_GCS])), t) + store.tick(t):
            encode(codec(*VEHICLE), out)  # what it sends is valid MAVLink
    store.tick(t + 10.0)  # every transfer it had has timed out
    items = mission(3, flavour)
    assert upload(store, items).error is None
    down = download(store)
    assert down.error is None and len(down.items) == len(items)


@pytest.mark.parametrize(("flavour", "asked", "current"), [("px4", 0, 0), ("px4", 2, 2), ("ardupilot", 0, 1),
                                                          ("ardupilot", 3, 3)])
def test_mission_set_current_moves_the_item_to_fly_next(flavour: str, asked: int, current: int) -> None:
    store = MissionStore(flavour, *VEHICLE, HOME)
    upload(store, mission(4, flavour))
    out = store.handle(wire(M.MAVLink_mission_set_current_message(1, 1, asked), GCS), 1.0)
    assert [(m.get_type(), m.seq) for m in out] == [("MISSION_CURRENT", current)]
    beyond = store.handle(wire(M.MAVLink_mission_set_current_message(1, 1, 9), GCS), 1.0)  # past the end
    assert [m.get_type() for m in beyond] == (["STATUSTEXT"] if flavour == "px4" else [])
    assert store.current_seq == current  # unchanged by the refusal
