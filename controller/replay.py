"""Replay mode 2: feed a recorded run's sensor frames through the controller, offline, and compare.

The log (an MCAP written by ``bridge.mcap_log.Recorder``) holds the raw frames the controller saw
(``/can/rx``) and sent (``/can/tx``). Replaying:

1. take this corner's SENSOR frames in log order, with their recorded (kernel) timestamps, and
   this corner's recorded DAMPER_CMD frames;
2. run a fresh ``Controller`` (the recorded configuration, from the log's metadata key
   ``controller``, optionally with changed settings: "what if") in simulated time - each frame at
   its recorded timestamp - with ``on_timeout`` calls where the live loop made them. Those are taken
   from the log itself: the live loop sends from one thread, so the recorded commands are in its
   processing order, and every command in the window after accepted frame k echoes k; the window's
   commands beyond those its frames produce are timeouts (the order of bad events inside a window
   does not change a command's bytes). Where the log cannot tell (a window it does not explain),
   the live loop's deadline rule on the recorded timestamps is used (``t_rx + timeout_periods*T``,
   then every period);
3. encode each output with a fresh ``bridge.codec.Encoder`` and compare the payload bytes with
   the recorded command of the same index, bit for bit. The first divergence is reported (index,
   time, expected vs got bytes and decoded fields).

Logs of ``mrhil hil`` hold segments (metadata ``segments``), each run by a fresh controller with its
own gains; each is replayed the same way with its own fresh controller.

Outputs the live loop did not command because it was behind (``answer_newest``: a newer sensor frame
was already queued) are logged as typed controller events (``mrhil.ControllerEvent`` of kind
``SUPERSEDED`` on ``/controller/events``, with the echoed counter); the replay runs those frames
through its controller too and does not encode them.

Authenticated frames: a log recorded with ``[security] key_file`` (docs/security.md) is replayed
with the run's key (``key_file=`` / ``mrhil replay --controller --key FILE``): a passive
``bridge.secoc.SecureEndpoint`` takes the controller's own recorded AUTH_HELLO frames and the
plant's replies, and only the SENSOR frames it verifies - exactly those the live controller
verified - go through the replayed controller; the payloads compared are the 8 authentic bytes.
Without the key such a log is refused (the replay cannot tell a forged frame the live loop dropped
from a genuine one).

Listen-only logs (``mrhil control --listen-only``): nothing was sent, so the commands compared are
those the live controller computed and recorded without sending (``/controller/state``, mode
LISTEN_ONLY), encoded as the frames it would have sent: the replay shows what it would have done.

Limit: a command whose transmission failed live (TX queue full) was not recorded but did advance
the E2E alive counter; the replay then reports a divergence there.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

from bridge.vocab import ControllerEventKind
from controller.config import ControllerConfig, config_from_mapping
from controller.core import Controller, ControlOutput
from controller.errors import ControllerOperationError

if TYPE_CHECKING:  # bridge.contract / bridge.codec / bridge.mcap_log load cantools and mcap
    import can

    from bridge.codec import DamperCommandFrame, Decoder
    from bridge.contract import Contract
    from bridge.mcap_log import LogReader
    from bridge.secoc import SecureEndpoint

METADATA_KEY = "controller"


def config_metadata(config: ControllerConfig) -> dict[str, Any]:
    """Metadata to pass to ``Recorder(..., metadata=...)`` so that a log can be replayed in mode 2.

    The configuration is stored as strict JSON: a non-finite number (``rate_limit_a_per_s = inf``,
    the "off" value) is written as the string ``"inf"`` / ``"-inf"``, which :func:`_recorded_config`
    reads back as the float; never JSON's invalid ``Infinity``.
    """
    return {METADATA_KEY: _finite_json(config.to_dict()), "K1": config.K1, "K2": config.K2, "q": config.q}


# the float settings of ControllerConfig (where "inf" is read back as the float)
_FLOAT_KEYS = frozenset(f.name for f in dataclasses.fields(ControllerConfig) if f.type in ("float", float))
_NON_FINITE = {"inf": math.inf, "-inf": -math.inf, "Infinity": math.inf, "-Infinity": -math.inf}


def _finite_json(value: Any) -> Any:
    """``value`` with each infinite float as the string "inf"/"-inf" (NaN is not a valid setting)."""
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if isinstance(value, dict):
        return {k: _finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_json(v) for v in value]
    return value


def _from_finite_json(data: Mapping[str, Any]) -> dict[str, Any]:
    """The inverse of :func:`_finite_json` on a configuration's float settings."""
    out = dict(data)
    for key, value in data.items():
        if isinstance(value, str) and value in _NON_FINITE and key in _FLOAT_KEYS:
            out[key] = _NON_FINITE[value]
    return out


@dataclass
class Divergence:
    """The first command that differs (``expected``/``got`` are payload hex, or None if missing)."""

    index: int
    t_ns: int  # the command's time on the log's frame clock (ns; wall time since the epoch, usually)
    expected: str | None
    got: str | None
    expected_fields: dict[str, Any] | None
    got_fields: dict[str, Any] | None
    sensor_index: int
    cause: str
    t_s: float | None = None  # seconds since the log's first frame
    sim_time_s: float | None = None  # simulated time of the sensor sample it answers, where the log has it

    def describe(self) -> str:
        when = "t = ?" if self.t_s is None else f"t = {self.t_s:.6f} s after the log start"
        if self.sim_time_s is not None:
            when += f", simulated t = {self.sim_time_s:.6f} s"
        return (f"first divergence at command #{self.index} ({when}, after sensor frame "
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
    segments: list[str] = field(default_factory=list)
    superseded: int = 0

    def summary(self) -> str:
        head = (f"{self.path}: {self.sensor_frames} sensor frames, {self.timeouts} timeouts, "
                f"{self.recorded_commands} recorded / {self.replayed_commands} replayed commands, "
                f"{self.matched} identical")
        if self.superseded:
            head += f", {self.superseded} superseded (not commanded live)"
        if len(self.segments) > 1:
            head += f"; segments {', '.join(self.segments)}"
        if self.changed:
            head += f"; changed {self.changed}"
        if self.identical:
            return head + " - bit-identical"
        assert self.first_divergence is not None
        return head + "\n" + self.first_divergence.describe()


def _fields(decoder: Decoder, msg: can.Message) -> dict[str, Any] | None:
    """The decoded fields of a DAMPER_CMD frame (for a divergence report), or its rejection."""
    reject, decoded = decoder.decode(msg)
    if decoded is None:
        return {"reject": reject.name}
    frame = cast("DamperCommandFrame", decoded)  # only DAMPER_CMD frames are compared
    return {"counter_echo": frame.counter_echo, "current1_a": frame.current1_a,
            "current2_a": frame.current2_a, "mode": frame.mode.name, "alive": frame.alive}


def _contract_from_log(reader: LogReader) -> Contract:
    """The contract of the DBC attached to the log (the packaged one if none is attached)."""
    from bridge.contract import load_contract

    text = reader.dbc_text()
    return load_contract() if text is None else load_contract(dbc_text=text)


def _recorded_config(reader: LogReader) -> tuple[ControllerConfig, str]:
    meta = reader.run_metadata()
    raw = meta.get(METADATA_KEY)
    if raw is None:
        return ControllerConfig(), "defaults (the log has no controller configuration)"
    try:
        data = json.loads(raw) if isinstance(raw, str) else raw
        return config_from_mapping(_from_finite_json(data)), "log metadata"
    except (ValueError, TypeError) as err:
        raise ControllerOperationError(f"the log's controller configuration is unreadable: {err}") from err


def _dedupe(frames: list[can.Message]) -> list[can.Message]:
    out: list[can.Message] = []
    seen: set[tuple[float, bytes]] = set()
    for msg in frames:
        key = (msg.timestamp, bytes(msg.data))
        if key in seen:
            continue
        seen.add(key)
        out.append(msg)
    return out


@dataclass
class _SegmentResult:
    n_out: int = 0
    matched: int = 0
    timeouts: int = 0
    superseded: int = 0
    divergence: Divergence | None = None
    final_state: str = ""


def _echo_groups(recorded: list[can.Message], contract: Contract) -> list[list[int]] | None:
    """Runs of recorded commands by echoed counter: ``[[echo, count], ...]`` in recorded order.

    The live loop sends from one thread, so the recorded order is its processing order; within the
    window after accepted sensor frame k every command echoes k. None if a command does not decode.
    """
    from bridge.codec import DamperCommandFrame, Decoder

    dec = Decoder(contract, max_delta_counter=14)  # tolerate commands missing from the log
    groups: list[list[int]] = []
    for msg in recorded:
        _, frame = dec.decode(msg)
        if frame is None:
            dec.reset()
            _, frame = dec.decode(msg)
        if not isinstance(frame, DamperCommandFrame):
            return None
        echo = frame.counter_echo
        if groups and groups[-1][0] == echo:
            groups[-1][1] += 1
        else:
            groups.append([echo, 1])
    return groups


def _window_starts(sensors: list[can.Message], config: ControllerConfig, contract: Contract) -> list[bool]:
    """Which sensor frames the controller accepts (cause "sensor"). Acceptance depends on the frames
    alone (decode, counter, plausibility), not on timeouts or the safety state, so a first pass
    without timeouts gives the windows of the real one."""
    from bridge.codec import Decoder

    ctl = Controller(config, contract)
    dec = Decoder(contract)
    starts = []
    for msg in sensors:
        reject, frame = dec.decode(msg)
        out = ctl.on_sensor(reject, frame, int(msg.timestamp * 1e9))
        starts.append(out is not None and out.cause == "sensor")
    return starts


_SUPERSEDED_MATCH_NS = 500_000_000  # a superseded-output event and its frame: same counter, this close


def _superseded_events(reader: LogReader) -> list[tuple[int, int]]:
    """``[(t_ns, counter_echo)]`` of the outputs the live loop did not command, in time order."""
    events = reader.controller_events([ControllerEventKind.SUPERSEDED])
    return sorted((ev.t_ns, ev.counter) for ev in events)


def _without_stop_commands(reader: LogReader, recorded: list[can.Message],
                           contract: Contract) -> list[can.Message]:
    """``recorded`` without the fail-safe commands a stopped loop sent (STOPPED events): not outputs
    of the law. Each event drops the last recorded command at or before it (within 0.5 s: the event is
    stamped right after the send) when that command is PASSIVE and echoes the event's counter."""
    from bridge.codec import DamperCommandFrame, Decoder
    from bridge.vocab import DamperMode

    stops = sorted((ev.t_ns, ev.counter) for ev in reader.controller_events([ControllerEventKind.STOPPED]))
    out = list(recorded)
    for t_ns, counter in stops:
        for i in range(len(out) - 1, -1, -1):
            if int(out[i].timestamp * 1e9) > t_ns + _SUPERSEDED_MATCH_NS:
                continue
            _, frame = Decoder(contract).decode(out[i])  # a fresh decoder: this frame on its own
            if (isinstance(frame, DamperCommandFrame) and frame.counter_echo == counter
                    and frame.mode is DamperMode.PASSIVE):
                del out[i]
            break
    return out


def _would_have_sent(reader: LogReader, contract: Contract, corner: int) -> list[can.Message]:
    """A listen-only log's commands: the DAMPER_CMD frames its ``/controller/state`` records (mode
    LISTEN_ONLY, never sent) would have been, encoded in recording order by a fresh Encoder (the
    alive counter as a replay's own), stamped with the record's input time."""
    from bridge.codec import Encoder
    from bridge.mcap_log.schemas import TOPIC_CONTROLLER
    from bridge.vocab import DamperMode

    enc = Encoder(contract, corner=corner)
    out: list[can.Message] = []
    for item in reader.messages(topics=[TOPIC_CONTROLLER]):
        st = item.message
        if int(getattr(st, "corner", 0)) != corner or st.mode not in DamperMode.__members__:
            continue
        msg = enc.damper_command(int(st.counter), float(st.current1_a), float(st.current2_a),
                                 DamperMode[st.mode])
        msg.timestamp = st.timestamp_ns / 1e9
        out.append(msg)
    return out


class _SegmentReplay:
    """One fresh Controller/Encoder/Decoder over one segment's frames (what the live rig restarted).

    Timeouts: ``"recorded"`` - in the window after each accepted frame k, as many as the log holds
    commands echoing k beyond those the frames of the window produce (the order of bad events inside
    a window does not change a command's bytes); windows the log does not explain, and
    ``"deadline"``, fall back to the live loop's deadline rule on the recorded timestamps
    (``t_rx + timeout_periods * period_s``, then every period; seconds).
    """

    def __init__(self, sensors: list[can.Message], recorded: list[can.Message], config: ControllerConfig,
                 contract: Contract, cmd_offset: int, sensor_offset: int, timeouts_from: str,
                 superseded: list[tuple[int, int]]) -> None:
        from bridge.codec import Decoder, Encoder

        self.sensors = sensors
        self.recorded = recorded
        self.period_s = config.period_s
        self.cmd_offset = cmd_offset
        self.sensor_offset = sensor_offset
        self.timeout_s = config.timeout_periods * config.period_s
        self.t_last = recorded[-1].timestamp if recorded else sensors[-1].timestamp
        self.groups = _echo_groups(recorded, contract) if timeouts_from == "recorded" else None
        self.starts = _window_starts(sensors, config, contract) if self.groups is not None else None
        self.ctl = Controller(config, contract)
        self.dec = Decoder(contract)
        self.enc = Encoder(contract, corner=config.corner)
        self.check = Decoder(contract)
        self.check_rec = Decoder(contract)
        self.res = _SegmentResult()
        self.skips = superseded
        self.next_skip = 0
        self.deadline = math.inf
        self.g = -1  # index into groups of the last matched window
        self.window: int | None = None  # the current window's index, None when the log does not explain it
        self.window_outputs = 0

    def compare(self, out: ControlOutput, sensor_index: int) -> None:
        """Encode ``out`` and compare it with the recorded command of the same index."""
        res = self.res
        got = self.ctl.encode(out, self.enc)
        i = res.n_out
        res.n_out += 1
        if res.divergence is not None:
            return
        exp = self.recorded[i] if i < len(self.recorded) else None
        if exp is not None and bytes(exp.data) == bytes(got.data):
            res.matched += 1
            _fields(self.check_rec, exp)  # keep both checkers' alive counters in step
            _fields(self.check, got)
            return
        res.divergence = Divergence(
            index=self.cmd_offset + i, t_ns=out.t_ns, expected=None if exp is None else bytes(exp.data).hex(),
            got=bytes(got.data).hex(), expected_fields=None if exp is None else _fields(self.check_rec, exp),
            got_fields=_fields(self.check, got), sensor_index=self.sensor_offset + sensor_index,
            cause=out.cause)

    def timeout(self, t_s: float, sensor_index: int) -> None:
        self.res.timeouts += 1
        out = self.ctl.on_timeout(int(t_s * 1e9))
        if out is not None:
            self.compare(out, sensor_index)

    def was_superseded(self, out: ControlOutput) -> bool:
        """Consume the next superseded-output event if it is this output's."""
        skips = self.skips
        while self.next_skip < len(skips) and skips[self.next_skip][0] < out.t_ns - _SUPERSEDED_MATCH_NS:
            self.next_skip += 1  # an event of an earlier segment or corner
        if self.next_skip < len(skips):
            t_ev, counter = skips[self.next_skip]
            if counter == out.counter_echo and abs(t_ev - out.t_ns) <= _SUPERSEDED_MATCH_NS:
                self.next_skip += 1
                return True
        return False

    def close_window(self, t_until: float, sensor_index: int) -> None:
        """Inject the timeouts of the current window (recorded count, else the deadline rule)."""
        if self.window is not None and self.groups is not None:
            t = self.deadline
            for _ in range(self.groups[self.window][1] - self.window_outputs):
                self.timeout(t, sensor_index)
                t += self.period_s
            return
        while self.deadline < t_until:
            self.timeout(self.deadline, sensor_index)
            self.deadline += self.period_s

    def _open_window(self, echo: int) -> None:
        """An accepted frame starts a window: find its run of recorded commands (a few groups ahead)."""
        groups = self.groups
        assert groups is not None
        self.window = None
        for j in range(self.g + 1, min(self.g + 6, len(groups))):
            if groups[j][0] == echo:
                self.window = self.g = j
                break
        self.window_outputs = 0

    def run(self) -> _SegmentResult:
        sensors, starts, res = self.sensors, self.starts, self.res
        for k, msg in enumerate(sensors):
            ts = msg.timestamp
            new_window = starts is not None and starts[k]
            if starts is None or new_window or self.window is None:
                self.close_window(ts, k - 1)  # an unexplained window: deadline rule between frames
            reject, frame = self.dec.decode(msg)
            out = self.ctl.on_sensor(reject, frame, int(ts * 1e9))
            if out is None:
                continue
            self.deadline = ts + self.timeout_s
            if self.skips and self.was_superseded(out):
                res.superseded += 1
                self.window = None  # nothing was commanded for it: the next frame follows at once
                continue
            if new_window and self.groups is not None:
                self._open_window(out.counter_echo)
            self.window_outputs += 1
            self.compare(out, k)
        if self.window is not None and self.groups is not None:
            self.close_window(math.inf, len(sensors) - 1)
        else:
            while self.deadline <= self.t_last:
                self.timeout(self.deadline, len(sensors) - 1)
                self.deadline += self.period_s
        if res.divergence is None and res.n_out < len(self.recorded):
            exp = self.recorded[res.n_out]
            res.divergence = Divergence(
                index=self.cmd_offset + res.n_out, t_ns=int(exp.timestamp * 1e9),
                expected=bytes(exp.data).hex(), got=None, expected_fields=_fields(self.check_rec, exp),
                got_fields=None, sensor_index=self.sensor_offset + len(sensors) - 1, cause="missing")
        self.ctl.finish(int(self.t_last * 1e9))
        res.final_state = self.ctl.state.name
        return res


def _replay_segment(sensors: list[can.Message], recorded: list[can.Message], config: ControllerConfig,
                    contract: Contract, cmd_offset: int, sensor_offset: int, timeouts_from: str = "recorded",
                    superseded: list[tuple[int, int]] | None = None) -> _SegmentResult:
    """Replay one segment (see :class:`_SegmentReplay`)."""
    return _SegmentReplay(sensors, recorded, config, contract, cmd_offset, sensor_offset, timeouts_from,
                          superseded or []).run()


def _segments(reader: LogReader, n_sensors: int) -> list[tuple[str, int, dict[str, Any]]]:
    """``[(name, sensor frames, {K1, K2})]`` from the log's ``segments`` metadata (the HIL rig runs a
    fresh controller per segment), else one segment of everything."""
    raw = reader.run_metadata().get("segments")
    try:
        items = json.loads(raw) if isinstance(raw, str) else None
    except ValueError:
        items = None
    if not items or not isinstance(items, list):
        return [("all", n_sensors, {})]
    out = []
    for i, seg in enumerate(items):
        if not isinstance(seg, dict) or "periods" not in seg:
            return [("all", n_sensors, {})]
        gains = {k: float(seg[k]) for k in ("K1", "K2") if k in seg}
        out.append((str(seg.get("name", i)), int(seg["periods"]), gains))
    return out


@dataclass
class _FrameTimes:
    """Where a log's frames sit in time: its first frame (s, on the frames' clock) and the simulated
    time (s) of each SENSOR frame that carries one (``CanFrame.sim_time_ns``), by frame timestamp."""

    first_s: float | None = None
    sim_s: dict[float, float] = field(default_factory=dict)

    def since_start(self, t_ns: int) -> float | None:
        return None if self.first_s is None else t_ns / 1e9 - self.first_s


def _corner_frames(reader: LogReader, contract: Contract, corner: int, secure: SecureEndpoint | None = None
                   ) -> tuple[list[can.Message], list[can.Message], _FrameTimes]:
    """``(sensors, commands, times)`` of ``corner`` in log order, duplicates removed: the frames the
    controller received (``/can/rx``) and sent (``/can/tx``), else those seen in either direction.
    With ``secure`` (a passive controller endpoint) the security frames go to it in log order and
    only the SENSOR frames it verifies are kept (their authentic 8 bytes)."""
    from bridge.mcap_log import to_can_message

    sensor_id = contract.frame_id("SENSOR", corner=corner)
    command_id = contract.frame_id("DAMPER_CMD", corner=corner)
    sensors_rx: list[can.Message] = []
    sensors_any: list[can.Message] = []
    cmds_tx: list[can.Message] = []
    cmds_any: list[can.Message] = []
    times = _FrameTimes()
    for item in reader.messages(topics=["/can/rx", "/can/tx"]):
        raw = item.message
        msg = to_can_message(raw)
        if times.first_s is None or msg.timestamp < times.first_s:
            times.first_s = msg.timestamp
        if secure is not None and msg.arbitration_id in secure.rx_ids:
            secure.handle(msg)
            continue
        if msg.arbitration_id == sensor_id and not msg.is_error_frame:
            if secure is not None and (msg := secure.verify(msg)) is None:
                continue
            if secure is not None and sensors_any and bytes(sensors_any[-1].data) == bytes(msg.data):
                # the plant's resend of its current frame under a new session: the live controller
                # (new, or re-keyed) dropped the first copy, made under a session it no longer had
                sensors_any.pop()
                if sensors_rx and bytes(sensors_rx[-1].data) == bytes(msg.data):
                    sensors_rx.pop()
            sensors_any.append(msg)
            if item.topic == "/can/rx":
                sensors_rx.append(msg)
            if _has_sim_time(raw):
                times.sim_s[msg.timestamp] = raw.sim_time_ns / 1e9
        elif msg.arbitration_id == command_id and not msg.is_error_frame:
            cmds_any.append(msg)
            if item.topic == "/can/tx":
                cmds_tx.append(msg)
    return _dedupe(sensors_rx or sensors_any), _dedupe(cmds_tx or cmds_any), times


def _has_sim_time(frame: Any) -> bool:
    """True if a CanFrame carries its simulated time (schemas before it have no such field)."""
    try:
        return bool(frame.HasField("sim_time_ns"))
    except ValueError:
        return False


def _place(div: Divergence | None, sensors: list[can.Message], times: _FrameTimes) -> None:
    """Fill the divergence's times: seconds since the log start, and the simulated time if recorded."""
    if div is None:
        return
    div.t_s = times.since_start(div.t_ns)
    if 0 <= div.sensor_index < len(sensors):
        div.sim_time_s = times.sim_s.get(sensors[div.sensor_index].timestamp)


def _segment_bounds(lengths: list[int], sensors: list[can.Message], recorded: list[can.Message]
                    ) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Split the sensor frames by segment length (``lengths``, in frames; the last segment takes the
    rest), the recorded commands by the segments' start times: ``([(a, b)], [(a, b)])`` slices."""
    bounds: list[tuple[int, int]] = []
    start = 0
    for i, n in enumerate(lengths):
        stop = len(sensors) if i == len(lengths) - 1 else min(len(sensors), start + n)
        bounds.append((start, stop))
        start = stop
    t_starts = [sensors[a].timestamp if a < len(sensors) else math.inf for a, _ in bounds]
    cmd_bounds: list[tuple[int, int]] = []
    j = 0
    for i in range(len(lengths)):
        t_next = t_starts[i + 1] if i + 1 < len(lengths) else math.inf
        a = j
        while j < len(recorded) and recorded[j].timestamp < t_next:
            j += 1
        cmd_bounds.append((a, j))
    return bounds, cmd_bounds


def replay_through_controller(path: str | os.PathLike[str], *, config: ControllerConfig | None = None,
                              changes: Mapping[str, Any] | None = None, contract: Contract | None = None,
                              corner: int | None = None, key_file: str | os.PathLike[str] | None = None,
                              segment: str | None = None) -> ControllerReplayReport:
    """Replay ``path`` through fresh Controllers and compare their commands with the recorded ones.

    config: the configuration to use (default: the one recorded in the log, else defaults);
    changes: settings to change on top of it ("what if", e.g. ``{"K2": 3.0}``), in every segment;
    contract: default: the DBC attached to the log (else the packaged one); corner: default the
    config's; segment: replay only the segment of this name (logs of ``mrhil hil`` hold segments,
    each run by a fresh controller with its own gains - metadata ``segments``); key_file: the run's
    SecOC key, needed for a log recorded with authenticated frames (see the module docstring).
    Raises ControllerOperationError if the log cannot be read, holds no sensor frames or has no
    such segment, or needs the key; ConfigError for a bad change.
    """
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
            config.replace(**changed)  # validate early
        if contract is None:
            contract = _contract_from_log(reader)
        secure = _replay_endpoint(path, config, contract, key_file)
        sensors, recorded, times = _corner_frames(reader, contract, config.corner, secure)
        recorded = _without_stop_commands(reader, recorded, contract)
        if not recorded and config.listen_only:  # nothing was sent: compare what it would have sent
            recorded = _would_have_sent(reader, contract, config.corner)
        plan = _segments(reader, len(sensors))
        superseded = _superseded_events(reader)
    if not sensors:
        raise ControllerOperationError(
            f"{os.fspath(path)!r} holds no SENSOR frames of corner {config.corner}")
    if segment is not None and segment not in [name for name, _, _ in plan]:
        raise ControllerOperationError(
            f"{os.fspath(path)!r} has no segment {segment!r} (segments: {', '.join(n for n, _, _ in plan)})")

    bounds, cmd_bounds = _segment_bounds([n for _, n, _ in plan], sensors, recorded)
    total = _SegmentResult()
    used = config
    for (name, _, gains), (sa, sb), (ca, cb) in zip(plan, bounds, cmd_bounds, strict=True):
        if segment is not None and name != segment:
            continue
        if sa >= sb:
            continue
        seg_cfg = config.replace(**{**gains, **changed})
        used = seg_cfg
        res = _replay_segment(sensors[sa:sb], recorded[ca:cb], seg_cfg, contract, ca, sa,
                              superseded=superseded)
        total.n_out += res.n_out
        total.matched += res.matched
        total.timeouts += res.timeouts
        total.superseded += res.superseded
        total.final_state = res.final_state
        if total.divergence is None and res.divergence is not None:
            total.divergence = res.divergence
    _place(total.divergence, sensors, times)
    if segment is not None:
        i = [n for n, _, _ in plan].index(segment)
        n_sensors = bounds[i][1] - bounds[i][0]
        n_recorded = cmd_bounds[i][1] - cmd_bounds[i][0]
    else:
        n_sensors, n_recorded = len(sensors), len(recorded)
    return ControllerReplayReport(
        path=os.fspath(path), sensor_frames=n_sensors, timeouts=total.timeouts, recorded_commands=n_recorded,
        replayed_commands=total.n_out, matched=total.matched,
        identical=total.divergence is None and total.n_out == n_recorded, first_divergence=total.divergence,
        config=used, config_source=source, changed=changed, final_state=total.final_state,
        segments=[name for name, _, _ in plan], superseded=total.superseded)


def _replay_endpoint(path: str | os.PathLike[str], config: ControllerConfig, contract: Contract,
                     key_file: str | os.PathLike[str] | None) -> SecureEndpoint | None:
    """The passive SecOC endpoint of a log recorded with authenticated frames (None for one without).

    Raises ControllerOperationError when the log needs the key and none is given, or the key file is
    refused (named, with the reason).
    """
    if config.key_file is None and key_file is None:
        return None
    if key_file is None:
        raise ControllerOperationError(
            f"{os.fspath(path)!r} was recorded with authenticated frames ([security] key_file = "
            f"{config.key_file!r}): give the run's key (--key FILE) so that the replay drops exactly the "
            "frames the live controller did not verify")
    from bridge.secoc import KeyFileError, Role, SecOCError, open_endpoint

    try:
        return open_endpoint(key_file, contract, Role.CONTROLLER, config.corner, passive=True)
    except (KeyFileError, SecOCError) as err:
        raise ControllerOperationError(str(err)) from err


__all__ = ["METADATA_KEY", "ControllerReplayReport", "Divergence", "config_metadata",
           "replay_through_controller"]
