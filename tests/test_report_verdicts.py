"""The paper report's verdicts, each checked against the rule that produces it from the row's classes.

The report (``plant_sim.analysis.report.generate_report``) runs once per configuration in a module
fixture: the reduced ``--quick`` configuration and the tiny one of ``test_analysis_report``. The
classes each verdict rests on are what the report recorded: every sweep's ``data/<name>/classes.csv``,
the gain map's ``data/gains/gains.json``, and the class of every single case it ran (captured as
``ReportRunner.case`` returns it; those are otherwise only in the rows' free text). The rules are
written here from their documentation (``report_claims``' docstring and the rows' own wording), not by
calling ``report_claims``:

- scores: over the swept values inside a claim's range, the paper-chaotic part scores ``strict``
  (our class is ``chaotic``) and ``criterion`` (``chaotic`` or ``quasi-periodic``); the paper-periodic
  part scores both as ``period-N``; each figure is the smaller of the parts present;
- verdict from scores: *reproduces* if strict >= 90 %; *partly* if strict >= 60 % or criterion >= 70 %;
  otherwise *does not*;
- single-case claims: see each ``_rule_*`` below.

The verdicts of the quick configuration are pinned as well (:data:`QUICK_VERDICTS`), after checking by
hand that the rule gives them from the recorded classes (the evidence is beside each).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from test_analysis_report import TINY

from plant_sim.analysis.report import ReportConfig, generate_report
from plant_sim.analysis.report_runner import ReportRunner

REPRODUCES, PARTLY, DOES_NOT = "reproduces", "partly", "does not"
QUICK = ReportConfig.quick_config()
CONFIGS = {"quick": QUICK, "tiny": TINY}

# the rows, by a needle of their claim text, in report order
ROWS = ("Integer order", "q threshold", "Fig. 4", "ω onset", "k1 ranges", "k2 ranges", "c1 ranges",
        "c2 ranges", "Paper parameters", "Controlled parameter set", "Variable feedback")

# Paper claims (Sections 4.2 and 5): the swept range and where the paper says the motion is chaotic.
# q: periodic to 0.974, chaotic from 0.976 (the split is put midway, at 0.975).
PAPER_RANGES: dict[str, tuple[float, float, Callable[[float], bool]]] = {
    "q": (0.5, 1.0, lambda v: v >= 0.975),
    "k1": (12000.0, 20000.0, lambda v: 15700.0 <= v <= 16190.0),
    "k2": (-50000.0, -20000.0, lambda v: v <= -28800.0),
    "c1": (210.0, 500.0, lambda v: v < 253.0),
    "c2": (-29.0, -5.0, lambda v: v < -23.0),
}
PAPER_OMEGA_ONSET = 7.78  # rad/s
JOINS_PREVIOUS = ("h/2", "2·t_end")  # case labels that are variants of the case before them


_BUILT: dict[str, dict[str, Any]] = {}  # one report per configuration for this module's tests


def _build(name: str, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Run the report at configuration ``name`` once, recording the class of every case it runs."""
    if name in _BUILT:
        return _BUILT[name]
    cfg = CONFIGS[name]
    out = tmp_path_factory.mktemp(f"paper-{name}")
    cases: list[tuple[str, Any, str]] = []
    real_case = ReportRunner.case

    def recording_case(self: ReportRunner, params: Any, label: str, *args: Any, **kwargs: Any) -> Any:
        r, case = real_case(self, params, label, *args, **kwargs)
        cases.append((label, params, r.cls))
        return r, case

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ReportRunner, "case", recording_case)
        generate_report(out, workers=1, progress=False, config=cfg)
    rows = json.loads((out / "report.json").read_text())["rows"]
    _BUILT[name] = {"name": name, "cfg": cfg, "out": out, "rows": rows, "groups": _groups(cases)}
    return _BUILT[name]


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def report(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return _build(request.param, tmp_path_factory)


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return _build("quick", tmp_path_factory)


def _groups(cases: list[tuple[str, Any, str]]) -> list[tuple[str, Any, list[str]]]:
    """Cases grouped as the claims run them: a primary case, then its variants (other step, length,
    initial conditions). Returns ``(label, params, classes)`` with the primary's class first."""
    groups: list[tuple[str, Any, list[str]]] = []
    for label, params, cls in cases:
        if groups and (label.startswith("ic ") or label in JOINS_PREVIOUS):
            groups[-1][2].append(cls)
        else:
            groups.append((label, params, [cls]))
    return groups


def _group(report: dict[str, Any], label: str) -> tuple[Any, list[str]]:
    found = [(p, c) for lab, p, c in report["groups"] if lab == label]
    assert len(found) == 1, (label, [g[0] for g in report["groups"]])
    return found[0]


def _sweep(out: Path, name: str) -> tuple[list[float], list[str]]:
    """A sweep's recorded (values, classes) from ``data/<name>/classes.csv``."""
    with (out / "data" / name / "classes.csv").open() as fh:
        rows = list(csv.reader(fh))
    head, body = rows[0], rows[1:]
    i_cls = head.index("class")
    return [float(r[0]) for r in body], [r[i_cls] for r in body]


def _periodic(cls: str) -> bool:
    return cls.startswith("period-")


def _verdict(strict: float | None, criterion: float | None) -> str:
    if strict is not None and strict >= 0.9:
        return REPRODUCES
    if (strict is not None and strict >= 0.6) or (criterion is not None and criterion >= 0.7):
        return PARTLY
    return DOES_NOT


def _scores(param: str, values: list[float], classes: list[str]) -> tuple[float | None, float | None]:
    """(strict, criterion): the smaller over the paper-chaotic and paper-periodic parts present."""
    lo, hi, chaotic = PAPER_RANGES[param]
    parts: dict[bool, list[tuple[bool, bool]]] = {True: [], False: []}
    for v, c in zip(values, classes, strict=True):
        if not lo - 1e-9 <= v <= hi + 1e-9:
            continue
        if chaotic(v):
            parts[True].append((c == "chaotic", c in ("chaotic", "quasi-periodic")))
        else:
            parts[False].append((_periodic(c), _periodic(c)))
    present = [p for p in parts.values() if p]
    if not present:
        return None, None
    return (min(sum(s for s, _ in p) / len(p) for p in present),
            min(sum(c for _, c in p) / len(p) for p in present))


# ---- the rules, one per row ------------------------------------------------------------------------
def _rule_integer(report: dict[str, Any]) -> str:
    """q = 1, ω = 8 at its step, half the step, twice the length and every other initial condition:
    reproduces if every run is chaotic, partly if some is, otherwise does not."""
    params, classes = _group(report, "q = 1, ω = 8")
    assert params.q1 == params.q2 == 1.0 and params.omega == 8.0
    assert len(classes) == 2 + len(report["cfg"].ics)
    n = sum(c == "chaotic" for c in classes)
    return REPRODUCES if n == len(classes) else PARTLY if n else DOES_NOT


def _rule_range(param: str, sweep: str) -> Callable[[dict[str, Any]], str]:
    def rule(report: dict[str, Any]) -> str:
        values, classes = _sweep(report["out"], sweep)
        start, stop, num = getattr(report["cfg"], "q_sweep" if param == "q" else param)
        assert len(values) == num and values[0] == start and math.isclose(values[-1], stop)
        return _verdict(*_scores(param, values, classes))

    return rule


def _rule_fig4(report: dict[str, Any]) -> str:
    """Each representative order: the paper's periodic (q <= 0.974) must be period-N, its chaotic
    (q >= 0.976) chaotic; the fraction that match is the strict score."""
    qs = report["cfg"].fig4_q
    hits = 0
    for q in qs:
        params, (cls,) = _group(report, f"q = {q:g}")
        assert params.q1 == params.q2 == q and params.omega == 8.0
        hits += _periodic(cls) if q <= 0.974 else cls == "chaotic"
    return _verdict(hits / len(qs), None)


def _rule_omega(report: dict[str, Any]) -> str:
    """Reproduces if the first chaotic ω of the sweep lies within max(0.1, 2 steps) of 7.78 rad/s;
    partly if the first non-periodic one does; otherwise does not."""
    values, classes = _sweep(report["out"], "omega")
    start, stop, num = report["cfg"].omega_sweep
    tol = max(0.1, 2 * (stop - start) / max(1, num - 1))

    def first(pred: Callable[[str], bool]) -> float | None:
        hits = sorted(v for v, c in zip(values, classes, strict=True) if pred(c))
        return hits[0] if hits else None

    chaos = first(lambda c: c == "chaotic")
    non_periodic = first(lambda c: c in ("chaotic", "quasi-periodic"))
    if chaos is not None and abs(chaos - PAPER_OMEGA_ONSET) <= tol:
        return REPRODUCES
    if non_periodic is not None and abs(non_periodic - PAPER_OMEGA_ONSET) <= tol:
        return PARTLY
    return DOES_NOT


def _rule_uncontrolled(report: dict[str, Any]) -> str:
    """The paper's Section 5 case at y0 = z0 = 0: chaotic reproduces, quasi-periodic partly."""
    _, classes = _group(report, "uncontrolled")
    return REPRODUCES if classes[0] == "chaotic" else PARTLY if classes[0] == "quasi-periodic" else DOES_NOT


def _rule_controlled(report: dict[str, Any]) -> str:
    """The controlled parameters: periodic from every initial condition reproduces; periodic from
    y0 = z0 = 0 only, partly."""
    params, classes = _group(report, "controlled parameters")
    assert (params.k1, params.k2, params.c1, params.c2) == (13000.0, -25000.0, 260.0, -20.0)
    if all(_periodic(c) for c in classes):
        return REPRODUCES
    return PARTLY if _periodic(classes[0]) else DOES_NOT


def _rule_feedback(report: dict[str, Any]) -> str:
    """The K1 x K2 map's suggested gains (smallest period-1 cell with a margin), run as a case:
    period-1 reproduces, anything else partly; no suggestion: partly if any cell is period-1."""
    gains = json.loads((report["out"] / "data" / "gains" / "gains.json").read_text())
    sug = gains["suggestion"]
    labels = [g[0] for g in report["groups"]]
    if sug is None:
        assert "feedback" not in labels
        cells = [c for row in gains["classes"] for c in row]
        return PARTLY if "period-1" in cells else DOES_NOT
    params, (cls,) = _group(report, "feedback")
    assert (params.K1, params.K2) == (sug["K1"], sug["K2"])
    return REPRODUCES if cls == "period-1" else PARTLY


RULES: dict[str, Callable[[dict[str, Any]], str]] = {
    "Integer order": _rule_integer,
    "q threshold": _rule_range("q", "q"),
    "Fig. 4": _rule_fig4,
    "ω onset": _rule_omega,
    "k1 ranges": _rule_range("k1", "k1"),
    "k2 ranges": _rule_range("k2", "k2"),
    "c1 ranges": _rule_range("c1", "c1"),
    "c2 ranges": _rule_range("c2", "c2"),
    "Paper parameters": _rule_uncontrolled,
    "Controlled parameter set": _rule_controlled,
    "Variable feedback": _rule_feedback,
}

# The quick configuration's verdicts, each checked by hand against the rule and the classes recorded
# by that run (sweep values -> class; cases at y0 = z0 = 0 first):
QUICK_VERDICTS = {
    # q = 1, ω = 8: quasi-periodic at h, h/2, 2·t_end and ic (0.1, 0): 0/4 chaotic
    "Integer order": DOES_NOT,
    # q 0.5..0.95 period-1, q = 1 quasi-periodic: chaotic part {1.0} strict 0, criterion 1; periodic
    # part 10/10: strict 0, criterion 1.0 >= 0.7
    "q threshold": PARTLY,
    # q = 0.6 period-1 (match), 0.976 period-1 and 1.0 quasi-periodic (paper chaotic: no match): 1/3
    "Fig. 4": DOES_NOT,
    # ω 6..10 step 0.5: period-1 but period-8 at 8.0: no chaotic or non-periodic ω at all
    "ω onset": DOES_NOT,
    # 16000 (in [15700, 16190]) quasi-periodic: strict 0, criterion 1; 12000, 14000, 18000, 20000 period-1
    "k1 ranges": PARTLY,
    # -50000, -42500, -35000 (paper chaotic) period-1: 0/3 on both readings
    "k2 ranges": DOES_NOT,
    # 210 (paper chaotic) escape: 0/1 on both readings
    "c1 ranges": DOES_NOT,
    # -29 (paper chaotic) escape: 0/1 on both readings
    "c2 ranges": DOES_NOT,
    # q = 0.98, ω = 7.78: quasi-periodic
    "Paper parameters": PARTLY,
    # controlled parameters: period-1 at (0, 0) and at (0.1, 0)
    "Controlled parameter set": REPRODUCES,
    # gain map: quasi-periodic only at K1 = K2 = 0; suggestion K1 = 2, K2 = 0 runs period-1
    "Variable feedback": REPRODUCES,
}


def _row(report: dict[str, Any], needle: str) -> dict[str, Any]:
    found = [r for r in report["rows"] if needle in r["claim"]]
    assert len(found) == 1, (needle, [r["claim"] for r in report["rows"]])
    return found[0]


def test_every_row_is_there_once_in_report_order(report: dict[str, Any]) -> None:
    assert len(report["rows"]) == len(ROWS)
    for row, needle in zip(report["rows"], ROWS, strict=True):
        assert needle in row["claim"]


@pytest.mark.parametrize("needle", ROWS)
def test_verdict_follows_from_the_recorded_classes(report: dict[str, Any], needle: str) -> None:
    row = _row(report, needle)
    assert row["verdict"] == RULES[needle](report), row


def test_quick_configuration_verdicts_are_pinned(quick_report: dict[str, Any]) -> None:
    got = {needle: _row(quick_report, needle)["verdict"] for needle in ROWS}
    assert got == QUICK_VERDICTS
