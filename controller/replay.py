"""Replay mode 2: feed a recorded run's sensor frames through the controller, offline, and compare.

The log (an MCAP written by ``bridge.mcap_log.Recorder``) holds the raw frames the controller saw
(``/can/rx``) and sent (``/can/tx``). Replaying:

1. take this corner's SENSOR frames in log order, with their recorded (kernel) timestamps, and
   this corner's recorded DAMPER_CMD frames;
2. run a fresh ``Controller`` (the recorded configuration, from the log's metadata key
   ``controller``, optionally with changed settings: "what if") in simulated time - a frame at its
   recorded timestamp; ``on_timeout`` wherever the live loop's deadline would have expired
   (``t_rx + timeout_periods*T``, then every period), up to the last recorded command;
3. encode each output with a fresh ``bridge.codec.Encoder`` and compare the payload bytes with
   the recorded command of the same index, bit for bit. The first divergence is reported (index,
   time, expected vs got bytes and decoded fields).

Limits: timeouts are reconstructed from timestamps, so a frame that arrived within scheduling
jitter of a live deadline can replay on the other side of it; a command whose transmission failed
live (TX queue full) was not recorded but did advance the E2E alive counter.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from controller.config import ControllerConfig, config_from_mapping
from controller.core import Controller
from controller.errors import ControllerOperationError

METADATA_KEY = "controller"


def config_metadata(config: ControllerConfig) -> dict[str, Any]:
    """Metadata to pass to ``Recorder(..., metadata=...)`` so that a log can be replayed in mode 2."""
    return {METADATA_KEY: config.to_dict(), "K1": config.K1, "K2": config.K2, "q": config.q}


@dataclass
class Divergence:
    """The first command that differs (``expected``/``got`` are payload hex, or None if missing)."""

    index: int
    t_ns: int
    expected: str | None
    got: str | None
    expected_fields: dict[str, Any] | None
    got_fields: dict[str, Any] | None
    sensor_index: int
    cause: str

    def describe(self) -> str:
        return (f"first divergence at command #{self.index} (t = {self.t_ns} ns, after sensor frame "
                f"#{self.sensor_index}, cause {self.cause}): expected {self.expected} "
                f"{self.expected_fields or ''}, got {self.got} {self.got_fields or ''}")


@dataclass
class ControllerReplayReport:
    """Outcome of :func:`replay_through_controller`."""

    path: str
    sensor_frames: int
    timeouts: int
    recorded_commands: int
    replayed_commands: int
    matched: int
    identical: bool
    first_divergence: Divergence | None
    config: ControllerConfig
    config_source: str
    changed: dict[str, Any] = field(default_factory=dict)
    final_state: str = ""

    def summary(self) -> str:
        head = (f"{self.path}: {self.sensor_frames} sensor frames, {self.timeouts} timeouts, "
                f"{self.recorded_commands} recorded / {self.replayed_commands} replayed commands, "
                f"{self.matched} identical")
        if self.changed:
            head += f"; changed {self.changed}"
        if self.identical:
            return head + " - bit-identical"
        assert self.first_divergence is not None
        return head + "\n" + self.first_divergence.describe()


def _fields(decoder: Any, msg: Any) -> dict[str, Any] | None:
    reject, frame = decoder.decode(msg)
    if frame is None:
        return {"reject": reject.name}
    return {"counter_echo": frame.counter_echo, "current1_a": frame.current1_a,
            "current2_a": frame.current2_a, "mode": frame.mode.name, "alive": frame.alive}


def _contract_from_log(reader: Any) -> Any:
    from bridge.contract import load_contract

    text = reader.dbc_text()
    if text is None:
        return load_contract()
    fd, tmp = tempfile.mkstemp(suffix=".dbc")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        return load_contract(dbc_path=tmp)
    finally:
        os.unlink(tmp)


def _recorded_config(reader: Any) -> tuple[ControllerConfig, str]:
    meta = reader.run_metadata()
    raw = meta.get(METADATA_KEY)
    if raw is None:
        return ControllerConfig(), "defaults (the log has no controller configuration)"
    try:
        data = json.loads(raw) if isinstance(raw, str) else raw
        return config_from_mapping(data), "log metadata"
    except (ValueError, TypeError) as err:
        raise ControllerOperationError(f"the log's controller configuration is unreadable: {err}") from err


def _dedupe(frames: list[Any]) -> list[Any]:
    out: list[Any] = []
    seen: set[tuple[float, bytes]] = set()
    for msg in frames:
        key = (msg.timestamp, bytes(msg.data))
        if key in seen:
            continue
        seen.add(key)
        out.append(msg)
    return out


def replay_through_controller(path: str | os.PathLike[str], *, config: ControllerConfig | None = None,
                              changes: Mapping[str, Any] | None = None, contract: Any = None,
                              corner: int | None = None) -> ControllerReplayReport:
    """Replay ``path`` through a fresh Controller and compare its commands with the recorded ones.

    config: the configuration to use (default: the one recorded in the log, else defaults);
    changes: settings to change on top of it ("what if", e.g. ``{"K2": 3.0}``);
    contract: default: the DBC attached to the log (else the packaged one); corner: default the
    config's. Raises ControllerOperationError if the log cannot be read or holds no sensor frames;
    ConfigError for a bad change.
    """
    from bridge.codec import Decoder, Encoder
    from bridge.mcap_log import LogReader

    try:
        reader = LogReader(path)
    except Exception as err:
        raise ControllerOperationError(f"cannot read log {os.fspath(path)!r}: {err}") from err
    with reader:
        if config is None:
            config, source = _recorded_config(reader)
        else:
            source = "given"
        if corner is not None:
            config = config.replace(corner=corner)
        changed = dict(changes or {})
        if changed:
            config = config.replace(**changed)
        if contract is None:
            contract = _contract_from_log(reader)
        sensor_id = contract.frame_id("SENSOR", corner=config.corner)
        command_id = contract.frame_id("DAMPER_CMD", corner=config.corner)
        sensors_rx: list[Any] = []
        sensors_any: list[Any] = []
        cmds_tx: list[Any] = []
        cmds_any: list[Any] = []
        for direction, msg in reader.frames():
            if msg.arbitration_id == sensor_id and not msg.is_error_frame:
                sensors_any.append(msg)
                if direction == "rx":
                    sensors_rx.append(msg)
            elif msg.arbitration_id == command_id and not msg.is_error_frame:
                cmds_any.append(msg)
                if direction == "tx":
                    cmds_tx.append(msg)
    sensors = _dedupe(sensors_rx or sensors_any)
    recorded = _dedupe(cmds_tx or cmds_any)
    if not sensors:
        raise ControllerOperationError(
            f"{os.fspath(path)!r} holds no SENSOR frames of corner {config.corner}")

    ctl = Controller(config, contract)
    dec = Decoder(contract)
    enc = Encoder(contract, corner=config.corner)
    check = Decoder(contract)
    check_rec = Decoder(contract)
    timeout_s = config.timeout_periods * config.period_s
    t_last = recorded[-1].timestamp if recorded else sensors[-1].timestamp
    matched = 0
    n_out = 0
    timeouts = 0
    divergence: Divergence | None = None

    def compare(out: Any, sensor_index: int) -> None:
        nonlocal n_out, matched, divergence
        got = ctl.encode(out, enc)
        i = n_out
        n_out += 1
        if divergence is not None:
            return
        exp = recorded[i] if i < len(recorded) else None
        if exp is not None and bytes(exp.data) == bytes(got.data):
            matched += 1
            _fields(check_rec, exp)
            _fields(check, got)
            return
        divergence = Divergence(
            index=i, t_ns=out.t_ns, expected=None if exp is None else bytes(exp.data).hex(),
            got=bytes(got.data).hex(), expected_fields=None if exp is None else _fields(check_rec, exp),
            got_fields=_fields(check, got), sensor_index=sensor_index, cause=out.cause)

    deadline = math.inf
    for k, msg in enumerate(sensors):
        ts = msg.timestamp
        while deadline < ts:
            timeouts += 1
            out = ctl.on_timeout(int(deadline * 1e9))
            deadline += config.period_s
            if out is not None:
                compare(out, k - 1)
        reject, frame = dec.decode(msg)
        out = ctl.on_sensor(reject, frame, int(ts * 1e9))
        if out is not None:
            deadline = ts + timeout_s
            compare(out, k)
    while deadline <= t_last:
        timeouts += 1
        out = ctl.on_timeout(int(deadline * 1e9))
        deadline += config.period_s
        if out is not None:
            compare(out, len(sensors) - 1)
    if divergence is None and n_out < len(recorded):
        exp = recorded[n_out]
        divergence = Divergence(index=n_out, t_ns=int(exp.timestamp * 1e9), expected=bytes(exp.data).hex(),
                                got=None, expected_fields=_fields(check_rec, exp), got_fields=None,
                                sensor_index=len(sensors) - 1, cause="missing")
    return ControllerReplayReport(
        path=os.fspath(path), sensor_frames=len(sensors), timeouts=timeouts, recorded_commands=len(recorded),
        replayed_commands=n_out, matched=matched, identical=divergence is None and n_out == len(recorded),
        first_divergence=divergence, config=config, config_source=source, changed=changed,
        final_state=ctl.state.name)


__all__ = ["METADATA_KEY", "ControllerReplayReport", "Divergence", "config_metadata",
           "replay_through_controller"]
