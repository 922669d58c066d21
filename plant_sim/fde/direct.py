r"""The O(N²) reference: the Diethelm–Ford–Freed ABM scheme with the history sums done term by term.

The one numba kernel here, :func:`abm_block`, advances the scheme over a range of steps
``[lo, hi)``. Each history sum is split as

.. math::

    P_{n-1} = \text{acc\_p}[n] + \sum_{j=j_s}^{n-1} b_{n-1-j} F_j, \qquad
    C_{n-1} = \text{acc\_c}[n] + c_{n-1} F_0 + \sum_{j=\max(j_s,1)}^{n-1} a_{n-1-j} F_j,

where ``acc_*`` hold the contributions of ``j < j_s`` computed elsewhere. The direct method
calls it with ``j_s = 0`` and zero accumulators (so every sum is done term by term); the FFT
method (:mod:`plant_sim.fde.fft`) calls it on short leaf blocks with ``j_s = lo`` after adding
the far history by FFT convolution. Both therefore run exactly the same discrete scheme.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numba import njit, types

from plant_sim.fde.base import CaputoSolver, ProgressCallback
from plant_sim.fde.problem import FloatArray
from plant_sim.fde.rhs import RHS_TYPE, RhsPointer
from plant_sim.fde.weights import abm_weights, step_factors

_i8 = types.int64
_f8 = types.float64
_v1 = types.float64[::1]
_m2 = types.float64[:, ::1]
_BLOCK_SIG = _i8(
    RHS_TYPE, _i8, _i8, _i8, _f8, _f8, _v1, _v1, _v1, _m2, _m2, _m2, _m2, _m2, _m2, _m2, _v1, _i8, _f8, _m2
)

DIRECT_CHUNK = 4096
"""Steps per kernel call in :func:`solve_direct` (only so that a progress callback can report)."""


@njit(_BLOCK_SIG, cache=True)
def abm_block(
    rhs, lo, hi, j_start, t0, h, u0, cp, cc, bw, aw, cw, acc_p, acc_c, F, U, params, n_corr, bound, work
):  # pragma: no cover - compiled
    """Advance the ABM scheme over steps ``n = lo .. hi-1``.

    Args (all float64 arrays C-contiguous):
        rhs: ``@njit`` ``rhs(t, u, du_out, params)``.
        lo, hi, j_start: step range and first history index summed term by term.
        t0, h: grid ``t_n = t0 + n h``.
        u0 (d,): initial value; cp, cc (d,): ``h^q/Γ(q+1)``, ``h^q/Γ(q+2)`` per component.
        bw, aw, cw (d, N): predictor, corrector and first-node weights per component.
        acc_p, acc_c (d, N+1): far-history contributions to the two sums at each step.
        F (d, N+1): ``F_j`` (written for ``j`` in the range); U (N+1, d): states (written).
        params (p,): passed to ``rhs``; n_corr: corrector evaluations (>= 1);
        bound: divergence bound on ``|u_i|``; work (4, d): scratch.

    Returns:
        -1 when all steps are done, else the step index ``n`` whose state was non-finite or beyond
        ``bound`` (U and F are then valid only below ``n``).
    """
    d = u0.shape[0]
    up = work[0]
    uc = work[1]
    hc = work[2]
    fn = work[3]
    for n in range(lo, hi):
        if n == 0:
            for i in range(d):
                U[0, i] = u0[i]
            rhs(t0, u0, fn, params)
            for i in range(d):
                if not math.isfinite(fn[i]):
                    return 0
                F[i, 0] = fn[i]
            continue
        t = t0 + n * h
        j1 = j_start if j_start > 1 else 1
        for i in range(d):
            sp = acc_p[i, n]
            sc = acc_c[i, n] + cw[i, n - 1] * F[i, 0]
            for j in range(j_start, n):
                sp += bw[i, n - 1 - j] * F[i, j]
            for j in range(j1, n):
                sc += aw[i, n - 1 - j] * F[i, j]
            up[i] = u0[i] + cp[i] * sp
            hc[i] = u0[i] + cc[i] * sc
        rhs(t, up, fn, params)
        for i in range(d):
            uc[i] = hc[i] + cc[i] * fn[i]
        for _ in range(n_corr - 1):
            rhs(t, uc, fn, params)
            for i in range(d):
                uc[i] = hc[i] + cc[i] * fn[i]
        for i in range(d):
            if not (abs(uc[i]) <= bound):  # also catches NaN
                return n
        rhs(t, uc, fn, params)
        for i in range(d):
            if not math.isfinite(fn[i]):
                return n
            U[n, i] = uc[i]
            F[i, n] = fn[i]
    return -1


class AbmArrays:
    """Weights, prefactors and work arrays of one ABM run (allocated once, outside the kernels)."""

    def __init__(self, q: np.ndarray, u0: np.ndarray, h: float, n_steps: int) -> None:
        d = u0.shape[0]
        self.d = d
        self.n_nodes = n_steps + 1
        self.bw = np.empty((d, n_steps))
        self.aw = np.empty((d, n_steps))
        self.cw = np.empty((d, n_steps))
        self.cp = np.empty(d)
        self.cc = np.empty(d)
        cache: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for i in range(d):
            qi = float(q[i])
            if qi not in cache:
                cache[qi] = abm_weights(qi, n_steps)
            self.bw[i], self.aw[i], self.cw[i] = cache[qi]
            self.cp[i], self.cc[i] = step_factors(qi, h)
        self.F = np.zeros((d, self.n_nodes))
        self.U = np.zeros((self.n_nodes, d))
        self.acc_p = np.zeros((d, self.n_nodes))
        self.acc_c = np.zeros((d, self.n_nodes))
        self.work = np.zeros((4, d))


def solve_direct(
    rhs: RhsPointer,
    q: np.ndarray,
    u0: np.ndarray,
    h: float,
    n_steps: int,
    params: np.ndarray,
    corrector_iterations: int,
    t0: float,
    bound: float,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, int]:
    """Run the direct O(N²) scheme; return ``(U (n_steps+1, d), first_bad_step or -1)``.

    Inputs are assumed validated (:class:`DirectSolver` does it through ``check_problem``).
    """
    arr = AbmArrays(q, u0, h, n_steps)
    n_nodes = arr.n_nodes
    for lo in range(0, n_nodes, DIRECT_CHUNK):
        hi = min(lo + DIRECT_CHUNK, n_nodes)
        bad = abm_block(
            rhs, lo, hi, 0, t0, h, u0, arr.cp, arr.cc, arr.bw, arr.aw, arr.cw,
            arr.acc_p, arr.acc_c, arr.F, arr.U, params, corrector_iterations, bound, arr.work,
        )  # fmt: skip
        if progress is not None:
            progress(hi - 1 if bad < 0 else max(bad - 1, 0), n_steps)
        if bad >= 0:
            return arr.U, int(bad)
    return arr.U, -1


class DirectSolver(CaputoSolver):
    """The O(N²) reference: every history sum term by term (:func:`solve_direct`).

    Constructor and ``solve(n_steps)`` as :class:`~plant_sim.fde.base.CaputoSolver`.
    """

    method = "direct"
    exact_history = True
    constant_memory = False

    def _solve_impl(self, n_steps: int, progress: ProgressCallback | None) -> tuple[FloatArray, int]:
        pb = self.problem
        return solve_direct(pb.rhs_ptr, pb.q, pb.u0, pb.h, n_steps, pb.params, self.corrector_iterations,
                            pb.t0, self.divergence_bound, progress)  # fmt: skip
