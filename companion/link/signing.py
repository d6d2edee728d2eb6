"""The MAVLink 2 signing key: read from a file the user names (`--signing-key FILE`, or the file named by
COMPANION_SIGNING_KEY_FILE), never from the command line itself (it would show in `ps` and shell history).

The file holds the 32-byte secret as 64 hexadecimal characters (whitespace around them is ignored), the
form MAVProxy's `signing setup` and QGroundControl's key export can be turned into. Errors name the file
and what is wrong with it, never its content.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Mapping
from pathlib import Path

KEY_ENV = "COMPANION_SIGNING_KEY_FILE"
KEY_HEX_CHARS = 64
MAX_KEY_FILE_BYTES = 4096  # a key file is 64 characters; anything much larger is the wrong file


class SigningKeyError(ValueError):
    """A key file that cannot be used; the message names the file, never the key."""


def load_key(path: str | os.PathLike | None, env: Mapping[str, str] = os.environ) -> bytes | None:
    """The key from `path`, else from the file `env[KEY_ENV]` names; None when neither is given."""
    flag = "--signing-key"
    if path is None and env.get(KEY_ENV):
        path, flag = env[KEY_ENV], KEY_ENV
    if path is None:
        return None
    where = f"{flag} {path}"
    if _looks_like_a_key(str(path)):  # a key typed where its file's name belongs: never echo it
        raise SigningKeyError(f"{flag}: the argument looks like a key itself; give the name of a file that holds it "
                              "(a key on the command line shows in `ps` and the shell's history)")
    try:
        p = Path(path)
        info = p.stat()
        if not stat.S_ISREG(info.st_mode):
            raise SigningKeyError(f"{where}: not a regular file")
        if info.st_size > MAX_KEY_FILE_BYTES:
            raise SigningKeyError(f"{where}: {info.st_size} bytes, too large for a key file "
                                  f"({KEY_HEX_CHARS} hexadecimal characters)")
        text = p.read_bytes().decode("ascii").strip()
    except FileNotFoundError:
        raise SigningKeyError(f"{where}: no such file") from None
    except UnicodeDecodeError:
        raise SigningKeyError(f"{where}: must hold {KEY_HEX_CHARS} hexadecimal characters (32 bytes); "
                              "it holds other bytes") from None
    except OSError as err:
        raise SigningKeyError(f"{where}: cannot be read: {err.strerror or err}") from None
    if len(text) != KEY_HEX_CHARS or any(c not in "0123456789abcdefABCDEF" for c in text):
        what = f"{len(text)} character(s)" if len(text) != KEY_HEX_CHARS else "characters that are not hexadecimal"
        raise SigningKeyError(f"{where}: must hold {KEY_HEX_CHARS} hexadecimal characters (32 bytes); it holds {what}")
    return bytes.fromhex(text)


def _looks_like_a_key(text: str) -> bool:
    t = text.strip()
    return len(t) >= 32 and all(c in "0123456789abcdefABCDEF" for c in t)
