r"""The right-hand side of Eq. 12 as one numba kernel, and the packing of its parameters.

Model (relative coordinate ``y = x - f(t)``, road displacement ``f``):

.. math::

    D^{q_1} y = z - K_1 y - U_1, \qquad
    D^{q_2} z = F_{road}(t) - A y - B y^3 - C z - D z^3 - K_2 z - U_2,

``A = k1/m``, ``B = k2/m``, ``C = c1/m``, ``D = c2/m`` and ``F_road(t) = -f''(t)`` (for the paper's
sine ``f = A0 sin ωt`` this is ``A0 ω² sin ωt``).

Two ways to close the loop, one owner each:

- ``K1``, ``K2``: the *offline* feedback gains of Eq. 12, model inputs of ``simulate``/``analyze``
  (``SuspensionParams.K1``/``K2``, packed into ``P_K1``/``P_K2``).
- ``U1``, ``U2``: feedback terms held over a step, 0 offline. The online plant (HIL) packs with
  ``feedback_gains=False`` (``P_K1 = P_K2 = 0``, the gains not read) and writes ``U1``/``U2`` before
  each step from the commands it receives; the HIL gains belong to the controller's config only.

Parameter vector layout (``float64``, built by :func:`pack_params`)
--------------------------------------------------------------------

=========================  =====  ===========================================================
slot constant              index  content
=========================  =====  ===========================================================
``P_A``                    0      k1/m [1/s²]
``P_B``                    1      k2/m [1/(m² s²)]
``P_C``                    2      c1/m [1/s]
``P_D``                    3      c2/m [s/m²]
``P_K1``                   4      offline feedback gain K1 (on y; 0 online)
``P_K2``                   5      offline feedback gain K2 (on z; 0 online)
``P_U1``                   6      extra feedback term U1 in the y equation (0 offline)
``P_U2``                   7      extra feedback term U2 in the z equation (0 offline)
``P_ROAD_MODE``            8      ``ROAD_SINE`` (0) or ``ROAD_TABLE`` (1)
``P_SINE_A0``              9      sine amplitude A0 [m] (mode 0)
``P_SINE_OMEGA``           10     sine angular frequency ω [rad/s] (mode 0)
``P_T0``                   11     time of table node 0 [s] (mode 1)
``P_H``                    12     table node spacing h [s] (mode 1; the solver step)
``P_TABLE_LEN``            13     table length L (mode 1; >= 1)
``P_TABLE`` ..             14..   L values: road acceleration f''(t0 + j h) [m/s²] in slot
                                  ``P_TABLE + (j mod L)``
=========================  =====  ===========================================================

Mode 0 evaluates the sine analytically at any t. Mode 1 reads the table at node
``j = round((t - t0) / h)`` as a ring (``j mod L``): offline :func:`pack_params` stores all
``n_steps + 1`` nodes; an online plant may use a short ring and write ``f''(t_{n+1})`` into slot
``P_TABLE + (n+1) mod L`` before step ``n -> n+1`` (the ABM scheme evaluates the rhs only at grid
nodes). The kernel negates the table value: ``F_road = -f''``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant_sim.model.errors import ModelInitializationError
from plant_sim.model.params import SuspensionParams
from plant_sim.model.roads import Road, SineRoad

P_A = 0
P_B = 1
P_C = 2
P_D = 3
P_K1 = 4
P_K2 = 5
P_U1 = 6
P_U2 = 7
P_ROAD_MODE = 8
P_SINE_A0 = 9
P_SINE_OMEGA = 10
P_T0 = 11
P_H = 12
P_TABLE_LEN = 13
P_TABLE = 14
N_HEADER = P_TABLE
"""Number of header slots before the road table."""

ROAD_SINE = 0
ROAD_TABLE = 1


@njit(cache=True)
def road_forcing(t: float, params: np.ndarray) -> float:  # pragma: no cover - compiled
    """``F_road(t) = -f''(t)`` [m/s²] from the packed parameters (mode 0: sine, mode 1: table ring)."""
    if params[P_ROAD_MODE] == ROAD_SINE:
        w = params[P_SINE_OMEGA]
        return params[P_SINE_A0] * w * w * math.sin(w * t)
    length = int(params[P_TABLE_LEN])
    j = math.floor((t - params[P_T0]) / params[P_H] + 0.5)
    idx = j % length
    if idx < 0:
        idx += length
    return -params[P_TABLE + idx]


@njit(cache=True)
def suspension_rhs(
    t: float, u: np.ndarray, du_out: np.ndarray, params: np.ndarray
) -> None:  # pragma: no cover
    """Eq. 12: ``u = (y, z)``; writes ``(D^q1 y, D^q2 z)`` into ``du_out``. See the module docstring."""
    y = u[0]
    z = u[1]
    du_out[0] = z - params[P_K1] * y - params[P_U1]
    du_out[1] = (
        road_forcing(t, params)
        - params[P_A] * y
        - params[P_B] * y * y * y
        - params[P_C] * z
        - params[P_D] * z * z * z
        - params[P_K2] * z
        - params[P_U2]
    )


def pack_params(
    params: SuspensionParams,
    road: Road | None,
    h: float,
    n_steps: int,
    *,
    t0: float = 0.0,
    table_len: int | None = None,
    feedback_gains: bool = True,
) -> np.ndarray:
    """Pack ``params`` and ``road`` into the float64 vector read by :func:`suspension_rhs`.

    ``road=None`` is the paper's sine with ``params.A0`` and ``params.omega``; a :class:`SineRoad`
    is evaluated analytically with its own amplitude and frequency (mode 0). Any other road is
    tabulated at ``t0 + j h`` for ``j = 0 .. table_len-1`` (default ``n_steps + 1``) in mode 1.
    ``feedback_gains``: pack Eq. 12's offline feedback gains ``params.K1``/``params.K2`` (the offline
    model inputs); False leaves ``P_K1 = P_K2 = 0`` without reading them (the online plant, fed
    ``U1``/``U2`` per step).

    Raises:
        ModelInitializationError: ``h`` not finite and > 0, ``n_steps < 0``, ``table_len < 1``, or the
            road produces non-finite accelerations (the first bad time is named).
    """
    if not (math.isfinite(h) and h > 0.0):
        raise ModelInitializationError(f"h={h!r} must be finite and > 0")
    if int(n_steps) < 0:
        raise ModelInitializationError(f"n_steps={n_steps!r} must be >= 0")
    if road is None:
        road = SineRoad(params.A0, params.omega)
    if isinstance(road, SineRoad):
        out = np.zeros(N_HEADER + 1)
        out[P_ROAD_MODE] = ROAD_SINE
        out[P_SINE_A0] = road.amplitude_m
        out[P_SINE_OMEGA] = road.omega_rad_s
        out[P_TABLE_LEN] = 1.0
    else:
        length = int(n_steps) + 1 if table_len is None else int(table_len)
        if length < 1:
            raise ModelInitializationError(f"table_len={table_len!r} must be >= 1")
        out = np.zeros(N_HEADER + length)
        out[P_ROAD_MODE] = ROAD_TABLE
        out[P_TABLE_LEN] = float(length)
        accel = np.asarray(road.d2f(t0 + h * np.arange(length, dtype=np.float64)), dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(accel))
        if bad.size:
            raise ModelInitializationError(
                f"road {road.describe()} gives a non-finite acceleration at t={t0 + h * bad[0]:.6g} s"
            )
        out[P_TABLE:] = accel
    out[P_T0] = t0
    out[P_H] = h
    out[P_A] = params.A
    out[P_B] = params.B
    out[P_C] = params.C
    out[P_D] = params.D
    if feedback_gains:
        out[P_K1] = params.K1
        out[P_K2] = params.K2
    out[P_U1] = 0.0
    out[P_U2] = 0.0
    return out
