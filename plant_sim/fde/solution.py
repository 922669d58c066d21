"""The result object of :func:`plant_sim.fde.solve`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FdeSolution:
    """Solution of ``D^q u = F(t, u)`` on the grid ``t_n = t0 + n h``.

    Attributes:
        t: (n_done+1,) times in seconds (or the problem's time unit).
        u: (n_done+1, d) states; row 0 is ``u0``.
        q: (d,) orders used.
        h: step size.
        method: ``"direct"``, ``"fft"`` or ``"soe"``.
        tol: sum-of-exponentials tolerance for ``"soe"``; ``None`` for the exact-sum methods.
        wall_time_s: wall-clock time of the solve.
        status: ``"ok"`` or ``"diverged"``.
        message: human-readable outcome (for divergence: the step and time it was detected).
        n_done: steps completed (``len(t) - 1``); fewer than requested when diverged.
        n_requested: steps requested.
        corrector_iterations: corrector evaluations per step.
    """

    t: np.ndarray
    u: np.ndarray
    q: np.ndarray
    h: float
    method: str
    tol: float | None
    wall_time_s: float
    status: str
    message: str
    n_done: int
    n_requested: int
    corrector_iterations: int = 1

    @property
    def ok(self) -> bool:
        """True when all requested steps were completed."""
        return self.status == "ok"
