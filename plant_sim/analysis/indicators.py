"""Model-free indicators of the kind of motion, computed from arrays alone.

- :func:`detect_period`: the smallest N for which the section repeats after N forcing periods, within a
  relative tolerance of the response amplitude.
- :func:`count_distinct`: the number of distinct section points at a stated rounding (the paper's
  "countable vs uncountable" criterion, which alone cannot tell quasi-periodic from chaotic motion).
- :func:`zero_one_test`: the Gottwald–Melbourne 0–1 test for chaos, correlation method with random c.
- :func:`spectrum_fractions`: where the power of the response lies: forcing harmonics, subharmonics, or
  in between (broadband or incommensurate lines).
- :func:`separation_stats`: growth of the distance between two nearby trajectories.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from plant_sim.errors import PlantSimInitializationError

FloatArray = NDArray[np.float64]


def _scales(y_amp: float, z_amp: float) -> tuple[float, float]:
    return max(y_amp, 1e-12), max(z_amp, 1e-12)


def detect_period(
    sec_y: FloatArray,
    sec_z: FloatArray,
    y_amp: float,
    z_amp: float,
    tol: float = 1e-3,
    max_period: int = 32,
    min_repeats: int = 3,
) -> int | None:
    """Smallest period N (in forcing periods) of the section, or None.

    N qualifies if ``max_k max(|y[k+N]-y[k]|/y_amp, |z[k+N]-z[k]|/z_amp) ≤ tol`` over all section points,
    where ``y_amp``/``z_amp`` are the peak-to-peak amplitudes of the continuous response (so a fixed
    point of the section, N = 1, is measured against the size of the orbit, not against zero). At least
    ``min_repeats`` repetitions (``len ≥ (min_repeats+1)·N``) are required.
    """
    sy, sz = _scales(y_amp, z_amp)
    n = sec_y.size
    for period in range(1, max_period + 1):
        if n < (min_repeats + 1) * period:
            break
        dy = np.abs(sec_y[period:] - sec_y[:-period]) / sy
        dz = np.abs(sec_z[period:] - sec_z[:-period]) / sz
        if max(float(dy.max()), float(dz.max())) <= tol:
            return period
    return None


def count_distinct(
    sec_y: FloatArray, sec_z: FloatArray, y_amp: float, z_amp: float, tol: float = 1e-3
) -> int:
    """Distinct section points after rounding each coordinate to a grid of ``tol`` × its amplitude."""
    if sec_y.size == 0:
        return 0
    sy, sz = _scales(y_amp, z_amp)
    keys = np.column_stack((np.round(sec_y / (sy * tol)), np.round(sec_z / (sz * tol))))
    return int(np.unique(keys, axis=0).shape[0])


def zero_one_test(
    phi: FloatArray, n_c: int = 100, seed: int = 0, n_cut_fraction: float = 0.1
) -> tuple[float, FloatArray]:
    """Gottwald–Melbourne 0–1 test, correlation method (Gottwald & Melbourne, SIAM J. Appl. Dyn. Syst. 2009).

    For an observable φ(j), j = 1..N (here: one section coordinate), and c drawn uniformly from
    (π/5, 4π/5) with a seeded generator:

        p_c(n) = Σ_{j≤n} φ(j) cos(jc),  q_c(n) = Σ_{j≤n} φ(j) sin(jc)
        M_c(n) = mean_j [(p_c(j+n) - p_c(j))² + (q_c(j+n) - q_c(j))²],  n = 1..N/10
        K_c = corr(n, M_c(n)),  K = median_c K_c

    φ has its mean removed first, which removes the oscillatory term V_osc of the paper. K ≈ 0 for
    regular (periodic or quasi-periodic) motion, K ≈ 1 for chaos. A constant φ (a section fixed point)
    gives K = 0 by definition. Returns (K, the K_c values). Raises PlantSimInitializationError (a
    ValueError) for fewer than 20 samples.
    """
    phi = np.asarray(phi, dtype=np.float64)
    if phi.size < 20:
        raise PlantSimInitializationError(f"the 0-1 test needs at least 20 samples, got {phi.size}")
    phi = phi - phi.mean()
    scale = float(np.max(np.abs(phi)))
    rng = np.random.default_rng(seed)
    cs = rng.uniform(math.pi / 5, 4 * math.pi / 5, n_c)
    if scale == 0.0 or not math.isfinite(scale):
        return 0.0, np.zeros(n_c)
    phi = phi / scale
    big_n = phi.size
    j = np.arange(1, big_n + 1)
    p = np.cumsum(phi[None, :] * np.cos(np.outer(cs, j)), axis=1)
    q = np.cumsum(phi[None, :] * np.sin(np.outer(cs, j)), axis=1)
    n_cut = max(3, int(big_n * n_cut_fraction))
    m = np.empty((n_c, n_cut))
    for n in range(1, n_cut + 1):
        dp = p[:, n:] - p[:, :-n]
        dq = q[:, n:] - q[:, :-n]
        m[:, n - 1] = np.mean(dp * dp + dq * dq, axis=1)
    xi = np.arange(1, n_cut + 1, dtype=np.float64)
    xi_c = xi - xi.mean()
    m_c = m - m.mean(axis=1, keepdims=True)
    denom = np.sqrt((xi_c * xi_c).sum() * (m_c * m_c).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        kc = np.where(denom > 0, (m_c @ xi_c) / denom, 0.0)
    return float(np.median(kc)), kc


@dataclass(frozen=True)
class SpectrumStats:
    """Fractions of the (mean-removed, Hann-windowed) power of the response."""

    harmonic_fraction: float  # within ±bins of k·f0 (f0 = ω/2π)
    subharmonic_fraction: float  # within ±bins of k·f0/N, N = 2..max_subharmonic, not a harmonic
    broadband_fraction: float  # everything else: broadband or incommensurate lines
    dominant_hz: float
    resolution_hz: float
    spectral_entropy: float  # Shannon entropy of the normalised power, / log(bins): 0 = one line, 1 = flat
    line_coverage: float  # fraction of the bins counted as lines (what a flat spectrum would put there)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def spectrum_fractions(
    t: FloatArray, v: FloatArray, omega: float, max_subharmonic: int = 8, bins: int = 2,
    max_harmonic: int = 10,
) -> SpectrumStats:
    """Power fractions of ``v(t)`` at forcing harmonics, subharmonics and elsewhere.

    ``t`` is resampled to a uniform grid (linear) if it is not uniform. Lines are counted within ±``bins``
    FFT bins (a Hann window spreads a pure line over about ±2 bins), up to ``max_harmonic``·f0.
    Raises PlantSimInitializationError (a ValueError) for < 16 samples.
    """
    t = np.asarray(t, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if t.size < 16:
        raise PlantSimInitializationError(f"the spectrum needs at least 16 samples, got {t.size}")
    h = (t[-1] - t[0]) / (t.size - 1)
    if np.max(np.abs(np.diff(t) - h)) > 1e-6 * h:
        tu = t[0] + h * np.arange(t.size)
        v = np.interp(tu, t, v)
    v = v - v.mean()
    w = np.hanning(v.size)
    power = np.abs(np.fft.rfft(v * w)) ** 2
    power[0] = 0.0
    freqs = np.fft.rfftfreq(v.size, h)
    df = float(freqs[1] - freqs[0])
    total = float(power.sum())
    f0 = omega / (2.0 * math.pi)
    if total <= 0.0 or not math.isfinite(total):
        return SpectrumStats(0.0, 0.0, 0.0, 0.0, df, 0.0, 0.0)
    harmonic = np.zeros(freqs.size, dtype=bool)
    sub = np.zeros(freqs.size, dtype=bool)
    f_max = min(float(freqs[-1]), max_harmonic * f0)
    for den in range(1, max_subharmonic + 1):
        target = harmonic if den == 1 else sub
        k = np.arange(1, int(f_max * den / f0) + 1)
        for f in k * f0 / den:
            i = round(f / df)
            target[max(0, i - bins) : i + bins + 1] = True
    sub &= ~harmonic
    pn = power / total
    nz = pn[pn > 0]
    entropy = float(-(nz * np.log(nz)).sum() / math.log(pn.size)) if pn.size > 1 else 0.0
    hf = float(pn[harmonic].sum())
    sf = float(pn[sub].sum())
    return SpectrumStats(
        harmonic_fraction=hf,
        subharmonic_fraction=sf,
        broadband_fraction=max(0.0, 1.0 - hf - sf),
        dominant_hz=float(freqs[int(np.argmax(power))]),
        resolution_hz=df,
        spectral_entropy=entropy,
        line_coverage=float((harmonic | sub).mean()),
    )


def separation_stats(t: FloatArray, d: FloatArray, saturation: float) -> dict[str, float | None]:
    """Summary of the distance ``d(t)`` between two nearby trajectories.

    ``growth_rate_per_s`` is the least-squares slope of ``ln d`` over the stretch before ``d`` first
    reaches ``saturation`` (a fraction of the attractor size): positive for exponential divergence.
    ``final`` is the mean of d over the last 10 % of the run. Non-finite d gives None values.
    """
    t = np.asarray(t, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    if d.size < 3 or not np.all(np.isfinite(d)):
        return dict.fromkeys(("initial", "final", "max", "growth_rate_per_s", "saturated_at_s"))
    dd = np.maximum(d, 1e-300)
    hit = np.nonzero(dd >= saturation)[0]
    stop = int(hit[0]) if hit.size else dd.size
    stop = max(stop, 3)
    slope = float(np.polyfit(t[:stop], np.log(dd[:stop]), 1)[0])
    tail = max(1, d.size // 10)
    return {
        "initial": float(d[0]),
        "final": float(np.mean(d[-tail:])),
        "max": float(d.max()),
        "growth_rate_per_s": slope,
        "saturated_at_s": float(t[hit[0]]) if hit.size else None,
    }
