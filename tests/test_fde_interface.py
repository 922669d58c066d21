"""The solver interface of plant_sim.fde: one signature for every method, one validator, a raw step."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

from plant_sim.errors import PlantSimError, PlantSimInitializationError, PlantSimOperationError
from plant_sim.fde import (
    METHODS,
    CaputoSolver,
    DirectSolver,
    FdeInitializationError,
    FdeOperationError,
    FftSolver,
    SoeSolver,
    SoeStepper,
    solve,
    solver_class,
)
from plant_sim.fde.soe import STATUS_DIVERGED, STATUS_OK


@njit(cache=True)
def relax_rhs(t, u, du, p):  # D^q u = -p0 u + sin(t)
    du[0] = -p[0] * u[0] + np.sin(t)


@njit(cache=True)
def blowup_rhs(t, u, du, p):  # D^q u = u^2 escapes in finite time
    du[0] = u[0] * u[0]


@pytest.mark.parametrize("method", METHODS)
def test_each_class_is_what_solve_dispatches_to(method: str) -> None:
    cls = solver_class(method)
    assert issubclass(cls, CaputoSolver) and cls.method == method
    sol = cls(relax_rhs, 0.8, [1.0], 0.01, [2.0], 0.5, corrector_iterations=2).solve(500)
    ref = solve(relax_rhs, 0.8, [1.0], 0.01, 500, [2.0], method=method, corrector_iterations=2, t0=0.5)
    assert sol.method == method and sol.ok
    np.testing.assert_array_equal(sol.u, ref.u)
    np.testing.assert_array_equal(sol.t, ref.t)
    assert (sol.tol is None) == cls.exact_history


def test_class_attributes_describe_the_methods() -> None:
    assert [c.method for c in (DirectSolver, FftSolver, SoeSolver)] == list(METHODS)
    assert DirectSolver.exact_history and FftSolver.exact_history and not SoeSolver.exact_history
    assert SoeSolver.constant_memory and not DirectSolver.constant_memory


def test_a_solver_solves_again_from_the_start() -> None:
    for cls in (DirectSolver, FftSolver, SoeSolver):
        solver = cls(relax_rhs, 0.6, [1.0], 0.02, [1.0])
        np.testing.assert_array_equal(solver.solve(200).u, solver.solve(200).u)


@pytest.mark.parametrize("method", METHODS)
def test_divergence_reads_the_same_for_every_method(method: str) -> None:
    sol = solve(blowup_rhs, 0.9, [1.0], 0.01, 10_000, [0.0], method=method)
    assert sol.status == "diverged" and sol.message.startswith("diverged at step ")
    assert sol.u.shape == (sol.n_done + 1, 1) and np.all(np.isfinite(sol.u))


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [({"q": 1.5}, "q[0]"), ({"h": 0.0}, "h="), ({"u0": []}, "u0"), ({"corrector_iterations": 0}, "corrector"),
     ({"divergence_bound": -1.0}, "divergence_bound")],
)
@pytest.mark.parametrize("cls", [DirectSolver, FftSolver, SoeSolver])
def test_one_validator_for_every_method(cls: type[CaputoSolver], kwargs: dict, needle: str) -> None:
    args: dict = {"q": 0.5, "u0": [1.0], "h": 0.01, "params": [1.0]}
    args.update(kwargs)
    with pytest.raises(FdeInitializationError) as info:
        cls(relax_rhs, **args)
    assert needle in str(info.value)
    assert isinstance(info.value, PlantSimInitializationError) and isinstance(info.value, ValueError)


def test_n_steps_is_checked_by_solve() -> None:
    with pytest.raises(FdeInitializationError, match="n_steps"):
        FftSolver(relax_rhs, 0.5, [1.0], 0.01, [1.0]).solve(0)


def test_the_raw_step_is_step_without_the_checks() -> None:
    a = SoeStepper(relax_rhs, 0.7, [1.0], 0.01, np.array([3.0]))
    b = SoeStepper(relax_rhs, 0.7, [1.0], 0.01, np.array([3.0]))
    kernel, args = b.prepare_step()
    for k in range(300):
        want = a.step().copy()
        status = b.raw_step() if k % 2 else kernel(*args)
        assert status == STATUS_OK
        assert np.array_equal(b.state, want)
    assert a.n == b.n == 300


def test_a_diverged_raw_step_returns_a_status_and_keeps_the_state() -> None:
    st = SoeStepper(blowup_rhs, 0.9, [1.0], 0.01, np.zeros(1))
    while (status := st.raw_step()) == STATUS_OK:
        assert st.n < 10_000
    assert status == STATUS_DIVERGED and np.all(np.isfinite(st.state))
    n = st.n
    with pytest.raises(FdeOperationError) as info:
        st.step()
    assert st.n == n and isinstance(info.value, PlantSimOperationError)


def test_every_fde_error_is_a_plant_sim_error() -> None:
    assert issubclass(FdeInitializationError, PlantSimError)
    assert issubclass(FdeOperationError, PlantSimError) and issubclass(FdeOperationError, RuntimeError)
