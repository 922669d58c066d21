"""The paper report end to end on a tiny configuration (plumbing, table, verdict vocabulary, files)."""

from __future__ import annotations

import json

from plant_sim.analysis.report import ReportConfig, generate_report
from plant_sim.analysis.report_claims import K1_CLAIM, agreement, upper_threshold, verdict_from

TINY = ReportConfig(
    quick=True, t_end=30.0, transient_s=10.0, q_sweep=(0.9, 1.0, 2), q_fine=(0.98, 1.0, 2),
    omega_sweep=(7.0, 8.0, 2), k1=(12000.0, 20000.0, 2), k2=(-50000.0, -20000.0, 2), c1=(210.0, 500.0, 2),
    c2=(-29.0, -5.0, 2), gains_K1=(0.0, 2.0, 2), gains_K2=(0.0, 2.0, 2), sens_num=2, ics=((0.0, 0.0),),
    fig4_q=(0.6,),
)


def test_tiny_report_has_every_claim_and_a_verdict(tmp_path):
    path = generate_report(tmp_path, workers=1, progress=False, config=TINY)
    text = path.read_text()
    assert "QUICK" in text and "y0 = 0.0, z0 = 0.0" in text
    doc = json.loads((tmp_path / "report.json").read_text())
    claims = [r["claim"] for r in doc["rows"]]
    for needle in ("Integer order", "q threshold", "ω onset", "k1 ranges", "k2 ranges", "c1 ranges",
                   "c2 ranges", "Controlled parameter set", "Variable feedback"):
        assert any(needle in c for c in claims), needle
    # the vocabulary only; each verdict is checked against its rule in test_report_verdicts.py
    assert {r["verdict"] for r in doc["rows"]} <= {"reproduces", "partly", "does not"}
    for name in ("fig02_integer_order.png", "fig03a_x_q.png", "fig05_x_omega.png", "fig10_controlled.png"):
        assert (tmp_path / "figures" / name).stat().st_size > 0
        assert f"figures/{name}" in text


def test_agreement_scores_both_halves_of_a_claim():
    values = [12000.0, 14000.0, 15800.0, 16000.0, 18000.0, 20000.0]
    all_periodic = ["period-1"] * 6
    a = agreement(K1_CLAIM, values, all_periodic)
    assert a["periodic_part"] == (1.0, 1.0) and a["chaotic_part"] == (0.0, 0.0)
    assert a["strict"] == 0.0  # no chaos at all cannot agree with a chaos claim
    mixed = ["period-1", "period-2", "quasi-periodic", "chaotic", "period-1", "escape"]
    b = agreement(K1_CLAIM, values, mixed)
    assert b["strict"] == 0.5 and b["criterion"] == 0.75 and b["escapes"] == 1
    assert verdict_from(0.95, 1.0) == "reproduces"
    assert verdict_from(0.1, 0.8) == "partly"
    assert verdict_from(0.1, 0.2) == "does not"
    assert upper_threshold([0.9, 0.95, 0.99, 1.0], ["period-1", "chaotic", "quasi-periodic", "chaotic"],
                           strict=False) == 0.95
    assert upper_threshold([0.9, 1.0], ["chaotic", "period-1"], strict=True) is None


def test_quick_paper_report_from_the_cli(tmp_path):
    """The CI run of the reduced reproduction: `mrhil analyze paper --quick` as a user runs it."""
    import subprocess
    import sys

    out = tmp_path / "paper"
    proc = subprocess.run(
        [sys.executable, "-m", "bridge", "analyze", "paper", "--quick", "--no-progress", "--out", str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads((out / "report.json").read_text())
    assert len(doc["rows"]) >= 11
    assert all(r["verdict"] in {"reproduces", "partly", "does not"} for r in doc["rows"])
    # the CLI gives the verdicts pinned for this configuration (checked against their rule there)
    from test_report_verdicts import QUICK_VERDICTS

    for needle, verdict in QUICK_VERDICTS.items():
        (row,) = [r for r in doc["rows"] if needle in r["claim"]]
        assert row["verdict"] == verdict, row
    text = (out / "report.md").read_text()
    assert "QUICK" in text
    for row in doc["rows"]:
        assert row["claim"] in text
