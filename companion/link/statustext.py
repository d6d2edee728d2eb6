"""The vehicle's STATUSTEXTs as whole texts that are safe to print: one reader for the flight and its replay.

MAVLink 2 splits a text longer than one message (50 characters) into chunks that share an `id`; every
chunk but the last is full, so a chunk shorter than that ends the text (https://mavlink.io/en/messages/
common.html#STATUSTEXT). A MAVLink 1 text (id 0) is whole as it comes.

The vehicle's words reach the user's terminal: every character that is not printable (an escape sequence,
a bell, a carriage return over the line before) becomes a space, whatever a faulty or hostile sender put
there. Pure: messages in, texts out.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

_FIELDS = mavlink.MAVLink_statustext_message
CHUNK_CHARS = _FIELDS.array_lengths[_FIELDS.fieldnames.index("text")]  # 50: a full chunk
MAX_CHUNKS = 40  # chunks of one text kept at most: a 2,000-character text, then it is cut
MAX_PENDING = 64  # texts being joined at once at most: an unfinished one beyond that is cut at once


def printable(text: str) -> str:
    """The text with every character that is not printable replaced by a space (the same length, so a full
    chunk stays full)."""
    return "".join(c if c.isprintable() else " " for c in text)


class StatusTextReader:
    """Joins a vehicle's chunked STATUSTEXTs; `read` answers each whole text, printable."""

    def __init__(self) -> None:
        self._chunks: dict[int, list[str]] = {}  # id -> the chunks of a text not yet ended

    def read(self, msg) -> str | None:
        """The whole text this STATUSTEXT ends (printable), or None while more of its chunks are to come."""
        text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
        text = printable(text.rstrip("\x00"))
        if not msg.id:
            return text
        chunks = self._chunks.setdefault(msg.id, [])
        chunks.append(text)
        if len(text) == CHUNK_CHARS and len(chunks) < MAX_CHUNKS and len(self._chunks) < MAX_PENDING:
            return None  # more to come
        return "".join(self._chunks.pop(msg.id))
