"""companion.api, the module a script imports: docs/api.md's script runs as written and prints what the page
says, the examples of the module's docstring run, every public name is documented and typed, and the repr
of each result fits a screen.

Everything runs in process with no socket: the planner offline, the replay on tests/data's log.
"""

import doctest
import inspect
import re
import socket
from contextlib import redirect_stdout
from io import StringIO

import pytest

import companion.api as api
from companion.planner import Planner
from tests.conftest import ROOT

PAGE = ROOT / "docs" / "api.md"
BLOCK = re.compile(r"^```(python|text)\n(.*?)^```", re.S | re.M)
SCREEN = (6, 120)  # a repr that fits a screen: at most this many lines, of at most this many characters


def _no_socket(*args, **kwargs):
    raise AssertionError("an example of the API opened a socket: the API's examples run offline")


def examples() -> list[tuple[str, str | None]]:
    """(code, what it prints or None) of each python block of the page, in order: the text block after a python
    block is its output."""
    blocks = BLOCK.findall(PAGE.read_text())
    out = []
    for i, (kind, body) in enumerate(blocks):
        if kind == "python":
            after = blocks[i + 1] if i + 1 < len(blocks) else None
            out.append((body, after[1] if after and after[0] == "text" else None))
    return out


@pytest.fixture
def offline(monkeypatch):
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(socket, "socket", _no_socket)


def test_the_pages_script_runs_and_prints_what_the_page_quotes(offline):
    found = examples()
    assert len(found) >= 4, "docs/api.md: plan a mission, step the planner (by hand, with cast_scan), read a log"
    namespace: dict = {"__name__": "docs_api"}
    for n, (code, quoted) in enumerate(found, 1):
        printed = StringIO()
        with redirect_stdout(printed):
            exec(compile(code, f"docs/api.md block {n}", "exec"), namespace)  # noqa: S102 - the page's own code
        if quoted is not None:
            assert printed.getvalue() == quoted, \
                f"docs/api.md block {n} prints something else now: quote what it prints:\n{printed.getvalue()}"


def test_the_pages_examples_use_the_api_for_each_task():
    code = "\n".join(c for c, _ in examples())
    for name in ("load_mission", "run_offline", "Planner", "RangeScan", "load_log", "rerun", "summary"):
        assert re.search(rf"from companion\.api import .*\b{name}\b", code), f"docs/api.md never imports {name}"


def test_the_module_docstrings_examples_run(offline):
    result = doctest.testmod(api, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 8 and result.failed == 0


def test_every_public_name_is_documented_on_the_page_and_in_the_module():
    page, doc = PAGE.read_text(), api.__doc__
    assert sorted(api.__all__) == sorted(set(api.__all__))
    for name in api.__all__:
        assert getattr(api, name) is not None
        assert f"`{name}" in page, f"docs/api.md does not describe {name}"
        assert f"`{name}" in doc, f"companion.api's docstring does not describe {name}"


def test_every_public_name_is_re_exported_not_re_implemented():
    """One implementation of each thing: each name is the object of the module that holds it."""
    assert all(getattr(api, name).__module__ != "companion.api" for name in api.__all__)
    # and nothing but __all__ is offered (no stray helper a script might come to rely on)
    offered = {k for k, v in vars(api).items() if not k.startswith("_") and not inspect.ismodule(v)}
    assert offered == set(api.__all__)


@pytest.mark.parametrize("name", [n for n in api.__all__ if inspect.isfunction(getattr(api, n))])
def test_every_public_function_has_a_docstring_and_type_hints(name):
    fn = getattr(api, name)
    assert inspect.getdoc(fn), f"{name} has no docstring"
    sig = inspect.signature(fn)
    untyped = [p for p, v in sig.parameters.items() if v.annotation is inspect.Parameter.empty]
    assert untyped == [], f"{name}: parameters without a type hint: {untyped}"
    assert sig.return_annotation is not inspect.Signature.empty, f"{name} has no return type hint"


def test_planner_step_is_typed_and_documented():
    sig = inspect.signature(Planner.step)
    assert all(v.annotation is not inspect.Parameter.empty for k, v in sig.parameters.items() if k != "self")
    assert sig.return_annotation is not inspect.Signature.empty and inspect.getdoc(Planner.step)


def fits_a_screen(text: str) -> bool:
    lines = text.splitlines()
    return len(lines) <= SCREEN[0] and max(map(len, lines)) <= SCREEN[1]


@pytest.fixture(scope="module")
def replayed():
    log = api.load_log(ROOT / "tests" / "data" / "paper-fig6-px4.tlog")
    setup = api.make_setup(log, None, None)
    return log, setup, api.rerun(log, setup)


def test_the_repr_of_a_plan_fits_a_screen_and_names_its_figures():
    result = api.run_offline(api.load_mission(ROOT / "missions" / "paper-fig6.json"))
    text = repr(result)
    assert fits_a_screen(text), text
    assert f"path=<{len(result.path)} points>" in text and f"cells_expanded={result.cells_expanded}" in text
    assert f"path_length_m={result.path_length_m:.3f}" in text and "reached=True" in text


def test_the_repr_of_an_unreached_plan_says_why():
    result = api.run_offline(api.load_mission(ROOT / "missions" / "paper-fig6.json"), max_steps=10)
    text = repr(result)
    assert fits_a_screen(text) and "reached=False" in text and repr(result.failure) in text


def test_the_repr_of_a_loaded_log_fits_a_screen(replayed):
    log, setup, _ = replayed
    assert len(log.records) > 9000
    assert fits_a_screen(repr(log).replace(str(log.path), log.path.name)), repr(log)  # the path: its own line
    assert f"records=<{len(log.records)} over" in repr(log) and "skipped=<0 gaps>" in repr(log)
    assert fits_a_screen(repr(setup)) and "mission='paper-fig6'" in repr(setup), repr(setup)


def test_the_repr_of_a_rerun_fits_a_screen_and_says_how_it_ended(replayed):
    _, _, flight = replayed
    text = repr(flight)
    assert fits_a_screen(text), text
    assert "ending=<finished, exit 0>" in text and f"setpoints_checked={flight.setpoints_checked}" in text
    assert "divergence=None" in text


def test_load_log_takes_a_path_as_text_and_finds_its_sidecar():
    log = api.load_log(str(ROOT / "tests" / "data" / "paper-fig6-px4.tlog"))
    assert api.make_setup(log, None, None).sidecar


def test_the_repr_of_the_planners_stats_fits_a_screen(replayed):
    stats = replayed[2].machine.planner.stats  # a whole flight's: hundreds of trace points and the scanned mask
    assert fits_a_screen(repr(stats)), repr(stats)
    assert f"cells_expanded={stats.cells_expanded}" in repr(stats)
