"""What `pip install .` gives a user on a companion computer: the names, the entry points, the metadata."""

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from companion import __version__
from companion.commands.cli import main
from tests.conftest import MISSIONS, ROOT

# one compiled-kernel call in a fresh process (the smallest function: a compile of a second, not of the search)
KERNEL_CALL = ("from companion.planner import astar\n"
               "kernel = astar.compiled()\n"
               "assert kernel is not None and kernel.jit._clamp(5, 3) == 2\n"
               "print(kernel.jit.CACHE)")
# the same of the jump point search's kernel, in a process that searched nothing with A* first (a bench may not)
JPS_KERNEL_CALL = ("from companion.planner import jps\n"
                   "kernel = jps.compiled()\n"
                   "assert kernel is not None and kernel.jit._sign(-3) == -1\n"
                   "print(kernel.jit.CACHE)")


def numba_files(folder) -> set:
    return {p for p in folder.rglob("*") if p.suffix in (".nbi", ".nbc")}


def run_kernel(tmp_path, call: str = KERNEL_CALL, **env: str) -> tuple[subprocess.CompletedProcess, Path]:
    """A kernel's call (KERNEL_CALL) on a copy of the package (as an install holds it: no cache of earlier runs
    beside it); a second call in the same tmp_path reuses the copy."""
    installed = tmp_path / "site-packages"
    if not (installed / "companion").is_dir():
        shutil.copytree(ROOT / "companion", installed / "companion", ignore=shutil.ignore_patterns("__pycache__"))
        shutil.copytree(ROOT / "sim", installed / "companion" / "sim", ignore=shutil.ignore_patterns("__pycache__"))
    environ = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    environ.update(HOME=str(tmp_path / "home"), PYTHONPATH=str(installed), **env)
    out = subprocess.run([sys.executable, "-c", call], capture_output=True, text=True, cwd=tmp_path,
                         env=environ, timeout=300)
    return out, installed / "companion"


def test_version_flag_prints_the_installed_version(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.strip() == f"companion {__version__}"
    assert __version__ == tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]


def test_python_dash_m_companion_is_the_same_command_line():
    out = subprocess.run([sys.executable, "-m", "companion", "--version"], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == f"companion {__version__}"


def test_license_file_matches_the_metadata():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT"
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    assert any(dep.startswith("pyserial") for dep in project["dependencies"])  # README's serial example


def test_the_wheel_installs_the_sim_as_companion_sim_and_no_top_level_sim(tmp_path):
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", str(ROOT), "-w", str(tmp_path)],
                           capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = tmp_path.glob("companion-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert top == {"companion", f"companion-{__version__}.dist-info"}, top
    assert "companion/sim/shell.py" in names and "companion/__main__.py" in names
    # every module of the source tree is installed: a new folder must be named in pyproject's packages
    source = {f"companion/{p.relative_to(ROOT / 'companion').as_posix()}" for p in (ROOT / "companion").rglob("*.py")}
    assert source - set(names) == set()
    assert any(n.endswith("licenses/LICENSE") for n in names)


def test_bench_skips_the_schema_beside_the_missions_with_a_note(tmp_path, capsys):
    (tmp_path / "mission.schema.json").write_text((MISSIONS / "schema" / "mission.schema.json").read_text())
    (tmp_path / "open-leg.json").write_text((MISSIONS / "open-leg.json").read_text())
    files = [str(tmp_path / "mission.schema.json"), str(tmp_path / "open-leg.json")]
    code = main(["bench", "--runs", "1", "--json", *files])
    out, err = capsys.readouterr()
    assert code == 0
    assert "skipping" in err and "mission.schema.json" in err and "JSON Schema" in err
    rows = [json.loads(line) for line in out.splitlines()]
    assert rows and {r["mission"] for r in rows} == {"open-leg"}


@pytest.mark.parametrize("where", ["home", "xdg", "numba"])
def test_the_compiled_kernel_caches_outside_the_package(where, tmp_path):
    # issue 22.1: numba cached beside the module, in site-packages/companion/planner/__pycache__; a later
    # `pip install -e` left that folder behind as a namespace package, and `companion --version` failed
    pytest.importorskip("numba")
    folder = {"home": tmp_path / "home" / ".cache" / "companion" / "numba",
              "xdg": tmp_path / "xdg" / "companion" / "numba", "numba": tmp_path / "own"}[where]
    env = {"xdg": {"XDG_CACHE_HOME": str(tmp_path / "xdg")}, "numba": {"NUMBA_CACHE_DIR": str(folder)}}.get(where, {})
    out, package = run_kernel(tmp_path, **env)
    assert out.returncode == 0 and out.stdout.strip() == "True", out.stderr[-2000:]
    assert not numba_files(package)  # nothing written into the package
    assert {p.suffix for p in numba_files(folder)} == {".nbi", ".nbc"}


def test_without_a_writable_cache_folder_the_kernel_compiles_and_caches_nowhere(tmp_path):
    pytest.importorskip("numba")
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")  # XDG_CACHE_HOME a file: no folder can be made under it
    out, package = run_kernel(tmp_path, XDG_CACHE_HOME=str(blocker))
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr[-2000:]
    assert not numba_files(tmp_path)  # neither in the package nor anywhere else


def test_the_jump_point_search_kernel_caches_outside_the_package_too(tmp_path):
    pytest.importorskip("numba")
    folder = tmp_path / "home" / ".cache" / "companion" / "numba"
    out, package = run_kernel(tmp_path, JPS_KERNEL_CALL)
    assert out.returncode == 0 and out.stdout.strip() == "True", out.stderr[-2000:]
    assert not numba_files(package)
    assert {p.suffix for p in numba_files(folder)} == {".nbi", ".nbc"}


def test_a_second_process_loads_the_kernel_from_the_cache_and_compiles_nothing(tmp_path):
    """Issue 21 item 5: "numba loaded from its cache". NUMBA_DEBUG_CACHE says what each process did with it: the
    first saves the kernel's index and data, the second only loads them."""
    pytest.importorskip("numba")
    first, _ = run_kernel(tmp_path, NUMBA_DEBUG_CACHE="1")
    second, _ = run_kernel(tmp_path, NUMBA_DEBUG_CACHE="1")
    assert first.returncode == 0 and second.returncode == 0, second.stderr[-2000:]
    assert "data saved" in first.stdout + first.stderr
    said = second.stdout + second.stderr
    assert "data loaded" in said and "saved" not in said, said[-2000:]
