"""``benchmarks/loop.py --corners N``: the controller alone in its own process, a sensor-frame feeder
process as the plant (see ``benchmarks/loop.py``'s docstring for what is measured and how).

The cases (profile x recorder) each get a fresh controller process (``ControlLoop`` over N corners,
as ``mrhil control --corners``) and a fresh feeder process; they meet on a SocketCAN interface, or -
for the virtual bus, which is in-process only - over a udp_multicast pair inside a private network
namespace with only ``lo``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import json
import math
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from controller.config import RtOptions

if TYPE_CHECKING:
    from bridge.contract import Contract
    from controller.config import ControllerConfig

ROOT = Path(__file__).resolve().parent.parent

__all__ = ["CornerBus", "SplitBus", "corners_main", "run_corner_case", "steal_s", "udp_pair"]


def steal_s(cpu: int | None = None) -> float | None:
    """Host steal time so far, s (``/proc/stat``): of all CPUs, or of CPU ``cpu``; None where
    unavailable."""
    name = "cpu" if cpu is None else f"cpu{cpu}"
    try:
        with open("/proc/stat") as f:
            for line in f:
                fields = line.split()
                if fields and fields[0] == name:
                    return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None
    return None


_CMD_PORT_OFFSET = 1  # udp: commands on their own port, so that no process reads its own frames


class SplitBus(can.BusABC):
    """One python-can bus made of a receive bus and a send bus (the benchmark's udp_multicast pair:
    sensor frames on one port, commands and heartbeats on another). On SocketCAN a socket never
    receives its own frames (``receive_own_messages=False``); udp_multicast's multicast loop would
    hand every process its own datagrams, which this split keeps out of the controller's path."""

    def __init__(self, rx: can.BusABC, tx: can.BusABC) -> None:
        super().__init__(channel=f"{rx.channel_info}+{tx.channel_info}")
        self._rx, self._tx = rx, tx
        self.channel_info = "split udp_multicast"

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._rx.recv(timeout)
        return msg, True

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The receive bus's ``recv`` (its filters), without a second ``BusABC.recv`` layer around
        it (a SocketCAN bus has one)."""
        return self._rx.recv(timeout)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._tx.send(msg, timeout)

    def shutdown(self) -> None:
        super().shutdown()
        self._rx.shutdown()
        self._tx.shutdown()


@dataclass(frozen=True)
class CornerBus:
    """Where the controller and the feeder meet: one spec (socketcan, a real bus) or a udp pair."""

    sensor: str  # SENSOR frames: feeder -> controller
    command: str  # DAMPER_CMD / CTRL_STATUS: controller -> feeder (== sensor on a real bus)

    @property
    def label(self) -> str:
        if self.sensor == self.command:
            return self.sensor
        return f"udp_multicast pair ({self.sensor} / {self.command})"

    def recorder_sources(self) -> list[str]:
        """The recorder process's sources: the bus itself (its own socket: SocketCAN, or both ports
        of the udp_multicast pair joined by the recorder), never frames handed over by the loop."""
        if self.sensor == self.command:
            return [self.sensor]
        return [self.sensor, self.command]

    def controller_bus(self, contract: Contract) -> can.BusABC:
        from bridge.bus import open_bus

        if self.sensor == self.command:
            return open_bus(self.sensor, contract=contract, kinds=("SENSOR",))
        return SplitBus(open_bus(self.sensor, contract=contract, kinds=("SENSOR",)),
                        open_bus(self.command, contract=contract, kinds=()))

    def feeder_buses(self, contract: Contract) -> tuple[can.BusABC, can.BusABC]:
        from bridge.bus import open_bus

        if self.sensor == self.command:
            bus = open_bus(self.sensor, contract=contract, kinds=("DAMPER_CMD", "CTRL_STATUS"))
            return bus, bus
        return (open_bus(self.sensor, contract=contract, kinds=()),
                open_bus(self.command, contract=contract, kinds=("DAMPER_CMD", "CTRL_STATUS")))


def udp_pair() -> CornerBus:
    """A fresh udp_multicast pair (random group and port; only inside a private netns)."""
    import random

    group = f"239.74.{random.randint(1, 254)}.{random.randint(1, 254)}"
    port = random.randint(40000, 60000)
    return CornerBus(f"udp_multicast:{group},port={port}",
                     f"udp_multicast:{group},port={port + _CMD_PORT_OFFSET}")


def profile_rt(profile: str, rt: RtOptions) -> RtOptions:
    """``rt`` (the explicit ``[rt]`` settings) under ``profile``: default/pmqos (as is), gcfreeze (a
    diagnosis: only the collector frozen), rt/unit (``realtime_profile``: the loop pinned to the
    highest CPU, that CPU's resume latency 0), rtglobal (a diagnosis: the former profile, unpinned,
    the global ``/dev/cpu_dma_latency`` 0 instead: every idle CPU polls) and rtnopm (a diagnosis:
    the profile without any PM QoS request)."""
    from rig.rt_profile import merge_rt, realtime_profile

    if profile == "gcfreeze":
        return dataclasses.replace(rt, gc_freeze=True)
    if profile in ("rt", "unit"):
        return merge_rt(rt, realtime_profile())
    if profile == "rtglobal":
        former = dataclasses.replace(realtime_profile(), cpu_affinity=None, cpu_resume_latency_us=None,
                                     cpu_dma_latency_us=0)
        return merge_rt(rt, former)
    if profile == "rtnopm":
        return dataclasses.replace(merge_rt(rt, realtime_profile()), cpu_resume_latency_us=None)
    return rt


def corner_configs_for(rate_hz: float, corners: int, profile: str,
                       switch_interval_s: float | None = None,
                       loop_cpus: tuple[int, ...] | None = None) -> list[ControllerConfig]:
    """The controller settings of the run: K1 = 0, K2 = 2, the frame's velocity, ``profile``
    (:func:`profile_rt`; ``switch_interval_s``: an explicit ``[rt] switch_interval_s``, winning over
    the profile's; ``loop_cpus``: ``[rt] cpu_affinity``, the loop thread pinned there)."""
    from controller.config import ControllerConfig

    base = ControllerConfig(K1=0.0, K2=2.0, sensor_rate_hz=rate_hz)
    rt = profile_rt(profile, RtOptions(switch_interval_s=switch_interval_s, cpu_affinity=loop_cpus))
    base = base.replace(rt=rt)
    return [base.replace(corner=c) for c in range(corners)]


def _controller_main(bus_spec: CornerBus, rate_hz: float, corners: int, profile: str, record: str | None,
                     switch_interval_s: float | None, conn: Any, recorder_kind: str = "on",
                     loop_cpus: tuple[int, ...] | None = None, cprofile: str | None = None) -> None:
    """The controller process: ``ControlLoop`` over ``corners`` corners (as ``mrhil control
    --corners``), recorder on when ``record`` names a file (``recorder_kind`` "on": the in-process
    ``Recorder``; "process": ``bridge.mcap_log.procsink.RecorderProcess`` reading the bus itself,
    on the CPUs the loop is not pinned to, as ``mrhil control`` starts it); runs until the parent
    says stop. ``cprofile``: the loop runs under cProfile, its statistics written to
    ``CPROFILE.<profile>.<recorder>.<pid>.pstats``."""
    from bridge.contract import load_contract
    from controller.loop import ControlLoop
    from controller.replay import config_metadata

    if profile == "unit":  # the systemd unit's CPUSchedulingPolicy=fifo 80: every thread of the process
        from controller.rt import CONTROLLER_FIFO_PRIORITY

        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(CONTROLLER_FIFO_PRIORITY))
    contract = load_contract()
    cfgs = corner_configs_for(rate_hz, corners, profile, switch_interval_s, loop_cpus)
    bus = bus_spec.controller_bus(contract)
    rec = None
    meta = {**config_metadata(cfgs[0]), "bus": bus_spec.label}
    if record is not None and recorder_kind in ("process", "process-batch"):
        from bridge.mcap_log.procsink import RecorderProcess, recorder_cpus

        rec = RecorderProcess(record, contract, meta, source=bus_spec.recorder_sources(),
                              tx_kinds=("DAMPER_CMD", "CTRL_STATUS"),
                              cpu_affinity=recorder_cpus(cfgs[0].rt.cpu_affinity),
                              sched="batch" if recorder_kind == "process-batch" else "idle")
    elif record is not None:
        from bridge.mcap_log import Recorder

        rec = Recorder(record, contract, metadata=meta)
    loop = ControlLoop(cfgs, contract, bus, recorder=rec, fail_safe_on_stop=True)
    loop.warm_up()
    stop = threading.Event()

    def wait_stop() -> None:
        conn.recv()
        stop.set()

    threading.Thread(target=wait_stop, daemon=True).start()
    conn.send(("ready", os.getpid()))
    cpu0, thr0, w0 = time.process_time(), time.thread_time(), time.perf_counter()
    if cprofile:  # a diagnosis: the loop thread under cProfile (its figures are then not the loop's)
        import cProfile

        prof = cProfile.Profile()
        m = prof.runcall(loop.run, stop_event=stop)
        prof.dump_stats(f"{cprofile}.{profile}.{recorder_kind}.{os.getpid()}.pstats")
    else:
        m = loop.run(stop_event=stop)
    cpu, thr, wall = time.process_time() - cpu0, time.thread_time() - thr0, time.perf_counter() - w0
    rec_stats: dict[str, Any] = {}
    if rec is not None:
        rec.close()
        rec_stats = {"dropped": int(rec.dropped), "bytes": Path(record).stat().st_size if record else 0}
        if getattr(rec, "policy", ""):
            rec_stats["policy"] = rec.policy
    bus.shutdown()
    conn.send(("done", {"metrics": m.as_dict(), "process_cpu_s": cpu, "loop_thread_cpu_s": thr,
                        "wall_s": wall, "recorder": rec_stats}))


def _feeder_main(bus_spec: CornerBus, rate_hz: float, corners: int, duration_s: float, profile: str,
                 conn: Any, feeder_nice: int = 0, loop_cpus: tuple[int, ...] | None = None,
                 feeder_pinned: bool = False, feeder_rx: str = "tick") -> None:
    """The plant stand-in: every period the SENSOR frames of every corner back to back (y = A sin,
    z = dy/dt, the sample counter), paced on ``perf_counter``; it times each command against its
    sensor frame (round trip: the command's receive timestamp - the sensor frame's send time, wall
    clock). ``feeder_rx`` "tick": the commands are read once a period, before the period's frames
    go out, by their kernel receive timestamps - so a command wakes no one, as a command to another
    ECU costs this computer no wake-up; "thread": a receive thread blocked on the bus, which each
    command wakes (the wake-up of a halted vCPU, paid inside the controller's send). With
    ``loop_cpus`` (the CPUs the loop is pinned to) and ``feeder_pinned`` it keeps off them (another
    ECU on a car)."""
    import numpy as np

    from bridge.bus import send
    from bridge.codec import Decoder, Encoder
    from bridge.contract import load_contract

    if loop_cpus and feeder_pinned:
        from bridge.mcap_log.procsink import recorder_cpus

        rest = recorder_cpus(loop_cpus)
        if rest:
            os.sched_setaffinity(0, set(rest))
    contract = load_contract()
    encs = [Encoder(contract, corner=c) for c in range(corners)]
    tx, rx = bus_spec.feeder_buses(contract)
    tx_failed = 0
    # The plant is another ECU: on a car it takes none of this computer's CPU. Here it must share
    # it: below the controller's SCHED_FIFO 80 in the rt profiles (a steady clock); with the default
    # settings at ``feeder_nice`` (--feeder-nice; set before the receive thread starts, which
    # inherits it: nice is per thread on Linux).
    if profile in ("rt", "rtglobal", "rtnopm", "unit"):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(70))
    elif feeder_nice:  # default, pmqos
        os.setpriority(os.PRIO_PROCESS, 0, max(os.getpriority(os.PRIO_PROCESS, 0), feeder_nice))
    period = 1.0 / rate_hz
    n = int(duration_s * rate_hz)
    sent_ns = np.zeros((corners, 65536), dtype=np.int64)
    rts = np.zeros(n * corners + 16, dtype=np.int64)
    cmd_ids = {contract.frame_id("DAMPER_CMD", corner=c): c for c in range(corners)}
    dec = Decoder(contract)
    stop = threading.Event()
    got = [0]

    def take(msg: can.Message, t_ns: int) -> None:
        c = cmd_ids.get(msg.arbitration_id)
        if c is None:
            return
        _, frame = dec.decode(msg)
        echo = getattr(frame, "counter_echo", None)
        if echo is not None and got[0] < rts.shape[0] and sent_ns[c, echo]:
            rts[got[0]] = t_ns - sent_ns[c, echo]
            got[0] += 1

    def drain() -> None:  # "tick": what came since the last period, by its kernel timestamps
        while (msg := rx.recv(0.0)) is not None:
            take(msg, int(msg.timestamp * 1e9))

    def receive() -> None:  # "thread": blocked on the bus, woken by every command
        while not stop.is_set():
            msg = rx.recv(0.05)
            if msg is not None:
                take(msg, time.time_ns())

    th = threading.Thread(target=receive, daemon=True)
    if feeder_rx == "thread":
        th.start()
    conn.send(("ready", os.getpid()))
    conn.recv()  # go
    w = 2.0 * math.pi * 1.5
    late = 0
    t0 = time.perf_counter()
    for k in range(n):
        t = k * period
        if feeder_rx == "tick":
            drain()
        for c, enc in enumerate(encs):
            ph = 0.7 * c
            msg = enc.sensor(k % 65536, 0.01 * math.sin(w * t + ph), 0.01 * w * math.cos(w * t + ph))
            sent_ns[c, k % 65536] = time.time_ns()
            if send(tx, msg) is not None:  # a full queue: counted, never raised
                tx_failed += 1
        delay = t0 + (k + 1) * period - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        elif delay < -period:
            late += 1
    conn.send(("sent", n))  # the parent stops the controller now: no trailing timeouts
    time.sleep(0.05)
    stop.set()
    if feeder_rx == "thread":
        th.join(2.0)
    else:
        drain()
    r = rts[: got[0]]
    tx.shutdown()
    if rx is not tx:
        rx.shutdown()
    conn.send(("done", {"ticks": n, "late_ticks": late, "commands_timed": int(r.size), "tx_failed": tx_failed,
                        "round_trip_p50_us": float(np.percentile(r, 50)) / 1e3 if r.size else math.nan,
                        "round_trip_p99_us": float(np.percentile(r, 99)) / 1e3 if r.size else math.nan}))


def _wait(conn: Any, timeout_s: float, what: str, procs: tuple[Any, ...]) -> None:
    """Wait for a message on ``conn``; raise RuntimeError naming ``what`` (and a process that died,
    with its exit code) after ``timeout_s``."""
    t_end = time.monotonic() + timeout_s
    while not conn.poll(1.0):
        dead = [f"{p.name} exited with {p.exitcode}" for p in procs if not p.is_alive()]
        if dead or time.monotonic() > t_end:
            raise RuntimeError(f"{what} ({'; '.join(dead) or f'{timeout_s:g} s'})")


def _hold_cpu_latency() -> int:
    """Open ``/dev/cpu_dma_latency`` and request 0 us (PM QoS, held while the descriptor is open): the
    ``pmqos`` diagnosis, what idle CPUs that never halt change for a controller at its defaults.
    Raises RuntimeError naming the cause where the request cannot be made (it needs root)."""
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
        os.write(fd, (0).to_bytes(4, sys.byteorder))
    except OSError as err:
        raise RuntimeError(f"profile pmqos: cannot hold /dev/cpu_dma_latency at 0 us: {err}") from err
    return fd


def run_corner_case(bus_spec: CornerBus, rate_hz: float, corners: int, duration_s: float, profile: str,
                    recorder: str, out_dir: Path, switch_interval_s: float | None = None,
                    probe: bool = False, feeder_nice: int = 0,
                    loop_cpus: tuple[int, ...] | None = None,
                    feeder_off_loop: bool = False, feeder_rx: str = "tick",
                    cprofile: str | None = None) -> dict[str, Any]:
    """One run: a fresh controller process and a fresh feeder process; what each measured
    (``probe``: with a platform probe process beside them, ``benchmarks/platform_probe.py``;
    ``feeder_off_loop``: the feeder kept off the CPUs the loop is pinned to, explicitly or by the
    profile, as another ECU would be; ``feeder_rx``: how the feeder reads the commands, see
    ``_feeder_main``)."""
    ctx = mp.get_context("spawn")
    c_conn, c_child = ctx.Pipe()
    f_conn, f_child = ctx.Pipe()
    record = str(out_dir / f"ctl_{profile}_{uuid.uuid4().hex[:6]}.mcap") if recorder != "off" else None
    pinned = corner_configs_for(rate_hz, corners, profile, switch_interval_s, loop_cpus)[0].rt.cpu_affinity
    cp = ctx.Process(target=_controller_main,
                     args=(bus_spec, rate_hz, corners, profile, record, switch_interval_s, c_child, recorder,
                           loop_cpus, cprofile),
                     daemon=True)
    fp = ctx.Process(target=_feeder_main,
                     args=(bus_spec, rate_hz, corners, duration_s, profile, f_child, feeder_nice, pinned,
                           feeder_off_loop, feeder_rx),
                     daemon=True)
    cp.start()
    fp.start()
    platform = None
    pmqos: int | None = None
    try:
        if profile == "pmqos":
            pmqos = _hold_cpu_latency()
        for conn, what in ((c_conn, "controller"), (f_conn, "feeder")):
            _wait(conn, 180.0, f"the {what} process did not start", (cp, fp))
            conn.recv()
        if probe:
            from platform_probe import PlatformProbe

            platform = PlatformProbe(1.0 / rate_hz)
            platform.start()
        time.sleep(0.3)  # the loop goes live (real-time settings, gc) before the first frame
        load = os.getloadavg()
        steal0 = steal_s()
        pin_steal0 = None if not pinned else steal_s(pinned[0])
        f_conn.send("go")
        _wait(f_conn, duration_s + 120.0, "the feeder did not finish its periods", (fp, cp))
        f_conn.recv()  # ("sent", n): the last period's frames are out
        time.sleep(0.001)  # answered (a longer wait would count timeouts of a run that is over)
        c_conn.send("stop")
        steal1 = steal_s()
        pin_steal1 = None if not pinned else steal_s(pinned[0])
        probed = None if platform is None else platform.stop().as_dict()
        if not f_conn.poll(30.0):
            raise RuntimeError("the feeder did not report")
        feeder = f_conn.recv()[1]
        _wait(c_conn, 60.0, "the controller did not stop", (cp,))
        ctl = c_conn.recv()[1]
    finally:
        if platform is not None:
            platform.kill()  # a case that failed leaves no FIFO 99 probe behind
        if pmqos is not None:
            os.close(pmqos)  # the request ends with the descriptor
        for proc in (fp, cp):
            proc.join(10.0)
            if proc.is_alive():
                proc.kill()
    m = ctl["metrics"]
    per_corner = {name: {k: c[k] for k in ("latency_p50_us", "latency_p99_us", "latency_max_us",
                                           "deadline_misses", "latency_samples", "final_state")}
                  for name, c in m["corners"].items()}
    return {
        "bus": bus_spec.label, "rate_hz": rate_hz, "corners": corners, "duration_s": duration_s,
        "profile": profile, "recorder": recorder, "load_avg_1min": load[0],
        "loop_cpus": None if loop_cpus is None else list(loop_cpus),
        "pinned_cpus": None if pinned is None else list(pinned),
        "feeder_off_loop": bool(feeder_off_loop and pinned), "feeder_rx": feeder_rx,
        "feeder_nice": feeder_nice if profile in ("default", "gcfreeze", "pmqos") else None,
        "final_states": sorted({c["final_state"] for c in m["corners"].values()}),
        "bad_events": m["bad_events"],
        "host_steal_s": None if steal0 is None or steal1 is None else steal1 - steal0,
        "loop_cpu_steal_s": None if pin_steal0 is None or pin_steal1 is None else pin_steal1 - pin_steal0,
        "rt_applied": m["rt_applied"], "rt_warnings": m["rt_warnings"],
        "all": {"latency_p50_us": m["latency_p50_us"], "latency_p99_us": m["latency_p99_us"],
                "latency_max_us": m["latency_max_us"], "deadline_misses": m["deadline_misses"],
                "latency_samples": m["latency_samples"]},
        "per_corner": per_corner, "superseded": m["superseded"], "timeouts": m["timeouts"],
        "platform_probe": probed,
        "tx_failures": m["tx_failures"], "recorder_stats": ctl["recorder"],
        "controller_cpu_pct": 100.0 * ctl["process_cpu_s"] / ctl["wall_s"],
        "loop_thread_cpu_pct": 100.0 * ctl["loop_thread_cpu_s"] / ctl["wall_s"],
        "feeder": feeder,
    }


TARGET_P99_US = {"rt": 300.0, "unit": 300.0, "default": 500.0}
"""Issue #15's targets for four corners at 1 kHz, recorder on: p99 per profile, and at most
``TARGET_MISS_PCT`` deadline misses (printed against each case; the diagnosis profiles have none)."""
TARGET_MISS_PCT = 0.1


def _pct(misses: int, samples: int) -> str:
    return f"{100.0 * misses / samples:.3f} %" if samples else "n/a"


def case_label(r: dict[str, Any]) -> str:
    """The profile of a case, with the loop's CPU where it was pinned explicitly (``rt@1``) and
    ``/fo`` where the feeder was kept off the loop's CPU, ``/th`` where a feeder thread blocked on
    the bus was woken by every command."""
    cpus = r.get("loop_cpus")
    label = r["profile"] if not cpus else f"{r['profile']}@{','.join(str(c) for c in cpus)}"
    label += "/fo" if r.get("feeder_off_loop") else ""
    return label + ("/th" if r.get("feeder_rx") == "thread" else "")


def print_corner_table(results: list[dict[str, Any]]) -> None:
    """Every corner of every case, and the recorder-on/off p99 ratio per profile (same run)."""
    print(f"{'profile':10} {'recorder':8} {'corner':6} {'p50 us':>8} {'p99 us':>8} {'max us':>9} "
          f"{'misses':>7} {'of':>7} {'miss %':>9}")
    for r in results:
        rows = [*r["per_corner"].items(), ("all", r["all"])]
        for name, c in rows:
            print(f"{case_label(r):10} {r['recorder']:8} {name:6} "
                  f"{c['latency_p50_us']:8.1f} {c['latency_p99_us']:8.1f} {c['latency_max_us']:9.1f} "
                  f"{c['deadline_misses']:7d} {c['latency_samples']:7d} "
                  f"{_pct(c['deadline_misses'], c['latency_samples']):>9}")
        f = r["feeder"]
        steal = r["host_steal_s"]
        steal_text = "n/a" if steal is None else f"{steal * 1e3:.0f} ms"
        if r.get("loop_cpu_steal_s") is not None:
            steal_text += f" ({r['loop_cpu_steal_s'] * 1e3:.0f} ms of it the loop's CPU's)"
        nice = r.get("feeder_nice")
        print(f"    load avg {r['load_avg_1min']:.2f}, steal {steal_text}"
              + ("" if nice is None else f", feeder at nice {nice}") + "; "
              f"controller process CPU {r['controller_cpu_pct']:.1f} % (loop thread "
              f"{r['loop_thread_cpu_pct']:.1f} %); superseded {r['superseded']}, timeouts {r['timeouts']}, "
              f"final {'/'.join(r['final_states'])}, bad events {r['bad_events'] or 'none'}; "
              f"recorder {r['recorder_stats'] or 'off'}; feeder: {f['late_ticks']} of {f['ticks']} ticks "
              f"late, {f.get('tx_failed', 0)} sends failed, round trip p50 {f['round_trip_p50_us']:.1f} us "
              f"p99 {f['round_trip_p99_us']:.1f} us")
        pp = r.get("platform_probe")
        if pp:
            print(f"    platform probe ({pp['policy']}, {pp['ticks']} ticks): wake-up late p50 "
                  f"{pp['late_p50_us']:.1f} us p99 {pp['late_p99_us']:.1f} us "
                  f"max {pp['late_max_us']:.1f} us; "
                  f"{pp['over_period']} more than a period late ({pp['stall_ms']:.1f} ms in all, "
                  f"{100.0 * pp['stall_ms'] / 1e3 / pp['span_s']:.3f} % of its {pp['span_s']:.1f} s)")
        if r["rt_applied"] or r["rt_warnings"]:
            print(f"    rt applied: {', '.join(r['rt_applied']) or 'none'}"
                  + (f"; not applied: {'; '.join(r['rt_warnings'])}" if r["rt_warnings"] else ""))
    for profile in dict.fromkeys(case_label(r) for r in results):
        def p99s(kind: str, profile: str = profile) -> list[float]:
            return [r["all"]["latency_p99_us"] for r in results
                    if case_label(r) == profile and r["recorder"] == kind]

        off = p99s("off")
        for kind in ("on", "process", "process-batch"):
            on = p99s(kind)
            if on and off:
                print(f"recorder {kind} / off p99, profile {profile}: {np.median(on) / np.median(off):.2f}x "
                      f"(medians of {len(on)} / {len(off)} runs)")
    for label, rec in dict.fromkeys((case_label(r), r["recorder"]) for r in results):
        rs = [r for r in results if case_label(r) == label and r["recorder"] == rec]
        p99 = [r["all"]["latency_p99_us"] for r in rs]
        miss = [100.0 * r["all"]["deadline_misses"] / max(r["all"]["latency_samples"], 1) for r in rs]
        target = None if rec == "off" else TARGET_P99_US.get(rs[0]["profile"])  # targets: recorder on
        met = 0 if target is None else sum(p < target and m <= TARGET_MISS_PCT
                                           for p, m in zip(p99, miss, strict=True))
        within = "" if target is None else (
            f"; within the issue's target (p99 < {target:g} us, misses <= {TARGET_MISS_PCT:g} %): "
            f"{met} of {len(rs)}")
        print(f"{label} recorder {rec}: p99 median {np.median(p99):.0f} us ({min(p99):.0f}..{max(p99):.0f}), "
              f"misses median {np.median(miss):.3f} % ({min(miss):.3f}..{max(miss):.3f}) over {len(rs)} "
              f"case(s){within}")
    sys.stdout.flush()


def _only_loopback() -> bool:
    return sorted(name for _i, name in socket.if_nameindex()) == ["lo"]


def corners_main(args: argparse.Namespace, rates: list[float], profiles: list[str]) -> int:
    """``--corners N`` (N > 1, or any N with ``--bus udp``): the controller and the feeder in their
    own processes; on the virtual bus (in-process only) the pair meets over udp_multicast inside a
    private network namespace (``tests/netns.py``: only ``lo``), re-entered here with ``--bus udp``."""
    if args.bus.startswith("virtual"):
        argv = list(sys.argv[1:])
        i = argv.index("--bus") if "--bus" in argv else -1
        if i >= 0:
            del argv[i:i + 2]
        cmd = [sys.executable, str(ROOT / "tests" / "netns.py"), sys.executable,
               str(ROOT / "benchmarks" / "loop.py"), *argv, "--bus", "udp"]
        print("virtual bus: python-can's virtual bus is in-process only; controller and feeder processes "
              "meet over udp_multicast in a private network namespace (only lo)", flush=True)
        return subprocess.run(cmd, cwd=ROOT).returncode
    if args.bus == "udp":
        if os.environ.get("MRHIL_IN_NETNS") != "1" or not _only_loopback():
            print("--bus udp: only inside a private network namespace (python tests/netns.py ...)",
                  file=sys.stderr)
            return 2
        bus_spec = udp_pair()
    else:
        bus_spec = CornerBus(args.bus, args.bus)
    recorders = [x for x in args.recorder.split(",") if x]
    failed = 0
    results: list[dict[str, Any]] = []
    print(f"{args.corners} corners at {', '.join(f'{r:g}' for r in rates)} Hz on {bus_spec.label}, "
          f"{args.duration:g} s per case, {args.rounds} round(s); uptime: "
          f"{subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}", flush=True)
    with tempfile.TemporaryDirectory(prefix="mrhil-loop4-") as tmp:
        for rate in rates:
            for _ in range(args.rounds):  # interleaved: a busy moment of the machine hits every case
                for profile, pin, feeder, feeder_rx, rec in itertools.product(
                        profiles, args.loop_cpu, args.feeder, args.feeder_rx, recorders):
                    try:
                        r = run_corner_case(bus_spec, rate, args.corners, args.duration, profile, rec,
                                            Path(tmp), args.switch_interval, args.probe,
                                            args.feeder_nice, pin, feeder == "off-loop", feeder_rx,
                                            args.cprofile)
                    except RuntimeError as err:  # reported; the other cases still run
                        print(f"profile {profile}, loop cpus {pin}, recorder {rec}: FAILED: {err}",
                              file=sys.stderr, flush=True)
                        failed += 1
                        continue
                    results.append(r)
                    if args.json:  # each case as soon as it is measured, should a later one fail
                        print(json.dumps(r), file=sys.stderr, flush=True)
                    else:
                        print_corner_table([r])
    if args.json:
        json.dump(results, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print("\nsummary:")
        print_corner_table(results)
    return 1 if failed else 0
