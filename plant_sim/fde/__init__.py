"""General Caputo solvers for ``D^q u = F(t, u)`` with ``0 < q_i <= 1`` (Diethelm–Ford–Freed ABM).

The solver interface (:mod:`plant_sim.fde.base`, shaped like scipy's ``OdeSolver``)::

    solver = FftSolver(rhs, q, u0, h, params, t0=0.0, corrector_iterations=1)   # or DirectSolver, SoeSolver
    sol = solver.solve(n_steps)                                                  # -> FdeSolution
    sol = solve(rhs, q, u0, h, n_steps, params, method="fft")                    # the same, by name

Every input is validated in one place, :func:`~plant_sim.fde.problem.check_problem`. ``SoeStepper`` is
the constant-memory online stepper (:mod:`plant_sim.fde.soe`). The backend modules (``DirectSolver``,
``FftSolver``, ``SoeSolver``, ``SoeStepper``, ``solve_soe``) load their numba kernels, so they are
imported on first use of the name, not with this package.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from plant_sim.fde.base import CaputoSolver
from plant_sim.fde.errors import FdeError, FdeInitializationError, FdeOperationError
from plant_sim.fde.problem import DEFAULT_BOUND, CaputoProblem, check_problem
from plant_sim.fde.rhs import RHS_SIGNATURE, RHS_TYPE
from plant_sim.fde.solution import FdeSolution
from plant_sim.fde.solve import METHODS, solve, solver_class

if TYPE_CHECKING:
    from plant_sim.fde.direct import DirectSolver
    from plant_sim.fde.fft import FftSolver
    from plant_sim.fde.soe import SoeSolver, SoeStepper, solve_soe

__all__ = [
    "DEFAULT_BOUND",
    "METHODS",
    "RHS_SIGNATURE",
    "RHS_TYPE",
    "CaputoProblem",
    "CaputoSolver",
    "DirectSolver",
    "FdeError",
    "FdeInitializationError",
    "FdeOperationError",
    "FdeSolution",
    "FftSolver",
    "SoeSolver",
    "SoeStepper",
    "check_problem",
    "solve",
    "solve_soe",
    "solver_class",
]

#: Names served from a backend module on first use (PEP 562), so that this package stays light.
_LAZY = {
    "DirectSolver": "plant_sim.fde.direct",
    "FftSolver": "plant_sim.fde.fft",
    "SoeSolver": "plant_sim.fde.soe",
    "SoeStepper": "plant_sim.fde.soe",
    "solve_soe": "plant_sim.fde.soe",
}


def __getattr__(name: str) -> object:
    """Import a backend name on first use (PEP 562 lazy module attribute; no object forwarding)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'plant_sim.fde' has no attribute {name!r}")
    value: object = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
