"""The layering docs/layout.md draws and the arrows it forbids, checked on the source by folder.

No import runs and no socket opens: each file is parsed and its imports read, so a new module is held to
its folder's rules the moment it exists (no list of the pure core to keep by hand).
"""

import ast
import graphlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "companion"

# A folder (or top-level module) may import only folders of a lower rank, and its own. Ranks follow the data flow:
# the command line wires everything; replay re-flies the flight machine and shows it in the view; the flight
# drives the planner over the link; the planner reads the world. world/ and link/ import nothing of ours.
RANK = {"commands": 6, "api": 6, "replay": 5, "view": 4, "flight": 3, "bench": 3, "plot": 2, "planner": 2,
        "outputs": 1.5, "world": 1, "link": 1, "exitcode": 0, "collector": 0}
# the sans-I/O core: every module of these folders takes time and input as arguments, and reads no clock and
# opens no socket (flight/shell.py is the asyncio shell that pumps the flight machine)
PURE_FOLDERS = ("planner", "world", "flight")
PURE_MODULES = ("link/codec.py", "link/fastpath.py", "link/clock.py", "link/mission_transfer.py", "view/feed.py",
                "plot.py")
SHELLS = {"flight/shell.py"}
FORBIDDEN_IN_CORE = {"asyncio", "socket", "time", "mavsdk", "threading", "select", "selectors", "subprocess"}
# the only modules of companion/ that may start the built-in sim: the command line's wiring
SIM_WIRING = {"commands"}


def imports(path: Path, runtime_only: bool = False) -> set[str]:
    """Every module a file imports, at any depth of the file (functions included); `runtime_only` leaves out
    the imports under `if TYPE_CHECKING:`, which name a type and never run."""
    tree = ast.parse(path.read_text(), filename=str(path))
    type_only = set()
    if runtime_only:
        for node in ast.walk(tree):
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                type_only |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in type_only:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from companion.world import geometry` imports companion.world.geometry, not all of companion.world
            out |= {f"{node.module}.{a.name}" if is_module(f"{node.module}.{a.name}") else node.module
                    for a in node.names}
    return out


def is_module(dotted: str) -> bool:
    """Whether a dotted name of ours is a module or package (and not a name defined in one)."""
    parts = dotted.split(".")
    if parts[0] != "companion":
        return False
    base = ROOT / "sim" if parts[1:2] == ["sim"] else PACKAGE
    rest = parts[2:] if parts[1:2] == ["sim"] else parts[1:]
    path = base.joinpath(*rest)
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def ours(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("*.py"))


def room(module: str) -> str | None:
    """The folder (or top-level module) of companion/ a dotted module name lives in; None for anything else."""
    parts = module.split(".")
    if parts[0] != "companion" or len(parts) < 2 or parts[1].startswith("_"):
        return None
    return parts[1]


def room_of_file(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def test_every_folder_of_the_package_has_a_rank():
    rooms = {room_of_file(p) for p in ours(PACKAGE)} - {"__init__", "__main__", "sim"}
    assert rooms <= set(RANK), f"give {sorted(rooms - set(RANK))} a rank in RANK and docs/layout.md"


def test_imports_only_go_down_the_layers():
    upward = []
    for p in ours(PACKAGE):
        src = room_of_file(p)
        if src not in RANK:
            continue
        for m in imports(p):
            dst = room(m)
            if dst and dst != src and dst in RANK and RANK[dst] >= RANK[src]:
                upward.append(f"{p.relative_to(ROOT)} imports {m}")
    assert upward == []


@pytest.mark.parametrize("folder", PURE_FOLDERS)
def test_the_sans_io_core_reads_no_clock_and_opens_no_socket(folder):
    checked = 0
    for p in ours(PACKAGE / folder):
        if str(p.relative_to(PACKAGE)) in SHELLS:
            continue
        found = {m.split(".")[0] for m in imports(p)} & FORBIDDEN_IN_CORE
        assert not found, f"{p.relative_to(ROOT)} imports {found}"
        checked += 1
    assert checked >= 3, f"companion/{folder}/ should hold the core's modules"


@pytest.mark.parametrize("name", PURE_MODULES)
def test_the_pure_modules_outside_the_core_folders_read_no_clock(name):
    found = {m.split(".")[0] for m in imports(PACKAGE / name)} & FORBIDDEN_IN_CORE
    assert not found, f"{name} imports {found}"


def test_no_companion_module_but_the_command_wiring_imports_the_sim():
    offenders = {str(p.relative_to(ROOT)): sorted(m for m in imports(p) if m.startswith(("sim", "companion.sim")))
                 for p in ours(PACKAGE) if room_of_file(p) not in SIM_WIRING | {"sim"}}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_replay_does_not_import_the_fly_shell_or_a_command():
    for p in ours(PACKAGE / "replay"):
        assert not {m for m in imports(p) if m.startswith(("companion.flight.shell", "companion.commands"))}, p


def test_the_sim_imports_only_the_shared_modules_of_the_companion():
    allowed = {"companion.world.geometry", "companion.world.geodesy", "companion.world.mission", "companion.link.url",
               "companion.link.udp", "companion.link.codec"}
    for p in ours(ROOT / "sim"):
        used = {m for m in imports(p) if (m == "companion" or m.startswith("companion.")) and
                not m.startswith("companion.sim")}
        assert used <= allowed, f"{p.name} imports {used - allowed}"


def test_the_rules_see_a_forbidden_import(tmp_path):
    """The checks above parse what they claim to: a module that imports a clock and an upper layer is caught."""
    bad = tmp_path / "bad.py"
    bad.write_text("import time\n\ndef f():\n    from companion.commands.cli import main\n"
                   "from companion.world import geometry\n")
    found = imports(bad)
    assert {"time", "companion.commands.cli", "companion.world.geometry"} <= found
    assert room("companion.commands.cli") == "commands"
    typed = tmp_path / "typed.py"
    typed.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from companion.planner import planner\n")
    assert "companion.planner.planner" in imports(typed)
    assert "companion.planner.planner" not in imports(typed, runtime_only=True)


def module_name(path: Path) -> str:
    """companion/world/geometry/__init__.py -> companion.world.geometry; sim/shell.py -> companion.sim.shell."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    parts = ["companion", *parts] if parts[0] == "sim" else parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_no_import_circle():
    """No module imports, at any depth, one that imports it back (mission.py and qgc.py once did): each layer
    of the world can be read, and tested, from the bottom up."""
    # a type named under `if TYPE_CHECKING:` is no import at run time: a strategy may name the Planner it serves
    graph = {module_name(p): {m for m in imports(p, runtime_only=True) if is_module(m)}
             for p in ours(PACKAGE) + ours(ROOT / "sim")}
    try:
        tuple(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as err:
        pytest.fail(f"import circle: {' -> '.join(err.args[1])}")


# what two commands share (argument groups, the built-in sim's wiring, the mission protocol's session); cli.py is
# the dispatcher
SHARED_COMMAND_MODULES = {"options", "builtin", "mission_link"}


def test_a_command_imports_no_other_command_only_the_shared_modules():
    folder = PACKAGE / "commands"
    commands = {p.stem for p in folder.glob("*.py")} - SHARED_COMMAND_MODULES - {"__init__", "cli"}
    assert {"plan", "fly", "sim", "bench", "replay"} <= commands

    def commands_imported(path: Path) -> set[str]:
        return {m.split(".")[2] for m in imports(path) if m.startswith("companion.commands.")}

    for p in sorted(folder.glob("*.py")):
        if p.stem != "cli":
            assert commands_imported(p) <= SHARED_COMMAND_MODULES, f"{p.relative_to(ROOT)} imports a command"
    # and the dispatcher knows every command (by name: it imports only the one a command line names)
    from companion.commands.cli import COMMANDS

    assert {module.split(".")[2] for module in COMMANDS.values()} == commands
