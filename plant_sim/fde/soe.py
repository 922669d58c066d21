"""Online Caputo solver: the Diethelm-Ford-Freed ABM scheme with a sum-of-exponentials memory.

Scheme (component ``i``, order ``q = q_i``, ``c_P = h^q/Gamma(q+1)``, ``c_C = h^q/Gamma(q+2)``)::

    predictor  u^P_{n+1} = u0 + c_P * sum_{j=0}^{n} b_{n-j} F+_j
    corrector  u_{n+1}   = u0 + c_C * ( F(t_{n+1}, u^P_{n+1})
                                        + sum_{j=0}^{n} (A_{n-j} F+_j + B_{n-j} F-_{j+1}) )      (k>=1 for B)

with ``b_k = (k+1)^q - k^q`` and ``A_k + B_{k+1} = a_{j,n+1}`` the DFF product-trapezoid weights. These are
exactly the sums of ``direct``. The last ``L`` intervals (``n - j < L``, ``L = window``) use those weights;
older intervals are carried by ``M`` exponential modes per component and per sum, from the SOE of the kernel
``tau^(q-1) ~ sum_l w_l exp(-s_l tau)`` on ``[L, horizon_steps]`` (see ``soe_kernels``), updated by

    Y^R_l <- e^{-s_l} Y^R_l + c_rect(s_l) F+_j
    Y^T_l <- e^{-s_l} Y^T_l + c_left(s_l) F+_j + c_right(s_l) F-_{j+1}

when interval ``j`` leaves the window. Cost per step is O(L + M), memory is constant, and nothing is allocated
per step. ``q = 1`` uses one exact mode (``s = 0``), so it is exact.

Tolerance
---------
``tol`` bounds the maximum relative error of the kernel's exponential sum on ``[L, horizon_steps]``
(verified at construction on 3000 points; ``M`` is about 50 modes at 1e-6, 90-110 at 1e-10). Each
history sum is then perturbed by at most ``tol * c_P * sum_j b_{n-j} |F_j|``; for a problem that does
not amplify perturbations (dissipative, non-chaotic) the deviation from ``direct`` stays below
``tol * max_n c_P sum_j b_{n-j} |F_j|`` (tested at N = 2e4 vs direct and 1e5 vs fft; observed 0.5-2 %
of that bound). At the default 1e-10 that is ~1e-10 relative on the suspension, against ~1e-2 for the
scheme's own error at h = 0.01 (``benchmarks/solver.py``). A chaotic trajectory amplifies any
perturbation (round-off included) exponentially, for every method alike.

Zero-order hold (commands between steps)
----------------------------------------
``F+_j`` is ``F(t_j, u_j)`` evaluated with ``params`` as they are *when step j -> j+1 starts*, and
``F-_{j+1}`` is ``F(t_{j+1}, u_{j+1})`` with the same params. So on every interval ``[t_j, t_{j+1}]``
the memory holds the linear interpolant of the force *with the command that was held over that
interval*; a later change of ``params`` never rewrites the past. The predictor uses ``F+_n``, i.e. the
new command, from the first step it is held over. When params do not change, ``F+_j == F-_j`` bit for
bit and the scheme is the plain DFF one. ``solve_soe``/``run`` (constant params) reuse ``F-_j`` for
``F+_j`` (one ``rhs`` evaluation less per step); the results are bitwise identical to stepping
``SoeStepper.step`` with unchanged params.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numba
import numpy as np
from numpy.typing import ArrayLike

from plant_sim.fde.base import CaputoSolver, ProgressCallback
from plant_sim.fde.errors import FdeInitializationError, FdeOperationError
from plant_sim.fde.problem import (
    DEFAULT_BOUND,
    FloatArray,
    check_bound,
    check_count,
    check_n_steps,
    check_problem,
)
from plant_sim.fde.soe_kernels import (
    STATUS_DIVERGED,
    STATUS_OK,
    local_weights,
    mode_coefficients,
    soe_advance,
    soe_advance_specialised,
    soe_quadrature,
    soe_run,
)

#: Default number of steps done exactly with the DFF weights.
DEFAULT_WINDOW = 8
#: Default horizon (steps) on which the kernel tolerance is verified: ~11.6 days at 1 kHz.
DEFAULT_HORIZON_STEPS = 1.0e9
#: Default relative tolerance of the kernel's sum of exponentials.
DEFAULT_TOL = 1e-10

__all__ = ["DEFAULT_BOUND", "DEFAULT_HORIZON_STEPS", "DEFAULT_TOL", "DEFAULT_WINDOW", "STATUS_DIVERGED",
           "STATUS_OK", "RawStep", "SoeSolver", "SoeStepper", "solve_soe"]


class RawStep(NamedTuple):
    """The compiled one-step kernel of a :class:`SoeStepper` and the arguments bound to its arrays.

    ``kernel(*args)`` advances that stepper by one step in place (the meaning of
    :meth:`SoeStepper.raw_step`) and returns :data:`STATUS_OK` or :data:`STATUS_DIVERGED`. It checks
    nothing, raises nothing and allocates nothing; the tuple is passed as is (no per-call packing).
    """

    kernel: Callable[..., int]
    args: tuple[Any, ...]


class SoeStepper:
    """Constant-memory stepper for ``D^q u = F(t, u)`` (Caputo), see the module docstring.

    Args:
        rhs: numba ``@njit`` function ``rhs(t, u, du_out, params) -> None``.
        q: order, a float or a (d,) array, each in (0, 1].
        u0: (d,) initial values.
        h: step (s), > 0.
        params: (p,) float64 parameters; used without copying when already a C-contiguous float64
            array, so the caller and ``self.params`` share it.
        tol: relative tolerance of the kernel's exponential sum on ``[window, horizon_steps]``.
        corrector_iterations: corrector evaluations per step (>= 0; 0 = predictor only).
        t0: initial time (s).
        window: intervals done exactly with DFF weights (>= 1).
        horizon_steps: step count up to which ``tol`` is verified (it degrades slowly beyond).
        divergence_bound: a state with some ``|u_i|`` above it (or not finite) counts as diverged.

    Raises:
        FdeInitializationError: a bad argument (the message names it).
    """

    def __init__(self, rhs: Callable[..., None], q: float | ArrayLike, u0: ArrayLike, h: float,
                 params: ArrayLike, tol: float = DEFAULT_TOL, *, corrector_iterations: int = 1,
                 t0: float = 0.0, window: int = DEFAULT_WINDOW, horizon_steps: float = DEFAULT_HORIZON_STEPS,
                 divergence_bound: float = DEFAULT_BOUND) -> None:
        pb = check_problem(rhs, q, u0, h, params, t0)
        n_corr = check_count("corrector_iterations", corrector_iterations, 0)
        bound = check_bound(divergence_bound)
        window = check_count("window", window, 1)
        u0a, qa, h, pa, d = pb.u0, pb.q, pb.h, pb.params, pb.d
        quads = [soe_quadrature(float(qi), window, float(horizon_steps), float(tol)) for qi in qa]
        n_modes = max(s.shape[0] for s, _ in quads)
        coef = np.zeros((6, d, n_modes))
        lw = np.zeros((5, d, window))
        nmodes = np.zeros(d, dtype=np.int64)
        for i, (s, w) in enumerate(quads):
            qi = float(qa[i])
            coef[:, i, : s.shape[0]] = mode_coefficients(qi, s, w, window)
            nmodes[i] = s.shape[0]
            lw[:3, i, :] = local_weights(qi, window)
            lw[3, i, 0] = h**qi / math.gamma(qi + 1.0)
            lw[4, i, 0] = h**qi / math.gamma(qi + 2.0)

        self.rhs = rhs
        self.q = qa
        self.h = h
        self.t0 = pb.t0
        self.tol = float(tol)
        self.window = window
        self.horizon_steps = float(horizon_steps)
        self.n_modes = nmodes
        self.params = pa
        self._u0 = u0a.copy()
        self._u = u0a.copy()
        self._cfg = np.array([self.h, self.t0, bound])
        self._iw = np.array([0, n_corr, 0], dtype=np.int64)
        self._ring_p = np.zeros((window + 1, d))
        self._ring_m = np.zeros((window + 1, d))
        self._work = np.zeros((4, d))
        self._ymem = np.zeros((2, d, n_modes))
        self._coef = coef
        self._lw = lw
        self._nmodes = nmodes
        self._view = self._u.view()
        self._view.flags.writeable = False
        self._args = (pb.rhs_ptr, self._u, self._u0, self.params, self._cfg, self._iw, self._ring_p,
                      self._ring_m, self._work, self._ymem, self._coef, self._lw, self._nmodes)
        self._run = _entry_point(soe_run)
        self._step_args: tuple[Any, ...] = (rhs, *self._args[1:])
        self._raw: RawStep | None = None  # the compiled step kernel, on first use (prepare_step)
        self._kernel: Callable[..., int] | None = None  # self._raw unpacked (a tuple subclass unpacks slowly)
        self._kernel_args: tuple[Any, ...] = self._step_args

    # -- state ---------------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Steps completed."""
        return int(self._iw[0])

    @property
    def t(self) -> float:
        """Current time ``t0 + n h`` (s)."""
        return self.t0 + int(self._iw[0]) * self.h

    @property
    def state(self) -> FloatArray:
        """Read-only view of the (d,) state (the same object ``step`` returns)."""
        return self._view

    def memory_nbytes(self) -> int:
        """Bytes held by the solver's arrays (constant for the stepper's lifetime)."""
        arrays = (self._u, self._u0, self._cfg, self._iw, self._ring_p, self._ring_m, self._work,
                  self._ymem, self._coef, self._lw, self._nmodes)
        return int(sum(a.nbytes for a in arrays))

    # -- stepping ------------------------------------------------------------------------------------
    def prepare_step(self) -> RawStep:
        """Compile (once per rhs and process, ~1 s) the kernel behind ``step``; return it as a RawStep.

        ``kernel(*args)`` of the result is :meth:`raw_step` without its Python frame, for hot loops such
        as ``SuspensionPlant.step``. ``step`` calls this itself; call it up front to keep the JIT out of
        a real-time loop.
        """
        if self._raw is None:
            args = self._step_args
            ep = _specialised_entry_point(args)
            if ep is None:  # pragma: no cover - numba internals changed: slower, same numbers
                ep, args = soe_advance, self._args
            self._raw = RawStep(ep, args)
            self._kernel, self._kernel_args = ep, args
        return self._raw

    def raw_step(self) -> int:
        """Advance one step in place with the current ``params`` held over it, without checks or allocation.

        The new state is written into the array behind :attr:`state`; ``n`` and ``t`` advance.

        Returns:
            :data:`STATUS_OK` (0), or :data:`STATUS_DIVERGED` (1) when the new state would be non-finite
            or beyond ``divergence_bound``: the state, the memory and ``n`` are then left at step ``n``.
            Nothing is raised (a caller raises its own error, as ``step`` and ``SuspensionPlant.step`` do).
        """
        kernel = self._kernel if self._kernel is not None else self.prepare_step().kernel
        return kernel(*self._kernel_args)

    def step(self) -> FloatArray:
        """Advance one step with the current ``params`` held over it; return the read-only state view.

        Raises:
            FdeOperationError: the new state is not finite or beyond ``divergence_bound`` (the state
                is left at step ``n``). ``solve_soe`` reports divergence as a status instead.
        """
        kernel = self._kernel if self._kernel is not None else self.prepare_step().kernel
        if kernel(*self._kernel_args) != STATUS_OK:
            raise FdeOperationError(f"solution not finite at t = {self.t0 + (self.n + 1) * self.h:.6g} s "
                                    f"(step {self.n + 1})")
        return self._view

    def run(self, n_steps: int, out: FloatArray | None = None) -> tuple[FloatArray, int]:
        """Take ``n_steps`` steps in one kernel call (params held constant); returns (states, n_done).

        ``states`` is (n_steps+1, d) with row 0 the state before the call. Stops early on divergence.
        """
        d = self._u.shape[0]
        if out is None:
            out = np.empty((int(n_steps) + 1, d))
        if out.shape != (int(n_steps) + 1, d) or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise FdeInitializationError(
                f"out must be a C-contiguous float64 array of shape ({n_steps + 1}, {d})")
        done = int(self._run(*self._args, out))
        return out, done

    def rescale(self, index: int | slice | ArrayLike, factor: float) -> None:
        """Multiply components ``index`` of u0, the state, the local window and all memories by ``factor``.

        For a linear homogeneous sub-system this equals scaling its solution from the start.
        """
        idx = np.arange(self._u.shape[0])[index]  # type: ignore[index]
        self._u0[idx] *= factor
        self._u[idx] *= factor
        self._ring_p[:, idx] *= factor
        self._ring_m[:, idx] *= factor
        self._ymem[:, idx, :] *= factor


def _specialised_entry_point(args: tuple[Any, ...]) -> Callable[..., int] | None:
    """Compile ``soe_advance_specialised`` for these arguments (rhs dispatcher first) and return its
    compiled wrapper, which skips numba's per-call type dispatch; None if numba's internals differ."""
    try:
        sig = tuple(numba.typeof(a) for a in args)
        soe_advance_specialised.compile(sig)
        ep = soe_advance_specialised.overloads[sig].entry_point  # type: ignore[attr-defined]
    except Exception:  # pragma: no cover
        return None
    return ep if callable(ep) else None  # type: ignore[no-any-return]


def _entry_point(dispatcher: Any) -> Callable[..., int]:
    """The compiled wrapper of the kernel's one signature (skips the per-call type dispatch); the
    dispatcher itself if numba's internals differ (still correct)."""
    try:
        (sig,) = dispatcher.signatures
        ep = dispatcher.overloads[sig].entry_point
        if callable(ep):
            return ep  # type: ignore[no-any-return]
    except Exception:  # pragma: no cover - numba internals changed; still correct, just slower
        pass
    return dispatcher  # type: ignore[no-any-return]


def _run(stepper: SoeStepper, n: int, progress: ProgressCallback | None, progress_chunk: int
         ) -> tuple[FloatArray, int]:
    """Run ``n`` steps of ``stepper`` into one (n+1, d) array; return (states, steps done)."""
    if progress is None:
        return stepper.run(n)
    out = np.empty((n + 1, stepper.state.shape[0]))
    done = 0
    while done < n:
        k = min(int(progress_chunk), n - done)
        _, got = stepper.run(k, out[done : done + k + 1])  # row slices stay C-contiguous
        done += got
        progress(done, n)
        if got < k:
            break
    return out, done


def solve_soe(rhs: Callable[..., None], q: float | ArrayLike, u0: ArrayLike, h: float, n_steps: int,
              params: ArrayLike, corrector_iterations: int = 1, tol: float = DEFAULT_TOL, t0: float = 0.0,
              *, divergence_bound: float = DEFAULT_BOUND,
              progress: ProgressCallback | None = None,
              progress_chunk: int = 100_000) -> tuple[FloatArray, FloatArray, int, str]:
    """Solve ``D^q u = F(t, u)`` for ``n_steps`` steps with the SOE scheme (params constant).

    Returns ``(t, u, n_done, status)``: t (n_done+1,), u (n_done+1, d), steps completed, and
    ``"ok"`` or ``"diverged"`` (then the arrays hold the partial, finite solution).
    With ``progress``, the steps run in kernel calls of ``progress_chunk`` steps into one preallocated
    array, and ``progress(steps_done, n_steps)`` is called after each (the result is bitwise the same).

    Raises:
        FdeInitializationError: a bad argument.
    """
    n = check_n_steps(n_steps, 0)
    stepper = SoeStepper(rhs, q, u0, h, params, tol, corrector_iterations=corrector_iterations, t0=t0,
                         divergence_bound=divergence_bound)
    out, done = _run(stepper, n, progress, progress_chunk)
    u = out[: done + 1]
    t = stepper.t0 + np.arange(done + 1, dtype=np.float64) * stepper.h
    return t.astype(np.float64, copy=False), u, done, "ok" if done == n else "diverged"


class SoeSolver(CaputoSolver):
    """The DFF scheme with a sum-of-exponentials memory, offline (a :class:`SoeStepper` run in one go).

    Constructor and ``solve(n_steps)`` as :class:`~plant_sim.fde.base.CaputoSolver`, plus ``tol``: the
    relative tolerance (finite, > 0; verified range 1e-15 .. 1e-2) of the kernel's exponential sum.
    Memory is constant in the number of steps (the (N+1, d) output aside).
    """

    method = "soe"
    exact_history = False
    constant_memory = True

    def __init__(self, rhs: Callable[..., None], q: float | ArrayLike, u0: ArrayLike, h: float,
                 params: ArrayLike, t0: float = 0.0, *, corrector_iterations: int = 1,
                 divergence_bound: float = DEFAULT_BOUND, tol: float = DEFAULT_TOL) -> None:
        super().__init__(rhs, q, u0, h, params, t0, corrector_iterations=corrector_iterations,
                         divergence_bound=divergence_bound)
        tol_f = float(tol)
        if not (math.isfinite(tol_f) and tol_f > 0.0):
            raise FdeInitializationError(f"soe tol={tol!r} must be finite and > 0")
        self._tol = tol_f
        self._stepper = self._new_stepper()  # builds (and so checks) the quadrature for tol now

    def _new_stepper(self) -> SoeStepper:
        pb = self.problem
        return SoeStepper(pb.rhs, pb.q, pb.u0, pb.h, pb.params, self._tol,
                          corrector_iterations=self.corrector_iterations, t0=pb.t0,
                          divergence_bound=self.divergence_bound)

    @property
    def tol(self) -> float:
        """The relative tolerance of the kernel's sum of exponentials."""
        return self._tol

    def _solve_impl(self, n_steps: int, progress: ProgressCallback | None) -> tuple[FloatArray, int]:
        stepper = self._stepper if self._stepper.n == 0 else self._new_stepper()
        self._stepper = stepper
        out, done = _run(stepper, n_steps, progress, 100_000)
        return out, (-1 if done == n_steps else done + 1)
