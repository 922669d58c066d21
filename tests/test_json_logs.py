"""``--log-format json`` on control, plant and hil: strict JSON, one object per line on stdout
(ts, level, source, event, fields), and nothing else there; bridge.logfmt's formatter itself."""

from __future__ import annotations

import io
import json
import logging
import re
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import pytest

from bridge.logfmt import JsonLineFormatter, json_line, log_event, setup_logging

_TS = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{6}Z$")
_LEVELS = {"debug", "info", "warning", "error", "critical"}


def _strict(line: str) -> dict[str, Any]:
    def refuse(name: str) -> None:
        raise AssertionError(f"non-strict JSON constant {name} in {line!r}")

    obj = json.loads(line, parse_constant=refuse)
    assert isinstance(obj, dict) and set(obj) == {"ts", "level", "source", "event", "fields"}, obj
    assert _TS.match(obj["ts"]), obj["ts"]
    assert obj["level"] in _LEVELS and isinstance(obj["fields"], dict)
    assert isinstance(obj["source"], str) and isinstance(obj["event"], str) and obj["event"]
    return obj


def _run(*argv: str) -> list[dict[str, Any]]:
    proc = subprocess.run(
        [sys.executable, "-m", "bridge", *argv, "--log-format", "json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines, proc.stderr
    return [_strict(line) for line in lines]


def test_control_writes_json_lines(tmp_path: Path) -> None:
    objs = _run(
        "control", "--bus", f"virtual:jl-{uuid.uuid4().hex[:8]}", "--corners", "FL,RR", "--duration", "0.3"
    )
    events = [o["event"] for o in objs]
    assert events[0] == "live" and events[-1] == "metrics" and "stopped" in events
    assert objs[0]["fields"]["corners"] == "FL,RR"
    assert set(objs[-1]["fields"]["corners"]) == {"FL", "RR"}
    assert objs[-1]["fields"]["latency_p50_us"] is None  # no sample: NaN written as null, strictly


def test_plant_writes_json_lines() -> None:
    objs = _run(
        "plant",
        "--bus",
        f"virtual:jl-{uuid.uuid4().hex[:8]}",
        "--mode",
        "realtime",
        "--duration",
        "0.05",
        "--corners",
        "FL,FR,RL,RR",
    )
    assert objs[0]["event"] == "start" and objs[-1]["event"] == "metrics"
    assert objs[0]["fields"]["corners"] == ["FL", "FR", "RL", "RR"]
    assert set(objs[-1]["fields"]["corners"]) == {"FL", "FR", "RL", "RR"}


def test_hil_writes_json_lines_with_the_summary_last(tmp_path: Path) -> None:
    objs = _run(
        "hil",
        "--before",
        "0",
        "--duration",
        "1",
        "--transient",
        "0.5",
        "--corners",
        "FL,FR",
        "--record",
        str(tmp_path / "h.mcap"),
        "--rerun",
        "none",
    )
    sources = {o["source"] for o in objs}
    assert {"hil", "plant", "controller"} <= sources
    assert any(o["event"] == "state" and o["fields"]["state"] == "ACTIVE" for o in objs)
    last = objs[-1]
    assert (last["source"], last["event"]) == ("hil", "summary")
    assert set(last["fields"]["corners"]) == {"FL", "FR"}


def test_formatter_is_strict_and_one_line() -> None:
    line = json_line(
        "controller", "gains", "info", K2=float("nan"), note="two\nlines", nested={"x": float("inf")}
    )
    assert "\n" not in line
    obj = _strict(line)
    assert obj["fields"] == {"K2": None, "note": "two\nlines", "nested": {"x": None}}
    rec = logging.makeLogRecord(
        {"name": "mrhil.plant", "levelname": "WARNING", "msg": "free %s", "args": ("text",)}
    )
    plain = _strict(JsonLineFormatter().format(rec))
    assert (plain["source"], plain["event"], plain["fields"]) == (
        "plant",
        "message",
        {"message": "free text"},
    )


def test_setup_logging_queues_and_flushes_on_close() -> None:
    out = io.StringIO()
    logs = setup_logging("json", out)
    try:
        log_event("hil", "progress", "info", text="hello")
        log_event("hil", "reload_failed", "error", error="bad")
    finally:
        logs.close()
    objs = [_strict(line) for line in out.getvalue().splitlines()]
    assert [(o["event"], o["level"]) for o in objs] == [("progress", "info"), ("reload_failed", "error")]
    with pytest.raises(ValueError, match="'xml'"):
        setup_logging("xml")
