"""The control law against an independent reference written from its docstring (mutation run, issue #14).

``controller.law``'s docstring defines, per sample (y, z) and previous currents::

    u1 = K1 * y,  u2 = K2 * z;  semi-active: u_i := 0 where u_i * z < 0
    I_raw = u / g;  I_sat = clip(I_raw, lo, hi);  I = clip(I_sat, I_prev - dI, I_prev + dI)

and one clip flag per cause and channel. The reference below recomputes that for a few thousand
seeded random samples (gains are powers of two, so ``u / g`` is exact and the comparison can be exact)
and for the boundaries themselves (a value exactly on a limit is not clipped). Each flag constant
must be its own bit, so that a reader of ``clip_flags`` can tell the causes apart.
"""

from __future__ import annotations

import math
import random

import pytest

from controller import law as L
from controller.errors import ConfigError
from controller.law import Law, LawOutput, LawParams

FLAGS = {("semi", 1): "CLIP_SEMI_ACTIVE_1", ("semi", 2): "CLIP_SEMI_ACTIVE_2",
         ("sat", 1): "CLIP_SATURATED_1", ("sat", 2): "CLIP_SATURATED_2",
         ("rate", 1): "CLIP_RATE_1", ("rate", 2): "CLIP_RATE_2"}


def reference(p: LawParams, y: float, z: float, prev: tuple[float, float]) -> dict[str, object]:
    """The docstring's law, channel by channel; ``causes``: the set of (cause, channel) that clipped."""
    causes: set[tuple[str, int]] = set()
    out: dict[str, object] = {}
    for ch, k, v, g, lo, hi in ((1, p.K1, y, p.gain1, p.min1_a, p.max1_a),
                                (2, p.K2, z, p.gain2, p.min2_a, p.max2_a)):
        u = k * v
        if p.semi_active and u * z < 0.0:
            u = 0.0
            causes.add(("semi", ch))
        raw = u / g
        sat = min(max(raw, lo), hi)
        if sat != raw:
            causes.add(("sat", ch))
        lo_r, hi_r = prev[ch - 1] - p.max_step_a, prev[ch - 1] + p.max_step_a
        cur = min(max(sat, lo_r), hi_r)
        if cur != sat:
            causes.add(("rate", ch))
        out[f"u{ch}"], out[f"current{ch}_raw_a"], out[f"current{ch}_a"] = u, raw, cur
    out["causes"] = causes
    return out


def _params(rng: random.Random) -> LawParams:
    lo1, lo2 = rng.choice([0.0, -1.0, 0.25]), rng.choice([0.0, -2.0])
    return LawParams(K1=rng.uniform(-5, 5), K2=rng.uniform(-5, 5), gain1=rng.choice([0.5, 2.0, -4.0]),
                     gain2=rng.choice([0.25, 1.0, -2.0]), min1_a=lo1, max1_a=lo1 + rng.choice([0.5, 2.0]),
                     min2_a=lo2, max2_a=lo2 + rng.choice([1.0, 3.0]),
                     max_step_a=rng.choice([0.05, 0.5, math.inf]), semi_active=rng.random() < 0.5)


def test_flag_constants_are_six_distinct_bits() -> None:
    values = [getattr(L, name) for name in FLAGS.values()]
    assert all(v > 0 and v & (v - 1) == 0 for v in values), values  # each a single bit
    assert len(set(values)) == 6


def test_law_matches_the_reference_on_random_samples() -> None:
    rng = random.Random(14)
    for _ in range(40):
        p = _params(rng)
        law = Law(p)
        for _ in range(100):
            y, z = rng.uniform(-0.2, 0.2), rng.uniform(-2.0, 2.0)
            prev = (rng.uniform(-2, 3), rng.uniform(-2, 3))
            want = reference(p, y, z, prev)
            got = law.compute(y, z, *prev)
            for key in ("u1", "u2", "current1_raw_a", "current2_raw_a", "current1_a", "current2_a"):
                assert getattr(got, key) == want[key], (key, p, y, z, prev)
            flags = {c for c, name in FLAGS.items() if got.clip_flags & getattr(L, name)}
            assert flags == want["causes"], (p, y, z, prev, got.clip_flags)
            assert got.clip_flags & ~sum(getattr(L, n) for n in FLAGS.values()) == 0


def _exact(semi: bool = False, step: float = 0.5) -> Law:
    return Law(LawParams(K1=1.0, K2=1.0, gain1=1.0, gain2=1.0, min1_a=0.0, max1_a=2.0, min2_a=0.0,
                         max2_a=2.0, max_step_a=step, semi_active=semi))


@pytest.mark.parametrize("value", [0.0, 2.0])
def test_a_value_on_the_current_limit_is_not_flagged_saturated(value: float) -> None:
    out = _exact(step=math.inf).compute(value, value, value, value)
    assert (out.current1_a, out.current2_a) == (value, value) and out.clip_flags == 0


@pytest.mark.parametrize("prev", [0.5, 1.5])
def test_a_step_exactly_the_rate_limit_is_not_flagged(prev: float) -> None:
    out = _exact(step=0.5).compute(1.0, 1.0, prev, prev)  # |1.0 - prev| == step
    assert (out.current1_a, out.current2_a) == (1.0, 1.0) and out.clip_flags == 0
    beyond = _exact(step=0.5).compute(1.25 if prev < 1 else 0.75, 1.25 if prev < 1 else 0.75, prev, prev)
    assert beyond.clip_flags == L.CLIP_RATE_1 | L.CLIP_RATE_2


def test_semi_active_boundary_zero_product_is_kept() -> None:
    out = _exact(semi=True, step=math.inf).compute(0.5, 0.0, 0.0, 0.0)  # u1 * z == 0: not negative
    assert out.u1 == 0.5 and out.clip_flags == 0


def test_a_fresh_output_reads_as_zero() -> None:
    out = LawOutput()
    fields = ("u1", "u2", "current1_raw_a", "current2_raw_a", "current1_a", "current2_a", "clip_flags")
    assert [getattr(out, f) for f in fields] == [0] * len(fields)


@pytest.mark.parametrize(("field", "value", "match"), [
    ("gain1", 0.0, "gain1"), ("gain2", math.inf, "gain2"), ("max1_a", -1.0, "ordered"),
    ("max2_a", -1.0, "ordered"), ("max_step_a", 0.0, "rate limit step"), ("max_step_a", -0.1, "-0.1"),
])
def test_bad_params_raise_naming_them(field: str, value: float, match: str) -> None:
    base = {"K1": 1.0, "K2": 1.0, "gain1": 1.0, "gain2": 1.0, "min1_a": 0.0, "max1_a": 1.0, "min2_a": 0.0,
            "max2_a": 1.0, "max_step_a": 1.0, "semi_active": False}
    with pytest.raises(ConfigError, match=match):
        LawParams(**{**base, field: value})  # type: ignore[arg-type]


def test_feedback_of_is_the_actuator_gain_times_the_current() -> None:
    law = Law(LawParams(K1=1.0, K2=1.0, gain1=3.0, gain2=-5.0, min1_a=0.0, max1_a=1.0, min2_a=0.0,
                        max2_a=1.0, max_step_a=1.0, semi_active=False))
    assert law.feedback_of(0.5, 0.25) == (1.5, -1.25)
