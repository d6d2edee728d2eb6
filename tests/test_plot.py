"""The figures explain every mark they draw; every command takes the same --plot formats and says where it wrote."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from companion.commands.cli import main  # noqa: E402
from companion.outputs import PLOT_SUFFIXES  # noqa: E402
from companion.plot import draw_map  # noqa: E402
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
