"""``simulate`` and its result I/O, and the ``mrhil simulate`` command."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from bridge.cli import main
from plant_sim.model import (
    BumpRoad,
    ModelInitializationError,
    ResultIOError,
    SimulationResult,
    SuspensionParams,
    simulate,
)


def test_simulate_returns_consistent_arrays() -> None:
    p = SuspensionParams(q1=0.98, q2=0.95)
    res = simulate(p, None, 0.01, 0.0, h=0.01, t_end=5.0, method="fft")
    assert res.status == "ok" and res.n_done == res.n_requested == 500
    assert res.t.shape == res.y.shape == res.z.shape == res.x.shape == res.f.shape == (501,)
    np.testing.assert_allclose(res.f, 0.05 * np.sin(8.0 * res.t), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(res.x, res.y + res.f)
    assert res.y[0] == 0.01 and res.z[0] == 0.0
    assert res.method == "fft" and res.tol is None and res.wall_time_s > 0
    direct = simulate(p, None, 0.01, 0.0, h=0.01, t_end=5.0, method="direct")
    np.testing.assert_allclose(res.y, direct.y, rtol=0, atol=1e-13)


def test_simulate_with_a_table_road_matches_the_analytic_sine() -> None:
    """The tabulated road path (mode 1) gives the same trajectory as the analytic sine (mode 0)."""

    class TabulatedSine:
        def f(self, t):
            return 0.05 * np.sin(8.0 * np.asarray(t))

        def df(self, t):
            return 0.4 * np.cos(8.0 * np.asarray(t))

        def d2f(self, t):
            return -3.2 * np.sin(8.0 * np.asarray(t))

        def describe(self) -> str:
            return "tabulated sine"

    p = SuspensionParams(q1=0.9, q2=0.9)
    a = simulate(p, None, h=0.01, t_end=10.0)
    b = simulate(p, TabulatedSine(), h=0.01, t_end=10.0)
    np.testing.assert_allclose(b.y, a.y, rtol=0, atol=1e-12)
    assert b.road == "tabulated sine"


def test_simulate_rejects_bad_values() -> None:
    with pytest.raises(ModelInitializationError, match="h="):
        simulate(h=0.0, t_end=1.0)
    with pytest.raises(ModelInitializationError, match="t_end"):
        simulate(h=0.1, t_end=0.01)
    with pytest.raises(ModelInitializationError, match="y0"):
        simulate(y0=float("nan"), t_end=1.0)


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_result_round_trips(tmp_path: Path, suffix: str) -> None:
    res = simulate(SuspensionParams(q1=0.8, q2=0.9), BumpRoad(), h=0.01, t_end=3.0)
    path = tmp_path / f"run{suffix}"
    res.save(path)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp file left behind
    back = SimulationResult.load(path)
    for name in ("t", "y", "z", "x", "f"):
        np.testing.assert_array_equal(getattr(back, name), getattr(res, name))
    assert back.params == res.params and back.road == res.road and back.status == res.status
    assert back.method == res.method and back.h == res.h and back.n_requested == res.n_requested


def test_save_errors_leave_no_partial_file(tmp_path: Path) -> None:
    res = simulate(h=0.01, t_end=0.1)
    with pytest.raises(ResultIOError, match=r"\.npz or \.csv"):
        res.save(tmp_path / "run.txt")
    with pytest.raises(ResultIOError, match="cannot"):
        res.save(tmp_path / "missing-dir" / "run.npz")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ResultIOError, match="not an mrhil simulation"):
        (tmp_path / "x.csv").write_text("t,y\n1,2\n")
        SimulationResult.load(tmp_path / "x.csv")


def test_cli_runs_and_saves(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sim.npz"
    rc = main(["simulate", "--q", "0.98", "--q2", "0.9", "--t-end", "20", "--h", "0.01", "--k1", "15000",
               "--road", "iso8608:C,speed=5,seed=2", "--out", str(out)])  # fmt: skip
    line = capsys.readouterr().out.strip()
    assert rc == 0, line
    assert line.startswith("simulate: ok") and "q1=0.98 q2=0.9" in line and "steps=2000" in line
    res = SimulationResult.load(out)
    assert (res.params.q1, res.params.q2, res.params.k1) == (0.98, 0.9, 15000.0)
    assert res.road.startswith("iso8608(class=C, speed=5 m/s, seed=2")


def test_cli_divergence_saves_partial_result(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "blowup.csv"
    rc = main(["simulate", "--A0", "0.5", "--t-end", "30", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 1
    assert "DIVERGED" in text and "t=" in text and "saved" in text
    res = SimulationResult.load(out)
    assert res.status == "diverged" and 0 < res.t[-1] < 30.0
    assert np.all(np.isfinite(res.y))


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--q", "1.5"], "q1=1.5"),
        (["--m", "-3"], "m=-3.0"),
        (["--h", "0"], "--h"),
        (["--t-end", "nan"], "--t-end"),
        (["--road", "bump:0.1"], "bump:HEIGHT,LENGTH"),
        (["--road", "csv:/no/such/file.csv"], "cannot read"),
        (["--out", "x.txt"], "x.txt"),
        (["--corrector-iterations", "0"], "--corrector-iterations"),
    ],
)
def test_cli_bad_values_exit_2_naming_the_value(argv: list[str], needle: str,
                                                capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    rc = main(["simulate", "--t-end", "1", *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err


def test_cli_help_is_light() -> None:
    import subprocess
    import sys

    env = dict(os.environ)
    code = "import sys; import bridge.cli; import plant_sim.cli.simulate; print('numba' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert done.stdout.strip() == "False"
