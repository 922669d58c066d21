"""ControllerConfig: validation, TOML loading with named errors, overrides, CLI."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from controller.config import ControllerConfig, RtOptions, config_from_mapping, load_config
from controller.errors import ConfigError


def test_defaults_and_derived() -> None:
    c = ControllerConfig(sensor_rate_hz=1000.0)
    assert c.period_s == pytest.approx(1e-3) and c.period_ns == 1_000_000
    assert c.rate_limit_a_per_s == math.inf and c.rt == RtOptions()


@pytest.mark.parametrize(("key", "value", "match"), [
    ("q", 1.5, "q must be in"),
    ("sensor_rate_hz", 0.0, "sensor_rate_hz"),
    ("velocity_source", "psychic", "velocity_source"),
    ("fail_safe_after", 0, "fail_safe_after"),
    ("K1", math.nan, "K1"),
    ("K2", "3", "K2 must be a number"),
    ("semi_active", 1, "semi_active"),
    ("corner", 7, "corner"),
    ("max_velocity_mps", -1.0, "max_velocity_mps"),
    ("max_accel_mps2", math.nan, "max_accel_mps2"),
    ("max_velocity_mismatch_mps", 0.0, "max_velocity_mismatch_mps"),
    ("resync_frames", 0, "resync_frames"),
    ("contest_after", 2.0, "contest_after"),
])
def test_bad_values_named(key: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        ControllerConfig().replace(**{key: value})


def test_toml_roundtrip_and_errors(tmp_path: Path) -> None:
    good = tmp_path / "c.toml"
    good.write_text('K1 = 1.5\nK2 = 2\nvelocity_source = "fractional"\nq = 0.98\nrate_limit_a_per_s = inf\n'
                    '[rt]\ncpu_affinity = [0]\ngc_freeze = true\n')
    c = load_config(good)
    assert (c.K1, c.K2, c.velocity_source, c.q) == (1.5, 2.0, "fractional", 0.98)
    assert c.rt.cpu_affinity == (0,) and c.rt.gc_freeze
    assert config_from_mapping(c.to_dict()) == c

    bad = tmp_path / "bad.toml"
    bad.write_text("K3 = 1\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*unknown key 'K3'"):
        load_config(bad)
    bad.write_text("[rt]\nsched_fifo_priority = 500\n")
    with pytest.raises(ConfigError, match=r"sched_fifo_priority.*500"):
        load_config(bad)
    bad.write_text("[rt]\nturbo = true\n")
    with pytest.raises(ConfigError, match=r"rt\.turbo"):
        load_config(bad)
    bad.write_text("K1 = = 2\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")


def test_cli_overrides_win_over_file(tmp_path: Path) -> None:
    import argparse

    from controller.cli.control import add_config_args, config_from_args

    f = tmp_path / "c.toml"
    f.write_text("K1 = 1.0\nK2 = 1.0\n")
    p = argparse.ArgumentParser()
    add_config_args(p)
    cfg, changes = config_from_args(p.parse_args(["--config", str(f), "--K2", "4", "--semi-active"]))
    assert (cfg.K1, cfg.K2, cfg.semi_active) == (1.0, 4.0, True)
    assert changes == {"K2": 4.0, "semi_active": True}


def test_mrhil_control_usage_errors(tmp_path: Path) -> None:
    from bridge.cli import main

    f = tmp_path / "c.toml"
    f.write_text("bogus = 1\n")
    assert main(["control", "--bus", "virtual:cfgtest", "--config", str(f)]) == 2
    assert main(["control", "--bus", "virtual:cfgtest", "--duration", "-1"]) == 2


def test_control_cpu_latency_flag_reaches_the_rt_options() -> None:
    import argparse

    from bridge.cli import UsageError
    from controller.cli.control import config_from_args

    cfg, _ = config_from_args(argparse.Namespace(config=None, cpu_latency_us=0, sched_fifo=50))
    assert cfg.rt.cpu_dma_latency_us == 0 and cfg.rt.sched_fifo_priority == 50
    with pytest.raises(UsageError, match="cpu_dma_latency_us"):
        config_from_args(argparse.Namespace(config=None, cpu_latency_us=-5))


def test_plausibility_keys_load_from_toml(tmp_path: Path) -> None:
    """The receiver-side plausibility keys (docs/safety.md) are plain config keys with defaults."""
    d = ControllerConfig()
    assert d.max_velocity_mps > 0 and d.max_accel_mps2 > 0 and d.resync_frames >= 2 and d.contest_after >= 2
    p = tmp_path / "c.toml"
    p.write_text("max_velocity_mps = 5.0\nmax_accel_mps2 = 50.0\nresync_frames = 4\ncontest_after = 2\n"
                 "max_velocity_mismatch_mps = 0.5\n")
    c = load_config(p)
    assert (c.max_velocity_mps, c.max_accel_mps2, c.resync_frames, c.contest_after,
            c.max_velocity_mismatch_mps) == (5.0, 50.0, 4, 2, 0.5)
