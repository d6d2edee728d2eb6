"""The one STATUSTEXT reader (companion.link.statustext): whole texts from MAVLink 2 chunks, safe to print."""

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link.statustext import CHUNK_CHARS, MAX_CHUNKS, MAX_PENDING, StatusTextReader, printable


def text(body: str | bytes, ident: int = 0, seq: int = 0):
    """A STATUSTEXT as it arrives: packed and decoded, so the text is what pymavlink hands out."""
    raw = body.encode() if isinstance(body, str) else body
    msg = mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, raw, ident, seq)
    return mavlink.MAVLink(None, 1, 1).decode(bytearray(msg.pack(mavlink.MAVLink(None, 1, 1))))


def test_a_text_of_one_message_is_whole_at_once():
    assert CHUNK_CHARS == 50
    reader = StatusTextReader()
    assert reader.read(text("Takeoff detected")) == "Takeoff detected"
    assert reader.read(text("x" * 50)) == "x" * 50  # id 0: never chunked, however full
    assert reader.read(text("short", ident=3)) == "short"  # a chunked text whose first chunk is its last


def test_chunks_of_one_id_are_joined_until_one_is_not_full():
    reader = StatusTextReader()
    assert reader.read(text("a" * 50, ident=9)) is None
    assert reader.read(text("b" * 50, ident=4)) is None  # another text, interleaved
    assert reader.read(text("a" * 50, ident=9, seq=1)) is None
    assert reader.read(text("end", ident=9, seq=2)) == "a" * 100 + "end"
    assert reader.read(text("done", ident=4, seq=1)) == "b" * 50 + "done"


def test_control_characters_become_spaces_and_keep_a_full_chunk_full():
    reader = StatusTextReader()
    hostile = b"\x1b[2J\x1b]0;owned\x07\rmotor \x1b[31mfailure"
    assert reader.read(text(hostile)) == " [2J ]0;owned  motor  [31mfailure"
    first = b"\x1b[1A" + b"y" * 46  # 50 bytes: still a full chunk once blanked
    assert reader.read(text(first, ident=2)) is None
    joined = reader.read(text(b"\x1b[0m", ident=2, seq=1))
    assert joined == " [1A" + "y" * 46 + " [0m" and joined.isprintable()
    assert printable("tab\there\u009b") == "tab here "  # C1's CSI too


def test_a_sender_that_never_ends_its_texts_is_cut_short():
    reader = StatusTextReader()
    got = [reader.read(text("z" * 50, ident=5, seq=k)) for k in range(MAX_CHUNKS)]
    assert got[:-1] == [None] * (MAX_CHUNKS - 1) and got[-1] == "z" * 50 * MAX_CHUNKS
    for ident in range(1, MAX_PENDING):
        assert reader.read(text("w" * 50, ident=ident)) is None
    assert reader.read(text("w" * 50, ident=MAX_PENDING)) == "w" * 50  # no room for one more text: cut at once
