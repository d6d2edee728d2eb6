"""tools/: every script answers `--help` (exit 0, its usage printed, nothing run), and tools/README.md lists each.

Each runs in a subprocess as a user runs it, from the repository's root: a script that no longer imports (a
module it names moved) fails here, not on the day someone needs its figures.
"""

import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT

TOOLS = ROOT / "tools"
SCRIPTS = sorted(p.name for p in TOOLS.iterdir() if p.suffix in (".py", ".sh"))


def test_there_are_tools_to_check():
    assert {"bench_astar.py", "soak.py", "worlds.py", "check_platforms.sh"} <= set(SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS)
def test_each_tool_answers_help_with_its_usage(script):
    cmd = ["bash", str(TOOLS / script)] if script.endswith(".sh") else [sys.executable, str(TOOLS / script)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("usage:") and script in out.stdout.splitlines()[0], out.stdout[:200]


@pytest.mark.parametrize("script", SCRIPTS)
def test_tools_readme_says_what_each_tool_regenerates(script):
    rows = [line for line in (TOOLS / "README.md").read_text().splitlines() if line.startswith(f"| `{script}` |")]
    assert len(rows) == 1, f"tools/README.md: give {script} one row (what it regenerates, how long it runs)"
    assert rows[0].count("|") == 4 and all(cell.strip() for cell in rows[0].split("|")[1:-1])
