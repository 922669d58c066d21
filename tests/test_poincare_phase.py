"""The Poincaré section's phase against a closed-form response whose section points are known exactly.

The signal is the exact solution of a damped, sinusoidally forced linear oscillator

    m y'' + c y' + k y = F sin(ω t)

    y(t) = Y sin(ω t - δ) + C e^(-σ t) sin(ω_d t + ψ),     z(t) = y'(t)

with the steady-state amplitude and phase lag ``Y = F / sqrt((k - m ω²)² + (c ω)²)``,
``δ = atan2(c ω, k - m ω²)`` and the free response's ``σ = c / 2m``, ``ω_d = sqrt(k/m - σ²)``.
The section with phase ``φ`` samples at ``t_k = (2πk + φ)/ω`` (``k = 0, 1, ...``, ``t_k ≥ transient``), so

    y_k = Y sin(φ - δ) + C e^(-σ t_k) sin(ω_d t_k + ψ),     x_k = y_k + A0 sin(φ)

(``x = y + A0 sin(ωt)``, the body displacement over a sine road). With ``C = 0`` (steady state) the
section is one point that moves round the ellipse ``(Y sin(φ-δ), Yω cos(φ-δ))`` as ``φ`` varies;
with ``C ≠ 0`` each point differs, so a section taken one sample (``h``) or one period late, or with
``-φ`` for ``φ``, misses the analytic points by far more than the tolerance.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_sim.analysis.poincare import PoincareSection, poincare_section

M, K, CD, F = 1.0, 50.0, 0.2, 1.0  # kg, N/m, N s/m, N (ω_n = 7.07 rad/s)
OMEGA = 8.0  # forcing, rad/s
A0 = 0.05  # road amplitude, m
SIGMA = CD / (2 * M)
OMEGA_D = math.sqrt(K / M - SIGMA**2)
Y_SS = F / math.hypot(K - M * OMEGA**2, CD * OMEGA)
DELTA = math.atan2(CD * OMEGA, K - M * OMEGA**2)
PSI = 0.3
T_END, TRANSIENT = 40.0, 5.0
PHASES = [0.0, 0.4, math.pi / 2, 2.0, 4.8, 5.9]


def _response(t: np.ndarray, c_free: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(y, z = y', x = y + A0 sin ωt)`` of the closed form at times ``t`` (s)."""
    e = c_free * np.exp(-SIGMA * t)
    y = Y_SS * np.sin(OMEGA * t - DELTA) + e * np.sin(OMEGA_D * t + PSI)
    z = Y_SS * OMEGA * np.cos(OMEGA * t - DELTA) + e * (OMEGA_D * np.cos(OMEGA_D * t + PSI)
                                                         - SIGMA * np.sin(OMEGA_D * t + PSI))
    return y, z, y + A0 * np.sin(OMEGA * t)


def _analytic_section(phase: float, c_free: float, t_stop: float) -> tuple[np.ndarray, ...]:
    """The exact section: ``t_k = (2πk + φ)/ω`` in ``[TRANSIENT, t_stop]`` and the response there."""
    k = np.arange(0, int(OMEGA * t_stop / (2 * math.pi)) + 2)
    tk = (2 * math.pi * k + phase) / OMEGA
    tk = tk[(tk >= TRANSIENT - 1e-12) & (tk <= t_stop + 1e-12)]
    e = c_free * np.exp(-SIGMA * tk)
    yk = Y_SS * math.sin(phase - DELTA) + e * np.sin(OMEGA_D * tk + PSI)  # the steady part, by hand
    _, zk, _ = _response(tk, c_free)
    return tk, yk, zk, yk + A0 * math.sin(phase)


def _check(sec: PoincareSection, phase: float, c_free: float, t_stop: float, tol: float) -> None:
    tk, yk, zk, xk = _analytic_section(phase, c_free, t_stop)
    assert len(sec) == tk.size > 20
    np.testing.assert_allclose(sec.t, tk, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sec.y, yk, rtol=0, atol=tol)
    np.testing.assert_allclose(sec.z, zk, rtol=0, atol=tol * OMEGA)
    np.testing.assert_allclose(sec.x, xk, rtol=0, atol=tol)


@pytest.mark.parametrize("c_free", [0.0, 0.5], ids=["steady", "with-free-response"])
@pytest.mark.parametrize("phase", PHASES)
def test_cubic_section_hits_the_analytic_points(phase: float, c_free: float) -> None:
    """h = 0.01 s: 2π/ω is no multiple of h, so the section interpolates (cubic Lagrange, error
    about (ωh)^4/24 of the amplitude: < 1e-6 here)."""
    h = 0.01
    t = np.arange(0.0, T_END + h / 2, h)
    y, z, x = _response(t, c_free)
    sec = poincare_section(t, y, z, OMEGA, transient_s=TRANSIENT, phase=phase, x=x)
    assert sec.method == "cubic-lagrange" and sec.phase == phase
    _check(sec, phase, c_free, float(t[-1]), 2e-6)


@pytest.mark.parametrize("j", [0, 5, 16, 41])
def test_grid_section_takes_the_exact_samples(j: int) -> None:
    """h = T/64: every section time of phase φ = 2πj/64 falls on a sample, taken as it is."""
    n_per = 64
    h = 2 * math.pi / OMEGA / n_per
    t = np.arange(round(T_END / h) + 1) * h
    y, z, x = _response(t, 0.5)
    phase = 2 * math.pi * j / n_per
    sec = poincare_section(t, y, z, OMEGA, transient_s=TRANSIENT, phase=phase, x=x)
    assert sec.method == "grid"
    _check(sec, phase, 0.5, float(t[-1]), 1e-12)


@pytest.mark.parametrize("phase", [0.4, 2.0, 4.8])
def test_linear_section_hits_the_analytic_points_to_its_own_error(phase: float) -> None:
    """interp="linear": error at most h²/8 max|y''| (about 4e-4 here), far below one sample's change."""
    h = 0.01
    t = np.arange(0.0, T_END + h / 2, h)
    y, z, x = _response(t, 0.5)
    sec = poincare_section(t, y, z, OMEGA, transient_s=TRANSIENT, phase=phase, x=x, interp="linear")
    assert sec.method == "linear"
    bound = h**2 / 8 * (Y_SS * OMEGA**2 + 0.5 * (OMEGA_D + SIGMA) ** 2)
    _check(sec, phase, 0.5, float(t[-1]), bound)


def test_the_checks_are_sharp_enough_to_see_a_sample_or_a_sign() -> None:
    """The analytic points one sample late, one period late, or at -φ are far outside the tolerances."""
    h = 0.01
    for phase in PHASES[1:]:
        tk, yk, _, _ = _analytic_section(phase, 0.5, T_END)
        y_late, _, _ = _response(tk + h, 0.5)
        assert np.max(np.abs(y_late - yk)) > 100 * 2e-6
        y_next, _, _ = _response(tk + 2 * math.pi / OMEGA, 0.5)
        assert np.max(np.abs(y_next - yk)) > 100 * 2e-6
        t_neg, y_neg, _, _ = _analytic_section(-phase % (2 * math.pi), 0.5, T_END)
        n = min(t_neg.size, tk.size)
        assert np.max(np.abs(t_neg[:n] - tk[:n])) > 1e-3 and np.max(np.abs(y_neg[:n] - yk[:n])) > 1e-3
