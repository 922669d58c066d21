"""One sensor rate for every command (issue #12): the DBC is the single source of truth.

Without ``--sensor-rate`` and without ``[contract] sensor_rate_hz``, ``mrhil hil``, ``plant`` and
``control`` all run at 1000 / the DBC's SENSOR ``GenMsgCycleTime`` (ms) - the packaged DBC's, or
the one a ``--config`` names (here a copy with a 5 ms cycle, so the rate is not a constant the code
could carry). The flag wins over the file, the file over the DBC; a DBC without a cycle time and a
rate the plant cannot make are errors (exit 2) naming the value.
"""

from __future__ import annotations

import io
import json
import re
import uuid
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest

from bridge.cli import main
from bridge.contract import load_contract
from rig.summary import read_plant_series

PACKAGED = load_contract()
DBC_RATE_HZ = 1000.0 / PACKAGED.message("SENSOR", 0).cycle_time_ms
SLOW_CYCLE_MS = 5  # the copy's SENSOR cycle: 200 Hz


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def _dbc_with_sensor_cycle(folder: Path, cycle_ms: int) -> Path:
    """A copy of the packaged DBC whose SENSOR messages (0x110..0x113) have ``cycle_ms``."""
    text = Path(PACKAGED.source).read_text(encoding="utf-8")
    for frame_id in range(0x110, 0x114):
        old = f'BA_ "GenMsgCycleTime" BO_ {frame_id} 1;'
        assert old in text, old
        text = text.replace(old, f'BA_ "GenMsgCycleTime" BO_ {frame_id} {cycle_ms};')
    path = folder / f"cycle{cycle_ms}.dbc"
    path.write_text(text, encoding="utf-8")
    assert load_contract(dbc_path=str(path)).message("SENSOR", 0).cycle_time_ms == cycle_ms
    return path


def _car(folder: Path, dbc: Path, extra: str = "") -> Path:
    f = folder / "car.toml"
    f.write_text(f'[bus]\ninterface = "virtual"\nchannel = "rate-{uuid.uuid4().hex}"\n'
                 f'[contract]\ndbc = "{dbc.name}"\n{extra}', encoding="utf-8")
    return f


def _hil(tmp_path: Path, *argv: str) -> dict:
    mcap = tmp_path / f"hil-{uuid.uuid4().hex[:6]}.mcap"
    rc, out, err = _run(["hil", "--before", "0", "--duration", "0.5", "--transient", "0.1", "--record",
                         str(mcap), "--rerun", "none", "--json", "--quiet", *argv])
    assert rc == 0, err
    s = json.loads(out)
    s["frames"] = read_plant_series(mcap, 0.001).t_s.size
    return s


def test_hil_without_config_runs_at_the_dbc_rate(tmp_path: Path) -> None:
    s = _hil(tmp_path, "--bus", f"virtual:{uuid.uuid4().hex}")
    assert s["sensor_rate_hz"] == DBC_RATE_HZ
    assert s["frames"] == round(0.5 * DBC_RATE_HZ)  # every period recorded, at the DBC's rate
    s = _hil(tmp_path, "--bus", f"virtual:{uuid.uuid4().hex}", "--sensor-rate", "100")  # the flag wins
    assert s["sensor_rate_hz"] == 100.0 and s["frames"] == 50


def _option_help(page: str, option: str) -> str:
    """The help block of ``option`` on an argparse ``--help`` page, its lines joined."""
    lines = page.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(f"  {option} "))
    block = [lines[start]]
    for ln in lines[start + 1:]:
        if re.match(r"\s*-", ln) or not ln.startswith(" "):
            break
        block.append(ln)
    return " ".join(" ".join(block).split())


def test_help_shows_the_dbc_rate_for_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    for cmd in ("hil", "plant", "control"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        block = _option_help(capsys.readouterr().out, "--sensor-rate")
        assert "GenMsgCycleTime" in block and f"{DBC_RATE_HZ:g} Hz" in block, (cmd, block)
        assert not re.search(r"\b100\b", block), (cmd, block)  # no bench default of its own


def test_a_configs_dbc_sets_the_rate_of_hil_plant_and_control(tmp_path: Path) -> None:
    dbc = _dbc_with_sensor_cycle(tmp_path, SLOW_CYCLE_MS)
    car = _car(tmp_path, dbc)
    rate = 1000.0 / SLOW_CYCLE_MS
    s = _hil(tmp_path, "--config", str(car))
    assert s["sensor_rate_hz"] == rate and s["frames"] == round(0.5 * rate)
    s = _hil(tmp_path, "--config", str(car), "--sensor-rate", "100")  # the flag wins over the DBC
    assert s["sensor_rate_hz"] == 100.0
    rc, out, err = _run(["plant", "--config", str(car), "--duration", "0.2", "--json"])
    assert rc == 0, err
    assert json.loads(out)["periods"] == round(0.2 * rate)
    mcap = tmp_path / "ctl.mcap"
    rc, _, err = _run(["control", "--config", str(car), "--duration", "0.1", "--record", str(mcap)])
    assert rc == 0, err
    from bridge.mcap_log import LogReader

    with LogReader(mcap) as log:
        controller = json.loads(log.run_metadata()["controller"])
    assert controller["sensor_rate_hz"] == rate
    rc, out, _ = _run(["config", "check", str(car), "--json"])
    assert rc == 0 and json.loads(out)["effective"]["sensor_rate_hz"] == rate


def test_the_files_rate_wins_over_the_dbc(tmp_path: Path) -> None:
    dbc = _dbc_with_sensor_cycle(tmp_path, SLOW_CYCLE_MS)
    car = _car(tmp_path, dbc, "sensor_rate_hz = 250.0\n")
    assert _hil(tmp_path, "--config", str(car))["sensor_rate_hz"] == 250.0


def test_a_dbc_without_a_sensor_cycle_is_an_error_naming_the_key(tmp_path: Path) -> None:
    car = _car(tmp_path, _dbc_with_sensor_cycle(tmp_path, 0))
    for cmd in (["hil", "--duration", "0.1", "--record", str(tmp_path / "x.mcap")],
                ["plant", "--duration", "0.1"], ["control", "--duration", "0.1"]):
        rc, _, err = _run([*cmd, "--config", str(car)])
        assert rc == 2, (cmd, err)
        assert "GenMsgCycleTime" in err and "sensor_rate_hz" in err, (cmd, err)
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize("cmd", [["hil", "--before", "0", "--duration", "0.1"],
                                 ["plant", "--duration", "0.1"]])
def test_a_rate_the_plant_cannot_make_names_the_value(tmp_path: Path, cmd: list[str]) -> None:
    # 333.33 Hz from a 3 ms cycle: the plant's internal rate 500 Hz (h = 2 ms) is no integer multiple
    car = _car(tmp_path, _dbc_with_sensor_cycle(tmp_path, 3), "[plant]\nh = 0.002\n")
    rc, _, err = _run([*cmd, "--config", str(car), "--record", str(tmp_path / "x.mcap")])
    assert rc == 2 and "333.333" in err and "plant.h" in err, err
    assert not (tmp_path / "x.mcap").exists()
