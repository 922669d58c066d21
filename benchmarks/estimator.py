"""Velocity-estimator accuracy on plant trajectories (the figures quoted in the controller report).

Generates trajectories of Eq. 12 with plant_sim (``simulate``, or ``fde.solve`` on the suspension
right-hand side), samples y at the controller's sensor rate, quantises it like the DBC (10 µm), feeds
each estimator and compares z_est = D^q y + K1 y with the solver's z. Prints the RMS error of each
estimator, absolute and relative to RMS(z), after a 1 s start-up, plus the cost per sample.

    .venv/bin/python benchmarks/estimator.py [--t-end 20] [--rates 100,1000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from controller.estimator import FilteredDerivative, FractionalDerivative


def trajectory(q: float, h: float, t_end: float, K1: float = 0.0, K2: float = 0.0,
               omega: float = 8.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, y, z) of Eq. 12 from (y, z) = (0, 0) with orders q1 = q2 = q, step h."""
    from plant_sim.model.params import SuspensionParams

    p = SuspensionParams(q1=q, q2=q, K1=K1, K2=K2, omega=omega)
    try:
        from plant_sim.model import simulate

        res = simulate(p, road=None, y0=0.0, z0=0.0, h=h, t_end=t_end, method="fft")
        return np.asarray(res.t), np.asarray(res.y), np.asarray(res.z)
    except ImportError:
        from plant_sim.fde import solve
        from plant_sim.model.suspension import pack_params, suspension_rhs

        n = round(t_end / h)
        sol = solve(suspension_rhs, q, np.zeros(2), h, n, pack_params(p, None, h, n), method="fft")
        return sol.t, sol.u[:, 0], sol.u[:, 1]


def estimate(y: np.ndarray, kind: str, q: float, h: float, K1: float, window: int = 4096,
             tau: float = 0.0) -> tuple[np.ndarray, float]:
    est = (FractionalDerivative(q, h, window, kind) if kind in ("gl", "bdf2")
           else FilteredDerivative(h, tau))
    out = np.empty_like(y)
    t0 = time.perf_counter()
    for i, v in enumerate(y):
        out[i] = est.update(float(v)) + K1 * float(v)
    return out, (time.perf_counter() - t0) / len(y)


def errors(q: float, rate_hz: float, t_end: float, K1: float = 0.0, h_sim: float = 1e-3,
           quantum: float = 1e-5) -> dict[str, tuple[float, float, float]]:
    _t, y, z = trajectory(q, h_sim, t_end, K1=K1)
    stride = round(1.0 / (rate_hz * h_sim))
    ys, zs = y[::stride], z[::stride]
    ys = np.round(ys / quantum) * quantum
    h = stride * h_sim
    skip = round(1.0 / h)
    out = {}
    for kind in ("gl", "bdf2", "derivative"):
        zest, cost = estimate(ys, kind, q, h, K1)
        err = zest[skip:] - zs[skip:]
        rms = float(np.sqrt(np.mean(err**2)))
        out[kind] = (rms, rms / float(np.sqrt(np.mean(zs[skip:] ** 2))), cost)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-end", type=float, default=20.0)
    ap.add_argument("--rates", default="100,1000")
    args = ap.parse_args()
    for rate in (float(r) for r in args.rates.split(",")):
        for q in (0.98, 1.0):
            res = errors(q, rate, args.t_end)
            for kind, (rms, rel, cost) in res.items():
                print(f"rate {rate:6.0f} Hz  q={q:4.2f}  {kind:10s}  RMS(z_est - z) = {rms:.3e} m/s "
                      f"({100 * rel:6.2f} % of RMS z)   {cost * 1e6:6.2f} us/sample")


if __name__ == "__main__":
    main()
