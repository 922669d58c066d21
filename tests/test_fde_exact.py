"""The ABM solvers against exact solutions: Mittag-Leffler, a forced linear problem, Diethelm's nonlinear
problem; observed convergence orders ≈ min(2, 1+q); q = 1 against classical RK4; per-component orders;
divergence reporting and input validation."""

from __future__ import annotations

import math
from functools import cache

import mpmath as mp
import numpy as np
import pytest
from numba import njit

from plant_sim.fde import FdeInitializationError, solve

QS = [0.3, 0.5, 0.8, 0.98, 1.0]
METHODS = ["direct", "fft"]
T_END = 1.0
H_SEQ = [2.0**-k for k in range(8, 13)]  # 256 .. 4096 steps
ML_SAMPLE_DT = 0.125


@njit(cache=True)
def relax_rhs(t, u, du, p):  # D^q u = -λ u
    du[0] = -p[0] * u[0]


@njit(cache=True)
def forced_rhs(t, u, du, p):  # D^q u = -u + t^2 + 2 t^(2-q)/Γ(3-q), u(0) = 0  =>  u = t^2
    q = p[0]
    du[0] = -u[0] + t * t + 2.0 * t ** (2.0 - q) / math.gamma(3.0 - q)


@njit(cache=True)
def diethelm_rhs(t, u, du, p):  # Diethelm, Ford & Freed (2004): u = t^8 - 3 t^(4+q/2) + 9/4 t^q
    q = p[0]
    du[0] = (
        40320.0 / math.gamma(9.0 - q) * t ** (8.0 - q)
        - 3.0 * math.gamma(5.0 + 0.5 * q) / math.gamma(5.0 - 0.5 * q) * t ** (4.0 - 0.5 * q)
        + 2.25 * math.gamma(q + 1.0)
        + (1.5 * t ** (0.5 * q) - t**4) ** 3
        - abs(u[0]) ** 1.5
    )


@njit(cache=True)
def mixed_rhs(t, u, du, p):  # component 0: relaxation (order q1); component 1: forced problem (order q2)
    du[0] = -u[0]
    q = p[0]
    du[1] = -u[1] + t * t + 2.0 * t ** (2.0 - q) / math.gamma(3.0 - q)


@njit(cache=True)
def blowup_rhs(t, u, du, p):  # u' = u^2, u(0) = 1: escapes at t = 1
    du[0] = u[0] * u[0]


def mittag_leffler(q: float, z: float) -> float:
    """E_q(z) = sum_k z^k / Γ(q k + 1) in high precision (test-only)."""
    with mp.workdps(40):
        return float(mp.nsum(lambda k: mp.mpf(z) ** k / mp.gamma(q * k + 1), [0, mp.inf]))


@cache
def _ml_samples(q: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, T_END + 1e-12, ML_SAMPLE_DT)
    return t, np.array([mittag_leffler(q, -(x**q)) for x in t])


def _max_error(problem: str, q: float, h: float, method: str) -> float:
    n = round(T_END / h)
    if problem == "mittag-leffler":
        sol = solve(relax_rhs, q, [1.0], h, n, [1.0], method=method)
        t, exact = _ml_samples(q)
        got = sol.u[:: round(ML_SAMPLE_DT / h), 0]
        return float(np.max(np.abs(got - exact)))
    rhs = forced_rhs if problem == "forced" else diethelm_rhs
    sol = solve(rhs, q, [0.0], h, n, [q], method=method)
    t = sol.t
    exact = t**2 if problem == "forced" else t**8 - 3.0 * t ** (4.0 + 0.5 * q) + 2.25 * t**q
    assert sol.status == "ok"
    return float(np.max(np.abs(sol.u[:, 0] - exact)))


def test_mittag_leffler_reference_is_right() -> None:
    assert mittag_leffler(1.0, -1.3) == pytest.approx(math.exp(-1.3), rel=1e-14)
    assert mittag_leffler(0.5, -0.7) == pytest.approx(math.exp(0.49) * math.erfc(0.7), rel=1e-14)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("problem", ["mittag-leffler", "forced", "diethelm"])
@pytest.mark.parametrize("q", QS)
def test_converges_to_exact_solution_at_order_min_2_1_plus_q(q: float, problem: str, method: str) -> None:
    errors = [_max_error(problem, q, h, method) for h in H_SEQ]
    assert errors[-1] < 1e-4, f"error {errors[-1]:.3g} at h={H_SEQ[-1]}"
    order = np.polyfit(np.log(H_SEQ[-3:]), np.log(errors[-3:]), 1)[0]
    expected = min(2.0, 1.0 + q)
    # at q = 0.3 the pre-asymptotic range is long (orders approach 1.3 from above: 1.35-1.46 here)
    tol = 0.2 if q < 0.5 else 0.05
    assert abs(order - expected) < tol, f"observed order {order:.3f}, expected {expected} ± {tol}"


@pytest.mark.parametrize("q1,q2", [(0.6, 0.9), (1.0, 0.4), (0.35, 1.0)])
def test_each_component_runs_at_its_own_order(q1: float, q2: float) -> None:
    h = 2.0**-10
    sol = solve(mixed_rhs, [q1, q2], [1.0, 0.0], h, round(T_END / h), [q2], method="fft")
    _, ml = _ml_samples(q1)
    got = sol.u[:: round(ML_SAMPLE_DT / h), 0]
    assert np.max(np.abs(got - ml)) < 5e-4
    assert np.max(np.abs(sol.u[:, 1] - sol.t**2)) < 5e-4
    wrong = solve(mixed_rhs, [q2, q1], [1.0, 0.0], h, round(T_END / h), [q1], method="fft")
    assert np.max(np.abs(wrong.u[:: round(ML_SAMPLE_DT / h), 0] - ml)) > 1e-2


# --- q = 1 against classical RK4 on the suspension (Eq. 7, paper parameters) ---------------------------


def _rk4(rhs, u0: np.ndarray, h: float, n: int, params: np.ndarray) -> np.ndarray:
    out = np.empty((n + 1, u0.size))
    out[0] = u0
    u = u0.copy()
    k = [np.empty_like(u0) for _ in range(4)]
    for i in range(n):
        t = i * h
        rhs(t, u, k[0], params)
        rhs(t + 0.5 * h, u + 0.5 * h * k[0], k[1], params)
        rhs(t + 0.5 * h, u + 0.5 * h * k[1], k[2], params)
        rhs(t + h, u + h * k[2], k[3], params)
        u = u + h / 6.0 * (k[0] + 2.0 * k[1] + 2.0 * k[2] + k[3])
        out[i + 1] = u
    return out


def test_integer_order_matches_rk4_on_the_suspension() -> None:
    from plant_sim.model import SuspensionParams
    from plant_sim.model.suspension import pack_params, suspension_rhs

    p = SuspensionParams()
    t_end, h_ref, dt_cmp = 4.0, 5e-4, 8e-3
    u0 = np.array([0.01, 0.0])
    n_ref = round(t_end / h_ref)
    ref = _rk4(suspension_rhs, u0, h_ref, n_ref, pack_params(p, None, h_ref, n_ref))[:: round(dt_cmp / h_ref)]
    scale = np.max(np.abs(ref))
    diffs = []
    for h in (4e-3, 2e-3, 1e-3):
        n = round(t_end / h)
        sol = solve(suspension_rhs, 1.0, u0, h, n, pack_params(p, None, h, n), method="fft")
        diffs.append(np.max(np.abs(sol.u[:: round(dt_cmp / h)] - ref)) / scale)
    assert diffs[-1] < 1e-4
    order = math.log(diffs[0] / diffs[2]) / math.log(4.0)
    assert abs(order - 2.0) < 0.1, f"ABM(q=1) vs RK4: observed order {order:.3f}"


def test_extra_corrector_iterations_converge_to_the_implicit_trapezoid() -> None:
    lam, h, n = 3.0, 0.05, 20
    one = solve(relax_rhs, 1.0, [1.0], h, n, [lam], method="direct", corrector_iterations=1)
    many = solve(relax_rhs, 1.0, [1.0], h, n, [lam], method="direct", corrector_iterations=60)
    trap = ((1 - lam * h / 2) / (1 + lam * h / 2)) ** np.arange(n + 1)
    np.testing.assert_allclose(many.u[:, 0], trap, rtol=1e-12)
    assert np.max(np.abs(one.u[:, 0] - trap)) > 1e-5
    fft_many = solve(relax_rhs, 1.0, [1.0], h, n, [lam], method="fft", corrector_iterations=60)
    np.testing.assert_allclose(fft_many.u, many.u, rtol=1e-13)


@pytest.mark.parametrize("method", METHODS)
def test_divergence_stops_with_time_and_partial_result(method: str) -> None:
    h = 1e-3
    sol = solve(blowup_rhs, 1.0, [1.0], h, 2000, [0.0], method=method, divergence_bound=1e6)
    assert sol.status == "diverged" and not sol.ok
    assert 0.9 < sol.t[-1] < 1.01
    assert sol.n_done == sol.t.size - 1 == sol.u.shape[0] - 1 < 2000
    assert np.all(np.isfinite(sol.u)) and np.all(np.abs(sol.u) <= 1e6)
    assert "diverged" in sol.message and "t=" in sol.message


@pytest.mark.parametrize(
    "kwargs,needle",
    [
        ({"q": 0.0}, "q"),
        ({"q": [0.5, 1.2]}, "q[1]"),
        ({"q": [0.5, 0.5, 0.5]}, "shape"),
        ({"h": -0.1}, "h="),
        ({"n_steps": 0}, "n_steps"),
        ({"u0": [np.nan, 0.0]}, "u0"),
        ({"method": "rk45"}, "method"),
        ({"corrector_iterations": 0}, "corrector_iterations"),
    ],
)
def test_bad_inputs_are_named(kwargs: dict, needle: str) -> None:
    args = {"q": 0.5, "u0": [1.0, 0.0], "h": 0.01, "n_steps": 10, "params": [1.0], "method": "fft"}
    args.update(kwargs)
    with pytest.raises(FdeInitializationError) as info:
        solve(mixed_rhs, **args)
    assert needle in str(info.value)


def test_rhs_must_be_jitted() -> None:
    with pytest.raises(FdeInitializationError, match="rhs"):
        solve(lambda t, u, du, p: None, 0.5, [1.0], 0.01, 10, [1.0])


@pytest.mark.parametrize("method", METHODS)
def test_initial_time_shifts_the_grid(method: str) -> None:
    """An autonomous problem started at t0 gives the same states on the grid t0 + n h."""
    a = solve(relax_rhs, 0.7, [1.0], 0.01, 300, [2.0], method=method, t0=0.0)
    b = solve(relax_rhs, 0.7, [1.0], 0.01, 300, [2.0], method=method, t0=5.0)
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_allclose(b.t, 5.0 + a.t, rtol=0, atol=1e-12)
    shifted = solve(forced_rhs, 0.7, [0.0], 0.01, 300, [0.7], method=method, t0=0.5)
    assert np.max(np.abs(shifted.u[:, 0] - shifted.t**2)) > 0.1  # forcing is read at t0 + n h, not n h
