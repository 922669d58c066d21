"""Rerun reads our logs: `rerun mcap check`, `rerun mcap convert`, `rerun rrd verify`, typed columns."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import can
import pytest

from bridge.contract import load_contract
from bridge.mcap_log import Recorder
from bridge.mcap_log import schemas as S
from bridge.vocab import ControllerEventKind


def _rerun() -> str:
    exe = Path(sys.executable).with_name("rerun")
    found = str(exe) if exe.exists() else shutil.which("rerun")
    assert found, "the rerun CLI (shipped with rerun-sdk) is not installed"
    return found


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([_rerun(), *args], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def log_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rerun") / "all.mcap"
    t0 = time.time_ns()
    with Recorder(path, load_contract(), metadata={"gains": {"K1": 1.0}}) as rec:
        for i in range(200):
            t = t0 + i * 1_000_000
            msg = can.Message(timestamp=t / 1e9, arbitration_id=0x110, is_extended_id=False, data=bytes(8))
            rec.frame(msg, "rx")
            rec.frame(msg, "tx")
            rec.sensor(
                t,
                SimpleNamespace(
                    corner=0,
                    counter=i,
                    displacement_m=1e-3 * i,
                    velocity_mps=0.1,
                    velocity_valid=True,
                    alive=i % 15,
                ),
            )
            rec.command(
                t,
                SimpleNamespace(
                    corner=0, counter_echo=i, current1_a=0.1, current2_a=0.2, mode="ACTIVE", alive=i % 15
                ),
            )
            rec.status(
                t, SimpleNamespace(kind="CTRL_STATUS", corner=0, state=2, faults=0, overruns=0, alive=i % 15)
            )
            rec.plant_state(
                t,
                step=i,
                y_m=0.01,
                z_mps=0.1,
                x_m=0.02,
                road_m=0.01,
                u1=0.0,
                u2=0.0,
                current1_a=0.1,
                current2_a=0.2,
                fail_safe=False,
            )
            rec.controller_state(
                t,
                counter=i,
                y_m=0.01,
                z_mps=0.1,
                z_source="sensor",
                u1=0.0,
                u2=0.0,
                current1_raw_a=0.1,
                current2_raw_a=0.2,
                current1_a=0.1,
                current2_a=0.2,
                clipped=False,
                mode="ACTIVE",
                state="ACTIVE",
                faults=0,
                latency_ns=50_000,
            )
            if i % 50 == 0:
                rec.event(t, "info", "test", f"event {i}")
                rec.controller_event(t, ControllerEventKind.SUPERSEDED, i, f"superseded {i}")
    assert rec.written == 200 * 7 + 4 + 4
    return path


def test_rerun_mcap_check_passes(log_path: Path) -> None:
    out = _run("mcap", "check", str(log_path))
    assert out.returncode == 0, out.stdout + out.stderr
    for topic in S.TOPICS:
        assert re.search(rf"^ok\s+\d+\s+\d+\s+{re.escape(topic)}\s", out.stdout, re.M), out.stdout


def test_rerun_converts_with_typed_protobuf_columns(log_path: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "all.rrd"
    out = _run("mcap", "convert", str(log_path), "-o", str(rrd))
    assert out.returncode == 0, out.stderr
    verify = _run("rrd", "verify", str(rrd))
    assert verify.returncode == 0, verify.stdout + verify.stderr

    printed = _run("rrd", "print", "-vv", str(rrd))
    assert printed.returncode == 0, printed.stderr
    text = printed.stdout
    # every protobuf channel becomes a struct column with one typed field per protobuf field
    for cls in set(S.TOPICS.values()) - {S.Log}:
        name = cls.DESCRIPTOR.full_name
        match = re.search(
            rf"{re.escape(name)}:message[^\n]*\n[^\n]*\n[^\n]*type: List\(Struct\(([^\n]*)", text
        )
        assert match, f"no typed struct column for {name}"
        struct = match.group(1)
        for field in cls.DESCRIPTOR.fields:
            assert f'"{field.name}":' in struct, f"{name}.{field.name} missing in {struct}"
    assert re.search(r'mrhil\.PlantState:message.*"y_m": non-null Float64', text, re.S)
    assert re.search(r'mrhil\.ControllerState:message.*"latency_ns": non-null Int64', text, re.S)
    # foxglove.Log on /events is recognised as a Rerun TextLog
    assert "TextLog:text" in text and "TextLog:level" in text
    # the DBC attachment and the metadata record come through
    assert "/__mcap_attachments" in text and "/__mcap_metadata" in text
