"""NAV_LOITER_UNLIM last: the vehicle holds there for good, as both autopilots fly it, so the companion reaches it
and ends handing the vehicle the autopilot's hold (exit 0, the report saying so) rather than landing; an
--on-finish given on the command line wins. Against the built-in sim, socket-bound: one flavour by default."""

import json
import warnings

import pytest

from companion.commands.cli import main
from tests.test_items import UNLIM, WP, Z, load, wpl


def unlimited(tmp_path):
    return wpl(tmp_path, (WP, Z, (20, 0), 12), (UNLIM, Z, (20, 15), 12))


@pytest.mark.flight
@pytest.mark.parametrize("given, ends, flavour", [(None, "holding in", "ardupilot"),
                                                  pytest.param("land", "landed and disarmed", "ardupilot",
                                                               marks=pytest.mark.slow),  # as every other mission
                                                  pytest.param(None, "holding in", "px4", marks=pytest.mark.slow)])
def test_a_mission_ending_in_an_unlimited_loiter_ends_holding_there_unless_told_otherwise(tmp_path, capsys, given,
                                                                                           ends, flavour):
    path = unlimited(tmp_path)
    report = tmp_path / "r.json"
    args = ["fly", str(path), "-q", "--no-log", "--report", str(report), "--autopilot", flavour]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(args + (["--on-finish", given] if given else []))
    r = json.loads(report.read_text())
    assert code == 0 and r["reached"] and r["waypoints_reached"] == 2, r["reason"]
    assert r["on_finish"] == (given or "hold")
    assert ends in r["vehicle_state"], r["vehicle_state"]


def test_convert_writes_the_unlimited_loiter_back(tmp_path):
    first = load(unlimited(tmp_path))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for a, b in [(unlimited(tmp_path), "u.json"), ("u.json", "u.plan"), ("u.plan", "u2.waypoints")]:
            assert main(["convert", str(tmp_path / a), str(tmp_path / b)]) == 0
    for name in ("u.json", "u.plan", "u2.waypoints"):
        m = load(tmp_path / name)
        assert m.finish == "hold" and len(m.waypoints) == len(first.waypoints), name
