"""MCAP logging: protobuf schemas, the :class:`Recorder`, the :class:`LogReader` and :func:`recover`.

The :class:`RecordSink` Protocol (:mod:`bridge.mcap_log.sink`) is what the recorder and its stand-ins offer.
:class:`RecorderProcess` (:mod:`bridge.mcap_log.procsink`) records from a separate process that reads
the bus on its own socket; :func:`open_recorder` picks it where another process can see the bus.

Topics (see :mod:`bridge.mcap_log.schemas`): ``/can/rx`` and ``/can/tx`` (``mrhil.CanFrame``),
``/decoded/sensor``, ``/decoded/command``, ``/decoded/status``, ``/plant/state``,
``/controller/state``, ``/controller/events`` (``mrhil.ControllerEvent``) and ``/events``
(``foxglove.Log``).
"""

from bridge.mcap_log.errors import LogError, LogInitializationError, LogOperationError, LogTimeoutError
from bridge.mcap_log.procsink import RecorderProcess, open_recorder
from bridge.mcap_log.reader import ControllerEventRecord, LogMessage, LogReader, read_log, to_can_message
from bridge.mcap_log.recorder import Recorder
from bridge.mcap_log.recover import RecoveryReport, recover
from bridge.mcap_log.sink import RecordSink

__all__ = [
    "ControllerEventRecord",
    "LogError",
    "LogInitializationError",
    "LogMessage",
    "LogOperationError",
    "LogReader",
    "LogTimeoutError",
    "RecordSink",
    "Recorder",
    "RecorderProcess",
    "RecoveryReport",
    "open_recorder",
    "read_log",
    "recover",
    "to_can_message",
]
