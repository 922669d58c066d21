"""The HIL summary is honest (issue #13): no class without enough data, labelled model evidence.

* a segment shorter than the transient plus ``MIN_PERIODS`` forcing periods gets "not enough data
  (N periods; need M)" instead of a class, in the text and in the (strict) JSON summary;
* the stats line says what the figures were computed over (the whole segment when it is shorter
  than the transient);
* the Lyapunov value of the offline model is labelled as such, and the data-driven indicators of
  the record are reported beside it.
"""

from __future__ import annotations

import io
import json
import math
import uuid
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from bridge.cli import main
from rig.summary import (
    MIN_PERIODS,
    MODEL_LAMBDA_LABEL,
    PlantSeries,
    classify_segment,
    format_summary,
    read_plant_series,
)

OMEGA = 7.78  # the hil default forcing (rad/s)
MODEL_LABEL = "model λ (offline, not this run)"  # the label issue #13 asks for


def _strict_json(text: str) -> dict:
    def no_constant(name: str) -> None:
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=no_constant)


def _hil(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["hil", "--bus", f"virtual:{uuid.uuid4().hex}", "--rerun", "none", "--no-progress", *argv])
    return rc, buf.getvalue()


def _periods(span_s: float, transient_s: float) -> int:
    """Whole forcing periods after the transient, counted here independently of rig.summary."""
    n = 0
    while transient_s + (n + 1) * 2 * math.pi / OMEGA <= span_s + 1e-9:
        n += 1
    return n


def test_short_segments_are_not_enough_data_text_and_json(tmp_path: Path) -> None:
    mcap = tmp_path / "short.mcap"
    rc, text = _hil(["--before", "1", "--duration", "1", "--record", str(mcap)])
    assert rc == 0
    need = f"need {MIN_PERIODS})"
    lines = [ln for ln in text.splitlines() if ln.lstrip().startswith(("before", "after"))]
    assert len(lines) == 2
    for ln in lines:
        assert f"not enough data ({_periods(1.0, 20.0)} periods; {need}" in ln
        for cls in ("quasi-periodic", "chaotic", "period-"):
            assert cls not in ln
    # the transient line says what was used, not "(after the 20 s transient)"
    assert "after the 20 s transient" not in text
    assert text.count("shorter than the 20 s transient") == 2
    assert MODEL_LAMBDA_LABEL == MODEL_LABEL
    assert MODEL_LABEL in text and "data λ (this run" in text and "0-1 K (this run" in text

    rc, out = _hil(["--before", "1", "--duration", "1", "--record", str(tmp_path / "short2.mcap"), "--json"])
    assert rc == 0
    s = _strict_json(out)
    assert s["before"] is None and s["after"] is None
    for seg in s["segments"]:
        c = seg["classification"]
        assert c["class"] is None and c["status"] == "not enough data"
        assert c["periods"] == _periods(1.0, 20.0) and c["periods_needed"] == MIN_PERIODS
        assert c["indicators"]["model_lyapunov_label"] == MODEL_LABEL
        assert c["indicators"]["model_lyapunov_per_s"] is None
        assert seg["transient_used_s"] == 0.0
        assert seg["stats_window_s"] == [seg["t_start_s"], seg["t_stop_s"]]


def test_period_count_is_the_segment_less_the_transient(tmp_path: Path) -> None:
    rc, out = _hil(["--before", "3", "--duration", "3", "--transient", "0.5", "--record",
                    str(tmp_path / "three.mcap"), "--json"])
    assert rc == 0
    s = _strict_json(out)
    n = _periods(3.0, 0.5)
    assert 0 < n < MIN_PERIODS
    for seg in s["segments"]:
        c = seg["classification"]
        assert (c["status"], c["periods"], c["periods_needed"]) == ("not enough data", n, MIN_PERIODS)
        assert c["error"] == f"not enough data ({n} periods; need {MIN_PERIODS})"
        assert seg["transient_used_s"] == 0.5  # the segment is longer than the transient: it is left out
        assert seg["stats_window_s"][0] == pytest.approx(seg["t_start_s"] + 0.5)


def _sine_series(n_periods: int, rate_hz: float = 100.0) -> PlantSeries:
    t = np.arange(1, round(n_periods * 2 * math.pi / OMEGA * rate_hz) + 1) / rate_hz
    y = 0.05 * np.sin(OMEGA * t + 0.3)
    z = 0.05 * OMEGA * np.cos(OMEGA * t + 0.3)
    zeros = np.zeros_like(t)
    return PlantSeries(t, y, z, y.copy(), zeros, zeros.copy(), np.zeros(t.size, dtype=bool))


def test_enough_periods_gives_a_class_from_the_record_and_labelled_indicators() -> None:
    from plant_sim.analysis.data_lyapunov import lyapunov_from_data

    series = _sine_series(MIN_PERIODS + 8)
    c = classify_segment(series, OMEGA, 2.0)
    assert c["status"] == "classified" and c["class"] == "period-1"
    assert c["decided_by"] == "section period (this run)"
    ind = c["indicators"]
    # no model given: its exponent is n/a with the reason, never a number from elsewhere
    assert ind["model_lyapunov_per_s"] is None and ind["model_lyapunov_na"]
    # the data-driven exponent is the record's own
    est = lyapunov_from_data(series.t_s - series.t_s[0], series.y_m, series.z_mps, OMEGA, 2.0)
    assert ind["data_lyapunov_per_s"] == pytest.approx(est["exponent_per_s"])
    # on a repeating section it is labelled the estimator's floor, never read as chaos
    assert "not evidence of chaos" in ind["data_lyapunov_note"] and "period 1" in ind["data_lyapunov_note"]
    assert ind["zero_one_K"] is None and "repeats with period 1" in ind["zero_one_na"]
    # one period fewer than the minimum after the transient: no class
    short = series.window(0.0, 2.0 + (MIN_PERIODS - 0.5) * 2 * math.pi / OMEGA)
    c2 = classify_segment(short, OMEGA, 2.0)
    assert c2["class"] is None and c2["periods"] == MIN_PERIODS - 1


def test_model_exponent_is_labelled_offline_in_the_text() -> None:
    from plant_sim.model import SuspensionParams
    from rig.summary import model_lyapunov

    params = SuspensionParams(q1=0.98, q2=0.98, omega=OMEGA)
    series = _sine_series(MIN_PERIODS + 4)
    c = classify_segment(series, OMEGA, 1.0, params)
    lam, _source = model_lyapunov(params)
    assert lam is not None and c["indicators"]["model_lyapunov_per_s"] == pytest.approx(lam)
    seg = {"name": "after", "K1": 0.0, "K2": 0.0, "t_start_s": 0.0, "t_stop_s": float(series.t_s[-1]),
           "classification": c, "stats": {}, "transient_used_s": 1.0,
           "stats_window_s": [1.0, float(series.t_s[-1])]}
    text = format_summary({"mode": "lockstep", "bus": "virtual:x", "sensor_rate_hz": 100.0, "h_s": 0.001,
                           "q1": 0.98, "q2": 0.98, "omega": OMEGA, "transient_s": 1.0, "segments": [seg]})
    model_line = next(ln for ln in text.splitlines() if MODEL_LABEL in ln)
    assert f"{lam:.4g}" in model_line
    assert "after the 1 s transient" in text


def test_read_series_of_the_short_run_matches_the_periods(tmp_path: Path) -> None:
    """The N of the summary is the count of the recorded segment (not of the requested one)."""
    mcap = tmp_path / "r.mcap"
    rc, out = _hil(["--before", "0", "--duration", "2", "--transient", "0.1", "--record", str(mcap),
                    "--json"])
    assert rc == 0
    s = _strict_json(out)
    series = read_plant_series(mcap, 0.001)
    span = float(series.t_s[-1])
    assert s["segments"][0]["classification"]["periods"] == _periods(span, 0.1)


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_controller_misses_in_lockstep_are_said_to_leave_the_simulation_unaffected(mode: str) -> None:
    from rig.summary import format_summary

    s = {"mode": mode, "bus": "virtual:x", "sensor_rate_hz": 1000.0, "h_s": 0.001, "q1": 0.98, "q2": 0.98,
         "omega": OMEGA, "controller_deadline_misses": 7, "plant_deadline_misses": 0, "segments": []}
    line = next(ln for ln in format_summary(s).splitlines() if "deadline misses" in ln)
    assert "controller 7" in line
    assert ("the simulation is unaffected" in line) == (mode == "lockstep")
