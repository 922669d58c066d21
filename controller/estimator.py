"""Velocity estimators for when the sensor frame carries no valid z.

In the fractional model (Eq. 12), ``D^q1 y = z - u1``, so the velocity state is

    z = D^q y + u1                                                          (1)

with u1 the K1 feedback term being applied. Two estimators of the derivative part are offered:

* :class:`FractionalDerivative` - a Caputo derivative of order q from the sampled displacement,
  ``D^q y(t_n) ~= h^-q * sum_{j=0}^{m-1} w_j (y_{n-j} - y_0)``, m = min(n+1, window), over a ring
  buffer of the last ``window`` samples with precomputed weights (short-memory principle beyond it).
  Weights: ``"gl"`` Grünwald–Letnikov, the coefficients of (1 - ζ)^q (first order);
  ``"bdf2"`` Lubich's fractional BDF2, the coefficients of (3/2 - 2ζ + ζ²/2)^q (second order for
  smooth y; at q = 1 it is the BDF2 derivative (3y_n - 4y_{n-1} + y_{n-2}) / 2h).
  Subtracting y_0 makes it the Caputo derivative (the plant's solvers are Caputo). The second
  sample always uses the one-step GL formula (a two-step formula has no second point yet).
* :class:`FilteredDerivative` - a backward difference (y_n - y_{n-1}) / h through a first-order
  low-pass of time constant tau; consistent with (1) only at q = 1.

Per sample both are O(window) resp. O(1) numba kernels over preallocated arrays; no allocation.
They keep the GIL (no ``nogil``): a kernel of a few us that released it would hand the GIL to any
other thread of the loop's process (a recorder's writer) and then wait for it back - up to the GIL
switch interval (5 ms by default) on every sample; measured with the in-process recorder, 118 us
per call against 7.5 us (cProfile, 4 corners).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller.errors import ConfigError

# state vector layout of the fractional kernel
_HEAD, _COUNT, _Y0 = 0, 1, 2


def gl_weights(q: float, n: int) -> np.ndarray:
    """Grünwald–Letnikov weights: coefficients of (1 - ζ)^q, w_0 = 1, w_j = w_{j-1} (1 - (q+1)/j).

    For 0 < q <= 1 they sum to 0 in the limit (the derivative of a constant is zero).
    """
    w = np.empty(n, dtype=np.float64)
    w[0] = 1.0
    for j in range(1, n):
        w[j] = w[j - 1] * (1.0 - (q + 1.0) / j)
    return w


def bdf2_weights(q: float, n: int) -> np.ndarray:
    """Lubich's fractional BDF2 weights: coefficients of (3/2 - 2ζ + ζ²/2)^q.

    Uses (3/2 - 2ζ + ζ²/2) = (3/2)(1 - ζ)(1 - ζ/3): the product of the GL series and the GL
    series scaled by 3^-j (which falls below 1e-17 after ~40 terms, so the convolution is short).
    """
    a = gl_weights(q, n)
    kmax = min(n, 48)
    b = a[:kmax] * (1.0 / 3.0) ** np.arange(kmax)
    w = np.zeros(n, dtype=np.float64)
    for k in range(kmax):
        w[k:] += b[k] * a[: n - k]
    return w * 1.5**q


@njit(cache=True)  # holds the GIL: see the module docstring
def _fd_update(y: float, buf: np.ndarray, w: np.ndarray, state: np.ndarray, inv_hq: float,
               q_gl1: float) -> float:
    """Push y into the ring ``buf`` and return h^-q * sum_j w_j (y_{n-j} - y_0).

    ``q_gl1`` = q: at the second sample the GL pair (1, -q) is used whatever the scheme.
    """
    size = buf.shape[0]
    count = int(state[_COUNT])
    if count == 0:
        state[_Y0] = y
    head = int(state[_HEAD])
    buf[head] = y - state[_Y0]
    if count < size:
        count += 1
    # newest sample at `head`, older ones at head-1, head-2, ... (wrapping)
    if count == 2:
        # second sample: the one-step (GL) formula; a multistep BDF2 start would overshoot by 1.5^q
        prev = head - 1 if head > 0 else size - 1
        state[_HEAD] = head + 1 if head + 1 < size else 0
        state[_COUNT] = count
        return (buf[head] - q_gl1 * buf[prev]) * inv_hq
    acc = 0.0
    j = 0
    i = head
    while j < count and i >= 0:
        acc += w[j] * buf[i]
        j += 1
        i -= 1
    i = size - 1
    while j < count:
        acc += w[j] * buf[i]
        j += 1
        i -= 1
    head += 1
    if head == size:
        head = 0
    state[_HEAD] = head
    state[_COUNT] = count
    return acc * inv_hq


@njit(cache=True)  # holds the GIL: see the module docstring
def _diff_update(y: float, state: np.ndarray, inv_h: float, alpha: float) -> float:
    """Filtered backward difference; state = [y_prev, v_filtered, count]."""
    if state[2] == 0.0:
        state[0] = y
        state[1] = 0.0
        state[2] = 1.0
        return 0.0
    v = (y - state[0]) * inv_h
    state[0] = y
    state[1] += alpha * (v - state[1])
    return state[1]


class FractionalDerivative:
    """Caputo derivative of order q of a uniformly sampled signal (see the module docstring).

    Raises ConfigError for q outside (0, 1], a non-positive h, a window < 2 or an unknown scheme.
    """

    def __init__(self, q: float, h_s: float, window: int = 4096, scheme: str = "bdf2") -> None:
        if not 0.0 < q <= 1.0:
            raise ConfigError(f"estimator order q must be in (0, 1], got {q!r}")
        if not (math.isfinite(h_s) and h_s > 0.0):
            raise ConfigError(f"estimator step h_s must be > 0, got {h_s!r}")
        if window < 2:
            raise ConfigError(f"estimator window must be >= 2, got {window!r}")
        if scheme == "gl":
            self.weights = gl_weights(q, window)
        elif scheme == "bdf2":
            self.weights = bdf2_weights(q, window)
        else:
            raise ConfigError(f"fractional scheme must be 'gl' or 'bdf2', got {scheme!r}")
        self.q, self.h_s, self.window, self.scheme = float(q), float(h_s), int(window), scheme
        self._inv_hq = float(h_s) ** (-float(q))
        self._buf = np.zeros(window, dtype=np.float64)
        self._state = np.zeros(3, dtype=np.float64)
        self._last_y = 0.0

    def reset(self) -> None:
        """Forget the history (the next sample becomes y_0)."""
        self._buf[:] = 0.0
        self._state[:] = 0.0

    def update(self, y_m: float) -> float:
        """Add the newest sample y_n (m) and return D^q y(t_n) (m/s^q)."""
        self._last_y = y_m
        return _fd_update(y_m, self._buf, self.weights, self._state, self._inv_hq, self.q)

    def hold(self, samples: int) -> None:
        """Fill ``samples`` missing samples with the last value, keeping the time grid."""
        if self._state[_COUNT] == 0:
            return
        for _ in range(min(samples, self.window)):
            _fd_update(self._last_y, self._buf, self.weights, self._state, self._inv_hq, self.q)


class FilteredDerivative:
    """dy/dt ~= low-pass_tau((y_n - y_{n-1}) / h); alpha = h / (tau + h) (1 when tau = 0).

    Raises ConfigError for a non-positive h or a negative tau.
    """

    def __init__(self, h_s: float, tau_s: float = 0.0) -> None:
        if not (math.isfinite(h_s) and h_s > 0.0):
            raise ConfigError(f"derivative step h_s must be > 0, got {h_s!r}")
        if not (math.isfinite(tau_s) and tau_s >= 0.0):
            raise ConfigError(f"derivative_tau_s must be >= 0, got {tau_s!r}")
        self.h_s, self.tau_s = float(h_s), float(tau_s)
        self._inv_h = 1.0 / h_s
        self._alpha = h_s / (tau_s + h_s)
        self._state = np.zeros(3, dtype=np.float64)

    def reset(self) -> None:
        self._state[:] = 0.0

    def update(self, y_m: float) -> float:
        """Add the newest sample y_n (m) and return the filtered dy/dt (m/s)."""
        return _diff_update(y_m, self._state, self._inv_h, self._alpha)

    def hold(self, samples: int) -> None:
        """Missing samples: the held value has zero slope, so decay the filter accordingly."""
        if self._state[2] == 0.0:
            return
        for _ in range(min(samples, 1000)):
            _diff_update(self._state[0], self._state, self._inv_h, self._alpha)


def warm_up() -> None:
    """Compile (or load from cache) the numba kernels before a real-time loop."""
    FractionalDerivative(0.9, 0.01, 8, "gl").update(0.0)
    FilteredDerivative(0.01, 0.0).update(0.0)


__all__ = ["FilteredDerivative", "FractionalDerivative", "bdf2_weights", "gl_weights", "warm_up"]
