"""pytest plugin: the fault/attack matrix, collected from the tests themselves.

Two ways for a test to add a row (columns: case, injected, expected, observed, data lost):

* the ``fault_case`` fixture, for a test that measures what happened::

      def test_crc_flood(fault_case):
          ...                                   # inject, run, measure
          fault_case("CRC flood", injected="3 SENSOR frames with byte 0 flipped",
                     expected="FAIL_SAFE, fail-safe current", observed=f"{state.name}, {i1} A",
                     data_lost="none")
          assert ...

  ``observed`` is the value the test measured (never a constant); the row is recorded when the
  fixture is called, and the test's outcome (passed / failed) is added when it ends, so a row whose
  assertions failed says so.
* the ``matrix`` marker, a decorator for an existing test whose body stays as it is::

      @pytest.mark.matrix(case="sensor timeout", injected="no SENSOR frame for 3 periods",
                          expected="DEGRADED then FAIL_SAFE", data_lost="none")

  Its ``observed`` column is the verdict of the test's own assertions ("as expected (assertions
  held)", or the first line of the failure). ``{name}`` fields in the texts are filled from the
  test's parameters (``case="implausible {case}"``). A test that calls ``fault_case`` adds only
  the rows it records, its marker (if any) gives none.
* ``tests/matrix_registry.py`` names tests to mark the same way without touching their files.

At the end of the session the rows are written to ``results/fault-matrix.json`` under the rootdir
(``--fault-matrix PATH`` changes it; nothing is written when no row was collected). Rows of tests
that did not run in this session are kept from the existing file, so running one test file updates
its rows only; ``tools/fault_matrix.py`` renders the file into ``docs/safety.md``.
Registration: ``pytest_plugins = ["matrix_plugin"]`` in ``tests/conftest.py``.
"""

from __future__ import annotations

import enum
import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import pytest

__all__ = ["FaultCase", "MatrixRow"]

MATRIX_KEY = pytest.StashKey["MatrixStore"]()
DEFAULT_PATH = "results/fault-matrix.json"
SCHEMA = "mrhil.fault-matrix/1"


@dataclass
class MatrixRow:
    """One row of the matrix; ``outcome`` is the test's (passed / failed / error / skipped)."""

    case: str
    injected: str
    expected: str
    observed: str
    data_lost: str
    test: str
    outcome: str = "not finished"
    source: str = "fixture"  # "fixture" (observed measured) or "marker" (observed = the verdict)


class FaultCase(Protocol):
    """The ``fault_case`` fixture: call it once per row with what the test measured."""

    def __call__(self, case: str, injected: str, expected: str, observed: object,
                 data_lost: str = "none") -> None: ...


class MatrixStore:
    """The rows of this session, by test node id."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows: dict[str, list[MatrixRow]] = {}
        self.ran: set[str] = set()

    def add(self, row: MatrixRow) -> None:
        self.rows.setdefault(row.test, []).append(row)

    def finish(self, nodeid: str, outcome: str, failure: str) -> None:
        if outcome == "skipped":  # not run here (e.g. no vcan0): keep what an earlier run found
            self.rows.pop(nodeid, None)
            return
        for row in self.rows.get(nodeid, []):
            row.outcome = outcome
            if row.source == "marker":
                row.observed = "as expected (assertions held)" if outcome == "passed" else failure
        self.ran.add(nodeid)

    def write(self) -> None:
        """Merge with the existing file (rows of tests not run now are kept) and replace it atomically."""
        if not self.rows:
            return
        kept: list[dict[str, str]] = []
        try:
            old = json.loads(self.path.read_text(encoding="utf-8"))
            kept = [r for r in old.get("rows", []) if r.get("test") not in self.ran | set(self.rows)]
        except (OSError, ValueError, AttributeError):
            kept = []
        rows = kept + [asdict(r) for rs in self.rows.values() for r in rs]
        rows.sort(key=lambda r: (r["case"].lower(), r["test"]))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".fault-matrix.", dir=self.path.parent)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump({"schema": SCHEMA, "rows": rows}, fh, indent=1, sort_keys=True)
            fh.write("\n")
        os.replace(tmp, self.path)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--fault-matrix", default=None, metavar="PATH",
                     help=f"where the fault/attack matrix is written (default: <rootdir>/{DEFAULT_PATH})")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "matrix(case, injected, expected, data_lost='none'): a row of the fault/attack matrix "
        "(tests/matrix_plugin.py); observed = the test's verdict",
    )
    opt = config.getoption("--fault-matrix")
    path = Path(opt) if opt else Path(str(config.rootpath)) / DEFAULT_PATH
    config.stash[MATRIX_KEY] = MatrixStore(path)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the tests named in ``tests/matrix_registry.py`` (a decorator on the test wins)."""
    from matrix_registry import REGISTRY

    for item in items:
        texts = REGISTRY.get(item.nodeid.split("[", 1)[0])
        if texts is not None and item.get_closest_marker("matrix") is None:
            item.add_marker(pytest.mark.matrix(**texts))


def _fill(text: str, item: pytest.Item) -> str:
    """``text`` with ``{param}`` fields filled: scalars and enums by value/name, others by the test id."""
    spec = getattr(item, "callspec", None)
    params = getattr(spec, "params", {})

    def show(v: object) -> object:
        if isinstance(v, enum.Enum):
            return v.name
        return v if isinstance(v, (str, int, float)) else getattr(spec, "id", v)

    try:
        return str(text).format(**{k: show(v) for k, v in params.items()})
    except (KeyError, IndexError, ValueError):
        return str(text)


@pytest.fixture
def fault_case(request: pytest.FixtureRequest) -> FaultCase:
    """Record a matrix row (case, injected, expected, observed, data lost) for this test."""
    store = request.config.stash[MATRIX_KEY]
    item = request.node

    def record(case: str, injected: str, expected: str, observed: object, data_lost: str = "none") -> None:
        store.add(MatrixRow(_fill(case, item), _fill(injected, item), _fill(expected, item), str(observed),
                            _fill(data_lost, item), item.nodeid))

    return record


def _failure_line(report: pytest.TestReport) -> str:
    text = getattr(report, "longreprtext", "") or str(report.longrepr or "")
    for line in text.splitlines():
        if line.startswith("E "):
            return "NOT as expected: " + line[1:].strip()[:160]
    return "NOT as expected: " + (text.strip().splitlines() or ["failed"])[-1][:160]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    outcome = yield
    report: pytest.TestReport = outcome.get_result()
    store = item.config.stash[MATRIX_KEY]
    if report.when == "setup":
        marker = item.get_closest_marker("matrix")
        if marker is not None and "fault_case" not in getattr(item, "fixturenames", ()):
            kw = dict(marker.kwargs)
            names = ("case", "injected", "expected", "data_lost")
            kw.update(zip(names, marker.args, strict=False))
            defaults = {"case": item.name, "injected": "", "expected": "", "data_lost": "none"}
            texts = [_fill(kw.get(k, defaults[k]), item) for k in names]
            store.add(MatrixRow(texts[0], texts[1], texts[2], "", texts[3], item.nodeid, source="marker"))
        if report.failed or report.skipped:
            store.finish(item.nodeid, "error" if report.failed else "skipped", _failure_line(report))
    elif report.when == "call":
        state = "passed" if report.passed else ("skipped" if report.skipped else "failed")
        store.finish(item.nodeid, state, _failure_line(report))


def pytest_sessionfinish(session: pytest.Session) -> None:
    session.config.stash[MATRIX_KEY].write()
