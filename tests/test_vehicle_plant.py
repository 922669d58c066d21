"""The vehicle plant (plant_sim.vehicle + PlantNode with several cores): four independent
quarter-cars, per-corner roads, the rear ones the front road delayed by wheelbase / speed, and the
sensor-fault injector."""

from __future__ import annotations

import dataclasses
import uuid

import numpy as np
import pytest

from bridge.bus import open_bus
from bridge.codec import Decoder, Reject
from bridge.contract import load_contract
from plant_sim.model import Iso8608Road, SineRoad, SuspensionParams
from plant_sim.node import PlantConfig, PlantNode, PlantNodeError
from plant_sim.plant_core import PlantCore
from plant_sim.vehicle import DelayedRoad, SensorFault, corner_plant_configs, rear_delay_s

CONTRACT = load_contract()
PARAMS = SuspensionParams().replace(q1=0.98, q2=0.98, omega=7.78)


def test_delayed_road_is_the_front_road_tau_seconds_later() -> None:
    front = Iso8608Road("C", speed_mps=20.0, seed=4)
    tau = rear_delay_s(2.7, 20.0)
    assert tau == pytest.approx(0.135)
    rear = DelayedRoad(front, tau)
    t = np.linspace(0.5, 3.0, 101)
    for name in ("f", "df", "d2f"):
        assert np.array_equal(getattr(rear, name)(t), getattr(front, name)(t - tau))
    assert "delayed 0.135 s" in rear.describe()


def test_corner_configs_rear_roads_seeds_and_the_unchanged_single_corner() -> None:
    base = PlantConfig(params=PARAMS, seed=10, noise_m=1e-4)
    assert corner_plant_configs(base, (0,)) == (base,)
    cfgs = corner_plant_configs(base, (0, 1, 2, 3), wheelbase_m=3.0, speed_mps=15.0)
    assert [c.corner for c in cfgs] == [0, 1, 2, 3]
    assert [c.seed for c in cfgs] == [10, 11, 12, 13]
    assert cfgs[0].road is None and cfgs[1].road is None  # the paper's sine, analytic in the plant
    for rear in cfgs[2:]:
        assert isinstance(rear.road, DelayedRoad) and rear.road.delay_s == pytest.approx(0.2)
        assert rear.road.road == SineRoad(PARAMS.A0, PARAMS.omega)
    sides = corner_plant_configs(
        base, (0, 1, 2, 3), roads={"left": Iso8608Road("B", seed=1), "right": Iso8608Road("B", seed=2)}
    )
    assert sides[2].road.road == sides[0].road and sides[3].road.road == sides[1].road  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("kw", "text"),
    [
        ({"corners": (0, 0)}, "distinct"),
        ({"corners": (4,)}, "0..3"),
        ({"corners": ()}, "distinct"),
        ({"corners": (0, 2), "wheelbase_m": 0.0}, "wheelbase_m"),
        ({"corners": (0, 2), "speed_mps": float("nan")}, "speed_mps"),
        ({"corners": (0, 2), "roads": {"middle": None}}, "left"),
    ],
)
def test_bad_vehicle_settings_are_named(kw: dict[str, object], text: str) -> None:
    with pytest.raises(PlantNodeError, match=text):
        corner_plant_configs(PlantConfig(params=PARAMS), **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("args", "text"),
    [((5, 0.0, 1.0), "0..3"), ((1, 2.0, 1.0), "start_s < stop_s"), ((1, 0.0, 1.0, "garbled"), "bad_crc")],
)
def test_bad_sensor_faults_are_named(args: tuple[object, ...], text: str) -> None:
    with pytest.raises(PlantNodeError, match=text):
        SensorFault(*args)  # type: ignore[arg-type]


def test_corners_are_independent_quarter_cars_and_the_rear_sees_the_delayed_road() -> None:
    """Open loop (no command): each core is the single-corner plant of its config; the rear ones feel
    the road ``tau`` later, so they differ from the front ones exactly as a delayed input does."""
    base = PlantConfig(params=PARAMS)
    cores = [PlantCore(c, CONTRACT) for c in corner_plant_configs(base, (0, 1, 2, 3))]
    alone = PlantCore(base, CONTRACT)
    ys = np.zeros((4, 300))
    ref = np.zeros(300)
    road = np.zeros((4, 300))
    for k in range(300):
        for i, core in enumerate(cores):
            core.sensor_message()
            core.advance()
            ys[i, k] = core.y
            road[i, k] = core.plant.road_m
        alone.sensor_message()
        alone.advance()
        ref[k] = alone.y
    assert np.array_equal(ys[0], ref) and np.array_equal(ys[1], ref)  # FL, FR: the single corner
    assert np.array_equal(ys[2], ys[3]) and not np.array_equal(ys[2], ys[0])
    t = np.arange(1, 301) * base.period_s
    tau = rear_delay_s(2.7, 20.0)
    assert np.allclose(road[2], PARAMS.A0 * np.sin(PARAMS.omega * (t - tau)), atol=1e-12)
    assert np.allclose(road[0], PARAMS.A0 * np.sin(PARAMS.omega * t), atol=1e-12)


def test_node_injects_bad_crcs_and_silence_only_in_the_window() -> None:
    spec = f"virtual:veh-{uuid.uuid4().hex[:8]}"
    base = PlantConfig(params=PARAMS, lockstep_wait_s=0.01, lockstep_max_missing=10_000, status_every=1000)
    cores = [PlantCore(c, CONTRACT) for c in corner_plant_configs(base, (0, 1, 2, 3))]
    faults = (SensorFault(1, 0.1, 0.2, "bad_crc"), SensorFault(3, 0.05, 0.15, "silent"))
    node_bus = open_bus(spec, contract=CONTRACT, kinds=("DAMPER_CMD",))
    mon = open_bus(spec, contract=CONTRACT)
    node = PlantNode(base, CONTRACT, node_bus, mode="lockstep", cores=cores, faults=faults)
    try:
        node.run(periods=30)  # 0.3 s; nobody answers: every expected command is missing
        dec = Decoder(CONTRACT)
        per: dict[int, list[Reject]] = {c: [] for c in range(4)}
        ids = {CONTRACT.frame_id("SENSOR", c): c for c in range(4)}
        while (msg := mon.recv(0.05)) is not None:
            if msg.arbitration_id in ids:
                per[ids[msg.arbitration_id]].append(dec.decode(msg)[0])
    finally:
        node_bus.shutdown()
        mon.shutdown()
    assert per[0] == per[2] == [Reject.OK] * 30
    assert per[1][:10] == [Reject.OK] * 10 and set(per[1][10:20]) == {Reject.BAD_CRC} and len(per[1]) == 30
    assert len(per[3]) == 20  # 10 periods withheld
    m = node.metrics.corners
    assert (m["FR"]["faulted_sensor_frames"], m["RR"]["faulted_sensor_frames"]) == (10, 10)
    # a corrupted or withheld frame is not waited for: those periods count no missing command there
    assert m["FR"]["missing_commands"] == 20 and m["RR"]["missing_commands"] == 20
    assert m["FL"]["missing_commands"] == 30
    assert dataclasses.asdict(faults[0])["kind"] == "bad_crc"
