"""Link loss on a real vcan0 (VM lane): ``ip link set vcan0 down; sleep 2; ip link set vcan0 up`` while
the plant node (``mrhil plant``), the controller (``mrhil control``) and the recorder (``mrhil record``,
and the rig's in-process bus tap) run on it. Each survives, records the loss and the recovery in its
MCAP /events, and frames flow again after the link is back; the controller is ACTIVE again within
resync_frames + recover_after + 2 sensor periods of the first frame after the outage and commands the
law from then on (read from its MCAP: ``test_link_loss.recovery_from_log``). (Bus-off cannot be made
on vcan, which has no CAN controller: tests/test_link_loss.py fakes it with error frames on the
virtual bus.)"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from test_link_loss import EventSink, recovery_from_log

from bridge.bus import open_bus, recv
from bridge.codec import DamperCommandFrame, Decoder, SensorFrame
from bridge.contract import load_contract
from bridge.mcap_log import LogReader
from bridge.mcap_log import schemas as S
from bridge.tap import BusTap

pytestmark = pytest.mark.vcan

CONTRACT = load_contract()
OUTAGE_S = 2.0


def _vcan() -> str:
    from conftest import vcan_channel

    return vcan_channel()


class Watch:
    """Receives on the interface from a thread (riding through the outage itself): the kernel receive
    timestamp (wall clock, s) of every SENSOR and DAMPER_CMD frame."""

    def __init__(self, channel: str) -> None:
        self.bus = open_bus(f"socketcan:{channel}", contract=CONTRACT, kinds=("SENSOR", "DAMPER_CMD"))
        self.sensors: list[float] = []
        self.commands: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg, event = recv(self.bus, 0.05)
            if event is not None:
                time.sleep(0.01)
            if msg is None:
                continue
            _, frame = Decoder(CONTRACT).decode(msg)
            if isinstance(frame, SensorFrame):
                self.sensors.append(msg.timestamp)
            elif isinstance(frame, DamperCommandFrame):
                self.commands.append(msg.timestamp)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()


def _start(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "bridge", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _stop(proc: subprocess.Popen[str]) -> tuple[int, str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def _events(path: Path) -> list[str]:
    with LogReader(path) as log:
        return [m.message.message for m in log.messages([S.TOPIC_EVENTS])]


def _wait(cond: Any, timeout: float) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.1)
    return False


def test_plant_controller_and_recorder_ride_through_vcan0_down(tmp_path: Path) -> None:
    ch = _vcan()
    spec = f"socketcan:{ch}"
    plant_log, ctl_log, rec_log = tmp_path / "plant.mcap", tmp_path / "control.mcap", tmp_path / "record.mcap"
    watch = Watch(ch)
    tap_sink = EventSink()
    tap_bus = open_bus(spec, contract=CONTRACT)
    tap = BusTap(tap_bus, CONTRACT, tap_sink)
    tap.start()
    procs = {
        "record": _start(["record", "--bus", spec, "--out", str(rec_log)]),
        "control": _start(["control", "--bus", spec, "--sensor-rate", "100", "--K2", "2.0",
                           "--record", str(ctl_log), "--json"]),
        "plant": _start(["plant", "--bus", spec, "--mode", "realtime", "--sensor-rate", "100",
                         "--record", str(plant_log), "--json"]),
    }
    results: dict[str, tuple[int, str, str]] = {}
    try:
        live = _wait(lambda: len(watch.commands) > 50 and len(watch.sensors) > 50, timeout=240)
        assert live, {n: p.poll() for n, p in procs.items()}
        time.sleep(0.5)
        subprocess.run(["ip", "link", "set", ch, "down"], check=True, timeout=10)
        t_down = time.time()
        time.sleep(OUTAGE_S)
        subprocess.run(["ip", "link", "set", ch, "up"], check=True, timeout=10)
        t_up = time.time()
        time.sleep(3.0)
        assert all(p.poll() is None for p in procs.values()), \
            {n: (p.poll(), p.stderr.read() if p.poll() is not None else "") for n, p in procs.items()}
    finally:
        for name in ("plant", "control", "record"):
            results[name] = _stop(procs[name])
        tap.stop()
        tap_bus.shutdown()
        watch.close()
    for name, (rc, _out, err) in results.items():
        assert rc == 0, f"{name} exited {rc}: {err}"
    # frames flowed again: the plant's sensors and the controller's commands after the link came back
    assert any(t > t_up + 0.5 for t in watch.sensors), "no SENSOR frame after the link came back"
    assert any(t > t_up + 0.5 for t in watch.commands), "no DAMPER_CMD frame after the link came back"
    assert not any(t_down + 0.1 < t < t_up - 0.1 for t in watch.sensors)  # the link really was down
    # each node recorded the loss and the recovery, once
    # mrhil record records through its recorder process, which names itself "recorder"
    for path, who in ((plant_log, "plant"), (ctl_log, "controller"), (rec_log, "recorder")):
        events = _events(path)
        lost = [e for e in events if e.startswith(f"{who}: link lost")]
        back = [e for e in events if e.startswith(f"{who}: link back")]
        assert len(lost) == 1 and len(back) == 1, (who, events)
        assert "Network is down" in lost[0] or "interface_down" in lost[0], lost[0]
    assert len(tap_sink.texts("tap: link lost")) == 1 and len(tap_sink.texts("tap: link back")) == 1
    plant = json.loads(results["plant"][1])
    control = json.loads(results["control"][1])
    assert plant["periods"] > 0 and control["commands_sent"] > 0
    assert control["bus_events"].get("INTERFACE_DOWN", 0) >= 1
    # the controller is ACTIVE again after the outage and commands the law: from what it recorded. Its
    # final state is no evidence - the plant is stopped first, so the controller ends FAIL_SAFE on its
    # silent sensor (timeout_periods + fail_safe_after periods later) before it is stopped itself.
    summary = {k: control.get(k) for k in ("final_state", "sensor_frames", "timeouts", "rejected",
                                           "bad_events", "time_in_state_s", "transitions", "latency")}
    rec = recovery_from_log(ctl_log)
    assert rec.gap_s >= OUTAGE_S * 0.9, (rec, summary)
    assert rec.law_commands >= 100 and rec.law_commands >= 0.9 * rec.answers, (rec, summary)
    print(json.dumps({"recovery": rec.__dict__, **summary}))
    sensor_ids = {CONTRACT.frame_id("SENSOR", c) for c in range(CONTRACT.corners)}
    with LogReader(rec_log) as log:
        recorded = sum(m.arbitration_id in sensor_ids for _, m in log.frames(("rx",)))
    before = sum(t < t_down for t in watch.sensors)
    assert recorded > before + 100, (recorded, before)  # 3 s at 100 Hz after the link was back
    print(json.dumps({"plant_events": _events(plant_log), "control_events": _events(ctl_log),
                      "record_events": _events(rec_log), "tap_events": tap_sink.events}, indent=1))
