"""Listen-only and arming (issue #12, commissioning).

Listen-only: the controller computes and records the commands it would send and sends none; the
recorded commands are marked LISTEN_ONLY (never on ``/can/tx``), and a mode-2 replay of that MCAP
reproduces them bit for bit (and shows what another gain would have done).

Arming: disarmed, every command is the fail-safe current (PASSIVE); armed (``--arm``, SIGUSR1, the
enable frame) the current ramps from the fail-safe value to the law's output, monotone and never
faster than the DBC current range per ``ramp_s``.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from bridge.bus import open_bus, settings_of
from bridge.cli import main
from bridge.codec import Encoder, Reject, SensorFrame
from bridge.contract import load_contract
from bridge.mcap_log import LogReader, Recorder
from bridge.settings import ArmingSettings
from bridge.vocab import DamperMode
from controller.arming import ArmedController, Arming, ArmState
from controller.config import ControllerConfig
from controller.core import Controller
from controller.replay import config_metadata, replay_through_controller

CONTRACT = load_contract()
RATE_HZ = 20.0  # slow enough that a loaded CI machine answers every frame within its period


class Sender:
    """The plant side of a listen-only test: SENSOR frames of a sine at RATE_HZ, and a count of every
    frame the controller puts on the bus (there must be none)."""

    def __init__(self, channel: str) -> None:
        self.bus = open_bus(channel, contract=CONTRACT, kinds=None)
        self.enc = Encoder(CONTRACT, corner=0)
        self.stop = threading.Event()
        self.from_controller: list[can.Message] = []
        self.sent = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t0 = time.monotonic()
        k = 0
        while not self.stop.is_set():
            t = k / RATE_HZ
            self.bus.send(self.enc.sensor(k, 0.05 * math.sin(8.0 * t), 0.4 * math.cos(8.0 * t)))
            self.sent += 1
            k += 1
            while (wait := t0 + k / RATE_HZ - time.monotonic()) > 0:
                msg = self.bus.recv(wait)
                if msg is not None and msg.arbitration_id in (CONTRACT.frame_id("DAMPER_CMD", 0),
                                                              CONTRACT.frame_id("CTRL_STATUS", 0)):
                    self.from_controller.append(msg)

    def __enter__(self) -> Sender:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.bus.shutdown()


def _states(path: Path) -> list[object]:
    with LogReader(path) as log:
        return [m.message for m in log.messages(topics=["/controller/state"])]


def _tx_frames(path: Path) -> list[can.Message]:
    with LogReader(path) as log:
        return [msg for direction, msg in log.frames(directions=("tx",))]


def test_listen_only_cli_sends_nothing_and_marks_what_it_would_send(tmp_path: Path) -> None:
    channel = f"virtual:lo-{uuid.uuid4().hex}"
    mcap = tmp_path / "listen.mcap"
    with Sender(channel) as plant:
        rc = main(["control", "--bus", channel, "--listen-only", "--K2", "2", "--sensor-rate", str(RATE_HZ),
                   "--record", str(mcap), "--duration", "1.5"])
    assert rc == 0
    assert plant.sent > 10 and plant.from_controller == []  # not one frame on the bus
    states = _states(mcap)
    assert len(states) >= 10
    assert {s.mode for s in states} == {"LISTEN_ONLY"} and {s.state for s in states} == {"LISTEN_ONLY"}
    assert any(abs(s.current2_a) > 0 for s in states)  # the law's currents, computed
    assert _tx_frames(mcap) == []  # nothing recorded as sent


def test_listen_only_log_replays_in_mode_2(tmp_path: Path) -> None:
    channel = f"virtual:lo-{uuid.uuid4().hex}"
    mcap = tmp_path / "listen.mcap"
    cfg = ControllerConfig(K2=2.0, sensor_rate_hz=RATE_HZ, listen_only=True)
    from controller.loop import ControlLoop

    bus = open_bus(channel, contract=CONTRACT, kinds=("SENSOR",))
    with Recorder(str(mcap), CONTRACT, metadata=config_metadata(cfg)) as rec:
        loop = ControlLoop(cfg, CONTRACT, bus, recorder=rec)
        loop.warm_up()
        runner = threading.Thread(target=loop.run, kwargs={"duration_s": 2.0})
        runner.start()
        time.sleep(0.2)
        with Sender(channel) as plant:
            runner.join(timeout=30)
    bus.shutdown()
    assert plant.from_controller == [] and loop.metrics.commands_sent == 0
    same = replay_through_controller(mcap)
    assert same.recorded_commands == len(_states(mcap)) > 10
    assert same.identical and same.matched == same.recorded_commands, same.summary()
    other = replay_through_controller(mcap, changes={"K2": 3.0})  # what it would have done with K2 = 3
    assert not other.identical and other.first_divergence is not None


def _frame(k: int, y: float = 0.02, z: float = 0.5) -> SensorFrame:
    return SensorFrame(0, k, y, z, True, k % 16)


def _cfg(**kw: object) -> ControllerConfig:
    return ControllerConfig(K1=0.0, K2=2.0, sensor_rate_hz=100.0, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("ramp_s", [0.5, 0.2])
def test_ramp_is_monotone_bounded_and_reaches_the_law(ramp_s: float) -> None:
    cfg = _cfg(fail_safe_current2_a=-3.0)
    plain = Controller(cfg, CONTRACT)
    target = plain.on_sensor(Reject.OK, _frame(0), 0)
    assert target is not None and target.mode is DamperMode.ACTIVE
    want1, want2 = target.current1_a, target.current2_a
    gated = ArmedController(cfg, CONTRACT, ramp_s=ramp_s)
    lo2, hi2 = CONTRACT.current_range(2)
    step2 = (hi2 - lo2) * cfg.period_s / ramp_s
    currents: list[float] = []
    for k in range(5):  # disarmed: the fail-safe currents, PASSIVE
        out = gated.on_sensor(Reject.OK, _frame(k), k * cfg.period_ns)
        assert out is not None and out.mode is DamperMode.PASSIVE and out.current2_a == -3.0
    assert gated.arm_state is ArmState.DISARMED
    gated.arm()
    for k in range(5, 5 + int(2 * ramp_s * cfg.sensor_rate_hz) + 5):
        out = gated.on_sensor(Reject.OK, _frame(k), k * cfg.period_ns)
        assert out is not None and out.mode is DamperMode.ACTIVE
        currents.append(out.current2_a)
    steps = [b - a for a, b in zip([-3.0, *currents], currents, strict=False)]
    direction = math.copysign(1.0, want2 + 3.0)
    assert all(s * direction >= 0 for s in steps), "not monotone"
    assert max(abs(s) for s in steps) <= step2 + 1e-12, "faster than the ramp rate"
    assert max(abs(s) for s in steps) == pytest.approx(step2)  # it does ramp (not a jump, not stuck)
    assert currents[-1] == want2 and gated.arm_state is ArmState.ARMED
    assert out.current1_a == want1
    n_ramp = sum(1 for c in currents if c != want2)
    assert n_ramp == math.ceil(abs(want2 + 3.0) / step2) - 1  # as fast as the rate allows


def test_a_fail_safe_passes_at_once_and_the_return_ramps_again() -> None:
    cfg = _cfg(fail_safe_after=1, degrade_after=1, recover_after=2, fail_safe_current2_a=0.0)
    gated = ArmedController(cfg, CONTRACT, ramp_s=5.0, armed=True)
    for k in range(200):
        out = gated.on_sensor(Reject.OK, _frame(k), k * cfg.period_ns)
    assert gated.arm_state is ArmState.ARMED and out is not None and out.current2_a != 0.0
    full = out.current2_a
    out = gated.on_sensor(Reject.BAD_CRC, None, 200 * cfg.period_ns)  # a bad frame: FAIL_SAFE at once
    out = gated.on_timeout(201 * cfg.period_ns) if out is None else out
    assert out is not None and out.mode is DamperMode.PASSIVE and out.current2_a == 0.0
    active = []
    for k in range(200, 240):  # the output object is reused by every call: read it at once
        o = gated.on_sensor(Reject.OK, _frame(k), k * cfg.period_ns)
        if o is not None and o.mode is DamperMode.ACTIVE:
            active.append(o.current2_a)
    assert active and abs(active[0]) < abs(full)  # ramped up again from the fail-safe current


def test_sigusr1_and_the_enable_frame_arm(tmp_path: Path) -> None:
    channel = f"virtual:arm-{uuid.uuid4().hex}"
    cfg = _cfg()
    arming = Arming.from_settings(ArmingSettings(require_enable=True, ramp_s=0.1, enable_frame_id=0x7E0),
                                  cfg, CONTRACT)
    assert arming is not None and "DISARMED" in arming.describe() and "0x7e0" in arming.describe()
    assert Arming.from_settings(ArmingSettings(), cfg, CONTRACT) is None  # no gate: the plain controller
    ctl = arming.controller
    arming.start(settings_of(channel))
    try:
        ctl.on_sensor(Reject.OK, _frame(0), 0)
        assert ctl.arm_state is ArmState.DISARMED
        os.kill(os.getpid(), signal.SIGUSR1)
        time.sleep(0.05)
        ctl.on_sensor(Reject.OK, _frame(1), cfg.period_ns)
        assert ctl.arm_state is not ArmState.DISARMED
        with open_bus(channel) as operator:
            operator.send(can.Message(arbitration_id=0x7E0, data=[0], is_extended_id=False))  # disarm
            deadline = time.monotonic() + 5
            while arming.enable_frames < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            out = ctl.on_sensor(Reject.OK, _frame(2), 2 * cfg.period_ns)
            assert ctl.arm_state is ArmState.DISARMED and out is not None and out.mode is DamperMode.PASSIVE
            operator.send(can.Message(arbitration_id=0x7E0, data=[1], is_extended_id=False))  # arm
            while arming.enable_frames < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
        ctl.on_sensor(Reject.OK, _frame(3), 3 * cfg.period_ns)
        assert ctl.arm_state is not ArmState.DISARMED
    finally:
        arming.stop()
    assert signal.getsignal(signal.SIGUSR1) is not None


def test_control_cli_announces_arming(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "car.toml"
    f.write_text("[arming]\nrequire_enable = true\nramp_s = 2.0\n")
    bus = f"virtual:{uuid.uuid4().hex}"
    assert main(["control", "--config", str(f), "--bus", bus, "--duration", "0.1"]) == 0
    err = capsys.readouterr().err
    assert "DISARMED" in err and "ramp 2 s" in err and "fail-safe currents I1 = 0 A" in err
    assert main(["control", "--arm", "--bus", f"virtual:{uuid.uuid4().hex}", "--duration", "0.1"]) == 0
    assert "armed at start" in capsys.readouterr().err
