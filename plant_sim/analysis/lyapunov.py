"""Largest Lyapunov exponent of the suspension (Eq. 12, sine road), integer and fractional order.

Method
------
The state and the variational (tangent) equations are integrated together (see ``_kernels``):

    D^q [y, z] = F(t, y, z),    D^q [δy, δz] = J(y, z) [δy, δz],    δ(0) = (1, 0)/‖·‖

and the exponent is the growth rate of ``‖δ‖`` after the transient ``t_tr``:

    λ(t) = (ln‖δ(t)‖ - ln‖δ(t_tr)‖) / (t - t_tr)      (the running estimate, 1/s)
    λ    = least-squares slope of ln‖δ(t)‖ on [t_tr, t_end]

(ln‖δ‖ is the cumulative sum of the renormalisation logarithms). The slope and λ(t_end) share the
same limit; the slope is less sensitive to where in the forcing cycle the run happens to end, which
otherwise puts a ±ln(oscillation of ‖δ‖)/(t_end - t_tr) ripple on the estimate of a periodic orbit.

- **q = 1** (``"benettin-rk4"``): classical RK4 with Benettin renormalisation of δ to unit norm every
  ``renorm_every_s``; the logarithms of the norms are summed.
- **q < 1, renormalised** (``"variational-soe-rescale"``): the 4-D Caputo system is advanced by the
  sum-of-exponentials stepper ``SoeStepper``, which keeps the whole memory. Every ``renorm_every_s``
  the δ components are renormalised in place with ``SoeStepper.rescale([2, 3], 1/‖δ‖)``, which
  multiplies δ's initial value, present value and *all of its memory* by the factor. This is exact
  (not an approximation) because the δ equations are linear and homogeneous in δ: a scaled history is
  the history of the scaled solution. The problem is never restarted, so no memory is discarded.
- **q < 1, not renormalised** (``"variational-<method>"``): the same 4-D system through
  ``plant_sim.fde.solve`` (``direct``/``fft``) in one go. Safe while ‖δ‖ stays within floating range,
  i.e. for λ·t_end < ~600; the result reports ``status = "overflow"`` otherwise.

The running estimate λ(t) is returned as the convergence check; ``spread`` is its range over the last
quarter of the run.

Caveat for q < 1: the solutions of linear Caputo systems decay algebraically (Mittag-Leffler,
~t^(-q)), not exponentially, so for a stable periodic orbit the finite-time estimate tends to 0 from
below (≈ -q ln t / t) rather than to a fixed negative value. A clearly positive λ is still the mark
of exponential divergence.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from plant_sim.analysis._kernels import benettin_rk4, pack_params, variational_rhs
from plant_sim.errors import PlantSimInitializationError

FloatArray = NDArray[np.float64]


class LyapunovError(PlantSimInitializationError):
    """Bad settings for the Lyapunov computation (names the value); a ``ValueError``."""


@dataclass(frozen=True)
class LyapunovResult:
    """Largest exponent (1/s) with its running estimate and the settings used."""

    exponent: float | None
    running_t: FloatArray
    running: FloatArray
    method: str
    h: float
    t_end: float
    transient_s: float
    status: str  # "ok" | "diverged" | "overflow"
    message: str = ""
    wall_time_s: float = 0.0
    trajectory: FloatArray | None = field(default=None, repr=False)  # (n+1, 2) y, z where available

    @property
    def spread(self) -> float | None:
        """max - min of the running estimate over the last quarter of the run (convergence check)."""
        if self.running.size < 4:
            return None
        tail = self.running[-max(1, self.running.size // 4) :]
        return float(tail.max() - tail.min())

    def running_samples(self, n: int) -> list[list[float]]:
        """About ``n`` evenly spaced ``[t_s, λ_per_s]`` pairs of the running estimate."""
        step = max(1, self.running_t.size // n)
        pairs = zip(self.running_t[::step], self.running[::step], strict=True)
        return [[float(a), float(b)] for a, b in pairs]

    def to_dict(self) -> dict[str, Any]:
        return {
            "exponent_per_s": self.exponent,
            "method": self.method,
            "spread_last_quarter": self.spread,
            "running": self.running_samples(20),
            "h": self.h,
            "t_end": self.t_end,
            "transient_s": self.transient_s,
            "status": self.status,
            "message": self.message,
        }


def packed(params: Any) -> FloatArray:
    """Kernel parameters ``[A, B, C, D, A0, ω, K1, K2]`` from a ``SuspensionParams``."""
    m = float(params.m)
    return pack_params(
        params.k1 / m, params.k2 / m, params.c1 / m, params.c2 / m,
        float(params.A0), float(params.omega), float(params.K1), float(params.K2),
    )


def _running(
    log_norms: FloatArray, dt: float, transient_s: float
) -> tuple[FloatArray, FloatArray, float | None]:
    """Running λ(t) and the least-squares exponent from cumulative ln‖δ‖ sampled every ``dt`` (s).

    Samples are at t = dt, 2 dt, ...; only those after ``transient_s`` are used.
    """
    t = dt * np.arange(1, log_norms.size + 1)
    k0 = round(transient_s / dt)
    if k0 >= log_norms.size - 1:
        return np.empty(0), np.empty(0), None
    base = log_norms[k0 - 1] if k0 > 0 else 0.0
    t_base = t[k0 - 1] if k0 > 0 else 0.0
    tt = np.asarray(t[k0:], dtype=np.float64)
    lam = np.asarray((log_norms[k0:] - base) / (tt - t_base), dtype=np.float64)
    slope = float(np.polyfit(tt, log_norms[k0:], 1)[0]) if np.all(np.isfinite(log_norms[k0:])) else None
    return tt, lam, slope


def largest_lyapunov(
    params: Any,
    y0: float = 0.0,
    z0: float = 0.0,
    h: float = 0.01,
    t_end: float = 600.0,
    transient_s: float = 100.0,
    method: str = "auto",
    renorm_every_s: float = 1.0,
    keep_trajectory: bool = False,
) -> LyapunovResult:
    """Largest Lyapunov exponent of Eq. 12 with the sine road; method per module docstring.

    ``method``: ``"auto"`` (RK4 Benettin for q1 = q2 = 1, else SoeStepper with rescale, falling back to
    ``fft`` without renormalisation if the stepper is unavailable), ``"rk4"``, ``"soe"``, ``"fft"``,
    ``"direct"``. Raises LyapunovError for a bad h, t_end, transient or method.
    """
    if not (h > 0 and math.isfinite(h)):
        raise LyapunovError(f"h must be positive, got {h!r}")
    if not (t_end > transient_s >= 0):
        raise LyapunovError(
            f"need t_end > transient_s >= 0, got t_end={t_end!r}, transient_s={transient_s!r}"
        )
    if method not in ("auto", "rk4", "soe", "fft", "direct"):
        raise LyapunovError(f"method must be auto, rk4, soe, fft or direct, got {method!r}")
    integer = float(params.q1) == 1.0 and float(params.q2) == 1.0
    if method == "auto":
        method = "rk4" if integer else "soe"
    if method == "rk4" and not integer:
        raise LyapunovError(f"rk4 is for q1 = q2 = 1, got q1={params.q1}, q2={params.q2}")
    p = packed(params)
    n_steps = round(t_end / h)
    every = max(1, round(renorm_every_s / h))
    u0 = np.array([y0, z0, 1.0, 0.0])
    start = time.perf_counter()
    if method == "rk4":
        traj = np.empty((n_steps + 1, 2))
        logs = np.zeros(n_steps // every)
        done = benettin_rk4(p, u0, h, n_steps, every, traj, logs)
        tt, lam, slope = _running(np.cumsum(logs[: done // every]), every * h, transient_s)
        status = "ok" if done == n_steps else "diverged"
        return LyapunovResult(
            slope if status == "ok" else None, tt, lam, "benettin-rk4", h, t_end,
            transient_s, status, "" if status == "ok" else f"state non-finite at t={done * h:.3f} s",
            time.perf_counter() - start, traj[: done + 1] if keep_trajectory else None,
        )
    if method == "soe":
        try:
            from plant_sim.fde import SoeStepper
        except ImportError:
            method = "fft"
        else:
            return _soe_rescale(SoeStepper, p, params, u0, h, n_steps, every, transient_s, t_end, start,
                                keep_trajectory)
    return _solve_no_renorm(
        method, p, params, u0, h, n_steps, every, transient_s, t_end, start, keep_trajectory
    )


def _orders(params: Any) -> FloatArray:
    return np.array([params.q1, params.q2, params.q1, params.q2], dtype=np.float64)


def _soe_rescale(
    stepper_cls: Any, p: FloatArray, params: Any, u0: FloatArray, h: float, n_steps: int, every: int,
    transient_s: float, t_end: float, start: float, keep: bool,
) -> LyapunovResult:
    stepper = stepper_cls(variational_rhs, _orders(params), u0, h, p)
    logs = np.zeros(n_steps // every)
    traj = np.empty((n_steps + 1, 2)) if keep else None
    if traj is not None:
        traj[0] = u0[:2]
    idx = np.array([2, 3])
    buf = np.empty((every + 1, 4))
    total = 0.0
    status, message, done = "ok", "", n_steps
    for j in range(n_steps // every):
        _, got = stepper.run(every, buf)
        n0 = j * every
        if traj is not None:
            traj[n0 + 1 : n0 + got + 1] = buf[1 : got + 1, :2]
        s = buf[got]
        nrm = math.hypot(s[2], s[3])
        if got < every or not (math.isfinite(nrm) and nrm > 0 and math.isfinite(s[0])):
            status, message, done = "diverged", f"state non-finite at t={(n0 + got + 1) * h:.3f} s", n0 + got
            break
        total += math.log(nrm)
        logs[j] = total
        stepper.rescale(idx, 1.0 / nrm)
    else:
        done = (n_steps // every) * every
    k = done // every
    tt, lam, slope = _running(logs[:k], every * h, transient_s)
    return LyapunovResult(
        slope if status == "ok" else None, tt, lam, "variational-soe-rescale", h,
        t_end, transient_s, status, message, time.perf_counter() - start,
        traj[: done + 1] if traj is not None else None,
    )


def _solve_no_renorm(
    method: str, p: FloatArray, params: Any, u0: FloatArray, h: float, n_steps: int, every: int,
    transient_s: float, t_end: float, start: float, keep: bool,
) -> LyapunovResult:
    from plant_sim.fde import solve

    sol = solve(variational_rhs, _orders(params), u0, h, n_steps, p, method=method)
    u = np.asarray(sol.u)
    nrm = np.hypot(u[every::every, 2], u[every::every, 3])
    ok = np.isfinite(nrm) & (nrm > 0) & (nrm < 1e300)
    k = int(np.argmin(ok)) if not ok.all() else nrm.size
    if sol.status != "ok":
        status = "diverged"
    else:
        status = "ok" if k == nrm.size else "overflow"
    tt, lam, slope = _running(np.log(nrm[:k]), every * h, transient_s)
    return LyapunovResult(
        slope if status == "ok" else None, tt, lam, f"variational-{method}", h, t_end,
        transient_s, status, str(getattr(sol, "message", "")), time.perf_counter() - start,
        u[:, :2].copy() if keep else None,
    )
