"""Queue items of the recorders and their conversion to ``(topic, wall ns, sim ns, protobuf)``.

An item is a small tuple whose first element is one of the kinds below; the in-process
:class:`~bridge.mcap_log.Recorder`'s writer thread and the recorder process
(:mod:`bridge.mcap_log.recproc`) convert the same items with :func:`convert`, on their own
:class:`~bridge.mcap_log.timebase.SimClock`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from google.protobuf.descriptor import FieldDescriptor

from bridge.mcap_log import schemas as S
from bridge.mcap_log.timebase import SimClock

# queue item kinds
RAW, SENSOR, COMMAND, STATUS, PLANT, CTRL, EVENT, CTRL_EVENT = range(8)


def _field_converters(cls: Any) -> dict[str, Callable[[Any], Any]]:
    """Per-field coercions so enums, numpy scalars and bools land in protobuf fields cleanly."""
    out: dict[str, Callable[[Any], Any]] = {}
    for field in cls.DESCRIPTOR.fields:
        if field.type == FieldDescriptor.TYPE_STRING:
            out[field.name] = lambda v: v if isinstance(v, str) else str(getattr(v, "name", v))
        elif field.type == FieldDescriptor.TYPE_BOOL:
            out[field.name] = bool
        elif field.type in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
            out[field.name] = float
        elif field.type == FieldDescriptor.TYPE_BYTES:
            out[field.name] = bytes
        else:
            out[field.name] = int
    return out


_CONVERTERS = {cls: _field_converters(cls) for cls in S.TOPICS.values()}


def build(cls: Any, t_ns: int, fields: Mapping[str, Any]) -> Any:
    conv = _CONVERTERS[cls]
    unknown = set(fields) - conv.keys()
    if unknown:
        raise TypeError(f"unknown field(s) {sorted(unknown)} for {cls.DESCRIPTOR.full_name}")
    kwargs = {name: conv[name](value) for name, value in fields.items() if value is not None}
    kwargs["timestamp_ns"] = t_ns
    return cls(**kwargs)


def with_sim(proto: Any, sim_ns: int | None) -> Any:
    """``proto`` with its ``sim_time_ns`` set (left absent for None)."""
    if sim_ns is not None:
        proto.sim_time_ns = int(sim_ns)
    return proto


def convert(item: tuple[Any, ...], clock: SimClock) -> tuple[str, int, int | None, Any]:
    """A queue item -> ``(topic, wall ns, simulated ns or None, protobuf)``; the protobuf's
    ``sim_time_ns`` is set where the simulated time is known (``foxglove.Log`` has none)."""
    kind = item[0]
    if kind == RAW:
        (_, direction, ts, aid, ext, dlc, data, fd, err, rtr, brs, esi, chan) = item
        t_ns = round(ts * 1e9)
        tx = direction == "tx"
        proto = S.CanFrame(
            timestamp_ns=t_ns,
            id=aid,
            is_extended=ext,
            dlc=dlc,
            data=data,
            is_fd=fd,
            is_error=err,
            is_remote=rtr,
            bitrate_switch=brs,
            error_state_indicator=esi,
            direction=S.Direction.Value("TX" if tx else "RX"),
            channel="" if chan is None else str(chan),
        )
        sim = clock.at_wall(t_ns)
        return (S.TOPIC_CAN_TX if tx else S.TOPIC_CAN_RX), t_ns, sim, with_sim(proto, sim)
    if kind == SENSOR:
        _, t_ns, f = item
        fields = {
            "corner": f.corner,
            "counter": f.counter,
            "displacement_m": f.displacement_m,
            "velocity_mps": f.velocity_mps if f.velocity_mps is not None else float("nan"),
            "velocity_valid": f.velocity_valid,
            "alive": f.alive,
            "sim_time_ns": clock.sample(int(f.corner), int(f.counter), int(t_ns)),
        }
        return S.TOPIC_SENSOR, t_ns, fields["sim_time_ns"], build(S.SensorSignals, t_ns, fields)
    if kind == COMMAND:
        _, t_ns, f = item
        fields = {
            "corner": f.corner,
            "counter_echo": f.counter_echo,
            "current1_a": f.current1_a,
            "current2_a": f.current2_a,
            "mode": f.mode,
            "alive": f.alive,
            "sim_time_ns": clock.sample(int(f.corner), int(f.counter_echo), int(t_ns), note=False),
        }
        return S.TOPIC_COMMAND, t_ns, fields["sim_time_ns"], build(S.DamperCommand, t_ns, fields)
    if kind == STATUS:
        _, t_ns, f = item
        fields = {
            "kind": f.kind,
            "corner": f.corner,
            "state": f.state,
            "faults": f.faults,
            "overruns": f.overruns,
            "alive": f.alive,
            "sim_time_ns": clock.at_wall(int(t_ns)),
        }
        return S.TOPIC_STATUS, t_ns, fields["sim_time_ns"], build(S.StatusSignals, t_ns, fields)
    if kind == PLANT:
        _, t_ns, fields = item
        sim = fields.get("sim_time_ns")
        if sim is not None:
            sim = clock.plant(int(fields.get("corner") or 0), int(t_ns), int(sim))
        return S.TOPIC_PLANT, t_ns, sim, build(S.PlantState, t_ns, fields)
    if kind == CTRL:
        _, t_ns, fields = item
        counter = fields.get("counter")
        sim = fields.get("sim_time_ns")
        if counter is not None and sim is None:
            sim = clock.sample(int(fields.get("corner") or 0), int(counter), int(t_ns))
            fields = {**fields, "sim_time_ns": sim}
        return S.TOPIC_CONTROLLER, t_ns, sim, build(S.ControllerState, t_ns, fields)
    if kind == EVENT:
        _, t_ns, level, source, text = item
        log = S.Log(level=S.log_level(level), message=str(text), name=str(source))
        sim = clock.at_wall(int(t_ns))
        log.timestamp.seconds, log.timestamp.nanos = divmod(clock.stamp(int(t_ns), sim)[0], 1_000_000_000)
        return S.TOPIC_EVENTS, int(t_ns), sim, log
    if kind == CTRL_EVENT:
        _, t_ns, ev_kind, counter, text = item
        event = S.ControllerEvent(
            timestamp_ns=int(t_ns), kind=int(ev_kind), counter=int(counter), text=str(text)
        )
        sim = clock.sample(None, int(counter), int(t_ns), note=False)
        return S.TOPIC_CONTROLLER_EVENTS, int(t_ns), sim, with_sim(event, sim)
    raise ValueError(f"unknown queue item kind {kind!r}")
