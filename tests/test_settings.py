"""The configuration schema and loader (bridge.settings): one test per error class, the unsafe
switch, the corner resolution, the DBC-derived sensor rate and the legacy flat controller file.

Each error must name the key, the value and the allowed range; the loader raises SettingsError
(exit code 2) before anything is opened.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from bridge.contract import load_contract
from bridge.settings import CORNER_NAMES, Override, SettingsError, load_settings, schema, validate
from controller.config import ControllerConfig, config_from_settings, load_config, vehicle_document
from plant_sim.node_config import PlantConfig, plant_config_from_settings

DBC_RATE_HZ = 1000.0 / load_contract().message("SENSOR", 0).cycle_time_ms


def _err(doc: dict, **kw: object) -> SettingsError:
    with pytest.raises(SettingsError) as info:
        validate(doc, **kw)  # type: ignore[arg-type]
    assert info.value.exit_code == 2
    return info.value


def test_every_section_is_in_the_schema() -> None:
    names = [s.name for s in schema()]
    for table in ("bus", "contract", "corners", "controller", "rt", "plant", "plant.model", "plant.actuator",
                  "plant.gate", "record", "security", "arming"):
        assert table in names
    # every ControllerConfig field but the ones other tables own is a [controller] key
    ctl = {f.key for f in next(s for s in schema() if s.name == "controller").fields}
    import dataclasses

    owned_elsewhere = {"corner", "sensor_rate_hz", "rt", "key_file"}
    assert {f.name for f in dataclasses.fields(ControllerConfig)} - owned_elsewhere == ctl


def test_defaults_are_the_dataclasses_and_the_dbc_rate() -> None:
    s = validate({})
    cfg = config_from_settings(s)
    assert cfg.sensor_rate_hz == DBC_RATE_HZ
    assert cfg.replace(sensor_rate_hz=ControllerConfig().sensor_rate_hz) == ControllerConfig()
    plant = plant_config_from_settings(s)
    assert plant.sensor_rate_hz == pytest.approx(DBC_RATE_HZ)
    assert plant.h == PlantConfig().h and plant.actuator == PlantConfig().actuator
    assert s.bus.interface == "virtual" and not s.bus.use_rc_files and not s.bus.receive_own_messages


@pytest.mark.parametrize(("doc", "key", "value"), [
    ({"controller": {"K2": "two"}}, "controller.K2", "'two'"),
    ({"controller": {"fail_safe_after": 2.5}}, "controller.fail_safe_after", "2.5"),
    ({"controller": {"listen_only": 1}}, "controller.listen_only", "1"),
    ({"bus": {"bitrate": "fast"}}, "bus.bitrate", "'fast'"),
    ({"corners": {"active": "FL"}}, "corners.active", "'FL'"),
])
def test_type_errors_name_key_value_and_range(doc: dict, key: str, value: str) -> None:
    err = _err(doc)
    assert key in str(err) and value in str(err) and "allowed" in str(err)
    assert err.key == key


@pytest.mark.parametrize(("doc", "key", "allowed"), [
    ({"controller": {"K2": 1e300}}, "controller.K2", "[-10000, 10000] 1/s"),
    ({"controller": {"latency_capacity": 100_000_000_000}}, "controller.latency_capacity", "16..16777216"),
    ({"contract": {"sensor_rate_hz": 1e-300}}, "contract.sensor_rate_hz", "[0.1, 20000] Hz"),
    ({"plant": {"h": 0.0}}, "plant.h", "(0, 0.1] s"),
    ({"plant": {"model": {"q1": 1.5}}}, "plant.model.q1", "(0, 1]"),
    ({"rt": {"sched_fifo_priority": 500}}, "rt.sched_fifo_priority", "1..99"),
    ({"arming": {"ramp_s": 1e9}}, "arming.ramp_s", "[0, 60] s"),
    ({"contract": {"ids": {"SENSOR": 0x900}}}, "contract.ids.SENSOR", "0..2047"),
])
def test_range_errors_name_key_value_and_range(doc: dict, key: str, allowed: str) -> None:
    err = _err(doc)
    assert key in str(err) and "out of range" in str(err) and allowed in str(err)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_nan_and_inf_are_errors_where_they_mean_nothing(value: float) -> None:
    err = _err({"controller": {"K1": value}})
    assert "controller.K1" in str(err) and ("NaN" in str(err) or "infinite" in str(err))


def test_huge_integers_are_absurd_not_a_crash() -> None:
    err = _err({"controller": {"K1": 10**400}})
    assert "controller.K1" in str(err) and "absurd" in str(err)


@pytest.mark.parametrize(("doc", "key"), [
    ({"controler": {}}, "controler"),
    ({"controller": {"K3": 1.0}}, "controller.K3"),
    ({"plant": {"model": {"K1": 1.0}}}, "plant.model.K1"),  # the gains belong to the controller
    ({"bus": {"bitrat": 500000}}, "bus.bitrat"),
    ({"controller": {"sensor_rate_hz": 100.0}}, "controller.sensor_rate_hz"),  # [contract] owns it
])
def test_unknown_keys_are_errors_listing_the_known(doc: dict, key: str) -> None:
    err = _err(doc)
    assert "unknown" in str(err) and key in str(err) and "known" in str(err)


def test_unknown_bus_option_is_an_error_naming_it() -> None:
    err = _err({"bus": {"interface": "virtual", "options": {"frobnicate": 3}}})
    assert "frobnicate" in str(err) and "virtual" in str(err) and "rx_queue_size" in str(err)
    ok = validate({"bus": {"interface": "virtual", "options": {"rx_queue_size": 64}}})
    assert ok.bus.kwargs()["rx_queue_size"] == 64


def test_missing_file_and_bad_toml_with_line_number(tmp_path: Path) -> None:
    with pytest.raises(SettingsError, match=r"cannot read configuration .*missing\.toml"):
        load_settings(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nK1 = 0.0\nK2 = = 2\n")
    with pytest.raises(SettingsError, match=r"bad\.toml.*not valid TOML.*line 3"):
        load_settings(bad)


def test_errors_from_a_file_name_the_file(tmp_path: Path) -> None:
    f = tmp_path / "car.toml"
    f.write_text("[controller]\nK2 = 1e300\n")
    with pytest.raises(SettingsError, match=r"car\.toml: controller\.K2 = 1e\+300"):
        load_settings(f)


@pytest.mark.parametrize(("key", "value"), [
    ("timeout_periods", math.inf), ("fail_safe_after", 1_000_000_000), ("stroke_m", math.inf),
    ("max_step_m", math.inf), ("max_velocity_mps", math.inf), ("max_accel_mps2", math.inf),
    ("max_velocity_mismatch_mps", math.inf), ("contest_after", 1_000_000_000),
])
def test_safety_off_needs_allow_unsafe_and_warns(key: str, value: float) -> None:
    err = _err({"controller": {key: value}})
    assert f"controller.{key}" in str(err) and "allow_unsafe" in str(err)
    s = validate({"allow_unsafe": True, "controller": {key: value}})
    assert len(s.warnings) == 1 and f"controller.{key}" in s.warnings[0]
    assert config_from_settings(s).to_dict()[key] == value
    assert validate({"controller": {key: value}}, allow_unsafe=True).warnings  # --allow-unsafe


def test_overrides_are_validated_and_name_the_flag() -> None:
    err = _err({}, overrides={"controller.K2": Override(1e300, "--K2")})
    assert "--K2 (controller.K2) = 1e+300" in str(err)
    s = validate({"controller": {"K2": 1.0}}, overrides={"controller.K2": Override(3.0, "--K2")})
    assert config_from_settings(s).K2 == 3.0


def test_corners_resolve_against_controller_and_the_command_line_wins() -> None:
    doc = {"corners": {"active": ["FL", "RR"], "RR": {"K2": 5.0, "fail_safe_current2_a": 0.5}},
           "controller": {"K1": 0.25, "K2": 2.0}}
    s = validate(doc)
    fl, rr = s.corners
    assert (fl.name, fl.index, fl.K1, fl.K2) == ("FL", 0, 0.25, 2.0)
    assert (rr.name, rr.index, rr.K1, rr.K2, rr.fail_safe_current2_a) == ("RR", 3, 0.25, 5.0, 0.5)
    assert config_from_settings(s, "RR").corner == CORNER_NAMES.index("RR")
    assert config_from_settings(s, "RR").K2 == 5.0
    cli = validate(doc, overrides={"controller.K2": Override(7.0, "--K2")})
    assert [c.K2 for c in cli.corners] == [7.0, 7.0]
    err = _err({"corners": {"active": ["FL"], "RL": {"K2": 1.0}}})
    assert "corners.RL" in str(err)


def test_sensor_rate_from_the_contract_or_the_file() -> None:
    assert validate({}).sensor_rate_hz == DBC_RATE_HZ
    assert validate({"contract": {"sensor_rate_hz": 100.0}}).sensor_rate_hz == 100.0
    err = _err({"plant": {"h": 0.003}})  # 1/h = 333 Hz is not an integer multiple of the DBC's rate
    assert "plant.h = 0.003" in str(err) and "contract.sensor_rate_hz" in str(err) and "divide" in str(err)
    ok = validate({"plant": {"h": 0.001}, "contract": {"sensor_rate_hz": 100.0}})
    assert plant_config_from_settings(ok).sensor_divisor == 10


def test_paths_are_relative_to_the_file(tmp_path: Path) -> None:
    f = tmp_path / "sub" / "car.toml"
    f.parent.mkdir()
    f.write_text('[security]\nkey_file = "car.key"\n[record]\npath = "logs/run.mcap"\n')
    s = load_settings(f)
    assert s.key_file == str(f.parent / "car.key")
    assert s.record.path == str(f.parent / "logs" / "run.mcap")


def test_contract_overrides_are_part_of_validity() -> None:
    s = validate({"contract": {"ids": {"NOT_A_KIND": 0x100}}})
    with pytest.raises(SettingsError, match="NOT_A_KIND"):
        s.contract()
    moved = validate({"contract": {"ids": {"SENSOR": 0x300}}}).contract()
    assert moved.frame_id("SENSOR", 1) == 0x301


def test_legacy_flat_controller_file_still_loads(tmp_path: Path) -> None:
    flat = {"K2": 2.0, "corner": 2, "sensor_rate_hz": 100.0, "rt": {"mlockall": True}}
    s = validate(vehicle_document(dict(flat)))
    cfg = config_from_settings(s)
    assert (cfg.K2, cfg.corner, cfg.sensor_rate_hz, cfg.rt.mlockall) == (2.0, 2, 100.0, True)
    f = tmp_path / "vehicle.toml"
    f.write_text("[controller]\nK2 = 1.5\n[contract]\nsensor_rate_hz = 200.0\n")
    assert load_config(f).K2 == 1.5 and load_config(f).sensor_rate_hz == 200.0  # doctor's loader too
