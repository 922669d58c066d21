"""The dispatcher :func:`solve` for Caputo problems ``D^q u = F(t, u)``, ``0 < q_i <= 1``."""

from __future__ import annotations

import importlib
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from plant_sim.fde.errors import FdeInitializationError, FdeOperationError
from plant_sim.fde.rhs import RhsPointer, check_rhs
from plant_sim.fde.solution import FdeSolution

METHODS = ("direct", "fft", "soe")
DEFAULT_BOUND = 1e8
"""Default divergence bound on ``|u_i|`` (state units)."""


def _as_orders(q: Any, d: int) -> np.ndarray:
    qa = np.asarray(q, dtype=np.float64)
    if qa.ndim == 0:
        qa = np.full(d, float(qa))
    if qa.shape != (d,):
        raise FdeInitializationError(f"q must be a float or have shape ({d},) like u0, got shape {qa.shape}")
    for i, qi in enumerate(qa):
        if not (math.isfinite(qi) and 0.0 < qi <= 1.0):
            raise FdeInitializationError(f"order q[{i}]={qi!r} must be in (0, 1]")
    return np.ascontiguousarray(qa)


def validate_inputs(
    rhs: Any, q: Any, u0: Any, h: Any, n_steps: Any, params: Any, corrector_iterations: Any, t0: Any
) -> tuple[RhsPointer, np.ndarray, np.ndarray, float, int, np.ndarray, int, float]:
    """Check and normalise the inputs of :func:`solve`; raises FdeInitializationError naming the bad one."""
    rhs_ptr = check_rhs(rhs)
    u0a = np.array(u0, dtype=np.float64, ndmin=1)
    if u0a.ndim != 1 or u0a.shape[0] == 0:
        raise FdeInitializationError(f"u0 must be 1-dimensional and non-empty, got shape {u0a.shape}")
    if not np.all(np.isfinite(u0a)):
        raise FdeInitializationError(f"u0={u0a.tolist()!r} must be finite")
    qa = _as_orders(q, u0a.shape[0])
    try:
        hf = float(h)
    except (TypeError, ValueError) as err:
        raise FdeInitializationError(f"h={h!r} must be a number") from err
    if not (math.isfinite(hf) and hf > 0.0):
        raise FdeInitializationError(f"h={h!r} must be finite and > 0")
    if isinstance(n_steps, bool) or int(n_steps) != n_steps or int(n_steps) < 1:
        raise FdeInitializationError(f"n_steps={n_steps!r} must be an integer >= 1")
    pa = np.ascontiguousarray(np.array(params, dtype=np.float64, ndmin=1))
    if pa.ndim != 1:
        raise FdeInitializationError(f"params must be 1-dimensional, got shape {pa.shape}")
    if (
        isinstance(corrector_iterations, bool)
        or int(corrector_iterations) != corrector_iterations
        or int(corrector_iterations) < 1
    ):
        raise FdeInitializationError(f"corrector_iterations={corrector_iterations!r} must be an integer >= 1")
    t0f = float(t0)
    if not math.isfinite(t0f):
        raise FdeInitializationError(f"t0={t0!r} must be finite")
    return rhs_ptr, qa, np.ascontiguousarray(u0a), hf, int(n_steps), pa, int(corrector_iterations), t0f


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
    progress: Callable[[int, int], None] | None = None,
) -> FdeSolution:
    r"""Solve the Caputo system ``D^q u = F(t, u)``, ``u(t0) = u0``, by the DFF ABM predictor–corrector.

    Each component ``i`` has its own order ``q_i`` in (0, 1]; ``q = 1`` gives the integer-order
    Euler-predictor / trapezoidal-corrector scheme through the same code. See
    :mod:`plant_sim.fde.weights` for the scheme.

    Args:
        rhs: numba ``@njit`` function ``rhs(t, u, du_out, params)`` writing ``F(t, u)`` into ``du_out`` (d,).
        q: order, scalar or (d,).
        u0: (d,) initial values.
        h: step (> 0); n_steps: number of steps (>= 1); params: (p,) passed to ``rhs``.
        method: ``"direct"`` (O(N²) reference), ``"fft"`` (O(N log² N), same scheme), ``"soe"``
            (sum-of-exponentials kernel, :mod:`plant_sim.fde.soe`, tolerance ``soe_tol``).
        corrector_iterations: corrector evaluations per step (1 is the classical PECE).
        t0: initial time.
        divergence_bound: stop with status ``"diverged"`` when some ``|u_i|`` exceeds it or a value is
            not finite (direct and fft; ``soe`` applies its own check).
        progress: optional callback ``progress(steps_done, n_steps)``.

    Returns:
        FdeSolution; on divergence ``status == "diverged"``, ``message`` names the step and time, and
        ``t``/``u`` hold the valid partial result.

    Raises:
        FdeInitializationError: an invalid input (named in the message).
        FdeOperationError: the ``"soe"`` backend is not available.
    """
    rhs_ptr, qa, u0a, hf, n, pa, n_corr, t0f = validate_inputs(
        rhs, q, u0, h, n_steps, params, corrector_iterations, t0
    )
    if method not in METHODS:
        raise FdeInitializationError(f"method={method!r} must be one of {', '.join(METHODS)}")
    bound = float(divergence_bound)
    if not bound > 0.0:
        raise FdeInitializationError(f"divergence_bound={divergence_bound!r} must be > 0")
    start = time.perf_counter()
    tol: float | None = None
    if method == "soe":
        tol = float(soe_tol)
        if not (math.isfinite(tol) and tol > 0.0):
            raise FdeInitializationError(f"soe_tol={soe_tol!r} must be finite and > 0")
        try:
            soe = importlib.import_module("plant_sim.fde.soe")
        except ImportError as err:
            raise FdeOperationError(f"method 'soe' is unavailable: {err}") from err
        t_arr, u_arr, n_done, status = soe.solve_soe(rhs, qa, u0a, hf, n, pa, n_corr, tol, t0f,
                                                      progress=progress)
        wall = time.perf_counter() - start
        t_arr = np.asarray(t_arr)[: n_done + 1]
        u_arr = np.asarray(u_arr)[: n_done + 1]
        if status == "ok":
            message = f"completed {n_done} steps"
        else:
            message = f"diverged after {n_done} steps, at t={t0f + (n_done + 1) * hf:.6g}"
        return FdeSolution(
            t_arr, u_arr, qa, hf, method, tol, wall, str(status), message, int(n_done), n, n_corr
        )
    if method == "direct":
        from plant_sim.fde.direct import solve_direct as backend
    else:
        from plant_sim.fde.fft import solve_fft as backend
    U, bad = backend(rhs_ptr, qa, u0a, hf, n, pa, n_corr, t0f, bound, progress)
    wall = time.perf_counter() - start
    if bad < 0:
        n_done, status, message = n, "ok", f"completed {n} steps"
    else:
        n_done = max(bad - 1, 0)
        status = "diverged"
        message = (
            f"diverged at step {bad}, t={t0f + bad * hf:.6g} (state non-finite or |u| > {bound:g}); "
            f"{n_done} steps kept"
        )
    t_arr = t0f + hf * np.arange(n_done + 1, dtype=np.float64)
    return FdeSolution(
        t_arr, U[: n_done + 1].copy(), qa, hf, method, tol, wall, status, message, n_done, n, n_corr
    )
