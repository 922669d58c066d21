r"""Diethelm–Ford–Freed fractional Adams–Bashforth–Moulton weights, cancellation-free.

For a Caputo problem :math:`D^q u = F(t, u)`, :math:`0 < q \le 1`, on the grid :math:`t_n = t_0 + nh`,
the DFF predictor–corrector is

.. math::

    u^P_{n+1} = u_0 + \frac{h^q}{\Gamma(q+1)} \sum_{j=0}^{n} b_{n-j} F_j, \qquad
    u_{n+1} = u_0 + \frac{h^q}{\Gamma(q+2)} \Big( F(t_{n+1}, u^P_{n+1}) + c_n F_0
              + \sum_{j=1}^{n} a_{n-j} F_j \Big)

with

* predictor  :math:`b_k = (k+1)^q - k^q`,
* corrector  :math:`a_k = (k+2)^{q+1} - 2(k+1)^{q+1} + k^{q+1}` (the weight of :math:`F_j`, :math:`k = n-j`),
* first node :math:`c_n = n^{q+1} - (n-q)(n+1)^q` (the weight of :math:`F_0`).

For q = 1 these are b = 1, a = 2, c = 1: Euler predictor and trapezoidal corrector.

The textbook differences of large powers lose about ``log10(k)`` (b), ``2 log10(k)`` (a, c) digits.
Here they are evaluated without cancellation:

* :math:`b_k = k^q \operatorname{expm1}(q \operatorname{log1p}(1/k))`;
* :math:`a_k = 2 (k+1)^{q-1} \sum_{m \ge 1} \binom{q+1}{2m} s^{2m-2}`, :math:`s = 1/(k+1)`: the even part
  of the binomial series of :math:`(1 \pm s)^{q+1}`; every term is positive for
  :math:`1 < q+1 \le 2`, so the sum has no cancellation; :math:`a_0 = 2\,\operatorname{expm1}(q \ln 2)`;
* :math:`c_n = (q+1) n^{q-1} \sum_{m \ge 2} \binom{q}{m-1} \frac{m-1}{m} n^{2-m}` for n ≥ 2 (the orders
  0 and 1 of the expansion cancel exactly and are dropped; the rest alternates with a ratio below 1/3),
  :math:`c_0 = q`, :math:`c_1 = q 2^q - \operatorname{expm1}(q \ln 2)`.

All are accurate to a few ulp (about 1e-15 relative) for every k up to 1e7 and beyond
(``tests/test_fde_weights.py`` checks them against mpmath). The scalar functions are numba
``@njit`` so other kernels (the sum-of-exponentials stepper) can call them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant_sim.fde.problem import check_count, check_order

_LN2 = math.log(2.0)
_SERIES_RTOL = 1e-17
_SERIES_MAX_TERMS = 200


@njit(cache=True)
def b_weight(q: float, k: int) -> float:
    """Predictor weight ``(k+1)^q - k^q`` for ``k >= 0``, cancellation-free."""
    if k == 0:
        return 1.0
    kf = float(k)
    return kf**q * math.expm1(q * math.log1p(1.0 / kf))


@njit(cache=True)
def a_weight(q: float, k: int) -> float:
    """Corrector weight ``(k+2)^(q+1) - 2 (k+1)^(q+1) + k^(q+1)`` for ``k >= 0``, cancellation-free."""
    if k == 0:
        return 2.0 * math.expm1(q * _LN2)
    p = q + 1.0
    s2 = 1.0 / (float(k) + 1.0)
    s2 = s2 * s2
    term = 0.5 * p * q  # binom(p, 2)
    total = term
    for m in range(1, _SERIES_MAX_TERMS):
        # binom(p, 2m+2) s^(2m) from binom(p, 2m) s^(2m-2)
        term *= (p - 2.0 * m) * (p - 2.0 * m - 1.0) / ((2.0 * m + 1.0) * (2.0 * m + 2.0)) * s2
        total += term
        if abs(term) <= _SERIES_RTOL * total:
            break
    return 2.0 * (float(k) + 1.0) ** (q - 1.0) * total


@njit(cache=True)
def c_weight(q: float, n: int) -> float:
    """Weight of ``F_0`` in the corrector of step ``n -> n+1``: ``n^(q+1) - (n-q)(n+1)^q``."""
    if n == 0:
        return q
    if n == 1:
        return q * 2.0**q - math.expm1(q * _LN2)
    x = 1.0 / float(n)
    coef = q  # binom(q, m-1) at m = 2
    xp = 1.0  # x^(m-2)
    total = 0.5 * q
    for m in range(3, _SERIES_MAX_TERMS):
        coef *= (q - m + 2.0) / (m - 1.0)  # binom(q, m-1)
        xp *= x
        term = coef * (m - 1.0) / m * xp
        total += term
        if abs(term) <= _SERIES_RTOL * abs(total):
            break
    return (q + 1.0) * float(n) ** (q - 1.0) * total


@njit(cache=True)
def fill_weights(q: float, b_out: np.ndarray, a_out: np.ndarray, c_out: np.ndarray) -> None:
    """Write ``b_k``, ``a_k``, ``c_k`` for ``k = 0 .. len-1`` into the three (n,) output arrays."""
    for k in range(b_out.shape[0]):
        b_out[k] = b_weight(q, k)
    for k in range(a_out.shape[0]):
        a_out[k] = a_weight(q, k)
    for k in range(c_out.shape[0]):
        c_out[k] = c_weight(q, k)


def abm_weights(q: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(b, a, c)``, each ``(n,)`` float64, for order ``q`` in (0, 1].

    Raises:
        FdeInitializationError: ``q`` outside (0, 1] or ``n`` negative.
    """
    q = check_order(q)
    n = check_count("number of weights n", n, 0)
    b = np.empty(n)
    a = np.empty(n)
    c = np.empty(n)
    fill_weights(q, b, a, c)
    return b, a, c


def step_factors(q: float, h: float) -> tuple[float, float]:
    """Return ``(h^q / Gamma(q+1), h^q / Gamma(q+2))``: the predictor and corrector prefactors."""
    hq = h**q
    return hq / math.gamma(q + 1.0), hq / math.gamma(q + 2.0)
