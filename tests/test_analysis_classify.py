"""Classification on signals of known type, the 0-1 test, the section sampler and the spectrum."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_sim.analysis.classify import ClassifyConfig, classify_series, verdict
from plant_sim.analysis.indicators import count_distinct, detect_period, spectrum_fractions, zero_one_test
from plant_sim.analysis.poincare import PoincareError, poincare_section, section_times

OMEGA = 8.0


def _series(fn, t_end=400.0, h=0.01):
    t = np.arange(0.0, t_end + h / 2, h)
    y = fn(t)
    z = np.gradient(y, h)
    return t, y, z


def test_section_times_one_per_period():
    s = section_times(OMEGA, 10.0, 20.0)
    assert np.allclose(np.diff(s), 2 * math.pi / OMEGA)
    assert s[0] >= 10.0 and s[-1] <= 20.0
    with pytest.raises(PoincareError, match="omega"):
        section_times(0.0, 0.0, 1.0)


def test_section_cubic_interpolation_is_accurate_and_grid_exact_when_divisible():
    t, y, _z = _series(lambda t: np.sin(OMEGA * t + 0.3), t_end=50.0)
    sec = poincare_section(t, y, np.cos(OMEGA * t + 0.3), OMEGA)
    assert sec.method == "cubic-lagrange"
    assert np.max(np.abs(sec.y - math.sin(0.3))) < 1e-6  # bound (ωh)^4/24·9/16 ≈ 9.6e-7
    # a step that divides the period: samples taken as they are
    h = 2 * math.pi / OMEGA / 50
    tg = np.arange(2001) * h
    sec2 = poincare_section(tg, np.sin(OMEGA * tg), np.cos(OMEGA * tg), OMEGA)
    assert sec2.method == "grid"
    assert np.max(np.abs(sec2.y)) < 1e-9


def test_section_rejects_bad_shapes():
    with pytest.raises(PoincareError, match="1-D"):
        poincare_section(np.arange(10.0), np.zeros(9), np.zeros(10), OMEGA)


def test_pure_sine_is_period_1():
    t, y, z = _series(lambda t: 0.2 * np.sin(OMEGA * t + 0.4))
    r = classify_series(t, y, z, OMEGA, transient_s=50.0)
    assert r.cls == "period-1" and r.period == 1
    assert r.section_points == 1
    assert r.spectrum is not None and r.spectrum["harmonic_fraction"] > 0.99


def test_period_2_signal():
    t, y, z = _series(lambda t: 0.2 * np.sin(OMEGA * t) + 0.05 * np.sin(OMEGA / 2 * t + 0.7))
    r = classify_series(t, y, z, OMEGA, transient_s=50.0)
    assert r.cls == "period-2"
    assert r.section_points == 2
    assert r.spectrum["subharmonic_fraction"] > 0.03


def test_period_1_with_quantisation_is_not_fed_to_the_0_1_test():
    # a period-1 response sampled by a 10 um sensor: the section is a fixed point plus quantisation
    t, y, z = _series(lambda t: 0.2 * np.sin(OMEGA * t + 0.3))
    yq = np.round(y / 1e-5) * 1e-5
    r = classify_series(t, yq, z, OMEGA, transient_s=50.0)
    assert r.cls == "period-1"
    assert r.zero_one_K is None
    assert any("0-1 test not applied" in n for n in r.notes)


def test_quasi_periodic_is_not_chaotic():
    w2 = OMEGA * (math.sqrt(5) - 1) / 2  # incommensurate
    t, y, z = _series(lambda t: 0.2 * np.sin(OMEGA * t) + 0.1 * np.sin(w2 * t), t_end=800.0)
    r = classify_series(t, y, z, OMEGA, transient_s=50.0)
    assert r.period is None
    assert r.section_points > 100  # "uncountable" by the paper's criterion ...
    assert r.zero_one_K is not None and r.zero_one_K < 0.3  # ... yet regular
    assert r.cls == "quasi-periodic"


def test_escape_and_nonfinite():
    t, y, z = _series(lambda t: np.exp(t / 10.0), t_end=100.0)
    assert classify_series(t, y, z, OMEGA, 10.0).cls == "escape"
    y2 = np.sin(t)
    y2[-1] = np.nan
    assert classify_series(t, y2, y2, OMEGA, 10.0).cls == "escape"
    assert classify_series(t, np.sin(t), np.cos(t), OMEGA, 10.0, status="diverged").cls == "escape"


def _logistic(r, n=1500, x0=0.3):
    x = np.empty(n)
    x[0] = x0
    for i in range(n - 1):
        x[i + 1] = r * x[i] * (1.0 - x[i])
    return x[300:]


def test_zero_one_test_separates_chaos_from_regular():
    k_chaos, _ = zero_one_test(_logistic(3.97))
    k_per, _ = zero_one_test(_logistic(3.5))  # period 4
    k_qp, _ = zero_one_test(np.sin(2 * math.pi * 0.3819660112501051 * np.arange(1200)))
    assert k_chaos > 0.9
    assert abs(k_per) < 0.1
    assert abs(k_qp) < 0.1
    assert zero_one_test(np.ones(100))[0] == 0.0
    with pytest.raises(ValueError, match="20"):
        zero_one_test(np.ones(5))


def test_logistic_section_is_chaotic_by_the_zero_one_test_without_an_exponent():
    # A map's iterates placed one per forcing period: the section is the map itself.
    x = _logistic(3.97, n=900)
    period = 2 * math.pi / OMEGA
    t = np.arange(x.size) * period
    r = classify_series(t, x, np.roll(x, 1), OMEGA, transient_s=0.0)
    assert r.cls == "chaotic"
    assert "0-1 test decides" in " ".join(r.notes)


def test_detect_period_and_count_tolerance():
    sec = np.tile([0.1, 0.2, 0.3], 20)
    assert detect_period(sec, sec, 1.0, 1.0) == 3
    noisy = sec + 1e-2 * np.random.default_rng(1).standard_normal(sec.size)
    assert detect_period(noisy, noisy, 1.0, 1.0, tol=1e-3) is None
    assert count_distinct(sec, sec, 1.0, 1.0) == 3


def test_verdict_notes_disagreement():
    cfg = ClassifyConfig()
    cls, notes = verdict(False, None, 0.2, 0.1, cfg)
    assert cls == "chaotic" and "disagree" in notes[0]
    cls, _ = verdict(False, None, -0.01, 0.95, cfg)
    assert cls == "quasi-periodic"


def test_spectrum_counts_broadband_power():
    rng = np.random.default_rng(0)
    t = np.arange(0, 200, 0.01)
    s = spectrum_fractions(t, rng.standard_normal(t.size), OMEGA)
    assert s.line_coverage < 0.2
    assert s.broadband_fraction > 0.8
    assert s.spectral_entropy > 0.8
