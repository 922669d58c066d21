"""Largest Lyapunov exponent: exact linear cases and a known chaotic Duffing oscillator."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from plant_sim.analysis.classify import classify_series
from plant_sim.analysis.lyapunov import LyapunovError, largest_lyapunov


def _params(a, b, c, d, a0, omega, k1=0.0, k2=0.0, q=1.0):
    # m = 1, so A = k1, B = k2, C = c1, D = c2 of Eq. 12
    return SimpleNamespace(m=1.0, k1=a, k2=b, c1=c, c2=d, A0=a0, omega=omega, K1=k1, K2=k2, q1=q, q2=q)


def test_damped_linear_oscillator_exponent_is_minus_half_the_damping():
    # y'' + C y' + A y = 0: eigenvalues -C/2 ± i sqrt(A - C²/4), so λ = -C/2 exactly
    p = _params(4.0, 0.0, 1.0, 0.0, 0.0, 1.0)
    r = largest_lyapunov(p, y0=0.1, h=0.005, t_end=200.0, transient_s=20.0)
    assert r.method == "benettin-rk4" and r.status == "ok"
    assert r.exponent == pytest.approx(-0.5, abs=0.01)
    assert r.spread is not None and r.spread < 0.05


def test_feedback_gain_k1_shifts_the_exponent():
    # D y = z - K1 y, D z = -C z: eigenvalues -K1 and -C; the largest is -min(K1, C)
    p = _params(0.0, 0.0, 2.0, 0.0, 0.0, 1.0, k1=0.7)
    r = largest_lyapunov(p, h=0.01, t_end=100.0, transient_s=10.0)
    assert r.exponent == pytest.approx(-0.7, abs=0.01)


def test_duffing_guckenheimer_holmes_is_chaotic():
    # x'' + 0.3 x' - x + x³ = 0.5 sin(1.2 t): the classic chaotic double-well Duffing
    p = _params(-1.0, 1.0, 0.3, 0.0, 0.5 / 1.2**2, 1.2)
    r = largest_lyapunov(p, y0=1.0, h=0.01, t_end=3000.0, transient_s=200.0, keep_trajectory=True)
    assert r.exponent is not None and r.exponent > 0.05
    traj = r.trajectory
    t = np.arange(traj.shape[0]) * 0.01
    c = classify_series(t, traj[:, 0], traj[:, 1], 1.2, transient_s=200.0, lyapunov=r.exponent)
    assert c.cls == "chaotic"
    assert c.zero_one_K is not None and c.zero_one_K > 0.7
    assert c.period is None


def test_bad_settings_are_named():
    p = _params(4.0, 0.0, 1.0, 0.0, 0.0, 1.0)
    with pytest.raises(LyapunovError, match="h must be positive"):
        largest_lyapunov(p, h=0.0)
    with pytest.raises(LyapunovError, match="t_end"):
        largest_lyapunov(p, t_end=10.0, transient_s=20.0)
    with pytest.raises(LyapunovError, match="rk4 is for"):
        largest_lyapunov(_params(4.0, 0.0, 1.0, 0.0, 0.0, 1.0, q=0.9), method="rk4")


def test_fractional_linear_system_exponent_is_negative_and_renormalisation_is_exact():
    # D^q y = -K1 y (z stays 0): δy(t) = E_q(-K1 t^q), a Mittag-Leffler decay, so the finite-time
    # estimate is negative; renormalising with SoeStepper.rescale must not change it (linear δ).
    p = _params(0.0, 0.0, 1.0, 0.0, 0.0, 1.0, k1=2.0, q=0.8)
    soe = largest_lyapunov(p, h=0.01, t_end=100.0, transient_s=10.0, method="soe")
    fft = largest_lyapunov(p, h=0.01, t_end=100.0, transient_s=10.0, method="fft")
    assert soe.method == "variational-soe-rescale" and fft.method == "variational-fft"
    assert soe.exponent is not None and soe.exponent < -0.005
    assert soe.exponent == pytest.approx(fft.exponent, rel=1e-6)


def test_fractional_suspension_renormalised_equals_unrenormalised():
    p = _params(16000 / 240, -30000 / 240, 250 / 240, -25 / 240, 0.05, 7.78, q=0.98)
    soe = largest_lyapunov(p, h=0.01, t_end=150.0, transient_s=50.0, method="soe")
    fft = largest_lyapunov(p, h=0.01, t_end=150.0, transient_s=50.0, method="fft")
    assert soe.status == fft.status == "ok"
    assert abs(soe.exponent - fft.exponent) < 1e-6
    assert np.allclose(soe.running, fft.running, atol=1e-6)


def test_exponent_from_data_alone_matches_the_model_on_duffing():
    p = _params(-1.0, 1.0, 0.3, 0.0, 0.5 / 1.2**2, 1.2)
    r = largest_lyapunov(p, y0=1.0, h=0.01, t_end=1500.0, transient_s=100.0, keep_trajectory=True)
    t = np.arange(r.trajectory.shape[0]) * 0.01
    c = classify_series(t, r.trajectory[:, 0], r.trajectory[:, 1], 1.2, transient_s=100.0, lyapunov="data")
    assert c.settings["lyapunov_source"].startswith("data")
    assert c.lyapunov is not None and c.lyapunov > 0.05
    assert c.cls == "chaotic"
    # a regular two-frequency signal: the data estimate is near zero and the verdict regular
    w2 = 1.2 * (np.sqrt(5) - 1) / 2
    y = np.sin(1.2 * t) + 0.3 * np.sin(w2 * t)
    q = classify_series(t, y, np.gradient(y, 0.01), 1.2, transient_s=100.0, lyapunov="data")
    assert q.lyapunov is not None and abs(q.lyapunov) < 0.01
    assert q.cls == "quasi-periodic"
    with pytest.raises(ValueError, match="'data'"):
        classify_series(t, y, y, 1.2, 100.0, lyapunov="model")
