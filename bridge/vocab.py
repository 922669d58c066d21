"""The CAN vocabulary of the mrhil contract: node states, fault bits, damper modes, event kinds.

``bridge`` owns these names; every other package imports them from here. They mirror
``bridge/mrhil.dbc`` and :func:`check_vocabulary` proves it when a contract loads
(:func:`bridge.contract.load_contract` calls it), so a DBC that renames or renumbers an entry is a
:class:`bridge.errors.ContractError` at start-up instead of a silent disagreement on the wire:

==========================  ==============================================================
enum                        DBC source
==========================  ==============================================================
:class:`NodeState`          value table ``NodeState`` and the ``State`` signal of the
                            CTRL_STATUS / PLANT_STATUS messages (raw values must match)
:class:`Fault`              the comment on the ``Faults`` signal ("Fault bits: 0 NAME, ...")
:class:`DamperMode`         value table ``DamperMode`` and the ``Mode`` signal of DAMPER_CMD
                            (names must match; the codec maps them to the DBC's raw values)
:class:`ControllerEventKind`  not on the bus: the typed controller events recorded to MCAP
                            (``mrhil.proto`` ``ControllerEvent.Kind`` mirrors it)
==========================  ==============================================================
"""

from __future__ import annotations

import enum
import re
from collections.abc import Collection, Iterator, Mapping
from typing import TYPE_CHECKING

from bridge.errors import ContractError

if TYPE_CHECKING:  # importing this module stays light: no cantools at run time
    import cantools.database

__all__ = ["ControllerEventKind", "DamperMode", "Fault", "NodeState", "check_vocabulary"]


class NodeState(enum.IntEnum):
    """Node state carried by CTRL_STATUS.State / PLANT_STATUS.State (DBC value table ``NodeState``)."""

    INIT = 0
    READY = 1
    ACTIVE = 2
    DEGRADED = 3
    FAIL_SAFE = 4
    STOPPED = 5


class Fault(enum.IntFlag):
    """Fault bits of CTRL_STATUS.Faults / PLANT_STATUS.Faults (the DBC comment on ``Faults``)."""

    SENSOR_TIMEOUT = 1 << 0
    E2E_ERROR = 1 << 1
    RANGE_ERROR = 1 << 2
    LOOP_OVERRUN = 1 << 3
    BUS_ERROR = 1 << 4
    BUS_OFF = 1 << 5
    NOT_FINITE = 1 << 6
    WATCHDOG = 1 << 7
    DIVERGED = 1 << 8
    CONTESTED = 1 << 9
    """Two senders on one frame id (interleaved counter sequences): the receiver goes fail-safe."""


class DamperMode(enum.IntEnum):
    """Damper driver mode (DBC value table ``DamperMode``). The wire values come from the DBC's
    ``DAMPER_CMD.Mode`` value table, matched by name; the integers here equal ``bridge/mrhil.dbc``."""

    PASSIVE = 0
    """Fail-safe: currents ignored, passive damping."""
    ACTIVE = 1
    LISTEN_ONLY = 2
    TEST = 3


class ControllerEventKind(enum.IntEnum):
    """Kind of a typed controller event recorded to MCAP (``mrhil.proto`` ``ControllerEvent.Kind``)."""

    NOTE = 0
    """Free text for a human; nothing reads it back."""
    SUPERSEDED = 1
    """A computed command was not sent because a newer sensor frame superseded it (answer_newest)."""
    STOPPED = 2
    """The loop stopped and sent the fail-safe command (PASSIVE) echoing ``counter``: not an output
    of the law (``controller.loop.ControlLoop(fail_safe_on_stop=True)``); replay skips it."""


_FAULT_ENTRY = re.compile(r"\b(\d+)\s+([A-Z][A-Z0-9_]*)\b")
_STATUS_KINDS = ("CTRL_STATUS", "PLANT_STATUS")


def _kind_of(msg: cantools.database.can.Message) -> str | None:
    attrs = msg.dbc.attributes if msg.dbc is not None else {}
    attr = attrs.get("MessageKind")
    return None if attr is None else str(attr.value)


def _check_names(
    where: str, choices: Mapping[int, object], enum_cls: type[enum.IntEnum], *, by_value: bool
) -> None:
    """``choices`` (raw -> name) must hold every member of ``enum_cls``, nothing else, and (when
    ``by_value``) each at the member's integer value."""
    table = {str(getattr(name, "name", name)): int(raw) for raw, name in choices.items()}
    for member in enum_cls:
        if member.name not in table:
            raise ContractError(f"{where}: lacks {enum_cls.__name__}.{member.name} (DBC has {sorted(table)})")
        if by_value and table[member.name] != int(member):
            raise ContractError(
                f"{where}: {member.name} is {table[member.name]} in the DBC but "
                f"{enum_cls.__name__}.{member.name} = {int(member)} in bridge.vocab"
            )
    for name in table:
        if name not in enum_cls.__members__:
            raise ContractError(f"{where}: entry {name!r} is not a {enum_cls.__name__} of bridge.vocab")


def _check_fault_comment(where: str, comment: str | None) -> None:
    """The ``Faults`` comment must list each :class:`Fault` at its bit number, and no other name."""
    listed = {name: int(bit) for bit, name in _FAULT_ENTRY.findall(comment or "")}
    for member in Fault:
        bit = int(member).bit_length() - 1
        if member.name not in listed:
            raise ContractError(f"{where}: the Faults comment lacks fault bit {bit} {member.name}")
        if listed[member.name] != bit:
            raise ContractError(
                f"{where}: the Faults comment puts {member.name} at bit {listed[member.name]}, "
                f"bridge.vocab at bit {bit}"
            )
    for name in listed:
        if name not in Fault.__members__:
            raise ContractError(f"{where}: the Faults comment names {name!r}, not a Fault of bridge.vocab")


def _signals(
    db: cantools.database.can.Database, kinds: Collection[str], name: str
) -> Iterator[tuple[str, cantools.database.can.Signal]]:
    for msg in db.messages:
        if _kind_of(msg) in kinds:
            for sig in msg.signals:
                if sig.name == name:
                    yield f"signal {msg.name}.{name}", sig


def check_vocabulary(db: cantools.database.can.Database) -> None:
    """Check :class:`NodeState`, :class:`DamperMode` and :class:`Fault` against the DBC ``db``.

    Checks the value tables ``NodeState`` and ``DamperMode`` where the DBC defines them, the value
    table of every ``State`` signal (CTRL_STATUS, PLANT_STATUS) and ``Mode`` signal (DAMPER_CMD),
    and the comment of every ``Faults`` signal. NodeState and Fault must match by name and value;
    DamperMode by name (the codec maps names to the DBC's raw values).

    Raises :class:`bridge.errors.ContractError` naming the table or signal and the entry at fault.
    """
    tables = db.dbc.value_tables if db.dbc is not None else {}
    if "NodeState" in tables:
        _check_names("value table NodeState", tables["NodeState"], NodeState, by_value=True)
    if "DamperMode" in tables:
        _check_names("value table DamperMode", tables["DamperMode"], DamperMode, by_value=False)
    for where, sig in _signals(db, _STATUS_KINDS, "State"):
        _check_names(where, sig.choices or {}, NodeState, by_value=True)
    for where, sig in _signals(db, ("DAMPER_CMD",), "Mode"):
        _check_names(where, sig.choices or {}, DamperMode, by_value=False)
    for where, sig in _signals(db, _STATUS_KINDS, "Faults"):
        _check_fault_comment(where, sig.comment)
