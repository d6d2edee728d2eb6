"""What `pip install .` gives a user on a companion computer: the names, the entry points, the metadata."""

import json
import subprocess
import sys
import tomllib
import zipfile

import pytest

from companion import __version__
from companion.commands.cli import main
from tests.conftest import MISSIONS, ROOT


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


def test_plan_loads_neither_mavsdk_nor_the_sim_nor_matplotlib():
    """What cli.py's docstring promises: the offline commands run where MAVSDK's binary cannot (and start fast)."""
    script = ("import sys; from companion.commands.cli import main; code = main(['plan', sys.argv[1]]); "
              "print(sorted(m for m in ('mavsdk', 'companion.sim.shell', 'companion.flight.shell', 'matplotlib') "
              "if m in sys.modules)); sys.exit(code)")
    out = subprocess.run([sys.executable, "-c", script, str(MISSIONS / "paper-fig6.json")], capture_output=True,
                         text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.splitlines()[-1] == "[]"
