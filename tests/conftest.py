"""Shared pytest fixtures and the vcan lane switch.

Tests marked ``vcan`` need a real SocketCAN ``vcan0``. They are skipped where it is
absent, unless ``MRHIL_REQUIRE_VCAN=1`` is set (CI's VM lane), which turns that
absence into a failure so the lane can never pass vacuously.
"""

from __future__ import annotations

import os

import pytest

from bridge.vcan.launcher import vcan_exists

REQUIRE_VCAN_ENV = "MRHIL_REQUIRE_VCAN"
VCAN_CHANNEL_ENV = "MRHIL_VCAN_CHANNEL"


def vcan_channel() -> str:
    return os.environ.get(VCAN_CHANNEL_ENV, "vcan0")


def vcan_available(channel: str | None = None) -> tuple[bool, str]:
    """Return (available, reason) for a SocketCAN raw socket bound to ``channel``."""
    return vcan_exists(channel or vcan_channel())


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not any(item.get_closest_marker("vcan") for item in items):
        return
    ok, reason = vcan_available()
    if ok or os.environ.get(REQUIRE_VCAN_ENV, "") == "1":
        return  # required-but-missing fails in pytest_runtest_setup
    for item in items:
        if item.get_closest_marker("vcan"):
            item.add_marker(pytest.mark.skip(reason=f"vcan0 not available: {reason}"))


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("vcan") is None or os.environ.get(REQUIRE_VCAN_ENV, "") != "1":
        return
    ok, reason = vcan_available()
    if not ok:
        pytest.fail(f"{REQUIRE_VCAN_ENV}=1 but vcan0 is not available: {reason}", pytrace=False)
