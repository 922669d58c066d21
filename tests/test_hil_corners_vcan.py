"""Four corners over a real SocketCAN vcan0 (the VM lane): plant and controller in separate processes,
lockstep, the front-right sensor failing mid-run (bad CRCs): that corner goes to fail-safe, the other
three stay ACTIVE and period-1, and their deadlines hold (tests/corners_scenario.py; the same
scenario runs on the virtual bus in tests/test_corners.py).

Marked ``vcan`` (skipped where vcan0 is absent, failed under MRHIL_REQUIRE_VCAN=1); ``MRHIL_HIL_BUS``
points it at another inter-process bus, as in tests/test_hil_vcan.py.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from corners_scenario import check_failed_corner_scenario, corner_config
from test_hil_vcan import bus_spec

from bridge.contract import load_contract
from rig.run import run_hil

pytestmark = pytest.mark.vcan


def test_four_corners_over_vcan_one_sensor_fails_the_others_hold(tmp_path: Path) -> None:
    mcap = tmp_path / "corners-vcan.mcap"
    cfg = corner_config(mcap, bus_spec(), processes=True)
    assert cfg.use_processes
    summary = run_hil(cfg)
    assert summary["topology"] == "processes"
    check_failed_corner_scenario(summary, mcap, load_contract())
