"""Commissioning checks (``mrhil doctor``): is this machine and this bus ready for the controller?

Every check is a function returning a :class:`Check` (``PASS`` / ``WARN`` / ``FAIL`` / ``SKIP``,
the measured value, and a detail); :func:`run_doctor` runs them in order and returns a
:class:`Report`, whose :attr:`Report.exit_code` is 0 unless a check FAILed (1). Nothing here
sends a frame: the bus is opened with receive filters only and :func:`listen` only receives (a
CAN controller still acknowledges frames in hardware unless the interface is in listen-only mode).

The checks, in order:

===================  =========================================================================
``contract``         the DBC loads and matches the vocabulary (``bridge.contract.load_contract``)
``config``           the vehicle configuration loads (``--config``); its rate agrees with the DBC's
``interface``        the SocketCAN interface exists and is up (``ip -details -json link show``)
``bitrate``          the controller's bitrate (and the expected one); vcan: "n/a (virtual)"
``can-state``        ERROR-ACTIVE passes; ERROR-WARNING/PASSIVE warn; BUS-OFF/STOPPED fail
``error-counters``   TEC/REC (< 96 pass, < 128 warn, else fail) and the interface error counters
``bus-off-recovery`` ``restart-ms`` > 0, so the kernel restarts the controller after bus-off
``permissions``      a raw CAN socket opens on the interface (receive-only)
``sched-fifo``       SCHED_FIFO at the priority, tried on a throwaway thread
``mlockall``         mlockall(MCL_CURRENT) tried and undone (munlockall)
``bus-errors``       error frames / receive failures during the listen window
``sensor-C-rate``    corner C's SENSOR frames per second over the window vs the DBC cycle time
``sensor-C-e2e``     every frame passes DLC, E2E CRC and range checks (``bridge.codec.Decoder``)
``sensor-C-counters`` alive and sample counters advance by one (a few skips warn)
``sensor-C-mac``     SecOC MACs verify (with a key); "n/a" when authentication is off
===================  =========================================================================
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from bridge.bus import open_bus, parse_bus_spec, settings_of
from bridge.doctor.capture import (
    Capture,
    SensorStats,
    check_bus_errors,
    check_sensor_counters,
    check_sensor_e2e,
    check_sensor_mac,
    check_sensor_rate,
    listen,
)
from bridge.doctor.report import (
    CORNER_NAMES,
    Check,
    DoctorOptions,
    Report,
    Verdict,
    corner_name,
    parse_corners,
)
from bridge.doctor.system import (
    check_bitrate,
    check_can_state,
    check_cpu_idle_latency,
    check_error_counters,
    check_interface,
    check_mlockall,
    check_restart,
    check_sched_fifo,
    interface_checks,
)

if TYPE_CHECKING:
    import can

    from bridge.contract import Contract
    from bridge.linkwatch import Runner
    from bridge.secoc import SecureEndpoint

__all__ = [
    "CORNER_NAMES",
    "Capture",
    "Check",
    "DoctorOptions",
    "Report",
    "SensorStats",
    "Verdict",
    "check_bitrate",
    "check_bus_errors",
    "check_can_state",
    "check_cpu_idle_latency",
    "check_error_counters",
    "check_interface",
    "check_mlockall",
    "check_restart",
    "check_sched_fifo",
    "check_sensor_counters",
    "check_sensor_e2e",
    "check_sensor_mac",
    "check_sensor_rate",
    "listen",
    "parse_corners",
    "run_doctor",
]


def _contract_check(dbc_path: str | None, loaded: Contract | None = None) -> tuple[Check, Contract | None]:
    from bridge.contract import load_contract
    from bridge.errors import ContractError

    try:
        contract = loaded if loaded is not None else load_contract(dbc_path=dbc_path) if dbc_path \
            else load_contract()
    except (ContractError, OSError) as err:
        return Check("contract", Verdict.FAIL, "does not load", str(err)), None
    n = len(contract.messages)
    sec = "SecOC messages present" if contract.security is not None else "no SecOC messages"
    return Check("contract", Verdict.PASS, f"{contract.source}: {n} messages, {contract.corners} corners, "
                 f"vocabulary matches, {sec}", "", {"source": str(contract.source), "messages": n}), contract


def _expected_rate(contract: Contract, corner: int, override: float | None) -> float | None:
    if override is not None:
        return override
    cycle = contract.message("SENSOR", corner).cycle_time_ms
    return 1000.0 / cycle if cycle else None


def _config_check(opts: DoctorOptions, dbc_rate: float | None) -> Check:
    if opts.config_path is None:
        return Check("config", Verdict.SKIP, "none given", "--config FILE checks the vehicle configuration")
    data = {"path": opts.config_path, "sensor_rate_hz": opts.config_rate_hz, "dbc_rate_hz": dbc_rate}
    value = f"{opts.config_path}: loads"
    if opts.config_rate_hz is not None and dbc_rate is not None and \
            abs(opts.config_rate_hz - dbc_rate) > 1e-9 * dbc_rate:
        return Check("config", Verdict.WARN, f"{value}; sensor_rate_hz {opts.config_rate_hz:g}",
                     f"the DBC's SENSOR cycle time says {dbc_rate:g} Hz", data)
    return Check("config", Verdict.PASS, value, "", data)


def _open_checks(opts: DoctorOptions, contract: Contract) -> tuple[Check, can.BusABC | None]:
    from bridge.errors import BusInitializationError

    try:
        bus = open_bus(opts.bus, contract=contract, kinds=("SENSOR",))  # a spec or [bus] settings
    except BusInitializationError as err:
        cause = err.__cause__
        hint = " (run as root, or give the service CAP_NET_RAW)" if isinstance(cause, PermissionError) \
            or "Operation not permitted" in str(err) else ""
        return Check("permissions", Verdict.FAIL, "cannot open the bus", f"{err}{hint}"), None
    from bridge.tap import enlarge_rx_buffer

    enlarge_rx_buffer(bus)  # a reader starved of CPU must not lose frames (counter skips) silently
    return Check("permissions", Verdict.PASS, f"{_shown(opts)}: opened receive-only", ""), bus


def _shown(opts: DoctorOptions) -> str:
    """The bus as the report shows it: the spec given, or the spec of the [bus] settings."""
    return opts.bus if isinstance(opts.bus, str) else opts.bus.spec()


def _observers(opts: DoctorOptions, contract: Contract, bus: can.BusABC) -> dict[int, SecureEndpoint]:
    from bridge.secoc import Role, open_endpoint

    eps = {c: open_endpoint(opts.key_file, contract, Role.OBSERVER, c) for c in opts.corners}
    for ep in eps.values():
        ep.extend_filters(bus)
    return eps


def _corner_checks(opts: DoctorOptions, contract: Contract, capture: Capture | None, why_not: str,
                   secured: bool) -> list[Check]:
    checks: list[Check] = []
    for c in opts.corners:
        names = [f"sensor-{corner_name(c)}-{k}" for k in ("rate", "e2e", "counters", "mac")]
        if capture is None:
            checks += [Check(n, Verdict.SKIP, "not checked", why_not) for n in names]
            continue
        expected = _expected_rate(contract, c, opts.expected_rate_hz)
        st = capture.sensors[c]
        if expected is None:
            checks.append(Check(names[0], Verdict.FAIL, f"{st.frames} frames",
                                "the DBC has no GenMsgCycleTime for SENSOR; give --expect-rate"))
        else:
            checks.append(check_sensor_rate(st, c, capture.duration_s, expected, opts.rate_tolerance))
        checks += [check_sensor_e2e(st, c), check_sensor_counters(st, c), check_sensor_mac(st, c, secured)]
    return checks


def run_doctor(opts: DoctorOptions, runner: Runner | None = None) -> Report:
    """Run every check of the module docstring for ``opts``; nothing is sent.

    ``runner``: a stand-in for ``subprocess.run`` of the ``ip`` command (tests). Raises
    ``bridge.errors.BusSpecError`` for a malformed bus spec (a usage error), nothing else: each
    failure is a FAIL check.
    """
    bus_settings = settings_of(opts.bus)
    spec = parse_bus_spec(_shown(opts))
    expected_bitrate = opts.expected_bitrate
    if expected_bitrate is None and bus_settings.bitrate is not None:
        expected_bitrate = bus_settings.bitrate
    checks: list[Check] = []
    contract_check, contract = _contract_check(opts.dbc_path, opts.contract)
    checks.append(contract_check)
    dbc_rate = _expected_rate(contract, opts.corners[0], None) if contract is not None else None
    checks.append(_config_check(opts, dbc_rate))
    iface_checks, info = interface_checks(spec, expected_bitrate, runner)
    checks += iface_checks
    checks += [check_sched_fifo(opts.fifo_priority), check_mlockall(),
               check_cpu_idle_latency(opts.resume_latency_paths)]
    bus = None
    why_not = ""
    if contract is None:
        why_not = "the contract did not load"
        checks.append(Check("permissions", Verdict.SKIP, "not checked", why_not))
    elif info is not None and not (info.exists and info.up):
        why_not = f"interface {info.name} is {'down' if info.exists else 'missing'}"
        checks.append(Check("permissions", Verdict.SKIP, "not checked", why_not))
    else:
        perm, bus = _open_checks(opts, contract)
        checks.append(perm)
        why_not = "" if bus is not None else "the bus did not open"
    capture = None
    secured = opts.key_file is not None
    try:
        if bus is not None and contract is not None:
            secure = _observers(opts, contract, bus) if secured else None
            capture = listen(bus, contract, opts.corners, opts.listen_s, secure)
            checks.append(check_bus_errors(capture.events))
        else:
            checks.append(Check("bus-errors", Verdict.SKIP, "not checked", why_not))
    except Exception as err:  # a key file that does not load, a bus that fails mid-window
        checks.append(Check("bus-errors", Verdict.FAIL, "listening failed", f"{type(err).__name__}: {err}"))
        capture, why_not = None, "listening failed"
    finally:
        if bus is not None:
            bus.shutdown()
    if contract is not None:
        checks += _corner_checks(opts, contract, capture, why_not, secured)
    return Report(tuple(checks), _shown(opts))
