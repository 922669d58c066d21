"""Fault cases of the fault/attack matrix (docs/safety.md), each measured and recorded with ``fault_case``.

Every test injects one fault into the real code path (codec -> controller core, or codec -> plant
core -> actuator, or the MCAP recorder -> reader), measures what happened, records it as a matrix
row (``tests/matrix_plugin.py``) and then asserts the expected reaction. The ``observed`` column is
always built from the measured values.
"""

from __future__ import annotations

import math
import random
from pathlib import Path

import can
import pytest
from matrix_plugin import FaultCase

from bridge.codec import DamperMode, Decoder, Encoder, Reject
from bridge.contract import load_contract
from bridge.vocab import Fault
from controller.config import ControllerConfig
from controller.core import Controller, ControlOutput
from controller.errors import ConfigError
from controller.safety import State
from plant_sim.actuator import ActuatorConfig
from plant_sim.node import PlantConfig
from plant_sim.plant_core import PlantCore

CONTRACT = load_contract()
T_NS = 10_000_000  # 100 Hz sensor period, ns
CFG = ControllerConfig(K1=1.0, K2=40.0, degrade_after=1, fail_safe_after=3, recover_after=4,
                       fail_safe_current1_a=0.0, fail_safe_current2_a=0.25)


class SensorSide:
    """The plant's sensor encoder and the controller's decoder + core, as on a bus (no bus)."""

    def __init__(self, cfg: ControllerConfig = CFG) -> None:
        self.enc = Encoder(CONTRACT, corner=cfg.corner)
        self.dec = Decoder(CONTRACT)
        self.ctl = Controller(cfg, CONTRACT)
        self.k = 0

    def feed(self, msg: can.Message) -> ControlOutput | None:
        out = self.ctl.on_sensor(*self.dec.decode(msg), self.k * T_NS)
        self.k += 1
        return None if out is None else out.copy()

    def good(self, y: float = 0.02, z: float | None = 0.3) -> ControlOutput | None:
        return self.feed(self.enc.sensor(self.k, y, z))


def _describe(out: ControlOutput) -> str:
    return (f"{out.state.name}, mode {out.mode.name}, I = ({out.current1_a:g}, {out.current2_a:g}) A, "
            f"faults {Fault(out.faults).name or 0}")


def test_corrupted_sensor_crc_goes_fail_safe(fault_case: FaultCase) -> None:
    s = SensorSide()
    s.good()
    outs = []
    for _ in range(CFG.fail_safe_after):
        msg = s.enc.sensor(s.k, 0.02, 0.3)
        msg.data[0] ^= 0x5A
        outs.append(s.feed(msg))
    last = outs[-1]
    assert last is not None
    fault_case("sensor E2E CRC error", f"{CFG.fail_safe_after} SENSOR frames with byte 0 (CRC) corrupted",
               f"DEGRADED at the first, FAIL_SAFE by frame {CFG.fail_safe_after}: fail-safe current, "
               "E2E_ERROR",
               f"{[o.state.name for o in outs if o]} -> {_describe(last)}",
               "the corrupted samples (rejected, counted)")
    # DEGRADED at once; the first corrupted frame's own period is still waiting for its sample, so
    # its hold goes out with the next period (one command per sensor period, docs/safety.md 4.1)
    assert s.ctl.safety.reason_counts[1] == CFG.fail_safe_after  # BAD_CRC, each counted at once
    assert outs[0] is None and outs[1] is not None and outs[1].state is State.DEGRADED
    assert last.state is State.FAIL_SAFE and last.mode is DamperMode.PASSIVE
    assert (last.current1_a, last.current2_a) == (CFG.fail_safe_current1_a, CFG.fail_safe_current2_a)
    assert last.faults & Fault.E2E_ERROR
    assert s.dec.counts[Reject.BAD_CRC] == CFG.fail_safe_after


def test_lost_sensor_commands_the_fail_safe_current(fault_case: FaultCase) -> None:
    """Hazard H5: a commanded current on a lost sensor. Silence -> timeouts -> the fail-safe current."""
    s = SensorSide()
    active = None
    for _ in range(5):
        active = s.good(0.05, 0.5)
    assert active is not None
    outs: list[ControlOutput] = []
    for i in range(CFG.fail_safe_after):
        out = s.ctl.on_timeout((s.k + i) * T_NS)
        assert out is not None
        outs.append(out.copy())  # the controller reuses its output object
    last = outs[-1]
    fault_case("sensor lost (timeout)", f"SENSOR stream stops after 5 frames; {len(outs)} timeouts",
               "DEGRADED holding the last command, then FAIL_SAFE: PASSIVE, fail-safe current, "
               "SENSOR_TIMEOUT",
               f"active I2 = {active.current2_a:g} A; "
               f"{[(o.state.name, round(o.current2_a, 4)) for o in outs]} -> {_describe(last)}",
               "none (no frame arrives)")
    assert active.current2_a != CFG.fail_safe_current2_a  # the law was commanding something else
    assert [o.state for o in outs[:-1]] == [State.DEGRADED] * (CFG.fail_safe_after - 1)
    assert all(o.current2_a == active.current2_a and o.mode is DamperMode.ACTIVE for o in outs[:-1])
    assert last.state is State.FAIL_SAFE and last.mode is DamperMode.PASSIVE
    assert (last.current1_a, last.current2_a) == (CFG.fail_safe_current1_a, CFG.fail_safe_current2_a)
    assert last.faults & Fault.SENSOR_TIMEOUT


def test_implausible_stroke_goes_fail_safe(fault_case: FaultCase) -> None:
    s = SensorSide(CFG.replace(stroke_m=0.5))
    s.good(0.0)
    outs = [s.good(0.6) for _ in range(CFG.fail_safe_after)]  # beyond the 0.5 m stroke
    last = outs[-1]
    assert last is not None
    fault_case("implausible displacement", f"{len(outs)} valid frames with y = 0.6 m (stroke 0.5 m)",
               "each refused as implausible; FAIL_SAFE with RANGE_ERROR",
               f"causes {[o.cause for o in outs if o]} -> {_describe(last)}", "the implausible samples")
    assert all(o is not None and o.cause == "implausible" for o in outs)
    assert last.state is State.FAIL_SAFE and last.faults & Fault.RANGE_ERROR


def test_plant_falls_back_to_fail_safe_without_commands(fault_case: FaultCase) -> None:
    """Damper side: the last command ages past the actuator timeout -> fail-safe current."""
    act_cfg = ActuatorConfig(time_constant_s=0.0, timeout_s=0.05, fail_safe_current1_a=0.0,
                             fail_safe_current2_a=0.3)
    core = PlantCore(PlantConfig(actuator=act_cfg), CONTRACT)
    enc = Encoder(CONTRACT, corner=0)
    core.apply(enc.damper_command(0, 1.0, 1.5, DamperMode.ACTIVE))
    core.advance()
    commanded = (core.actuator.current1_a, core.actuator.current2_a)
    periods = 1
    while not core.actuator.fail_safe and periods < 100:
        core.advance()
        periods += 1
    period_s = core.config.h * core.config.sensor_divisor
    got = (core.actuator.current1_a, core.actuator.current2_a)
    fault_case("command stream lost (damper side)", "one ACTIVE command (1.0, 1.5 A), then none",
               f"fail-safe current ({act_cfg.fail_safe_current1_a}, {act_cfg.fail_safe_current2_a}) A "
               f"within timeout {act_cfg.timeout_s} s + 1 period; state FAIL_SAFE",
               f"held {commanded} A for {periods} periods ({periods * period_s:.2f} s), then {got} A, "
               f"state {core.state.name}", "none")
    assert commanded == pytest.approx((1.0, 1.5), abs=1e-3)
    assert periods * period_s <= act_cfg.timeout_s + period_s + 1e-12
    assert got == (act_cfg.fail_safe_current1_a, act_cfg.fail_safe_current2_a)
    assert core.state.name == "FAIL_SAFE" and core.faults != 0


def test_plant_ignores_corrupted_and_foreign_commands(fault_case: FaultCase) -> None:
    core = PlantCore(PlantConfig(actuator=ActuatorConfig(time_constant_s=0.0)), CONTRACT)
    enc = Encoder(CONTRACT, corner=0)
    core.apply(enc.damper_command(0, 0.5, 0.5, DamperMode.ACTIVE))
    bad = enc.damper_command(1, 4.0, 4.0, DamperMode.ACTIVE)
    bad.data[3] ^= 0x10  # one payload bit: the CRC no longer matches
    short = can.Message(arbitration_id=core.cmd_id, is_extended_id=False, data=bytes(bad.data[:5]))
    other = Encoder(CONTRACT, corner=1).damper_command(1, 4.0, 4.0, DamperMode.ACTIVE)  # another corner's id
    results = [core.apply(m) for m in (bad, short, other)]
    core.advance()
    held = (core.actuator.current1_a, core.actuator.current2_a)
    fault_case("corrupted / foreign DAMPER_CMD", "a 4 A command with a flipped bit, a 5-byte one, "
               "one for corner 1", "all three ignored; the actuator keeps the last good command",
               f"applied {[r is not None for r in results]}, rejects {core.reject_counts()}, held {held} A",
               "the bad commands")
    assert results == [None, None, None]
    assert held == pytest.approx((0.5, 0.5), abs=1e-3)
    assert core.reject_counts() == {"BAD_CRC": 1, "WRONG_DLC": 1}


def test_random_frame_flood_never_raises_and_is_counted(fault_case: FaultCase) -> None:
    rng = random.Random(11)
    ids = [*sorted(CONTRACT.by_frame_id), 0x7FF, 0x123, 0x1FFFFFFF]
    dec = Decoder(CONTRACT)
    n, raised = 20_000, 0
    for _ in range(n):
        msg = can.Message(arbitration_id=rng.choice(ids), is_extended_id=rng.random() < 0.1,
                          data=rng.randbytes(rng.choice((0, 1, 7, 8, 8, 8, 12))), check=False)
        try:
            dec.decode(msg)
        except Exception:
            raised += 1
    counts = {k.name: v for k, v in dec.counts.items() if v}
    fault_case("random frame flood (decoder)", f"{n} random frames on contract and foreign ids",
               "no exception; every frame counted under one reject reason",
               f"raised {raised}; counted {sum(dec.counts.values())}: {counts}", "n/a (garbage)")
    assert raised == 0 and sum(dec.counts.values()) == n


def test_truncated_log_reads_what_survived(fault_case: FaultCase, tmp_path: Path) -> None:
    from bridge.mcap_log import LogReader, Recorder

    path = tmp_path / "t.mcap"
    n = 2000
    with Recorder(path, None, chunk_size=4096, flush_interval_s=10.0) as rec:
        for i in range(n):
            rec.frame(can.Message(timestamp=1.0 + i * 1e-3, arbitration_id=0x110, data=bytes([i % 256] * 8)))
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: len(raw) // 2])  # a crash half-way: no summary, no footer
    with LogReader(cut) as reader:
        complete = reader.complete
        got = [(m.log_time_ns, m.message.data[0]) for m in reader.messages()]
    intact = all(b == round((t / 1e9 - 1.0) * 1e3) % 256 for t, b in got)
    fault_case("log truncated (crash)", f"an MCAP of {n} frames cut at half its size",
               "reader reports incomplete and returns the frames before the cut, each intact",
               f"complete={complete}, {len(got)} frames read, intact={intact}",
               f"{n - len(got)} of {n} frames (the cut-off half)")
    assert not complete and 0 < len(got) < n and intact
    assert [round((t / 1e9 - 1.0) * 1e3) for t, _ in got] == list(range(len(got)))  # a prefix, no gap


@pytest.mark.parametrize("key", ["stroke_m", "max_step_m", "timeout_periods", "sensor_rate_hz"])
def test_nan_setting_is_refused_naming_the_key(fault_case: FaultCase, key: str) -> None:
    from controller.config import config_from_mapping

    with pytest.raises(ConfigError) as info:
        config_from_mapping({key: math.nan})
    fault_case(f"config {key} = NaN", f"{{{key!r}: nan}} to config_from_mapping",
               "ConfigError naming the key; nothing starts", f"ConfigError: {info.value}", "none")
    assert key in str(info.value)
