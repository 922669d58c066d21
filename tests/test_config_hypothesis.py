"""Property tests of the controller config loader (controller/config.py: config_from_mapping, load_config).

* Arbitrary TOML-like mappings (known and unknown keys; ints, floats with NaN/inf/huge values, bools,
  strings, dates, arrays, nested tables) either build a ControllerConfig or raise ConfigError, and
  the error names a key of the mapping. Any other exception is a loader bug.
* Valid values (drawn well inside the ranges the config documents) round-trip: mapping -> config ->
  ``to_dict()`` -> config, and config -> TOML text -> ``load_config`` -> the same config.
* Out-of-range values (outside the documented range, NaN, infinities, wrong types) are refused with
  a ConfigError naming the key, through the mapping and through a TOML file.

The field set is read from the dataclass, so fields added later are fuzzed too; the ranges below are
the ones documented in controller/config.py.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
import re
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from controller.config import (
    FALLBACK_SOURCES,
    FRACTIONAL_SCHEMES,
    VELOCITY_SOURCES,
    ControllerConfig,
    RtOptions,
    config_from_mapping,
    load_config,
)
from controller.errors import ConfigError

FIELDS = [f.name for f in dataclasses.fields(ControllerConfig)]
RT_FIELDS = [f.name for f in dataclasses.fields(RtOptions)]
SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --------------------------------------------------------------------------- arbitrary TOML-like values
floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                   st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1e300, 1e11, 2.0**63]))
ints = st.one_of(st.integers(), st.integers(-(2**64), 2**64),
                 st.sampled_from([0, 1, -1, 16, 99, 100, 2**20, 2**31, 10**400, -(10**400)]))
scalars = st.one_of(
    floats, ints, ints, st.booleans(), st.text(max_size=12),
    st.sampled_from([*VELOCITY_SOURCES, "gl", "bdf2", "rig.key"]), st.datetimes(), st.dates(), st.times(),
)
toml_values = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=8) | st.sampled_from(RT_FIELDS), inner,
                                            max_size=4)),
    max_leaves=8,
)
keys = st.one_of(st.sampled_from([*FIELDS, "rt", "security"]), st.sampled_from(FIELDS), st.text(max_size=10))
rt_tables = st.dictionaries(st.sampled_from(RT_FIELDS) | st.text(max_size=6), toml_values, max_size=4)
mappings = st.one_of(
    st.dictionaries(keys, toml_values, max_size=6),
    st.builds(lambda d, rt: {**d, "rt": rt}, st.dictionaries(keys, toml_values, max_size=4), rt_tables),
)


def _named(err: ConfigError, data: dict[str, Any]) -> bool:
    """The message holds a key of ``data`` (or ``rt.<key>``, ``security.<key>``) as a word or its repr."""
    text = str(err)
    names = set(data)
    rt = data.get("rt")
    if isinstance(rt, dict):
        names |= {f"rt.{k}" for k in rt}
    sec = data.get("security")
    if isinstance(sec, dict):
        names |= {f"security.{k}" for k in sec}
    return any(repr(n) in text or (n and re.search(rf"(?<!\w){re.escape(n)}(?!\w)", text))
               for n in names)


@SETTINGS
@given(mappings)
def test_arbitrary_mappings_raise_only_a_config_error_naming_a_key(data: dict[str, Any]) -> None:
    try:
        cfg = config_from_mapping(data)
    except ConfigError as err:
        assert _named(err, data), f"ConfigError names no key of {data!r}: {err}"
        return
    assert isinstance(cfg, ControllerConfig)
    assert set(data) <= {*FIELDS, "security"}  # an unknown key is never accepted


# --------------------------------------------------------------------------- valid values (documented ranges)
VALID: dict[str, st.SearchStrategy[Any]] = {
    "K1": st.floats(-100.0, 100.0),
    "K2": st.floats(-100.0, 100.0),
    "corner": st.integers(0, 3),
    "sensor_rate_hz": st.floats(1.0, 10_000.0),
    "timeout_periods": st.floats(1.0, 100.0),
    "rate_limit_a_per_s": st.floats(0.1, 10_000.0),
    "semi_active": st.booleans(),
    "fail_safe_current1_a": st.floats(-1.0, 1.0),
    "fail_safe_current2_a": st.floats(-1.0, 1.0),
    "recover_after": st.integers(1, 100),
    "init_frames": st.integers(1, 100),
    "stroke_m": st.floats(0.01, 2.0),
    "max_step_m": st.floats(0.001, 0.5),
    "max_velocity_mps": st.floats(0.5, 30.0),
    "max_accel_mps2": st.floats(1.0, 1000.0),
    "max_velocity_mismatch_mps": st.floats(0.1, 8.0),
    "resync_frames": st.integers(1, 20),
    "contest_after": st.integers(1, 20),
    "velocity_source": st.sampled_from(VELOCITY_SOURCES),
    "fallback": st.sampled_from(FALLBACK_SOURCES),
    "q": st.floats(0.05, 1.0),
    "estimator_window": st.integers(2, 4096),
    "fractional_scheme": st.sampled_from(FRACTIONAL_SCHEMES),
    "derivative_tau_s": st.floats(0.0, 1.0),
    "status_period_s": st.floats(0.01, 10.0),
    "listen_only": st.booleans(),
    "latency_capacity": st.integers(16, 1 << 18),
    "answer_newest": st.booleans(),
}
VALID_RT: dict[str, st.SearchStrategy[Any]] = {
    "sched_fifo_priority": st.integers(1, 99),
    "cpu_affinity": st.lists(st.integers(0, 63), min_size=1, max_size=4),
    "mlockall": st.booleans(),
    "gc_freeze": st.booleans(),
    "switch_interval_s": st.floats(1e-6, 1.0),
    "cpu_dma_latency_us": st.integers(0, 2_000_000_000),
    "cpu_resume_latency_us": st.integers(0, 2_000_000_000),
}


@st.composite
def valid_mappings(draw: st.DrawFn) -> dict[str, Any]:
    chosen = draw(st.lists(st.sampled_from(sorted(VALID)), unique=True, max_size=len(VALID)))
    data = {k: draw(VALID[k]) for k in chosen}
    degrade = draw(st.integers(1, 10))
    data["degrade_after"] = degrade
    data["fail_safe_after"] = draw(st.integers(degrade, 20))
    rt_keys = draw(st.lists(st.sampled_from(sorted(VALID_RT)), unique=True, max_size=len(VALID_RT)))
    if rt_keys:
        data["rt"] = {k: draw(VALID_RT[k]) for k in rt_keys}
    return data


def _toml_char(c: str) -> str:
    if c in '"\\':
        return "\\" + c
    return f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "inf" if v == math.inf else ("-inf" if v == -math.inf else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + "".join(_toml_char(c) for c in v) + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def to_toml(data: dict[str, Any]) -> str:
    """A TOML document of a flat mapping with an optional ``rt`` table (None values left out)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if k != "rt" and v is not None]
    rt = data.get("rt")
    if rt:
        lines.append("[rt]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in rt.items() if v is not None]
    return "\n".join(lines) + "\n"


@SETTINGS
@given(valid_mappings())
def test_valid_values_round_trip(tmp_path_factory: pytest.TempPathFactory, data: dict[str, Any]) -> None:
    cfg = config_from_mapping(data)
    for k, v in data.items():
        if k == "rt":
            for rk, rv in v.items():
                got = getattr(cfg.rt, rk)
                assert got == (tuple(rv) if isinstance(rv, list) else rv), rk
        else:
            assert getattr(cfg, k) == v, k
    assert config_from_mapping(cfg.to_dict()) == cfg
    path = Path(tmp_path_factory.mktemp("cfg")) / "c.toml"
    path.write_text(to_toml(cfg.to_dict()), encoding="utf-8")
    assert load_config(path) == cfg


# ------------------------------------------------------------------ out of range -> refused, key named
NAN_INF = st.sampled_from([math.nan, math.inf, -math.inf])
WRONG_TYPE = st.one_of(st.text(max_size=4), st.lists(st.integers(), max_size=2), st.dates())
BAD: dict[str, st.SearchStrategy[Any]] = {
    "K1": NAN_INF,
    "K2": NAN_INF,
    "corner": st.integers(4, 2**40) | st.integers(-(2**40), -1) | st.just(1.0),
    "sensor_rate_hz": st.floats(max_value=0.0) | st.just(math.nan),
    "timeout_periods": st.floats(max_value=0.0) | st.just(math.nan),
    "rate_limit_a_per_s": st.floats(max_value=0.0) | st.just(math.nan),
    "semi_active": st.integers(0, 1) | st.just("true"),
    "fail_safe_current1_a": NAN_INF,
    "fail_safe_current2_a": NAN_INF,
    "degrade_after": st.integers(-(2**40), 0) | st.just(2.0),
    "recover_after": st.integers(-(2**40), 0),
    "init_frames": st.integers(-(2**40), 0),
    "stroke_m": st.floats(max_value=0.0) | st.just(math.nan),
    "max_step_m": st.floats(max_value=0.0) | st.just(math.nan),
    "max_velocity_mps": st.floats(max_value=0.0) | st.just(math.nan),
    "max_accel_mps2": st.floats(max_value=0.0) | st.just(math.nan),
    "max_velocity_mismatch_mps": st.floats(max_value=0.0) | st.just(math.nan),
    "resync_frames": st.integers(-(2**40), 0),
    "contest_after": st.integers(-(2**40), 0),
    "velocity_source": st.text(max_size=8).filter(lambda s: s not in VELOCITY_SOURCES),
    "fallback": st.text(max_size=8).filter(lambda s: s not in FALLBACK_SOURCES),
    "q": st.floats(max_value=0.0) | st.floats(min_value=1.0, exclude_min=True) | st.just(math.nan),
    "estimator_window": st.integers(-(2**40), 1) | st.integers((1 << 20) + 1, 2**60),
    "fractional_scheme": st.text(max_size=8).filter(lambda s: s not in FRACTIONAL_SCHEMES),
    "derivative_tau_s": st.floats(max_value=0.0, exclude_max=True) | NAN_INF.filter(lambda v: v != -math.inf),
    "status_period_s": st.floats(max_value=0.0) | st.just(math.nan),
    "listen_only": st.just(0) | st.just("yes"),
    "latency_capacity": st.integers(-(2**40), 15),
    "answer_newest": st.just(1) | st.just("no"),
}
BAD_RT: dict[str, st.SearchStrategy[Any]] = {
    "sched_fifo_priority": st.integers(100, 2**40) | st.integers(-(2**40), 0) | st.just(True),
    "cpu_affinity": st.just([]) | st.lists(st.integers(-(2**40), -1), min_size=1, max_size=3),
    "mlockall": st.just(1) | st.just("on"),
    "gc_freeze": st.just(0),
    "switch_interval_s": st.floats(max_value=1e-6, exclude_max=True)
    | st.floats(min_value=1.0, exclude_min=True),
    "cpu_dma_latency_us": st.integers(-(2**40), -1) | st.integers(2_000_000_001, 2**60),
    "cpu_resume_latency_us": st.integers(-(2**40), -1) | st.integers(2_000_000_001, 2**60) | st.just(True),
}


@SETTINGS
@given(st.data())
def test_out_of_range_values_are_refused_naming_the_key(data: st.DataObject) -> None:
    key = data.draw(st.sampled_from(sorted(BAD)))
    value = data.draw(st.one_of(BAD[key], WRONG_TYPE) if key not in ("velocity_source", "fallback",
                                                                      "fractional_scheme") else BAD[key])
    with pytest.raises(ConfigError) as info:
        config_from_mapping({key: value})
    assert key in str(info.value)


@SETTINGS
@given(st.data())
def test_out_of_range_rt_values_are_refused_naming_the_key(data: st.DataObject) -> None:
    key = data.draw(st.sampled_from(sorted(BAD_RT)))
    value = data.draw(BAD_RT[key])
    with pytest.raises(ConfigError) as info:
        config_from_mapping({"rt": {key: value}})
    assert f"rt.{key}" in str(info.value)


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_fail_safe_after_below_degrade_after_is_refused(data: st.DataObject) -> None:
    degrade = data.draw(st.integers(2, 1000))
    fail_safe = data.draw(st.integers(1, degrade - 1))
    with pytest.raises(ConfigError, match=r"fail_safe_after.*degrade_after"):
        config_from_mapping({"degrade_after": degrade, "fail_safe_after": fail_safe})


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(sorted(BAD)), data=st.data())
def test_out_of_range_in_a_toml_file_names_the_file_and_key(tmp_path: Path, key: str,
                                                            data: st.DataObject) -> None:
    value = data.draw(BAD[key])
    assume(not isinstance(value, dt.date))
    path = tmp_path / "bad.toml"
    path.write_text(to_toml({key: value}), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert key in str(info.value) and "bad.toml" in str(info.value)
