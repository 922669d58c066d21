"""The short CI versions of the soak benchmarks (benchmarks/soak_lockstep.py, benchmarks/soak_realtime.py).

Each runs the benchmark script with ``--short --json`` as a child process and checks that it
completes and reports flat figures within a generous bound (ratio < 3): per-step cost and RSS of
the lockstep soak, RSS and p50 latency (last window / first) of the realtime one. Not a
performance assertion on absolute speed: the long runs and their figures are in docs/safety.md.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
FLAT = 3.0


def _run(script: str, timeout_s: float) -> dict[str, Any]:
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--short", "--json"],
                          capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)
    assert proc.returncode == 0, f"{script} exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    return json.loads(proc.stdout)


@pytest.mark.slow
def test_short_lockstep_soak_is_flat() -> None:
    res = _run("soak_lockstep.py", 300)
    assert res["plant_steps"] == 100_000 and res["periods"] == 10_000
    assert len(res["windows"]) == 10 and res["commands"] == res["periods"]
    assert res["final_state"] == "ACTIVE" and not res["plant_rejects"]
    assert 0 < res["cost_ratio"] < FLAT, res["windows"]
    assert 0 < res["rss_ratio"] < FLAT, res["windows"]


@pytest.mark.slow
def test_short_realtime_soak_is_flat() -> None:
    res = _run("soak_realtime.py", 300)
    expected = res["duration_s"] * res["sensor_rate_hz"]
    assert res["samples"] >= 0.9 * expected, res
    assert len(res["windows"]) >= 3
    assert all(math.isfinite(res[k]) and res[k] > 0 for k in ("p50_us", "p99_us", "max_us"))
    assert res["p50_us"] <= res["p99_us"] <= res["max_us"]
    assert res["misses"] >= 0 and res["misses_per_min"] >= 0
    assert 0 < res["rss_ratio"] < FLAT, res
    assert 0 < res["p50_ratio"] < FLAT, res["windows"]
