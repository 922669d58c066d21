"""An unplugged adapter on a real vcan0 (VM lane): ``ip link delete vcan0``, then ``ip link add dev vcan0
type vcan; ip link set vcan0 up`` - what unplugging a USB CAN adapter and plugging it back does to the
interface - while the plant node (``mrhil plant``), the controller (``mrhil control``), the recorder
(``mrhil record``) and an in-process bus tap run on it.

First the kernel's side, the reason for ``bridge.reopen``: a socket whose interface is deleted gets
ENETDOWN (the interface is taken down first) and/or ENODEV (it is unregistered) once, later sends fail
with ENXIO, and it never receives again, even from a new interface of the same name; only a new socket
does. A reopened bus keeps its kernel filters. Then the nodes: each survives, logs the unplug and the
reopen (``interface_gone`` / ``interface_back``), records one "link lost" and one "link back" in its
MCAP /events, frames flow again after the interface is back, and the controller is ACTIVE again within
resync_frames + recover_after + 2 sensor periods of the first frame after it, commanding the law (read
from its MCAP: ``test_link_loss.recovery_from_log``)."""

from __future__ import annotations

import errno
import json
import subprocess
import time
from collections.abc import Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import can
import pytest
from test_link_loss import EventSink, recovery_from_log
from test_link_loss_vcan import Watch, _events, _start, _stop, _vcan, _wait

from bridge.bus import open_bus
from bridge.contract import load_contract
from bridge.mcap_log import LogReader
from bridge.mcap_log import schemas as S
from bridge.reopen import GONE_ERRNOS, ReopeningSocketcanBus, error_errno, interface_exists
from bridge.tap import BusTap

pytestmark = pytest.mark.vcan

CONTRACT = load_contract()
GONE_S = 2.0


def _delete(ch: str) -> None:
    subprocess.run(["ip", "link", "delete", ch], check=True, timeout=10)


def _create(ch: str) -> None:
    subprocess.run(["ip", "link", "add", "dev", ch, "type", "vcan"], check=True, timeout=10)
    subprocess.run(["ip", "link", "set", ch, "up"], check=True, timeout=10)


@pytest.fixture
def channel() -> Iterator[str]:
    """vcan0, there and up again after the test whatever it did to it."""
    ch = _vcan()
    yield ch
    if not interface_exists(ch):
        _create(ch)
    subprocess.run(["ip", "link", "set", ch, "up"], check=False, timeout=10)


def _epoch(ts: str) -> float:
    """Seconds since the epoch of a ``bridge.logfmt`` time stamp (``2026-12-15T12:16:53.198251Z``)."""
    return datetime.strptime(ts, "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=timezone.utc).timestamp()


def _state_runs(path: Path, t0: float) -> list[tuple[str, str, int, float]]:
    """The controller's recorded outputs as runs of (state, answer/hold, count, log time of the first
    - ``t0``, s): what happened after the interface came back, for the test's output."""
    runs: list[tuple[str, str, int, float]] = []
    with LogReader(path) as log:
        for m in log.messages([S.TOPIC_CONTROLLER]):
            key = (str(m.message.state), "hold" if m.message.z_source == "hold" else "answer")
            if runs and runs[-1][:2] == key:
                runs[-1] = (*key, runs[-1][2] + 1, runs[-1][3])
            else:
                runs.append((*key, 1, round(m.log_time_ns / 1e9 - t0, 3)))
    return runs


def _timed_events(path: Path, t0: float) -> list[tuple[float, str]]:
    with LogReader(path) as log:
        return [(round(m.log_time_ns / 1e9 - t0, 3), m.message.message)
                for m in log.messages([S.TOPIC_EVENTS])]


def _json_lines(text: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def test_a_socket_whose_interface_is_deleted_stays_deaf_and_a_new_one_hears(channel: str) -> None:
    spec = f"socketcan:{channel}"
    old = open_bus(spec, reopen=False)
    assert not isinstance(old, ReopeningSocketcanBus)
    try:
        _delete(channel)  # the kernel takes it down (ENETDOWN), then unregisters it (ENODEV)
        codes: list[int | None] = []
        while len(codes) < 3 and not (codes and codes[-1] in GONE_ERRNOS):
            try:
                old.recv(0.5)
                codes.append(None)
            except (can.CanError, OSError) as err:
                codes.append(error_errno(err))
        assert codes[-1] == errno.ENODEV and set(codes[:-1]) <= {errno.ENETDOWN}, codes
        _create(channel)
        with open_bus(spec, reopen=False) as new, open_bus(spec, reopen=False) as tx:
            tx.send(can.Message(arbitration_id=0x123, data=b"\1\2", is_extended_id=False))
            got = new.recv(2.0)
            assert got is not None and got.arbitration_id == 0x123  # a new socket hears the new vcan0
            try:
                heard = old.recv(0.5)
            except (can.CanError, OSError):
                heard = None
            assert heard is None  # the old one does not, ever
            try:
                old.send(can.Message(arbitration_id=0x124, data=b"", is_extended_id=False))
                code = None
            except (can.CanError, OSError) as err:
                code = error_errno(err)
            assert code in GONE_ERRNOS, code  # ENXIO: it is bound to no interface
    finally:
        old.shutdown()


def test_a_reopened_bus_keeps_its_kernel_filters(channel: str) -> None:
    spec = f"socketcan:{channel}"
    rx = open_bus(spec, contract=CONTRACT, kinds=("SENSOR",))
    assert isinstance(rx, ReopeningSocketcanBus) and rx._is_filtered
    sensor, command = (can.Message(arbitration_id=CONTRACT.frame_id(kind, 0), data=bytes(8),
                                   is_extended_id=False) for kind in ("SENSOR", "DAMPER_CMD"))
    try:
        _delete(channel)
        try:
            while rx.recv(0.5) is not None:  # ENETDOWN, then ENODEV: the socket is closed
                pass
        except (can.CanError, OSError):
            pass
        deadline = time.monotonic() + 10
        while not rx.gone and time.monotonic() < deadline:
            try:
                rx.recv(0.1)
            except (can.CanError, OSError):
                pass
        assert rx.gone and rx.losses == 1
        _create(channel)
        with open_bus(spec, reopen=False) as tx:
            got: list[int] = []
            deadline = time.monotonic() + 10
            while sensor.arbitration_id not in got and time.monotonic() < deadline:
                tx.send(command)
                tx.send(sensor)
                msg = rx.recv(0.2)
                if msg is not None:
                    got.append(msg.arbitration_id)
        assert rx.reopens == 1 and rx._is_filtered
        assert got and set(got) == {sensor.arbitration_id}, got  # the kernel still filters: no DAMPER_CMD
    finally:
        rx.shutdown()


def test_plant_controller_and_recorder_ride_through_an_unplugged_vcan0(channel: str, tmp_path: Path) -> None:
    ch = channel
    spec = f"socketcan:{ch}"
    plant_log, ctl_log, rec_log = tmp_path / "plant.mcap", tmp_path / "control.mcap", tmp_path / "record.mcap"
    watch = Watch(ch)  # its bus reopens itself too (bridge.open_bus)
    tap_sink = EventSink()
    tap_bus = open_bus(spec, contract=CONTRACT)
    assert isinstance(tap_bus, ReopeningSocketcanBus) and isinstance(watch.bus, ReopeningSocketcanBus)
    tap = BusTap(tap_bus, CONTRACT, tap_sink)
    tap.start()
    procs = {
        "record": _start(["record", "--bus", spec, "--out", str(rec_log)]),
        # --rt off: a SCHED_FIFO controller on the VM's one CPU starves the plant beside it (sensor
        # timeouts every few hundred ms, unrelated to the unplug)
        "control": _start(["control", "--bus", spec, "--sensor-rate", "100", "--K2", "2.0", "--rt", "off",
                           "--record", str(ctl_log), "--log-format", "json"]),
        "plant": _start(["plant", "--bus", spec, "--mode", "realtime", "--sensor-rate", "100",
                         "--record", str(plant_log), "--log-format", "json"]),
    }
    results: dict[str, tuple[int, str, str]] = {}
    try:
        live = _wait(lambda: len(watch.commands) > 50 and len(watch.sensors) > 50, timeout=240)
        assert live, {n: p.poll() for n, p in procs.items()}
        time.sleep(0.5)
        t_delete = time.time()
        _delete(ch)  # the adapter unplugged
        t_gone = time.time()
        time.sleep(GONE_S)
        t_add = time.time()
        _create(ch)  # plugged back: a new interface of the same name
        t_back = time.time()
        time.sleep(4.0)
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
    assert watch.bus.reopens >= 1 and tap_bus.reopens == 1, (watch.bus.reopens, tap_bus.reopens)
    # frames flowed again: the plant's sensors and the controller's commands after the interface came back
    assert any(t > t_back + 0.5 for t in watch.sensors), "no SENSOR frame after vcan0 came back"
    assert any(t > t_back + 0.5 for t in watch.commands), "no DAMPER_CMD frame after vcan0 came back"
    assert not any(t_gone + 0.1 < t < t_back - 0.1 for t in watch.sensors)  # it really was gone
    # each node's bus logged the unplug and the reopen; each node recorded the loss and the recovery, once
    logs = {name: _json_lines(results[name][1]) for name in ("control", "plant")}
    for name, lines in logs.items():
        gone = [o for o in lines if o["source"] == "bus" and o["event"] == "interface_gone"]
        back = [o for o in lines if o["source"] == "bus" and o["event"] == "interface_back"]
        assert len(gone) >= 1 and len(back) == len(gone), (name, gone, back)
        assert all(o["fields"]["channel"] == ch for o in gone + back)
        assert all(_epoch(o["ts"]) >= t_add - 0.01 for o in back), (t_add, back)  # only once it was there
    # mrhil record records through its recorder process, which names itself "recorder"
    for path, who in ((plant_log, "plant"), (ctl_log, "controller"), (rec_log, "recorder")):
        events = _events(path)
        lost = [e for e in events if e.startswith(f"{who}: link lost")]
        again = [e for e in events if e.startswith(f"{who}: link back")]
        assert len(lost) == 1 and len(again) == 1, (who, events)
        assert any(w in lost[0] for w in ("No such device", "interface_gone", "Network is down",
                                          "interface_down")), lost[0]
    assert len(tap_sink.texts("tap: link lost")) == 1 and len(tap_sink.texts("tap: link back")) == 1
    control, plant = logs["control"][-1]["fields"], logs["plant"][-1]["fields"]
    assert plant["periods"] > 0 and control["commands_sent"] > 0
    assert control["bus_events"].get("INTERFACE_GONE", 0) >= 1, control["bus_events"]
    print(json.dumps({"control_state_runs": _state_runs(ctl_log, t_back),
                      "control_events": _timed_events(ctl_log, t_back)}, indent=1))
    # the controller is ACTIVE again after the unplug and commands the law: from what it recorded
    rec = recovery_from_log(ctl_log)
    assert rec.gap_s >= GONE_S * 0.9, rec
    assert rec.law_commands >= 100 and rec.law_commands >= 0.9 * rec.answers, rec
    sensor_ids = {CONTRACT.frame_id("SENSOR", c) for c in range(CONTRACT.corners)}
    with LogReader(rec_log) as log:
        recorded = [m.timestamp for _, m in log.frames(("rx",)) if m.arbitration_id in sensor_ids]
    assert sum(t > t_back for t in recorded) > 100, len(recorded)  # 4 s at 100 Hz after it was back
    timing = {"delete_s": t_gone - t_delete, "add_up_s": t_back - t_add,
              "reopened_after_add_s": {n: [round(_epoch(o["ts"]) - t_add, 3) for o in v
                                           if o["source"] == "bus" and o["event"] == "interface_back"]
                                       for n, v in logs.items()}}
    print(json.dumps({"timing": timing, "recovery": rec.__dict__, "plant_events": _events(plant_log),
                      "control_events": _events(ctl_log), "record_events": _events(rec_log),
                      "tap_events": tap_sink.events, "bus_logs": {n: [o for o in v if o["source"] == "bus"]
                                                                  for n, v in logs.items()}}, indent=1))
