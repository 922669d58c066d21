"""Sum-of-exponentials (SOE) quadrature of the Caputo kernel and the numba step kernels.

Kernel approximation
--------------------
In units of the step ``h`` the Adams-Bashforth-Moulton history sums are integrals of the kernel
``tau**(q-1)`` (``tau = (t_{n+1} - s) / h``) against the piecewise-constant (predictor) or piecewise-linear
(corrector) interpolant of ``F``. With ``beta = 1 - q``::

    tau**(-beta) = 1/Gamma(beta) * int_0^inf  s**(beta-1) * exp(-s*tau) ds                    (1)

``soe_quadrature`` discretises (1) for ``tau`` in ``[window, horizon]``:

* ``[0, s0]``, ``s0 = 1/horizon``: Gauss-Jacobi with the weight ``s**(beta-1)`` (the singular part, exact
  for polynomials; ``exp(-s*tau)`` is smooth there while ``s0*tau <~ 10``);
* ``[s0, s_max]``, ``s_max = (ln(1/tol) + 8) / window``: Gauss-Legendre panels of width 4 in ``x = ln s``
  (the integrand ``exp(beta*x) exp(-exp(x) tau)`` is entire in ``x``).

This is the construction of Jiang, Zhang, Zhang & Zhang (Commun. Comput. Phys. 21, 2017) with log-variable
panels. The number of Gauss-Legendre nodes per panel is increased until the maximum relative error of the
exponential sum, checked on 3000 log-spaced points of ``[window, horizon]``, is below ``tol / 2``; the
result is therefore *verified*, not assumed. Beyond ``horizon`` the error grows slowly: it is still below
``tol`` at ``10*horizon`` and of order 1e-3..1e-1 at ``100*horizon``.

For ``q = 1`` the kernel is the constant 1 and the sum is one exact mode with ``s = 0``.

Step kernels
------------
``soe_advance`` advances one step of the Diethelm-Ford-Freed scheme; the local window (the last ``L``
intervals) uses the exact product-rectangle / product-trapezoid weights, older intervals live in ``2*M``
exponential memories per component, updated by recurrences (see ``plant_sim/fde/soe.py`` for the
equations and the ZOH convention). Kernels are pure functions over arrays and allocate nothing.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
from numba import njit, types
from numpy.polynomial.legendre import leggauss
from numpy.typing import NDArray

from plant_sim.fde.errors import FdeInitializationError
from plant_sim.fde.problem import check_count, check_order
from plant_sim.fde.rhs import RHS_TYPE

FloatArray = NDArray[np.float64]

#: Width of a Gauss-Legendre panel in ``x = ln s``.
PANEL_WIDTH = 4.0
#: Gauss-Jacobi nodes on ``[0, 1/horizon]``.
JACOBI_NODES = 10
#: Points of the verification grid on ``[window, horizon]``.
CHECK_POINTS = 3000
#: Status codes returned by the kernels.
STATUS_OK = 0
STATUS_DIVERGED = 1


def gauss_jacobi_01(n: int, b: float) -> tuple[FloatArray, FloatArray]:
    """Gauss-Jacobi nodes and weights on ``[0, 1]`` for the weight ``x**b`` (``b > -1``), Golub-Welsch.

    Raises:
        ValueError: if ``n < 1`` or ``b <= -1``.
    """
    if n < 1 or not b > -1.0:
        raise ValueError(f"gauss_jacobi_01 needs n >= 1 and b > -1, got n={n}, b={b}")
    # Jacobi polynomials on [-1, 1] with weight (1 - x)**0 * (1 + x)**b.
    a_ = 0.0
    ab = a_ + b
    k = np.arange(n, dtype=np.float64)
    denom = (2.0 * k + ab) * (2.0 * k + ab + 2.0)
    diag = np.empty(n)
    for i in range(n):
        diag[i] = (b - a_) / (ab + 2.0) if i == 0 else (b * b - a_ * a_) / denom[i]
    kk = np.arange(1, n, dtype=np.float64)
    off = np.sqrt(
        4.0 * kk * (kk + a_) * (kk + b) * (kk + ab)
        / ((2.0 * kk + ab) ** 2 * (2.0 * kk + ab + 1.0) * (2.0 * kk + ab - 1.0))
    )
    jac = np.diag(diag) + np.diag(off, 1) + np.diag(off, -1)
    x, vec = np.linalg.eigh(jac)
    mu0 = 2.0 ** (ab + 1.0) * math.gamma(a_ + 1.0) * math.gamma(b + 1.0) / math.gamma(ab + 2.0)
    w = mu0 * vec[0] ** 2
    # t = (1 + x)/2: (1 + x)**b dx = 2**(b+1) t**b dt
    return (1.0 + x) / 2.0, w / 2.0 ** (b + 1.0)


def _soe_candidate(beta: float, window: float, horizon: float, tol: float, per_panel: int
                   ) -> tuple[FloatArray, FloatArray]:
    s0 = 1.0 / horizon
    s_max = (math.log(1.0 / tol) + 8.0) / window
    xs, ws = gauss_jacobi_01(JACOBI_NODES, beta - 1.0)
    nodes = [xs * s0]
    weights = [ws * s0**beta]
    x0, x1 = math.log(s0), math.log(s_max)
    n_panels = max(1, math.ceil((x1 - x0) / PANEL_WIDTH))
    edges = np.linspace(x0, x1, n_panels + 1)
    g, gw = leggauss(per_panel)
    for a, b in itertools.pairwise(edges):
        x = 0.5 * (a + b) + 0.5 * (b - a) * g
        nodes.append(np.exp(x))
        weights.append(0.5 * (b - a) * gw * np.exp(beta * x))
    return np.concatenate(nodes), np.concatenate(weights) / math.gamma(beta)


def soe_relative_error(q: float, s: FloatArray, w: FloatArray, tau_lo: float, tau_hi: float,
                       points: int = CHECK_POINTS) -> float:
    """Max over log-spaced ``tau`` in ``[tau_lo, tau_hi]`` of ``|sum w exp(-s tau) / tau**(q-1) - 1|``."""
    tau = np.geomspace(tau_lo, tau_hi, points)
    approx = np.exp(-np.outer(tau, s)) @ w
    return float(np.max(np.abs(approx * tau ** (1.0 - q) - 1.0)))


def soe_quadrature(q: float, window: int, horizon: float, tol: float) -> tuple[FloatArray, FloatArray]:
    """Exponents ``s``, weights ``w``: ``tau**(q-1) ~ sum_l w_l exp(-s_l tau)`` on ``[window, horizon]``.

    The maximum relative error on that interval is verified to be below ``tol / 2``. Results are
    memoised per argument tuple (fresh copies are returned).

    Raises:
        FdeInitializationError (a ``ValueError``): for ``q`` outside ``(0, 1]``, ``window < 1``,
            ``horizon <= window`` or ``tol`` outside ``[1e-15, 1e-2]``, or if no candidate reaches ``tol``
            (not expected in that range).
    """
    n_window = check_count("window", window, 1)
    s, w = _soe_quadrature_cached(check_order(q), n_window, float(horizon), float(tol))
    return s.copy(), w.copy()


@functools.lru_cache(maxsize=64)
def _soe_quadrature_cached(q: float, window: int, horizon: float, tol: float
                           ) -> tuple[FloatArray, FloatArray]:
    """Uncached body of :func:`soe_quadrature`."""
    if not horizon > window:
        raise FdeInitializationError(f"horizon_steps must exceed the window ({window}), got {horizon}")
    if not 1e-15 <= tol <= 1e-2:
        raise FdeInitializationError(f"tol must be in [1e-15, 1e-2], got {tol}")
    if q == 1.0:
        return np.zeros(1), np.ones(1)
    beta = 1.0 - q
    err = math.inf
    # Nodes per panel needed grow like 1.5 log10(1/tol) (measured); start a little below that.
    first = max(4, int(1.5 * math.log10(1.0 / tol)) - 2)
    for per_panel in range(first, 64):
        s, w = _soe_candidate(beta, float(window), float(horizon), tol, per_panel)
        err = soe_relative_error(q, s, w, float(window), float(horizon))
        if err < 0.5 * tol:
            return s, w
    raise FdeInitializationError(f"no sum of exponentials reached tol={tol} for q={q} (best {err:.3e})")


def _phi_rect(s: float) -> float:
    """``int_0^1 exp(-s x) dx``."""
    if s < 1e-3:
        return 1.0 - s / 2.0 + s * s / 6.0 - s**3 / 24.0
    return -math.expm1(-s) / s


def _phi_lin(s: float) -> tuple[float, float]:
    """``(int_0^1 exp(-s x) x dx, int_0^1 exp(-s x) (1 - x) dx)`` without cancellation."""
    if s < 1.0:
        a = b = 0.0
        term = 1.0  # (-s)**m / m!
        for m in range(30):
            a += term / (m + 2.0)
            b += term / ((m + 1.0) * (m + 2.0))
            term *= -s / (m + 1.0)
        return a, b
    e = math.exp(-s)
    return (1.0 - e * (1.0 + s)) / (s * s), (s - 1.0 + e) / (s * s)


def mode_coefficients(q: float, s: FloatArray, w: FloatArray, window: int) -> FloatArray:
    """The (6, M) mode table: decay, predictor weight, corrector weight, c_rect, c_left, c_right.

    With ``Y^R_l(m) = sum_{j<m} F+_j c_rect e^{-s_l (m-1-j)}`` and
    ``Y^T_l(m) = sum_{j<m} (c_left F+_j + c_right F-_{j+1}) e^{-s_l (m-1-j)}`` the history parts are
    ``q * sum_l w_l e^{-s_l L} Y^R_l`` (predictor) and ``q (q+1) * sum_l w_l e^{-s_l L} Y^T_l`` (corrector).
    """
    m = s.shape[0]
    out = np.empty((6, m))
    for i in range(m):
        si = float(s[i])
        out[0, i] = math.exp(-si)
        wl = float(w[i]) * math.exp(-si * window)
        out[1, i] = q * wl
        out[2, i] = q * (q + 1.0) * wl
        out[3, i] = _phi_rect(si)
        out[4, i], out[5, i] = _phi_lin(si)
    return out


def local_weights(q: float, window: int) -> FloatArray:
    """The (3, L) exact DFF weights per interval at distance ``k = n - j`` (``0 <= k < L``).

    ``b_k = q int_k^{k+1} tau^{q-1}``, ``A_k = q(q+1) int_k^{k+1} tau^{q-1} (tau - k)`` (weight of ``F_j``),
    ``B_k = q(q+1) int_k^{k+1} tau^{q-1} (k + 1 - tau)`` (weight of ``F_{j+1}``), so that the DFF predictor
    weight is ``b_k`` and the corrector weight ``a_{j,n+1} = A_{n-j} + B_{n-j+1}``. ``k = 0`` in closed
    form (``b = 1, A = q, B = 1``), ``k >= 1`` by 40-point Gauss-Legendre (smooth integrand, no
    difference of large powers).
    """
    out = np.empty((3, window))
    out[:, 0] = (1.0, q, 1.0)
    g, gw = leggauss(40)
    x = 0.5 * (g + 1.0)
    gw = 0.5 * gw
    for k in range(1, window):
        ker = (k + x) ** (q - 1.0)
        out[0, k] = q * float(gw @ ker)
        out[1, k] = q * (q + 1.0) * float(gw @ (ker * x))
        out[2, k] = q * (q + 1.0) * float(gw @ (ker * (1.0 - x)))
    return out


_i8 = types.int64
_v1 = types.float64[::1]
_iv = types.int64[::1]
_m2 = types.float64[:, ::1]
_m3 = types.float64[:, :, ::1]
_ADVANCE_SIG = _i8(RHS_TYPE, _v1, _v1, _v1, _v1, _iv, _m2, _m2, _m2, _m3, _m3, _m3, _iv)
_RUN_SIG = _i8(RHS_TYPE, _v1, _v1, _v1, _v1, _iv, _m2, _m2, _m2, _m3, _m3, _m3, _iv, _m2)


def _advance_py(rhs, u, u0, params, cfg, iw, ring_p, ring_m, work, ymem, coef, lw, nmodes):
    """Advance one step ``t_n -> t_{n+1}``; returns STATUS_OK or STATUS_DIVERGED (state then not advanced).

    ``rhs`` is a first-class function (pass a ``plant_sim.fde.rhs.RhsPointer``), so the kernel is
    compiled once and cached whatever the rhs. Divergence: a non-finite value or ``|u_i| > cfg[2]``.
    Arrays: u, u0 (d,); params (p,); cfg = [h, t0, bound]; iw = [n, corrector_iterations, plus_from_minus];
    ring_p, ring_m (L+1, d): F+ and F- at nodes mod L+1; work (4, d); ymem (2, d, M): Y^R, Y^T;
    coef (6, d, M) from ``mode_coefficients``; lw (5, d, L): b, A, B, then row 3 [0] = h^q/Gamma(q+1),
    row 4 [0] = h^q/Gamma(q+2); nmodes (d,).
    """
    n = iw[0]
    d = u.shape[0]
    nloc = lw.shape[2]
    nring = ring_p.shape[0]
    h = cfg[0]
    t_n = cfg[1] + n * h
    t_n1 = cfg[1] + (n + 1) * h
    fplus = work[0]
    up = work[1]
    fp = work[2]
    base = work[3]
    slot = n % nring
    # F+_n: the force at t_n with the command held over [t_n, t_{n+1}].
    if iw[2] == 1 and n > 0:
        for i in range(d):
            fplus[i] = ring_m[slot, i]
    else:
        rhs(t_n, u, fplus, params)
    for i in range(d):
        ring_p[slot, i] = fplus[i]
    # Interval j = n - L leaves the local window: fold it into the exponential memories.
    if n >= nloc:
        sj = (n - nloc) % nring
        sj1 = (n - nloc + 1) % nring
        for i in range(d):
            fj = ring_p[sj, i]
            fj1 = ring_m[sj1, i]
            for m in range(nmodes[i]):
                dec = coef[0, i, m]
                ymem[0, i, m] = dec * ymem[0, i, m] + coef[3, i, m] * fj
                ymem[1, i, m] = dec * ymem[1, i, m] + (coef[4, i, m] * fj + coef[5, i, m] * fj1)
    kmax = n if n < nloc - 1 else nloc - 1
    for i in range(d):
        acc_p = 0.0
        acc_c = 0.0
        # Node n - k sits in ring slot (slot - k) mod R; walk down without integer division.
        r = slot
        for k in range(kmax + 1):
            fpk = ring_p[r, i]
            acc_p += lw[0, i, k] * fpk
            acc_c += lw[1, i, k] * fpk
            if k >= 1:
                rm = r + 1 if r + 1 < nring else 0  # slot of node n - k + 1
                acc_c += lw[2, i, k] * ring_m[rm, i]
            r = r - 1 if r > 0 else nring - 1
        # Four partial sums each (a fixed order, so still deterministic) break the add latency chain.
        p0 = p1 = p2 = p3 = 0.0
        c0 = c1 = c2 = c3 = 0.0
        nm = nmodes[i]
        m4 = nm - nm % 4
        for m in range(0, m4, 4):
            p0 += coef[1, i, m] * ymem[0, i, m]
            p1 += coef[1, i, m + 1] * ymem[0, i, m + 1]
            p2 += coef[1, i, m + 2] * ymem[0, i, m + 2]
            p3 += coef[1, i, m + 3] * ymem[0, i, m + 3]
            c0 += coef[2, i, m] * ymem[1, i, m]
            c1 += coef[2, i, m + 1] * ymem[1, i, m + 1]
            c2 += coef[2, i, m + 2] * ymem[1, i, m + 2]
            c3 += coef[2, i, m + 3] * ymem[1, i, m + 3]
        for m in range(m4, nm):
            p0 += coef[1, i, m] * ymem[0, i, m]
            c0 += coef[2, i, m] * ymem[1, i, m]
        hist_p = (p0 + p1) + (p2 + p3)
        hist_c = (c0 + c1) + (c2 + c3)
        up[i] = u0[i] + lw[3, i, 0] * (acc_p + hist_p)
        base[i] = acc_c + hist_c
    for _ in range(iw[1]):
        rhs(t_n1, up, fp, params)
        for i in range(d):
            up[i] = u0[i] + lw[4, i, 0] * (base[i] + fp[i])
    rhs(t_n1, up, fp, params)
    for i in range(d):
        if not (math.isfinite(up[i]) and math.isfinite(fp[i]) and abs(up[i]) <= cfg[2]):
            return STATUS_DIVERGED
    s1 = (n + 1) % nring
    for i in range(d):
        u[i] = up[i]
        ring_m[s1, i] = fp[i]
    iw[0] = n + 1
    return STATUS_OK


#: The cached kernel: ``rhs`` a first-class function (``RhsPointer``); compiled once for every rhs.
soe_advance = njit(_ADVANCE_SIG, cache=True)(_advance_py)
#: The same body specialised on the rhs *dispatcher* (compiled per rhs and process, not cached). Called
#: through its compiled entry point it costs ~0.1 us from Python, against ~2.5 us for unboxing an
#: ``RhsPointer``; it is what ``SoeStepper.step`` uses. IEEE semantics (no fastmath) make the two
#: variants bitwise identical.
soe_advance_specialised = njit(cache=False)(_advance_py)


@njit(_RUN_SIG, cache=True)
def soe_run(rhs, u, u0, params, cfg, iw, ring_p, ring_m, work, ymem, coef, lw, nmodes, out):
    """Run ``out.shape[0] - 1`` steps, writing the states into ``out`` (row 0 = the current state).

    Returns the number of steps completed (fewer on divergence).
    """
    n_steps = out.shape[0] - 1
    d = u.shape[0]
    for i in range(d):
        out[0, i] = u[i]
    iw[2] = 0  # the first step evaluates F+ afresh (params may have changed since the last step)
    for k in range(n_steps):
        if k == 1:
            iw[2] = 1
        if soe_advance(rhs, u, u0, params, cfg, iw, ring_p, ring_m, work, ymem, coef, lw, nmodes) != 0:
            iw[2] = 0
            return k
        for i in range(d):
            out[k + 1, i] = u[i]
    iw[2] = 0
    return n_steps
