"""Classification of the motion: ``period-N``, ``quasi-periodic``, ``chaotic`` or ``escape``, with evidence.

Evidence (each value is reported; see :class:`ClassifyResult`):

1. period detection on the Poincaré section (:func:`indicators.detect_period`, relative tolerance);
2. the largest Lyapunov exponent (:mod:`lyapunov`; from the model, or passed in for recorded data);
3. the separation of two trajectories started ``eps`` apart (model only);
4. the 0–1 test for chaos on the section's y coordinate (:func:`indicators.zero_one_test`), when the
   section does not repeat (on a repeating section only round-off is left for it to test);
5. the power spectrum of y: fractions at forcing harmonics, subharmonics, elsewhere.

Verdict rule (:func:`verdict`), in order:

- ``escape``: the run diverged, or is non-finite, or |y| exceeded ``escape_bound_m``;
- ``period-N``: the section repeats after N ≤ ``max_period`` forcing periods within ``period_tol``;
- otherwise the motion is not periodic (at this tolerance and length). It is ``chaotic`` if the Lyapunov
  exponent is available and exceeds ``lyapunov_tol``; without an exponent, if K > ``k_threshold``.
  Else it is ``quasi-periodic`` (which here also covers periodic orbits longer than ``max_period`` and
  orbits still converging slowly at the end of the run). When the exponent and K disagree, a note says
  so.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from plant_sim.analysis.indicators import (
    SpectrumStats,
    count_distinct,
    detect_period,
    separation_stats,
    spectrum_fractions,
    zero_one_test,
)
from plant_sim.analysis.poincare import PoincareSection, poincare_section
from plant_sim.errors import PlantSimInitializationError

FloatArray = NDArray[np.float64]

__all__ = [
    "ClassifyConfig",
    "ClassifyResult",
    "classify",
    "classify_series",
    "count_distinct",
    "detect_period",
    "spectrum_fractions",
    "verdict",
    "zero_one_test",
]


@dataclass(frozen=True)
class ClassifyConfig:
    """Tolerances of the classification (dimensionless unless stated)."""

    period_tol: float = 1e-3  # section repeat tolerance, relative to the response's peak-to-peak
    max_period: int = 32
    rounding: float = 1e-3  # grid for counting distinct section points, relative to peak-to-peak
    lyapunov_tol_per_s: float = 0.01
    k_threshold: float = 0.5
    escape_bound_m: float = 5.0
    zero_one_seed: int = 0
    separation_eps: float = 1e-8


@dataclass
class ClassifyResult:
    """The verdict and every value it rests on."""

    cls: str
    period: int | None
    lyapunov: float | None
    zero_one_K: float | None
    separation: dict[str, float | None] | None
    section_points: int
    n_section: int
    spectrum: dict[str, float] | None
    amplitude_m: float | None  # half the peak-to-peak of x (body displacement) after the transient
    settings: dict[str, Any]
    notes: list[str] = field(default_factory=list)
    lyapunov_detail: dict[str, Any] | None = None
    section: PoincareSection | None = field(default=None, repr=False)
    series: Any = field(default=None, repr=False)  # SimulationResult if classify(keep_series=True)
    lyapunov_running: tuple[FloatArray, FloatArray] | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (``class`` is the verdict; the section's x values are included, rounded)."""
        d = {
            "class": self.cls,
            "period": self.period,
            "lyapunov": self.lyapunov,
            "zero_one_K": self.zero_one_K,
            "separation": self.separation,
            "section_points": self.section_points,
            "n_section": self.n_section,
            "spectrum": self.spectrum,
            "amplitude_m": self.amplitude_m,
            "notes": list(self.notes),
            "lyapunov_detail": self.lyapunov_detail,
            "settings": self.settings,
        }
        return d


def verdict(
    escaped: bool,
    period: int | None,
    lyapunov: float | None,
    k: float | None,
    config: ClassifyConfig,
) -> tuple[str, list[str]]:
    """The class from the indicators, per the module docstring; returns (class, notes)."""
    notes: list[str] = []
    if escaped:
        return "escape", notes
    if period is not None:
        if lyapunov is not None and lyapunov > config.lyapunov_tol_per_s:
            notes.append(
                f"section repeats with period {period} but the Lyapunov estimate is {lyapunov:.4g}/s"
            )
        return f"period-{period}", notes
    k_chaos = None if k is None else k > config.k_threshold
    if lyapunov is not None and math.isfinite(lyapunov):
        chaotic = lyapunov > config.lyapunov_tol_per_s
        if k_chaos is not None and k_chaos != chaotic:
            notes.append(
                f"indicators disagree: Lyapunov {lyapunov:.4g}/s vs 0-1 K {k:.3f}; the exponent decides"
            )
    elif k_chaos is not None:
        chaotic = k_chaos
        notes.append("no Lyapunov exponent: the 0-1 test decides")
    else:
        notes.append("too few section points for the 0-1 test and no exponent")
        chaotic = False
    return ("chaotic" if chaotic else "quasi-periodic"), notes


def classify_series(
    t: FloatArray,
    y: FloatArray,
    z: FloatArray,
    omega: float,
    transient_s: float,
    lyapunov: float | str | None = None,
    x: FloatArray | None = None,
    separation: dict[str, float | None] | None = None,
    status: str = "ok",
    config: ClassifyConfig | None = None,
    phase: float = 0.0,
) -> ClassifyResult:
    """Classify recorded time series alone (no model): ``t`` (s), ``y`` (m), ``z``, forcing ``omega`` (rad/s).

    Samples after ``transient_s`` are used; ``t`` may be non-uniform (the section is then interpolated
    with the generic cubic on the actual sample times). ``lyapunov`` (1/s) may be supplied from
    elsewhere, left None, or ``"data"``: estimated from the series itself by nearest-neighbour
    divergence (:func:`data_lyapunov.lyapunov_from_data`, Rosenstein). ``status`` other than ``"ok"``
    (e.g. a solver's "diverged") means escape.
    Raises PoincareError for inconsistent arrays.
    """
    cfg = config or ClassifyConfig()
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    xx = y if x is None else np.asarray(x, dtype=np.float64)
    settings: dict[str, Any] = {
        "omega": float(omega), "transient_s": float(transient_s), "phase": float(phase),
        "t_start": float(t[0]) if t.size else None, "t_stop": float(t[-1]) if t.size else None,
        "config": asdict(cfg),
    }
    finite = bool(np.all(np.isfinite(y)) and np.all(np.isfinite(z)))
    lyap_note = None
    if isinstance(lyapunov, str):
        if lyapunov != "data":
            raise PlantSimInitializationError(f"lyapunov must be a number, None or 'data', got {lyapunov!r}")
        lyapunov = None
        escaping = status != "ok" or not finite or float(np.max(np.abs(y), initial=0.0)) > cfg.escape_bound_m
        if not escaping and t.size >= 16:
            from plant_sim.analysis.data_lyapunov import lyapunov_from_data

            est = lyapunov_from_data(t, y, z, omega, transient_s)
            lyapunov = est["exponent_per_s"]
            settings["lyapunov_source"] = "data (Rosenstein nearest-neighbour divergence)"
            lyap_note = f"Lyapunov exponent estimated from the data alone: {est}"
    elif lyapunov is not None:
        settings["lyapunov_source"] = "given"
    escaped = status != "ok" or not finite or (y.size > 0 and float(np.max(np.abs(y))) > cfg.escape_bound_m)
    if escaped or t.size < 16:
        if escaped:
            cls, notes = verdict(True, None, None, None, cfg)
            notes.append(f"status={status}, finite={finite}")
        else:
            cls, notes = "quasi-periodic", ["too few samples to classify"]
        return ClassifyResult(cls, None, lyapunov, None, separation, 0, 0, None, None, settings, notes)
    keep = t >= transient_s
    if keep.sum() < 16:
        keep = np.ones_like(t, dtype=bool)
    y_amp = float(np.ptp(y[keep]))
    z_amp = float(np.ptp(z[keep]))
    sec = poincare_section(t, y, z, omega, transient_s, phase, x=xx)
    settings["section_method"] = sec.method
    period = detect_period(sec.y, sec.z, y_amp, z_amp, cfg.period_tol, cfg.max_period)
    k = zero_one_test(sec.y, seed=cfg.zero_one_seed)[0] if len(sec) >= 20 and period is None else None
    spec: SpectrumStats = spectrum_fractions(t[keep], y[keep], omega)
    cls, notes = verdict(False, period, lyapunov, k, cfg)
    if period is not None:
        # A section that repeats within tolerance leaves only round-off and sensor quantisation for the
        # 0-1 test, which then reads that residue as noise (K near 1): it is no evidence either way.
        notes.append(f"0-1 test not applied: the section repeats with period {period} within tolerance")
    if lyap_note:
        notes.append(lyap_note)
    if lyapunov is None and len(sec) < 300:
        notes.append(f"only {len(sec)} section points: the 0-1 test is unreliable below a few hundred")
    return ClassifyResult(
        cls=cls,
        period=period,
        lyapunov=lyapunov,
        zero_one_K=k,
        separation=separation,
        section_points=count_distinct(sec.y, sec.z, y_amp, z_amp, cfg.rounding),
        n_section=len(sec),
        spectrum=spec.to_dict(),
        amplitude_m=0.5 * float(np.ptp(xx[keep])),
        settings=settings,
        notes=notes,
        section=sec,
    )


def classify(
    params: Any,
    road: Any = None,
    y0: float = 0.0,
    z0: float = 0.0,
    h: float = 0.01,
    t_end: float = 600.0,
    transient_s: float = 200.0,
    method: str = "fft",
    lyapunov: bool = True,
    separation: bool = True,
    config: ClassifyConfig | None = None,
    keep_series: bool = False,
) -> ClassifyResult:
    """Simulate the model (``plant_sim.model.simulate``) and classify with all five indicators.

    The Lyapunov exponent (sine road only) comes from :func:`lyapunov.largest_lyapunov` with the same
    h, t_end and transient (RK4 Benettin for q = 1; for q < 1 the variational Caputo system on
    ``SoeStepper`` with ``rescale``, whatever ``method`` the trajectory uses); the separation from a
    second run (same ``method``) started at ``y0 + separation_eps``.
    Raises whatever ``simulate`` raises for bad parameters.
    """
    from plant_sim.model import simulate

    cfg = config or ClassifyConfig()
    res = simulate(params, road=road, y0=y0, z0=z0, h=h, t_end=t_end, method=method)
    lam = None
    lam_detail = None
    running = None
    if lyapunov and road is None and res.status == "ok":
        from plant_sim.analysis.lyapunov import largest_lyapunov

        lr = largest_lyapunov(params, y0, z0, h, t_end, transient_s)
        lam = lr.exponent
        lam_detail = lr.to_dict()
        running = (lr.running_t, lr.running)
    sep = None
    if separation and res.status == "ok":
        res2 = simulate(params, road=road, y0=y0 + cfg.separation_eps, z0=z0, h=h, t_end=t_end, method=method)
        if res2.status == "ok":
            d = np.hypot(np.asarray(res2.y) - res.y, np.asarray(res2.z) - res.z)
            sep = separation_stats(np.asarray(res.t), d, 0.01 * max(float(np.ptp(res.y)), 1e-12))
        else:
            sep = {"initial": cfg.separation_eps, "final": None, "max": None, "growth_rate_per_s": None,
                   "saturated_at_s": None}
    out = classify_series(
        res.t, res.y, res.z, float(params.omega), transient_s, lyapunov=lam, x=res.x, separation=sep,
        status=res.status, config=cfg,
    )
    out.lyapunov_detail = lam_detail
    if lam_detail is not None:
        out.settings["lyapunov_source"] = f"model ({lam_detail['method']})"
    out.lyapunov_running = running
    if keep_series:
        out.series = res
    out.settings.update(
        {"y0": y0, "z0": z0, "h": h, "t_end": t_end, "method": method, "road": "sine" if road is None else
         type(road).__name__, "params": _params_dict(params)}
    )
    if res.status != "ok":
        out.notes.append(str(getattr(res, "message", "")))
    return out


def _params_dict(params: Any) -> dict[str, float]:
    names = ("m", "k1", "k2", "c1", "c2", "A0", "omega", "K1", "K2", "q1", "q2")
    return {n: float(getattr(params, n)) for n in names if hasattr(params, n)}
