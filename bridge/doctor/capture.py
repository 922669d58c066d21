"""The doctor's listen window: receive only, tally each corner's SENSOR frames, and judge them
(rate against the DBC's cycle time, E2E CRCs, counters, SecOC MACs) and the bus events seen."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from bridge.bus import BusEvent, BusEventKind, Severity, recv
from bridge.codec import Decoder, Reject, SensorFrame
from bridge.doctor.report import Check, Verdict, corner_name

if TYPE_CHECKING:
    import can

    from bridge.contract import Contract
    from bridge.secoc import SecureEndpoint

__all__ = ["Capture", "SensorStats", "check_bus_errors", "check_sensor_counters", "check_sensor_e2e",
           "check_sensor_mac", "check_sensor_rate", "listen"]

_TS_SANE_S = 5.0  # a frame timestamp this close to time.time() is on the wall clock


@dataclass
class SensorStats:
    """What one corner's SENSOR frames did in the window (timestamps: the frames', s)."""

    frames: int = 0
    first_ts: float | None = None
    last_ts: float | None = None
    max_gap_s: float = 0.0
    rejects: dict[str, int] = field(default_factory=dict)
    sample_skips: int = 0
    sample_repeats: int = 0
    last_sample: int | None = None
    auth: dict[str, int] = field(default_factory=dict)
    authenticators: int = 0


@dataclass
class Capture:
    """The listen window: its length (s), each corner's :class:`SensorStats`, other frames, bus events."""

    duration_s: float
    sensors: dict[int, SensorStats]
    other_frames: int = 0
    events: list[BusEvent] = field(default_factory=list)


def _on_sensor(st: SensorStats, decoder: Decoder, msg: can.Message, authentic: can.Message | None,
               counter_modulo: int) -> None:
    st.frames += 1
    ts = float(msg.timestamp)
    if st.last_ts is not None:
        st.max_gap_s = max(st.max_gap_s, ts - st.last_ts)
    else:
        st.first_ts = ts
    st.last_ts = ts
    reject, frame = decoder.decode(authentic if authentic is not None else msg)
    if reject is not Reject.OK:
        st.rejects[reject.name] = st.rejects.get(reject.name, 0) + 1
    if isinstance(frame, SensorFrame):
        if st.last_sample is not None:
            step = (frame.counter - st.last_sample) % counter_modulo
            if step == 0:
                st.sample_repeats += 1
            elif step != 1:
                st.sample_skips += 1
        st.last_sample = frame.counter


class _Tally:
    """Routes each received frame of the window to its corner's :class:`SensorStats`."""

    def __init__(self, contract: Contract, corners: Sequence[int], listen_s: float,
                 secure: Mapping[int, SecureEndpoint] | None) -> None:
        self.decoder = Decoder(contract)
        self.sensor_ids = {contract.frame_id("SENSOR", c): c for c in corners}
        self.modulo = contract.counter_modulo("SENSOR")
        self.cap = Capture(listen_s, {c: SensorStats() for c in corners})
        self.secure = dict(secure or {})
        self.auth_ids: dict[int, int] = {}  # security frame id -> corner
        self.sensor_auth: set[int] = set()  # the SENSOR authenticators' ids (classical CAN)
        for c, ep in self.secure.items():
            self.auth_ids.update(dict.fromkeys(ep.rx_ids, c))
        if self.secure and contract.security is not None:
            self.sensor_auth = {contract.security.auth[("SENSOR", c)].frame_id for c in self.secure}

    def take(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        corner = self.sensor_ids.get(fid)
        if corner is not None:
            st = self.cap.sensors[corner]
            ep = self.secure.get(corner)
            authentic = None
            if ep is not None:
                before = dict(ep.counts)
                authentic = ep.verify(msg)
                for k, v in ep.counts.items():
                    if v != before[k]:
                        st.auth[k.name] = st.auth.get(k.name, 0) + v - before[k]
            _on_sensor(st, self.decoder, msg, authentic, self.modulo)
        elif fid in self.auth_ids:
            c = self.auth_ids[fid]
            self.secure[c].handle(msg)  # an observer answers nothing; nothing is sent either way
            if fid in self.sensor_auth:
                self.cap.sensors[c].authenticators += 1
        else:
            self.cap.other_frames += 1


def _on_wall_clock(ts: float) -> bool:
    """A frame timestamp (s) on this host's wall clock (socketcan, virtual), not a driver's own."""
    return abs(ts - time.time()) < _TS_SANE_S


def listen(bus: can.BusABC, contract: Contract, corners: Sequence[int], listen_s: float,
           secure: Mapping[int, SecureEndpoint] | None = None,
           clock: Callable[[], float] = time.monotonic) -> Capture:
    """Receive (never send) for ``listen_s`` seconds; tally each corner's SENSOR frames.

    The window is ``[w0, w0 + listen_s]`` on the wall clock: what queued before it is dropped, and
    frames stamped inside it that this process had not read by its end are still read (so a
    loaded host does not make the rate look low). Frames whose timestamps are not on the wall
    clock (a driver's own clock) count by arrival instead.
    ``secure``: per corner an OBSERVER :class:`~bridge.secoc.SecureEndpoint` (it follows handshakes
    and verifies MACs; an observer returns nothing to send, and nothing would be sent anyway).
    """
    tally = _Tally(contract, corners, listen_s, secure)
    cap = tally.cap
    for _ in range(1 << 16):  # what queued since the bus opened is before the window
        msg, event = recv(bus, 0.0)
        if msg is None and event is None:
            break
    w0 = time.time()
    w1 = w0 + listen_s
    t_end = clock() + listen_s
    while (remaining := t_end - clock()) > 0:
        msg, event = recv(bus, min(remaining, 0.1))
        if event is not None:
            cap.events.append(event)
            if event.kind in (BusEventKind.RECEIVE_FAILED, BusEventKind.INTERFACE_DOWN):
                time.sleep(min(remaining, 0.05))
        elif msg is not None and not (_on_wall_clock(msg.timestamp) and msg.timestamp < w0):
            tally.take(msg)
    for _ in range(1 << 20):  # read what was stamped inside the window but not yet read
        msg, event = recv(bus, 0.0)
        if msg is None or not _on_wall_clock(msg.timestamp) or msg.timestamp > w1:
            break
        tally.take(msg)
    return cap


# ---- the checks of a capture --------------------------------------------------------------------

def check_sensor_rate(st: SensorStats, corner: int, window_s: float, expected_hz: float,
                      tolerance: float) -> Check:
    """Frames per second over the window (frames / window) within ``tolerance`` of ``expected_hz``."""
    name = f"sensor-{corner_name(corner)}-rate"
    rate = st.frames / window_s if window_s > 0 else 0.0
    data = {"frames": st.frames, "window_s": window_s, "rate_hz": rate, "expected_hz": expected_hz,
            "tolerance": tolerance, "max_gap_s": st.max_gap_s}
    value = f"{rate:.1f} Hz ({st.frames} frames in {window_s:g} s; expected {expected_hz:g} Hz " \
            f"+-{tolerance:.0%}" + (f", max gap {st.max_gap_s * 1e3:.1f} ms)" if st.frames > 1 else ")")
    if st.frames == 0:
        return Check(name, Verdict.FAIL, value, "no SENSOR frame of this corner arrived", data)
    if abs(rate - expected_hz) > tolerance * expected_hz:
        return Check(name, Verdict.FAIL, value, "rate outside the tolerance", data)
    return Check(name, Verdict.PASS, value, "", data)


_E2E_REJECTS = ("WRONG_DLC", "BAD_CRC", "OUT_OF_RANGE", "NOT_FINITE", "UNKNOWN_ID")
_COUNTER_REJECTS = ("COUNTER_REPEATED", "COUNTER_SKIPPED")


def check_sensor_e2e(st: SensorStats, corner: int) -> Check:
    """Every frame passed DLC, E2E CRC and range checks."""
    name = f"sensor-{corner_name(corner)}-e2e"
    bad = {k: v for k, v in st.rejects.items() if k in _E2E_REJECTS}
    data = {"frames": st.frames, "rejects": bad}
    if st.frames == 0:
        return Check(name, Verdict.SKIP, "no frames", "nothing to check", data)
    n_bad = sum(bad.values())
    value = f"{st.frames - n_bad}/{st.frames} valid" + (
        " (" + ", ".join(f"{k} {v}" for k, v in bad.items()) + ")" if bad else "")
    if n_bad:
        return Check(name, Verdict.FAIL, value, "frames rejected: DBC/E2E data ids, sender, or corruption",
                     data)
    return Check(name, Verdict.PASS, value, "", data)


def check_sensor_counters(st: SensorStats, corner: int) -> Check:
    """Alive counters (E2E) and sample counters advance by one; skips up to 1 % warn, more fail."""
    name = f"sensor-{corner_name(corner)}-counters"
    alive = {k: v for k, v in st.rejects.items() if k in _COUNTER_REJECTS}
    data = {"frames": st.frames, "alive": alive, "sample_skips": st.sample_skips,
            "sample_repeats": st.sample_repeats}
    if st.frames == 0:
        return Check(name, Verdict.SKIP, "no frames", "nothing to check", data)
    skips = alive.get("COUNTER_SKIPPED", 0) + st.sample_skips
    repeats = alive.get("COUNTER_REPEATED", 0) + st.sample_repeats
    value = f"{skips} skips, {repeats} repeats in {st.frames} frames"
    if repeats or skips > 0.01 * st.frames:
        return Check(name, Verdict.FAIL, value, "repeated counters (a second sender?) or many lost frames",
                     data)
    if skips:
        return Check(name, Verdict.WARN, value, "a few frames lost (bus load or this host's receive queue)",
                     data)
    return Check(name, Verdict.PASS, value, "", data)


def check_sensor_mac(st: SensorStats, corner: int, secured: bool) -> Check:
    """SecOC: every SENSOR frame's MAC verifies (needs the session handshake inside the window)."""
    name = f"sensor-{corner_name(corner)}-mac"
    if not secured:
        return Check(name, Verdict.SKIP, "n/a (SecOC off)", "no key given (--key or [security] key_file)")
    data = {"frames": st.frames, "auth": dict(st.auth), "authenticators": st.authenticators}
    if st.frames == 0:
        return Check(name, Verdict.SKIP, "no frames", "nothing to check", data)
    ok = st.auth.get("OK", 0)
    bad = {k: v for k, v in st.auth.items() if k not in ("OK", "NO_SESSION")}
    value = f"{ok}/{st.frames} verified" + (
        " (" + ", ".join(f"{k} {v}" for k, v in st.auth.items() if k != "OK") + ")"
        if ok != st.frames else "")
    if bad:
        return Check(name, Verdict.FAIL, value, "MACs that do not verify: wrong key, forged or replayed",
                     data)
    if ok == 0:
        if st.authenticators:
            return Check(name, Verdict.WARN, value, "authenticated traffic, but the session handshake was "
                         "not inside the window: restart the controller while doctor listens", data)
        return Check(name, Verdict.FAIL, value, "no authenticators: the sender does not sign", data)
    return Check(name, Verdict.PASS, value, "", data)


def check_bus_errors(events: Iterable[BusEvent]) -> Check:
    """Error frames and receive failures seen while listening (bus-off, interface down: FAIL)."""
    events = list(events)
    kinds: dict[str, int] = {}
    for e in events:
        kinds[e.kind.value] = kinds.get(e.kind.value, 0) + 1
    data = {"events": kinds}
    if not events:
        return Check("bus-errors", Verdict.PASS, "none", "", data)
    value = ", ".join(f"{k} {v}" for k, v in kinds.items())
    worst = max(e.severity for e in events)
    detail = events[-1].detail
    if worst >= Severity.FATAL or any(e.kind is BusEventKind.RECEIVE_FAILED for e in events):
        return Check("bus-errors", Verdict.FAIL, value, detail, data)
    return Check("bus-errors", Verdict.WARN, value, detail, data)
