"""The control law: feedback terms, current mapping from the contract, saturation, rate limit, semi-active."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.contract import load_contract
from controller.errors import ConfigError
from controller.law import (
    CLIP_RATE_1,
    CLIP_RATE_2,
    CLIP_SATURATED_1,
    CLIP_SATURATED_2,
    CLIP_SEMI_ACTIVE_1,
    CLIP_SEMI_ACTIVE_2,
    Law,
    LawParams,
)

CONTRACT = load_contract()
G1, G2 = CONTRACT.actuator_gain(1), CONTRACT.actuator_gain(2)
LO1, HI1 = CONTRACT.current_range(1)
LO2, HI2 = CONTRACT.current_range(2)


def make(K1: float = 0.0, K2: float = 0.0, rate: float = math.inf, period: float = 0.01,
         semi: bool = False) -> Law:
    return Law(LawParams.from_contract(CONTRACT, K1, K2, rate, period, semi))


def test_currents_are_feedback_over_actuator_gain() -> None:
    law = make(K1=0.7, K2=1.3)
    y, z = 0.01, -0.2
    out = law.compute(y, z, 0.0, 0.0)
    assert out.u1 == pytest.approx(0.7 * y)
    assert out.u2 == pytest.approx(1.3 * z)
    assert out.current1_a == pytest.approx(0.7 * y / G1)
    assert out.current2_a == pytest.approx(1.3 * z / G2)
    assert out.clip_flags == 0
    # the actuator maps the current back to the same feedback term
    u1, u2 = law.feedback_of(out.current1_a, out.current2_a)
    assert u1 == pytest.approx(out.u1) and u2 == pytest.approx(out.u2)


def test_saturation_to_contract_range() -> None:
    law = make(K1=1e4, K2=1e4)
    out = law.compute(1.0, 1.0, 0.0, 0.0)
    assert out.current1_a == HI1 and out.current2_a == HI2
    assert out.current1_raw_a > HI1
    assert out.clip_flags & CLIP_SATURATED_1 and out.clip_flags & CLIP_SATURATED_2
    out = law.compute(-1.0, -1.0, 0.0, 0.0)
    assert out.current1_a == LO1 and out.current2_a == LO2


def test_rate_limit_per_sample() -> None:
    rate, period = 50.0, 0.01  # 0.5 A per sample
    law = make(K1=1e3, K2=1e3, rate=rate, period=period)
    prev1 = prev2 = 0.0
    for _ in range(3):
        out = law.compute(0.5, 0.5, prev1, prev2)
        assert out.current1_a - prev1 == pytest.approx(rate * period)
        assert out.clip_flags & CLIP_RATE_1 and out.clip_flags & CLIP_RATE_2
        prev1, prev2 = out.current1_a, out.current2_a
    assert prev1 == pytest.approx(3 * rate * period)


def test_semi_active_clips_energy_injecting_channels() -> None:
    law = make(K1=2.0, K2=-3.0, semi=True)
    out = law.compute(0.1, 0.5, 0.0, 0.0)  # u1*z > 0 ok, u2*z < 0 injects
    assert out.u1 == pytest.approx(0.2) and out.u2 == 0.0
    assert out.clip_flags == CLIP_SEMI_ACTIVE_2
    out = law.compute(-0.1, 0.5, 0.0, 0.0)  # u1*z < 0 now
    assert out.u1 == 0.0 and out.clip_flags & CLIP_SEMI_ACTIVE_1
    off = make(K1=2.0, K2=-3.0, semi=False).compute(-0.1, 0.5, 0.0, 0.0)
    assert off.u1 != 0.0 and off.u2 != 0.0 and off.clip_flags == 0


finite = st.floats(-10.0, 10.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(K1=finite, K2=finite, y=st.floats(-2.0, 2.0), z=st.floats(-20.0, 20.0),
       p1=st.floats(LO1, HI1), p2=st.floats(LO2, HI2), rate=st.floats(0.1, 1e4), semi=st.booleans())
def test_output_always_in_range_and_rate_bounded(K1: float, K2: float, y: float, z: float, p1: float,
                                                 p2: float, rate: float, semi: bool) -> None:
    period = 0.001
    out = make(K1, K2, rate, period, semi).compute(y, z, p1, p2)
    step = rate * period
    for cur, prev, lo, hi in ((out.current1_a, p1, LO1, HI1), (out.current2_a, p2, LO2, HI2)):
        assert abs(cur - prev) <= step * (1 + 1e-12) + 1e-15
        # either within range, or moving towards it at the rate limit
        assert lo - 1e-12 <= cur <= hi + 1e-12 or abs(cur - prev) >= step * (1 - 1e-9)
    if semi:
        assert out.u1 * z >= 0.0 and out.u2 * z >= 0.0
    if out.clip_flags & CLIP_SATURATED_2 == 0 and out.clip_flags & CLIP_RATE_2 == 0:
        assert out.current2_a == pytest.approx(out.u2 / G2)


def test_bad_law_params_named() -> None:
    with pytest.raises(ConfigError, match="gain1"):
        LawParams(K1=1, K2=1, gain1=0.0, gain2=1.0, min1_a=0, max1_a=1, min2_a=0, max2_a=1,
                  max_step_a=1.0, semi_active=False)
    with pytest.raises(ConfigError, match="rate limit"):
        make(rate=-1.0)
    assert CLIP_SATURATED_2 and CLIP_RATE_2  # the flag bits are distinct
    assert len({CLIP_RATE_1, CLIP_RATE_2, CLIP_SATURATED_1, CLIP_SATURATED_2, CLIP_SEMI_ACTIVE_1,
                CLIP_SEMI_ACTIVE_2}) == 6
