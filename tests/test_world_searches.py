"""companion/bench/world_searches.py (run by tools/bench_world_searches.py): one search on a world's full known
map by our A*, pyastar2d and our D* Lite."""

import json
import math
import subprocess
import sys

import pytest

from companion.bench import world_searches as searches
from companion.bench.peers import missing
from companion.bench.worlds import square
from tests.conftest import ROOT


@pytest.fixture(scope="module")
def world_250(tmp_path_factory):
    path = tmp_path_factory.mktemp("w") / "square-250.json"
    path.write_text(json.dumps(square(250.0, 3)))
    return str(path)


def test_astar_and_dstar_lite_find_paths_of_one_length_before_and_after_the_cut(world_250):
    a = searches.one(world_250, "astar")
    d = searches.one(world_250, "dstar", a["cut"])  # the same cut, as the script hands it over
    assert a["cut"] == d["cut"] and a["cut_cells_changed"] == d["cut_cells_changed"] > 0
    # shortest paths of equal cost, priced through the cell centres: within a cell of each other
    assert math.isclose(a["first_path_m"], d["first_path_m"], abs_tol=0.5)
    assert math.isclose(a["cut_path_m"], d["cut_path_m"], abs_tol=0.5)
    assert d["cut_expanded"] < d["first_expanded"]  # the repair costs less than the first plan
    for r in (a, d):
        assert r["base_rss_mib"] <= r["grid_rss_mib"] <= r["peak_rss_mib"]


def test_pyastar2d_is_run_on_the_same_grid_or_skipped_with_a_note(world_250):
    ours = searches.one(world_250, "astar")
    r = searches.one(world_250, "pyastar2d", ours["cut"])
    if missing("pyastar2d"):
        assert "not installed" in r["skipped"]
        assert "pyastar2d skipped" in searches.notes([{**r, "algorithm": "pyastar2d"}])[0]
    else:  # it cuts corners and prices a diagonal as a straight move: no shorter under our costs
        assert r["first_path_m"] >= ours["first_path_m"] - 1e-9 and r["cut_path_m"] >= ours["cut_path_m"] - 1e-9


def test_bad_sizes_are_refused_in_one_line():
    tool = ROOT / "tools" / "bench_world_searches.py"
    out = subprocess.run([sys.executable, str(tool), "--sizes", "50", "--no-docs"], capture_output=True, text=True,
                         timeout=120)
    err = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(err) == 1 and "--sizes" in err[0]
