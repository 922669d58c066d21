r"""The ABM scheme with its history sums by FFT convolution on a recursive block split.

Same discrete scheme as :mod:`plant_sim.fde.direct` (the same kernel advances every step); only
the evaluation of the history sums differs. The step range ``[0, N]`` is cut into leaf blocks of
``base`` steps, arranged as the leaves of a binary tree (Hairer–Lubich–Schlichte 1985, as in
Garrappa's ``fde12``). When the left child ``[e-L, e)`` of a node is finished, its contribution

.. math::

    \text{acc}[n] \mathrel{+}= \sum_{j=e-L}^{e-1} w_{n-1-j} F_j, \qquad n \in [e, e+L),

is added to the right child by one circular FFT convolution of length ``2L`` (the weight indices
``n-1-j`` lie in ``[0, 2L-2]``, and the wrapped part of the circular product falls outside the
kept outputs). Inside a leaf the remaining near history is summed term by term by
:func:`~plant_sim.fde.direct.abm_block`. After leaf ``b`` exactly one such update is due, of size
``L = base * 2^{tz(b+1)}`` (``tz``: trailing zeros), so the Python loop is flat, not recursive.

Cost: O(N log² N) arithmetic (a level of size L does N/(2L) FFTs of length 2L), O(N) memory.
``numpy.fft`` does the transforms; the weight spectra of each level are computed once.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from plant_sim.fde.base import CaputoSolver, ProgressCallback
from plant_sim.fde.direct import AbmArrays, abm_block
from plant_sim.fde.problem import DEFAULT_BOUND, FloatArray, check_count
from plant_sim.fde.rhs import RhsPointer

LEAF_STEPS = 128
"""Default leaf block length (steps summed term by term)."""

_SPECTRUM_CACHE_MAX_BYTES = 512 * 1024 * 1024
"""Weight spectra are kept per level while their total stays below this (64·d·L bytes per level)."""


def _trailing_zeros(x: int) -> int:
    return (x & -x).bit_length() - 1


class _Spectra:
    """rfft of the weight segments ``w[0:2L]`` per level, stacked as (2, d, L+1): predictor, corrector."""

    def __init__(self, bw: np.ndarray, aw: np.ndarray) -> None:
        self.bw = bw
        self.aw = aw
        self.cache: dict[int, np.ndarray] = {}
        self.cached_bytes = 0

    def get(self, L: int) -> np.ndarray:
        spec = self.cache.get(L)
        if spec is not None:
            return spec
        d, n_w = self.bw.shape
        seg = np.zeros((2, d, 2 * L))
        m = min(2 * L, n_w)
        seg[0, :, :m] = self.bw[:, :m]
        seg[1, :, :m] = self.aw[:, :m]
        spec = np.fft.rfft(seg, axis=-1)
        if self.cached_bytes + spec.nbytes <= _SPECTRUM_CACHE_MAX_BYTES:
            self.cache[L] = spec
            self.cached_bytes += spec.nbytes
        return spec


def solve_fft(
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
    leaf_steps: int = LEAF_STEPS,
) -> tuple[np.ndarray, int]:
    """Run the FFT-accelerated scheme; return ``(U (n_steps+1, d), first_bad_step or -1)``.

    Inputs are assumed validated (:class:`FftSolver` does it through ``check_problem``).
    """
    arr = AbmArrays(q, u0, h, n_steps)
    n_nodes = arr.n_nodes
    spectra = _Spectra(arr.bw, arr.aw)
    F, acc_p, acc_c = arr.F, arr.acc_p, arr.acc_c
    n_leaves = -(-n_nodes // leaf_steps)
    report_every = max(1, n_leaves // 200)
    for b in range(n_leaves):
        lo = b * leaf_steps
        hi = min(lo + leaf_steps, n_nodes)
        bad = abm_block(
            rhs, lo, hi, lo, t0, h, u0, arr.cp, arr.cc, arr.bw, arr.aw, arr.cw,
            acc_p, acc_c, F, arr.U, params, corrector_iterations, bound, arr.work,
        )  # fmt: skip
        if bad >= 0:
            if progress is not None:
                progress(max(bad - 1, 0), n_steps)
            return arr.U, int(bad)
        if progress is not None and (b % report_every == 0 or hi == n_nodes):
            progress(hi - 1, n_steps)
        if hi == n_nodes:
            break
        # the finished left child [e-L, e) feeds the right child [e, e+L)
        e = hi
        L = leaf_steps << _trailing_zeros(b + 1)
        start = e - L
        n_out = min(L, n_nodes - e)
        G = np.fft.rfft(F[:, start:e], n=2 * L, axis=-1)  # (d, L+1)
        spec = spectra.get(L)
        prod = spec * G  # (2, d, L+1)
        if start == 0:
            # the corrector sum excludes j = 0 (F_0 carries the separate weight c_n);
            # the transform of a unit impulse at 0 is 1, so remove F_0 from the corrector input
            prod[1] = spec[1] * (G - F[:, 0:1])
        conv = np.fft.irfft(prod, n=2 * L, axis=-1)
        acc_p[:, e : e + n_out] += conv[0, :, L - 1 : L - 1 + n_out]
        acc_c[:, e : e + n_out] += conv[1, :, L - 1 : L - 1 + n_out]
    return arr.U, -1


class FftSolver(CaputoSolver):
    """The DFF scheme with its far history by FFT convolution (:func:`solve_fft`), O(N log² N).

    Constructor and ``solve(n_steps)`` as :class:`~plant_sim.fde.base.CaputoSolver`, plus
    ``leaf_steps`` (>= 1): the leaf block length summed term by term (default :data:`LEAF_STEPS`).
    """

    method = "fft"
    exact_history = True
    constant_memory = False

    def __init__(
        self,
        rhs: Callable[..., None],
        q: float | ArrayLike,
        u0: ArrayLike,
        h: float,
        params: ArrayLike,
        t0: float = 0.0,
        *,
        corrector_iterations: int = 1,
        divergence_bound: float = DEFAULT_BOUND,
        leaf_steps: int = LEAF_STEPS,
    ) -> None:
        super().__init__(rhs, q, u0, h, params, t0, corrector_iterations=corrector_iterations,
                         divergence_bound=divergence_bound)  # fmt: skip
        self.leaf_steps = check_count("leaf_steps", leaf_steps, 1)

    def _solve_impl(self, n_steps: int, progress: ProgressCallback | None) -> tuple[FloatArray, int]:
        pb = self.problem
        return solve_fft(pb.rhs_ptr, pb.q, pb.u0, pb.h, n_steps, pb.params, self.corrector_iterations, pb.t0,
                         self.divergence_bound, progress, self.leaf_steps)  # fmt: skip
