"""SIGTERM ends `mrhil hil` with spawned processes (any bus but ``virtual:``) the same clean way as the
embedded rig: the running segment ends at the plant's next period (not at its end), the controller's
last command is the fail-safe one, the MCAP is finalized and the summary printed (issue #11).

The plant and the controller processes share a python-can udp_multicast bus, so the run happens inside
a private network namespace (``tests/netns.py``: only ``lo``, multicast routed to it): no packet
leaves loopback.
"""

from __future__ import annotations

import os
import random
import signal
import sys
from pathlib import Path

import pytest

from bridge.mcap_log import LogReader
from tests import netns
from tests.test_signals import Run, _complete, _last_command_is_fail_safe

SENSOR_RATE_HZ = 100.0
BEFORE_S = 60.0


def test_hil_processes_stop_mid_segment_with_the_fail_safe_last(tmp_path: Path) -> None:
    why = netns.unavailable_reason()
    if why is not None:
        if os.environ.get(netns.REQUIRE_NETNS_ENV):
            pytest.fail(f"{netns.REQUIRE_NETNS_ENV} is set but no private network namespace: {why}")
        pytest.skip(f"no private network namespace here ({why})")
    log = tmp_path / "hil.mcap"
    group = f"239.74.{random.randint(1, 250)}.{random.randint(1, 250)}"
    spec = f"udp_multicast:{group},port={random.randint(40000, 60000)}"
    argv = [sys.executable, "-m", "bridge", "hil", "--bus", spec, "--before", str(BEFORE_S),
            "--duration", "60", "--sensor-rate", str(SENSOR_RATE_HZ), "--record", str(log),
            "--rerun", "none", "--no-progress"]
    run = Run(netns.netns_argv(argv), tmp_path)
    part = Path(str(log) + ".part")
    # live: the "before" segment runs in the spawned processes and its states reach the log
    run.wait_for(lambda: run.line("segment before") and part.exists() and part.stat().st_size > 150_000,
                 "the run's log growing", timeout_s=300.0)
    assert run.stop(signal.SIGTERM) == 0, run.text()
    out = "".join(run.out)
    assert "stopped by SIGTERM" in out and "MCAP:" in out, run.text()  # the summary
    assert "segment after" not in run.text(), run.text()  # no further segment was started
    _complete(log)
    _last_command_is_fail_safe(log)
    with LogReader(log) as reader:
        steps = [m.message.step for m in reader.messages(topics=["/plant/state"])]
    assert steps, "no plant state recorded"
    # the segment ended early: far fewer periods than the 60 s "before" segment holds
    assert len(steps) < 0.9 * BEFORE_S * SENSOR_RATE_HZ, (len(steps), run.text())
