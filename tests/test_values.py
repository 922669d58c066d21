"""Values that cannot be used (issue #11): through the CLI, each is a usage error (exit 2) naming the
key, before anything is opened, sent or written; settings that switch a safety function off need
``allow_unsafe`` and are announced at start."""

from __future__ import annotations

import hashlib
import uuid
from pathlib import Path

import pytest

from bridge.cli import main


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    rc = main(argv)
    return rc, capsys.readouterr().err


def _bus() -> str:
    return f"virtual:v-{uuid.uuid4().hex}"


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def existing(tmp_path: Path) -> Path:
    """An existing output file that a refused run must leave as it is."""
    p = tmp_path / "old.mcap"
    p.write_bytes(b"a complete recording from yesterday")
    return p


@pytest.mark.parametrize(("argv", "names"), [
    (["hil", "--h", "0"], ("--h", "plant.h")),
    (["hil", "--K2", "1e300"], ("--K2", "controller.K2")),
    (["hil", "--K2", "nan"], ("--K2", "NaN")),
    (["hil", "--omega", "inf"], ("--omega",)),
    (["hil", "--noise-m", "-1"], ("--noise-m", "plant.noise_m")),
    (["hil", "--delay-samples", "10000000"], ("--delay-samples",)),
    (["plant", "--h", "0", "--duration", "1"], ("--h", "plant.h")),
    (["plant", "--seed", "-3", "--duration", "1"], ("--seed", "plant.seed")),
])
def test_bad_hil_and_plant_values_exit_2_before_anything_is_written(
        argv: list[str], names: tuple[str, ...], tmp_path: Path, existing: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "new"
    for record in (out_dir / "run.mcap", existing):
        rc, err = _run([*argv, "--bus", _bus(), "--record", str(record)], capsys)
        assert rc == 2, err
        for name in names:
            assert name in err
        assert "allowed" in err or "NaN" in err
    assert not out_dir.exists()
    assert existing.read_bytes() == b"a complete recording from yesterday"


@pytest.mark.parametrize(("argv", "names"), [
    (["--sensor-rate", "1e-300"], ("--sensor-rate", "sensor_rate_hz")),
    (["--K1", "inf"], ("--K1", "controller.K1")),
    (["--status-period", "0"], ("--status-period",)),
    (["--estimator-window", "100000000000"], ("--estimator-window",)),
    (["--corner", "7"], ("--corner", "corners.active")),
    (["--sched-fifo", "500"], ("--sched-fifo", "rt.sched_fifo_priority")),
])
def test_bad_control_values_exit_2_before_anything_is_written(
        argv: list[str], names: tuple[str, ...], existing: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = _digest(existing)
    rc, err = _run(["control", "--bus", _bus(), "--duration", "0.1", "--record", str(existing), *argv],
                   capsys)
    assert rc == 2, err
    for name in names:
        assert name in err
    assert _digest(existing) == before


def test_simulate_that_would_not_fit_in_memory_is_refused_with_the_estimate(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sim.npz"
    rc, err = _run(["simulate", "--t-end", "1e12", "--h", "1e-9", "--out", str(out)], capsys)
    assert rc == 2, err
    assert "--t-end" in err and "--h" in err and "memory" in err and "available" in err and "refused" in err
    assert "PiB" in err or "TiB" in err  # the estimate, in its unit
    assert not out.exists()


def test_unknown_bus_option_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(["control", "--bus", f"{_bus()},frobnicate=3", "--duration", "0.1"], capsys)
    assert rc == 2 and "frobnicate" in err
    f = tmp_path / "car.toml"
    f.write_text('[bus]\ninterface = "virtual"\n[bus.options]\nfrobnicate = 3\n')
    for cmd in (["control"], ["plant", "--duration", "0.1"], ["hil", "--duration", "0.1"],
                ["record", "--out", str(tmp_path / "rec.mcap"), "--duration", "0.1"]):
        rc, err = _run([*cmd, "--config", str(f)], capsys)
        assert rc == 2, (cmd, err)
        assert "frobnicate" in err and "bus.options" in err
    assert not (tmp_path / "rec.mcap").exists()


@pytest.mark.parametrize("text", ["latency_capacity = 100000000000", "latency_capacity = 1e11"])
def test_latency_capacity_1e11_is_a_usage_error(text: str, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "car.toml"
    f.write_text(f"[controller]\n{text}\n")
    rc, err = _run(["control", "--config", str(f), "--bus", _bus(), "--duration", "0.1"], capsys)
    assert rc == 2 and "controller.latency_capacity" in err
    flat = tmp_path / "flat.toml"  # the older flat controller file: the same check
    flat.write_text(f"{text}\n")
    rc, err = _run(["control", "--config", str(flat), "--bus", _bus(), "--duration", "0.1"], capsys)
    assert rc == 2 and "latency_capacity" in err


UNSAFE = [
    ("timeout_periods", "inf", "--timeout-periods"),
    ("fail_safe_after", "1000000000", "--fail-safe-after"),
    ("stroke_m", "inf", "--stroke"),
    ("max_step_m", "inf", "--max-step"),
    ("max_velocity_mps", "inf", None),
    ("max_accel_mps2", "inf", None),
    ("max_velocity_mismatch_mps", "inf", None),
    ("contest_after", "1000000000", None),
]


@pytest.mark.parametrize(("key", "value", "flag"), UNSAFE)
def test_switching_safety_off_needs_allow_unsafe_and_warns_at_start(
        key: str, value: str, flag: str | None, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "car.toml"
    f.write_text(f"[controller]\n{key} = {value}\n")
    rc, err = _run(["control", "--config", str(f), "--bus", _bus(), "--duration", "0.1"], capsys)
    assert rc == 2 and f"controller.{key}" in err and "allow_unsafe" in err
    f.write_text(f"allow_unsafe = true\n[controller]\n{key} = {value}\n")
    rc, err = _run(["control", "--config", str(f), "--bus", _bus(), "--duration", "0.1"], capsys)
    assert rc == 0, err
    assert "WARNING: UNSAFE" in err and f"controller.{key}" in err
    if flag is not None:
        rc, err = _run(["control", flag, value, "--bus", _bus(), "--duration", "0.1"], capsys)
        assert rc == 2 and flag in err and "allow_unsafe" in err
        argv = ["control", flag, value, "--allow-unsafe", "--bus", _bus(), "--duration", "0.1"]
        rc, err = _run(argv, capsys)
        assert rc == 0 and "WARNING: UNSAFE" in err and flag in err


def test_replay_what_if_values_are_checked_too(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "none.mcap"
    log.write_bytes(b"")
    rc, err = _run(["replay", str(log), "--controller", "--K2", "1e300"], capsys)
    assert rc == 2 and "--K2" in err and "controller.K2" in err
