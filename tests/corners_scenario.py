"""The four-corner HIL scenario shared by tests/test_corners.py (virtual bus) and
tests/test_hil_corners_vcan.py (vcan0 in the VM): FL, FR, RL, RR in lockstep at the chaos-control
case (q = 0.98, omega = 7.78, K2 = 2), the front-right sensor failing mid-run (bad CRCs), and the
checks of issue #12: that corner goes to fail-safe, the other three stay ACTIVE and period-1, and
their deadlines hold."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bridge.mcap_log import LogReader
from controller.config import ControllerConfig
from plant_sim.model import SuspensionParams
from plant_sim.node import PlantConfig
from plant_sim.vehicle import SensorFault
from rig.config import HilConfig

FAILED = 1  # FR
FAULT = SensorFault(FAILED, 8.0, 10.0, "bad_crc")
CORNERS = (0, 1, 2, 3)
NAMES = {0: "FL", 1: "FR", 2: "RL", 3: "RR"}
HEALTHY = tuple(c for c in CORNERS if c != FAILED)


def corner_config(
    record: Path,
    bus: str,
    *,
    duration_s: float = 40.0,
    faults: tuple[SensorFault, ...] = (FAULT,),
    before_s: float = 0.0,
    seed: int = 0,
    noise_m: float = 0.0,
    processes: bool | None = None,
) -> HilConfig:
    """The four-corner lockstep run (``duration_s`` simulated seconds, 10 s transient)."""
    params = SuspensionParams().replace(q1=0.98, q2=0.98, omega=7.78)
    plant = PlantConfig(
        params=params, h=0.001, sensor_divisor=10, publish_velocity=True, noise_m=noise_m, seed=seed
    )
    return HilConfig(
        plant=plant,
        controller=ControllerConfig(K1=0.0, K2=2.0),
        bus=bus,
        mode="lockstep",
        before_s=before_s,
        duration_s=duration_s,
        transient_s=10.0,
        record=str(record),
        rerun="none",
        corners=CORNERS,
        faults=faults,
        processes=processes,
    )


def controller_states(mcap: Path) -> dict[int, list[tuple[int, str]]]:
    """``{corner: [(sim_time_ns, state name), ...]}`` of the recorded controller states."""
    out: dict[int, list[tuple[int, str]]] = {c: [] for c in CORNERS}
    with LogReader(mcap) as reader:
        for m in reader.messages(topics=["/controller/state"]):
            out.setdefault(int(m.message.corner), []).append((int(m.log_time_ns), str(m.message.state)))
    return out


def latencies(mcap: Path) -> dict[int, list[tuple[float, int]]]:
    """``{corner: [(simulated s, sensor-rx -> command-tx latency ns), ...]}`` of the latency samples
    the controller recorded with its states (``latency_ns`` -1: not a sample)."""
    out: dict[int, list[tuple[float, int]]] = {c: [] for c in CORNERS}
    with LogReader(mcap) as reader:
        for m in reader.messages(topics=["/controller/state"]):
            msg = m.message
            if msg.latency_ns >= 0 and msg.HasField("sim_time_ns"):
                out.setdefault(int(msg.corner), []).append((msg.sim_time_ns / 1e9, int(msg.latency_ns)))
    return out


def check_misses_not_attributable(mcap: Path, period_ns: int) -> dict[str, float]:
    """The healthy corners' deadline misses (latency above one period) are not caused by the failing
    one: no more miss *episodes* while it fails (its fault window and the 2 s of recovery after it)
    than the rest of the run predicts. An episode is a stretch of periods in which some healthy
    corner was late, consecutive late periods (< 50 ms apart) merged: a host stall of a loaded VM
    makes every corner late for a few periods at once, so single late commands are not independent,
    episodes are (Poisson). Attributable misses would add episodes, or lateness that lasts, while it
    fails: allowed are ``expected + 3 sqrt(expected) + 1``. Returns the rates and episode counts."""
    lo, hi = FAULT.start_s, FAULT.stop_s + 2.0
    late: list[float] = []
    n_in = n_out = 0
    t_first, t_last = float("inf"), 0.0
    for c in HEALTHY:
        for t, lat in latencies(mcap)[c]:
            t_first, t_last = min(t_first, t), max(t_last, t)
            if lo <= t < hi:
                n_in += 1
            else:
                n_out += 1
            if lat > period_ns:
                late.append(t)
    assert n_in >= 3 * (hi - lo) * 90 and n_out >= 3 * 20 * 90, (n_in, n_out)
    episodes: list[float] = []
    for t in sorted(late):
        if not episodes or t - episodes[-1] >= 0.05:
            episodes.append(t)
        else:
            episodes[-1] = t  # the episode goes on; keep its last late period
    ep_in = sum(1 for t in episodes if lo <= t < hi)
    ep_out = len(episodes) - ep_in
    late_in = sum(1 for t in late if lo <= t < hi)
    late_out = len(late) - late_in
    span_out = (t_last - t_first) - (hi - lo)
    expected = ep_out / span_out * (hi - lo)  # episodes
    size = late_out / ep_out if ep_out else 1.0  # late commands per episode
    expected_late = late_out / span_out * (hi - lo)
    out = {"miss_rate_while_failing": late_in / n_in, "miss_rate_otherwise": late_out / n_out,
           "episodes_while_failing": ep_in, "episodes_expected": expected, "late_while_failing": late_in,
           "late_expected": expected_late}
    assert ep_in <= expected + 3.0 * expected**0.5 + 1.0, f"more late episodes while FR fails: {out}"
    # and no lateness that lasts (episodes of the usual size): compound Poisson, sigma ~ size sqrt(n)
    allowed = expected_late + 3.0 * size * (expected + 1.0) ** 0.5 + size
    assert late_in <= allowed, f"late while FR fails: {out}"
    return out


def status_states(mcap: Path, contract: Any) -> dict[int, set[int]]:
    """``{corner: {node states}}`` of the CTRL_STATUS heartbeats recorded (the bus tap's decode)."""
    out: dict[int, set[int]] = {c: set() for c in CORNERS}
    with LogReader(mcap) as reader:
        for m in reader.messages(topics=["/decoded/status"]):
            if m.message.kind == "CTRL_STATUS":
                out.setdefault(int(m.message.corner), set()).add(int(m.message.state))
    return out


def check_failed_corner_scenario(summary: dict[str, Any], mcap: Path, contract: Any) -> None:
    """The must-show of issue #12 on a finished run of :func:`corner_config`."""
    from bridge.vocab import NodeState

    corners = summary["corners"]
    assert set(corners) == {"FL", "FR", "RL", "RR"}
    failed = corners[NAMES[FAILED]]
    # the failed corner went to its own fail-safe (time in FAIL_SAFE, a FAIL_SAFE state recorded and
    # heartbeated on the bus) and its plant saw the corrupted frames and the fail-safe current
    assert failed["time_in_state_s"]["FAIL_SAFE"] > 0.0, failed
    assert failed["bad_events"].get("BAD_CRC", 0) >= 150, failed["bad_events"]
    assert failed["plant"]["faulted_sensor_frames"] == 200
    assert failed["plant"]["fail_safe_periods"] > 0
    states = controller_states(mcap)
    assert "FAIL_SAFE" in {s for _, s in states[FAILED]}
    heartbeats = status_states(mcap, contract)
    assert int(NodeState.FAIL_SAFE) in heartbeats[FAILED], heartbeats[FAILED]
    for c in HEALTHY:
        e = corners[NAMES[c]]
        # never left ACTIVE after INIT: one transition, no time degraded or in fail-safe
        assert e["final_state"] == "ACTIVE", e
        assert e["transitions"] == 1, e
        assert e["time_in_state_s"]["FAIL_SAFE"] == 0.0 and e["time_in_state_s"]["DEGRADED"] == 0.0, e
        assert set(s for _, s in states[c][1:]) == {"ACTIVE"}, set(s for _, s in states[c])
        assert int(NodeState.FAIL_SAFE) not in heartbeats[c]
        assert e["after"] == "period-1", e["segments"][-1]["classification"]
        # deadlines held: every command in lockstep arrived (plant); the controller's own
        # sensor-rx -> command-tx deadline misses are checked below against the failing window
        assert e["plant"]["missing_commands"] == 0 and e["plant"]["deadline_misses"] == 0, e["plant"]
        assert e["plant"]["commands_ok"] == round(summary["sim_time_s"] * summary["sensor_rate_hz"])
        assert e["latency"]["samples"] >= 3900
    check_misses_not_attributable(mcap, round(1e9 / summary["sensor_rate_hz"]))
