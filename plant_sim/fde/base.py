r"""The solver interface of :mod:`plant_sim.fde`, shaped like scipy's ``OdeSolver``.

One base class, :class:`CaputoSolver`, holds everything the methods share: it validates the problem
once (through :func:`~plant_sim.fde.problem.check_problem`), times the run, turns the backend's
"first bad step" into a status and a message, and builds the :class:`~plant_sim.fde.solution.FdeSolution`.
A method is a subclass that sets the class attributes and implements one method, ``_solve_impl``:

- :class:`~plant_sim.fde.direct.DirectSolver` (``"direct"``): exact history sums term by term, O(N²) time,
  O(N) memory; the reference.
- :class:`~plant_sim.fde.fft.FftSolver` (``"fft"``): the same sums by FFT convolution, O(N log² N) time,
  O(N) memory; the same discrete scheme to round-off.
- :class:`~plant_sim.fde.soe.SoeSolver` (``"soe"``): the history carried by a sum of exponentials to a
  relative tolerance ``tol``, O(N) time, constant memory (the offline face of the online
  :class:`~plant_sim.fde.soe.SoeStepper`).

All of them run the Diethelm–Ford–Freed ABM predictor–corrector for ``D^q u = F(t, u)``,
``0 < q_i <= 1`` (see :mod:`plant_sim.fde.weights`), with the rhs signature of :mod:`plant_sim.fde.rhs`.

.. code-block:: python

    solver = FftSolver(rhs, q, u0, h, params, t0=0.0, corrector_iterations=1)
    sol = solver.solve(n_steps)            # FdeSolution; solve(...) dispatches by method name
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike

from plant_sim.fde.problem import (
    DEFAULT_BOUND,
    CaputoProblem,
    FloatArray,
    check_bound,
    check_count,
    check_n_steps,
    check_problem,
)
from plant_sim.fde.solution import FdeSolution

ProgressCallback = Callable[[int, int], None]
"""``progress(steps_done, n_steps)``, called by the backends between blocks of steps."""


class CaputoSolver:
    """Base class of the offline Caputo solvers: one constructor signature, one ``solve``.

    Args:
        rhs: numba ``@njit`` function ``rhs(t, u, du_out, params) -> None`` writing ``F(t, u)`` (d,).
        q: order, a float or (d,), each in (0, 1].
        u0: (d,) initial values (Caputo: ``u(t0) = u0``).
        h: step (> 0; seconds for the suspension).
        params: (p,) float64 parameters passed to ``rhs``.
        t0: initial time.
        corrector_iterations: corrector evaluations per step (>= 1; 1 is the classical PECE).
        divergence_bound: a state with some ``|u_i|`` above it, or a non-finite value, ends the run
            with status ``"diverged"``.

    Class attributes:
        method: the name :func:`~plant_sim.fde.solve` dispatches on.
        exact_history: True when the history sums are the scheme's exact ones (``direct``, ``fft``);
            False when they are approximated to a tolerance (``soe``).
        constant_memory: True when memory does not grow with the number of steps.

    Raises:
        FdeInitializationError: an invalid input (named in the message), at construction.
    """

    method: ClassVar[str] = ""
    exact_history: ClassVar[bool] = True
    constant_memory: ClassVar[bool] = False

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
    ) -> None:
        self.problem: CaputoProblem = check_problem(rhs, q, u0, h, params, t0)
        self.corrector_iterations = check_count("corrector_iterations", corrector_iterations, 1)
        self.divergence_bound = check_bound(divergence_bound)

    @property
    def tol(self) -> float | None:
        """The tolerance of an approximated history (None for the exact-sum methods)."""
        return None

    def solve(self, n_steps: int, progress: ProgressCallback | None = None) -> FdeSolution:
        """Take ``n_steps`` steps from ``(t0, u0)``; return the solution (partial on divergence).

        Args:
            n_steps: number of steps (>= 1).
            progress: optional callback ``progress(steps_done, n_steps)``.

        Returns:
            FdeSolution with ``status == "ok"``, or ``"diverged"`` with the valid partial result and a
            message naming the step and the time.

        Raises:
            FdeInitializationError: ``n_steps`` is not an integer >= 1.
            FdeOperationError: the backend failed (not divergence, which is a status).
        """
        n = check_n_steps(n_steps)
        pb = self.problem
        start = time.perf_counter()
        states, bad = self._solve_impl(n, progress)
        wall = time.perf_counter() - start
        if bad < 0:
            n_done, status, message = n, "ok", f"completed {n} steps"
        else:
            n_done = max(bad - 1, 0)
            status = "diverged"
            message = (
                f"diverged at step {bad}, t={pb.t0 + bad * pb.h:.6g} (state non-finite or "
                f"|u| > {self.divergence_bound:g}); {n_done} steps kept"
            )
        u = states if states.shape[0] == n_done + 1 else states[: n_done + 1].copy()
        t = pb.t0 + pb.h * np.arange(n_done + 1, dtype=np.float64)
        return FdeSolution(
            t, u, pb.q, pb.h, self.method, self.tol, wall, status, message, n_done, n,
            self.corrector_iterations,
        )

    def _solve_impl(self, n_steps: int, progress: ProgressCallback | None) -> tuple[FloatArray, int]:
        """Run the method (inputs already validated); the one method a subclass implements.

        Returns:
            ``(states, bad)``: ``states`` has at least ``n_done + 1`` rows of shape (d,), row 0 = ``u0``;
            ``bad`` is -1 when all ``n_steps`` steps are done, else the first step whose state was
            non-finite or beyond the bound (rows below it are valid).
        """
        raise NotImplementedError
