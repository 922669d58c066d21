"""The HIL rig (``mrhil hil``): plant node, controller and recorder together for a duration.

A run is a list of *segments* on one continuing plant (see :mod:`rig.config`): by default an
uncontrolled segment (the controller runs with K1 = K2 = 0, so its zero commands still cross the
bus) and then the controlled one with the configured gains - "before" and "after" control, like the
paper's control-switched-on figures. Each segment gets a fresh controller (``controller.loop``
around ``controller.core.Controller``).

Topologies:

* embedded (``virtual:NAME``, the default): plant, controller and bus tap in one process, threads
  (:mod:`rig.embedded`);
* processes (any other bus, e.g. ``socketcan:vcan0``): plant and controller are spawned processes
  (:mod:`rig.procs`); their plant/controller state reaches the one recorder through queues;
* vehicle (``no_plant``): the controller and the recorder only, for ``duration_s`` of wall time.

The bus tap (``bridge.tap.BusTap``) records every frame it sees (raw, ``rx`` from its point of
view) and the decoded signals. The summary is computed afterwards from the MCAP (:mod:`rig.summary`).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig.config import HilConfig, Segment, plan_segments
from rig.errors import RigError, RigInitializationError, RigOperationError
from rig.live import close_live_view, open_live_view, record_time_base, rerun_output
from rig.metadata import run_metadata
from rig.sinks import TeeRecorder
from rig.summary import build_summary

if TYPE_CHECKING:
    from bridge.contract import Contract
    from bridge.mcap_log import Recorder, RecordSink
    from bridge.mcap_log.timebase import TimeBase
    from rig.progress import ProgressSink

__all__ = ["run_hil"]


def run_hil(cfg: HilConfig, log: Callable[[str], None] | None = None,
            progress: bool = False, stop: threading.Event | None = None) -> dict[str, Any]:
    """Run the rig; returns the summary dict (printed by the CLI, JSON-friendly).

    ``log`` receives progress lines. ``progress``: a tqdm bar on stderr in simulated seconds
    (``before_s + duration_s``; not in vehicle mode), when stderr is a terminal
    (:mod:`rig.progress`). Raises RigError (a child class naming the failing part); the
    MCAP written so far is closed (and renamed) first. A malformed bus spec raises
    ``bridge.errors.BusSpecError`` before any log is replaced. ``stop`` (set by SIGTERM/SIGINT,
    ``bridge.signals``): the run ends early and cleanly - the controller sends its fail-safe command,
    the MCAP is finalized and the summary covers what ran (embedded and vehicle topologies at once;
    the processes topology at the end of the running segment).
    """
    from bridge.bus import parse_bus_spec
    from bridge.contract import load_contract

    say = log or (lambda _s: None)
    parse_bus_spec(cfg.bus)  # a malformed spec fails here (BusSpecError), before any log is replaced
    contract = cfg.contract if cfg.contract is not None else load_contract()
    mcap = Path(cfg.record)
    mcap.parent.mkdir(parents=True, exist_ok=True)
    segments = [] if cfg.no_plant else plan_segments(cfg)
    meta = run_metadata(cfg, segments)
    t_wall0 = time.perf_counter()
    rec = _open_recorder(mcap, contract, meta, record_time_base(cfg, contract), cfg.rotate_bytes,
                         cfg.rotate_s)
    live, live_note = open_live_view(cfg, say)
    sink: RecordSink = rec if live is None else TeeRecorder(rec, live)
    bar = _progress_sink(cfg, sink) if progress else None
    failure: RigError | None = None
    try:
        with _switch_interval(cfg.switch_interval_s):
            result = _run_topology(cfg, contract, segments, sink if bar is None else bar, say, stop)
    except RigError as err:
        failure = err
    finally:
        if bar is not None:
            bar.close()
        rec.close()
        if live is not None:
            close_live_view(live, say)
    if failure is not None:  # what the MCAP is now, from the file system (bridge.files)
        raise type(failure)(f"{failure}; the MCAP: {rec.disk_state()}") from failure
    if not rec.completed:
        raise RigOperationError(f"the run ended but its MCAP was not completed: {rec.outcome()}")
    result["recorder"] = recorder_stats(rec)
    wall = time.perf_counter() - t_wall0
    summary = build_summary(cfg, segments, result, mcap, wall)
    if live_note is not None:
        summary["rerun"] = live_note
    else:  # a rotated recording: the Rerun view of its first file
        from bridge.mcap_log.rotate import recording_files

        files = recording_files(mcap)
        summary["rerun"] = rerun_output(cfg, files[0] if files else mcap, say)
        if len(files) > 1 and summary["rerun"] and not str(summary["rerun"]).startswith("not written"):
            summary["rerun"] = f"{summary['rerun']} (of {files[0].name}, the first of {len(files)} files)"
    return summary


def _progress_sink(cfg: HilConfig, sink: RecordSink) -> ProgressSink | None:
    """``sink`` behind a simulated-seconds progress bar, or None (vehicle mode, stderr no terminal)."""
    from rig.progress import ProgressSink, progress_enabled, sim_progress_bar

    if cfg.no_plant or not progress_enabled(True):
        return None
    return ProgressSink(sink, sim_progress_bar(cfg.before_s + cfg.duration_s), cfg.plant.h)


def _open_recorder(mcap: Path, contract: Contract, meta: dict[str, Any], time_base: TimeBase,
                   rotate_bytes: int | None = None, rotate_s: float | None = None) -> Recorder:
    """The run's Recorder on ``mcap``, log times on ``time_base``; with ``rotate_bytes`` / ``rotate_s``
    a ``bridge.mcap_log.rotate.RotatingRecorder`` (files ``STEM-000.mcap``, ...).

    Raises RigInitializationError naming the path.
    """
    from bridge.mcap_log import Recorder

    try:
        if rotate_bytes is not None or rotate_s is not None:
            from bridge.mcap_log.rotate import RotatingRecorder

            return RotatingRecorder(mcap, contract, meta, rotate_bytes=rotate_bytes, rotate_s=rotate_s,
                                    time_base=time_base)
        return Recorder(mcap, contract, metadata=meta, time_base=time_base)
    except Exception as err:
        raise RigInitializationError(f"recorder: cannot write {str(mcap)!r}: {err}") from err


@contextmanager
def _switch_interval(interval_s: float | None) -> Iterator[None]:
    """``sys.setswitchinterval(interval_s)`` for the block (None: unchanged); restored afterwards."""
    old = sys.getswitchinterval()
    if interval_s is not None:
        sys.setswitchinterval(interval_s)
    try:
        yield
    finally:
        sys.setswitchinterval(old)


def _run_topology(cfg: HilConfig, contract: Contract, segments: list[Segment], sink: RecordSink,
                  say: Callable[[str], None], stop: threading.Event | None = None) -> dict[str, Any]:
    """Run the topology ``cfg`` asks for (vehicle, processes or embedded); returns its result dict."""
    if cfg.no_plant:
        from rig.embedded import run_vehicle

        return run_vehicle(cfg, contract, sink, say, stop)
    if cfg.use_processes:
        from rig.procs import run_processes

        return run_processes(cfg, contract, segments, sink, say, stop)
    from rig.embedded import run_embedded

    return run_embedded(cfg, contract, segments, sink, say, stop)


def recorder_stats(rec: Recorder) -> dict[str, Any]:
    """The recorder's counters for the summary: dropped, written, rejected messages and its error."""
    return {"dropped": rec.dropped, "written": rec.written, "rejected": rec.rejected,
            "error": None if rec.error is None else str(rec.error)}
