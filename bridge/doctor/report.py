"""The doctor's vocabulary: a :class:`Check` (verdict, measured value, detail), the :class:`Report`
of a run and its exit code, the :class:`DoctorOptions` and the corner names."""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from bridge.bus_settings import BusSettings
    from bridge.contract import Contract

__all__ = ["CORNER_NAMES", "Check", "DoctorOptions", "Report", "Verdict", "corner_name", "parse_corners"]

CORNER_NAMES = ("FL", "FR", "RL", "RR")


def corner_name(c: int) -> str:
    """``FL``, ``FR``, ``RL``, ``RR`` for 0..3 (else the number)."""
    return CORNER_NAMES[c] if 0 <= c < len(CORNER_NAMES) else str(c)


class Verdict(enum.Enum):
    PASS = "PASS"
    WARN = "WARN"
    FAIL = "FAIL"
    SKIP = "SKIP"


@dataclass(frozen=True)
class Check:
    """One check's outcome: ``name``, ``verdict``, ``value`` (what was measured, as shown),
    ``detail`` (why, what to do) and ``data`` (the measurement as JSON values)."""

    name: str
    verdict: Verdict
    value: str
    detail: str = ""
    data: Mapping[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "verdict": self.verdict.value, "value": self.value,
                "detail": self.detail, "data": dict(self.data)}


@dataclass(frozen=True)
class Report:
    """All checks of one ``mrhil doctor`` run, in order."""

    checks: tuple[Check, ...]
    bus: str

    @property
    def exit_code(self) -> int:
        """0 when no check FAILed (WARN and SKIP pass), else 1."""
        return 1 if any(c.verdict is Verdict.FAIL for c in self.checks) else 0

    def counts(self) -> dict[str, int]:
        return {v.value: sum(c.verdict is v for c in self.checks) for v in Verdict}

    def get(self, name: str) -> Check:
        """The check called ``name``; ``KeyError`` naming it if there is none."""
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(f"no check named {name!r}; checks: {', '.join(c.name for c in self.checks)}")

    def as_dict(self) -> dict[str, Any]:
        return {"bus": self.bus, "exit_code": self.exit_code, "counts": self.counts(),
                "checks": [c.as_dict() for c in self.checks]}


@dataclass(frozen=True)
class DoctorOptions:
    """What to check. ``bus``: a bus spec (``socketcan:can0``, ``virtual:hil``) or the
    :class:`bridge.bus_settings.BusSettings` of a configuration's ``[bus]`` (opened with them, so
    ``use_rc_files`` holds); ``dbc_path``: None for the packaged DBC; ``contract``: a contract
    already loaded (a configuration's ``[contract]``: DBC, id overrides, FD), used instead of
    ``dbc_path``; ``corners``: corner numbers 0..3; ``listen_s``: the listen window, s;
    ``expected_rate_hz``: None for the DBC's SENSOR cycle time; ``rate_tolerance``: relative;
    ``expected_bitrate``: bit/s or None (then the spec's ``bitrate=`` option, if any);
    ``key_file``: SecOC key (MAC checks), None for off; ``fifo_priority``: 1..99;
    ``config_path``: the vehicle configuration (or a flat controller TOML), shown in the ``config``
    check; ``config_rate_hz``: its ``[contract] sensor_rate_hz`` where it sets one (the caller loaded
    it; bridge does not import the controller's sections); ``resume_latency_paths``: the per-CPU PM
    QoS resume latency files the controller's real-time profile would hold (the caller names them,
    ``controller.pmqos``), empty: not checked."""

    bus: str | BusSettings
    dbc_path: str | None = None
    contract: Contract | None = None
    corners: tuple[int, ...] = (0,)
    listen_s: float = 2.0
    expected_rate_hz: float | None = None
    rate_tolerance: float = 0.1
    expected_bitrate: int | None = None
    key_file: str | None = None
    fifo_priority: int = 80
    config_path: str | None = None
    config_rate_hz: float | None = None
    resume_latency_paths: tuple[str, ...] = ()


def parse_corners(text: str) -> tuple[int, ...]:
    """``"FL,RR"`` or ``"0,3"`` -> ``(0, 3)``; raises ``ValueError`` naming a bad entry."""
    out: list[int] = []
    for item in (s.strip() for s in text.split(",")):
        if item.upper() in CORNER_NAMES:
            c = CORNER_NAMES.index(item.upper())
        elif item.isdigit() and int(item) < len(CORNER_NAMES):
            c = int(item)
        else:
            raise ValueError(f"corner {item!r} is not one of {', '.join(CORNER_NAMES)} or 0..3")
        if c in out:
            raise ValueError(f"corner {item!r} given twice")
        out.append(c)
    if not out:
        raise ValueError("no corner given")
    return tuple(out)
