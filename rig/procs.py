"""The HIL rig with the plant and the controller in separate processes (``multiprocessing`` spawn).

Used for real interfaces (``socketcan:vcan0``; any bus python-can can share between processes). The
plant process runs ``PlantNode`` and obeys ``("run", periods, first_wait_s)`` / ``("stop",)`` on a pipe;
each controller process runs one controller loop until its stop event. Their plant/controller state
and events come back through bounded queues (``QueueRecorder``, one per process, so that a process
killed while writing cannot wedge the others' queue) into the rig's single Recorder.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, cast

from bridge.tap import BusTap, enlarge_rx_buffer
from rig.config import HilConfig, RigMode, Segment, corner_plants
from rig.errors import RigInitializationError, RigOperationError, RigTimeoutError
from rig.sinks import QueueRecorder, RecorderDrain

if TYPE_CHECKING:
    import multiprocessing.connection
    import multiprocessing.context
    import multiprocessing.queues
    import multiprocessing.synchronize

    from bridge.bus_settings import BusTarget
    from bridge.contract import Contract
    from bridge.mcap_log import RecordSink
    from controller.config import ControllerConfig
    from controller.loop import ControlLoop
    from plant_sim.node import PlantConfig
    from plant_sim.vehicle import SensorFault

    Connection = multiprocessing.connection.Connection
    SpawnContext = multiprocessing.context.SpawnContext
    RecordQueue = multiprocessing.queues.Queue[Any]
    MpEvent = multiprocessing.synchronize.Event

__all__ = ["ControllerProcess", "PlantProcess", "run_processes"]

_START_TIMEOUT_S = 180.0  # spawn + imports + JIT load on a loaded 2-core CI machine
_STOP_GRACE_S = 30.0  # a stopped plant reports its segment within this (one lockstep wait at most)


# ----------------------------------------------------------------------------- child entry points
def _plant_main(plant_cfgs: tuple[PlantConfig, ...], faults: tuple[SensorFault, ...], spec: BusTarget,
                mode: RigMode, conn: Connection, rec_q: RecordQueue, stop_now: MpEvent,
                contract: Contract | None) -> None:
    """The plant process: a PlantNode of one core per corner (``plant_cfgs``, sensor ``faults``
    injected) obeying ``("run", periods, first_wait_s)`` / ``("stop",)``; ``stop_now`` (set by the
    rig on SIGTERM/SIGINT) ends a running segment early. ``contract``: the run's (None: the
    packaged DBC)."""
    from bridge.bus import open_bus
    from bridge.contract import load_contract
    from plant_sim.node import PlantNode
    from plant_sim.plant_core import PlantCore

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        contract = contract if contract is not None else load_contract()
        cores = tuple(PlantCore(pc, contract) for pc in plant_cfgs)
        core = cores[0]
        bus = open_bus(spec, contract=contract, kinds=("DAMPER_CMD", "CTRL_STATUS"))
        enlarge_rx_buffer(bus)
        rec = QueueRecorder(rec_q)
        node = PlantNode(plant_cfgs[0], contract, bus, mode=mode, recorder=rec, cores=cores, faults=faults)
    except Exception as err:
        conn.send(("error", f"{type(err).__name__}: {err}"))
        return
    conn.send(("ready", os.getpid()))
    try:
        while True:
            cmd = conn.recv()
            if cmd[0] == "run":
                t0 = core.t_s
                for c in cores:
                    c.resync()
                try:
                    node.run(periods=int(cmd[1]), first_wait_s=cmd[2],
                             stop_event=cast("threading.Event", stop_now))
                except Exception as err:
                    rec.flush()
                    conn.send(("error", f"{type(err).__name__}: {err}"))
                    continue
                rec.flush()
                conn.send(("done", t0, core.t_s, node.metrics.as_dict()))
            else:
                break
    finally:
        rec.flush()
        bus.shutdown()


class _StopWithFailSafe:
    """The controller process's stop event: when the rig asked for a fail-safe stop (``fail_safe``
    set before ``stop``), the loop's last command is the fail-safe one (``fail_safe_on_stop``)."""

    def __init__(self, stop: MpEvent, fail_safe: MpEvent, loop: ControlLoop) -> None:
        self._stop, self._fail_safe, self._loop = stop, fail_safe, loop

    def is_set(self) -> bool:
        if not self._stop.is_set():
            return False
        if self._fail_safe.is_set():
            self._loop.fail_safe_on_stop = True
        return True

    def wait(self, timeout: float | None = None) -> bool:
        self._stop.wait(timeout)
        return self.is_set()


def _controller_main(ccfgs: tuple[ControllerConfig, ...], spec: BusTarget, ready: MpEvent, stop: MpEvent,
                     rec_q: RecordQueue, conn: Connection, fail_safe: MpEvent,
                     contract: Contract | None) -> None:
    """A controller process: one loop serving the corners of ``ccfgs`` until ``stop``; sends
    ``("done", metrics)`` or ``("error", text)``. ``fail_safe`` set before ``stop``: the loop's last
    command is the fail-safe one (SIGTERM/SIGINT of the rig). ``contract``: the run's (None: the
    packaged DBC)."""
    from bridge.bus import open_bus
    from bridge.contract import load_contract
    from controller.core import warm_up
    from rig.control import make_control_loop, metrics_dict, run_control_loop

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        contract = contract if contract is not None else load_contract()
        for ccfg in ccfgs:
            warm_up(contract, ccfg)
        bus = open_bus(spec, contract=contract, kinds=("SENSOR",))
        enlarge_rx_buffer(bus)
        rec = QueueRecorder(rec_q)
        loop = make_control_loop(ccfgs, contract, bus, rec)
    except Exception as err:
        conn.send(("error", f"{type(err).__name__}: {err}"))
        ready.set()
        return
    ready.set()
    try:
        metrics = run_control_loop(loop, cast("MpEvent", _StopWithFailSafe(stop, fail_safe, loop)))
        rec.flush()
        conn.send(("done", metrics_dict(metrics)))
    except Exception as err:
        rec.flush()
        conn.send(("error", f"{type(err).__name__}: {err}"))
    finally:
        bus.shutdown()


# ----------------------------------------------------------------------------- parent-side handles
class PlantProcess:
    """The plant node (one core per corner of ``plant_cfgs``) in a spawned process."""

    def __init__(self, ctx: SpawnContext, plant_cfgs: PlantConfig | tuple[PlantConfig, ...], spec: BusTarget,
                 mode: RigMode, rec_q: RecordQueue, faults: tuple[SensorFault, ...] = (),
                 contract: Contract | None = None) -> None:
        if not isinstance(plant_cfgs, tuple):
            plant_cfgs = (plant_cfgs,)
        self._conn, child = ctx.Pipe()
        self.stop_now = ctx.Event()
        self.proc = ctx.Process(target=_plant_main,
                                args=(plant_cfgs, faults, spec, mode, child, rec_q, self.stop_now, contract),
                                name="mrhil-plant", daemon=True)
        self.proc.start()
        reply = self._recv(_START_TIMEOUT_S, "start")
        if reply[0] != "ready":
            raise RigInitializationError(f"plant process failed to start: {reply[1]}")

    def _recv(self, timeout_s: float, what: str) -> Any:
        if not self._conn.poll(timeout_s):
            raise RigTimeoutError(f"plant process: no reply to {what} within {timeout_s:g} s")
        return self._conn.recv()

    def start_segment(self, periods: int, first_wait_s: float) -> None:
        self._conn.send(("run", int(periods), float(first_wait_s)))

    def wait_segment(self, timeout_s: float, stop: threading.Event | None = None,
                     ) -> tuple[float, float, dict[str, Any]]:
        """Wait for the running segment's result; ``stop`` set (SIGTERM/SIGINT) ends it early: the
        plant ends the segment at its next period and has ``_STOP_GRACE_S`` to report it."""
        deadline = time.monotonic() + timeout_s
        while stop is not None and not self._conn.poll(0.1) and time.monotonic() < deadline:
            if stop.is_set():
                self.stop_now.set()
                deadline = time.monotonic() + _STOP_GRACE_S
                break
        reply = self._recv(max(0.0, deadline - time.monotonic()), "run")
        if reply[0] != "done":
            raise RigOperationError(f"plant: {reply[1]}")
        return float(reply[1]), float(reply[2]), reply[3]

    def stop(self) -> None:
        try:
            self._conn.send(("stop",))
        except (OSError, BrokenPipeError):
            pass
        self.proc.join(timeout=10.0)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=5.0)


class ControllerProcess:
    """One controller loop (every corner of ``ccfgs``) in a spawned process."""

    def __init__(self, ctx: SpawnContext, ccfgs: ControllerConfig | tuple[ControllerConfig, ...],
                 spec: BusTarget, rec_q: RecordQueue, contract: Contract | None = None) -> None:
        if not isinstance(ccfgs, tuple):
            ccfgs = (ccfgs,)
        self.ready = ctx.Event()
        self.stop_event = ctx.Event()
        self.fail_safe_event = ctx.Event()
        self._conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_controller_main,
                                args=(ccfgs, spec, self.ready, self.stop_event, rec_q, child,
                                      self.fail_safe_event, contract),
                                name="mrhil-control", daemon=True)
        self.proc.start()

    def wait_ready(self, timeout_s: float = _START_TIMEOUT_S) -> None:
        if not self.ready.wait(timeout_s):
            raise RigTimeoutError(f"controller process not ready within {timeout_s:g} s")
        if self._conn.poll(0):
            reply = self._conn.recv()
            if reply[0] == "error":
                raise RigInitializationError(f"controller process failed to start: {reply[1]}")

    def kill(self) -> None:
        """SIGKILL the controller (fault injection)."""
        if self.proc.pid is not None:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.join(timeout=10.0)

    def stop(self, timeout_s: float = 30.0, fail_safe: bool = False) -> dict[str, Any]:
        """Stop the loop and return its metrics; ``fail_safe``: its last command is the fail-safe one."""
        if fail_safe:
            self.fail_safe_event.set()  # before the stop: the child reads it when it sees the stop
        self.stop_event.set()
        metrics: dict[str, Any] = {}
        if self._conn.poll(timeout_s):
            try:
                reply = self._conn.recv()
            except EOFError:
                reply = ("error", "controller process exited without a result")
            if reply[0] == "error":
                self.proc.join(timeout=5.0)
                raise RigOperationError(f"controller: {reply[1]}")
            metrics = reply[1]
        self.proc.join(timeout=10.0)
        if self.proc.is_alive():
            self.proc.terminate()
        return metrics


def run_processes(cfg: HilConfig, contract: Contract, segments: list[Segment], rec: RecordSink,
                  say: Callable[[str], None], stop: threading.Event | None = None) -> dict[str, Any]:
    """The rig with separate processes (see the module docstring); returns the run's result dict.

    Raises RigInitializationError / RigOperationError / RigTimeoutError naming the failing process.
    """
    from bridge.bus import open_bus

    ctx = mp.get_context("spawn")
    rec_q = ctx.Queue(maxsize=1 << 16)
    drain = RecorderDrain(rec_q, rec)
    drains = [drain]
    tap_bus = open_bus(cfg.bus_target, contract=contract, kinds=None)
    tap = BusTap(tap_bus, contract, rec)
    tap.start()
    out: dict[str, Any] = {"controllers": [], "segments": [], "plant": None}
    plant: PlantProcess | None = None
    try:
        say(f"starting the plant process on {cfg.bus} ...")
        plant = PlantProcess(ctx, corner_plants(cfg), cfg.bus_target, cfg.mode, rec_q, cfg.faults, contract)
        for seg in segments:
            if stop is not None and stop.is_set():  # SIGTERM/SIGINT: no further segment
                break
            say(f"segment {seg.name}: {seg.periods} periods, K1 = {seg.controller.K1:g}, "
                f"K2 = {seg.controller.K2:g} (controller process)")
            ctl_q = ctx.Queue(maxsize=1 << 16)
            drains.append(RecorderDrain(ctl_q, rec))
            ctl = ControllerProcess(ctx, seg.corners, cfg.bus_target, ctl_q, contract)
            try:
                ctl.wait_ready()
                tap.resync()
                plant.start_segment(seg.periods, cfg.first_wait_s)
                per_period = cfg.plant.lockstep_wait_s + 2 * cfg.plant.period_s
                budget = cfg.first_wait_s + seg.periods * per_period + 60
                t0, t1, pm = plant.wait_segment(budget, stop)
            finally:
                metrics = ctl.stop(fail_safe=stop is not None and stop.is_set())
                tap.drain()
            out["controllers"].append(metrics)
            out["segments"].append({"name": seg.name, "t_start_s": t0, "t_stop_s": t1})
            out["plant"] = pm
    finally:
        if plant is not None:
            plant.stop()
        tap.drain()
        tap.stop()
        tap_bus.shutdown()
        time.sleep(0.1)
        for d in drains:
            d.stop()
    out["monitor"] = {"frames": tap.frames, "rejected": tap.rejected}
    out["drained"] = sum(d.items for d in drains)
    return out
