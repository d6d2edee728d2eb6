"""companion: a MAVLink offboard companion with the hybrid APF + local A* planner of Chen, Li and Wang (2019).

The built-in simulated autopilot is `companion.sim`. Its source lives in the repository's top-level `sim/`
folder (the layout users asked for); an install maps it under this package so that no generic top-level
`sim` module lands in site-packages. Run from a source checkout (pytest's `pythonpath = ["."]`, or
`python -m companion` in the checkout) the same name resolves to `sim/` through the finder below.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path


def __getattr__(name: str) -> str:
    """`companion.__version__`, the installed distribution's, looked up when asked for: importlib.metadata costs
    about as much as the interpreter's own start, which every command but `--version` would pay for nothing."""
    if name != "__version__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib.metadata  # noqa: PLC0415 - only `companion --version` and the tests ask

    try:
        return importlib.metadata.version("companion")
    except importlib.metadata.PackageNotFoundError:  # a source checkout that was never installed
        return "0+unknown"


class _SourceSimFinder:
    """Resolve `companion.sim` to the checkout's `sim/` when this package runs from its source folder (a meta
    path finder needs only find_spec: importlib.abc's base class would import importlib.resources for nothing)."""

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
    sys.meta_path.insert(0, _SourceSimFinder(_source_sim))  # first: before an editable install of another checkout
