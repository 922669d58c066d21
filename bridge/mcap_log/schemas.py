"""MCAP topics and their protobuf message classes.

The ``.proto`` sources (``mrhil.proto``, ``foxglove/Log.proto``) are the schema of record; the
``*_pb2.py`` modules beside them are generated from them at development time with::

    .venv/bin/python -m grpc_tools.protoc -I bridge/mcap_log \\
        -I .venv/lib/python3.11/site-packages/grpc_tools/_proto \\
        --python_out=bridge/mcap_log --pyi_out=bridge/mcap_log \\
        bridge/mcap_log/mrhil.proto bridge/mcap_log/foxglove/Log.proto

(``grpcio-tools`` is a development tool, not a dependency; its bundled protoc must emit gencode no
newer than the ``protobuf`` floor pinned in ``pyproject.toml``: libprotoc 35.1 -> gencode 7.35.1.)
``mrhil.ControllerEvent.Kind`` mirrors :class:`bridge.vocab.ControllerEventKind` name for name.

Every channel is protobuf-encoded with the full ``FileDescriptorSet`` as its schema, so Rerun,
Foxglove and PlotJuggler decode it without help.
"""

from __future__ import annotations

from typing import Any, Final

from google.protobuf.message import Message as ProtoMessage

try:
    from bridge.mcap_log import mrhil_pb2
    from bridge.mcap_log.foxglove import Log_pb2
except Exception as _err:  # protobuf's VersionError: runtime older than the gencode
    import google.protobuf as _pb

    raise ImportError(
        f"bridge.mcap_log's generated protobuf code needs protobuf >= 7.35 "
        f"(installed {_pb.__version__}): {_err}"
    ) from _err

TOPIC_CAN_RX: Final = "/can/rx"
TOPIC_CAN_TX: Final = "/can/tx"
TOPIC_SENSOR: Final = "/decoded/sensor"
TOPIC_COMMAND: Final = "/decoded/command"
TOPIC_STATUS: Final = "/decoded/status"
TOPIC_PLANT: Final = "/plant/state"
TOPIC_CONTROLLER: Final = "/controller/state"
TOPIC_CONTROLLER_EVENTS: Final = "/controller/events"
TOPIC_EVENTS: Final = "/events"

RAW_TOPICS: Final = (TOPIC_CAN_RX, TOPIC_CAN_TX)

CanFrame: Any = mrhil_pb2.CanFrame
SensorSignals: Any = mrhil_pb2.SensorSignals
DamperCommand: Any = mrhil_pb2.DamperCommand
StatusSignals: Any = mrhil_pb2.StatusSignals
PlantState: Any = mrhil_pb2.PlantState
ControllerState: Any = mrhil_pb2.ControllerState
ControllerEvent: Any = mrhil_pb2.ControllerEvent
Log: Any = Log_pb2.Log
Direction: Any = mrhil_pb2.Direction

#: topic -> protobuf message class, in the order channels are registered.
TOPICS: Final[dict[str, type[ProtoMessage]]] = {
    TOPIC_CAN_RX: CanFrame,
    TOPIC_CAN_TX: CanFrame,
    TOPIC_SENSOR: SensorSignals,
    TOPIC_COMMAND: DamperCommand,
    TOPIC_STATUS: StatusSignals,
    TOPIC_PLANT: PlantState,
    TOPIC_CONTROLLER: ControllerState,
    TOPIC_EVENTS: Log,
    TOPIC_CONTROLLER_EVENTS: ControllerEvent,
}

#: protobuf full name -> message class (for decoding what we wrote).
CLASSES_BY_NAME: Final[dict[str, type[ProtoMessage]]] = {
    cls.DESCRIPTOR.full_name: cls for cls in TOPICS.values()
}

#: event level names (case-insensitive) -> foxglove.Log.Level value.
LOG_LEVELS: Final[dict[str, int]] = {
    "unknown": 0,
    "debug": 1,
    "info": 2,
    "warning": 3,
    "warn": 3,
    "error": 4,
    "fatal": 5,
    "critical": 5,
}


def log_level(level: object) -> int:
    """Map ``"info"``/``"WARNING"``/``logging.ERROR``/a foxglove level int to a ``foxglove.Log.Level``."""
    if isinstance(level, str):
        return LOG_LEVELS.get(level.lower(), 0)
    if isinstance(level, int):
        if 0 <= level <= 5:
            return level
        # Python logging levels: 10 DEBUG, 20 INFO, 30 WARNING, 40 ERROR, 50 CRITICAL
        return min(5, max(0, level // 10))
    return 0
