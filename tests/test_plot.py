"""The figures explain every mark they draw; every command takes the same --plot formats and says where it wrote."""

import contextlib
import io
import json
import math
import re
from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from companion import plot  # noqa: E402
from companion.commands.cli import main  # noqa: E402
from companion.outputs import PLOT_SUFFIXES  # noqa: E402
from companion.plot import MODE_COLOURS, draw_map  # noqa: E402
from companion.replay.load import load_log, make_setup  # noqa: E402
from companion.replay.rerun import rerun  # noqa: E402
from companion.world.load import load_mission  # noqa: E402
from tests.conftest import MISSIONS  # noqa: E402


def legend_of(mission_name: str) -> list[str]:
    fig, ax = plt.subplots()
    draw_map(ax, load_mission(MISSIONS / f"{mission_name}.json"))
    labels = ax.get_legend_handles_labels()[1]
    plt.close(fig)
    return labels


def test_the_legend_names_the_low_obstacles_and_the_inflation_outline():
    labels = legend_of("forest")  # one tree is below the flight altitude
    assert any(lb.startswith("below the flight altitude (10 m)") for lb in labels)
    assert any(lb.startswith("inflated by radius + margin (1.50 m)") for lb in labels)
    assert "obstacle (sensed in flight)" in labels and not any(lb.startswith("known obstacle") for lb in labels)


def test_the_legend_names_hatched_known_obstacles_only_when_the_map_has_them():
    assert any(lb.startswith("known obstacle") for lb in legend_of("survey-tour"))
    assert not any(lb.startswith("below the flight") for lb in legend_of("paper-fig6"))


@pytest.mark.parametrize("suffix", PLOT_SUFFIXES)
def test_plan_writes_each_plot_format_and_prints_the_real_path(tmp_path, monkeypatch, capsys, suffix):
    monkeypatch.chdir(tmp_path)
    assert main(["plan", str(MISSIONS / "open-leg.json"), "--plot", f"out/fig{suffix}"]) == 0
    written = tmp_path / "out" / f"fig{suffix}"
    assert written.stat().st_size > 1000
    assert f"plot: {written.resolve()}" in capsys.readouterr().out


def test_every_command_refuses_the_same_unknown_plot_format(tmp_path, capsys):
    for argv in (["plan", str(MISSIONS / "open-leg.json")], ["fly", str(MISSIONS / "open-leg.json"), "--no-log"],
                 ["replay", str(MISSIONS.parent / "tests" / "data" / "paper-fig6-px4.tlog")]):
        assert main([*argv, "--plot", str(tmp_path / "fig.jpg")]) == 2, argv
        err = capsys.readouterr().err
        assert "--plot" in err and ".png" in err and "Traceback" not in err, err


def test_a_moving_obstacle_is_drawn_where_it_starts_with_its_way_dashed():
    labels = legend_of("moving-crossing")
    assert "moving obstacle, where it is at t = 0" in labels and "its way (back and forth)" in labels
    assert not any(lb.startswith("obstacle (sensed") for lb in labels)  # nothing stands still in it
    assert not any(lb.startswith("moving") for lb in legend_of("paper-fig6"))


# -- each plot kind says what its run did (issue 22, item 4) -------------------------------------------------------

class Drawn:
    """What a figure says, read from the figure object before it is saved: the title over the map, the map's legend
    and its flown-track lines (north, east points) by colour."""

    def __init__(self, fig):
        ax = fig.axes[0]
        self.title = ax.get_title()
        legend = ax.get_legend()
        self.legend = [t.get_text() for t in legend.get_texts()] if legend else []
        self.orange = [list(zip(ln.get_ydata(), ln.get_xdata(), strict=True)) for ln in ax.get_lines()
                       if ln.get_color() == MODE_COLOURS["A*"] and len(ln.get_xdata()) > 1]

    def counts(self) -> set[int]:
        """Every count of cells the figure quotes, in any words."""
        text = " | ".join([self.title, *self.legend])
        number = r"(\d{1,3}(?:,\d{3})+|\d+)"  # 2495 or 2,495
        found = re.findall(rf"{number} cells|cells expanded {number}", text)
        return {int(n.replace(",", "")) for pair in found for n in pair if n}


def read_figures(mp: pytest.MonkeyPatch) -> list[Drawn]:
    """The figures the commands draw from now on, read as each is saved (companion.plot.save writes every one)."""
    figures = []
    real = plot.save

    def keep(fig, out, *args, **kwargs):
        figures.append(Drawn(fig))
        return real(fig, out, *args, **kwargs)

    mp.setattr(plot, "save", keep)
    return figures


@pytest.fixture
def drawn(monkeypatch):
    return read_figures(monkeypatch)


def title_says(title: str, path_m: float, clearance_m: float, astar_runs: int, cells_expanded: int) -> None:
    assert f"path {path_m:.1f} m" in title and f"min clearance {clearance_m:.2f} m" in title, title
    assert f"A* runs {astar_runs}, cells expanded {cells_expanded}" in title, title


@pytest.mark.parametrize("known", [False, True], ids=["sensed", "known-map"])
def test_the_plan_plot_quotes_the_plan_once_and_says_known_only_with_a_known_map(tmp_path, capsys, drawn, known):
    argv = ["plan", str(MISSIONS / "paper-fig6.json"), "--json", "--plot", str(tmp_path / "plan.png")]
    assert main(argv + (["--known-map"] if known else [])) == 0
    result = json.loads(capsys.readouterr().out.splitlines()[0])
    (fig,) = drawn
    title_says(fig.title, result["path_length_m"], result["min_clearance_m"], result["astar_runs"],
               result["cells_expanded"])
    assert fig.counts() == {result["cells_expanded"]}  # the grey area's legend quotes no second count
    assert "cells A* expanded" in fig.legend
    assert ("known obstacle (on the map before take-off)" in fig.legend) is known
    assert ("obstacle (sensed in flight)" in fig.legend) is not known


@pytest.fixture(scope="module", params=[False, True], ids=["sensed", "known-map"])
def flown(request, tmp_path_factory):
    """paper-fig6 flown in the built-in sim with a log, a report and a plot; the figures of the flight and of its
    replay, the report, the replay's summary, and the flight machine re-run from the log (its record)."""
    known = request.param
    out = tmp_path_factory.mktemp("known" if known else "sensed")
    with pytest.MonkeyPatch.context() as mp:
        figures = read_figures(mp)
        argv = ["fly", str(MISSIONS / "paper-fig6.json"), "--speedup", "max", "--log", str(out / "f.tlog"),
                "--report", str(out / "report.json"), "--plot", str(out / "fly.png")]
        assert main(argv + (["--known-map"] if known else [])) == 0
        with contextlib.redirect_stdout(io.StringIO()) as printed:
            assert main(["replay", str(out / "f.tlog"), "--json", "--plot", str(out / "replay.png")]) == 0
    log = load_log(out / "f.tlog")
    machine = rerun(log, make_setup(log, None, None)).machine
    report = json.loads((out / "report.json").read_text())
    return SimpleNamespace(known=known, fly=figures[0], replay=figures[1], report=report,
                           summary=json.loads(printed.getvalue()), machine=machine)


@pytest.mark.flight
def test_the_fly_plot_title_has_the_reports_path_clearance_and_one_count(flown):
    r = flown.report
    title_says(flown.fly.title, r["path_length_m"], r["min_clearance_m"], r["astar_runs"], r["cells_expanded"])
    assert flown.fly.counts() == {r["cells_expanded"]} and "cells A* expanded" in flown.fly.legend


@pytest.mark.flight
def test_the_replay_plot_title_has_the_summarys_figures_and_one_count(flown):
    f = flown.summary["flight"]
    title_says(flown.replay.title, f["path_length_m"], f["min_clearance_m"], f["astar_runs"], f["cells_expanded"])
    assert flown.replay.counts() == {f["cells_expanded"]} and "cells A* expanded" in flown.replay.legend


@pytest.mark.flight
@pytest.mark.parametrize("kind", ["fly", "replay"])
def test_a_flown_plot_says_known_only_for_a_known_map_flight(flown, kind):
    legend = getattr(flown, kind).legend
    assert ("known obstacle (on the map before take-off)" in legend) is flown.known, legend
    assert ("obstacle (sensed in flight)" in legend) is not flown.known, legend


@pytest.mark.flight
@pytest.mark.parametrize("kind", ["fly", "replay"])
def test_flown_a_star_starts_where_a_star_took_over_the_path_not_where_the_vehicle_was_then(flown, kind):
    """The planner commits ~10 m ahead: when it switched to A* the vehicle was still flying APF's committed path.
    The orange stretch starts at the reference where A* took over (the planner's trace), not at the vehicle."""
    rec, trace = flown.machine.record, flown.machine.planner.stats.trace
    t_switch, *vehicle_then, _ = next(p for p in rec.track if p[3] == "A*")  # the record's mode as it passed
    took_over = next((x, y) for x, y, mode in trace if mode == "A*")
    assert math.dist(vehicle_then, took_over) > 5.0  # the gap the old colouring drew wrong
    orange = getattr(flown, kind).orange
    assert orange, "no A* stretch drawn"
    first = orange[0][0]  # the point the first orange stretch leaves from
    assert math.dist(first, took_over) < 1.0, (first, took_over)
    # and nothing before that was drawn orange: every orange point is at least as far along the track
    along = [math.dist(vehicle_then, p) for line in orange for p in line]
    assert min(along) > 4.0


def test_a_cut_back_stretch_the_vehicle_never_flew_does_not_colour_the_way_it_flew_instead():
    """The planner's trace after a cut-back: APF committed 0..10 m north, a reading blocked it at 5 m, A* went east
    from there. The vehicle flew north to 5 m, then east: APF then A*, whatever the mode was as it passed; the hold
    on the way stays a hold."""
    apf = [(float(x), 0.0, "APF") for x in range(11)]
    a_star = [(5.0, 0.0, "A*")] + [(5.0, float(y), "A*") for y in range(1, 8)] + [(5.0, 8.0, "DONE")]
    track = [(t, x + 0.1, 0.0, "A*" if t > 2 else "APF") for t, x in enumerate(range(6))]  # A* from 2 m: committed
    track += [(6 + t, 5.0, y + 0.1, "HOLD" if t == 3 else "A*") for t, y in enumerate(range(1, 9))]
    modes = plot.modes_as_produced(track, apf + a_star, None, reach_m=30.0)
    assert modes == ["APF"] * 6 + ["A*"] * 3 + ["HOLD"] + ["A*"] * 4  # the DONE point: A* produced it
    # with the setpoints as sent (here 0.1 m ahead of the vehicle), each track point takes the last one's mode
    setpoints = [(t - 0.05, x + 0.1, y + 0.1) for t, x, y, _ in track]
    assert plot.modes_as_produced(track, apf + a_star, setpoints, reach_m=30.0) == modes
