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
profile of ``mrhil hil`` (``rig.rt_profile``: SCHED_FIFO, mlockall, gc frozen, the loop pinned to
the highest CPU and that CPU's PM QoS resume latency 0 us); the ratio rt/default of p50 and p99 is
printed. ``rtglobal``: the former profile (unpinned, ``/dev/cpu_dma_latency`` 0 us: every idle CPU
polls), for the comparison.

Targets on the virtual bus: controller p99 < 300 us at 1 kHz, no deadline misses at 100 Hz.

``--corners N`` (2..4): the controller alone in its own process (``ControlLoop`` over N corners, as
``mrhil control --corners``), recorder on (an in-process ``Recorder``, as ``mrhil control --record``)
and off, fed by a sensor-frame feeder process that sends every period's N SENSOR frames back to back
(y = A sin, z = dy/dt, in-sequence counters) and times the commands; so what is measured is the
controller's process, not a plant sharing its interpreter. ``--feeder-rx tick`` (the default): the
feeder reads the commands once a period, by their kernel receive timestamps, so that no command
wakes it - a plant ECU on a car costs this computer no wake-up; ``thread`` (labelled ``/th``): a
feeder thread blocked on the bus, woken by every command on the other vCPU, a wake-up the
controller's send pays (cProfile of the controller: 22.5 us a ``sendto`` against 4.8 us).
python-can's virtual bus is in-process
only: there the two processes meet over a udp_multicast pair (sensor frames on one port, commands on
the next, so that no process reads its own datagrams, as on SocketCAN) inside a private network
namespace with only ``lo`` (re-run through ``tests/netns.py``). Per case: p50/p99/max and deadline
misses per corner and over all, controller process and loop-thread CPU, recorder drops, the load
average at the start; then the recorder on/off p99 ratio per profile. Profiles: default, rt (the
loop thread's profile), unit (as deployed by ``deploy/mrhil-controller.service``: SCHED_FIFO 80 for
every thread of the process, then the loop's profile - so the recorder's writer, which holds the GIL
the loop waits for, is not preempted by ordinary processes: no priority inversion on the GIL; what
``mrhil control`` now does by default where privileged, ``controller.rt.ProcessPolicy``), and pmqos
(a diagnosis: the defaults while the benchmark holds ``/dev/cpu_dma_latency`` at 0 us, so that idle
CPUs poll instead of halting: on a KVM/Firecracker guest a halted vCPU's wake-up is a VM exit);
more diagnoses: gcfreeze (the defaults with the collector frozen), rtglobal (the former rt
profile: unpinned, every idle CPU polling; on this project's VM two polling vCPUs draw 10 ms host
stalls) and rtnopm (the rt profile without any PM QoS request: the loop's CPU halts when idle).
Recorder "process": ``RecorderProcess`` joining the bus itself (SocketCAN, or both udp ports), so
no frame crosses from the loop, at its default SCHED_IDLE; "process-batch" the same at SCHED_BATCH
nice 10 (the former policy, for the comparison: ``benchmarks/recorder_yield.py`` isolates it).
``--probe``: a cyclictest-style probe process (SCHED_FIFO 99, a wake-up every period,
``benchmarks/platform_probe.py``) beside every case: its lateness and the time it was more than a
period late are the floor the machine sets for any loop in it (being FIFO 99 it also preempts the
loop now and then: a diagnosis, not part of the figures). After the cases: per profile and recorder
the median p99 and misses over the rounds, and how many rounds are within the issue's target
(recorder on: p99 < 300 us with ``--rt``, < 500 us with the defaults, <= 0.1 % misses).
``--cprofile PREFIX``: the loop under cProfile (a diagnosis).
``--loop-cpu none,1``: each case unpinned and with the loop's thread pinned to CPU 1 (``[rt]
cpu_affinity``; the recorder process on the other CPUs, as ``mrhil control`` places it; the feeder
floats), the case labelled ``rt@1``; the steal of the loop's CPU is printed beside the machine's.

    .venv/bin/python benchmarks/loop.py                          # virtual bus, 1 kHz and 100 Hz, 60 s each
    .venv/bin/python benchmarks/loop.py --rates 1000 --duration 10 --profiles rt
    .venv/bin/mrhil vcan run -- .venv/bin/python benchmarks/loop.py --bus socketcan:vcan0
    .venv/bin/python benchmarks/loop.py --corners 4 --rates 1000 --duration 20 --profiles default,rt,unit \
        --recorder off,on,process --probe
    .venv/bin/mrhil vcan run --timeout 500 --memory 2048M -- .venv/bin/python benchmarks/loop.py \
        --bus socketcan:vcan0 --corners 4 --rates 1000 --duration 15
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from loop_corners import corners_main, steal_s  # benchmarks/ is the script's folder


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


def run_rate(bus: str, rate_hz: float, duration_s: float, out_dir: Path,
             switch_interval_s: float | None = None, profile: str = "default") -> dict[str, Any]:
    from loop_corners import profile_rt

    from controller.config import ControllerConfig
    from plant_sim.model import SuspensionParams
    from plant_sim.node import PlantConfig, divisor_for_rate
    from rig.config import HilConfig
    from rig.run import run_hil

    h = 0.001
    params = SuspensionParams().replace(q1=0.98, q2=0.98, omega=7.78)
    plant = PlantConfig(params=params, h=h, sensor_divisor=divisor_for_rate(h, rate_hz),
                        publish_velocity=True)
    spec = bus if not bus.startswith("virtual") else f"virtual:bench-{uuid.uuid4().hex[:8]}"
    ccfg = ControllerConfig(K1=0.0, K2=2.0)
    if profile != "default":
        ccfg = ccfg.replace(rt=profile_rt(profile, ccfg.rt))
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
                         "CPUSchedulingPolicy=fifo 80 for every thread of the process, then the profile) and "
                         "pmqos (a diagnosis: the controller's defaults while the benchmark holds "
                         "/dev/cpu_dma_latency at 0 us system-wide, so that idle CPUs do not halt) and "
                         "gcfreeze (a diagnosis: the defaults with only [rt] gc_freeze, the collector frozen "
                         "for the run), rtglobal (a diagnosis: the former rt profile, unpinned, with "
                         "/dev/cpu_dma_latency 0) and rtnopm (a diagnosis: the rt profile without any PM QoS "
                         "request)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--corners", type=int, default=1,
                    help="corners on the one controller process (> 1: controller and feeder processes)")
    ap.add_argument("--recorder", default="off,on,process",
                    help="with --corners: comma-separated off, on (the in-process Recorder), process "
                         "(bridge.mcap_log.procsink.RecorderProcess, SCHED_IDLE) and process-batch (the "
                         "same at SCHED_BATCH nice 10, the former policy)")
    ap.add_argument("--rounds", type=int, default=1, help="with --corners: repeat every case")
    ap.add_argument("--feeder-nice", type=int, default=0, choices=range(0, 20), metavar="0..19",
                    help="with --corners, default profile: the feeder (the plant stand-in, another ECU "
                         "on a car) runs at this nice value, e.g. 10 to make it yield to the controller "
                         "(default 0: it competes as an equal)")
    ap.add_argument("--feeder", default="float",
                    help="with --corners: comma-separated float (the feeder, the plant stand-in, runs on any "
                         "CPU) and off-loop (kept off the CPU the loop is pinned to, explicitly or by the rt "
                         "profile, as another ECU would be; labelled /fo)")
    ap.add_argument("--feeder-rx", default="tick",
                    help="with --corners: comma-separated tick (the feeder reads the commands once a period "
                         "by their kernel receive timestamps: a command wakes no one, as one to another ECU "
                         "would not) and thread (a feeder thread blocked on the bus, woken by every command: "
                         "the cross-CPU wake-up is paid inside the controller's send; labelled /th)")
    ap.add_argument("--cprofile", metavar="PREFIX", default=None,
                    help="with --corners, a diagnosis: the controller's loop under cProfile, statistics to "
                         "PREFIX.<profile>.<recorder>.<pid>.pstats (the latencies are then not the loop's)")
    ap.add_argument("--probe", action="store_true",
                    help="with --corners: a platform probe process beside every case (cyclictest-style, "
                         "SCHED_FIFO 99 where permitted; benchmarks/platform_probe.py)")
    ap.add_argument("--loop-cpu", default="none",
                    help="with --corners: comma-separated none (the loop's thread floats) and CPU numbers "
                         "(the loop's thread pinned there, [rt] cpu_affinity; the recorder process and the "
                         "feeder on the other CPUs, as mrhil control places its recorder)")
    args = ap.parse_args(argv)
    try:
        args.loop_cpu = [None if x == "none" else (int(x),) for x in args.loop_cpu.split(",") if x]
    except ValueError:
        ap.error(f"--loop-cpu: expected none or CPU numbers, got {args.loop_cpu!r}")
    allowed = os.sched_getaffinity(0)
    for pin in args.loop_cpu:
        if pin is not None and pin[0] not in allowed:
            ap.error(f"--loop-cpu: CPU {pin[0]} is not one of this process's CPUs {sorted(allowed)}")
    args.feeder = [x for x in args.feeder.split(",") if x]
    for x in args.feeder:
        if x not in ("float", "off-loop"):
            ap.error(f"--feeder: unknown value {x!r} (float, off-loop)")
    args.feeder_rx = [x for x in args.feeder_rx.split(",") if x]
    for x in args.feeder_rx:
        if x not in ("tick", "thread"):
            ap.error(f"--feeder-rx: unknown value {x!r} (tick, thread)")
    rates = [float(r) for r in args.rates.split(",") if r]
    profiles = [p for p in args.profiles.split(",") if p]
    for p in profiles:
        if p not in ("default", "gcfreeze", "pmqos", "rt", "rtglobal", "rtnopm", "unit"):
            ap.error(f"--profiles: unknown profile {p!r} "
                     "(default, gcfreeze, pmqos, rt, rtglobal, rtnopm, unit)")
        if p == "unit" and args.corners == 1:
            ap.error("--profiles unit: only with --corners (the controller in its own process)")
    for x in args.recorder.split(","):
        if x not in ("on", "off", "process", "process-batch"):
            ap.error(f"--recorder: unknown value {x!r} (off, on, process, process-batch)")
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
