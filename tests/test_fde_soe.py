"""The sum-of-exponentials solver: kernel accuracy, agreement with ``direct``/``fft``, q = 1, q1 != q2,
rescale, constant memory and the zero-order-hold convention for commands changing between steps."""

from __future__ import annotations

import math
import tracemalloc

import mpmath
import numpy as np
import pytest
from numba import njit

from plant_sim.fde import FdeInitializationError, FdeOperationError, solve
from plant_sim.fde.soe import SoeStepper, solve_soe
from plant_sim.fde.soe_kernels import local_weights, soe_quadrature, soe_relative_error

H = 0.01
U0 = np.array([0.1, 0.0])
# Damped, forced Duffing oscillator: u = (x, v); stable periodic response (no chaos), so that
# solver deviations are not amplified and can be compared with the stated bound.
DUFFING = np.array([4.0, 0.5, 1.0, 1.0, 1.3])


@njit(cache=True)
def duffing(t: float, u: np.ndarray, du: np.ndarray, p: np.ndarray) -> None:  # pragma: no cover
    du[0] = u[1]
    du[1] = -p[0] * u[0] - p[1] * u[1] - p[2] * u[0] ** 3 + p[3] * math.sin(p[4] * t)


@njit(cache=True)
def linear2(t: float, u: np.ndarray, du: np.ndarray, p: np.ndarray) -> None:  # pragma: no cover
    du[0] = p[0] * u[0] + p[1] * u[1]
    du[1] = p[2] * u[0] + p[3] * u[1]


@njit(cache=True)
def duffing_variational(t: float, u: np.ndarray, du: np.ndarray, p: np.ndarray) -> None:  # pragma: no cover
    # (x, v, dx, dv): the Duffing oscillator and its linearisation (homogeneous in (dx, dv)).
    du[0] = u[1]
    du[1] = -p[0] * u[0] - p[1] * u[1] - p[2] * u[0] ** 3 + p[3] * math.sin(p[4] * t)
    du[2] = u[3]
    du[3] = -(p[0] + 3.0 * p[2] * u[0] * u[0]) * u[2] - p[1] * u[3]


@njit(cache=True)
def commanded(t: float, u: np.ndarray, du: np.ndarray, p: np.ndarray) -> None:  # pragma: no cover
    # Linear oscillator with an external command p[2] in the second equation.
    du[0] = u[1]
    du[1] = -p[0] * u[0] - p[1] * u[1] - p[2]


@njit(cache=True)
def blowup(t: float, u: np.ndarray, du: np.ndarray, p: np.ndarray) -> None:  # pragma: no cover
    du[0] = u[0] * u[0]


def history_size(q: float, t: np.ndarray, u: np.ndarray, rhs: object, params: np.ndarray) -> float:
    """``max_n h^q/Gamma(q+1) sum_j b_{n-j} |F_j|``: the size of the predictor history sum."""
    f = np.empty_like(u)
    for k in range(u.shape[0]):
        rhs(t[k], u[k], f[k], params)
    absf = np.abs(f).max(axis=1)
    n = u.shape[0] - 1
    j = np.arange(n + 1)
    b = (n + 1.0 - j) ** q - (n - j) ** q
    return float(H**q / math.gamma(q + 1.0) * np.sum(b * absf))


# -- the kernel's exponential sum ---------------------------------------------------------------------


@pytest.mark.parametrize("q", [0.05, 0.3, 0.5, 0.8, 0.98, 0.999])
@pytest.mark.parametrize("tol", [1e-6, 1e-10, 1e-13])
def test_kernel_sum_meets_tolerance_on_an_independent_grid(q: float, tol: float) -> None:
    s, w = soe_quadrature(q, 8, 1e9, tol)
    assert np.all(s > 0) and np.all(w > 0)
    # A finer, differently placed grid than the construction's own check.
    assert soe_relative_error(q, s, w, 8.0, 1e9, points=40_001) < tol
    # A bounded number of modes (about 50 at 1e-6 to 140 at 1e-13 for a 1e9-step horizon).
    assert 20 <= s.shape[0] <= 160


def test_kernel_sum_degrades_only_slowly_beyond_the_horizon() -> None:
    s, w = soe_quadrature(0.98, 8, 1e6, 1e-10)
    assert soe_relative_error(0.98, s, w, 1e6, 1e7) < 1e-10
    assert soe_relative_error(0.98, s, w, 1e7, 1e8) < 1e-2


def test_q1_is_one_exact_mode() -> None:
    s, w = soe_quadrature(1.0, 8, 1e9, 1e-10)
    assert s.tolist() == [0.0] and w.tolist() == [1.0]


@pytest.mark.parametrize("q", [0.3, 0.98])
def test_local_weights_match_high_precision_dff_weights(q: float) -> None:
    lw = local_weights(q, 12)
    mpmath.mp.dps = 40
    qm = mpmath.mpf(q)
    for k in range(12):
        b_exact = (k + 1) ** qm - k**qm
        assert abs(lw[0, k] - float(b_exact)) <= 1e-15 * float(b_exact)
    for k in range(11):  # DFF a_{j,n+1} = (k+2)^{q+1} + k^{q+1} - 2(k+1)^{q+1} = A_k + B_{k+1}, k = n - j
        a_exact = (k + 2) ** (qm + 1) + k ** (qm + 1) - 2 * (k + 1) ** (qm + 1)
        assert abs(lw[1, k] + lw[2, k + 1] - float(a_exact)) <= 1e-15 * abs(float(a_exact))
    for n in range(1, 12):  # the first-node weight n^{q+1} - (n - q)(n+1)^q is A_n alone
        c_exact = n ** (qm + 1) - (n - qm) * (n + 1) ** qm
        assert abs(lw[1, n] - float(c_exact)) <= 1e-14 * abs(float(c_exact))


# -- against the exact-sum methods ----------------------------------------------------------------------


@pytest.mark.parametrize("q", [0.7, 0.98])
@pytest.mark.parametrize("tol", [1e-6, 1e-10])
def test_soe_agrees_with_direct_within_stated_tolerance(q: float, tol: float) -> None:
    n = 20_000
    ref = solve(duffing, q, U0, H, n, DUFFING, method="direct")
    _, u, done, status = solve_soe(duffing, q, U0, H, n, DUFFING, 1, tol)
    assert status == "ok" and done == n
    dev = float(np.abs(u - ref.u).max())
    bound = tol * history_size(q, ref.t, ref.u, duffing, DUFFING)
    assert dev <= bound, (dev, bound)
    assert dev > 0.0  # it is an approximation: an exact match would mean the test compares nothing


@pytest.mark.parametrize("q", [0.7, 0.98])
def test_soe_agrees_with_fft_over_1e5_steps_far_below_discretisation_error(q: float) -> None:
    # direct at N = 1e5 is O(N^2) (minutes on the CI box); fft matches direct to ~1e-12 (tests of fft).
    n = 100_000
    ref = solve(duffing, q, U0, H, n, DUFFING, method="fft")
    sol = solve(duffing, q, U0, H, n, DUFFING, method="soe", soe_tol=1e-10)
    assert sol.status == "ok" and sol.method == "soe" and sol.tol == 1e-10
    dev = float(np.abs(sol.u - ref.u).max())
    assert dev <= 1e-10 * history_size(q, ref.t, ref.u, duffing, DUFFING)
    # The scheme's own error at this h, estimated by halving h over the first 1e4 steps.
    half = solve(duffing, q, U0, H / 2, 20_000, DUFFING, method="fft")
    disc = float(np.abs(half.u[::2] - ref.u[:10_001]).max())
    assert dev < 1e-4 * disc, (dev, disc)


def test_q1_matches_direct_to_roundoff_and_the_dff_scheme_at_q1() -> None:
    n = 20_000
    ref = solve(duffing, 1.0, U0, H, n, DUFFING, method="direct")
    _, u, _, _ = solve_soe(duffing, 1.0, U0, H, n, DUFFING)
    assert np.abs(u - ref.u).max() < 1e-12
    # DFF at q = 1: rectangle-sum predictor from u0, trapezoidal corrector (running sums, plain numpy).
    f = np.empty(2)
    v = U0.copy()
    rect = np.zeros(2)
    trap = np.zeros(2)
    duffing(0.0, v, f, DUFFING)
    f_prev = f.copy()
    for k in range(200):
        rect = rect + f_prev
        vp = U0 + H * rect
        duffing((k + 1) * H, vp, f, DUFFING)
        v = U0 + 0.5 * H * (trap + f_prev + f)
        duffing((k + 1) * H, v, f, DUFFING)
        trap = trap + f_prev + f
        f_prev = f.copy()
    assert np.abs(u[200] - v).max() < 1e-14


def test_different_orders_per_component_against_direct() -> None:
    q = np.array([0.55, 0.95])
    n = 8_000
    ref = solve(duffing, q, U0, H, n, DUFFING, method="direct")
    _, u, _, _ = solve_soe(duffing, q, U0, H, n, DUFFING)
    dev = np.abs(u - ref.u).max()
    assert dev < 1e-10 * history_size(0.95, ref.t, ref.u, duffing, DUFFING)
    # ... and it is not the same as either common order.
    for qc in (0.55, 0.95):
        _, uc, _, _ = solve_soe(duffing, qc, U0, H, n, DUFFING)
        assert np.abs(uc - ref.u).max() > 1e3 * dev


def test_more_corrector_iterations_match_direct() -> None:
    n = 5_000
    ref = solve(duffing, 0.8, U0, H, n, DUFFING, method="direct", corrector_iterations=3)
    _, u, _, _ = solve_soe(duffing, 0.8, U0, H, n, DUFFING, corrector_iterations=3)
    assert np.abs(u - ref.u).max() <= 1e-10 * history_size(0.8, ref.t, ref.u, duffing, DUFFING)
    _, u1, _, _ = solve_soe(duffing, 0.8, U0, H, n, DUFFING, corrector_iterations=1)
    assert np.abs(u1 - u).max() > 1e-9


# -- stepper ------------------------------------------------------------------------------------------


def test_step_and_run_are_bitwise_identical_and_t_n_track() -> None:
    a = SoeStepper(duffing, 0.9, U0, H, DUFFING.copy())
    b = SoeStepper(duffing, 0.9, U0, H, DUFFING.copy())
    states = np.array([a.step().copy() for _ in range(3000)])
    out, done = b.run(3000)
    assert done == 3000
    assert np.array_equal(states, out[1:])
    assert a.n == 3000 and a.t == pytest.approx(30.0, abs=1e-12)


def test_step_returns_the_same_read_only_view() -> None:
    st = SoeStepper(duffing, 0.9, U0, H, DUFFING.copy())
    v1 = st.step()
    v2 = st.step()
    assert v1 is v2 and not v1.flags.writeable
    with pytest.raises(ValueError):
        v1[0] = 1.0


def test_memory_is_constant_and_steps_do_not_allocate() -> None:
    st = SoeStepper(duffing, 0.98, U0, H, DUFFING.copy())
    nbytes = st.memory_nbytes()
    st.run(10_000)
    for _ in range(1000):
        st.step()
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for _ in range(50_000):
        st.step()
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(d.size_diff for d in after.compare_to(before, "filename") if d.size_diff > 0)
    assert grown < 4096, grown  # tracemalloc's own bookkeeping, not per-step allocation (50k steps)
    assert st.memory_nbytes() == nbytes
    assert st.n == 61_000


def test_rescale_of_a_linear_system_equals_scaling_its_solution() -> None:
    p = np.array([-0.3, 1.0, -1.0, -0.2])
    q = np.array([0.8, 0.9])
    ref = SoeStepper(linear2, q, [1.0, 0.5], H, p)
    out_ref, _ = ref.run(3000)
    st = SoeStepper(linear2, q, [1.0, 0.5], H, p)
    st.run(1234)
    st.rescale(slice(None), 1e-3)
    out, _ = st.run(3000 - 1234)
    scale = np.abs(out_ref).max()
    assert np.abs(out - 1e-3 * out_ref[1234:]).max() < 1e-15 * scale
    # Without rescaling the memory too the result would be wrong: scaling only the state differs.
    wrong = SoeStepper(linear2, q, [1.0, 0.5], H, p)
    wrong.run(1234)
    wrong._u *= 1e-3
    out_w, _ = wrong.run(3000 - 1234)
    assert np.abs(out_w - 1e-3 * out_ref[1234:]).max() > 1e-6 * scale


def test_rescale_of_a_variational_subsystem_leaves_the_base_untouched() -> None:
    p = DUFFING.copy()
    q = np.array([0.9, 0.9, 0.9, 0.9])
    u0 = [0.1, 0.0, 1.0, 0.0]
    ref = SoeStepper(duffing_variational, q, u0, H, p)
    out_ref, _ = ref.run(4000)
    st = SoeStepper(duffing_variational, q, u0, H, p)
    st.run(1500)
    st.rescale([2, 3], 0.25)
    out, _ = st.run(2500)
    assert np.array_equal(out[:, :2], out_ref[1500:, :2])
    assert np.abs(out[:, 2:] - 0.25 * out_ref[1500:, 2:]).max() < 1e-14 * np.abs(out_ref[:, 2:]).max()


# -- zero-order hold of commands between steps ---------------------------------------------------------


def _zoh_reference(q: float, u0: np.ndarray, commands: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Direct O(N^2) DFF sums with the documented convention: on interval j the force is the linear
    interpolant of F(t_j, u_j; c_j) and F(t_{j+1}, u_{j+1}; c_j)."""
    n = commands.shape[0]
    lw = local_weights(q, n + 1)  # exact per-interval weights for every distance
    cp, cc = H**q / math.gamma(q + 1.0), H**q / math.gamma(q + 2.0)
    u = np.zeros((n + 1, 2))
    u[0] = u0
    fplus = np.zeros((n + 1, 2))
    fminus = np.zeros((n + 1, 2))
    f = np.empty(2)
    pp = p.copy()
    for m in range(n):
        pp[2] = commands[m]
        commanded(m * H, u[m], f, pp)
        fplus[m] = f
        up = u0 + cp * sum(lw[0, m - j] * fplus[j] for j in range(m + 1))
        base = sum(lw[1, m - j] * fplus[j] for j in range(m + 1))
        base = base + sum(lw[2, m - j] * fminus[j + 1] for j in range(m))
        commanded((m + 1) * H, up, f, pp)
        u[m + 1] = u0 + cc * (base + f)
        commanded((m + 1) * H, u[m + 1], f, pp)
        fminus[m + 1] = f
    return u


@pytest.mark.parametrize("q", [0.75, 1.0])
def test_commands_changed_between_steps_follow_the_documented_zoh(q: float) -> None:
    p = np.array([3.0, 0.4, 0.0])
    rng = np.random.default_rng(7)
    commands = np.repeat(rng.uniform(-1.0, 1.0, 15), 8)  # piecewise constant, 120 steps
    st = SoeStepper(commanded, q, U0, H, p, tol=1e-13)
    got = np.empty((commands.shape[0] + 1, 2))
    got[0] = U0
    for m, c in enumerate(commands):
        st.params[2] = c
        got[m + 1] = st.step()
    want = _zoh_reference(q, U0, commands, p)
    assert np.abs(got - want).max() < 1e-12
    # The other obvious convention (memory keeps F evaluated with the previous command) differs.
    lag = SoeStepper(commanded, q, U0, H, p)
    lagged = np.empty_like(got)
    lagged[0] = U0
    prev = 0.0
    for m, c in enumerate(commands):
        lag.params[2] = prev
        lagged[m + 1] = lag.step()
        prev = c
    assert np.abs(lagged - want).max() > 1e-6


# -- errors --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [({"q": 0.0}, "q"), ({"q": 1.5}, "q"), ({"h": -0.1}, "h"), ({"u0": [[1.0]]}, "u0"),
     ({"tol": 0.5}, "tol"), ({"q": [0.5, 0.5, 0.5]}, "q")],
)
def test_bad_inputs_name_the_value(kwargs: dict[str, object], word: str) -> None:
    args: dict[str, object] = {"q": 0.9, "u0": U0, "h": H, "params": DUFFING, "tol": 1e-10}
    args.update(kwargs)
    with pytest.raises(FdeInitializationError, match=word):
        SoeStepper(duffing, **args)  # type: ignore[arg-type]


def test_divergence_is_a_status_offline_and_an_error_online() -> None:
    # D^q u = u^2, u0 = 1 escapes in finite time.
    _, u, done, status = solve_soe(blowup, 0.9, [1.0], 0.01, 10_000, np.zeros(1))
    assert status == "diverged" and 0 < done < 10_000 and u.shape == (done + 1, 1)
    assert np.all(np.isfinite(u))
    st = SoeStepper(blowup, 0.9, [1.0], 0.01, np.zeros(1))
    with pytest.raises(FdeOperationError, match="step"):
        for _ in range(10_000):
            st.step()
    assert st.n == done


def test_progress_callback_is_called_and_changes_nothing() -> None:
    from plant_sim.model import SineRoad, SuspensionParams
    from plant_sim.model.suspension import pack_params, suspension_rhs

    p = SuspensionParams(q1=0.9, q2=0.95)
    n = 2_500
    packed = pack_params(p, SineRoad(p.A0, p.omega), 0.01, n)
    _, u_plain, done_plain, _ = solve_soe(suspension_rhs, [p.q1, p.q2], [0.0, 0.0], 0.01, n, packed)
    calls: list[tuple[int, int]] = []
    _, u_prog, done_prog, _ = solve_soe(suspension_rhs, [p.q1, p.q2], [0.0, 0.0], 0.01, n, packed,
                                        progress=lambda k, total: calls.append((k, total)),
                                        progress_chunk=1000)
    assert done_plain == done_prog == n
    assert calls == [(1000, n), (2000, n), (n, n)]
    np.testing.assert_array_equal(u_prog, u_plain)
