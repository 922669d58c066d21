"""``mrhil config example`` / ``check``, the committed examples/vehicle.toml, a short HIL run from it,
and "nothing hidden": python-can's rc files and CAN_* environment never reach the bus unless the
configuration says so, and the effective bus settings are in the MCAP metadata."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from pathlib import Path

import can
import pytest

from bridge.cli import main
from bridge.cli.config import render_example
from bridge.settings import load_settings, schema

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "vehicle.toml"


def _meta(path: Path) -> dict[str, object]:
    """The run metadata of an MCAP, JSON values decoded (the Recorder stores them as strict JSON)."""
    from bridge.mcap_log import LogReader

    with LogReader(path) as log:
        raw = log.run_metadata()
    out: dict[str, object] = {}
    for k, v in raw.items():
        try:
            out[k] = json.loads(v, parse_constant=_no_constants)
        except ValueError:
            out[k] = v
    return out


def _no_constants(name: str) -> float:
    raise ValueError(f"not strict JSON: {name}")


def test_committed_example_equals_the_printed_one(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "example"]) == 0
    printed = capsys.readouterr().out
    assert printed == render_example()
    assert EXAMPLE.read_text(encoding="utf-8") == printed, \
        "regenerate it: mrhil config example > examples/vehicle.toml"


def test_example_names_every_key_with_default_unit_and_range() -> None:
    text = EXAMPLE.read_text(encoding="utf-8")
    for sec in schema():
        assert f"[{sec.name}]" in text
        for f in sec.fields:
            assert f"# {f.key}: " in text, f"{sec.name}.{f.key} not documented"
            if f.unit:
                assert f.allowed() in text
    assert load_settings(EXAMPLE).warnings == ()  # every default is safe


def test_check_prints_the_effective_configuration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "car.toml"
    f.write_text('[bus]\ninterface = "socketcan"\nchannel = "can0"\nbitrate = 500000\n'
                 '[contract]\nsensor_rate_hz = 100.0\n[controller]\nK2 = 2.0\nrate_limit_a_per_s = inf\n')
    assert main(["config", "check", str(f), "--json"]) == 0
    out = json.loads(capsys.readouterr().out, parse_constant=_no_constants)
    assert out["bus"]["bitrate"] == 500000 and out["controller"]["K2"] == 2.0
    assert out["controller"]["rate_limit_a_per_s"] == "inf"
    assert out["effective"]["sensor_rate_hz"] == 100.0
    assert out["effective"]["bus"]["spec"] == "socketcan:can0,bitrate=500000"
    assert out["effective"]["corners"][0]["K2"] == 2.0
    assert main(["config", "check", str(f)]) == 0
    text = capsys.readouterr().out
    assert "valid" in text and "bitrate = 500000" in text and "K2 = 2.0" in text


def test_check_of_a_bad_file_exits_2_naming_the_key(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "car.toml"
    f.write_text("[controller]\nK2 = nan\n")
    assert main(["config", "check", str(f)]) == 2
    err = capsys.readouterr().err
    assert "controller.K2" in err and "NaN" in err and "allowed" in err


def test_the_example_runs_a_short_hil(tmp_path: Path) -> None:
    mcap = tmp_path / "hil.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "bridge", "hil", "--config", str(EXAMPLE),
         "--bus", f"virtual:{uuid.uuid4().hex}",
         "--duration", "2", "--before", "0", "--record", str(mcap), "--rerun", "none", "--json",
         "--no-progress"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["sensor_rate_hz"] == 1000.0  # the DBC's 1 ms SENSOR cycle, not the bench's 100 Hz
    assert "fail-safe currents I1 = 0 A" in proc.stderr and "soft" in proc.stderr
    bus = _meta(mcap)["bus_settings"]
    assert bus["interface"] == "virtual" and bus["use_rc_files"] is False and bus["bitrate"] is None  # type: ignore[index]


@pytest.fixture
def leaky_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A HOME with ~/.canrc (bitrate=250000) and CAN_* variables: what python-can would merge."""
    home = tmp_path / "home"
    home.mkdir()
    (home / ".canrc").write_text("[default]\ninterface = virtual\nbitrate = 250000\nfrobnicate = 9\n")
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("CAN_BITRATE", "250000")
    monkeypatch.setenv("CAN_CONFIG", '{"bitrate": 250000}')
    monkeypatch.chdir(home)
    return home


def _spy_bus(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, object]]:
    """Record the keyword arguments every VirtualBus is built with."""
    from can.interfaces.virtual import VirtualBus

    seen: list[dict[str, object]] = []
    real = VirtualBus.__init__

    def init(self: VirtualBus, channel: object = None, **kw: object) -> None:
        seen.append(dict(kw))
        real(self, channel, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(VirtualBus, "__init__", init)
    return seen


def test_rc_files_and_environment_are_not_consulted(leaky_home: Path, monkeypatch: pytest.MonkeyPatch,
                                                    tmp_path: Path) -> None:
    from bridge.bus import open_bus

    assert can.util.load_config().get("bitrate") == 250000  # python-can itself would take it
    seen = _spy_bus(monkeypatch)
    f = tmp_path / "car.toml"
    f.write_text(f'[bus]\ninterface = "virtual"\nchannel = "rc-{uuid.uuid4().hex}"\n')
    settings = load_settings(f)
    assert "250000" not in json.dumps(settings.bus.effective())
    with open_bus(settings.bus):
        pass
    with open_bus(f"virtual:rc-{uuid.uuid4().hex}"):
        pass
    assert seen and all("bitrate" not in kw and "frobnicate" not in kw for kw in seen)
    # only when the file says so
    f.write_text(f'[bus]\ninterface = "virtual"\nchannel = "rc-{uuid.uuid4().hex}"\nuse_rc_files = true\n')
    with open_bus(load_settings(f).bus):
        pass
    assert seen[-1].get("bitrate") == 250000


def test_control_records_the_effective_bus_settings(leaky_home: Path, tmp_path: Path) -> None:
    mcap = tmp_path / "ctl.mcap"
    f = tmp_path / "car.toml"
    f.write_text(f'[bus]\ninterface = "virtual"\nchannel = "m-{uuid.uuid4().hex}"\n'
                 '[record]\npath = "ctl.mcap"\n')
    assert main(["control", "--config", str(f), "--duration", "0.2"]) == 0
    meta = _meta(mcap)
    bus = meta["bus_settings"]
    assert bus["interface"] == "virtual" and bus["bitrate"] is None and bus["use_rc_files"] is False  # type: ignore[index]
    assert "250000" not in json.dumps(meta)
    assert meta["controller"]["sensor_rate_hz"] == 1000.0  # type: ignore[index]  # the DBC's, not 100 Hz


def test_help_shows_the_defaults_from_the_dbc(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["plant", "--help"])
    plant = " ".join(capsys.readouterr().out.split())  # argparse wraps the help
    assert "the config's corners.active, else 0" in plant and "1000" in plant
    with pytest.raises(SystemExit):
        main(["control", "--help"])
    control = " ".join(capsys.readouterr().out.split())
    assert "--allow-unsafe" in control and "--arm" in control and "--listen-only" in control
    assert "the config's [bus], else virtual:mrhil-hil" in control


# every command that opens a bus from --config opens it with the [bus] settings themselves (not
# their spec string), so use_rc_files reaches python-can the same way everywhere
RC_COMMANDS = {
    "control": ["control", "--duration", "0.1", "--record", "{out}"],
    "plant": ["plant", "--duration", "0.05", "--record", "{out}"],
    "hil": ["hil", "--before", "0", "--duration", "0.2", "--record", "{out}", "--rerun", "none", "--quiet"],
    "record": ["record", "--out", "{out}", "--duration", "0.1"],
    "doctor": ["doctor", "--listen-s", "0.1"],
}


@pytest.mark.parametrize("use_rc", [False, True], ids=["rc-off", "rc-on"])
@pytest.mark.parametrize("command", sorted(RC_COMMANDS))
def test_every_command_opens_the_configs_bus_with_its_settings(
        leaky_home: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path, command: str,
        use_rc: bool) -> None:
    seen = _spy_bus(monkeypatch)
    f = tmp_path / "car.toml"
    f.write_text(f'[bus]\ninterface = "virtual"\nchannel = "rc-{uuid.uuid4().hex}"\n'
                 f'use_rc_files = {"true" if use_rc else "false"}\n')
    out = tmp_path / f"{command}.mcap"
    name, *rest = (a.replace("{out}", str(out)) for a in RC_COMMANDS[command])
    rc = main([name, "--config", str(f), *rest])
    assert rc == (1 if command == "doctor" else 0)  # doctor: no SENSOR traffic, its rate check fails
    assert seen, f"mrhil {command} opened no bus"
    # ~/.canrc says bitrate = 250000: every bus the command opened got it, or none did
    assert [kw.get("bitrate") for kw in seen] == [250000 if use_rc else None] * len(seen), seen
    if command != "doctor":
        bus = _meta(out)["bus_settings"]
        assert bus["use_rc_files"] is use_rc  # type: ignore[index]


def test_bus_flag_replaces_the_configs_bus_table(leaky_home: Path, monkeypatch: pytest.MonkeyPatch,
                                                 tmp_path: Path) -> None:
    """``--bus SPEC`` is the whole bus: the file's [bus] (use_rc_files included) is not used."""
    seen = _spy_bus(monkeypatch)
    f = tmp_path / "car.toml"
    f.write_text(f'[bus]\ninterface = "virtual"\nchannel = "rc-{uuid.uuid4().hex}"\nuse_rc_files = true\n')
    spec = f"virtual:flag-{uuid.uuid4().hex}"
    mcap = tmp_path / "p.mcap"
    argv = ["plant", "--config", str(f), "--bus", spec, "--duration", "0.05", "--record", str(mcap)]
    assert main(argv) == 0
    assert seen and all("bitrate" not in kw for kw in seen)
    meta = _meta(mcap)
    assert meta["bus"] == spec and meta["bus_settings"]["use_rc_files"] is False  # type: ignore[index]
