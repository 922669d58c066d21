"""The HIL rig (``mrhil hil``): plant node, controller and recorder together for a duration.

A run is a list of *segments* on one continuing plant (its fractional memory included): by default
an uncontrolled segment (the controller runs with K1 = K2 = 0, so its zero commands still cross the
bus) and then the controlled one with the configured gains — "before" and "after" control, like the
paper's control-switched-on figures. Each segment gets a fresh controller (``controller.loop`` around
``controller.core.Controller``); the plant re-synchronises its E2E command decoder at the switch
(``PlantCore.resync``) and its simulated clock waits while the controllers are swapped.

Topologies:

* embedded (``virtual:NAME``, the default): plant, controller and bus monitor in one process, threads;
* processes (any other bus, e.g. ``socketcan:vcan0``): plant and controller are spawned processes
  (``multiprocessing`` spawn); their plant/controller state reaches the one recorder through queues;
* vehicle (``no_plant``): the controller and the recorder only, for ``duration_s`` of wall time.

The bus monitor records every frame it sees (raw, ``rx`` from its point of view) and the decoded
signals. The summary is computed afterwards from the MCAP (``plant_sim.hil.summary``).
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from plant_sim.hil.options import DEFAULT_BUS
from plant_sim.node import PlantConfig

__all__ = ["HilConfig", "HilError", "Segment", "plan_segments", "run_hil"]


class HilError(Exception):
    """The rig failed; the message names the part (bus, plant, controller, recorder) and the cause."""


@dataclass(frozen=True)
class Segment:
    """One stretch of the run: ``periods`` sensor periods under controller configuration ``controller``."""

    name: str
    periods: int
    controller: Any


@dataclass(frozen=True)
class HilConfig:
    """Configuration of a HIL run (SI units; durations in simulated seconds unless ``no_plant``).

    plant: the plant node; controller: the controlled segment's ControllerConfig (its sensor rate and
    q are set from the plant); before_s: length of the uncontrolled segment run first (0: none);
    duration_s: length of the controlled segment; transient_s: discarded at the start of each segment
    when classifying; record: the MCAP path; rerun: None (a ``.rrd`` next to the MCAP), "spawn",
    "connect" / "connect:ADDR", a ``.rrd`` path, or "none"; processes: None picks embedded threads for
    ``virtual:`` buses and separate processes otherwise; first_wait_s: how long the plant waits for the
    first command of a segment (controller start-up, JIT) before it counts it missing.
    switch_interval_s: the interpreter's thread switch interval during the run (``sys.setswitchinterval``;
    CPython's default 5 ms lets a busy thread - the recorder's writer - hold the GIL for 5 ms while the
    plant or controller thread waits; None leaves it). Restored afterwards.
    """

    plant: PlantConfig
    controller: Any
    bus: str = DEFAULT_BUS
    mode: str = "lockstep"
    before_s: float = 60.0
    duration_s: float = 60.0
    transient_s: float = 20.0
    record: str = "out/hil.mcap"
    rerun: str | None = None
    no_plant: bool = False
    processes: bool | None = None
    first_wait_s: float = 30.0
    switch_interval_s: float | None = 0.0002
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if getattr(self.controller, "listen_only", False) and not self.no_plant:
            raise HilError("a listen-only controller sends no commands: use it with --no-plant only")
        if self.mode not in ("lockstep", "realtime"):
            raise HilError(f"mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        for name in ("before_s", "duration_s", "transient_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise HilError(f"`{name}` must be a finite number of seconds >= 0, got {v!r}")
        if self.duration_s <= 0.0:
            raise HilError(f"`duration_s` must be > 0, got {self.duration_s!r}")

    @property
    def use_processes(self) -> bool:
        if self.processes is not None:
            return self.processes
        return not self.bus.startswith("virtual")


def controller_config_for(cfg: HilConfig, base: Any) -> Any:
    """The controller configuration the rig runs: sensor rate and estimator order from the plant.

    In lockstep the sensor timeout is widened to ``first_wait_s`` (wall-clock gaps there are the
    machine's load, not the loop's timing; the plant counts missing commands instead).
    """
    params = cfg.plant.params
    q = float(getattr(params, "q1", 1.0)) if params is not None else 1.0
    changes: dict[str, Any] = {"sensor_rate_hz": cfg.plant.sensor_rate_hz, "q": q, "corner": cfg.plant.corner}
    if cfg.mode == "lockstep" and not cfg.no_plant:
        wide = cfg.first_wait_s * cfg.plant.sensor_rate_hz
        changes["timeout_periods"] = max(float(base.timeout_periods), wide)
    return base.replace(**changes)


def plan_segments(cfg: HilConfig) -> list[Segment]:
    """The segments of the run: ``before`` (K1 = K2 = 0) if ``before_s > 0``, then ``after``."""
    ccfg = controller_config_for(cfg, cfg.controller)
    period = cfg.plant.period_s
    segs: list[Segment] = []
    n_before = round(cfg.before_s / period)
    if n_before > 0:
        segs.append(Segment("before", n_before, ccfg.replace(K1=0.0, K2=0.0)))
    segs.append(Segment("after", max(1, round(cfg.duration_s / period)), ccfg))
    return segs


RX_BUFFER_BYTES = 8 << 20


def enlarge_rx_buffer(bus: Any, size: int = RX_BUFFER_BYTES) -> int | None:
    """Raise a SocketCAN socket's receive buffer (SO_RCVBUFFORCE, else SO_RCVBUF up to rmem_max).

    A reader starved of CPU (a loaded host, a 1-CPU VM) would otherwise lose frames silently when
    the kernel's default ~200 KiB buffer fills. Returns the resulting size, None for other buses.
    """
    import socket

    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    force = getattr(socket, "SO_RCVBUFFORCE", 33)
    for opt in (force, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, size)
            break
        except OSError:
            continue
    try:
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError:
        return None


# ----------------------------------------------------------------------------- bus monitor
class BusMonitor:
    """Records every frame on the bus (raw + decoded) into the recorder, from its own thread.

    ``lazy=False``: the thread blocks on the bus and records each frame as it arrives. ``lazy=True``
    (the embedded rig): the thread sleeps until :meth:`wake` (the controller's idle hint, given
    right after it sent a command) or at most ``poll_s``, then drains every frame queued on its
    bus and wakes the recorder's writer. Same frames, same timestamps (``msg.timestamp``), but the
    monitor is not woken by - and does not compete with the controller for the GIL on - every
    sensor frame.
    """

    def __init__(self, bus: Any, contract: Any, recorder: Any, *, lazy: bool = False,
                 poll_s: float = 0.02) -> None:
        from bridge.codec import DamperCommandFrame, Decoder, Reject, SensorFrame, StatusFrame

        self._ok = Reject.OK
        self._sensor_cls, self._command_cls, self._status_cls = SensorFrame, DamperCommandFrame, StatusFrame

        self.lazy = lazy
        self.poll_s = poll_s
        self._wake = threading.Event()
        self.bus = bus
        self.rx_buffer_bytes = enlarge_rx_buffer(bus)
        self.contract = contract
        self.recorder = recorder
        self._decoder = Decoder(contract)
        self._resync = False
        self._stop = threading.Event()
        self.frames = 0
        self.rejected: dict[str, int] = {}
        self._thread = threading.Thread(target=self._run, name="hil-bus-monitor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def resync(self) -> None:
        """Forget alive-counter history (a new controller instance starts its counters afresh)."""
        self._resync = True

    def wake(self) -> None:
        """The controller is idle (it just sent its command): record what is queued now (lazy mode)."""
        self._wake.set()

    def _run(self) -> None:
        if not self.lazy:
            while not self._stop.is_set():
                msg = self.bus.recv(timeout=0.05)
                if msg is not None:
                    self._record(msg)
            return
        wake = self._wake
        rec_wake = getattr(self.recorder, "wake", None)
        recv = self.bus.recv
        while True:
            stopping = self._stop.is_set()  # one last drain after stop()
            wake.wait(0.0 if stopping else self.poll_s)
            wake.clear()
            n = 0
            while True:
                msg = recv(timeout=0.0)
                if msg is None:
                    break
                self._record(msg)
                n += 1
            if n and rec_wake is not None:
                rec_wake()
            if stopping:
                return

    def _record(self, msg: Any) -> None:
        rec = self.recorder
        if self._resync:
            self._decoder.reset()
            self._resync = False
        self.frames += 1
        rec.frame(msg, direction="rx")
        reject, frame = self._decoder.decode(msg)
        t_ns = round(msg.timestamp * 1e9)
        if reject is not self._ok:
            self.rejected[reject.name] = self.rejected.get(reject.name, 0) + 1
            return
        if isinstance(frame, self._sensor_cls):
            rec.sensor(t_ns, frame)
        elif isinstance(frame, self._command_cls):
            rec.command(t_ns, frame)
        elif isinstance(frame, self._status_cls):
            rec.status(t_ns, frame)

    def drain(self, quiet_s: float = 0.05, max_s: float = 2.0) -> None:
        """Wait until no frame has arrived for ``quiet_s`` (at most ``max_s``)."""
        t_end = time.monotonic() + max_s
        last = -1
        while time.monotonic() < t_end:
            if self.frames == last:
                return
            last = self.frames
            time.sleep(quiet_s)

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5.0)


# ----------------------------------------------------------------------------- controller adapter
def make_control_loop(config: Any, contract: Any, bus: Any, recorder: Any) -> Any:
    """The live controller loop of ``controller.loop`` on an open bus (see ``run_control_loop``).

    Raw frames are recorded by the rig's bus monitor, so the loop records only its state and events.
    """
    from controller.loop import ControlLoop

    return ControlLoop(config, contract, bus, recorder=recorder, record_frames=False)


def run_control_loop(loop: Any, stop_event: threading.Event) -> Any:
    """Run the loop until ``stop_event``; returns its metrics."""
    return loop.run(stop_event=stop_event)


def metrics_dict(metrics: Any) -> dict[str, Any]:
    """Loop metrics as a JSON-friendly dict."""
    from plant_sim.hil.summary import _clean

    if metrics is None:
        return {}
    for attr in ("as_dict", "to_dict"):
        if hasattr(metrics, attr):
            return _clean(getattr(metrics, attr)())
    if hasattr(metrics, "__dataclass_fields__"):
        return _clean(asdict(metrics))
    if isinstance(metrics, dict):
        return _clean(metrics)
    return {"repr": repr(metrics)}


class ControllerThread:
    """One controller instance on its own bus in a thread of this process."""

    def __init__(self, config: Any, contract: Any, spec: str, recorder: Any) -> None:
        from bridge.bus import open_bus

        self.bus = open_bus(spec, contract=contract, kinds=("SENSOR",))
        enlarge_rx_buffer(self.bus)
        self.loop = make_control_loop(config, contract, self.bus, recorder)
        self.stop_event = threading.Event()
        self.on_failure: threading.Event | None = None  # set when the loop dies
        self.metrics: Any = None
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
        self._thread.start()

    def stop(self) -> dict[str, Any]:
        self.stop_event.set()
        self._thread.join(timeout=30.0)
        self.bus.shutdown()
        if self.error is not None:
            raise HilError(f"controller failed: {type(self.error).__name__}: {self.error}") from self.error
        return metrics_dict(self.metrics)


# ----------------------------------------------------------------------------- the run
def _default_rrd(mcap: Path) -> Path:
    return mcap.with_suffix(".rrd")


def run_hil(cfg: HilConfig, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the rig; returns the summary dict (also stored as metadata in nothing: printed by the CLI).

    Raises HilError naming the failing part; the MCAP written so far is closed (and renamed) first.
    """
    from bridge.bus import parse_bus_spec
    from bridge.contract import load_contract
    from bridge.mcap_log import Recorder

    say = log or (lambda _s: None)
    parse_bus_spec(cfg.bus)  # a malformed spec fails here (BusSpecError), before any log is replaced
    contract = load_contract()
    mcap = Path(cfg.record)
    mcap.parent.mkdir(parents=True, exist_ok=True)
    segments = [] if cfg.no_plant else plan_segments(cfg)
    meta = _metadata(cfg, segments)
    t_wall0 = time.perf_counter()
    result: dict[str, Any] = {}
    try:
        rec = Recorder(mcap, contract, metadata=meta)
    except Exception as err:
        raise HilError(f"recorder: cannot write {str(mcap)!r}: {err}") from err
    live, live_note = _open_live_view(cfg, say)
    sink: Any = rec if live is None else TeeRecorder(rec, live)
    old_switch = sys.getswitchinterval()
    if cfg.switch_interval_s is not None:
        sys.setswitchinterval(cfg.switch_interval_s)
    try:
        if cfg.no_plant:
            result = _run_vehicle(cfg, contract, sink, say)
        elif cfg.use_processes:
            from plant_sim.hil.procs import run_processes

            result = run_processes(cfg, contract, segments, sink, say)
        else:
            result = _run_embedded(cfg, contract, segments, sink, say)
    except HilError as err:
        raise HilError(f"{err} (the MCAP up to the failure is {str(mcap)!r})") from err
    finally:
        sys.setswitchinterval(old_switch)
        rec.close()
        if live is not None:
            live.close()
            try:
                live.rec.flush()
            except Exception as err:  # the viewer went away: the MCAP is what matters
                say(f"rerun: flush failed: {type(err).__name__}: {err}")
    result["recorder"] = {"dropped": rec.dropped, "written": rec.written, "rejected": rec.rejected,
                          "error": None if rec.error is None else str(rec.error)}
    wall = time.perf_counter() - t_wall0
    from plant_sim.hil.summary import build_summary

    summary = build_summary(cfg, segments, result, mcap, wall)
    summary["rerun"] = live_note if live_note is not None else _rerun_output(cfg, mcap, say)
    return summary


class _IdleHint:
    """The recorder as the embedded controller sees it: its ``wake()`` hint (given right after each
    command) goes to the lazy bus monitor, which records the frames queued so far and then wakes the
    recorder's writer; every other call goes to the recorder."""

    def __init__(self, recorder: Any, monitor: BusMonitor) -> None:
        self.recorder = recorder
        self.wake = monitor.wake

    def __getattr__(self, name: str) -> Any:
        return getattr(self.recorder, name)


class TeeRecorder:
    """The Recorder, plus a live Rerun view (``bridge.views.LiveView``) of the plant/controller state."""

    def __init__(self, recorder: Any, live: Any) -> None:
        self.recorder = recorder
        self.live = live

    def __getattr__(self, name: str) -> Any:
        return getattr(self.recorder, name)

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        self.recorder.plant_state(t_ns, **fields)
        self.live.plant(t_ns, **fields)

    def controller_state(self, t_ns: int, **fields: Any) -> None:
        self.recorder.controller_state(t_ns, **fields)
        self.live.controller(t_ns, **fields)

    def event(self, t_ns: int, level: Any, source: str, text: str) -> None:
        self.recorder.event(t_ns, level, source, text)
        self.live.event(t_ns, level, source, text)


def _open_live_view(cfg: HilConfig, say: Callable[[str], None]) -> tuple[Any, str | None]:
    """``--rerun spawn|connect[...]``: a LiveView streaming during the run; else (None, None).

    A viewer that cannot be reached is reported in the summary, never fatal to the run.
    """
    target = cfg.rerun
    if target is None or target.lower() == "none" or target.endswith(".rrd"):
        return None, None
    try:
        from bridge import views

        stream = views.open_recording(target)
        params = cfg.plant.params
        omega = float(getattr(params, "omega", 0.0) or 0.0) if params is not None else 0.0
        live = views.LiveView(stream, poincare_period_s=(2 * math.pi / omega) if omega > 0 else None)
    except Exception as err:
        say(f"rerun: cannot open {target!r}: {type(err).__name__}: {err}")
        return None, f"not streamed: {target!r}: {type(err).__name__}: {err}"
    return live, f"{target} (live, batched)"


def _metadata(cfg: HilConfig, segments: list[Segment]) -> dict[str, Any]:
    p = cfg.plant
    params = p.params
    meta: dict[str, Any] = {
        "command": "mrhil hil", "bus": cfg.bus, "mode": cfg.mode, "no_plant": cfg.no_plant,
        "sensor_rate_hz": p.sensor_rate_hz, "h_s": p.h, "sensor_divisor": p.sensor_divisor,
        "params": repr(params), "actuator": asdict(p.actuator), "publish_velocity": p.publish_velocity,
        "noise_m": p.noise_m, "noise_mps": p.noise_mps, "seed": p.seed, "delay_samples": p.delay_samples,
        "segments": [{"name": s.name, "periods": s.periods, "K1": s.controller.K1, "K2": s.controller.K2}
                     for s in segments],
    }
    if segments:
        # what controller.replay (mode 2) reads: the configuration of the (last) controller that ran
        from controller.replay import config_metadata

        meta.update(config_metadata(segments[-1].controller))
    else:
        from controller.replay import config_metadata

        meta.update(config_metadata(controller_config_for(cfg, cfg.controller)))
    if params is not None:
        for k in ("q1", "q2", "omega", "A0", "m", "k1", "k2", "c1", "c2"):
            if hasattr(params, k):
                meta[k] = getattr(params, k)
    meta.update(cfg.metadata)
    return meta


def _run_embedded(cfg: HilConfig, contract: Any, segments: list[Segment], rec: Any,
                  say: Callable[[str], None]) -> dict[str, Any]:
    from bridge.bus import open_bus
    from controller.core import warm_up
    from plant_sim.node import PlantCore, PlantNode, PlantNodeError

    say("warming up (JIT) ...")
    core = PlantCore(cfg.plant, contract)  # compiles/loads the plant kernels
    warm_up(contract, segments[0].controller)
    monitor_bus = open_bus(cfg.bus, contract=contract, kinds=None)
    plant_bus = open_bus(cfg.bus, contract=contract, kinds=("DAMPER_CMD", "CTRL_STATUS"))
    monitor = BusMonitor(monitor_bus, contract, rec, lazy=True)
    monitor.start()
    ctl_sink = _IdleHint(rec, monitor)  # the controller's wake() drains the monitor, then the writer
    node = PlantNode(cfg.plant, contract, plant_bus, mode=cfg.mode, recorder=rec, core=core)  # type: ignore[arg-type]
    out: dict[str, Any] = {"controllers": [], "segments": []}
    try:
        for seg in segments:
            say(f"segment {seg.name}: {seg.periods} periods, K1 = {seg.controller.K1:g}, "
                f"K2 = {seg.controller.K2:g}")
            ctl = ControllerThread(seg.controller, contract, cfg.bus, ctl_sink)
            ctl.on_failure = dead = threading.Event()
            core.resync()
            monitor.resync()
            ctl.start()
            t0 = core.t_s
            try:
                node.run(periods=seg.periods, first_wait_s=cfg.first_wait_s, stop_event=dead)
            except PlantNodeError as err:
                ctl.stop()
                raise HilError(f"plant: {err}") from err
            if dead.is_set():
                ctl.stop()  # raises HilError with the controller's exception
            # stop the controller first: once the plant is silent it would send timeout holds
            out["controllers"].append(ctl.stop())
            monitor.drain()
            out["segments"].append({"name": seg.name, "t_start_s": t0, "t_stop_s": core.t_s})
        monitor.drain()
    finally:
        monitor.stop()
        plant_bus.shutdown()
        monitor_bus.shutdown()
    out["plant"] = node.metrics.as_dict()
    out["monitor"] = {"frames": monitor.frames, "rejected": monitor.rejected}
    return out


def _run_vehicle(cfg: HilConfig, contract: Any, rec: Any, say: Callable[[str], None]) -> dict[str, Any]:
    from bridge.bus import open_bus
    from controller.core import warm_up

    ccfg = controller_config_for(cfg, cfg.controller)
    warm_up(contract, ccfg)
    monitor_bus = open_bus(cfg.bus, contract=contract, kinds=None)
    monitor = BusMonitor(monitor_bus, contract, rec)
    monitor.start()
    try:
        ctl = ControllerThread(ccfg, contract, cfg.bus, rec)
        ctl.start()
        say(f"vehicle mode: controller + recorder on {cfg.bus} for {cfg.duration_s:g} s")
        time.sleep(cfg.duration_s)
        metrics = ctl.stop()
        monitor.drain()
    finally:
        monitor.stop()
        monitor_bus.shutdown()
    return {"controllers": [metrics], "segments": [], "plant": None,
            "monitor": {"frames": monitor.frames, "rejected": monitor.rejected}}


def _rerun_output(cfg: HilConfig, mcap: Path, say: Callable[[str], None]) -> str | None:
    """Write/stream the Rerun recording of the MCAP; returns where it went (or why not)."""
    target = cfg.rerun
    if target is not None and target.lower() == "none":
        return None
    try:
        from bridge import views
    except ImportError as err:
        return f"not written: bridge.views unavailable ({err})"
    try:
        if target is None or target.endswith(".rrd"):
            rrd = _default_rrd(mcap) if target is None else Path(target)
            rrd.parent.mkdir(parents=True, exist_ok=True)
            views.mcap_to_rrd(mcap, rrd)
            return os.fspath(rrd)
        return f"not written: unknown --rerun target {target!r}"
    except Exception as err:
        say(f"rerun: {type(err).__name__}: {err}")
        return f"not written: {type(err).__name__}: {err}"
