"""The RecordSink Protocol (``bridge.mcap_log.sink``): the recorder and every stand-in satisfy it.

A static check would need a type checker; here every Protocol member is looked up on each class:
methods must exist on the class itself (no ``__getattr__`` forwarding anywhere in its MRO) with the
Protocol's parameters (names, kinds, defaults), and ``dropped`` must be a property.
"""

from __future__ import annotations

import inspect
import queue
import uuid
from typing import Any

import pytest

from bridge.mcap_log import Recorder, RecordSink
from bridge.vocab import ControllerEventKind
from rig.sinks import SINK_METHODS, IdleHint, QueueRecorder, RecorderDrain, TeeRecorder

SINKS = [Recorder, QueueRecorder, TeeRecorder, IdleHint]


def _members() -> dict[str, Any]:
    return {k: v for k, v in vars(RecordSink).items()
            if not k.startswith("_") and (callable(v) or isinstance(v, property))}


def _params(fn: Any) -> list[tuple[str, Any, Any]]:
    return [(p.name, p.kind, p.default) for p in inspect.signature(fn).parameters.values()]


def test_protocol_members_are_the_documented_ones() -> None:
    assert set(_members()) == {*SINK_METHODS, "wake", "dropped"}
    assert isinstance(vars(RecordSink)["dropped"], property)


@pytest.mark.parametrize("cls", SINKS, ids=lambda c: c.__name__)
def test_sink_implements_every_member_with_the_protocol_signature(cls: type) -> None:
    assert not any("__getattr__" in vars(k) for k in cls.__mro__), f"{cls.__name__} forwards via __getattr__"
    for name, member in _members().items():
        assert hasattr(cls, name), f"{cls.__name__} lacks {name}"
        got = inspect.getattr_static(cls, name)
        if isinstance(member, property):
            assert isinstance(got, property), f"{cls.__name__}.{name} must be a property"
            continue
        assert callable(got), f"{cls.__name__}.{name} is not a method"
        assert _params(got) == _params(member), (
            f"{cls.__name__}.{name}{inspect.signature(got)} differs from RecordSink.{name}"
            f"{inspect.signature(member)}")


class _Log:
    """A sink that keeps every call (and satisfies RecordSink)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...], dict[str, Any]]] = []

    def _keep(self, name: str, *args: Any, **kwargs: Any) -> None:
        self.calls.append((name, args, kwargs))

    def frame(self, msg: Any, direction: str = "rx") -> None:
        self._keep("frame", msg, direction)

    def sensor(self, t_ns: int, frame: Any) -> None:
        self._keep("sensor", t_ns, frame)

    def command(self, t_ns: int, frame: Any) -> None:
        self._keep("command", t_ns, frame)

    def status(self, t_ns: int, frame: Any) -> None:
        self._keep("status", t_ns, frame)

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        self._keep("plant_state", t_ns, **fields)

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        self._keep("controller_state", t_ns, **fields)

    def event(self, t_ns: int, level: Any, source: str, text: str) -> None:
        self._keep("event", t_ns, level, source, text)

    def controller_event(self, t_ns: int, kind: ControllerEventKind, counter: int, text: str) -> None:
        self._keep("controller_event", t_ns, kind, counter, text)

    def wake(self) -> None:
        self._keep("wake")

    @property
    def dropped(self) -> int:
        return 7


class _Tap:
    def __init__(self) -> None:
        self.wakes = 0

    def wake(self) -> None:
        self.wakes += 1


class _Live:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def plant(self, t_ns: int, **fields: Any) -> None:
        self.calls.append("plant")

    def controller(self, t_ns: int, **fields: Any) -> None:
        self.calls.append("controller")

    def event(self, t_ns: int, level: str, source: str, text: str) -> None:
        self.calls.append("event")


def _feed(sink: Any) -> None:
    sink.frame("MSG", "tx")
    sink.sensor(1, "S")
    sink.command(2, "C")
    sink.status(3, "T")
    sink.plant_state(4, y_m=0.1)
    sink.controller_state(5, u1=0.2)
    sink.event(6, "INFO", "test", "text")
    sink.controller_event(7, ControllerEventKind.SUPERSEDED, 9, "superseded")


EXPECTED = [("frame", ("MSG", "tx"), {}), ("sensor", (1, "S"), {}), ("command", (2, "C"), {}),
            ("status", (3, "T"), {}), ("plant_state", (4,), {"y_m": 0.1}),
            ("controller_state", (5,), {"u1": 0.2}), ("event", (6, "INFO", "test", "text"), {}),
            ("controller_event", (7, ControllerEventKind.SUPERSEDED, 9, "superseded"), {})]


def test_idle_hint_sends_wake_to_the_tap_and_the_rest_to_the_recorder() -> None:
    log, tap = _Log(), _Tap()
    hint = IdleHint(log, tap)  # type: ignore[arg-type]
    _feed(hint)
    hint.wake()
    assert log.calls == EXPECTED and tap.wakes == 1 and hint.dropped == 7


def test_tee_recorder_records_everything_and_shows_state_and_events() -> None:
    log, live = _Log(), _Live()
    tee = TeeRecorder(log, live)  # type: ignore[arg-type]
    _feed(tee)
    tee.wake()
    assert log.calls == [*EXPECTED, ("wake", (), {})] and tee.dropped == 7
    assert live.calls == ["plant", "controller", "event"]


def test_queue_recorder_through_the_drain_reaches_the_recorder_in_order() -> None:
    q: queue.Queue[Any] = queue.Queue()
    qrec = QueueRecorder(q, batch=3)  # type: ignore[arg-type]
    _feed(qrec)
    qrec.wake()  # a no-op: batches go out by size and age
    qrec.flush()
    log = _Log()
    drain = RecorderDrain(q, log)  # type: ignore[arg-type]
    drain.stop()
    assert log.calls == EXPECTED and drain.items == len(EXPECTED) and qrec.dropped == 0


def test_queue_recorder_counts_a_batch_it_cannot_queue() -> None:
    q: queue.Queue[Any] = queue.Queue(maxsize=1)
    qrec = QueueRecorder(q, batch=2)  # type: ignore[arg-type]
    for k in range(4):
        qrec.event(k, "INFO", "test", uuid.uuid4().hex)
    assert qrec.dropped == 2
