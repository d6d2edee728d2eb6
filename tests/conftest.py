import json
import socket
from pathlib import Path

import pytest


def free_port() -> int:
    """A UDP port on loopback that nothing holds now (each test gets its own: MAVSDK binds with reuse)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pytest_configure(config):
    """Under pytest-xdist (README's `-n 3`) the controller compiles the numba kernels, or loads them from numba's
    cache, once before the workers start: on a fresh machine each worker would otherwise compile the same kernels
    at the same time (tens of seconds of CPU each), and the workers then load them from the cache. Only then:
    a run of one test file on no workers pays for no kernel it does not use."""
    if getattr(config, "workerinput", None) is not None or not getattr(config.option, "numprocesses", None):
        return
    from companion.planner import astar, hybrid_kernels, jps  # noqa: PLC0415 - numba: only for a run on workers

    for kernels in (astar, hybrid_kernels, jps):
        kernels.warm_up()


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
