"""Contract configuration from a TOML file: DBC path, CAN FD framing and CAN id overrides.

The ``[contract]`` table of a TOML file (other tables are left to their owners)::

    [contract]
    dbc = "vehicle.dbc"        # optional; relative paths are relative to the TOML file
    fd = false                 # optional; CAN FD framing of the same 8-byte layouts

    [contract.ids]             # optional CAN id overrides (11-bit)
    SENSOR = 0x120             # a kind: corners 0..3 move to 0x120 + corner
    DAMPER_CMD_RR = 0x3A0      # a message name: just that message

A file without a ``[contract]`` table gives the defaults. Every error is a
:class:`bridge.errors.ConfigError` that names the file, the key and the offending value.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 needs the tomli backport
    import tomli as tomllib

from bridge.contract import Contract, load_contract
from bridge.errors import ConfigError, ContractError

__all__ = [
    "ContractConfig",
    "contract_config_from_mapping",
    "load_contract_config",
    "load_contract_from_toml",
]

_KEYS = ("dbc", "fd", "ids")


@dataclass(frozen=True)
class ContractConfig:
    """Explicit contract configuration; ``load()`` builds the :class:`Contract`."""

    dbc_path: Path | None = None
    fd: bool = False
    id_overrides: Mapping[str, int] = field(default_factory=lambda: MappingProxyType({}))
    source: str = "<defaults>"

    def load(self) -> Contract:
        """Load the contract; raises :class:`ConfigError` naming ``source`` if it is invalid."""
        try:
            return load_contract(dbc_path=self.dbc_path, id_overrides=dict(self.id_overrides), fd=self.fd)
        except ConfigError:
            raise
        except ContractError as err:
            raise ConfigError(f"{self.source}: [contract]: {err}") from err


def contract_config_from_mapping(
    table: Mapping[str, Any], source: str = "<mapping>", base_dir: Path | None = None
) -> ContractConfig:
    """Validate an already-parsed ``[contract]`` table (for callers embedding it in their own TOML).

    Raises :class:`ConfigError` naming ``source``, the key and the value.
    """
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}: [contract] must be a table, got {table!r}")
    for key in table:
        if key not in _KEYS:
            raise ConfigError(f"{source}: [contract] unknown key {key!r}; expected one of {', '.join(_KEYS)}")
    dbc_path: Path | None = None
    if "dbc" in table:
        dbc = table["dbc"]
        if not isinstance(dbc, str) or not dbc:
            raise ConfigError(f"{source}: [contract] dbc = {dbc!r}: must be a non-empty path string")
        dbc_path = Path(dbc)
        if not dbc_path.is_absolute() and base_dir is not None:
            dbc_path = base_dir / dbc_path
    fd = table.get("fd", False)
    if not isinstance(fd, bool):
        raise ConfigError(f"{source}: [contract] fd = {fd!r}: must be true or false")
    ids = table.get("ids", {})
    if not isinstance(ids, Mapping):
        raise ConfigError(f"{source}: [contract] ids = {ids!r}: must be a table of NAME = id")
    overrides: dict[str, int] = {}
    for name, value in ids.items():
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: [contract.ids] {name} = {value!r}: must be an integer CAN id")
        if not 0 <= value <= 0x7FF:
            raise ConfigError(f"{source}: [contract.ids] {name} = {value:#x}: outside the 11-bit range")
        overrides[str(name)] = value
    return ContractConfig(dbc_path=dbc_path, fd=fd, id_overrides=MappingProxyType(overrides), source=source)


def load_contract_config(path: str | Path) -> ContractConfig:
    """Read the ``[contract]`` table of the TOML file ``path``; raises :class:`ConfigError`."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            doc = tomllib.load(fh)
    except OSError as err:
        raise ConfigError(f"cannot read config file {str(path)!r}: {err.strerror or err}") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: invalid TOML: {err}") from err
    if "contract" not in doc:
        return ContractConfig(source=str(path))
    return contract_config_from_mapping(doc["contract"], source=str(path), base_dir=path.parent)


def load_contract_from_toml(path: str | Path) -> Contract:
    """:func:`load_contract_config` then :meth:`ContractConfig.load`."""
    return load_contract_config(path).load()
