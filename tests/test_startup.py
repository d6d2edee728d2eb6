"""A fast start (issue 21 item 5): each command imports what it uses and no more, in a fresh process.

`companion --version` loads no command and none of the heavy packages; a command line loads the module of the
command it names and no other command's; `companion plan` neither MAVSDK, pymavlink, the sim, the flight's
shell nor matplotlib; a flight without --plot no matplotlib. Every check runs in a subprocess (what a command
imports is what a fresh interpreter holds after it) and opens no socket. The times are tools/bench_startup.py's
(docs/bench-startup.md): no test here reads a clock.
"""

import json
import subprocess
import sys

import pytest

from companion.commands.cli import COMMANDS
from tests.conftest import MISSIONS, ROOT
from tests.test_design import SHARED_COMMAND_MODULES

FIG6 = str(MISSIONS / "paper-fig6.json")
HEAVY = ("numba", "llvmlite", "pydantic", "numpy", "pymavlink", "mavsdk", "grpc", "matplotlib", "importlib.metadata")
# after the code given: a JSON list of the companion modules and the HEAVY packages this interpreter holds
LOADED = ("\nimport json as _json, sys as _sys\n"
          f"print(_json.dumps(sorted(m for m in _sys.modules if m.startswith('companion') or m in {HEAVY!r})))\n")


def loaded_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + LOADED], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return set(json.loads(out.stdout.splitlines()[-1]))


def main_of(*argv: str) -> str:
    """`companion ARGV...` in process, as the console script runs it; its exit code kept in `code`."""
    return ("from companion.commands.cli import main\n"
            f"try:\n    code = main({list(argv)!r})\nexcept SystemExit as stop:\n    code = stop.code\n"
            "assert code == 0, code\n")


def test_version_loads_no_command_and_none_of_the_heavy_packages():
    loaded = loaded_after(main_of("--version"))
    assert {m for m in loaded if m.startswith("companion.commands.")} == {"companion.commands.cli"}
    # importlib.metadata is in HEAVY for `import companion` alone: --version itself must look the version up
    assert loaded & set(HEAVY) == {"importlib.metadata"}


def test_importing_companion_costs_no_version_lookup_and_the_version_is_still_there():
    assert loaded_after("import companion") == {"companion"}
    assert loaded_after("import companion\nassert companion.__version__") >= {"importlib.metadata"}


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_a_command_line_imports_its_own_command_and_no_other(name):
    loaded = loaded_after(main_of(name, "--help"))
    commands = {m.rsplit(".", 1)[1] for m in loaded if m.startswith("companion.commands.")}
    assert commands - {"cli"} - SHARED_COMMAND_MODULES == {COMMANDS[name].rsplit(".", 1)[1]}


def test_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "companion", "--help"], capture_output=True, text=True, cwd=ROOT,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert all(f"    {name}" in out.stdout for name in COMMANDS)


def test_plan_loads_the_planner_and_the_mission_model_and_nothing_of_the_flight():
    loaded = loaded_after(main_of("plan", FIG6, "-q"))
    assert {"pydantic", "numpy", "companion.planner.offline", "companion.world.mission"} <= loaded
    for unused in ("mavsdk", "grpc", "pymavlink", "matplotlib", "companion.plot", "companion.world.qgc"):
        assert unused not in loaded, f"`companion plan` of a .json mission imports {unused}"
    for folder in ("companion.sim", "companion.flight", "companion.link.relay", "companion.bench", "companion.replay",
                   "companion.view"):
        assert not {m for m in loaded if m == folder or m.startswith(folder + ".")}, folder


def test_plan_of_a_qgc_plan_loads_its_reader():
    """The other side of the lazy import in world/load.py: a .plan still reads, through qgc.py and pymavlink."""
    loaded = loaded_after(main_of("plan", str(MISSIONS / "qgc-box.plan"), "-q"))
    assert {"companion.world.qgc", "pymavlink"} <= loaded


def test_a_flight_without_plot_does_not_import_matplotlib():
    """Everything `companion fly` loads before its link opens: the command, the mission, the flight's shell with
    its machine and planner (kernels warmed up), MAVSDK's modules the shell imports, the built-in sim's shell."""
    code = main_of("fly", "--help") + (
        "from companion.commands import fly\n"
        "from companion.commands.cli import build_parser\n"
        "from companion.commands.options import warm_up_astar\n"
        "from companion.flight.machine import MachineOptions\n"
        "from companion.flight.shell import Flight, FlyOptions\n"
        "from companion.outputs import Verbosity\n"
        "from companion.world.load import load_mission\n"
        "import companion.commands.builtin, companion.sim.shell, mavsdk.logging, mavsdk.asyncio\n"
        "import mavsdk.asyncio.plugins.action\n"
        f"args = build_parser(['fly']).parse_args(['fly', {FIG6!r}, '--no-log'])\n"
        "assert fly.problems(args) == [] and args.plot is None\n"
        "mission = load_mission(args.mission)\n"
        "warm_up_astar(mission.planner.algorithm, Verbosity.QUIET)\n"
        "Flight(mission, FlyOptions(url='', machine=MachineOptions(where='the built-in sim'), log=None,\n"
        "                           mission_file=args.mission))\n")
    loaded = loaded_after(code)
    assert {"mavsdk", "companion.flight.shell", "companion.sim.shell", "companion.planner.planner"} <= loaded
    assert "matplotlib" not in loaded and "companion.plot" not in loaded


def test_the_process_s_own_command_line_skips_the_last_collections_and_a_caller_s_does_not():
    """main() of the console script freezes what is left when its command ends (the interpreter's last garbage
    collections over numba's and pydantic's objects were a third of `companion plan`'s time); main(argv) called
    by a program that goes on (a test, a script) must leave that program's garbage collector as it was."""
    code = ("import gc, sys\nfrom companion.commands.cli import main\n"
            "assert main(['schema', '--table']) == 0 and gc.get_freeze_count() == 0\n"
            "sys.argv = ['companion', 'schema', '--table']\n"
            "assert main() == 0 and gc.get_freeze_count() > 0\n")
    assert "companion.world.mission" in loaded_after(code)
