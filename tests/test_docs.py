"""README.md and the manual in docs/: every command output they quote is what the command prints today, and
every relative link points at a file (and a heading) that exists.

The commands run in process (`companion.commands.cli.main`), with no socket: `companion plan` flies an ideal
vehicle offline. Only the planning time, the machine's own, may differ from the quoted block.
"""

import json
import re
import socket
from pathlib import Path

import pytest

from companion.commands.cli import main
from tests.conftest import ROOT

# the pages written by hand; the generated docs/bench-*.md, soak.md and calibration.md record what a run printed
MANUAL = ["README.md", "docs/index.md", "docs/flying.md", "docs/sim.md", "docs/missions.md", "docs/bench.md",
          "docs/faults-and-signing.md", "docs/replay-and-view.md", "docs/layout.md", "tools/README.md"]
LINKED = sorted({*MANUAL, *(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md"))})
PLANNING_TIME = re.compile(r"planning time [0-9.]+ ms")
FENCE = re.compile(r"^```[a-z]*\n(.*?)^```", re.S | re.M)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def quoted_runs(page: str) -> list[tuple[str, str]]:
    """(command, quoted output) of every fenced block that starts with `$ companion ...`."""
    out = []
    for block in FENCE.findall((ROOT / page).read_text()):
        first, _, rest = block.partition("\n")
        if first.startswith("$ companion "):
            out.append((first.removeprefix("$ companion "), rest))
    return out


RUNS = [(page, cmd, quoted) for page in MANUAL for cmd, quoted in quoted_runs(page)]


def _no_socket(*args, **kwargs):
    raise AssertionError("a quoted command opened a socket: quote only what runs offline")


def test_the_readme_quotes_the_headline_plan():
    assert ("README.md", "plan missions/paper-fig6.json") in {(page, cmd) for page, cmd, _ in RUNS}


@pytest.mark.parametrize(("page", "cmd", "quoted"), RUNS, ids=[f"{p}: {c}" for p, c, _ in RUNS])
def test_a_quoted_command_output_is_what_the_command_prints(page, cmd, quoted, capsys, monkeypatch):
    assert cmd.split()[0] == "plan", f"{page}: only `companion plan` runs here (socket-free): {cmd}"
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(socket, "socket", _no_socket)
    code = main(cmd.split())
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert PLANNING_TIME.sub("planning time - ms", printed) == PLANNING_TIME.sub("planning time - ms", quoted), \
        f"{page} quotes an output of `companion {cmd}` that has drifted: quote what it prints now:\n{printed}"


def test_the_quoted_refusal_of_a_bad_mission_is_what_the_loader_says(tmp_path, capsys, monkeypatch):
    quoted = re.search(r"^companion: error: m\.json: .*$", (ROOT / "docs" / "missions.md").read_text(), re.M)
    assert quoted, "docs/missions.md quotes the refusal of m.json"
    (tmp_path / "m.json").write_text(json.dumps(
        {"name": "m", "start": [0, 0], "waypoints": [[5, 5]], "planner": {"step": 0},
         "world": {"bounds": [[-10, -10], [10, 10]], "obstacles": []}}))
    monkeypatch.chdir(tmp_path)
    assert main(["plan", "m.json"]) == 2
    assert capsys.readouterr().err.strip() == quoted.group(0)


def anchors(page: Path) -> set[str]:
    """The heading anchors GitHub gives a page: lower case, punctuation dropped, spaces to hyphens."""
    text = FENCE.sub("", page.read_text())
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in re.findall(r"^#+ (.*)$", text, re.M)}


@pytest.mark.parametrize("page", LINKED)
def test_every_relative_link_points_at_a_file_that_exists(page):
    source = ROOT / page
    broken = []
    for target in LINK.findall(FENCE.sub("", source.read_text())):
        if re.match(r"[a-z]+:", target):
            continue  # http(s)://, mailto: ... are not ours to check
        path, _, anchor = target.partition("#")
        dest = (source.parent / path).resolve() if path else source
        if not dest.exists():
            broken.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target} (no such heading)")
    assert broken == [], f"{page}: broken links"


def test_the_readme_is_a_landing_page():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 150


def _layout_rows() -> dict[str, str]:
    """docs/layout.md's table of the folders: the folder (`companion/flight/`, `sim/`) -> the modules it names."""
    rows = {}
    for line in (ROOT / "docs" / "layout.md").read_text().splitlines():
        m = re.match(r"\| `((?:companion|sim)/[^`]*)` \|(.*)\|$", line)
        if m:
            rows[m.group(1)] = m.group(2)
    return rows


def test_the_layout_page_names_every_module_in_its_folder():
    """A module added, moved or renamed must be named in docs/layout.md's row of its folder, so the map of
    the package a newcomer reads first cannot go stale (a module of world/geometry/ as `geometry/grid.py`)."""
    rows = _layout_rows()
    missing = []
    for top in ("companion", "sim"):
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT / top)
            if rel.name == "__init__.py" or "__pycache__" in rel.parts:
                continue
            folder = f"{top}/{rel.parts[0]}/" if top == "companion" and len(rel.parts) > 1 else f"{top}/"
            name = "/".join(rel.parts[1:]) if folder != f"{top}/" else rel.as_posix()
            if f"`{name}`" not in rows.get(folder, ""):
                missing.append(f"{top}/{rel.as_posix()} (in the row of `{folder}`)")
    assert missing == [], f"docs/layout.md does not name: {missing}"
