"""Suspension model: parameter validation, the packed rhs, roads (derivative consistency), CSV road errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from plant_sim.model import (
    BumpRoad,
    ChirpRoad,
    CsvRoad,
    Iso8608Road,
    ParameterError,
    Road,
    RoadError,
    SineRoad,
    SuspensionParams,
    parse_road,
)
from plant_sim.model import suspension as S
from plant_sim.model.roads import ISO8608_GD_N0_M3


def test_defaults_are_the_papers() -> None:
    p = SuspensionParams()
    assert (p.m, p.k1, p.k2, p.c1, p.c2, p.A0, p.omega) == (240, 16000, -30000, 250, -25, 0.05, 8.0)
    assert (p.K1, p.K2, p.q1, p.q2) == (0, 0, 1, 1)
    assert p.A == pytest.approx(16000 / 240) and p.D == pytest.approx(-25 / 240)


@pytest.mark.parametrize(
    "changes,needle",
    [
        ({"m": 0.0}, "m=0.0"),
        ({"m": -240.0}, "m=-240.0"),
        ({"q1": 0.0}, "q1=0.0"),
        ({"q2": 1.0001}, "q2=1.0001"),
        ({"k1": math.inf}, "k1=inf"),
        ({"c2": math.nan}, "c2=nan"),
        ({"omega": "fast"}, "omega='fast'"),
        ({"K3": 1.0}, "K3"),
    ],
)
def test_invalid_parameters_are_named(changes: dict, needle: str) -> None:
    with pytest.raises(ParameterError) as info:
        SuspensionParams().replace(**changes)
    assert needle in str(info.value)


def test_replace_validates_and_keeps_frozen() -> None:
    p = SuspensionParams().replace(q1=0.98, q2=0.9)
    assert (p.q1, p.q2) == (0.98, 0.9)
    with pytest.raises(AttributeError):
        p.m = 1.0  # type: ignore[misc]
    assert SuspensionParams(m=240) == SuspensionParams()


def test_rhs_is_eq12_with_feedback_slots() -> None:
    p = SuspensionParams(K1=0.3, K2=1.5)
    packed = S.pack_params(p, None, 0.01, 10)
    u = np.array([0.2, -0.4])
    du = np.empty(2)
    t = 0.37
    S.suspension_rhs(t, u, du, packed)
    y, z = u
    road = p.A0 * p.omega**2 * math.sin(p.omega * t)
    assert du[0] == pytest.approx(z - p.K1 * y, rel=1e-15)
    expected = road - p.A * y - p.B * y**3 - p.C * z - p.D * z**3 - p.K2 * z
    assert du[1] == pytest.approx(expected, rel=1e-14)
    packed[S.P_U1], packed[S.P_U2] = 0.05, -2.0
    S.suspension_rhs(t, u, du, packed)
    assert du[0] == pytest.approx(z - p.K1 * y - 0.05, rel=1e-14)
    assert du[1] == pytest.approx(expected + 2.0, rel=1e-14)


def test_table_mode_reads_the_ring_at_grid_nodes() -> None:
    road = BumpRoad(height_m=0.1, length_m=1.0, speed_mps=5.0, start_s=0.05)
    h, n = 0.01, 40
    packed = S.pack_params(SuspensionParams(), road, h, n)
    assert packed[S.P_ROAD_MODE] == S.ROAD_TABLE and packed[S.P_TABLE_LEN] == n + 1
    du = np.empty(2)
    zero = np.zeros(2)
    for j in (0, 7, 13, 40):
        S.suspension_rhs(j * h, zero, du, packed)
        assert du[1] == pytest.approx(-road.d2f(j * h), rel=1e-14, abs=1e-12)
    ring = S.pack_params(SuspensionParams(), road, h, n, table_len=4)
    ring[S.P_TABLE + (9 % 4)] = 3.25  # an online plant writes f''(t_9) into slot 9 mod L
    S.suspension_rhs(9 * h, zero, du, ring)
    assert du[1] == -3.25
    sine = S.pack_params(SuspensionParams(), SineRoad(0.02, 3.0), h, n)
    assert sine[S.P_ROAD_MODE] == S.ROAD_SINE and sine[S.P_SINE_OMEGA] == 3.0


def _tmp_csv(tmp_path: Path, text: str) -> str:
    path = tmp_path / "road.csv"
    path.write_text(text)
    return str(path)


def _roads(tmp_path: Path) -> list[Road]:
    t = np.linspace(0.0, 4.0, 41)
    rows = "\n".join(f"{a:.6f},{0.03 * math.sin(2.0 * a) + 0.01 * a:.9f}" for a in t)
    return [
        SineRoad(0.05, 8.0),
        Iso8608Road("D", speed_mps=15.0, seed=3, length_m=100.0),
        BumpRoad(0.08, 0.6, speed_mps=4.0, start_s=0.5),
        ChirpRoad(0.04, 0.5, 4.0, 2.0),
        CsvRoad(_tmp_csv(tmp_path, "time_s,displacement_m\n" + rows + "\n")),
    ]


def test_roads_derivatives_are_consistent_by_finite_differences(tmp_path: Path) -> None:
    eps = 1e-5
    # avoid the few points where a road is only C1 (bump ends, chirp end, CSV ends)
    t = np.linspace(0.013, 3.89, 997)
    for road in _roads(tmp_path):
        assert isinstance(road, Road)
        f, df, d2f = road.f(t), road.df(t), road.d2f(t)
        assert f.shape == df.shape == d2f.shape == t.shape
        fd1 = (road.f(t + eps) - road.f(t - eps)) / (2 * eps)
        fd2 = (road.df(t + eps) - road.df(t - eps)) / (2 * eps)
        scale1 = np.max(np.abs(df)) + 1e-12
        scale2 = np.max(np.abs(d2f)) + 1e-12
        assert np.max(np.abs(fd1 - df)) < 1e-6 * scale1, road.describe()
        assert np.max(np.abs(fd2 - d2f)) < 1e-5 * scale2, road.describe()
        assert float(np.asarray(road.f(0.5))) == pytest.approx(float(road.f(np.array([0.5]))[0]))


def test_bump_is_c1_and_zero_outside() -> None:
    b = BumpRoad(0.1, 0.5, speed_mps=5.0, start_s=1.0)
    end = 1.0 + 0.5 / 5.0
    for edge in (1.0, end):
        lo, hi = edge - 1e-9, edge + 1e-9
        assert abs(b.f(lo) - b.f(hi)) < 1e-9 and abs(b.df(lo) - b.df(hi)) < 1e-6
    assert b.f(0.5) == 0.0 and b.f(end + 0.1) == 0.0
    assert b.f(1.05) == pytest.approx(0.1)


def test_iso8608_variance_matches_the_psd() -> None:
    road = Iso8608Road("C", speed_mps=20.0, seed=1, length_m=200.0, n_min=0.05, n_max=2.0)
    t = np.linspace(0.0, 200.0 / 20.0, 20001)[:-1]  # exactly one period of the profile
    n = np.linspace(0.05, 2.0, 200001)
    integral = np.trapezoid(ISO8608_GD_N0_M3["C"] * (n / 0.1) ** -2.0, n)
    nk = np.arange(10, 401) / 200.0  # the harmonics k/length in [n_min, n_max]
    riemann = np.sum(ISO8608_GD_N0_M3["C"] * (nk / 0.1) ** -2.0 / 200.0)
    assert road.n_harmonics == nk.size
    assert np.var(road.f(t)) == pytest.approx(riemann, rel=1e-6)  # sum of a_k^2 / 2 over one period
    assert np.var(road.f(t)) == pytest.approx(integral, rel=0.1)  # ... the PSD integral it discretises
    other = Iso8608Road("C", speed_mps=20.0, seed=2, length_m=200.0)
    assert not np.allclose(other.f(t[:100]), Iso8608Road("C", seed=1).f(t[:100]))
    assert np.array_equal(Iso8608Road("E", seed=5).f(t[:50]), Iso8608Road("E", seed=5).f(t[:50]))


def test_csv_road_interpolates_and_holds_outside(tmp_path: Path) -> None:
    road = CsvRoad(_tmp_csv(tmp_path, "0,0\n1,1\n2,0\n3,1\n"))
    np.testing.assert_allclose(road.f(np.array([0.0, 1.0, 2.0, 3.0])), [0, 1, 0, 1], atol=1e-15)
    assert road.f(-1.0) == 0.0 and road.f(5.0) == 1.0 and road.df(5.0) == 0.0
    assert road.d2f(0.0) == pytest.approx(0.0, abs=1e-12)  # natural spline


@pytest.mark.parametrize(
    "text,needle",
    [
        ("time,displacement\n0,0\n1,abc\n", "row 3, column 2 ('displacement'): 'abc' is not a number"),
        ("0,0\n1\n", "row 2: expected at least 2 columns"),
        ("0,0\n1,0.1\n1,0.2\n", "row 3: time 1.0 is not greater"),
        ("0,0\n", "at least 2 data rows"),
        ("0,0\nnan,1\n", "row 2, column 1"),
        ("", "no rows"),
    ],
)
def test_csv_road_errors_name_the_row_and_column(tmp_path: Path, text: str, needle: str) -> None:
    with pytest.raises(RoadError) as info:
        CsvRoad(_tmp_csv(tmp_path, text))
    assert needle in str(info.value)


def test_csv_road_missing_file(tmp_path: Path) -> None:
    with pytest.raises(RoadError, match="cannot read"):
        CsvRoad(str(tmp_path / "nope.csv"))


def test_road_grammar(tmp_path: Path) -> None:
    assert parse_road("sine") is None
    assert parse_road("sine:0.02,7.78") == SineRoad(0.02, 7.78)
    iso = parse_road("iso8608:b,speed=12.5,seed=7,length=80")
    assert isinstance(iso, Iso8608Road) and (iso.road_class, iso.speed_mps, iso.seed) == ("B", 12.5, 7)
    assert parse_road("bump:0.1,0.5,speed=3,start=2") == BumpRoad(0.1, 0.5, 3.0, 2.0)
    assert parse_road("chirp:0.05,0.5,3,30") == ChirpRoad(0.05, 0.5, 3.0, 30.0)
    assert isinstance(parse_road("csv:" + _tmp_csv(tmp_path, "0,0\n1,1\n")), CsvRoad)
    for bad, needle in [
        ("gravel", "road kind 'gravel'"),
        ("iso8608:Z", "road_class='Z'"),
        ("bump:0.1", "bump:HEIGHT,LENGTH"),
        ("bump:0.1,x", "LENGTH='x'"),
        ("iso8608:C,sped=3", "unknown option(s) sped"),
        ("bump:0.1,-1", "length_m=-1.0"),
    ]:
        with pytest.raises(RoadError) as info:
            parse_road(bad)
        assert needle in str(info.value), bad
