import json
from pathlib import Path

import pytest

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
