"""companion: a MAVLink offboard companion with the hybrid APF + local A* planner of Yang et al.

The built-in simulated autopilot is `companion.sim`. Its source lives in the repository's top-level `sim/`
folder (the layout users asked for); an install maps it under this package so that no generic top-level
`sim` module lands in site-packages. Run from a source checkout (pytest's `pythonpath = ["."]`, or
`python -m companion` in the checkout) the same name resolves to `sim/` through the finder below.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.metadata
import sys
from pathlib import Path

try:
    __version__ = importlib.metadata.version("companion")
except importlib.metadata.PackageNotFoundError:  # a source checkout that was never installed
    __version__ = "0+unknown"


class _SourceSimFinder(importlib.abc.MetaPathFinder):
    """Resolve `companion.sim` to the checkout's `sim/` when this package runs from its source folder."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder

    def find_spec(self, fullname, path=None, target=None):  # noqa: ANN001 - the import system's signature
        if fullname != "companion.sim":
            return None
        return importlib.util.spec_from_file_location(
            fullname, self.folder / "__init__.py", submodule_search_locations=[str(self.folder)])


_here = Path(__file__).resolve().parent
_source_sim = _here.parent / "sim"
if not (_here / "sim").is_dir() and (_source_sim / "__init__.py").is_file() \
        and not any(isinstance(f, _SourceSimFinder) for f in sys.meta_path):
    import importlib.util

    sys.meta_path.insert(0, _SourceSimFinder(_source_sim))  # before an editable install's finder (another checkout)
