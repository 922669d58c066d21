"""The state of a CAN network interface, and the bookkeeping of a node riding through link loss.

:func:`read_link` asks ``ip -details -statistics -json link show DEV`` (iproute2) and returns a
:class:`LinkInfo`: whether the interface exists and is up, its kind (``can``, ``vcan``, ...), and for
a real CAN controller its bitrate, controller state (ERROR-ACTIVE / ERROR-WARNING / ERROR-PASSIVE /
BUS-OFF / STOPPED), ``restart-ms`` (automatic bus-off recovery) and error counters. A virtual CAN
interface has none of those: its fields are None. Nothing here sends a frame or changes a setting.

:class:`LinkMonitor` is what a node (plant, controller, recorder) keeps to ride through link loss
(interface down, bus-off, adapter unplugged): the first failure of a run of failures gives a text to
record ("link lost"), later ones are only counted, and the first success after them gives the
recovery text ("link back after N failures, D s"). So a 2 s outage at 1 kHz records two events, not
two thousand. Its methods are cheap enough for a node's per-frame path; the hot path checks
:attr:`LinkMonitor.down` (a plain attribute) before calling :meth:`LinkMonitor.ok`.

An unplugged adapter (the interface unregistered: ENODEV) is ridden through by the bus itself:
:mod:`bridge.reopen` closes the dead socket and opens a new one when the interface is back; the node
sees one failure (``BusEventKind.INTERFACE_GONE``) and records it here like any link loss.

Bus-off cannot happen on vcan (there is no CAN controller and no error counting); on a real
controller it arrives as an error frame (``CAN_ERR_BUSOFF``, :class:`bridge.bus.BusEventKind`
``BUS_OFF``) and, with ``restart-ms`` set, is followed by ``CAN_ERR_RESTARTED`` after that many ms.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from bridge.bus import BusEvent, BusEventKind, Severity

__all__ = ["IP_COMMAND", "LinkInfo", "LinkMonitor", "parse_ip_link", "read_link"]

IP_COMMAND = ("ip", "-details", "-statistics", "-json", "link", "show")
"""The iproute2 command whose JSON :func:`parse_ip_link` reads (the device name is appended)."""

Runner = Callable[[list[str]], "subprocess.CompletedProcess[str]"]


@dataclass(frozen=True)
class LinkInfo:
    """One network interface as iproute2 reports it (units: bit/s, ms, frames, bytes).

    ``exists`` False: the interface is not there (``error`` says what ``ip`` answered). ``up``: the
    administrative UP flag; ``lower_up``: the carrier (LOWER_UP). ``kind``: ``linkinfo.info_kind``
    (``can``, ``vcan``, ``vxcan``; None for a plain netdev). ``state``, ``bitrate``, ``sample_point``,
    ``data_bitrate``, ``restart_ms``, ``tx_errors``/``rx_errors`` (the controller's error counters
    TEC/REC), ``ctrlmode``: a real CAN controller's, None where ``ip`` did not report them.
    ``stats``: the kernel's interface counters (rx/tx packets, errors, dropped), ``can_stats``: the
    CAN device statistics (bus_error, error_warning, error_passive, bus_off, restarts, ...).
    """

    name: str
    exists: bool
    error: str = ""
    up: bool = False
    lower_up: bool = False
    operstate: str = ""
    kind: str | None = None
    state: str | None = None
    bitrate: int | None = None
    sample_point: str | None = None
    data_bitrate: int | None = None
    restart_ms: int | None = None
    tx_errors: int | None = None
    rx_errors: int | None = None
    ctrlmode: tuple[str, ...] = ()
    stats: Mapping[str, int] = field(default_factory=dict)
    can_stats: Mapping[str, int] = field(default_factory=dict)

    @property
    def virtual(self) -> bool:
        """True for a virtual CAN interface (vcan, vxcan): no bitrate, no controller, no bus-off."""
        return self.kind in ("vcan", "vxcan")


def _int_or_none(value: Any) -> int | None:
    return int(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _counters(table: Any) -> dict[str, int]:
    if not isinstance(table, Mapping):
        return {}
    return {str(k): int(v) for k, v in table.items() if isinstance(v, int) and not isinstance(v, bool)}


def parse_ip_link(name: str, text: str) -> LinkInfo:
    """Parse the JSON of ``ip -details -statistics -json link show NAME`` into a :class:`LinkInfo`.

    Raises ``ValueError`` naming ``name`` when ``text`` is not the JSON list of one link.
    """
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"ip link show {name}: output is not JSON: {err}") from err
    if not isinstance(data, list) or len(data) != 1 or not isinstance(data[0], Mapping):
        raise ValueError(f"ip link show {name}: expected a JSON list of one link, got {text[:120]!r}")
    link = data[0]
    flags = link.get("flags") or []
    info = link.get("linkinfo") or {}
    idata = info.get("info_data") or {}
    timing = idata.get("bittiming") or {}
    dtiming = idata.get("data_bittiming") or {}
    berr = idata.get("berr_counter") or {}
    s64 = link.get("stats64") or link.get("stats") or {}
    stats: dict[str, int] = {}
    for direction in ("rx", "tx"):
        for key, value in _counters(s64.get(direction)).items():
            stats[f"{direction}_{key}"] = value
    ctrl = idata.get("ctrlmode") or []
    return LinkInfo(
        name=str(link.get("ifname", name)),
        exists=True,
        up="UP" in flags,
        lower_up="LOWER_UP" in flags,
        operstate=str(link.get("operstate", "")),
        kind=info.get("info_kind"),
        state=idata.get("state"),
        bitrate=_int_or_none(timing.get("bitrate")),
        sample_point=None if timing.get("sample_point") is None else str(timing.get("sample_point")),
        data_bitrate=_int_or_none(dtiming.get("bitrate")),
        restart_ms=_int_or_none(idata.get("restart_ms")),
        tx_errors=_int_or_none(berr.get("tx")),
        rx_errors=_int_or_none(berr.get("rx")),
        ctrlmode=tuple(str(c) for c in ctrl) if isinstance(ctrl, list) else (),
        stats=stats,
        can_stats=_counters(info.get("info_xstats")),
    )


def _run(argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, timeout=10.0, check=False)


def read_link(name: str, runner: Runner | None = None) -> LinkInfo:
    """The :class:`LinkInfo` of interface ``name`` from iproute2 (``runner``: a stand-in for tests).

    A missing interface gives ``exists=False`` with ``ip``'s message in ``error``. Raises
    ``FileNotFoundError`` when ``ip`` is not installed (iproute2), ``ValueError`` when its output
    cannot be parsed. Sends nothing, changes nothing.
    """
    if runner is None:
        if shutil.which(IP_COMMAND[0]) is None:
            raise FileNotFoundError("the 'ip' command (iproute2) is not installed")
        runner = _run
    proc = runner([*IP_COMMAND, name])
    if proc.returncode != 0:
        message = (proc.stderr or proc.stdout or "").strip() or f"exit status {proc.returncode}"
        return LinkInfo(name=name, exists=False, error=message)
    return parse_ip_link(name, proc.stdout)


class LinkMonitor:
    """Counts a node's link failures and recoveries; gives the text to record at each transition.

    ``what``: the node's name in the texts (``"plant"``, ``"controller"``, ``"tap"``). ``clock``:
    seconds (monotonic by default). :meth:`failed` returns a text for the first failure of a run
    (None for the rest), :meth:`ok` the recovery text after a run (None otherwise). Counters:
    :attr:`losses` (runs of failures), :attr:`failures` (every failed operation), :attr:`down`
    (inside a run now).
    """

    def __init__(self, what: str, clock: Callable[[], float] = time.monotonic) -> None:
        self.what = what
        self.down = False
        self.losses = 0
        self.failures = 0
        self._run_failures = 0
        self._since = 0.0
        self._clock = clock
        self._noted: dict[BusEventKind, float] = {}

    def failed(self, event: BusEvent | str) -> str | None:
        """One failed send/receive (a :class:`~bridge.bus.BusEvent`, or a text): the text to record
        if it starts a run of failures, else None."""
        self.failures += 1
        self._run_failures += 1
        if self.down:
            return None
        self.down = True
        self.losses += 1
        self._since = self._clock()
        if isinstance(event, BusEvent):
            detail = f"{event.kind.value}: {event.detail}" if event.detail else event.kind.value
        else:
            detail = event
        return f"{self.what}: link lost ({detail}); fail-safe, retrying"

    def note(self, event: BusEvent, min_interval_s: float = 1.0) -> str | None:
        """An error frame or other bus event that is not a failed operation: its text to record -
        always for bus-off and recoveries (FATAL / INFO), else at most once per ``min_interval_s``
        per kind (an error storm must not flood the recorder) - or None."""
        now = self._clock()
        if event.severity not in (Severity.FATAL, Severity.INFO):
            last = self._noted.get(event.kind)
            if last is not None and now - last < min_interval_s:
                return None
        self._noted[event.kind] = now
        detail = f": {event.detail}" if event.detail else ""
        return f"{self.what}: bus {event.kind.value}{detail}"

    def ok(self) -> str | None:
        """A send/receive that worked: the recovery text if a run of failures just ended, else None."""
        if not self.down:
            return None
        self.down = False
        n, self._run_failures = self._run_failures, 0
        return f"{self.what}: link back after {n} failed operations, {self._clock() - self._since:.3f} s"
