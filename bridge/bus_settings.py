"""The bus settings of a configuration (``[bus]``), and the check of python-can options.

:class:`BusSettings` is what :func:`bridge.bus.open_bus` passes to python-can, explicitly: the
interface, channel, bit rates, FD, ``receive_own_messages`` and the interface's own options. Its
:meth:`BusSettings.effective` is recorded in the MCAP metadata (key ``bus_settings``).

:func:`check_options` refuses an option the interface does not take (python-can passes unknown
keyword arguments through ``**kwargs`` and ignores them silently: ``frobnicate=3`` would vanish).
The accepted names are the interface class's ``__init__`` parameters and its documented
``:param name:`` entries, plus python-can's generic ``bitrate``, ``data_bitrate``, ``fd``,
``timing``, ``receive_own_messages`` and ``can_filters``.
"""

from __future__ import annotations

import importlib
import inspect
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache

from bridge.errors import BusSpecError

__all__ = ["BusSettings", "BusTarget", "accepted_options", "check_options"]

OptionValue = bool | int | float | str

GENERIC_OPTIONS = frozenset({"bitrate", "data_bitrate", "fd", "timing", "receive_own_messages",
                             "can_filters"})
"""python-can's interface-independent configuration keys (``can.util.load_config``)."""

_PARAM_RE = re.compile(r":param(?:\s+[\w\[\], .|]+?)?\s+(\w+):")


@cache
def accepted_options(interface: str) -> frozenset[str] | None:
    """The option names ``interface``'s bus class takes, or None when its module cannot be imported
    (a missing driver: python-can then reports the failure when the bus is opened)."""
    import can

    entry = can.interfaces.BACKENDS.get(interface)
    if entry is None:
        return None
    module, cls_name = entry
    try:
        cls = getattr(importlib.import_module(module), cls_name)
    except Exception:
        return None
    names = set(GENERIC_OPTIONS)
    params = inspect.signature(cls.__init__).parameters.values()
    names.update(p.name for p in params if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL))
    names.update(_PARAM_RE.findall((cls.__init__.__doc__ or "") + (cls.__doc__ or "")))
    names.difference_update({"self", "channel", "kwargs", "interface", "bustype", "config_context",
                             "ignore_config"})
    return frozenset(names)


def check_options(interface: str, options: Mapping[str, object]) -> None:
    """Raise :class:`bridge.errors.BusSpecError` (exit 2; ``.option`` names it) for an option
    ``interface`` does not take."""
    known = accepted_options(interface)
    if known is None:
        return
    for key in options:
        if key not in known:
            err = BusSpecError(f"unknown option {key!r} = {options[key]!r} for python-can interface "
                               f"{interface!r}; it takes: {', '.join(sorted(known))}")
            err.option = key  # type: ignore[attr-defined]
            raise err


@dataclass(frozen=True)
class BusSettings:
    """Everything python-can gets for one bus (SI: bit/s). ``channel`` None: the interface's default;
    ``bitrate``/``data_bitrate`` None: not passed; ``use_rc_files``: let python-can merge its config
    files and ``CAN_*`` environment (off: never); ``config_context``: the config-file section then."""

    interface: str = "virtual"
    channel: str | None = "mrhil-hil"
    bitrate: int | None = None
    data_bitrate: int | None = None
    fd: bool = False
    receive_own_messages: bool = False
    use_rc_files: bool = False
    config_context: str | None = None
    options: Mapping[str, OptionValue] = field(default_factory=dict)

    @classmethod
    def from_section(cls, values: Mapping[str, object]) -> BusSettings:
        """From the validated ``[bus]`` values (``bridge.settings``)."""
        return cls(
            interface=str(values.get("interface", "virtual")),
            channel=None if values.get("channel") is None else str(values["channel"]),
            bitrate=values.get("bitrate"),  # type: ignore[arg-type]
            data_bitrate=values.get("data_bitrate"),  # type: ignore[arg-type]
            fd=bool(values.get("fd", False)),
            receive_own_messages=bool(values.get("receive_own_messages", False)),
            use_rc_files=bool(values.get("use_rc_files", False)),
            config_context=values.get("config_context"),  # type: ignore[arg-type]
            options=dict(values.get("options") or {}),  # type: ignore[call-overload]
        )

    @classmethod
    def from_parts(cls, interface: str, channel: str | None, options: Mapping[str, OptionValue],
                   spec: str = "") -> BusSettings:
        """From a parsed spec (``bridge.bus.parse_bus_spec``: interface, channel, options); the
        well-known options become fields. Raises BusSpecError naming ``spec`` for a bad option."""
        opts = dict(options)
        check_options(interface, opts)
        kw: dict[str, object] = {}
        for key in ("bitrate", "data_bitrate", "fd", "receive_own_messages"):
            if key in opts:
                kw[key] = opts.pop(key)
        for key in ("bitrate", "data_bitrate"):
            if key in kw and (isinstance(kw[key], bool) or not isinstance(kw[key], int) or kw[key] <= 0):
                raise BusSpecError(f"bus spec {spec!r}: {key} must be a positive integer, got {kw[key]!r}")
        for key in ("fd", "receive_own_messages"):
            if key in kw and not isinstance(kw[key], bool):
                raise BusSpecError(f"bus spec {spec!r}: {key} must be true or false, got {kw[key]!r}")
        return cls(interface=interface, channel=channel, options=opts, **kw)  # type: ignore[arg-type]

    def spec(self) -> str:
        """The equivalent spec string (what logs and messages show)."""
        opts = self.kwargs()
        if not self.receive_own_messages:
            del opts["receive_own_messages"]
        text = "".join(f",{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in opts.items())
        return f"{self.interface}:{self.channel or ''}{text}"

    def kwargs(self) -> dict[str, OptionValue]:
        """The keyword arguments for python-can besides channel and interface."""
        kw: dict[str, OptionValue] = dict(self.options)
        if self.bitrate is not None:
            kw["bitrate"] = self.bitrate
        if self.data_bitrate is not None:
            kw["data_bitrate"] = self.data_bitrate
        if self.fd:
            kw["fd"] = True
        kw["receive_own_messages"] = self.receive_own_messages
        return kw

    def effective(self) -> dict[str, object]:
        """The settings as recorded in the MCAP metadata (``bus_settings``): every field, explicit."""
        return {"interface": self.interface, "channel": self.channel, "bitrate": self.bitrate,
                "data_bitrate": self.data_bitrate, "fd": self.fd,
                "receive_own_messages": self.receive_own_messages, "use_rc_files": self.use_rc_files,
                "config_context": self.config_context, "options": dict(self.options), "spec": self.spec()}


BusTarget = str | BusSettings
"""What :func:`bridge.bus.open_bus` takes: a spec string, or the :class:`BusSettings` of a
configuration's ``[bus]`` (pass the settings, not their ``spec()``: ``use_rc_files`` and
``config_context`` live only there)."""
