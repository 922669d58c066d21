"""The doctor's checks of this machine: the network interface (iproute2), and the real-time
privileges (SCHED_FIFO on a throwaway thread, mlockall undone at once). Nothing is sent or changed."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import resource
import threading
from pathlib import Path

from bridge.bus import BusSpec
from bridge.doctor.report import Check, Verdict
from bridge.linkwatch import LinkInfo, Runner, read_link

__all__ = ["check_bitrate", "check_can_state", "check_cpu_idle_latency", "check_error_counters",
           "check_interface", "check_mlockall", "check_restart", "check_sched_fifo", "interface_checks"]

_MCL_CURRENT = 1
_TEC_WARN, _TEC_PASSIVE = 96, 128  # ISO 11898-1: warning limit, error-passive limit
_CAP_IPC_LOCK = 14


def check_interface(info: LinkInfo) -> Check:
    """Exists and administratively UP (vcan reports operstate UNKNOWN when up: the flag decides)."""
    if not info.exists:
        return Check("interface", Verdict.FAIL, f"{info.name}: not found", info.error,
                     {"exists": False})
    data = {"exists": True, "up": info.up, "lower_up": info.lower_up, "operstate": info.operstate,
            "kind": info.kind}
    value = f"{info.name}: {'UP' if info.up else 'DOWN'} ({info.kind or 'no linkinfo'}, " \
            f"operstate {info.operstate or '?'})"
    if not info.up:
        return Check("interface", Verdict.FAIL, value,
                     f"bring it up: ip link set {info.name} up" + (
                         "" if info.virtual else " type can bitrate 500000 restart-ms 100"), data)
    if not info.lower_up and not info.virtual:
        return Check("interface", Verdict.WARN, value, "UP but no carrier (LOWER_UP): transceiver?", data)
    return Check("interface", Verdict.PASS, value, "", data)


def check_bitrate(info: LinkInfo, expected: int | None) -> Check:
    """The controller's bitrate; FAIL if it differs from ``expected`` (bit/s). vcan has none."""
    if info.virtual:
        return Check("bitrate", Verdict.SKIP, "n/a (virtual)", f"{info.kind} has no bit timing",
                     {"bitrate": None})
    if info.bitrate is None:
        return Check("bitrate", Verdict.FAIL if expected else Verdict.WARN, "unknown",
                     "ip reports no bit timing (interface never configured? ip link set DEV type can "
                     "bitrate N)", {"bitrate": None, "expected": expected})
    data = {"bitrate": info.bitrate, "data_bitrate": info.data_bitrate, "sample_point": info.sample_point,
            "expected": expected}
    value = f"{info.bitrate} bit/s" + (f", data {info.data_bitrate} bit/s" if info.data_bitrate else "") \
        + (f", sample point {info.sample_point}" if info.sample_point else "")
    if expected is not None and info.bitrate != expected:
        return Check("bitrate", Verdict.FAIL, value, f"expected {expected} bit/s", data)
    return Check("bitrate", Verdict.PASS, value, "" if expected else "no expected bitrate given", data)


def check_can_state(info: LinkInfo) -> Check:
    """The CAN controller state as the driver reports it."""
    if info.virtual:
        return Check("can-state", Verdict.SKIP, "n/a (virtual)", "vcan has no CAN controller", {})
    state = info.state
    data = {"state": state}
    if state is None:
        return Check("can-state", Verdict.WARN, "unknown", "the driver reports no state", data)
    if state == "ERROR-ACTIVE":
        return Check("can-state", Verdict.PASS, state, "", data)
    if state in ("ERROR-WARNING", "ERROR-PASSIVE"):
        return Check("can-state", Verdict.WARN, state, "errors on the bus: termination, bitrate, wiring?",
                     data)
    return Check("can-state", Verdict.FAIL, state,
                 "the controller does not take part in the bus (bus-off recovers only with restart-ms)",
                 data)


def check_error_counters(info: LinkInfo) -> Check:
    """TEC/REC against the ISO 11898 limits, plus the interface's rx/tx error and drop counters."""
    stats = dict(info.stats)
    errs = {k: v for k, v in stats.items() if k in ("rx_errors", "tx_errors", "rx_dropped", "tx_dropped",
                                                     "rx_over_errors") and v}
    can_stats = {k: v for k, v in info.can_stats.items() if v}
    data = {"tx_errors": info.tx_errors, "rx_errors": info.rx_errors, "interface": errs,
            "can_stats": can_stats}
    parts = []
    if info.tx_errors is not None:
        parts.append(f"TEC {info.tx_errors} REC {info.rx_errors}")
    parts.append(", ".join(f"{k} {v}" for k, v in {**errs, **can_stats}.items()) or "no errors counted")
    value = "; ".join(parts)
    worst = max(info.tx_errors or 0, info.rx_errors or 0)
    if worst >= _TEC_PASSIVE or can_stats.get("bus_off"):
        return Check("error-counters", Verdict.FAIL if worst >= _TEC_PASSIVE else Verdict.WARN, value,
                     "error passive or bus-off seen", data)
    if worst >= _TEC_WARN or errs or can_stats:
        return Check("error-counters", Verdict.WARN, value, "errors counted since the interface came up",
                     data)
    return Check("error-counters", Verdict.PASS, value, "", data)


def check_restart(info: LinkInfo) -> Check:
    """``restart-ms``: 0 means a bus-off controller stays off until someone restarts it."""
    if info.virtual:
        return Check("bus-off-recovery", Verdict.SKIP, "n/a (virtual)", "vcan cannot go bus-off", {})
    if info.restart_ms is None:
        return Check("bus-off-recovery", Verdict.WARN, "unknown", "ip reports no restart-ms", {})
    data = {"restart_ms": info.restart_ms}
    if info.restart_ms == 0:
        return Check("bus-off-recovery", Verdict.WARN, "restart-ms 0 (off)",
                     f"ip link set {info.name} type can restart-ms 100 (deploy/mrhil-can@.service)", data)
    return Check("bus-off-recovery", Verdict.PASS, f"restart-ms {info.restart_ms}", "", data)


def interface_checks(spec: BusSpec, expected_bitrate: int | None,
                      runner: Runner | None) -> tuple[list[Check], LinkInfo | None]:
    names = ("interface", "bitrate", "can-state", "error-counters", "bus-off-recovery")
    if spec.interface != "socketcan":
        why = f"n/a ({spec.interface} bus: no network interface)"
        return [Check(n, Verdict.SKIP, why) for n in names], None
    if not spec.channel:
        why = f"bus spec {str(spec)!r} names no interface"
        return [Check("interface", Verdict.FAIL, "no channel", why)], None
    try:
        info = read_link(spec.channel, runner)
    except (FileNotFoundError, ValueError, OSError) as err:
        return [Check("interface", Verdict.FAIL, "unknown", str(err))], None
    checks = [check_interface(info)]
    if info.exists:
        checks += [check_bitrate(info, expected_bitrate), check_can_state(info), check_error_counters(info),
                   check_restart(info)]
    return checks, info


# ---- real-time privileges -----------------------------------------------------------------------

def check_sched_fifo(priority: int) -> Check:
    """Try SCHED_FIFO ``priority`` on a throwaway thread (the policy dies with the thread)."""
    if not hasattr(os, "sched_setscheduler"):
        return Check("sched-fifo", Verdict.WARN, "unsupported", "no SCHED_FIFO on this platform")
    out: list[BaseException | None] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            out.append(None)
        except OSError as exc:
            out.append(exc)

    th = threading.Thread(target=probe, name="doctor-fifo-probe")
    th.start()
    th.join()
    err = out[0] if out else RuntimeError("probe thread did not report")
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    data = {"priority": priority, "rlimit_rtprio": None if soft == resource.RLIM_INFINITY else soft}
    if err is None:
        return Check("sched-fifo", Verdict.PASS, f"permitted at priority {priority}", "", data)
    return Check("sched-fifo", Verdict.WARN, f"refused at priority {priority}",
                 f"{err}; the loop would run SCHED_OTHER (needs CAP_SYS_NICE or LimitRTPRIO)", data)


def _cap_ipc_lock() -> bool | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> _CAP_IPC_LOCK & 1)
    except OSError:
        return None
    return None


def check_mlockall() -> Check:
    """Try ``mlockall(MCL_CURRENT)`` and undo it with ``munlockall``."""
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    limit = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft} bytes"
    cap = _cap_ipc_lock()
    data = {"rlimit_memlock": None if soft == resource.RLIM_INFINITY else soft, "cap_ipc_lock": cap}
    if cap:
        limit += ", CAP_IPC_LOCK"
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        rc = libc.mlockall(_MCL_CURRENT)
        code = ctypes.get_errno()
        if rc == 0:
            libc.munlockall()
    except (OSError, AttributeError) as err:
        return Check("mlockall", Verdict.WARN, "unavailable", str(err), data)
    if rc == 0:
        return Check("mlockall", Verdict.PASS, f"permitted (RLIMIT_MEMLOCK {limit})", "", data)
    return Check("mlockall", Verdict.WARN, f"refused: {os.strerror(code)} (RLIMIT_MEMLOCK {limit})",
                 "pages stay pageable (needs CAP_IPC_LOCK or LimitMEMLOCK=infinity)", data)


def check_cpu_idle_latency(paths: tuple[str, ...]) -> Check:
    """Whether the loop's CPUs' PM QoS resume latency files (``paths``) exist and this process may
    write them (the real-time profile holds them at 0 us: the loop's CPU polls when idle); their
    values now. Reads only."""
    if not paths:
        return Check("cpu-idle-latency", Verdict.SKIP, "not checked", "no CPU named")
    now = {p: (Path(p).read_text().strip() if os.path.exists(p) else None) for p in paths}
    data = {"files": now}
    missing = [p for p, v in now.items() if v is None]
    if missing:
        return Check("cpu-idle-latency", Verdict.WARN, f"no such file: {', '.join(missing)}",
                     "a kernel without per-CPU PM QoS: the loop's CPU may halt when idle", data)
    refused = [p for p in paths if not os.access(p, os.W_OK)]
    shown = ", ".join(f"{p.split('/')[-3]} {v}" for p, v in now.items())
    if refused:
        return Check("cpu-idle-latency", Verdict.WARN, f"not writable: {', '.join(refused)}",
                     "run as root, or let the unit's ExecStartPre give group mrhil write access", data)
    return Check("cpu-idle-latency", Verdict.PASS, f"writable ({shown})", "", data)
