"""The companion's memory over a long flight (issue 23 item 8): what a flight keeps stays bounded whatever its
length, and the LLVM pages `companion fly` lets go before take-off come back when LLVM runs again. Socket-free,
no flight: the numbers a flight reaches are measured by tools/soak.py (docs/soak-hour.md)."""

import sys
from pathlib import Path

import numpy as np
import pytest

from companion.commands.fly import release_llvm_pages
from companion.planner import astar, hybrid_kernels

LINUX = Path("/proc/self/smaps").exists()


def llvm_mappings() -> list[dict]:
    """This process's mappings of llvmlite's library: perms, Rss and Private_Dirty (kB)."""
    out: list[dict] = []
    for line in Path("/proc/self/smaps").read_text().splitlines():
        head = line.split()
        if not head[0].endswith(":"):
            out.append({"perms": head[1], "path": head[5] if len(head) > 5 else ""})
        elif head[0] in ("Rss:", "Private_Dirty:"):
            out[-1][head[0]] = int(head[1])
    return [m for m in out if "llvmlite" in m["path"]]


@pytest.mark.skipif(not LINUX, reason="/proc/self/smaps: Linux only")
def test_the_llvm_pages_let_go_come_back_when_llvm_compiles_and_the_kernels_answer_as_before():
    astar.warm_up()
    hybrid_kernels.warm_up()
    if "llvmlite.binding" not in sys.modules:
        pytest.skip("numba is not loaded (not installed, or COMPANION_PURE_ASTAR / COMPANION_PURE_HYBRID set)")
    grid = np.zeros((40, 40), dtype=bool)
    grid[5:35, 20] = True  # a wall with a way round at either end
    before = astar.astar_compiled(grid, (20, 5), (20, 35))
    assert before.path is not None
    written = {(m["perms"], m["Rss:"]) for m in llvm_mappings() if m["Private_Dirty:"]}

    assert release_llvm_pages() > 0
    # what the process wrote into LLVM's library (its relocations, its data) is never let go
    assert {(m["perms"], m["Rss:"]) for m in llvm_mappings() if m["Private_Dirty:"]} == written
    # the loaded kernels answer as before, and LLVM itself runs again (a new function compiled): its code comes
    # back from the file
    after = astar.astar_compiled(grid, (20, 5), (20, 35))
    assert (after.path, after.cost, after.expanded) == (before.path, before.cost, before.expanded)
    numba = pytest.importorskip("numba")

    @numba.njit(cache=False)
    def twice(x):
        return 2 * x

    assert twice(21) == 42
    assert release_llvm_pages() > 0  # (and can go again)


def test_without_numba_loaded_nothing_is_let_go(monkeypatch):
    monkeypatch.delitem(sys.modules, "llvmlite.binding", raising=False)
    assert release_llvm_pages() == 0
