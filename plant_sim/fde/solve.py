"""The dispatcher :func:`solve` for Caputo problems ``D^q u = F(t, u)``, ``0 < q_i <= 1``.

``solve(..., method=name)`` builds the :class:`~plant_sim.fde.base.CaputoSolver` subclass registered
under ``name`` (:data:`METHODS`) and runs it. The backend modules are imported on first use, so
importing :mod:`plant_sim.fde` does not load (or JIT-load) the numba kernels of every method.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

import numpy as np

from plant_sim.fde.base import CaputoSolver, ProgressCallback
from plant_sim.fde.errors import FdeInitializationError, FdeOperationError
from plant_sim.fde.problem import DEFAULT_BOUND
from plant_sim.fde.solution import FdeSolution

#: method name -> (module, class) of its solver.
SOLVERS: dict[str, tuple[str, str]] = {
    "direct": ("plant_sim.fde.direct", "DirectSolver"),
    "fft": ("plant_sim.fde.fft", "FftSolver"),
    "soe": ("plant_sim.fde.soe", "SoeSolver"),
}
METHODS = tuple(SOLVERS)

__all__ = ["DEFAULT_BOUND", "METHODS", "SOLVERS", "solve", "solver_class"]


def solver_class(method: str) -> type[CaputoSolver]:
    """The solver class of ``method`` (``"direct"``, ``"fft"`` or ``"soe"``), its module imported now.

    Raises:
        FdeInitializationError: an unknown method name.
        FdeOperationError: the method's backend cannot be imported.
    """
    if method not in SOLVERS:
        raise FdeInitializationError(f"method={method!r} must be one of {', '.join(METHODS)}")
    module_name, class_name = SOLVERS[method]
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise FdeOperationError(f"method {method!r} is unavailable: {err}") from err
    cls: type[CaputoSolver] = getattr(module, class_name)
    return cls


def solve(
    rhs: Callable[..., None],
    q: float | np.ndarray,
    u0: np.ndarray,
    h: float,
    n_steps: int,
    params: np.ndarray,
    method: str = "fft",
    corrector_iterations: int = 1,
    soe_tol: float = 1e-10,
    t0: float = 0.0,
    *,
    divergence_bound: float = DEFAULT_BOUND,
    progress: ProgressCallback | None = None,
) -> FdeSolution:
    r"""Solve the Caputo system ``D^q u = F(t, u)``, ``u(t0) = u0``, by the DFF ABM predictor–corrector.

    Each component ``i`` has its own order ``q_i`` in (0, 1]; ``q = 1`` gives the integer-order
    Euler-predictor / trapezoidal-corrector scheme through the same code. See
    :mod:`plant_sim.fde.weights` for the scheme. Equivalent to
    ``solver_class(method)(rhs, q, u0, h, params, t0, ...).solve(n_steps, progress)``.

    Args:
        rhs: numba ``@njit`` function ``rhs(t, u, du_out, params)`` writing ``F(t, u)`` into ``du_out`` (d,).
        q: order, scalar or (d,).
        u0: (d,) initial values.
        h: step (> 0); n_steps: number of steps (>= 1); params: (p,) passed to ``rhs``.
        method: ``"direct"`` (O(N²) reference), ``"fft"`` (O(N log² N), same scheme), ``"soe"``
            (sum-of-exponentials kernel, :mod:`plant_sim.fde.soe`, tolerance ``soe_tol``).
        corrector_iterations: corrector evaluations per step (1 is the classical PECE).
        soe_tol: the ``"soe"`` kernel tolerance (ignored by the other methods).
        t0: initial time.
        divergence_bound: stop with status ``"diverged"`` when some ``|u_i|`` exceeds it or a value is
            not finite (every method).
        progress: optional callback ``progress(steps_done, n_steps)``.

    Returns:
        FdeSolution; on divergence ``status == "diverged"``, ``message`` names the step and time, and
        ``t``/``u`` hold the valid partial result.

    Raises:
        FdeInitializationError: an invalid input (named in the message).
        FdeOperationError: the method's backend is not available.
    """
    cls = solver_class(method)
    if method == "soe":
        solver = cls(rhs, q, u0, h, params, t0, corrector_iterations=corrector_iterations,
                     divergence_bound=divergence_bound, tol=soe_tol)  # type: ignore[call-arg]
    else:
        solver = cls(rhs, q, u0, h, params, t0, corrector_iterations=corrector_iterations,
                     divergence_bound=divergence_bound)
    return solver.solve(n_steps, progress)
