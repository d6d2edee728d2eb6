"""What the console tells a pilot: the output levels (-q, default, -v), each line's level, waiting that is
never silent, and no figure that is not so (issue 22, items 5, 8 and 10).

No flight here (tests/test_fly.py flies them): the classification, the faults' description and the commands'
flags are checked on their own, the compile notice with a kernel that is slow on purpose.
"""

import argparse
import time

import pytest

from companion.commands import bench, cli, options
from companion.outputs import Verbosity, clearance_text, describe_faults, verbosity_of, without_stamp
from companion.planner import astar
from companion.world.mission import Faults, FaultWindow, LinkFaults, PositionJump
from tests.conftest import MISSIONS

FIG6 = str(MISSIONS / "paper-fig6.json")


# -- which line at which level --------------------------------------------------------------------

@pytest.mark.parametrize("line", [
    "A* run 7: path blocked by a new reading, from (67.7, 30.2) to (71.9, 27.5)",
    "D* Lite run 2: path blocked by a new reading, from (67.7, 30.2) to (71.9, 27.5)",
    "A* to local goal (71.0, 35.1)",
    "t=31.60s a new reading blocks the path ahead: cut back to (67.8, 22.8)",  # the planner's stamp, as it is today
    "a new reading blocks the path ahead: cut back to (67.8, 22.8)",  # and as (t_s, text) will give it
    "no path from the reference (3.0, 4.0): planning from the vehicle",
    "t=0.00s waypoint reached: APF again",
    "vehicle mode TAKEOFF",
])
def test_the_planners_reasoning_is_printed_with_v_only(line):
    assert verbosity_of(line, waypoints=1) is Verbosity.VERBOSE


@pytest.mark.parametrize("line", [
    "connecting to the built-in sim ...", "arming ...", "taking off to 10 m ...",
    "offboard control in OFFBOARD: flying 1 waypoint(s)",
    "t=25.80s obstacle within one step ahead at (67.7, 38.2)",  # it changes the plan: APF to A*
    "t=33.80s past the obstacle at (71.1, 16.2): APF again",
    "no path from (1.0, 2.0) to (3.0, 4.0): holding for up to 5 scans, for readings to clear what blocks it",
    "obstacle readings stale (no reading for 1.2 s): holding at (3.0, 4.0)",
    "WARNING: the vehicle armed outside the mission's bounds [[0, 0], [10, 10]]",
    "vehicle CRITICAL: Geofence breached",
    "COLLISION: the vehicle touches box at (1.0, 2.0) while flying",
    "waypoint 1/2 reached at (50.0, 0.0)",
    "last waypoint reached at (98.5, 10.0)",
    "landing ...",
])
def test_what_a_pilot_needs_is_printed_by_default(line):
    assert verbosity_of(line, waypoints=2) is Verbosity.NORMAL


def test_each_arrival_is_printed_once_by_default():
    # a 2-waypoint mission: the planner says the first, the flight machine the last (the planner's "2/2" is -v)
    assert verbosity_of("waypoint 1/2 reached at (50.0, 0.0)", 2) is Verbosity.NORMAL
    assert verbosity_of("waypoint 2/2 reached at (99.0, 10.0)", 2) is Verbosity.VERBOSE
    assert verbosity_of("last waypoint reached at (98.5, 10.0)", 2) is Verbosity.NORMAL


def test_with_on_finish_return_the_start_is_no_waypoint_of_the_mission():
    # the planner counts the start as waypoint 2/2 of a 1-waypoint mission, the machine says "last waypoint" again
    line = "last waypoint reached at (98.6, 10.0): returning to the start (0.0, 99.0) round what the planner knows"
    assert verbosity_of(line, 1, "return") is Verbosity.NORMAL
    assert verbosity_of("waypoint 1/1 reached at (99.0, 10.0)", 1, "return") is Verbosity.VERBOSE
    assert verbosity_of("waypoint 2/2 reached at (0.0, 99.0)", 1, "return") is Verbosity.VERBOSE
    assert verbosity_of("last waypoint reached at (0.3, 98.6)", 1, "return") is Verbosity.VERBOSE  # "back at the start"
    assert verbosity_of("back at the start: landing ...", 1, "return") is Verbosity.NORMAL


def test_the_planners_stamp_is_taken_off_and_nothing_else():
    assert without_stamp("t=31.60s a new reading blocks the path ahead") == "a new reading blocks the path ahead"
    assert without_stamp("t=2s x") == "x"
    assert without_stamp("the link was silent for 1.0 s") == "the link was silent for 1.0 s"


# -- -q and -v on every command ---------------------------------------------------------------------

@pytest.mark.parametrize("argv", [["fly", FIG6], ["plan", FIG6], ["replay", "x.tlog"], ["sim"], ["bench", FIG6]])
def test_every_command_takes_q_and_v_and_not_both(argv, capsys):
    parser = cli.build_parser()
    assert parser.parse_args(argv).verbosity is Verbosity.NORMAL
    assert parser.parse_args([*argv, "-q"]).verbosity is Verbosity.QUIET
    assert parser.parse_args([*argv, "--verbose"]).verbosity is Verbosity.VERBOSE
    with pytest.raises(SystemExit):
        parser.parse_args([*argv, "-q", "-v"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_plan_prints_the_summary_by_default_and_the_planners_reasoning_with_v(capsys):
    assert cli.main(["plan", FIG6]) == 0
    default = capsys.readouterr().out.splitlines()
    assert default[0].startswith("paper-fig6 [hybrid]: reached") and len(default) == 3
    assert cli.main(["plan", FIG6, "-v"]) == 0
    verbose = capsys.readouterr().out.splitlines()
    assert verbose[-3:] == default[:2] + verbose[-1:] and any(line.startswith("A* run 1: ") for line in verbose)
    assert not any(line.startswith("t=") for line in verbose)



def test_a_flight_past_no_obstacle_says_so_instead_of_an_infinite_clearance(capsys):
    assert cli.main(["plan", str(MISSIONS / "loiter-jump.plan")]) == 0
    summary = capsys.readouterr().out
    assert "min clearance none (no obstacle on the way)" in summary and "inf" not in summary
    assert [clearance_text(None), clearance_text(1.234)] == ["n/a", "1.23 m"]
    # a near miss says so: under the radius and margin the planner keeps (0.5 + 1.0 m by default)
    assert clearance_text(0.531, 1.5) == "0.53 m (inside the 1.50 m the planner keeps: radius and safety margin)"
    assert clearance_text(1.79, 1.5) == "1.79 m" and clearance_text(float("inf"), 1.5).startswith("none")

# -- waiting is never silent --------------------------------------------------------------------

def test_a_slow_compile_of_the_astar_kernel_is_announced_before_it_starts(monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(astar, "warm_up", lambda: (calls.append(time.monotonic()), time.sleep(0.4)))
    monkeypatch.setattr(options, "COMPILE_NOTICE_S", 0.05)
    options.warm_up_astar("hybrid", Verbosity.NORMAL)
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "compiling the A* kernel (first run only) ..." and err[1].startswith("compiled the A* kernel in")
    assert len(calls) == 1
    options.warm_up_astar("hybrid", Verbosity.QUIET)  # -q: the summary and errors only
    assert capsys.readouterr().err == ""


def test_a_kernel_from_the_cache_and_apf_alone_say_nothing(monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(astar, "warm_up", lambda: calls.append(1))
    options.warm_up_astar("hybrid", Verbosity.VERBOSE)
    options.warm_up_astar("apf", Verbosity.VERBOSE)  # APF never runs A*: nothing to compile
    assert calls == [1] and capsys.readouterr().err == ""


def test_a_failed_compile_is_raised_on_the_commands_thread(monkeypatch):
    def broken() -> None:
        raise RuntimeError("numba broke")

    monkeypatch.setattr(astar, "warm_up", broken)
    with pytest.raises(RuntimeError, match="numba broke"):
        options.warm_up_astar("astar", Verbosity.NORMAL)


def test_bench_progress_is_one_line_per_step_when_stderr_is_no_terminal(capsys):
    for k in (1, 2, 3):
        bench.progress(f"{k}/3 missions", last=k == 3)
    assert capsys.readouterr().err == "1/3 missions\n2/3 missions\n3/3 missions\n"  # capsys: not a terminal


# -- the faults, in words and units --------------------------------------------------------------

def test_no_faults_are_described_as_none():
    assert describe_faults(None) == "" and describe_faults(Faults()) == ""


def test_the_faults_are_described_with_their_units():
    faults = Faults(seed=3, uplink=LinkFaults(loss=0.1, latency=0.05), downlink=LinkFaults(jitter=0.02),
                    blackouts=[FaultWindow(at=20, duration=5)], position_jumps=[PositionJump(at=9, offset=(1, 2, 0))],
                    sensor_noise=0.3)
    assert describe_faults(faults) == ("uplink loss 10% latency 50 ms, downlink jitter 20 ms, blackout at 20 s for "
                                       "5 s, GPS jump at 9 s by (1, 2, 0) m, range noise 0.3 m (seed 3)")


def test_the_latency_and_jitter_flags_are_milliseconds():
    p = argparse.ArgumentParser()
    options.add_fault_arguments(p)
    f = options.faults_from_args(p.parse_args(["--latency", "50", "--jitter", "10"]), None)
    assert f.uplink.latency == f.downlink.latency == 0.05 and f.uplink.jitter == 0.01
