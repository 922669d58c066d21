"""The HIL summary's figures recomputed from the recorded MCAP with numpy, independently of ``rig.summary``.

One short lockstep run on the embedded virtual bus (two segments of ``SEG_S`` simulated seconds at
50 Hz, ``TRANSIENT_S`` left out of the steady-state figures). The MCAP is read here with the
``mcap`` library's own protobuf reader (not ``bridge.mcap_log`` or ``rig.summary``), and each figure
is rebuilt from its definition:

- segment ``i`` holds the plant states of its periods, ``t = step * h`` in ``(i*SEG_S, (i+1)*SEG_S]``;
  its steady part is ``t > t_start + TRANSIENT_S``;
- rms ``sqrt(mean(v^2))`` and peak ``max|v|`` of ``x`` and ``y`` (m) and rms of ``u1``, ``u2`` over the
  steady part; ``fail_safe_fraction`` the mean of the flag;
- latency: the last segment's controller states (those answering its sensor samples, by counter)
  with ``latency_ns >= 0`` (a latency sample); p50/p99 by ``np.percentile``, max and mean;
- the motion class: ``plant_sim.analysis.classify.classify_series`` on the whole segment, its start as
  time origin, the same transient (no model exponent: the plant runs the default parameters, so
  the summary supplies none either).

A wrong formula in the summary (e.g. ``y_rms`` without the square root) fails the comparison.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from controller.config import ControllerConfig
from plant_sim.analysis.classify import classify_series
from plant_sim.node import PlantConfig
from rig.config import HilConfig
from rig.run import run_hil

# per segment, simulated s: the summary classifies a segment holding >= 20 forcing periods (2π/ω =
# 0.785 s) after its transient (rig.summary.MIN_PERIODS), so 1 s + 20 * 0.785 s < 17 s
SEG_S, TRANSIENT_S = 17.0, 1.0
H, DIVISOR = 0.001, 20  # plant step (s) and steps per sensor period: 50 Hz
OMEGA = 8.0  # the default road's rad/s (SuspensionParams())
REL = 1e-9


def _read(path: Path, topic: str) -> list[tuple[int, Any]]:
    """``(log_time_ns, decoded protobuf)`` of ``topic`` in log-time order (mcap's own reader)."""
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [(m.log_time, proto) for _, _, m, proto in reader.iter_decoded_messages(topics=[topic])]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    mcap = tmp_path_factory.mktemp("recompute") / "run.mcap"
    cfg = HilConfig(plant=PlantConfig(h=H, sensor_divisor=DIVISOR),
                    controller=ControllerConfig(K1=0.0, K2=2.0), bus=f"virtual:{uuid.uuid4().hex}",
                    mode="lockstep", before_s=SEG_S, duration_s=SEG_S, transient_s=TRANSIENT_S,
                    record=str(mcap), rerun="none")
    summary = run_hil(cfg)
    plant = _read(mcap, "/plant/state")
    arr = np.array([(p.step * H, p.y_m, p.z_mps, p.x_m, p.u1, p.u2, float(p.fail_safe)) for _, p in plant])
    series = arr[np.argsort(arr[:, 0], kind="stable")]
    return {"summary": summary, "mcap": mcap, "plant": plant, "series": series}


def _segment(series: np.ndarray, i: int, steady: bool) -> np.ndarray:
    t0, t1 = i * SEG_S, (i + 1) * SEG_S
    lo = t0 + (TRANSIENT_S if steady else 0.0)
    t = series[:, 0]
    eps = 1e-9
    return series[(t > lo + eps) & (t <= t1 + eps)]


def test_the_run_recorded_every_period_and_dropped_nothing(run: dict[str, Any]) -> None:
    s = run["summary"]
    assert s["recorder"]["dropped"] == 0
    n = round(2 * SEG_S / (H * DIVISOR))
    assert run["series"].shape[0] == n
    steps = np.sort([p.step for _, p in run["plant"]])
    assert np.array_equal(steps, np.arange(1, n + 1) * DIVISOR)  # one state per period, none twice
    assert [seg["name"] for seg in s["segments"]] == ["before", "after"]
    for i, seg in enumerate(s["segments"]):
        assert seg["t_start_s"] == pytest.approx(i * SEG_S, abs=1e-12)
        assert seg["t_stop_s"] == pytest.approx((i + 1) * SEG_S, abs=1e-12)


@pytest.mark.parametrize("i", [0, 1])
def test_rms_and_peak_figures_equal_numpy_on_the_recorded_series(run: dict[str, Any], i: int) -> None:
    seg = _segment(run["series"], i, steady=True)
    st = run["summary"]["segments"][i]["stats"]
    _, y, _, x, u1, u2, fs = seg.T
    assert st["n"] == seg.shape[0] == round((SEG_S - TRANSIENT_S) / (H * DIVISOR))
    assert st["t_start_s"] == pytest.approx(seg[0, 0], rel=REL)
    assert st["t_stop_s"] == pytest.approx(seg[-1, 0], rel=REL)
    expected = {
        "x_rms_m": np.sqrt(np.mean(np.square(x))), "x_peak_m": np.max(np.abs(x)),
        "y_rms_m": np.sqrt(np.mean(np.square(y))), "y_peak_m": np.max(np.abs(y)),
        "u1_rms": np.sqrt(np.mean(np.square(u1))), "u2_rms": np.sqrt(np.mean(np.square(u2))),
        "fail_safe_fraction": np.mean(fs),
    }
    for key, want in expected.items():
        assert st[key] == pytest.approx(float(want), rel=REL, abs=1e-300), key
    # the figures are not degenerate: motion in both segments, feedback only in the second
    assert expected["y_rms_m"] > 1e-4 and expected["x_rms_m"] > 1e-4
    assert (expected["u2_rms"] > 1e-6) == (i == 1)


def test_latency_percentiles_equal_numpy_on_the_recorded_latencies(run: dict[str, Any]) -> None:
    # the last segment's controller answered sensor samples k = n .. 2n - 1 (the counter is k: the
    # DBC's 16-bit counter does not wrap in this run)
    n = round(SEG_S / (H * DIVISOR))
    lat = np.array([c.latency_ns for _, c in _read(run["mcap"], "/controller/state")
                    if n <= c.counter < 2 * n and c.latency_ns >= 0], dtype=np.int64)
    got = run["summary"]["latency"]
    assert got["samples"] == lat.size > 0
    p50, p99 = np.percentile(lat, [50.0, 99.0])
    assert got["p50_us"] == pytest.approx(p50 / 1e3, rel=REL)
    assert got["p99_us"] == pytest.approx(p99 / 1e3, rel=REL)
    assert got["max_us"] == pytest.approx(lat.max() / 1e3, rel=REL)
    assert got["mean_us"] == pytest.approx(lat.mean() / 1e3, rel=REL)


@pytest.mark.parametrize("i", [0, 1])
def test_motion_class_equals_classify_series_on_the_recorded_segment(run: dict[str, Any], i: int) -> None:
    seg = _segment(run["series"], i, steady=False)
    t, y, z = seg[:, 0], seg[:, 1], seg[:, 2]
    want = classify_series(t - t[0], y, z, OMEGA, TRANSIENT_S)
    entry = run["summary"]["segments"][i]
    assert entry["classification"]["class"] == want.cls
    assert want.cls is not None and want.n_section >= 20
    assert run["summary"][entry["name"]] == want.cls  # "before" / "after" at the top level
