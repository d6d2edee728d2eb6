"""The collector and the start-up: what every long run of the process does with the objects its imports made.

The start-up's objects (the imports', numba's typing registries, LLVM's bindings, pydantic's, MAVSDK's:
~140,000 when a plan or a flight starts) live as long as the process. Each full collection walks them all:
in a flight, with the event loop and the setpoint stream stopped for 100 ms at each one; in `companion plan`,
0.25-0.43 s of a 2 km world's run. Frozen (`gc.freeze`), they are out of every collection's walk.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def start_up_spared() -> Iterator[Callable[[], None]]:
    """Inside: no cyclic collection until `loaded()` is called (numba imported, the kernels loaded; for a flight,
    MAVSDK too), then every
    object made so far frozen (`gc.freeze`: out of every collection's walk) until the block ends; after it,
    the collector as it was (unfrozen, enabled).

    The start-up's objects (the imports', numba's typing registries, LLVM's bindings: ~140,000 when the run
    starts) live as long as the process. Made with the collector on, they cost two full collections and some
    twenty of the middle generation while they are made, and each full collection of the run walks them
    again: 0.25-0.43 s of collections in a 2.9-4.5 s `companion plan` of the 2 km world on a loaded 2-core
    machine, 0.04-0.09 s with this (gc.callbacks, 2026-12-24; docs/bench-worlds.md). A caller that set its
    collector up itself (disabled, or objects frozen) is left alone; one that plans or flies in process
    (main(argv), tests) gets its own collector back as it was."""
    if not gc.isenabled() or gc.get_freeze_count():
        yield lambda: None
        return
    frozen = False

    def loaded() -> None:
        nonlocal frozen
        if not frozen:
            frozen = True
            gc.freeze()
            gc.enable()

    gc.disable()
    try:
        yield loaded
    finally:
        if frozen:
            gc.unfreeze()
        gc.enable()
