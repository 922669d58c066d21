"""The rig's stand-ins for the recorder; each implements :class:`bridge.mcap_log.RecordSink` explicitly.

* :class:`IdleHint`: the recorder as the embedded controller sees it (its ``wake()`` drains the
  lazy bus tap first);
* :class:`TeeRecorder`: the recorder plus a live Rerun view of the plant/controller state;
* :class:`QueueRecorder`: the recorder of a spawned process, batching calls onto a queue;
* :class:`RecorderDrain`: the rig-side thread moving those batches into the real recorder.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import multiprocessing.queues

    import can

    from bridge.codec import DamperCommandFrame, SensorFrame, StatusFrame
    from bridge.mcap_log import RecordSink
    from bridge.tap import BusTap
    from bridge.views import LiveView
    from bridge.vocab import ControllerEventKind

__all__ = ["ForwardingSink", "IdleHint", "QueueRecorder", "RecorderDrain", "TeeRecorder"]

# the RecordSink methods that carry data (every one but ``wake`` and the ``dropped`` counter)
SINK_METHODS = ("frame", "sensor", "command", "status", "plant_state", "controller_state", "event",
                "controller_event")


class ForwardingSink:
    """A :class:`RecordSink` that passes every call to ``recorder``: the base of the stand-ins that
    change one or two calls (explicit methods, so the Protocol is checked, not ``__getattr__``)."""

    def __init__(self, recorder: RecordSink) -> None:
        self.recorder = recorder

    def frame(self, msg: can.Message, direction: str = "rx") -> None:
        self.recorder.frame(msg, direction)

    def sensor(self, t_ns: int, frame: SensorFrame) -> None:
        self.recorder.sensor(t_ns, frame)

    def command(self, t_ns: int, frame: DamperCommandFrame) -> None:
        self.recorder.command(t_ns, frame)

    def status(self, t_ns: int, frame: StatusFrame) -> None:
        self.recorder.status(t_ns, frame)

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        self.recorder.plant_state(t_ns, **fields)

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        self.recorder.controller_state(t_ns, **fields)

    def event(self, t_ns: int, level: str | int, source: str, text: str) -> None:
        self.recorder.event(t_ns, level, source, text)

    def controller_event(self, t_ns: int, kind: ControllerEventKind, counter: int, text: str) -> None:
        self.recorder.controller_event(t_ns, kind, counter, text)

    def wake(self) -> None:
        self.recorder.wake()

    @property
    def dropped(self) -> int:
        return self.recorder.dropped


class IdleHint(ForwardingSink):
    """The recorder as the embedded controller sees it: its ``wake()`` hint (given right after each
    command) goes to the lazy bus tap, which records the frames queued so far and then wakes the
    recorder's writer; every other call goes to the recorder."""

    def __init__(self, recorder: RecordSink, tap: BusTap) -> None:
        super().__init__(recorder)
        self.tap = tap

    def wake(self) -> None:
        """The controller is idle: the tap records what is queued, then wakes the recorder's writer."""
        self.tap.wake()


class TeeRecorder(ForwardingSink):
    """The recorder, plus a live Rerun view (``bridge.views.LiveView``) of the plant/controller state
    and the events; everything goes to the recorder, the state and events to the view as well."""

    def __init__(self, recorder: RecordSink, live: LiveView) -> None:
        super().__init__(recorder)
        self.live = live

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        self.recorder.plant_state(t_ns, **fields)
        self.live.plant(t_ns, **fields)

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        self.recorder.controller_state(t_ns, **fields)
        self.live.controller(t_ns, **fields)

    def event(self, t_ns: int, level: str | int, source: str, text: str) -> None:
        self.recorder.event(t_ns, level, source, text)
        self.live.event(t_ns, level if isinstance(level, str) else logging.getLevelName(level), source, text)


class QueueRecorder:
    """Stands in for a Recorder in a child process: calls are batched onto ``q`` (non-blocking).

    A batch (a list of ``(method, args, kwargs)``) goes out every ``batch`` calls or ``max_age_s``
    seconds, whichever first (one pickling and pipe write per batch, not per sample); ``flush()``
    sends the rest. A full queue drops the batch and counts its items in :attr:`dropped`.
    """

    def __init__(self, q: multiprocessing.queues.Queue[Any], batch: int = 64,
                 max_age_s: float = 0.05) -> None:
        self.q = q
        self._dropped = 0
        self._batch = int(batch)
        self._max_age_s = float(max_age_s)
        self._buf: list[tuple[Any, ...]] = []
        self._t_first = 0.0

    def _put(self, item: tuple[Any, ...]) -> None:
        buf = self._buf
        now = time.monotonic()
        if not buf:
            self._t_first = now
        buf.append(item)
        if len(buf) >= self._batch or now - self._t_first >= self._max_age_s:
            self.flush()

    def flush(self) -> None:
        """Send the buffered calls now."""
        buf = self._buf
        if not buf:
            return
        self._buf = []
        try:
            self.q.put_nowait(buf)
        except (queue.Full, ValueError, OSError):
            self._dropped += len(buf)

    @property
    def dropped(self) -> int:
        """Calls lost because the queue was full (or closed)."""
        return self._dropped

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        self._put(("plant_state", (t_ns,), fields))

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        self._put(("controller_state", (t_ns,), fields))

    def event(self, t_ns: int, level: str | int, source: str, text: str) -> None:
        self._put(("event", (t_ns, level, source, text), {}))

    def controller_event(self, t_ns: int, kind: ControllerEventKind, counter: int, text: str) -> None:
        self._put(("controller_event", (t_ns, kind, counter, text), {}))

    def sensor(self, t_ns: int, frame: SensorFrame) -> None:
        self._put(("sensor", (t_ns, frame), {}))

    def command(self, t_ns: int, frame: DamperCommandFrame) -> None:
        self._put(("command", (t_ns, frame), {}))

    def status(self, t_ns: int, frame: StatusFrame) -> None:
        self._put(("status", (t_ns, frame), {}))

    def frame(self, msg: can.Message, direction: str = "rx") -> None:
        self._put(("frame", (msg, direction), {}))

    def wake(self) -> None:
        """Nothing to do: batches go out by size and age (a hint per command would mean a pipe write each)."""


class RecorderDrain:
    """Moves QueueRecorder batches into the real recorder, from a thread of the rig."""

    def __init__(self, q: multiprocessing.queues.Queue[Any], recorder: RecordSink) -> None:
        self.q = q
        self.recorder = recorder
        self.items = 0
        self._calls: dict[str, Callable[..., None]] = {name: getattr(recorder, name) for name in SINK_METHODS}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hil-recorder-drain", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        calls = self._calls
        while True:
            try:
                item = self.q.get(timeout=0.05)
            except queue.Empty:
                if self._stop.is_set():
                    return
                continue
            except (EOFError, OSError):
                return
            for name, args, kwargs in item:
                call = calls.get(name)
                if call is not None:
                    call(*args, **kwargs)
                    self.items += 1

    def stop(self) -> None:
        """Stop after the queue is empty; waits at most 30 s."""
        self._stop.set()
        self._thread.join(timeout=30.0)
