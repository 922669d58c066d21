"""Road excitations ``f(t)`` [m] with consistent derivatives ``f'(t)`` [m/s] and ``f''(t)`` [m/s²].

Every road implements the :class:`Road` protocol; ``f``, ``df`` and ``d2f`` accept a float or an
array of times [s] and return arrays of the same shape (vectorised with numpy). The model uses
``F_road = -f''`` in the relative coordinate and ``x = y + f`` for the body displacement.

* :class:`SineRoad` — the paper's ``A0 sin(ω t)`` (default).
* :class:`Iso8608Road` — random profile of ISO 8608 class A–H by harmonic superposition, with
  analytic derivatives of the harmonic sum.
* :class:`BumpRoad` — one raised-cosine bump (C1: f and f' continuous, f'' jumps at its ends).
* :class:`ChirpRoad` — linear frequency sweep, then constant frequency.
* :class:`CsvRoad` — a ``time,displacement`` table through a natural cubic spline (C2).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from plant_sim.model.errors import RoadError

FloatArray = NDArray[np.float64]

ISO8608_GD_N0_M3 = {
    "A": 16e-6,
    "B": 64e-6,
    "C": 256e-6,
    "D": 1024e-6,
    "E": 4096e-6,
    "F": 16384e-6,
    "G": 65536e-6,
    "H": 262144e-6,
}
"""ISO 8608 displacement PSD ``Gd(n0)`` [m³] at ``n0 = 0.1`` cycle/m (geometric mean of each class)."""
ISO8608_N0 = 0.1
"""Reference spatial frequency [cycle/m]."""
ISO8608_WAVINESS = 2.0
"""PSD slope: ``Gd(n) = Gd(n0) (n / n0)^-w``."""


@runtime_checkable
class Road(Protocol):
    """A road excitation: displacement and its first two time derivatives."""

    def f(self, t: ArrayLike) -> FloatArray:
        """Displacement [m] at times ``t`` [s]."""
        ...

    def df(self, t: ArrayLike) -> FloatArray:
        """Velocity [m/s] at times ``t`` [s]."""
        ...

    def d2f(self, t: ArrayLike) -> FloatArray:
        """Acceleration [m/s²] at times ``t`` [s]."""
        ...

    def describe(self) -> str:
        """A one-line description (used in summaries and saved results)."""
        ...


def _t(t: ArrayLike) -> FloatArray:
    return np.asarray(t, dtype=np.float64)


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise RoadError(message)


def _finite_positive(name: str, value: float) -> float:
    value = float(value)
    _require(math.isfinite(value) and value > 0.0, f"{name}={value!r} must be finite and > 0")
    return value


def _finite(name: str, value: float) -> float:
    value = float(value)
    _require(math.isfinite(value), f"{name}={value!r} must be finite")
    return value


@dataclass(frozen=True)
class SineRoad:
    """``f(t) = A0 sin(ω t)`` (the paper's excitation). Raises RoadError for non-finite values."""

    amplitude_m: float = 0.05
    omega_rad_s: float = 8.0

    def __post_init__(self) -> None:
        _finite("amplitude_m", self.amplitude_m)
        _finite("omega_rad_s", self.omega_rad_s)

    def f(self, t: ArrayLike) -> FloatArray:
        return self.amplitude_m * np.sin(self.omega_rad_s * _t(t))

    def df(self, t: ArrayLike) -> FloatArray:
        return self.amplitude_m * self.omega_rad_s * np.cos(self.omega_rad_s * _t(t))

    def d2f(self, t: ArrayLike) -> FloatArray:
        return -self.amplitude_m * self.omega_rad_s**2 * np.sin(self.omega_rad_s * _t(t))

    def describe(self) -> str:
        return f"sine(A0={self.amplitude_m:g} m, omega={self.omega_rad_s:g} rad/s)"


@dataclass(frozen=True)
class Iso8608Road:
    """ISO 8608 random road of class A–H driven at constant speed.

    Harmonic superposition over the spatial frequencies ``n_k = k Δn``, ``Δn = 1/length_m``, in
    ``[n_min, n_max]`` cycle/m::

        f(t) = Σ_k a_k cos(2π n_k v t + φ_k),   a_k = sqrt(2 Gd(n_k) Δn),   Gd(n) = Gd(n0) (n/n0)^-2

    with phases ``φ_k`` uniform on [0, 2π) from ``numpy.random.default_rng(seed)``; ``f'`` and
    ``f''`` are the analytic derivatives of the sum. The profile repeats every ``length_m`` metres.
    Its highest temporal frequency is ``v n_max`` Hz: pick the solver step ``h`` well below
    ``1 / (2 v n_max)`` or lower ``n_max``.

    Raises:
        RoadError: unknown class, non-positive speed/length, or an empty frequency band.
    """

    road_class: str = "C"
    speed_mps: float = 20.0
    seed: int = 0
    length_m: float = 200.0
    n_min: float = 0.011
    n_max: float = 2.83
    _freq_hz: FloatArray = field(init=False, repr=False, compare=False)
    _amp_m: FloatArray = field(init=False, repr=False, compare=False)
    _phase: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        cls = str(self.road_class).upper()
        _require(cls in ISO8608_GD_N0_M3, f"road_class={self.road_class!r} must be one of A-H")
        object.__setattr__(self, "road_class", cls)
        _finite_positive("speed_mps", self.speed_mps)
        _finite_positive("length_m", self.length_m)
        _finite_positive("n_min", self.n_min)
        _finite_positive("n_max", self.n_max)
        dn = 1.0 / self.length_m
        k = np.arange(max(1, math.ceil(self.n_min / dn)), math.floor(self.n_max / dn) + 1)
        _require(k.size > 0, f"no spatial frequency k/length_m in [n_min={self.n_min}, n_max={self.n_max}]")
        n = k * dn
        gd = ISO8608_GD_N0_M3[cls] * (n / ISO8608_N0) ** (-ISO8608_WAVINESS)
        rng = np.random.default_rng(int(self.seed))
        object.__setattr__(self, "_freq_hz", n * self.speed_mps)
        object.__setattr__(self, "_amp_m", np.sqrt(2.0 * gd * dn))
        object.__setattr__(self, "_phase", rng.uniform(0.0, 2.0 * np.pi, size=n.size))

    def _sum(self, t: ArrayLike, order: int) -> FloatArray:
        tt = _t(t)
        flat = tt.reshape(-1)
        out = np.empty_like(flat)
        w = 2.0 * np.pi * self._freq_hz
        coef = self._amp_m * w**order
        chunk = max(1, 2_000_000 // w.size)
        for s in range(0, flat.size, chunk):
            arg = np.outer(flat[s : s + chunk], w) + self._phase
            if order == 0:
                out[s : s + chunk] = np.cos(arg) @ coef
            elif order == 1:
                out[s : s + chunk] = -(np.sin(arg) @ coef)
            else:
                out[s : s + chunk] = -(np.cos(arg) @ coef)
        return out.reshape(tt.shape)

    def f(self, t: ArrayLike) -> FloatArray:
        return self._sum(t, 0)

    def df(self, t: ArrayLike) -> FloatArray:
        return self._sum(t, 1)

    def d2f(self, t: ArrayLike) -> FloatArray:
        return self._sum(t, 2)

    @property
    def n_harmonics(self) -> int:
        """Number of harmonics in the sum."""
        return int(self._freq_hz.size)

    def describe(self) -> str:
        return (
            f"iso8608(class={self.road_class}, speed={self.speed_mps:g} m/s, seed={self.seed}, "
            f"length={self.length_m:g} m, {self.n_harmonics} harmonics)"
        )


@dataclass(frozen=True)
class BumpRoad:
    """One raised-cosine bump of ``height_m`` over ``length_m`` crossed at ``speed_mps``.

    ``f = height/2 (1 - cos(2π s/length))`` for ``s = v (t - start_s)`` in [0, length], else 0.
    Continuity C1: f and f' are continuous; f'' jumps by ``height/2 (2π v/length)²`` at both ends.

    Raises:
        RoadError: non-finite height or non-positive length/speed.
    """

    height_m: float = 0.05
    length_m: float = 0.5
    speed_mps: float = 10.0
    start_s: float = 1.0

    def __post_init__(self) -> None:
        _finite("height_m", self.height_m)
        _finite_positive("length_m", self.length_m)
        _finite_positive("speed_mps", self.speed_mps)
        _finite("start_s", self.start_s)

    def _phase(self, t: ArrayLike) -> tuple[FloatArray, NDArray[np.bool_]]:
        s = self.speed_mps * (_t(t) - self.start_s)
        inside = (s >= 0.0) & (s <= self.length_m)
        return 2.0 * np.pi * s / self.length_m, inside

    def f(self, t: ArrayLike) -> FloatArray:
        th, inside = self._phase(t)
        return np.where(inside, 0.5 * self.height_m * (1.0 - np.cos(th)), 0.0)

    def df(self, t: ArrayLike) -> FloatArray:
        th, inside = self._phase(t)
        k = 2.0 * np.pi * self.speed_mps / self.length_m
        return np.where(inside, 0.5 * self.height_m * k * np.sin(th), 0.0)

    def d2f(self, t: ArrayLike) -> FloatArray:
        th, inside = self._phase(t)
        k = 2.0 * np.pi * self.speed_mps / self.length_m
        return np.where(inside, 0.5 * self.height_m * k * k * np.cos(th), 0.0)

    def describe(self) -> str:
        return (
            f"bump(height={self.height_m:g} m, length={self.length_m:g} m, speed={self.speed_mps:g} m/s, "
            f"start={self.start_s:g} s)"
        )


@dataclass(frozen=True)
class ChirpRoad:
    """Linear chirp ``f = A sin φ(t)`` sweeping ``f0_hz`` → ``f1_hz`` over ``duration_s``, then ``f1_hz``.

    ``φ(t) = 2π (f0 t + (f1 - f0) t² / (2T))`` for ``t <= T``; ``φ(T) + 2π f1 (t - T)`` after.
    f and f' are continuous; f'' jumps at ``t = T`` (the sweep rate stops).

    Raises:
        RoadError: non-finite amplitude/frequencies or a non-positive duration.
    """

    amplitude_m: float = 0.05
    f0_hz: float = 0.5
    f1_hz: float = 3.0
    duration_s: float = 60.0

    def __post_init__(self) -> None:
        _finite("amplitude_m", self.amplitude_m)
        _finite("f0_hz", self.f0_hz)
        _finite("f1_hz", self.f1_hz)
        _finite_positive("duration_s", self.duration_s)

    def _phase(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        tt = _t(t)
        T = self.duration_s
        rate = (self.f1_hz - self.f0_hz) / T
        sweep = tt <= T
        tc = np.minimum(tt, T)
        phi = 2.0 * np.pi * (self.f0_hz * tc + 0.5 * rate * tc * tc) + np.where(
            sweep, 0.0, 2.0 * np.pi * self.f1_hz * (tt - T)
        )
        dphi = np.where(sweep, 2.0 * np.pi * (self.f0_hz + rate * tt), 2.0 * np.pi * self.f1_hz)
        d2phi = np.where(sweep, 2.0 * np.pi * rate, 0.0)
        return phi, dphi, d2phi

    def f(self, t: ArrayLike) -> FloatArray:
        phi, _, _ = self._phase(t)
        return self.amplitude_m * np.sin(phi)

    def df(self, t: ArrayLike) -> FloatArray:
        phi, dphi, _ = self._phase(t)
        return self.amplitude_m * np.cos(phi) * dphi

    def d2f(self, t: ArrayLike) -> FloatArray:
        phi, dphi, d2phi = self._phase(t)
        return self.amplitude_m * (np.cos(phi) * d2phi - np.sin(phi) * dphi * dphi)

    def describe(self) -> str:
        return (
            f"chirp(A={self.amplitude_m:g} m, {self.f0_hz:g}->{self.f1_hz:g} Hz over {self.duration_s:g} s)"
        )


def _natural_spline_second_derivatives(x: FloatArray, y: FloatArray) -> FloatArray:
    """Second derivatives at the knots of the natural cubic spline (Thomas algorithm)."""
    n = x.size
    m2 = np.zeros(n)
    if n < 3:
        return m2
    hseg = np.diff(x)
    rhs = 6.0 * (np.diff(y[1:]) / hseg[1:] - np.diff(y[:-1]) / hseg[:-1])
    diag = 2.0 * (hseg[:-1] + hseg[1:])
    off = hseg[1:-1]
    k = diag.size
    c = np.zeros(k)
    d = np.zeros(k)
    c[0] = off[0] / diag[0] if k > 1 else 0.0
    d[0] = rhs[0] / diag[0]
    for i in range(1, k):
        denom = diag[i] - off[i - 1] * c[i - 1]
        c[i] = off[i] / denom if i < k - 1 else 0.0
        d[i] = (rhs[i] - off[i - 1] * d[i - 1]) / denom
    sol = np.empty(k)
    sol[-1] = d[-1]
    for i in range(k - 2, -1, -1):
        sol[i] = d[i] - c[i] * sol[i + 1]
    m2[1:-1] = sol
    return m2


@dataclass(frozen=True)
class CsvRoad:
    """Road displacement read from a CSV file of ``time,displacement`` rows [s, m].

    An optional header row is recognised when its first cell is not a number; if it names
    columns ``time``/``t`` and ``displacement``/``f`` (case-insensitive, a unit suffix like
    ``time_s`` is allowed) those are used, else the first two columns. Times must be strictly
    increasing. The profile is a natural cubic spline through the points (f, f', f'' continuous;
    f'' piecewise linear); before the first and after the last time it holds the end value (f' and
    f'' are 0 there).

    Raises:
        RoadError: a missing/unreadable file, a row with too few columns, a non-numeric or
            non-finite cell (row and column named), non-increasing time (row named), or fewer
            than 2 data rows.
    """

    path: str
    _x: FloatArray = field(init=False, repr=False, compare=False)
    _y: FloatArray = field(init=False, repr=False, compare=False)
    _m2: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        x, y = _read_csv(Path(self.path))
        object.__setattr__(self, "_x", x)
        object.__setattr__(self, "_y", y)
        object.__setattr__(self, "_m2", _natural_spline_second_derivatives(x, y))

    def _eval(self, t: ArrayLike, order: int) -> FloatArray:
        tt = _t(t)
        x, y, m2 = self._x, self._y, self._m2
        i = np.clip(np.searchsorted(x, tt, side="right") - 1, 0, x.size - 2)
        hs = x[i + 1] - x[i]
        a = (x[i + 1] - tt) / hs
        b = (tt - x[i]) / hs
        if order == 0:
            val = a * y[i] + b * y[i + 1] + ((a**3 - a) * m2[i] + (b**3 - b) * m2[i + 1]) * hs * hs / 6.0
            return np.where(tt < x[0], y[0], np.where(tt > x[-1], y[-1], val))
        if order == 1:
            val = (y[i + 1] - y[i]) / hs + (
                (1.0 - 3.0 * a * a) * m2[i] + (3.0 * b * b - 1.0) * m2[i + 1]
            ) * hs / 6.0
        else:
            val = a * m2[i] + b * m2[i + 1]
        return np.where((tt < x[0]) | (tt > x[-1]), 0.0, val)

    def f(self, t: ArrayLike) -> FloatArray:
        return self._eval(t, 0)

    def df(self, t: ArrayLike) -> FloatArray:
        return self._eval(t, 1)

    def d2f(self, t: ArrayLike) -> FloatArray:
        return self._eval(t, 2)

    def describe(self) -> str:
        return f"csv({self.path}, {self._x.size} points, t={self._x[0]:g}..{self._x[-1]:g} s)"


_TIME_NAMES = ("time", "t")
_DISP_NAMES = ("displacement", "f", "disp", "z")


def _column_index(header: list[str], names: tuple[str, ...]) -> int | None:
    for k, cell in enumerate(header):
        base = cell.strip().lower().split("_")[0].split(" ")[0].split("[")[0].split("(")[0]
        if base in names:
            return k
    return None


def _read_csv(path: Path) -> tuple[FloatArray, FloatArray]:
    try:
        with path.open(newline="") as fh:
            rows = [(i + 1, r) for i, r in enumerate(csv.reader(fh)) if r and any(c.strip() for c in r)]
    except OSError as err:
        raise RoadError(f"cannot read road CSV {str(path)!r}: {err}") from err
    except (csv.Error, UnicodeDecodeError) as err:
        raise RoadError(f"road CSV {str(path)!r} is not valid CSV text: {err}") from err
    rows = [(i, r) for i, r in rows if not r[0].lstrip().startswith("#")]
    _require(len(rows) > 0, f"road CSV {str(path)!r} has no rows")
    ti, di = 0, 1
    names = ["time", "displacement"]
    first = rows[0][1][0].strip()
    try:
        float(first)
    except ValueError:
        header = rows[0][1]
        ti_found = _column_index(header, _TIME_NAMES)
        di_found = _column_index(header, _DISP_NAMES)
        if ti_found is not None and di_found is not None:
            ti, di = ti_found, di_found
        names = [header[ti].strip() if ti < len(header) else "time",
                 header[di].strip() if di < len(header) else "displacement"]  # fmt: skip
        rows = rows[1:]
    need = max(ti, di) + 1
    x = np.empty(len(rows))
    y = np.empty(len(rows))
    for k, (line, r) in enumerate(rows):
        _require(
            len(r) >= need,
            f"road CSV {str(path)!r} row {line}: expected at least {need} columns, got {len(r)}",
        )
        for col, arr in ((ti, x), (di, y)):
            cell = r[col].strip()
            label = names[1] if col == di else names[0]
            try:
                v = float(cell)
            except ValueError:
                raise RoadError(
                    f"road CSV {str(path)!r} row {line}, column {col + 1} ({label!r}): "
                    f"{cell!r} is not a number"
                ) from None
            _require(
                math.isfinite(v),
                f"road CSV {str(path)!r} row {line}, column {col + 1}: {cell!r} is not finite",
            )
            arr[k] = v
        if k > 0:
            _require(
                x[k] > x[k - 1],
                f"road CSV {str(path)!r} row {line}: time {float(x[k])!r} is not greater than "
                f"the previous {float(x[k - 1])!r}",
            )
    _require(x.size >= 2, f"road CSV {str(path)!r} needs at least 2 data rows, got {x.size}")
    return x, y


def parse_road(spec: str) -> Road | None:
    """Parse the ``--road`` grammar; ``None`` means the paper's sine from the parameters.

    Grammar (case-insensitive keywords, no spaces)::

        sine                                     the paper's A0 sin(ω t) (A0, ω from the parameters)
        sine:A0,OMEGA                            explicit amplitude [m] and angular frequency [rad/s]
        iso8608:CLASS[,speed=V][,seed=S][,length=L]   class A-H, speed [m/s], seed, profile length [m]
        bump:HEIGHT,LENGTH[,speed=V][,start=T]   raised-cosine bump [m, m], speed [m/s], start time [s]
        chirp:A,F0,F1,DURATION                   amplitude [m], start/end frequency [Hz], sweep time [s]
        csv:PATH                                 time,displacement file

    Raises:
        RoadError: an unknown road kind, a missing or malformed field (named).
    """
    kind, _, rest = spec.strip().partition(":")
    kind = kind.lower()
    if kind == "csv":
        _require(bool(rest), "road 'csv:PATH' needs a path")
        return CsvRoad(rest)
    parts = [p for p in rest.split(",") if p] if rest else []
    pos = [p for p in parts if "=" not in p]
    kw: dict[str, str] = {}
    for p in parts:
        if "=" in p:
            key, _, val = p.partition("=")
            kw[key.strip().lower()] = val.strip()

    def num(text: str, what: str) -> float:
        try:
            return float(text)
        except ValueError:
            raise RoadError(f"road {spec!r}: {what}={text!r} is not a number") from None

    def allow(keys: tuple[str, ...]) -> None:
        extra = sorted(set(kw) - set(keys))
        _require(
            not extra, f"road {spec!r}: unknown option(s) {', '.join(extra)}; allowed: {', '.join(keys)}"
        )

    if kind == "sine":
        allow(())
        if not pos:
            return None
        _require(len(pos) == 2, f"road {spec!r}: expected sine or sine:A0,OMEGA")
        return SineRoad(num(pos[0], "A0"), num(pos[1], "OMEGA"))
    if kind == "iso8608":
        allow(("speed", "seed", "length"))
        _require(len(pos) == 1, f"road {spec!r}: expected iso8608:CLASS[,speed=..,seed=..,length=..]")
        seed_text = kw.get("seed", "0")
        _require(seed_text.lstrip("-").isdigit(), f"road {spec!r}: seed={seed_text!r} is not an integer")
        return Iso8608Road(pos[0], num(kw.get("speed", "20"), "speed"), int(seed_text),
                           num(kw.get("length", "200"), "length"))  # fmt: skip
    if kind == "bump":
        allow(("speed", "start"))
        _require(len(pos) == 2, f"road {spec!r}: expected bump:HEIGHT,LENGTH[,speed=..,start=..]")
        return BumpRoad(num(pos[0], "HEIGHT"), num(pos[1], "LENGTH"), num(kw.get("speed", "10"), "speed"),
                        num(kw.get("start", "1"), "start"))  # fmt: skip
    if kind == "chirp":
        allow(())
        _require(len(pos) == 4, f"road {spec!r}: expected chirp:A,F0,F1,DURATION")
        return ChirpRoad(num(pos[0], "A"), num(pos[1], "F0"), num(pos[2], "F1"), num(pos[3], "DURATION"))
    raise RoadError(f"road kind {kind!r} in {spec!r} must be one of sine, iso8608, bump, chirp, csv")
