"""The one place that validates a Caputo problem ``D^q u = F(t, u)``, ``u(t0) = u0``.

Every entry point of :mod:`plant_sim.fde` (the :class:`~plant_sim.fde.base.CaputoSolver` family behind
:func:`~plant_sim.fde.solve`, the online :class:`~plant_sim.fde.soe.SoeStepper`, the weight tables of
:mod:`plant_sim.fde.weights`) checks its orders ``q``, initial values ``u0``, step ``h``, parameters,
initial time and step counts here, so a bad value gets the same message wherever it enters
(messages name the value, e.g. ``order q[1]=1.2 must be in (0, 1]``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from plant_sim.fde.errors import FdeInitializationError
from plant_sim.fde.rhs import RhsPointer, check_rhs

FloatArray = NDArray[np.float64]

DEFAULT_BOUND = 1e8
"""Default divergence bound on ``|u_i|`` (state units), for every method."""


@dataclass(frozen=True, eq=False)
class CaputoProblem:
    """A validated problem ``D^q u = F(t, u)``, ``u(t0) = u0``, on the grid ``t_n = t0 + n h``.

    Attributes:
        rhs: the numba ``@njit`` dispatcher ``rhs(t, u, du_out, params)``.
        rhs_ptr: the same rhs as a first-class function pointer (for the cached kernels).
        q: (d,) orders, each in (0, 1].
        u0: (d,) finite initial values (a private copy).
        h: step (> 0, time units of ``t``, s for the suspension).
        params: (p,) float64 C-contiguous parameters; the caller's array itself when it already was one
            (so a caller may write into it between online steps).
        t0: initial time.
    """

    rhs: Callable[..., None]
    rhs_ptr: RhsPointer
    q: FloatArray
    u0: FloatArray
    h: float
    params: FloatArray
    t0: float

    @property
    def d(self) -> int:
        """Dimension of the state."""
        return int(self.u0.shape[0])


def check_order(q: float, name: str = "q") -> float:
    """One Caputo order as a float in (0, 1].

    Raises:
        FdeInitializationError: ``q`` is not a number or lies outside (0, 1] (named, with its value).
    """
    try:
        qf = float(q)
    except (TypeError, ValueError) as err:
        raise FdeInitializationError(f"order {name}={q!r} must be a number in (0, 1]") from err
    if not (math.isfinite(qf) and 0.0 < qf <= 1.0):
        raise FdeInitializationError(f"order {name}={qf!r} must be in (0, 1]")
    return qf


def check_orders(q: float | ArrayLike, d: int) -> FloatArray:
    """The orders as a (d,) float64 array: a scalar is broadcast, an array must have shape (d,).

    Raises:
        FdeInitializationError: a wrong shape, or a component outside (0, 1] (named ``q[i]``).
    """
    qa = np.array(q, dtype=np.float64)
    if qa.ndim == 0:
        qa = np.full(d, float(qa))
    if qa.shape != (d,):
        raise FdeInitializationError(f"q must be a float or have shape ({d},) like u0, got shape {qa.shape}")
    for i, qi in enumerate(qa):
        check_order(qi, f"q[{i}]")
    return np.ascontiguousarray(qa)


def check_count(name: str, value: float, minimum: int) -> int:
    """An integer count ``>= minimum`` (an integral float is accepted, a bool is not).

    Raises:
        FdeInitializationError: ``value`` is not an integer ``>= minimum`` (``name`` in the message).
    """
    try:
        count = int(value)
        ok = not isinstance(value, bool) and count == value and count >= minimum
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise FdeInitializationError(f"{name}={value!r} must be an integer >= {minimum}")
    return count


def check_n_steps(n_steps: float, minimum: int = 1) -> int:
    """The number of steps as an int ``>= minimum``; raises FdeInitializationError naming ``n_steps``."""
    return check_count("n_steps", n_steps, minimum)


def check_step(h: float) -> float:
    """The step as a finite float > 0; raises FdeInitializationError naming ``h``."""
    try:
        hf = float(h)
    except (TypeError, ValueError) as err:
        raise FdeInitializationError(f"h={h!r} must be a number") from err
    if not (math.isfinite(hf) and hf > 0.0):
        raise FdeInitializationError(f"h={h!r} must be finite and > 0")
    return hf


def check_bound(divergence_bound: float) -> float:
    """The divergence bound as a float > 0; raises FdeInitializationError naming ``divergence_bound``."""
    try:
        bound = float(divergence_bound)
    except (TypeError, ValueError) as err:
        raise FdeInitializationError(f"divergence_bound={divergence_bound!r} must be a number > 0") from err
    if not bound > 0.0:
        raise FdeInitializationError(f"divergence_bound={divergence_bound!r} must be > 0")
    return bound


def check_problem(
    rhs: Callable[..., None], q: float | ArrayLike, u0: ArrayLike, h: float, params: ArrayLike,
    t0: float = 0.0,
) -> CaputoProblem:
    """Validate and normalise a problem; the shared front door of every solver.

    Args:
        rhs: numba ``@njit`` ``rhs(t, u, du_out, params)`` writing ``F(t, u)`` into ``du_out`` (d,).
        q: order, a float or (d,), each in (0, 1].
        u0: (d,) initial values (a scalar is a 1-vector).
        h: step (> 0).
        params: (p,) parameters passed to ``rhs`` (a scalar is a 1-vector); not copied when already a
            C-contiguous float64 array.
        t0: initial time.

    Raises:
        FdeInitializationError: the first invalid input, named in the message.
    """
    rhs_ptr = check_rhs(rhs)
    u0a = np.array(u0, dtype=np.float64, ndmin=1)
    if u0a.ndim != 1 or u0a.shape[0] == 0:
        raise FdeInitializationError(f"u0 must be 1-dimensional and non-empty, got shape {u0a.shape}")
    if not np.all(np.isfinite(u0a)):
        raise FdeInitializationError(f"u0={u0a.tolist()!r} must be finite")
    qa = check_orders(q, u0a.shape[0])
    hf = check_step(h)
    pa = np.ascontiguousarray(params, dtype=np.float64)
    if pa.ndim == 0:
        pa = pa.reshape(1)
    if pa.ndim != 1:
        raise FdeInitializationError(f"params must be 1-dimensional, got shape {pa.shape}")
    try:
        t0f = float(t0)
    except (TypeError, ValueError) as err:
        raise FdeInitializationError(f"t0={t0!r} must be a finite number") from err
    if not math.isfinite(t0f):
        raise FdeInitializationError(f"t0={t0!r} must be finite")
    return CaputoProblem(rhs, rhs_ptr, qa, np.ascontiguousarray(u0a), hf, pa, t0f)
