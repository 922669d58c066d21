"""`mrhil analyze ...`: JSON keys of classify, usage errors, a small bifurcation and ranges run."""

from __future__ import annotations

import json

import pytest

from bridge.cli import main

SHORT = ["--t-end", "60", "--transient", "20"]


def test_classify_json_keys(capsys):
    rc = main(["analyze", "classify", "--q", "0.9", *SHORT, "--json"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    for key in ("class", "period", "lyapunov", "zero_one_K", "separation", "section_points", "settings"):
        assert key in d
    assert d["class"] == "period-1" and d["period"] == 1
    assert isinstance(d["lyapunov"], float)
    assert d["settings"]["params"]["q1"] == 0.9 and d["settings"]["t_end"] == 60.0
    assert d["settings"]["section_method"] == "cubic-lagrange"


def test_classify_text_summary(capsys):
    assert main(["analyze", "classify", "--q", "0.9", *SHORT, "--no-lyapunov", "--no-separation"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("class: period-1")
    assert "Lyapunov exponent: n/a" in out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["analyze", "classify", "--q", "1.5", *SHORT], "q1"),
        (["analyze", "classify", "--q", "0.9", "--t-end", "10", "--transient", "20"], "--t-end"),
        (["analyze", "bifurcation", "--param", "zeta", "--start", "0", "--stop", "1", "--num", "2",
          "--out", "unused"], "zeta"),
    ],
)
def test_usage_errors_exit_2_and_name_the_value(capsys, argv, needle):
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def test_bifurcation_and_ranges_cli(tmp_path, capsys):
    out = tmp_path / "bif"
    argv = ["--param", "q", "--start", "0.9", "--stop", "0.95", "--num", "2", "--q", "0.9", *SHORT,
            "--workers", "1", "--no-progress", "--out", str(out)]
    assert main(["analyze", "bifurcation", *argv, "--rerun"]) == 0
    for name in ("bifurcation.png", "classes.csv", "points.csv", "bifurcation.json", "bifurcation.rrd"):
        assert (out / name).stat().st_size > 0
    capsys.readouterr()
    assert main(["analyze", "ranges", *argv, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["resolution"] == pytest.approx(0.05)
    assert sum(i["n"] for i in doc["intervals"]) == 2


def test_classify_from_saved_trajectory(tmp_path, capsys):
    path = tmp_path / "run.npz"
    assert main(["simulate", "--q", "0.9", "--t-end", "60", "--out", str(path)]) == 0
    capsys.readouterr()
    assert main(["analyze", "classify", "--from", str(path), "--transient", "20", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["class"] == "period-1"
    assert d["settings"]["lyapunov_source"].startswith("data")
    assert d["settings"]["source"] == str(path)
    assert main(["analyze", "classify", "--from", str(tmp_path / "missing.npz")]) == 1


def test_gains_cli_json(tmp_path, capsys):
    argv = ["analyze", "gains", "--K1-range", "0", "1", "2", "--K2-range", "0", "1", "2", "--q", "0.9",
            *SHORT, "--workers", "1", "--no-progress", "--out", str(tmp_path), "--margin", "0", "--json"]
    assert main(argv) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["K1"] == [0.0, 1.0] and d["K2"] == [0.0, 1.0]
    assert len(d["classes"]) == 2 and len(d["classes"][0]) == 2
    assert d["suggestion"] is not None and d["suggestion"]["class"] == "period-1"
    assert (tmp_path / "gains.png").stat().st_size > 0
    assert main(["analyze", "gains", "--K1-range", "0", "1", "x", "--K2-range", "0", "1", "2",
                 "--out", str(tmp_path)]) == 2
