"""SIGHUP reloads the gains of a running ``mrhil control`` from its ``--config`` without stopping the
loop; the change is logged (JSON lines) and recorded in the MCAP (a controller event and a JSON
record on /events); an invalid file keeps the old gains and is logged as an error."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import pytest

from bridge.contract import load_contract
from bridge.mcap_log import LogReader
from bridge.vocab import ControllerEventKind
from controller.config import ControllerConfig
from controller.corners import GainReloader, GainUpdate, apply_gains, corner_configs
from controller.errors import ConfigError
from controller.loop import ControlLoop

CONTRACT = load_contract()


def _vehicle_file(path: Path, fl_k2: float, fr_k2: float | str) -> None:
    path.write_text(
        '[corners]\nactive = ["FL", "FR"]\n\n[contract]\nsensor_rate_hz = 100.0\n\n'
        "[controller]\nK1 = 0.0\nK2 = 2.0\n\n"
        f"[corners.FL]\nK2 = {fl_k2}\n\n[corners.FR]\nK2 = {fr_k2}\n"
    )


def _lines(text: str) -> list[dict[str, Any]]:
    out = [json.loads(line) for line in text.splitlines() if line.strip()]
    for obj in out:
        assert set(obj) == {"ts", "level", "source", "event", "fields"}, obj
    return out


@pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="POSIX signal")
def test_sighup_reloads_gains_without_stopping_the_loop(tmp_path: Path) -> None:
    cfg = tmp_path / "vehicle.toml"
    _vehicle_file(cfg, 2.0, 1.0)
    mcap = tmp_path / "control.mcap"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bridge",
            "control",
            "--config",
            str(cfg),
            "--bus",
            f"virtual:hup-{uuid.uuid4().hex[:8]}",
            "--duration",
            "6",
            "--record",
            str(mcap),
            "--log-format",
            "json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_live(proc)
        _vehicle_file(cfg, 3.0, 0.5)
        proc.send_signal(signal.SIGHUP)
        time.sleep(1.0)
        _vehicle_file(cfg, 4.0, "nan")  # invalid: NaN is refused, the old gains stay
        proc.send_signal(signal.SIGHUP)
        time.sleep(1.0)
        cfg.write_text("this is [not toml")
        proc.send_signal(signal.SIGHUP)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    lines = _lines(out)
    gains = [ln["fields"] for ln in lines if ln["event"] == "gains"]
    assert {(g["corner"], g["K2"], g["previous"]["K2"]) for g in gains} == {
        ("FL", 3.0, 2.0),
        ("FR", 0.5, 1.0),
    }
    failed = [ln for ln in lines if ln["event"] == "reload_failed"]
    assert len(failed) == 2 and all(ln["level"] == "error" for ln in failed)
    assert "K2" in failed[0]["fields"]["error"] and "TOML" in failed[1]["fields"]["error"]
    metrics = lines[-1]
    assert metrics["event"] == "metrics"
    corners = metrics["fields"]["corners"]
    assert (corners["FL"]["K2"], corners["FR"]["K2"]) == (3.0, 0.5)  # the valid reload, not the bad ones
    assert metrics["fields"]["gains_reloaded"] == 2
    # recorded: a typed controller event per corner, and the JSON record of the change
    with LogReader(mcap) as reader:
        notes = [e for e in reader.controller_events() if e.kind is ControllerEventKind.NOTE]
        records = [
            json.loads(m.message.message)
            for m in reader.messages(topics=["/events"])
            if m.message.name == "controller.config"
        ]
        errors = [
            m.message.message
            for m in reader.messages(topics=["/events"])
            if "gains not reloaded" in m.message.message
        ]
    assert len(notes) == 2 and all("gains" in e.text for e in notes)
    assert {(r["name"], r["K2"], r["previous"]["K2"]) for r in records} == {
        ("FL", 3.0, 2.0),
        ("FR", 0.5, 1.0),
    }
    assert len(errors) == 2


def _wait_live(proc: subprocess.Popen[str], timeout_s: float = 60.0) -> None:
    """Read stdout until the loop's ``live`` line (the loop runs; SIGHUP is handled from then on)."""
    assert proc.stdout is not None
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        line = proc.stdout.readline()
        if not line:
            break
        if json.loads(line)["event"] == "live":
            return
    raise AssertionError("the controller never went live")


def test_apply_gains_refuses_a_bad_gain_and_keeps_the_law() -> None:
    from controller.core import Controller

    ctl = Controller(ControllerConfig(K2=2.0), CONTRACT)
    law = ctl.law
    with pytest.raises(ConfigError):
        GainUpdate({0: (0.0, float("inf"))}, "test")
    assert apply_gains(ctl, CONTRACT, 0.5, 1.5) == (0.0, 2.0)
    assert ctl.law is not law and (ctl.config.K1, ctl.config.K2) == (0.5, 1.5)
    assert ctl.law.compute(0.1, 0.2, 0.0, 0.0).u2 == pytest.approx(1.5 * 0.2)


def test_reloader_hands_valid_updates_over_and_reports_failures() -> None:
    got: list[GainUpdate] = []
    errors: list[str] = []
    results: list[GainUpdate | Exception] = [
        GainUpdate({1: (0.0, 1.0)}, "a"),
        ConfigError("K2 bad"),
        GainUpdate({1: (0.0, 3.0)}, "b"),
    ]

    def load() -> GainUpdate:
        r = results.pop(0)
        if isinstance(r, Exception):
            raise r
        return r

    rel = GainReloader(load, got.append, on_error=errors.append).start()
    try:
        for _ in range(3):
            rel.trigger()
            t_end = time.monotonic() + 5.0
            n = len(got) + len(errors)
            while len(got) + len(errors) == n and time.monotonic() < t_end:
                time.sleep(0.01)
    finally:
        rel.close()
    assert [u.source for u in got] == ["a", "b"]
    assert len(errors) == 1 and "K2 bad" in errors[0] and "old ones stay" in errors[0]
    assert (rel.reloads, rel.failures) == (2, 1)


def test_loop_applies_a_requested_update_between_frames_and_refuses_an_unserved_corner() -> None:
    from bridge.bus import open_bus

    bus = open_bus(f"virtual:gains-{uuid.uuid4().hex[:8]}", contract=CONTRACT, kinds=("SENSOR",))
    loop = ControlLoop(corner_configs(ControllerConfig(K2=2.0), (0, 3)), CONTRACT, bus)
    loop.request_gains(GainUpdate({3: (0.0, 0.25), 1: (0.0, 9.0)}, "test"))
    try:
        m = loop.run(duration_s=0.2)
    finally:
        bus.shutdown()
    assert (m.corners["FL"]["K2"], m.corners["RR"]["K2"]) == (2.0, 0.25)
    assert m.gains_reloaded == 1
