"""Bad output paths and bad numbers on the command line: one line naming the flag, exit 2, before any work.

No sockets: every command here must refuse before it would open one (the work itself is replaced by a
function that fails the test if it is ever reached).
"""

import argparse
import os

import pytest

from companion import outputs
from companion.commands import bench, cli
from companion.commands import sim as sim_command
from companion.outputs import PLOT_SUFFIXES, check_writable, write_text_whole
from companion.planner import offline
from tests.conftest import MISSIONS

FIG6 = str(MISSIONS / "paper-fig6.json")


def never(*args, **kwargs):
    raise AssertionError("the work ran although the command line was bad")


@pytest.fixture
def not_a_folder(tmp_path):
    """A regular file, so FILE/x.png cannot be written whoever we are (root writes into chmod 555 folders)."""
    path = tmp_path / "a-file"
    path.write_text("keep me\n")
    return path


def refused(capsys, code, flag, path):
    """Exit 2, one line on stderr naming the flag and the path, no traceback."""
    out, err = capsys.readouterr()
    assert code == cli.ExitCode.BAD_INPUT
    assert err.startswith(f"companion: error: {flag} {path}: ")
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


# -- check_writable ----------------------------------------------------------------------------

def test_a_file_in_an_existing_or_creatable_folder_is_writable(tmp_path):
    assert check_writable("--out", str(tmp_path / "x.json")) is None
    assert check_writable("--out", str(tmp_path / "new" / "deeper" / "x.json")) is None
    assert not (tmp_path / "new").exists()  # the check creates nothing
    assert os.listdir(tmp_path) == []  # and leaves no temporary file behind


def test_an_existing_file_is_writable_and_left_untouched(not_a_folder):
    assert check_writable("--out", str(not_a_folder)) is None
    assert not_a_folder.read_text() == "keep me\n"


def test_a_parent_that_is_a_file_is_refused_with_flag_path_and_why(not_a_folder):
    target = not_a_folder / "sub" / "x.png"
    assert check_writable("--plot", str(target)) == \
        f"--plot {target}: cannot write there: {not_a_folder} is not a directory"


def test_an_existing_folder_is_refused(tmp_path):
    assert check_writable("--out", str(tmp_path)) == f"--out {tmp_path}: cannot write there: {tmp_path} is a directory"


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_refused(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir(mode=0o555)
    try:
        problem = check_writable("--out", str(folder / "x.json"))
    finally:
        folder.chmod(0o755)
    assert problem is not None and problem.startswith(f"--out {folder / 'x.json'}: cannot write there: {folder}")


def test_only_the_given_suffixes_in_any_case(tmp_path):
    assert check_writable("--plot", str(tmp_path / "x.PNG"), PLOT_SUFFIXES) is None
    assert check_writable("--plot", str(tmp_path / "x.pdf"), PLOT_SUFFIXES) is None
    assert check_writable("--plot", "x.txt", PLOT_SUFFIXES) == \
        "--plot x.txt: cannot write file type '.txt': name it *.png, *.svg or *.pdf"
    assert "without a type" in check_writable("--plot", str(tmp_path), PLOT_SUFFIXES)


# -- the commands ------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["sub/x.png", "x.txt", "x"])
def test_plan_refuses_a_bad_plot_before_planning(monkeypatch, capsys, tmp_path, not_a_folder, name):
    monkeypatch.setattr(offline, "run_offline", never)
    target = not_a_folder / name if name.endswith(".png") else tmp_path / name
    code = cli.main(["plan", FIG6, "--plot", str(target)])
    refused(capsys, code, "--plot", target)
    assert not target.exists()


def test_plan_plot_names_the_folder_that_is_a_file(monkeypatch, capsys, not_a_folder):
    monkeypatch.setattr(offline, "run_offline", never)
    target = not_a_folder / "x.png"
    err = refused(capsys, cli.main(["plan", FIG6, "--plot", str(target)]), "--plot", target)
    assert f"{not_a_folder} is not a directory" in err


@pytest.mark.parametrize("where", ["file-as-folder", "directory"])
def test_schema_refuses_an_unwritable_out(capsys, tmp_path, not_a_folder, where):
    target = not_a_folder / "schema.json" if where == "file-as-folder" else tmp_path
    refused(capsys, cli.main(["schema", "--out", str(target)]), "--out", target)
    assert not_a_folder.read_text() == "keep me\n"


def test_schema_creates_a_missing_folder(capsys, tmp_path):
    target = tmp_path / "missions" / "schema.json"
    assert cli.main(["schema", "--out", str(target)]) == cli.ExitCode.OK
    assert target.read_text().startswith("{")
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("runs", ["0", "-1", "two"])
def test_bench_refuses_runs_below_one(monkeypatch, capsys, runs):
    monkeypatch.setattr(bench, "bench_mission", never)
    with pytest.raises(SystemExit) as exit_:
        cli.main(["bench", FIG6, "--runs", runs])
    assert exit_.value.code == cli.ExitCode.BAD_INPUT
    err = capsys.readouterr().err
    assert "argument --runs:" in err.splitlines()[-1] and "Traceback" not in err


def test_sim_refuses_an_unwritable_truth_before_it_starts(monkeypatch, capsys, not_a_folder):
    monkeypatch.setattr(sim_command, "_serve", never)  # no sim, no sockets
    target = not_a_folder / "truth.json"
    err = refused(capsys, cli.main(["sim", "--duration", "1", "--truth", str(target)]), "--truth", target)
    assert "link" not in err


def test_sim_and_fly_refuse_a_known_moving_obstacle_in_one_line_before_any_socket(monkeypatch, capsys, tmp_path):
    import json

    from companion.flight import shell as flight_shell

    monkeypatch.setattr(sim_command, "_serve", never)  # no sim, no sockets
    monkeypatch.setattr(flight_shell.Flight, "run", never)
    doc = json.loads((MISSIONS / "moving-crossing.json").read_text())
    doc["world"]["obstacles"][0]["known"] = True
    path = tmp_path / "moving.json"
    path.write_text(json.dumps(doc))
    for argv in (["sim", "--mission", str(path), "--duration", "1"], ["fly", str(path), "--no-log"]):
        assert cli.main(argv) == cli.ExitCode.BAD_INPUT, argv
        err = capsys.readouterr().err
        assert err.startswith("companion") and f"{path}: $.world.obstacles[0].known: a moving obstacle cannot be" in err
        assert err.count("\n") == 1 and "Traceback" not in err


# -- abbreviations -----------------------------------------------------------------------------

@pytest.mark.parametrize("argv, abbreviated", [
    (["fly", FIG6, "--auto", "px4", "--no-log"], "--auto px4"),  # would have been --autopilot px4
    (["plan", FIG6, "--known"], "--known"),  # would have been --known-map
    (["bench", FIG6, "--run", "1"], "--run 1"),  # would have been --runs 1
])
def test_an_abbreviated_flag_is_refused_in_one_line_before_any_work(monkeypatch, capsys, argv, abbreviated):
    from companion.flight import shell as flight_shell

    monkeypatch.setattr(offline, "run_offline", never)
    monkeypatch.setattr(flight_shell.Flight, "run", never)
    monkeypatch.setattr(bench, "bench_rows", never)
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == cli.ExitCode.BAD_INPUT
    err = capsys.readouterr().err
    assert err.splitlines()[-1] == f"companion: error: unrecognized arguments: {abbreviated}"
    assert err.count("error") == 1 and "Traceback" not in err


def test_no_parser_of_the_command_line_takes_an_abbreviation():
    """Every command's parser says so itself (argparse's default is to take them), so a new command cannot forget."""
    parser = cli.build_parser()
    (commands,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(commands.choices) == {"plan", "schema", "convert", "sim", "fly", "replay", "bench", "mission", "guard"}
    parsers = {"companion": parser, **commands.choices}
    for name, p in list(parsers.items()):  # a command's own actions (mission upload, mission download)
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                parsers |= {f"{name} {sub}": q for sub, q in action.choices.items()}
    assert "mission upload" in parsers
    assert [name for name, p in parsers.items() if p.allow_abbrev] == []


# -- one form for every error: `companion: error: ...`, the flag's own name ------------------------------

def test_replay_of_a_missing_log_says_error_in_the_one_form(capsys, tmp_path):
    missing = tmp_path / "nope.tlog"
    assert cli.main(["replay", str(missing)]) == cli.ExitCode.BAD_INPUT
    assert capsys.readouterr().err == f"companion: error: {missing}: no such file\n"


def test_sim_refuses_bad_input_in_the_one_form(monkeypatch, capsys):
    monkeypatch.setattr(sim_command, "_serve", never)  # no sim, no sockets
    assert cli.main(["sim", "--home", "47.39"]) == cli.ExitCode.BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith("companion: error: --home ") and err.count("\n") == 1


def test_convert_names_its_output_argument_not_a_metavar(capsys, tmp_path):
    target = tmp_path / "fig6.gif"
    err = refused(capsys, cli.main(["convert", FIG6, str(target)]), "output", target)
    assert "OUT" not in err and "name it *.json, *.plan or *.waypoints" in err


def test_convert_refuses_a_plan_that_would_drop_an_obstacle_sensed_in_flight(capsys, tmp_path):
    target = tmp_path / "fig6.plan"
    code = cli.main(["convert", FIG6, str(target), "--home", "47.397742,8.545594,488"])
    err = refused(capsys, code, "output", target)
    assert "1 obstacle(s)" in err and "(large box)" in err and "--drop-unknown-obstacles" in err
    assert not target.exists()  # nothing written: converted back, it would fly straight through the box
    assert cli.main(["convert", FIG6, str(target), "--home", "47.397742,8.545594,488",
                     "--drop-unknown-obstacles"]) == cli.ExitCode.OK
    assert target.exists() and "not known before take-off (large box)" in capsys.readouterr().err


@pytest.mark.parametrize("args, problem", [
    (["--latency", "50000"], "--latency 50000 ms: must be at most 10000 ms"),
    (["--jitter", "-5"], "--jitter -5 ms: must be at least 0 ms"),
    (["--loss-up", "2"], "--loss-up 2: must be at most 1"),
    (["--loss", "2"], "--loss 2: must be at most 1"),
    (["--blackout", "10:0"], "--blackout duration 0 s: must be above 0 s"),
])
def test_an_out_of_range_fault_flag_is_named_with_its_unit(monkeypatch, capsys, args, problem):
    monkeypatch.setattr(sim_command, "_serve", never)
    for command in (["fly", FIG6, "--no-log"], ["sim"]):
        assert cli.main([*command, *args]) == cli.ExitCode.BAD_INPUT
        err = capsys.readouterr().err
        assert err == f"companion: error: {problem}\n", command


def test_a_report_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    """A SIGTERM storm at a flight's end (500 a second) left an empty report 1 time in 4 (the write cut by the
    process's death); now the old file, or the new one, never half of one."""
    path = tmp_path / "r.json"
    write_text_whole(path, '{"old": 1}\n')
    def full_disk(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(outputs.os, "replace", full_disk)
    with pytest.raises(OSError):
        write_text_whole(path, '{"new": 2}\n')
    monkeypatch.undo()
    assert path.read_text() == '{"old": 1}\n' and [p.name for p in tmp_path.iterdir()] == ["r.json"]
    write_text_whole(path, '{"new": 2}\n')
    assert path.read_text() == '{"new": 2}\n'
    fifo = tmp_path / "pipe"  # what is not a regular file is written in place, never renamed over
    os.mkfifo(fifo)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    write_text_whole(fifo, "through\n")
    assert os.read(reader, 64) == b"through\n" and fifo.is_fifo()
    os.close(reader)
