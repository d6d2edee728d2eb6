import itertools
import json
import os
import random
import socket
from pathlib import Path

import pytest


def _worker_ports() -> tuple[itertools.cycle, int]:
    """The ports this test process hands out: a block of its own per pytest-xdist worker, below the system's
    ephemeral range (32768-60999 on Linux), so no other worker's test and no socket bound to port 0 (the
    relay's, MAVSDK's, the sims' udpout) can take one between free_port() and its bind."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    index = int(worker[2:]) if worker[2:].isdigit() else 0
    workers = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    size = 12000 // workers  # 20000-31999 shared out
    first = 20000 + (index % workers) * size
    start = random.randrange(size)  # two runs side by side on one machine start at different places
    return itertools.cycle([first + (start + i) % size for i in range(size)]), size


_PORTS, _BLOCK = _worker_ports()


def free_port() -> int:
    """A UDP port on loopback that nothing holds now and this process has not handed out lately."""
    for port in itertools.islice(_PORTS, _BLOCK):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"every one of this worker's {_BLOCK} test ports is held by another process")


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
