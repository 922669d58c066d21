"""Velocity estimators: exact Caputo derivatives, convergence order, ring buffer, plant trajectories."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.errors import ConfigError
from controller.estimator import FilteredDerivative, FractionalDerivative, bdf2_weights, gl_weights

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def caputo_t3(t: np.ndarray, q: float) -> np.ndarray:
    """Caputo D^q t^3 = 6 t^(3-q) / Γ(4-q)."""
    return 6.0 * t ** (3.0 - q) / math.gamma(4.0 - q)


def final_error(scheme: str, q: float, h: float, t_end: float = 2.0) -> float:
    est = FractionalDerivative(q, h, window=int(t_end / h) + 2, scheme=scheme)
    t = np.arange(0.0, t_end + h / 2, h)
    d = 0.0
    for v in t**3:
        d = est.update(float(v))
    return abs(d - caputo_t3(t[-1:], q)[0])


@pytest.mark.parametrize("q", [0.5, 0.98, 1.0])
def test_convergence_orders(q: float) -> None:
    gl = [final_error("gl", q, h) for h in (0.02, 0.01)]
    bdf = [final_error("bdf2", q, h) for h in (0.02, 0.01)]
    assert gl[0] / gl[1] == pytest.approx(2.0, rel=0.15)  # first order
    assert bdf[0] / bdf[1] > 3.3  # second order
    assert bdf[1] < gl[1]


def test_weights() -> None:
    np.testing.assert_allclose(bdf2_weights(1.0, 5), [1.5, -2.0, 0.5, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(gl_weights(1.0, 4), [1.0, -1.0, 0.0, 0.0], atol=1e-15)
    # (1-ζ)^q at ζ = 1 is 0; the partial sums are exactly Γ(n-q) / (Γ(1-q) Γ(n)) > 0, decreasing to 0
    q, n = 0.7, 4000
    s = np.cumsum(gl_weights(q, n))
    exact = math.exp(math.lgamma(n - q) - math.lgamma(1 - q) - math.lgamma(n))
    assert s[-1] == pytest.approx(exact, rel=1e-9)
    assert np.all(s > 0) and np.all(np.diff(s) < 0)
    # the bdf2 generating function at ζ = 1 is 0 as well
    assert abs(bdf2_weights(0.7, 4000).sum()) < 1e-2


def test_ring_buffer_matches_direct_truncated_sum() -> None:
    q, h, window = 0.8, 0.01, 16
    rng = np.random.default_rng(1)
    y = np.cumsum(rng.normal(size=100)) * 1e-3
    est = FractionalDerivative(q, h, window=window, scheme="gl")
    w = gl_weights(q, window)
    for n, v in enumerate(y):
        got = est.update(float(v))
        m = min(n + 1, window)
        x = y[n - m + 1: n + 1][::-1] - y[0]
        assert got == pytest.approx(h**-q * float(np.dot(w[:m], x)), rel=1e-12, abs=1e-12)


def test_q1_gl_is_the_backward_difference_and_hold_keeps_the_grid() -> None:
    h = 0.01
    fd = FractionalDerivative(1.0, h, 64, "gl")
    bd = FilteredDerivative(h, 0.0)
    for v in (0.0, 0.1, 0.3, 0.2):
        assert fd.update(v) == pytest.approx(bd.update(v))
    fd.hold(3)  # three missing samples held at 0.2
    assert fd.update(0.5) == pytest.approx((0.5 - 0.2) / h)


def test_filtered_derivative_low_pass() -> None:
    h, tau = 0.001, 0.01
    f = FilteredDerivative(h, tau)
    t = np.arange(0, 0.2, h)
    out = [f.update(float(2.0 * v)) for v in t]  # slope 2
    assert out[-1] == pytest.approx(2.0, rel=1e-3)
    assert out[5] < 2.0 * 0.6  # still rising: filtered


def test_bad_settings_named() -> None:
    with pytest.raises(ConfigError, match="q"):
        FractionalDerivative(1.5, 0.01)
    with pytest.raises(ConfigError, match="scheme"):
        FractionalDerivative(0.9, 0.01, 8, "nope")
    with pytest.raises(ConfigError, match="tau"):
        FilteredDerivative(0.01, -1.0)


@pytest.mark.parametrize("q", [0.98, 1.0])
def test_on_plant_trajectories(q: float) -> None:
    """Sampled at 100 Hz and quantised like the DBC: the order-q estimator beats the derivative at q < 1."""
    from estimator import errors  # benchmarks/estimator.py

    res = errors(q, 100.0, t_end=8.0)
    gl, bdf, der = res["gl"][1], res["bdf2"][1], res["derivative"][1]
    assert bdf < 0.01  # relative RMS error below 1 %
    assert bdf < gl / 5
    if q < 1.0:
        assert bdf < der / 5
    else:
        assert der == pytest.approx(gl, rel=1e-9)  # GL of order 1 is the backward difference


def test_bdf2_start_is_exact_for_a_ramp_at_q1() -> None:
    h = 0.01
    est = FractionalDerivative(1.0, h, 64, "bdf2")
    out = [est.update(2.0 * h * n) for n in range(10)]
    assert out[0] == 0.0
    np.testing.assert_allclose(out[1:], 2.0, rtol=1e-12)
