"""numba kernels of the analyses: the variational (tangent) system of Eq. 12.

Packed parameters ``P`` (8,) = ``[A, B, C, D, A0, omega, K1, K2]`` with ``A = k1/m``, ``B = k2/m``,
``C = c1/m``, ``D = c2/m`` (SI), the sine road ``f = A0 sin(ωt)``.

State ``u = [y, z, δy, δz]``; the model (Eq. 12) and its linearisation with the Jacobian ``J``:

    F(t, y, z) = [z - K1 y,  A0 ω² sin(ωt) - A y - B y³ - C z - D z³ - K2 z]
    J(y, z)    = [[-K1, 1], [-A - 3B y²,  -C - 3D z² - K2]]
    D^q [y, z]   = F(t, y, z)
    D^q [δy, δz] = J(y, z) [δy, δz]

The δ equations are linear and homogeneous in δ, so multiplying δ (its initial value, its present
value and all of its history) by a constant gives another solution: that is what makes renormalising
them, with the fractional memory kept, legitimate.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def variational_rhs(t: float, u: np.ndarray, du_out: np.ndarray, params: np.ndarray) -> None:
    """``rhs(t, u, du_out, params)`` of the 4-D augmented system ``[y, z, δy, δz]`` (module docstring)."""
    a = params[0]
    b = params[1]
    c = params[2]
    d = params[3]
    a0 = params[4]
    w = params[5]
    k1 = params[6]
    k2 = params[7]
    y = u[0]
    z = u[1]
    du_out[0] = z - k1 * y
    du_out[1] = a0 * w * w * math.sin(w * t) - a * y - b * y * y * y - c * z - d * z * z * z - k2 * z
    du_out[2] = -k1 * u[2] + u[3]
    du_out[3] = (-a - 3.0 * b * y * y) * u[2] + (-c - 3.0 * d * z * z - k2) * u[3]


@njit(cache=True)
def benettin_rk4(
    params: np.ndarray,
    u0: np.ndarray,
    h: float,
    n_steps: int,
    renorm_every: int,
    traj_out: np.ndarray,
    logs_out: np.ndarray,
) -> int:
    """Integer order (q = 1) Benettin: classical RK4 of the augmented system, δ renormalised to unit norm
    every ``renorm_every`` steps.

    Writes the state ``(y, z)`` at every step into ``traj_out`` (n_steps+1, 2) and ``ln|δ|`` before each
    renormalisation into ``logs_out`` (n_steps // renorm_every,). Returns the number of steps done
    (fewer than ``n_steps`` if the state became non-finite).
    """
    u = u0.copy()
    k1 = np.empty(4)
    k2 = np.empty(4)
    k3 = np.empty(4)
    k4 = np.empty(4)
    tmp = np.empty(4)
    nrm = math.sqrt(u[2] * u[2] + u[3] * u[3])
    u[2] /= nrm
    u[3] /= nrm
    traj_out[0, 0] = u[0]
    traj_out[0, 1] = u[1]
    j = 0
    for n in range(n_steps):
        t = n * h
        variational_rhs(t, u, k1, params)
        for i in range(4):
            tmp[i] = u[i] + 0.5 * h * k1[i]
        variational_rhs(t + 0.5 * h, tmp, k2, params)
        for i in range(4):
            tmp[i] = u[i] + 0.5 * h * k2[i]
        variational_rhs(t + 0.5 * h, tmp, k3, params)
        for i in range(4):
            tmp[i] = u[i] + h * k3[i]
        variational_rhs(t + h, tmp, k4, params)
        for i in range(4):
            u[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        if not (math.isfinite(u[0]) and math.isfinite(u[1])):
            return n
        traj_out[n + 1, 0] = u[0]
        traj_out[n + 1, 1] = u[1]
        if (n + 1) % renorm_every == 0 and j < logs_out.size:
            nrm = math.sqrt(u[2] * u[2] + u[3] * u[3])
            logs_out[j] = math.log(nrm)
            u[2] /= nrm
            u[3] /= nrm
            j += 1
    return n_steps


def pack_params(
    a: float, b: float, c: float, d: float, a0: float, omega: float, k1: float, k2: float
) -> np.ndarray:
    """Pack ``[A, B, C, D, A0, ω, K1, K2]`` for the kernels (A = k1/m, ... per module docstring)."""
    return np.array([a, b, c, d, a0, omega, k1, k2], dtype=np.float64)
