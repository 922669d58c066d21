"""General Caputo solvers for ``D^q u = F(t, u)`` with ``0 < q_i <= 1`` (Diethelm–Ford–Freed ABM).

``solve(rhs, q, u0, h, n_steps, params, method="fft"|"direct"|"soe", ...)`` returns an
:class:`FdeSolution`. ``SoeStepper`` (the constant-memory online stepper) lives in
:mod:`plant_sim.fde.soe` and is imported on first use.
"""

from __future__ import annotations

from typing import Any

from plant_sim.fde.errors import FdeError, FdeInitializationError, FdeOperationError, FdeTimeoutError
from plant_sim.fde.rhs import RHS_SIGNATURE, RHS_TYPE
from plant_sim.fde.solution import FdeSolution
from plant_sim.fde.solve import METHODS, solve

__all__ = [
    "METHODS",
    "RHS_SIGNATURE",
    "RHS_TYPE",
    "FdeError",
    "FdeInitializationError",
    "FdeOperationError",
    "FdeSolution",
    "FdeTimeoutError",
    "SoeStepper",
    "solve",
]


def __getattr__(name: str) -> Any:
    if name in ("SoeStepper", "solve_soe"):
        from plant_sim.fde import soe

        return getattr(soe, name)
    raise AttributeError(f"module 'plant_sim.fde' has no attribute {name!r}")
