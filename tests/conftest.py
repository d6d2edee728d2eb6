import json
import socket
from pathlib import Path

import pytest


def free_port() -> int:
    """A UDP port on loopback that nothing holds now (each test gets its own: MAVSDK binds with reuse)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


ROOT = Path(__file__).resolve().parent.parent
MISSIONS = ROOT / "missions"


@pytest.fixture
def mission_file(tmp_path):
    """Write a mission dict (a variation of paper-fig6 by default) to a file; returns its path."""

    def write(data=None, **changes):
        doc = json.loads((MISSIONS / "paper-fig6.json").read_text()) if data is None else data
        doc.update(changes)
        path = tmp_path / "mission.json"
        path.write_text(json.dumps(doc))
        return path

    return write
