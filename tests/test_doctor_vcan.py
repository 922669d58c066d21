"""``mrhil doctor`` against a real SocketCAN vcan0 (VM lane): down, up with no traffic, good traffic,
bad CRCs, and a missing interface. Each case checks the verdict of its check and the exit code, and a
second listener on vcan0 sees no frame from doctor. With ``MRHIL_DOCTOR_OUT=DIR`` the text reports
are written to DIR/<case>.txt (for the record)."""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from doctor_traffic import ProcessSensorSource

from bridge.bus import open_bus
from bridge.cli import main
from bridge.contract import load_contract

pytestmark = pytest.mark.vcan

CONTRACT = load_contract()
RATE_HZ = 1000.0 / CONTRACT.message("SENSOR", 0).cycle_time_ms


def _vcan() -> str:
    from conftest import vcan_channel

    return vcan_channel()


class Sniffer:
    """A second node on the interface: every frame it sees (no filters), from a thread."""

    def __init__(self, channel: str) -> None:
        self.bus = open_bus(f"socketcan:{channel}")
        self.frames: list[can.Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except can.CanError:
                continue
            if msg is not None:
                self.frames.append(msg)

    def close(self) -> list[can.Message]:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()
        return self.frames


@pytest.fixture
def sniffer() -> Iterator[Sniffer]:
    s = Sniffer(_vcan())
    yield s
    s.close()


def _doctor(case: str, capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, dict[str, dict]]:
    """Run ``mrhil doctor ARGS --json`` and then the text report; return (exit, checks by name)."""
    rc = main(["doctor", *args, "--json"])
    report = json.loads(capsys.readouterr().out)
    assert report["exit_code"] == rc
    out_dir = os.environ.get("MRHIL_DOCTOR_OUT")
    if out_dir:
        rc_text = main(["doctor", *args])
        text = capsys.readouterr().out
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        Path(out_dir, f"{case}.txt").write_text(f"$ mrhil doctor {' '.join(args)}\n{text}exit {rc_text}\n")
    return rc, {c["name"]: c for c in report["checks"]}


def _set_link(channel: str, state: str) -> None:
    subprocess.run(["ip", "link", "set", channel, state], check=True, timeout=10)


def test_vcan_down(capsys: pytest.CaptureFixture[str], sniffer: Sniffer) -> None:
    ch = _vcan()
    _set_link(ch, "down")
    try:
        rc, checks = _doctor("down", capsys, "--bus", f"socketcan:{ch}", "--listen-s", "1")
    finally:
        _set_link(ch, "up")
    assert rc == 1
    assert checks["interface"]["verdict"] == "FAIL" and "DOWN" in checks["interface"]["value"]
    assert checks["permissions"]["verdict"] == "SKIP"
    assert checks["sensor-FL-rate"]["verdict"] == "SKIP"


def test_vcan_up_no_traffic(capsys: pytest.CaptureFixture[str], sniffer: Sniffer) -> None:
    ch = _vcan()
    rc, checks = _doctor("no-traffic", capsys, "--bus", f"socketcan:{ch}", "--listen-s", "1")
    assert rc == 1
    assert checks["interface"]["verdict"] == "PASS"
    assert checks["bitrate"]["value"] == "n/a (virtual)" and checks["can-state"]["verdict"] == "SKIP"
    assert checks["permissions"]["verdict"] == "PASS"
    assert checks["sensor-FL-rate"]["verdict"] == "FAIL" and checks["sensor-FL-rate"]["data"]["frames"] == 0
    assert sniffer.close() == []  # doctor sent nothing


GOOD_LISTEN_S = 4.0
# the source's schedule lag that still makes "good traffic": 5 % of the window, half the doctor's 10 %
GOOD_TRAFFIC_LAG_S = 0.05 * GOOD_LISTEN_S


def test_vcan_good_traffic(capsys: pytest.CaptureFixture[str]) -> None:
    """Good traffic gets PASS. "Good" is checked, not assumed: a source starved by a loaded 1-CPU VM
    (CI once sent 748 frames/s) is not good traffic, so such an attempt is repeated (at most 4); the
    doctor's verdict is asserted on the first attempt whose source held its schedule."""
    ch = _vcan()  # no sniffer here: on a 1-CPU VM a third receiver costs the 1 kHz source its rate
    lags = []
    for _ in range(4):
        with ProcessSensorSource(f"socketcan:{ch}", RATE_HZ) as src:
            t0 = time.time()
            rc, checks = _doctor("good-traffic", capsys, "--bus", f"socketcan:{ch}",
                                 "--listen-s", f"{GOOD_LISTEN_S:g}")
            t1 = time.time()
        lags.append(src.max_lag_s(t0, t1 + 1.0))  # a starved wake-up is logged late
        if lags[-1] <= GOOD_TRAFFIC_LAG_S:
            break
    else:
        pytest.fail(f"the 1 kHz source could not hold its schedule on this machine: lags {lags} s")
    assert checks["sensor-FL-rate"]["verdict"] == "PASS", checks["sensor-FL-rate"]
    assert checks["sensor-FL-e2e"]["verdict"] == "PASS"
    assert checks["sensor-FL-counters"]["verdict"] in ("PASS", "WARN"), checks["sensor-FL-counters"]
    assert checks["bus-errors"]["verdict"] == "PASS"
    assert rc == 0, [c for c in checks.values() if c["verdict"] == "FAIL"]


def test_vcan_bad_crc(capsys: pytest.CaptureFixture[str]) -> None:
    ch = _vcan()
    with ProcessSensorSource(f"socketcan:{ch}", RATE_HZ, corrupt_crc=True):
        rc, checks = _doctor("bad-crc", capsys, "--bus", f"socketcan:{ch}", "--listen-s", "1")
    e2e = checks["sensor-FL-e2e"]
    assert rc == 1 and e2e["verdict"] == "FAIL"
    assert e2e["data"]["rejects"]["BAD_CRC"] == e2e["data"]["frames"] > 0


def test_missing_interface(capsys: pytest.CaptureFixture[str]) -> None:
    rc, checks = _doctor("missing", capsys, "--bus", "socketcan:vcan9", "--listen-s", "1")
    assert rc == 1
    assert checks["interface"]["verdict"] == "FAIL" and "vcan9" in checks["interface"]["value"]
    assert checks["sensor-FL-rate"]["verdict"] == "SKIP"
