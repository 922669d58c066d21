"""The controller under test as the rig runs it: ``controller.loop.ControlLoop`` on its own bus.

:func:`make_control_loop` builds the live loop (raw frames are recorded by the rig's bus tap, so
the loop records only its state and events); :class:`ControllerThread` runs one in a thread of the
rig's process (embedded and vehicle topologies); ``rig.procs`` runs one in a spawned process.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, cast

from rig.errors import RigOperationError
from rig.summary import jsonable

if TYPE_CHECKING:
    from multiprocessing.synchronize import Event as MpEvent

    import can

    from bridge.bus_settings import BusTarget
    from bridge.contract import Contract
    from bridge.mcap_log import RecordSink
    from controller.config import ControllerConfig
    from controller.loop import ControlLoop, LoopMetrics

__all__ = ["ControllerThread", "make_control_loop", "metrics_dict", "run_control_loop"]


def make_control_loop(config: ControllerConfig | Sequence[ControllerConfig], contract: Contract,
                      bus: can.BusABC, recorder: RecordSink) -> ControlLoop:
    """The live controller loop of ``controller.loop`` on an open bus (see :func:`run_control_loop`),
    for one corner or, given one configuration per corner, for each of them.

    Raw frames are recorded by the rig's bus tap, so the loop records only its state and events.
    """
    from controller.loop import ControlLoop

    return ControlLoop(config, contract, bus, recorder=recorder, record_frames=False)


def run_control_loop(loop: ControlLoop, stop_event: threading.Event | MpEvent) -> LoopMetrics:
    """Run the loop until ``stop_event`` (a thread's or a process's Event); returns its metrics."""
    # a multiprocessing Event offers what the loop uses of threading.Event (is_set, wait)
    return loop.run(stop_event=cast("threading.Event", stop_event))


def metrics_dict(metrics: LoopMetrics | None) -> dict[str, Any]:
    """Loop metrics as a JSON-friendly dict (``{}`` for None)."""
    if metrics is None:
        return {}
    return jsonable(metrics.as_dict())


class ControllerThread:
    """One controller instance (1 to 4 corners: one config or one per corner) on its own bus (``spec``,
    SENSOR frames only) in a thread of this process."""

    def __init__(self, config: ControllerConfig | Sequence[ControllerConfig], contract: Contract,
                 spec: BusTarget, recorder: RecordSink) -> None:
        from bridge.bus import open_bus
        from bridge.tap import enlarge_rx_buffer

        self.bus = open_bus(spec, contract=contract, kinds=("SENSOR",))
        enlarge_rx_buffer(self.bus)
        self.loop = make_control_loop(config, contract, self.bus, recorder)
        self.stop_event = threading.Event()
        self.on_failure: threading.Event | None = None  # set when the loop dies
        self.metrics: LoopMetrics | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="hil-controller", daemon=True)

    def _run(self) -> None:
        try:
            self.metrics = run_control_loop(self.loop, self.stop_event)
        except BaseException as err:  # reported by stop()
            self.error = err
            if self.on_failure is not None:
                self.on_failure.set()

    def start(self) -> None:
        """Start the loop's thread."""
        self._thread.start()

    def stop(self) -> dict[str, Any]:
        """Stop the loop (waits at most 30 s) and close its bus; returns its metrics.

        Raises RigOperationError with the loop's exception if it died.
        """
        self.stop_event.set()
        self._thread.join(timeout=30.0)
        self.bus.shutdown()
        if self.error is not None:
            raise RigOperationError(
                f"controller failed: {type(self.error).__name__}: {self.error}") from self.error
        return metrics_dict(self.metrics)
