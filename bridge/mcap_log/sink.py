"""The :class:`RecordSink` Protocol: what a recorder offers to the loops that feed it.

The plant node, the controller loop and the rig's bus tap write into a sink; the
:class:`bridge.mcap_log.Recorder` is one, and so is every stand-in (the rig's queue recorder of a
spawned process, its tee to a live Rerun view, its idle-hint wrapper). Each implements these
methods explicitly; nothing forwards through ``__getattr__``.

Timestamps are integer nanoseconds (``t_ns``), as in MCAP. Every method is non-blocking and never
raises for a full queue: a message that cannot be queued is counted in :attr:`RecordSink.dropped`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import can

    from bridge.codec import DamperCommandFrame, SensorFrame, StatusFrame
    from bridge.vocab import ControllerEventKind

__all__ = ["RecordSink"]


@runtime_checkable
class RecordSink(Protocol):
    """A destination for raw frames, decoded signals, plant/controller state and events.

    Method names are stable: other packages type their ``recorder`` parameters against them.
    """

    def frame(self, msg: can.Message, direction: str = "rx") -> None:
        """Queue a raw CAN frame; ``msg.timestamp`` (s) is the time recorded, ``direction`` rx/tx."""
        ...

    def sensor(self, t_ns: int, frame: SensorFrame) -> None:
        """Queue a decoded SENSOR frame stamped ``t_ns`` (ns)."""
        ...

    def command(self, t_ns: int, frame: DamperCommandFrame) -> None:
        """Queue a decoded DAMPER_CMD frame stamped ``t_ns`` (ns)."""
        ...

    def status(self, t_ns: int, frame: StatusFrame) -> None:
        """Queue a decoded CTRL_STATUS frame stamped ``t_ns`` (ns)."""
        ...

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        """Queue a plant state (fields of ``mrhil.PlantState``, SI: y_m, z_mps, x_m, ...)."""
        ...

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        """Queue a controller state (fields of ``mrhil.ControllerState``, SI)."""
        ...

    def event(self, t_ns: int, level: str | int, source: str, text: str) -> None:
        """Queue a log event; ``level`` is a name (``"info"``) or a ``logging`` level number."""
        ...

    def controller_event(self, t_ns: int, kind: ControllerEventKind, counter: int, text: str) -> None:
        """Queue a typed controller event (e.g. a superseded output) for alive counter ``counter``."""
        ...

    def wake(self) -> None:
        """Hint that the caller is idle now: queued work may be done straight away. Never raises."""
        ...

    @property
    def dropped(self) -> int:
        """Messages dropped because a queue was full or the sink had stopped."""
        ...
