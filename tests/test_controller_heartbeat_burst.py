"""The CTRL_STATUS heartbeat never goes out between a period's frames with four corners.

Its four sends (one per corner) between FL's command and RR's would add to FR's, RL's and RR's
latency once every ``status_period_s``: at 1 kHz and the default 0.1 s, one period in a hundred,
exactly the 99th percentile. A sender thread plays the plant: every period the four corners' SENSOR
frames back to back. A listener on the bus sees the order of everything the loop sends: each
heartbeat must follow the last corner's command (the loop idle between bursts), and none may be
late (about one every ``status_period_s``).
"""

from __future__ import annotations

import threading
import time
import uuid

from bridge.bus import open_bus
from bridge.codec import Encoder
from bridge.contract import load_contract
from controller.config import ControllerConfig
from controller.loop import ControlLoop

CONTRACT = load_contract()
RATE_HZ = 50.0  # a 20 ms period: the burst window (half a period) is far above any scheduling delay
STATUS_S = 0.05
PERIODS = 60


def test_heartbeat_waits_for_the_end_of_a_burst() -> None:
    ch = f"virtual:hb-{uuid.uuid4().hex[:8]}"
    ctl_bus = open_bus(ch, contract=CONTRACT, kinds=("SENSOR",))
    sen_bus = open_bus(ch, contract=CONTRACT, kinds=())
    listener = open_bus(ch, contract=CONTRACT)  # every kind: python-can's recv(0) gives up at the
    # first frame its software filters drop, and the SENSOR frames come first
    corners = (0, 1, 2, 3)
    base = ControllerConfig(K1=0.0, K2=2.0, sensor_rate_hz=RATE_HZ, status_period_s=STATUS_S)
    loop = ControlLoop([base.replace(corner=c) for c in corners], CONTRACT, ctl_bus)
    loop.warm_up()
    encs = [Encoder(CONTRACT, corner=c) for c in corners]
    stop = threading.Event()
    th = threading.Thread(target=loop.run, kwargs={"stop_event": stop}, daemon=True)
    try:
        th.start()
        time.sleep(0.05)
        t0 = time.monotonic()
        for k in range(PERIODS):
            for enc in encs:
                sen_bus.send(enc.sensor(k, 0.001 * (k % 7), 0.0))
            delay = t0 + (k + 1) / RATE_HZ - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        stop.set()
        th.join(10.0)
        assert not th.is_alive()
        seq: list[tuple[str, int]] = []  # (kind, corner) in bus order
        while (msg := listener.recv(0.0)) is not None:
            spec = CONTRACT.by_frame_id[msg.arbitration_id]
            if spec.kind in ("DAMPER_CMD", "CTRL_STATUS"):
                seq.append((spec.kind, spec.corner))
    finally:
        stop.set()
        ctl_bus.shutdown()
        sen_bus.shutdown()
        listener.shutdown()
    commands = [c for k, c in seq if k == "DAMPER_CMD"]
    assert len(commands) >= 4 * PERIODS, f"only {len(commands)} commands for {PERIODS} periods"
    before: list[tuple[str, int] | None] = []  # what the loop sent last before each heartbeat group
    last_cmd: tuple[str, int] | None = None
    prev_kind = None
    for kind, corner in seq:
        if kind == "CTRL_STATUS" and prev_kind != "CTRL_STATUS":
            before.append(last_cmd)
        if kind == "DAMPER_CMD":
            last_cmd = (kind, corner)
        prev_kind = kind
    span_s = PERIODS / RATE_HZ
    assert len(before) >= 0.8 * span_s / STATUS_S, f"{len(before)} heartbeats in {span_s:.1f} s"
    mid_burst = [b for b in before if b is not None and b[1] != corners[-1]]
    assert not mid_burst, (f"{len(mid_burst)} of {len(before)} heartbeats went out between a period's "
                           f"frames (after the command of corner {mid_burst[0][1]})")
