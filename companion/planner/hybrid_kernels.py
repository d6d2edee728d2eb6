"""The hybrid step's compiled kernels (`_hybrid_numba.py`), found once, and the switch back to their reference.

The numpy code they replace stays where it was (`apf.repulsion`, `ObstacleMemory._see_through`) as the
reference the tests hold them to, run for run (tests/test_hybrid_kernels.py), and as the fallback where numba
is missing. COMPANION_PURE_ASTAR=1 turns every compiled path off (this one and the A* kernel);
COMPANION_PURE_HYBRID=1 this one alone; `use_reference` does it inside one process (a before/after bench).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from types import ModuleType

import numpy as np

from companion.planner.astar import numba_cache_dir

_kernel: ModuleType | None | bool = False  # False: not looked for yet
_reference = False  # `use_reference` in force


def hybrid_kernel() -> ModuleType | None:
    """The compiled kernels' module, or None: numba missing, a switch set, or inside `use_reference`."""
    global _kernel
    if _reference:
        return None
    if _kernel is False:
        _kernel = None
        if os.environ.get("COMPANION_PURE_ASTAR", "") != "1" and os.environ.get("COMPANION_PURE_HYBRID", "") != "1":
            numba_cache_dir()
            try:
                from companion.planner import _hybrid_numba  # noqa: PLC0415 - numba: only when a planner runs
            except ImportError:
                pass
            else:
                _kernel = _hybrid_numba
    return _kernel  # type: ignore[return-value]


@contextlib.contextmanager
def use_reference() -> Iterator[None]:
    """Inside: the numpy reference, whatever is installed."""
    global _reference
    before, _reference = _reference, True
    try:
        yield
    finally:
        _reference = before


def warm_up() -> None:
    """Compile the kernels now, or load them from numba's cache (as `astar.warm_up` does the A* kernel's): the
    first call of each costs a second or more, which must not fall at the first scan of a flight."""
    kernel = hybrid_kernel()
    if kernel is None:
        return
    occ, pts, none = np.zeros((3, 3), dtype=bool), np.array([[0.5, 0.5]]), np.zeros(1, dtype=np.int64)
    xs, f = np.array([0.5, 1.5]), np.zeros(1)
    kernel.repulsion(occ, 0, 0, 0.0, 0.0, 1.0, 1.5, 1.5, 2.0, 1.0, 2.0)
    kernel.stamp_discs(occ.copy(), 0, 0, 3, 3, 0.0, 0.0, 1.0, pts, 1.0)
    kernel.discs_within(0, 0, 3, 3, 0.0, 0.0, 1.0, pts, 1.0)
    kernel.polyline_free(occ, 0, 0, 3, 3, 0.0, 0.0, 1.0, xs, xs)
    kernel.see_through_apply(np.zeros((1, 3, 3), dtype=np.int8), none, none, none, np.zeros((1, 2), dtype=np.int64),
                             f, f, f, np.ones(1), 0.0, 1.0, 6, 2.0, 0.1, 1.0, 0.3, pts, 0.0, 0.0, 3, 3, 1)
    kernel.mark_returns(np.zeros((1, 1, 3, 3), dtype=bool), np.zeros((1, 1, 3, 3), dtype=np.int8), pts, 0.0, 0.0,
                        1.0, 3, 3, 0, 0, 3, 2, 6, True)
