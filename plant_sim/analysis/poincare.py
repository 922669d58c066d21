"""Stroboscopic Poincaré section of a periodically forced response.

The section samples the state once per forcing period ``T = 2π/ω`` at the times

    t_k = phase/ω + k·T,   k = 0, 1, 2, ...,   t_k ≥ transient_s

(``phase = 0`` samples where the road ``f(t) = A0 sin(ωt)`` crosses zero upwards, so on the section
``x = y + A0 sin(phase) = y``).

Sampling rule, stated in the result's ``method``:

- ``"grid"``: the step divides ``T`` exactly (``T/h`` integer to 1e-9 relative) and every section time
  falls on a sample; the samples are taken as they are.
- ``"cubic-lagrange"``: otherwise each component is interpolated by the cubic Lagrange polynomial through
  the four samples around ``t_k`` (two on each side; one-sided at the ends). This is a *generic* cubic:
  it uses no derivative information, because for a fractional order ``q < 1`` the second state ``z``
  equals ``D^q y``, not ``dy/dt``, so a Hermite interpolant built on ``(y, z)`` would be wrong.
  For the paper's ``h = 0.01`` and ``ω = 8`` (``T/h = 78.54...``) this is the case that applies.
  The interpolation error is O(h⁴ max|y''''|), far below the solver's own O(h^(1+q)) error.
- ``"linear"``: on request, or when fewer than four samples exist.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from plant_sim.errors import PlantSimInitializationError

FloatArray = NDArray[np.float64]


class PoincareError(PlantSimInitializationError):
    """Bad input to the section (shape mismatch, non-increasing time, non-positive ω); a ``ValueError``."""


@dataclass(frozen=True)
class PoincareSection:
    """Section points: ``t`` (s), ``y`` (m), ``z`` (state 2), ``x`` (body displacement, m) and how."""

    t: FloatArray
    y: FloatArray
    z: FloatArray
    x: FloatArray
    omega: float
    phase: float
    method: str

    @property
    def period_s(self) -> float:
        return 2.0 * math.pi / self.omega

    def __len__(self) -> int:
        return int(self.t.size)

    def points(self) -> FloatArray:
        """The section as an ``(n, 2)`` array of ``(y, z)``."""
        return np.column_stack((self.y, self.z))


def section_times(omega: float, t_start: float, t_stop: float, phase: float = 0.0) -> FloatArray:
    """Section times ``phase/ω + k·2π/ω`` in ``[t_start, t_stop]`` (s). Raises PoincareError if ω ≤ 0."""
    if not (omega > 0.0 and math.isfinite(omega)):
        raise PoincareError(f"omega must be a positive finite number, got {omega!r}")
    period = 2.0 * math.pi / omega
    t_first = phase / omega
    k0 = max(0, math.ceil((t_start - t_first) / period - 1e-9))
    k1 = math.floor((t_stop - t_first) / period + 1e-9)
    if k1 < k0:
        return np.empty(0)
    return t_first + period * np.arange(k0, k1 + 1, dtype=np.float64)


def _lagrange4(t: FloatArray, v: FloatArray, s: FloatArray) -> FloatArray:
    """Cubic Lagrange interpolation of samples ``v(t)`` at times ``s`` (four nodes around each s)."""
    n = t.size
    i = np.searchsorted(t, s, side="right") - 1
    i0 = np.clip(i - 1, 0, n - 4)
    out = np.zeros(s.size)
    nodes = [i0 + k for k in range(4)]
    for a in range(4):
        ta = t[nodes[a]]
        w = np.ones(s.size)
        for b in range(4):
            if b != a:
                tb = t[nodes[b]]
                w *= (s - tb) / (ta - tb)
        out += w * v[nodes[a]]
    return out


def _is_uniform(t: FloatArray) -> tuple[bool, float]:
    if t.size < 2:
        return False, 0.0
    h = (t[-1] - t[0]) / (t.size - 1)
    return bool(np.max(np.abs(np.diff(t) - h)) <= 1e-9 * max(h, 1e-300) + 1e-12), float(h)


def poincare_section(
    t: FloatArray,
    y: FloatArray,
    z: FloatArray,
    omega: float,
    transient_s: float = 0.0,
    phase: float = 0.0,
    x: FloatArray | None = None,
    interp: str = "cubic",
) -> PoincareSection:
    """Sample ``(y, z, x)`` once per forcing period after ``transient_s`` (see module docstring).

    ``t`` must be strictly increasing (s); ``y``, ``z``, ``x`` have its shape. ``x`` (the body
    displacement) defaults to ``y``, which equals it on a ``phase = 0`` section of a sine road.
    ``interp`` is ``"cubic"`` or ``"linear"``. Raises PoincareError on bad input.
    """
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    xx = y if x is None else np.asarray(x, dtype=np.float64)
    if t.ndim != 1 or y.shape != t.shape or z.shape != t.shape or xx.shape != t.shape:
        raise PoincareError(
            f"t, y, z (and x) must be 1-D of one length, got {t.shape}, {y.shape}, {z.shape}, {xx.shape}"
        )
    if interp not in ("cubic", "linear"):
        raise PoincareError(f"interp must be 'cubic' or 'linear', got {interp!r}")
    if t.size >= 2 and not np.all(np.diff(t) > 0):
        raise PoincareError("t must be strictly increasing")
    if t.size == 0:
        s = np.empty(0)
        return PoincareSection(s, s, s, s, float(omega), float(phase), "grid")
    s = section_times(omega, max(transient_s, float(t[0])), float(t[-1]), phase)
    uniform, h = _is_uniform(t)
    period = 2.0 * math.pi / omega
    if uniform and h > 0:
        ratio = period / h
        idx = (s - t[0]) / h
        on_grid = abs(ratio - round(ratio)) <= 1e-9 * ratio and np.all(np.abs(idx - np.round(idx)) <= 1e-6)
        if on_grid:
            k = np.clip(np.round(idx).astype(np.int64), 0, t.size - 1)
            return PoincareSection(t[k], y[k], z[k], xx[k], float(omega), float(phase), "grid")
    if interp == "linear" or t.size < 4:
        return PoincareSection(
            s, np.interp(s, t, y), np.interp(s, t, z), np.interp(s, t, xx), float(omega), float(phase),
            "linear",
        )
    return PoincareSection(
        s, _lagrange4(t, y, s), _lagrange4(t, z, s), _lagrange4(t, xx, s), float(omega), float(phase),
        "cubic-lagrange",
    )
