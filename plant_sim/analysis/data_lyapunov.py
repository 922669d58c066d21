"""Largest Lyapunov exponent from recorded data alone (Rosenstein, Collins & De Luca, Physica D 1993).

For logs (e.g. MCAP recordings of the HIL rig) there is no model to linearise, so the exponent is
estimated from the divergence of nearest neighbours in the measured state space:

- points ``p_i = (y_i/σ_y, z_i/σ_z, cos ωt_i, sin ωt_i)``: the measured state plus the forcing phase
  (the forced system is non-autonomous, so the phase belongs to the state), resampled to a uniform
  ``dt`` after the transient;
- for each point its nearest neighbour ``j`` with ``|t_i - t_j| > `` one forcing period (Theiler window);
- ``d(k) = mean_i ln ‖p_{i+k} - p_{j+k}‖`` for ``k = 0..K``;
- λ = least-squares slope of ``d(k)`` against ``k·dt`` over the first ``fit_s`` seconds, where the
  divergence is still in its linear (exponential) regime.

Caveats: for q < 1 the true state includes the fractional memory, so (y, z, phase) is a projection
and the estimate is approximate; measurement noise biases it upward. It is reported as evidence, not
as the model-based exponent of :mod:`lyapunov`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from plant_sim.errors import PlantSimInitializationError

FloatArray = NDArray[np.float64]


def lyapunov_from_data(
    t: FloatArray,
    y: FloatArray,
    z: FloatArray,
    omega: float,
    transient_s: float = 0.0,
    dt: float | None = None,
    horizon_s: float | None = None,
    fit_s: float | None = None,
    max_points: int = 20000,
) -> dict[str, float | None]:
    """Rosenstein estimate (1/s) of the largest exponent; see the module docstring.

    Defaults scale with the forcing period T = 2π/ω: ``dt = T/16``, ``fit_s = 2T``,
    ``horizon_s = 2·fit_s``; at most the last ``max_points`` resampled points are used.

    Returns ``{"exponent_per_s", "dt", "fit_s", "n_points"}`` (exponent None if too few points).
    Raises PlantSimInitializationError (a ValueError) for inconsistent arrays or a non-positive ``dt``.
    """
    from scipy.spatial import cKDTree

    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    if t.shape != y.shape or t.shape != z.shape or t.ndim != 1:
        raise PlantSimInitializationError(
            f"t, y, z must be 1-D of one length, got {t.shape}, {y.shape}, {z.shape}")
    period = 2.0 * math.pi / omega
    dt = period / 16 if dt is None else dt
    fit_s = 2 * period if fit_s is None else fit_s
    horizon_s = 2 * fit_s if horizon_s is None else horizon_s
    if not dt > 0:
        raise PlantSimInitializationError(f"dt must be > 0, got {dt!r}")
    t0 = max(float(t[0]), transient_s)
    tu = np.arange(t0, float(t[-1]), dt)
    if tu.size > max_points:
        tu = tu[-max_points:]
    k_max = round(horizon_s / dt)
    if tu.size < 4 * k_max:
        return {"exponent_per_s": None, "dt": dt, "fit_s": fit_s, "n_points": int(tu.size)}
    yu = np.interp(tu, t, y)
    zu = np.interp(tu, t, z)
    sy = max(float(np.std(yu)), 1e-12)
    sz = max(float(np.std(zu)), 1e-12)
    pts = np.column_stack((yu / sy, zu / sz, np.cos(omega * tu), np.sin(omega * tu)))
    n_ref = tu.size - k_max
    tree = cKDTree(pts[:n_ref])
    theiler = math.ceil(period / dt)
    k_query = min(n_ref, 2 * theiler + 8)
    dist, idx = tree.query(pts[:n_ref], k=k_query)
    i_all = np.arange(n_ref)
    ok = np.abs(idx - i_all[:, None]) > theiler
    ok &= dist > 0
    first = np.argmax(ok, axis=1)
    has = ok[i_all, first]
    pairs_i = i_all[has]
    pairs_j = idx[i_all, first][has]
    if pairs_i.size < 10:
        return {"exponent_per_s": None, "dt": dt, "fit_s": fit_s, "n_points": int(tu.size)}
    ks = np.arange(k_max + 1)
    div = np.empty(ks.size)
    for k in ks:
        d = np.linalg.norm(pts[pairs_i + k] - pts[pairs_j + k], axis=1)
        div[k] = float(np.mean(np.log(np.maximum(d, 1e-300))))
    n_fit = max(2, round(fit_s / dt))
    slope = float(np.polyfit(ks[:n_fit] * dt, div[:n_fit], 1)[0])
    return {"exponent_per_s": slope, "dt": dt, "fit_s": fit_s, "n_points": int(tu.size)}
