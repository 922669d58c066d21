"""DFF ABM weights: cancellation-free values against mpmath up to k = 1e7, and exact identities."""

from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest

from plant_sim.fde import FdeInitializationError
from plant_sim.fde.weights import a_weight, abm_weights, b_weight, c_weight, step_factors

QS = [0.01, 0.3, 0.5, 0.8, 0.98, 1.0]
KS = sorted({*range(0, 64), *(int(k) for k in np.logspace(2, 7, 60)), 10**7 - 1, 10**7})
RTOL = 2e-15


def _exact(q: float, k: int) -> tuple[mp.mpf, mp.mpf, mp.mpf]:
    with mp.workdps(60):
        qm, K = mp.mpf(q), mp.mpf(k)
        b = (K + 1) ** qm - K**qm
        a = (K + 2) ** (qm + 1) - 2 * (K + 1) ** (qm + 1) + K ** (qm + 1)
        c = K ** (qm + 1) - (K - qm) * (K + 1) ** qm
        return b, a, c


@pytest.mark.parametrize("q", QS)
def test_weights_match_mpmath_to_1e15_up_to_1e7(q: float) -> None:
    worst = [0.0, 0.0, 0.0]
    for k in KS:
        exact = _exact(q, k)
        got = (b_weight(q, k), a_weight(q, k), c_weight(q, k))
        for i in range(3):
            if exact[i] == 0:
                assert got[i] == 0.0
                continue
            worst[i] = max(worst[i], float(abs((mp.mpf(got[i]) - exact[i]) / exact[i])))
    assert max(worst) < RTOL, f"q={q}: worst relative errors (b, a, c) = {worst}"


def test_textbook_differences_would_fail_this_check() -> None:
    """The naive difference of powers at k = 1e7 is far off: the check above has teeth."""
    q, k = 0.5, 10**7
    naive = (k + 2.0) ** 1.5 - 2.0 * (k + 1.0) ** 1.5 + k**1.5
    exact = float(_exact(q, k)[1])
    assert abs(naive - exact) / exact > 1e-6
    assert abs(a_weight(q, k) - exact) / exact < RTOL


@pytest.mark.parametrize("q", QS)
def test_predictor_weights_telescope(q: float) -> None:
    b, _, _ = abm_weights(q, 5000)
    n = np.arange(1, 5001)
    np.testing.assert_allclose(np.cumsum(b), n.astype(float) ** q, rtol=1e-13)


@pytest.mark.parametrize("q", QS)
def test_corrector_is_exact_for_constant_forcing(q: float) -> None:
    """1 + c_n + sum_{k<n} a_k = (q+1)(n+1)^q: the product-trapezoidal rule integrates a constant exactly."""
    _, a, c = abm_weights(q, 3000)
    n = np.arange(3000)
    total = 1.0 + c + np.concatenate([[0.0], np.cumsum(a)[:-1]])
    np.testing.assert_allclose(total, (q + 1.0) * (n + 1.0) ** q, rtol=1e-13)


def test_integer_order_weights_are_trapezoidal() -> None:
    b, a, c = abm_weights(1.0, 100)
    np.testing.assert_allclose(b, 1.0, rtol=3e-16)
    np.testing.assert_allclose(a, 2.0, rtol=3e-16)
    np.testing.assert_allclose(c, 1.0, rtol=3e-16)
    assert step_factors(1.0, 0.1) == pytest.approx((0.1, 0.05), rel=1e-15)
    assert step_factors(0.5, 0.01)[0] == pytest.approx(0.1 / math.gamma(1.5), rel=1e-15)


@pytest.mark.parametrize("q", [0.0, -0.1, 1.01, float("nan")])
def test_bad_order_is_named(q: float) -> None:
    with pytest.raises(FdeInitializationError, match="q="):
        abm_weights(q, 10)
