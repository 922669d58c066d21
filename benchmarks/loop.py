"""Closed-loop latency of the HIL rig in realtime mode: plant node <-> controller over a bus.

For each sensor rate, one realtime ``mrhil hil`` run (no uncontrolled segment, gains K2 = 2 at the
chaos-control case q = 0.98, omega = 7.78) of ``--duration`` wall seconds. Reported per rate:

- controller latency, sensor frame received -> command sent (``controller.loop`` metrics; on the
  virtual bus from the sender's ``time.time()`` at send, on socketcan from the kernel rx timestamp):
  p50 / p99 / max, and its deadline misses (latency above one sensor period);
- plant round trip, sensor frame sent -> matching command received (``perf_counter_ns``), and the
  plant's deadline misses (a period whose own command did not arrive before the next tick);
- baseline, measured in the same run on the same bus: a bare python-can echo (no codec, controller,
  plant or recorder) between two threads/processes' buses - its round trip p50/p99 and the ratio of
  the rig's round trip to it.

- host steal time during the run (``/proc/stat``): time the hypervisor took the vCPUs away; each
  such stall of a few ms shows up as a run of deadline misses that no setting inside the guest
  can prevent.

Each rate is run twice, back to back: with the controller's default settings and with the ``--rt``
profile of ``mrhil hil`` (``rig.rt_profile``: SCHED_FIFO, mlockall, gc frozen, PM QoS
CPU latency 0 us); the ratio rt/default of p50 and p99 is printed.

Targets on the virtual bus: controller p99 < 300 us at 1 kHz, no deadline misses at 100 Hz.

``--corners N`` (2..4): the controller alone in its own process (``ControlLoop`` over N corners, as
``mrhil control --corners``), recorder on (an in-process ``Recorder``, as ``mrhil control --record``)
and off, fed by a sensor-frame feeder process that sends every period's N SENSOR frames back to back
(y = A sin, z = dy/dt, in-sequence counters) and times the commands; so what is measured is the
controller's process, not a plant sharing its interpreter. python-can's virtual bus is in-process
only: there the two processes meet over a udp_multicast pair (sensor frames on one port, commands on
the next, so that no process reads its own datagrams, as on SocketCAN) inside a private network
namespace with only ``lo`` (re-run through ``tests/netns.py``). Per case: p50/p99/max and deadline
misses per corner and over all, controller process and loop-thread CPU, recorder drops, the load
average at the start; then the recorder on/off p99 ratio per profile. Profiles: default, rt (the
loop thread's profile), unit (as deployed by ``deploy/mrhil-controller.service``: SCHED_FIFO 80 for
every thread of the process, then the loop's profile - so the recorder's writer, which holds the GIL
the loop waits for, is not preempted by ordinary processes: no priority inversion on the GIL; what
``mrhil control`` now does by default where privileged, ``controller.rt.ProcessPolicy``).

    .venv/bin/python benchmarks/loop.py                          # virtual bus, 1 kHz and 100 Hz, 60 s each
    .venv/bin/python benchmarks/loop.py --rates 1000 --duration 10 --profiles rt
    .venv/bin/mrhil vcan run -- .venv/bin/python benchmarks/loop.py --bus socketcan:vcan0
    .venv/bin/python benchmarks/loop.py --corners 4 --rates 1000 --duration 30 --profiles default,rt,unit
    .venv/bin/mrhil vcan run --timeout 500 --memory 2048M -- .venv/bin/python benchmarks/loop.py \
        --bus socketcan:vcan0 --corners 4 --rates 1000 --duration 15
"""

from __future__ import annotations

import argparse
import contextlib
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

if TYPE_CHECKING:
    from bridge.contract import Contract
    from controller.config import ControllerConfig

ROOT = Path(__file__).resolve().parent.parent


def bare_echo_round_trip_ns(spec: str, n: int, period_s: float) -> dict[str, float]:
    """Round trip of a bare echo on ``spec`` (two buses of this process, one echo thread), paced."""
    import can

    from bridge.bus import open_bus

    a = open_bus(spec, contract=None, kinds=None)
    b = open_bus(spec, contract=None, kinds=None)
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            m = b.recv(0.05)
            if m is not None and m.arbitration_id == 0x7A0:
                b.send(can.Message(arbitration_id=0x7A1, is_extended_id=False, data=m.data))

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    rts = np.empty(n, dtype=np.int64)
    got = 0
    try:
        t_next = time.perf_counter()
        for i in range(n):
            t0 = time.perf_counter_ns()
            a.send(can.Message(arbitration_id=0x7A0, is_extended_id=False, data=i.to_bytes(8, "little")))
            while True:
                m = a.recv(1.0)
                if m is None or m.arbitration_id == 0x7A1:
                    break
            if m is not None:
                rts[got] = time.perf_counter_ns() - t0
                got += 1
            t_next += period_s
            delay = t_next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
    finally:
        stop.set()
        th.join(2.0)
        a.shutdown()
        b.shutdown()
    r = rts[:got]
    return {"n": float(got), "p50_ns": float(np.percentile(r, 50)),
            "p99_ns": float(np.percentile(r, 99)), "max_ns": float(r.max())}


def steal_s() -> float | None:
    """Host steal time of all CPUs so far, s (``/proc/stat``), or None where unavailable."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def run_rate(bus: str, rate_hz: float, duration_s: float, out_dir: Path,
             switch_interval_s: float | None = None, profile: str = "default") -> dict[str, Any]:
    from controller.config import ControllerConfig
    from plant_sim.model import SuspensionParams
    from plant_sim.node import PlantConfig, divisor_for_rate
    from rig.config import HilConfig
    from rig.rt_profile import realtime_profile
    from rig.run import run_hil

    h = 0.001
    params = SuspensionParams().replace(q1=0.98, q2=0.98, omega=7.78)
    plant = PlantConfig(params=params, h=h, sensor_divisor=divisor_for_rate(h, rate_hz),
                        publish_velocity=True)
    spec = bus if not bus.startswith("virtual") else f"virtual:bench-{uuid.uuid4().hex[:8]}"
    ccfg = ControllerConfig(K1=0.0, K2=2.0)
    if profile == "rt":
        ccfg = ccfg.replace(rt=realtime_profile())
    cfg = HilConfig(plant=plant, controller=ccfg, bus=spec, mode="realtime",
                    before_s=0.0, duration_s=duration_s, transient_s=min(20.0, duration_s / 2),
                    record=str(out_dir / f"loop_{int(rate_hz)}.mcap"), rerun="none",
                    **({} if switch_interval_s is None else {"switch_interval_s": switch_interval_s}))
    from rig.errors import RigError

    steal0 = steal_s()
    try:
        s = run_hil(cfg)
    except RigError as err:  # e.g. the closed loop diverged: a result too, reported, not a crash
        return {"rate_hz": rate_hz, "duration_s": duration_s, "bus": bus, "profile": profile,
                "error": str(err), "host_steal_s": None}
    steal1 = steal_s()
    ctl = s["segments"][-1].get("controller", {})
    return {
        "rate_hz": rate_hz, "duration_s": duration_s, "bus": bus, "topology": s["topology"],
        "profile": profile, "rt_applied": (s.get("rt") or {}).get("applied"),
        "rt_warnings": (s.get("rt") or {}).get("warnings"),
        "host_steal_s": None if steal0 is None or steal1 is None else steal1 - steal0,
        "controller_latency_us": {k: ctl.get(f"latency_{k}_us") for k in ("p50", "p99", "max", "mean")},
        "controller_latency_samples": ctl.get("latency_samples"),
        "controller_deadline_misses": ctl.get("deadline_misses"),
        "controller_timeouts": ctl.get("timeouts"),
        "controller_superseded": ctl.get("superseded"),
        "plant_round_trip_ns": s.get("round_trip_ns"),
        "plant_deadline_misses": s.get("plant_deadline_misses"),
        "plant_overruns": (s.get("plant") or {}).get("overruns"),
        "periods": (s.get("plant") or {}).get("periods"),
        "recorder_dropped": (s.get("recorder") or {}).get("dropped"),
        "after_class": s.get("after"),
    }


# ---- four corners on one controller process, a feeder process as the plant --------------------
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


def corner_configs_for(rate_hz: float, corners: int, profile: str,
                       switch_interval_s: float | None = None) -> list[ControllerConfig]:
    """The controller settings of the run: K1 = 0, K2 = 2, the frame's velocity, ``profile`` rt
    (``switch_interval_s``: an explicit ``[rt] switch_interval_s``, winning over the profile's)."""
    from controller.config import ControllerConfig, RtOptions
    from rig.rt_profile import merge_rt, realtime_profile

    base = ControllerConfig(K1=0.0, K2=2.0, sensor_rate_hz=rate_hz)
    rt = RtOptions(switch_interval_s=switch_interval_s)
    base = base.replace(rt=merge_rt(rt, realtime_profile()) if profile in ("rt", "unit") else rt)
    return [base.replace(corner=c) for c in range(corners)]


def _controller_main(bus_spec: CornerBus, rate_hz: float, corners: int, profile: str, record: str | None,
                     switch_interval_s: float | None, conn: Any, recorder_kind: str = "on") -> None:
    """The controller process: ``ControlLoop`` over ``corners`` corners (as ``mrhil control
    --corners``), recorder on when ``record`` names a file (``recorder_kind`` "on": the in-process
    ``Recorder``; "process": ``bridge.mcap_log.procsink.RecorderProcess``, reading the bus itself on
    SocketCAN, else handed the frames); runs until the parent says stop."""
    from bridge.contract import load_contract
    from controller.loop import ControlLoop
    from controller.replay import config_metadata

    if profile == "unit":  # the systemd unit's CPUSchedulingPolicy=fifo 80: every thread of the process
        from controller.rt import CONTROLLER_FIFO_PRIORITY

        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(CONTROLLER_FIFO_PRIORITY))
    contract = load_contract()
    cfgs = corner_configs_for(rate_hz, corners, profile, switch_interval_s)
    bus = bus_spec.controller_bus(contract)
    rec = None
    meta = {**config_metadata(cfgs[0]), "bus": bus_spec.label}
    if record is not None and recorder_kind == "process":
        from bridge.mcap_log.procsink import RecorderProcess

        source = bus_spec.sensor if bus_spec.sensor.startswith("socketcan:") else None
        rec = RecorderProcess(record, contract, meta, source=source)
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
    m = loop.run(stop_event=stop)
    cpu, thr, wall = time.process_time() - cpu0, time.thread_time() - thr0, time.perf_counter() - w0
    rec_stats: dict[str, Any] = {}
    if rec is not None:
        rec.close()
        rec_stats = {"dropped": int(rec.dropped), "bytes": Path(record).stat().st_size if record else 0}
    bus.shutdown()
    conn.send(("done", {"metrics": m.as_dict(), "process_cpu_s": cpu, "loop_thread_cpu_s": thr,
                        "wall_s": wall, "recorder": rec_stats}))


def _feeder_main(bus_spec: CornerBus, rate_hz: float, corners: int, duration_s: float, profile: str,
                 conn: Any) -> None:
    """The plant stand-in: every period the SENSOR frames of every corner back to back (y = A sin,
    z = dy/dt, the sample counter), paced on ``perf_counter``; a thread reads the commands and
    times each one against its sensor frame (round trip, ns)."""
    import numpy as np

    from bridge.bus import send
    from bridge.codec import Decoder, Encoder
    from bridge.contract import load_contract

    contract = load_contract()
    encs = [Encoder(contract, corner=c) for c in range(corners)]
    tx, rx = bus_spec.feeder_buses(contract)
    tx_failed = 0
    if profile in ("rt", "unit"):  # the plant is another ECU: a steady clock, below the controller's
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(70))
    period = 1.0 / rate_hz
    n = int(duration_s * rate_hz)
    sent_ns = np.zeros((corners, 65536), dtype=np.int64)
    rts = np.zeros(n * corners + 16, dtype=np.int64)
    cmd_ids = {contract.frame_id("DAMPER_CMD", corner=c): c for c in range(corners)}
    dec = Decoder(contract)
    stop = threading.Event()
    got = [0]

    def receive() -> None:
        while not stop.is_set():
            msg = rx.recv(0.05)
            if msg is None:
                continue
            c = cmd_ids.get(msg.arbitration_id)
            if c is None:
                continue
            t = time.perf_counter_ns()
            _, frame = dec.decode(msg)
            echo = getattr(frame, "counter_echo", None)
            if echo is not None and got[0] < rts.shape[0] and sent_ns[c, echo]:
                rts[got[0]] = t - sent_ns[c, echo]
                got[0] += 1

    th = threading.Thread(target=receive, daemon=True)
    th.start()
    conn.send(("ready", os.getpid()))
    conn.recv()  # go
    w = 2.0 * math.pi * 1.5
    late = 0
    t0 = time.perf_counter()
    for k in range(n):
        t = k * period
        for c, enc in enumerate(encs):
            ph = 0.7 * c
            msg = enc.sensor(k % 65536, 0.01 * math.sin(w * t + ph), 0.01 * w * math.cos(w * t + ph))
            sent_ns[c, k % 65536] = time.perf_counter_ns()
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
    th.join(2.0)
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


def run_corner_case(bus_spec: CornerBus, rate_hz: float, corners: int, duration_s: float, profile: str,
                    recorder: str, out_dir: Path, switch_interval_s: float | None = None) -> dict[str, Any]:
    """One run: a fresh controller process and a fresh feeder process; what each measured."""
    ctx = mp.get_context("spawn")
    c_conn, c_child = ctx.Pipe()
    f_conn, f_child = ctx.Pipe()
    record = str(out_dir / f"ctl_{profile}_{uuid.uuid4().hex[:6]}.mcap") if recorder != "off" else None
    cp = ctx.Process(target=_controller_main,
                     args=(bus_spec, rate_hz, corners, profile, record, switch_interval_s, c_child, recorder),
                     daemon=True)
    fp = ctx.Process(target=_feeder_main, args=(bus_spec, rate_hz, corners, duration_s, profile, f_child),
                     daemon=True)
    cp.start()
    fp.start()
    try:
        for conn, what in ((c_conn, "controller"), (f_conn, "feeder")):
            _wait(conn, 180.0, f"the {what} process did not start", (cp, fp))
            conn.recv()
        time.sleep(0.3)  # the loop goes live (real-time settings, gc) before the first frame
        load = os.getloadavg()
        steal0 = steal_s()
        f_conn.send("go")
        _wait(f_conn, duration_s + 120.0, "the feeder did not finish its periods", (fp, cp))
        f_conn.recv()  # ("sent", n): the last period's frames are out
        time.sleep(0.001)  # answered (a longer wait would count timeouts of a run that is over)
        c_conn.send("stop")
        steal1 = steal_s()
        if not f_conn.poll(30.0):
            raise RuntimeError("the feeder did not report")
        feeder = f_conn.recv()[1]
        _wait(c_conn, 60.0, "the controller did not stop", (cp,))
        ctl = c_conn.recv()[1]
    finally:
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
        "final_states": sorted({c["final_state"] for c in m["corners"].values()}),
        "bad_events": m["bad_events"],
        "host_steal_s": None if steal0 is None or steal1 is None else steal1 - steal0,
        "rt_applied": m["rt_applied"], "rt_warnings": m["rt_warnings"],
        "all": {"latency_p50_us": m["latency_p50_us"], "latency_p99_us": m["latency_p99_us"],
                "latency_max_us": m["latency_max_us"], "deadline_misses": m["deadline_misses"],
                "latency_samples": m["latency_samples"]},
        "per_corner": per_corner, "superseded": m["superseded"], "timeouts": m["timeouts"],
        "tx_failures": m["tx_failures"], "recorder_stats": ctl["recorder"],
        "controller_cpu_pct": 100.0 * ctl["process_cpu_s"] / ctl["wall_s"],
        "loop_thread_cpu_pct": 100.0 * ctl["loop_thread_cpu_s"] / ctl["wall_s"],
        "feeder": feeder,
    }


def _pct(misses: int, samples: int) -> str:
    return f"{100.0 * misses / samples:.3f} %" if samples else "n/a"


def print_corner_table(results: list[dict[str, Any]]) -> None:
    """Every corner of every case, and the recorder-on/off p99 ratio per profile (same run)."""
    print(f"{'profile':8} {'recorder':8} {'corner':6} {'p50 us':>8} {'p99 us':>8} {'max us':>9} "
          f"{'misses':>7} {'of':>7} {'miss %':>9}")
    for r in results:
        rows = [*r["per_corner"].items(), ("all", r["all"])]
        for name, c in rows:
            print(f"{r['profile']:8} {r['recorder']:8} {name:6} "
                  f"{c['latency_p50_us']:8.1f} {c['latency_p99_us']:8.1f} {c['latency_max_us']:9.1f} "
                  f"{c['deadline_misses']:7d} {c['latency_samples']:7d} "
                  f"{_pct(c['deadline_misses'], c['latency_samples']):>9}")
        f = r["feeder"]
        steal = r["host_steal_s"]
        steal_text = "n/a" if steal is None else f"{steal * 1e3:.0f} ms"
        print(f"    load avg {r['load_avg_1min']:.2f}, steal {steal_text}; "
              f"controller process CPU {r['controller_cpu_pct']:.1f} % (loop thread "
              f"{r['loop_thread_cpu_pct']:.1f} %); superseded {r['superseded']}, timeouts {r['timeouts']}, "
              f"final {'/'.join(r['final_states'])}, bad events {r['bad_events'] or 'none'}; "
              f"recorder {r['recorder_stats'] or 'off'}; feeder: {f['late_ticks']} of {f['ticks']} ticks "
              f"late, {f.get('tx_failed', 0)} sends failed, round trip p50 {f['round_trip_p50_us']:.1f} us "
              f"p99 {f['round_trip_p99_us']:.1f} us")
        if r["rt_applied"] or r["rt_warnings"]:
            print(f"    rt applied: {', '.join(r['rt_applied']) or 'none'}"
                  + (f"; not applied: {'; '.join(r['rt_warnings'])}" if r["rt_warnings"] else ""))
    for profile in dict.fromkeys(r["profile"] for r in results):
        def p99s(kind: str, profile: str = profile) -> list[float]:
            return [r["all"]["latency_p99_us"] for r in results
                    if r["profile"] == profile and r["recorder"] == kind]

        off = p99s("off")
        for kind in ("on", "process"):
            on = p99s(kind)
            if on and off:
                print(f"recorder {kind} / off p99, profile {profile}: {np.median(on) / np.median(off):.2f}x "
                      f"(medians of {len(on)} / {len(off)} runs)")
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
               str(Path(__file__).resolve()), *argv, "--bus", "udp"]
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
                for profile in profiles:
                    for rec in recorders:
                        try:
                            r = run_corner_case(bus_spec, rate, args.corners, args.duration, profile, rec,
                                                Path(tmp), args.switch_interval)
                        except RuntimeError as err:  # reported; the other cases still run
                            print(f"profile {profile}, recorder {rec}: FAILED: {err}", file=sys.stderr,
                                  flush=True)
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


def print_result(r: dict[str, Any]) -> None:
    """One rate/profile result, human-readable."""
    if "error" in r:
        print(f"{r['rate_hz']:6.0f} Hz, {r['duration_s']:g} s on {r['bus']}, profile {r['profile']}: "
              f"FAILED: {r['error']}", flush=True)
        return
    lat = r["controller_latency_us"]
    rt = r["plant_round_trip_ns"] or {}
    print(f"{r['rate_hz']:6.0f} Hz, {r['duration_s']:g} s on {r['bus']} ({r['topology']}), "
          f"{r['periods']} periods, profile {r['profile']}:")
    if r["rt_applied"] or r["rt_warnings"]:
        print(f"    rt applied: {', '.join(r['rt_applied'] or []) or 'none'}"
              + (f"; not applied: {'; '.join(r['rt_warnings'])}" if r["rt_warnings"] else ""))
    print(f"    controller latency p50 {lat['p50']:.1f} us  p99 {lat['p99']:.1f} us  "
          f"max {lat['max']:.1f} us  ({r['controller_latency_samples']} samples), "
          f"deadline misses {r['controller_deadline_misses']}, timeouts {r['controller_timeouts']}, "
          f"superseded {r['controller_superseded']}")
    if rt:
        print(f"    plant round trip p50 {rt['p50_ns'] / 1e3:.1f} us  p99 {rt['p99_ns'] / 1e3:.1f} us  "
              f"max {rt['max_ns'] / 1e3:.1f} us; ratio to bare echo "
              f"p50 {r.get('round_trip_ratio_p50', 0):.2f}x p99 {r.get('round_trip_ratio_p99', 0):.2f}x")
    print(f"    plant deadline misses {r['plant_deadline_misses']}, overruns {r['plant_overruns']}, "
          f"recorder dropped {r['recorder_dropped']}, motion after control: {r['after_class']}")
    steal = r["host_steal_s"]
    print(f"    host steal time during the run: {'n/a' if steal is None else f'{steal * 1e3:.0f} ms'}")
    if "rt_over_default_p99" in r:
        print(f"    rt / default: p50 {r['rt_over_default_p50']:.2f}x  p99 {r['rt_over_default_p99']:.2f}x")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bus", default="virtual:bench")
    ap.add_argument("--rates", default="1000,100", help="comma-separated sensor rates, Hz")
    ap.add_argument("--duration", type=float, default=60.0,
                    help="wall seconds per rate (>= 60 for the report)")
    ap.add_argument("--baseline-samples", type=int, default=5000)
    ap.add_argument("--switch-interval", type=float, default=None,
                    help="sys.setswitchinterval during the run, s (default: the rig's HilConfig default)")
    ap.add_argument("--profiles", default="default,rt",
                    help="comma-separated: default (the controller's defaults), rt (mrhil hil --rt: the loop "
                         "thread's profile) and, with --corners, unit (as deployed: the systemd unit's "
                         "CPUSchedulingPolicy=fifo 80 for every thread of the process, then the profile)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--corners", type=int, default=1,
                    help="corners on the one controller process (> 1: controller and feeder processes)")
    ap.add_argument("--recorder", default="off,on,process",
                    help="with --corners: comma-separated off, on (the in-process Recorder) and process "
                         "(bridge.mcap_log.procsink.RecorderProcess)")
    ap.add_argument("--rounds", type=int, default=1, help="with --corners: repeat every case")
    args = ap.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",") if r]
    profiles = [p for p in args.profiles.split(",") if p]
    for p in profiles:
        if p not in ("default", "rt", "unit"):
            ap.error(f"--profiles: unknown profile {p!r} (default, rt, unit)")
        if p == "unit" and args.corners == 1:
            ap.error("--profiles unit: only with --corners (the controller in its own process)")
    for x in args.recorder.split(","):
        if x not in ("on", "off", "process"):
            ap.error(f"--recorder: unknown value {x!r} (off, on, process)")
    if not 1 <= args.corners <= 4:
        ap.error(f"--corners must be 1..4, got {args.corners}")
    if args.corners > 1 or args.bus == "udp":
        return corners_main(args, rates, profiles)
    results: list[dict[str, Any]] = []
    say = (lambda _r: None) if args.json else print_result  # each result as soon as it is measured
    with tempfile.TemporaryDirectory(prefix="mrhil-loop-") as tmp:
        spec = args.bus if not args.bus.startswith("virtual") else f"virtual:base-{uuid.uuid4().hex[:8]}"
        base = bare_echo_round_trip_ns(spec, args.baseline_samples, 0.001)
        if not args.json:
            print(f"bare echo baseline on {args.bus}: round trip p50 {base['p50_ns'] / 1e3:.1f} us, "
                  f"p99 {base['p99_ns'] / 1e3:.1f} us, max {base['max_ns'] / 1e3:.1f} us "
                  f"({int(base['n'])} samples)", flush=True)
        for rate in rates:
            by_profile: dict[str, dict[str, Any]] = {}
            for profile in profiles:
                r = run_rate(args.bus, rate, args.duration, Path(tmp), args.switch_interval, profile)
                rt = r.get("plant_round_trip_ns") or {}
                r["baseline_round_trip_ns"] = base
                if rt.get("p50_ns") and base.get("p50_ns"):
                    r["round_trip_ratio_p50"] = rt["p50_ns"] / base["p50_ns"]
                    r["round_trip_ratio_p99"] = rt["p99_ns"] / base["p99_ns"]
                by_profile[profile] = r
                results.append(r)
                if profile == "rt" and "default" in by_profile:
                    d = by_profile["default"].get("controller_latency_us") or {}
                    q = r.get("controller_latency_us") or {}
                    if d.get("p50") and d.get("p99") and q.get("p50") and q.get("p99"):
                        r["rt_over_default_p50"] = q["p50"] / d["p50"]
                        r["rt_over_default_p99"] = q["p99"] / d["p99"]
                say(r)
    if args.json:
        json.dump(results, sys.stdout, indent=2)
        sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
