"""The online plant: bit-for-bit equal to offline ``soe`` with the same (constant) commands, the
documented hold convention for a command passed to ``step``, attributes, and errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_sim.fde import solve
from plant_sim.model import (
    BumpRoad,
    ChirpRoad,
    Iso8608Road,
    ModelInitializationError,
    ModelOperationError,
    SuspensionParams,
    simulate,
)
from plant_sim.model.plant import ROAD_BLOCK, SuspensionPlant
from plant_sim.model.suspension import P_U1, P_U2, pack_params, suspension_rhs

H = 0.001
P = SuspensionParams(q1=0.98, q2=0.95)


@pytest.mark.parametrize("road", [None, ChirpRoad(), BumpRoad(start_s=0.5)], ids=["sine", "chirp", "bump"])
def test_zero_commands_equal_offline_soe_bit_for_bit(road: object) -> None:
    n = 3 * ROAD_BLOCK + 100  # crosses several refills of the road ring
    plant = SuspensionPlant(P, road, h=H, y0=0.01, z0=-0.02)  # type: ignore[arg-type]
    got = np.array([plant.step(0.0, 0.0) for _ in range(n)])
    ref = simulate(P, road, 0.01, -0.02, H, n * H, method="soe")  # type: ignore[arg-type]
    assert ref.status == "ok" and ref.y.shape == (n + 1,)
    assert np.array_equal(got[:, 0], ref.y[1:]) and np.array_equal(got[:, 1], ref.z[1:])
    assert plant.n == n and plant.t == pytest.approx(n * H, abs=1e-12)
    assert plant.y == ref.y[-1] and plant.z == ref.z[-1]
    assert plant.x == pytest.approx(ref.x[-1], abs=1e-15)
    assert plant.road_m == pytest.approx(ref.f[-1], abs=1e-15)


def test_iso_road_matches_offline_to_round_off() -> None:
    # Not bit for bit: the road's d2f sums its harmonics with a matrix-vector product whose BLAS
    # summation order depends on how many nodes are evaluated at once (64 online, all offline).
    road = Iso8608Road(speed_mps=10.0)
    n = 2 * ROAD_BLOCK + 300
    plant = SuspensionPlant(P, road, h=H, y0=0.01)
    got = np.array([plant.step(0.0, 0.0) for _ in range(n)])
    ref = simulate(P, road, 0.01, 0.0, H, n * H, method="soe")
    assert np.abs(got[:, 0] - ref.y[1:]).max() <= 1e-13 * np.abs(ref.y).max()
    assert np.abs(got[:, 1] - ref.z[1:]).max() <= 1e-13 * np.abs(ref.z).max()


def test_constant_commands_equal_offline_soe_with_the_u_slots_set() -> None:
    u1, u2 = 0.3, -2.0
    n = 2000
    plant = SuspensionPlant(P, None, h=H, y0=0.02)
    got = np.array([plant.step(u1, u2) for _ in range(n)])
    packed = pack_params(P, None, H, n)
    packed[P_U1] = u1
    packed[P_U2] = u2
    ref = solve(suspension_rhs, np.array([P.q1, P.q2]), np.array([0.02, 0.0]), H, n, packed, method="soe")
    assert np.array_equal(got, ref.u[1:])
    # ... and the commands matter.
    free = simulate(P, None, 0.02, 0.0, H, n * H, method="soe")
    assert np.abs(free.y[1:] - got[:, 0]).max() > 1e-4


def test_gains_in_params_are_not_applied_by_the_plant() -> None:
    a = SuspensionPlant(P.replace(K1=5.0, K2=50.0), None, h=H, y0=0.02)
    b = SuspensionPlant(P, None, h=H, y0=0.02)
    for _ in range(300):
        assert a.step(0.1, 0.2) == b.step(0.1, 0.2)


def test_a_command_acts_in_the_step_it_is_passed_to_and_is_remembered() -> None:
    k, c = 400, 5.0
    a = SuspensionPlant(P, None, h=H, y0=0.01)
    b = SuspensionPlant(P, None, h=H, y0=0.01)
    for _ in range(k):
        a.step(0.0, 0.0)
        b.step(0.0, 0.0)
    ya, za = a.step(0.0, 0.0)
    yb, zb = b.step(0.0, c)  # u2 = c held over [t_k, t_{k+1}] only
    # First order: both ends of the interval's force are shifted by -c, so the corrector moves z by
    # -c * h^q2 (A_0 + B_0) / Gamma(q2 + 2) = -c * h^q2 / Gamma(q2 + 1); y only at second order.
    dz = zb - za
    expected = -c * H**P.q2 / math.gamma(P.q2 + 1.0)
    assert dz == pytest.approx(expected, rel=2e-2)
    assert abs(yb - ya) < 1e-2 * abs(dz)
    # The pulse stays in the memory: later steps with zero command still differ, and the
    # difference decays (the system is damped).
    diffs = []
    for _ in range(200):
        ya, za = a.step(0.0, 0.0)
        yb, zb = b.step(0.0, 0.0)
        diffs.append(zb - za)
    assert all(d != 0.0 for d in diffs)
    assert abs(diffs[-1]) < abs(dz)


def test_non_finite_command_is_rejected_and_leaves_the_state() -> None:
    plant = SuspensionPlant(P, None, h=H, y0=0.01)
    plant.step(0.0, 0.0)
    before = (plant.y, plant.z, plant.n)
    with pytest.raises(ModelInitializationError, match="u1"):
        plant.step(float("nan"), 0.0)
    assert (plant.y, plant.z, plant.n) == before


def test_divergence_raises_with_the_time() -> None:
    # Softening spring (k2 < 0) and a large initial displacement escape to infinity.
    plant = SuspensionPlant(SuspensionParams(), None, h=0.005, y0=2.0)
    with pytest.raises(ModelOperationError, match="diverged at t="):
        for _ in range(100_000):
            plant.step(0.0, 0.0)
    assert 0 < plant.n < 100_000 and math.isfinite(plant.y)


@pytest.mark.parametrize(("kwargs", "word"), [({"h": 0.0}, "h"), ({"y0": float("inf")}, "y0"),
                                              ({"tol": float("nan")}, "tol"), ({"tol": 0.5}, "tol")])
def test_bad_arguments_name_the_value(kwargs: dict[str, float], word: str) -> None:
    with pytest.raises(ModelInitializationError, match=word):
        SuspensionPlant(P, None, **kwargs)


def test_the_online_plant_packs_no_feedback_gains() -> None:
    """K1/K2 are the offline gains of Eq. 12; the online plant's feedback is u1/u2 only (issue #10)."""
    from plant_sim.model.suspension import P_K1, P_K2

    gains = P.replace(K1=5.0, K2=50.0)
    assert pack_params(gains, None, H, 1)[[P_K1, P_K2]].tolist() == [5.0, 50.0]
    assert pack_params(gains, None, H, 1, feedback_gains=False)[[P_K1, P_K2]].tolist() == [0.0, 0.0]
    plant = SuspensionPlant(gains, None, h=H)
    assert plant.packed[[P_K1, P_K2]].tolist() == [0.0, 0.0]
