"""The bridge's own sections of the configuration schema (``bridge.settings``): ``[bus]``,
``[contract]``, ``[corners]``, ``[record]``, ``[security]`` and ``[arming]``.

Registered in the ``mrhil.settings`` entry-point group like the sections of the packages above.
"""

from __future__ import annotations

import math

from bridge.bus_settings import check_options
from bridge.errors import BusSpecError
from bridge.settings import CORNER_NAMES, Field, Section, Settings, SettingsError, fmt_value

__all__ = ["sections"]


def _interfaces() -> tuple[str, ...]:
    import can

    return tuple(sorted(can.interfaces.VALID_INTERFACES))


def _bus_section() -> Section:
    return Section("bus", "The CAN bus (python-can). Only what is written here reaches python-can.", (
        Field("interface", "str", "virtual", "python-can interface (socketcan on Linux; virtual: in-process)",
              choices=_interfaces()),
        Field("channel", "str", "mrhil-hil", "channel: can0, vcan0, PCAN_USBBUS1, a virtual bus name"),
        Field("bitrate", "int", None, "nominal (arbitration) bit rate; SocketCAN sets it with `ip link`",
              "bit/s", 5_000, 1_000_000, nullable=True, default_text="not set (the interface's)",
              example=500_000),
        Field("data_bitrate", "int", None, "CAN FD data-phase bit rate", "bit/s", 100_000, 12_000_000,
              nullable=True, default_text="not set (the interface's)", example=2_000_000),
        Field("fd", "bool", False, "open the bus for CAN FD frames"),
        Field("receive_own_messages", "bool", False, "receive the frames this process sends"),
        Field("use_rc_files", "bool", False, "let python-can merge ~/.canrc, can.ini and CAN_* environment "
              "variables (off: only this table)"),
        Field("config_context", "str", None, "python-can config file section to read (use_rc_files only)",
              nullable=True, default_text="not set ([default])", example="default"),
        Field("options", "options", None, "[bus.options]: further python-can options of the interface, "
              "checked against it (an unknown option is an error)", nullable=True,
              default_text="none"),
    ), check=_check_bus)


def _contract_section() -> Section:
    return Section("contract", "The CAN contract: the DBC is the single source of truth.", (
        Field("dbc", "path", None, "DBC file (relative to this file)", nullable=True,
              default_text="the packaged bridge/mrhil.dbc", example="mrhil.dbc"),
        Field("fd", "bool", False, "send every contract message with CAN FD framing"),
        Field("sensor_rate_hz", "float", None, "SENSOR frame rate both nodes agree on", "Hz", 0.1, 20_000.0,
              nullable=True, default_text="1000 / the DBC's SENSOR GenMsgCycleTime (1 ms: 1000 Hz)",
              flag="--sensor-rate", example=1000.0),
        Field("ids", "ids", None, "[contract.ids]: KIND = base id (all corners, base + corner) or "
              "MESSAGE_NAME = id", nullable=True, default_text="the DBC's ids"),
    ))


def _corner_field(key: str, doc: str, unit: str, lo: float, hi: float, example: float, **kw: object) -> Field:
    return Field(key, "float", None, doc, unit, lo, hi, nullable=True, default_text=f"[controller] {key}",
                 example=example, **kw)  # type: ignore[arg-type]


def _corners_section() -> Section:
    items = (
        _corner_field("K1", "gain K1 of u1 = K1*y", "1/s", -1e4, 1e4, 0.0),
        _corner_field("K2", "gain K2 of u2 = K2*z", "1/s", -1e4, 1e4, 2.0),
        _corner_field("fail_safe_current1_a", "fail-safe coil current, channel 1", "A", -5.0, 5.0, 0.0),
        _corner_field("fail_safe_current2_a", "fail-safe coil current, channel 2", "A", -5.0, 5.0, 0.0),
        _corner_field("rate_limit_a_per_s", "coil current rate limit", "A/s", 0.0, 1e6, math.inf,
                      lo_open=True, allow_inf=True),
    )
    return Section(
        "corners", "Which corners this vehicle serves; per-corner tables override [controller].",
        (Field("active", "names", ("FL",), "corners served (1 to 4), DBC order FL, FR, RL, RR",
               choices=CORNER_NAMES, flag="--corners"),),
        items=CORNER_NAMES, item_fields=items, check=_check_corners,
        item_doc="[corners.FL] ... [corners.RR]: this corner's gains, limits and fail-safe currents (absent: "
                 "the [controller] value)")


def _record_section() -> Section:
    return Section("record", "Recording (MCAP) and rotation for long drives.", (
        Field("path", "path", None, "MCAP file to record to (relative to this file)", nullable=True,
              default_text="no recording (mrhil hil: out/hil.mcap)", flag="--record",
              example="out/vehicle.mcap"),
        Field("rotate_bytes", "int", None, "start a new file after this many bytes", "bytes", 4096, 1 << 40,
              nullable=True, default_text="no rotation", example=64 << 20),
        Field("rotate_s", "float", None, "start a new file after this long", "s", 1.0, 7 * 86400.0,
              nullable=True, default_text="no rotation", example=3600.0),
    ))


def _security_section() -> Section:
    return Section("security", "Authenticated frames (SecOC-style, docs/security.md).", (
        Field("key_file", "path", None, "key file made by `mrhil key new` (mode 0600; relative to this file)",
              nullable=True, default_text="off: frames not authenticated", flag="--key",
              example="vehicle.key"),
    ))


def _arming_section() -> Section:
    return Section("arming", "Arming: start in fail-safe, go active only when the operator enables it.", (
        Field("require_enable", "bool", False, "start disarmed (fail-safe currents) until enabled: --arm, "
              "SIGUSR1 or the enable frame"),
        Field("ramp_s", "float", 1.0, "ramp from the fail-safe current to the law's output: the time to "
              "cross the DBC's whole current range (the rate is range / ramp_s)", "s", 0.0, 60.0,
              flag="--ramp"),
        Field("enable_frame_id", "int", None, "CAN id of the enable frame (data[0] = 1 arms, 0 disarms; "
              "not authenticated)", "", 0, 0x7FF, nullable=True, default_text="none", example=0x7E0),
    ))


def sections() -> tuple[Section, ...]:
    """The bridge's sections, in file order."""
    return (_bus_section(), _contract_section(), _corners_section(), _record_section(),
            _security_section(), _arming_section())


def _check_bus(settings: Settings) -> None:
    """``[bus]``: every option must be one the interface takes; FD needs fd = true."""
    b = settings.section("bus")
    opts = dict(b.get("options") or {})  # type: ignore[call-overload]
    try:
        check_options(str(b["interface"]), opts)
    except BusSpecError as err:
        key = getattr(err, "option", "")
        raise SettingsError(f"bus.options: {err}", f"bus.options.{key}") from None
    if b.get("data_bitrate") is not None and not b.get("fd"):
        raise SettingsError(f"bus.data_bitrate = {b['data_bitrate']} needs bus.fd = true", "bus.data_bitrate")
    if b.get("config_context") is not None and not b.get("use_rc_files"):
        raise SettingsError("bus.config_context names a python-can config section, which is read only "
                            "with bus.use_rc_files = true", "bus.config_context")


def _check_corners(settings: Settings) -> None:
    """Per-corner tables only for served corners (a table for a corner not served is a mistake)."""
    active = settings.section("corners").get("active") or ()
    for name in CORNER_NAMES:
        if f"corners.{name}" in settings.values and name not in active:  # type: ignore[operator]
            raise SettingsError(f"[corners.{name}] is given but corners.active = {fmt_value(active)} does "
                                f"not serve {name}", f"corners.{name}")
