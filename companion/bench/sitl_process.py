"""Start a real SITL autopilot in its own folder, and end exactly that process (by its pid).

Shared by tools/calibrate_sitl.py and tests/test_sitl.py. The process gets its own session, so a
Ctrl-C in the terminal that started it does not reach it before `stop` does.
"""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path


def start(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    out = open(cwd / "autopilot.out", "wb")  # noqa: SIM115 (closed in stop)
    proc = subprocess.Popen(cmd, cwd=cwd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                            env={**os.environ, **(env or {})}, start_new_session=True)
    proc._out = out  # type: ignore[attr-defined]
    return proc


def stop(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL after 10 s, and reap it."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    proc._out.close()  # type: ignore[attr-defined]
