"""The rig's in-process topologies: embedded (plant, controller and bus tap on threads) and vehicle.

* :func:`run_embedded` (``virtual:NAME`` buses): one continuing ``PlantNode`` and a fresh
  :class:`~rig.control.ControllerThread` per segment; the plant re-synchronises its E2E command
  decoder at each switch (``PlantCore.resync``) and its simulated clock waits meanwhile. The bus
  tap is lazy: the controller's idle hint (:class:`~rig.sinks.IdleHint`) makes it record.
* :func:`run_vehicle` (``no_plant``): the controller and a blocking bus tap on the vehicle's bus for
  ``duration_s`` seconds of wall time.

Both return the run's result dict (``controllers``, ``segments``, ``plant``, ``monitor``), which
:func:`rig.summary.build_summary` reads.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from bridge.tap import BusTap
from rig.config import HilConfig, Segment, corner_controllers, corner_plants
from rig.control import ControllerThread
from rig.errors import RigOperationError
from rig.sinks import IdleHint

if TYPE_CHECKING:
    from bridge.contract import Contract
    from bridge.mcap_log import RecordSink
    from plant_sim.node import PlantNode
    from plant_sim.plant_core import PlantCore

__all__ = ["run_embedded", "run_vehicle"]


def run_embedded(cfg: HilConfig, contract: Contract, segments: list[Segment], rec: RecordSink,
                 say: Callable[[str], None], stop: threading.Event | None = None) -> dict[str, Any]:
    """Plant, controller and bus tap as threads of this process, segment after segment; ``stop``
    (SIGTERM/SIGINT) ends the running segment at once (fail-safe command sent) and skips the rest.

    Raises RigOperationError naming the part (plant or controller) that failed.
    """
    from bridge.bus import open_bus
    from controller.core import warm_up
    from plant_sim.node import PlantNode
    from plant_sim.plant_core import PlantCore

    say("warming up (JIT) ...")
    cores = tuple(PlantCore(pc, contract) for pc in corner_plants(cfg))  # compiles/loads the plant kernels
    core = cores[0]
    for ccfg in segments[0].corners:
        warm_up(contract, ccfg)
    tap_bus = open_bus(cfg.bus_target, contract=contract, kinds=None)
    plant_bus = open_bus(cfg.bus_target, contract=contract, kinds=("DAMPER_CMD", "CTRL_STATUS"))
    tap = BusTap(tap_bus, contract, rec, lazy=True)
    tap.start()
    ctl_sink = IdleHint(rec, tap)  # the controller's wake() drains the tap, then the writer
    node = PlantNode(cfg.plant, contract, plant_bus, mode=cfg.mode, recorder=rec, cores=cores,
                     faults=cfg.faults)
    out: dict[str, Any] = {"controllers": [], "segments": []}
    try:
        for seg in segments:
            if stop is not None and stop.is_set():
                break
            t0 = core.t_s
            out["controllers"].append(_run_segment(cfg, contract, seg, core, node, tap, ctl_sink, say, stop))
            tap.drain()
            out["segments"].append({"name": seg.name, "t_start_s": t0, "t_stop_s": core.t_s})
        tap.drain()
    finally:
        tap.stop()
        plant_bus.shutdown()
        tap_bus.shutdown()
    out["plant"] = node.metrics.as_dict()
    out["monitor"] = {"frames": tap.frames, "rejected": tap.rejected}
    return out


def _run_segment(cfg: HilConfig, contract: Contract, seg: Segment, core: PlantCore, node: PlantNode,
                 tap: BusTap, ctl_sink: IdleHint, say: Callable[[str], None],
                 stop: threading.Event | None = None) -> dict[str, Any]:
    """One segment: a fresh controller thread, the plant for ``seg.periods``; returns the loop metrics.

    The controller is stopped first once the plant is done (a silent plant would make it send
    timeout holds). Raises RigOperationError if the plant or the controller failed.
    """
    from plant_sim.node import PlantNodeError

    say(f"segment {seg.name}: {seg.periods} periods, K1 = {seg.controller.K1:g}, "
        f"K2 = {seg.controller.K2:g}")
    ctl = ControllerThread(seg.corners, contract, cfg.bus_target, ctl_sink)
    ctl.on_failure = dead = stop if stop is not None else threading.Event()  # a signal ends it too
    for c in node.cores:
        c.resync()
    tap.resync()
    ctl.start()
    try:
        node.run(periods=seg.periods, first_wait_s=cfg.first_wait_s, stop_event=dead)
    except PlantNodeError as err:
        ctl.stop()
        raise RigOperationError(f"plant: {err}") from err
    if dead.is_set() and ctl.error is None:
        ctl.loop.fail_safe_on_stop = True  # stopped by a signal: the last command is the fail-safe
    elif dead.is_set():
        ctl.stop()  # raises RigOperationError with the controller's exception
    return ctl.stop()


def run_vehicle(cfg: HilConfig, contract: Contract, rec: RecordSink,
                say: Callable[[str], None], stop: threading.Event | None = None) -> dict[str, Any]:
    """Vehicle mode: the controller and a blocking bus tap for ``cfg.duration_s`` wall seconds.

    Raises RigOperationError if the controller failed.
    """
    from bridge.bus import open_bus
    from controller.core import warm_up

    ccfgs = corner_controllers(cfg, cfg.controller)
    for ccfg in ccfgs:
        warm_up(contract, ccfg)
    tap_bus = open_bus(cfg.bus_target, contract=contract, kinds=None)
    tap = BusTap(tap_bus, contract, rec)
    tap.start()
    try:
        ctl = ControllerThread(ccfgs, contract, cfg.bus_target, rec)
        ctl.start()
        say(f"vehicle mode: controller + recorder on {cfg.bus} for {cfg.duration_s:g} s")
        if (stop if stop is not None else threading.Event()).wait(cfg.duration_s):
            ctl.loop.fail_safe_on_stop = True  # SIGTERM/SIGINT: the last command is the fail-safe
        metrics = ctl.stop()
        tap.drain()
    finally:
        tap.stop()
        tap_bus.shutdown()
    return {"controllers": [metrics], "segments": [], "plant": None,
            "monitor": {"frames": tap.frames, "rejected": tap.rejected}}
