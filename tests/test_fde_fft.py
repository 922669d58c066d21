"""The FFT block-split solver runs the same discrete scheme as the direct O(N²) sum."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from plant_sim.fde import solve
from plant_sim.fde.direct import solve_direct
from plant_sim.fde.fft import solve_fft
from plant_sim.fde.rhs import check_rhs
from plant_sim.model import SuspensionParams
from plant_sim.model.suspension import pack_params, suspension_rhs


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("q", [0.98, 0.7])
def test_fft_matches_direct_on_the_suspension_at_20000_steps(q: float) -> None:
    p = SuspensionParams(q1=q, q2=q)
    h, n = 0.01, 20_000
    packed = pack_params(p, None, h, n)
    d = solve(suspension_rhs, [q, q], [0.0, 0.0], h, n, packed, method="direct")
    f = solve(suspension_rhs, [q, q], [0.0, 0.0], h, n, packed, method="fft")
    assert d.status == f.status == "ok"
    assert f.u.shape == d.u.shape == (n + 1, 2)
    assert np.max(np.abs(d.u)) > 0.1  # a non-trivial trajectory
    assert _rel(f.u, d.u) <= 1e-11


@njit(cache=True)
def coupled_rhs(t, u, du, p):  # a damped, forced, nonlinear pair (different orders per component)
    du[0] = u[1] - p[0] * u[0]
    du[1] = math.sin(p[1] * t) - u[0] - p[2] * u[0] ** 3 - 0.3 * u[1]


@settings(max_examples=25, deadline=None)
@given(
    q1=st.floats(0.15, 1.0),
    q2=st.floats(0.15, 1.0),
    n=st.integers(1, 1500),
    leaf=st.sampled_from([1, 2, 3, 8, 128]),
    omega=st.floats(0.5, 3.0),
    y0=st.floats(-1.0, 1.0),
)
def test_fft_equals_direct_for_unequal_orders(q1: float, q2: float, n: int, leaf: int, omega: float,
                                              y0: float) -> None:  # fmt: skip
    rhs = check_rhs(coupled_rhs)
    q = np.array([q1, q2])
    u0 = np.array([y0, 0.0])
    params = np.array([0.2, omega, 0.1])
    ud, bad_d = solve_direct(rhs, q, u0, 0.05, n, params, 1, 0.0, 1e8)
    uf, bad_f = solve_fft(rhs, q, u0, 0.05, n, params, 1, 0.0, 1e8, None, leaf)
    assert bad_d == bad_f == -1
    scale = max(float(np.max(np.abs(ud))), 1e-300)
    assert float(np.max(np.abs(uf - ud))) <= 1e-12 * scale


def test_fft_detects_divergence_at_the_same_step_as_direct() -> None:
    p = SuspensionParams(A0=0.5, q1=0.9, q2=0.9)
    h, n = 0.01, 5000
    packed = pack_params(p, None, h, n)
    d = solve(suspension_rhs, [0.9, 0.9], [0.0, 0.0], h, n, packed, method="direct")
    f = solve(suspension_rhs, [0.9, 0.9], [0.0, 0.0], h, n, packed, method="fft")
    assert d.status == f.status == "diverged"
    assert d.n_done == f.n_done < n
    np.testing.assert_allclose(f.u, d.u, rtol=1e-11, atol=1e-14)


def test_progress_callback_reaches_the_end() -> None:
    seen: list[tuple[int, int]] = []
    p = SuspensionParams(q1=0.9, q2=0.9)
    h, n = 0.01, 3000
    for method in ("direct", "fft"):
        seen.clear()
        solve(suspension_rhs, [0.9, 0.9], [0.0, 0.0], h, n, pack_params(p, None, h, n), method=method,
              progress=lambda done, total: seen.append((done, total)))  # fmt: skip
        assert seen and seen[-1] == (n, n)
        assert all(a <= b for (a, _), (b, _) in itertools.pairwise(seen))
