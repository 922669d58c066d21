"""``mrhil doctor`` in the host lane: the virtual bus, a missing interface, ip's JSON of a real CAN
controller, the real-time probes, the CLI's exit codes and JSON, and that doctor sends nothing."""

from __future__ import annotations

import json
import os
import subprocess
import threading
import uuid
from pathlib import Path

import can
import pytest
from doctor_traffic import SecureSensorSource, SensorSource

import bridge.doctor as doctor
from bridge.bus import open_bus
from bridge.cli import main
from bridge.contract import load_contract
from bridge.doctor import (
    DoctorOptions,
    SensorStats,
    Verdict,
    check_bitrate,
    check_can_state,
    check_cpu_idle_latency,
    check_error_counters,
    check_interface,
    check_mlockall,
    check_restart,
    check_sched_fifo,
    check_sensor_mac,
    parse_corners,
    run_doctor,
)
from bridge.linkwatch import LinkMonitor, parse_ip_link, read_link

CONTRACT = load_contract()
DBC_RATE_HZ = 1000.0 / CONTRACT.message("SENSOR", 0).cycle_time_ms


def _channel() -> str:
    return f"virtual:doctor-{uuid.uuid4().hex[:8]}"


def _strict(text: str) -> dict:
    def no_constants(name: str) -> None:
        raise ValueError(f"non-strict JSON constant {name}")

    return json.loads(text, parse_constant=no_constants)


class SendSpy:
    """Wraps ``bridge.doctor.open_bus``: every bus doctor opens records any ``send`` call."""

    def __init__(self) -> None:
        self.calls: list[can.Message] = []
        self.opened = 0

    def __call__(self, *args: object, **kw: object) -> can.BusABC:
        bus = open_bus(*args, **kw)  # type: ignore[arg-type]
        self.opened += 1

        def send(msg: can.Message, timeout: float | None = None) -> None:
            self.calls.append(msg)

        bus.send = send  # type: ignore[method-assign]
        return bus


# ---- virtual bus ---------------------------------------------------------------------------------

def test_no_traffic_fails_the_rate_and_sends_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = _channel()
    spy = SendSpy()
    monkeypatch.setattr(doctor, "open_bus", spy)
    with open_bus(spec) as listener:  # a second node on the bus: it must see nothing from doctor
        report = run_doctor(DoctorOptions(bus=spec, listen_s=0.3))
        assert listener.recv(timeout=0.2) is None
    assert spy.opened == 1 and spy.calls == []
    assert report.get("permissions").verdict is Verdict.PASS
    rate = report.get("sensor-FL-rate")
    assert rate.verdict is Verdict.FAIL and rate.data["frames"] == 0
    assert report.get("sensor-FL-e2e").verdict is Verdict.SKIP
    assert report.get("interface").verdict is Verdict.SKIP
    assert report.exit_code == 1


def test_good_traffic_passes() -> None:
    spec = _channel()
    with SensorSource(spec, CONTRACT, DBC_RATE_HZ) as src:
        report = run_doctor(DoctorOptions(bus=spec, listen_s=1.0))
    assert src.sent > 0
    rate = report.get("sensor-FL-rate")
    assert rate.verdict is Verdict.PASS, rate
    assert abs(rate.data["rate_hz"] - DBC_RATE_HZ) <= 0.1 * DBC_RATE_HZ
    assert report.get("sensor-FL-e2e").verdict is Verdict.PASS
    assert report.get("sensor-FL-counters").verdict is Verdict.PASS
    assert report.get("sensor-FL-mac").value == "n/a (SecOC off)"
    assert report.get("bus-errors").verdict is Verdict.PASS
    assert all(c.verdict is not Verdict.FAIL for c in report.checks), [c for c in report.checks
                                                                      if c.verdict is Verdict.FAIL]
    assert report.exit_code == 0


def test_bad_crc_fails_e2e() -> None:
    spec = _channel()
    with SensorSource(spec, CONTRACT, DBC_RATE_HZ, corrupt_crc=True):
        report = run_doctor(DoctorOptions(bus=spec, listen_s=0.5))
    e2e = report.get("sensor-FL-e2e")
    assert e2e.verdict is Verdict.FAIL
    assert e2e.data["rejects"]["BAD_CRC"] == e2e.data["frames"] > 0
    assert report.exit_code == 1


def test_wrong_corner_traffic_is_not_this_corners() -> None:
    spec = _channel()
    with SensorSource(spec, CONTRACT, DBC_RATE_HZ, corner=1):
        report = run_doctor(DoctorOptions(bus=spec, listen_s=0.5, corners=(0, 1)))
    assert report.get("sensor-FL-rate").verdict is Verdict.FAIL
    assert report.get("sensor-FR-rate").verdict is Verdict.PASS


def test_bus_off_error_frame_while_listening_fails_bus_errors() -> None:
    spec = _channel()
    done = threading.Event()
    with open_bus(spec) as injector:
        def inject() -> None:  # CAN_ERR_BUSOFF every 50 ms until doctor is done
            while not done.wait(0.05):
                injector.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8),
                                          is_extended_id=False))

        th = threading.Thread(target=inject)
        th.start()
        report = run_doctor(DoctorOptions(bus=spec, listen_s=0.4))
        done.set()
        th.join()
    check = report.get("bus-errors")
    assert check.verdict is Verdict.FAIL and set(check.data["events"]) == {"bus_off"}


def test_secoc_macs_verify_and_forgeries_fail(tmp_path: Path) -> None:
    from bridge.secoc import new_key_file

    key = str(new_key_file(tmp_path / "k.key"))
    spec = _channel()
    with SecureSensorSource(spec, CONTRACT, DBC_RATE_HZ, key):
        report = run_doctor(DoctorOptions(bus=spec, listen_s=0.8, key_file=key))
    mac = report.get("sensor-FL-mac")
    assert mac.verdict is Verdict.PASS, mac
    assert mac.data["auth"]["OK"] > 0
    spec = _channel()
    with SecureSensorSource(spec, CONTRACT, DBC_RATE_HZ, key, forge=True):
        report = run_doctor(DoctorOptions(bus=spec, listen_s=0.6, key_file=key))
    assert report.get("sensor-FL-mac").verdict is Verdict.FAIL
    assert report.exit_code == 1


def test_mac_verdicts_from_stats() -> None:
    assert check_sensor_mac(SensorStats(frames=5), 0, secured=False).verdict is Verdict.SKIP
    unsigned = SensorStats(frames=5, auth={"NO_SESSION": 5})
    assert check_sensor_mac(unsigned, 0, secured=True).verdict is Verdict.FAIL
    unseen = SensorStats(frames=5, auth={"NO_SESSION": 5}, authenticators=5)
    assert check_sensor_mac(unseen, 0, secured=True).verdict is Verdict.WARN
    assert check_sensor_mac(SensorStats(frames=5, auth={"OK": 5}), 0, secured=True).verdict is Verdict.PASS


# ---- interfaces: a missing one for real, a CAN controller from ip's JSON ---------------------------

def test_missing_interface_is_a_fail_naming_it() -> None:
    name = "mrhilnone9"
    info = read_link(name)
    assert not info.exists and name in info.error
    report = run_doctor(DoctorOptions(bus=f"socketcan:{name}", listen_s=0.2))
    check = report.get("interface")
    assert check.verdict is Verdict.FAIL and name in check.value
    assert report.get("permissions").verdict is Verdict.SKIP
    assert report.get("sensor-FL-rate").verdict is Verdict.SKIP
    assert report.exit_code == 1


def _can_json(state: str = "ERROR-ACTIVE", restart_ms: int = 100, tec: int = 0, up: bool = True,
              bitrate: int = 500000) -> str:
    flags = ["NOARP", "UP", "LOWER_UP"] if up else ["NOARP"]
    return json.dumps([{
        "ifindex": 5, "ifname": "can0", "flags": flags, "mtu": 16, "operstate": "UP" if up else "DOWN",
        "linkinfo": {"info_kind": "can", "info_data": {
            "ctrlmode": ["ONE-SHOT"], "state": state, "berr_counter": {"tx": tec, "rx": 0},
            "restart_ms": restart_ms,
            "bittiming": {"bitrate": bitrate, "sample_point": "0.875", "tq": 125, "prop_seg": 6},
        }, "info_xstats": {"restarts": 0, "bus_error": 0, "error_warning": 0, "error_passive": 0,
                           "bus_off": 0, "arbitration_lost": 0}},
        "stats64": {"rx": {"bytes": 80, "packets": 10, "errors": 0, "dropped": 0},
                    "tx": {"bytes": 0, "packets": 0, "errors": 0, "dropped": 0}},
    }])


def test_can_controller_checks_from_ip_json() -> None:
    good = parse_ip_link("can0", _can_json())
    assert good.bitrate == 500000 and good.restart_ms == 100 and good.state == "ERROR-ACTIVE"
    assert check_interface(good).verdict is Verdict.PASS
    assert check_bitrate(good, 500000).verdict is Verdict.PASS
    assert check_bitrate(good, 250000).verdict is Verdict.FAIL
    assert check_can_state(good).verdict is Verdict.PASS
    assert check_error_counters(good).verdict is Verdict.PASS
    assert check_restart(good).verdict is Verdict.PASS
    assert check_can_state(parse_ip_link("can0", _can_json(state="BUS-OFF"))).verdict is Verdict.FAIL
    assert check_can_state(parse_ip_link("can0", _can_json(state="ERROR-PASSIVE"))).verdict is Verdict.WARN
    assert check_restart(parse_ip_link("can0", _can_json(restart_ms=0))).verdict is Verdict.WARN
    assert check_error_counters(parse_ip_link("can0", _can_json(tec=130))).verdict is Verdict.FAIL
    assert check_error_counters(parse_ip_link("can0", _can_json(tec=100))).verdict is Verdict.WARN
    down = parse_ip_link("can0", _can_json(up=False))
    assert check_interface(down).verdict is Verdict.FAIL
    assert "ip link set can0 up" in check_interface(down).detail


def test_vcan_from_ip_json_has_no_bitrate() -> None:
    text = json.dumps([{"ifname": "vcan0", "flags": ["NOARP", "UP", "LOWER_UP"], "operstate": "UNKNOWN",
                        "linkinfo": {"info_kind": "vcan"}}])
    info = parse_ip_link("vcan0", text)
    assert info.virtual and check_interface(info).verdict is Verdict.PASS
    assert check_bitrate(info, None).value == "n/a (virtual)"
    assert check_can_state(info).verdict is Verdict.SKIP


def test_run_doctor_uses_the_ip_runner_and_the_specs_bitrate() -> None:
    def runner(argv: list[str]) -> subprocess.CompletedProcess[str]:
        assert argv[-1] == "can0" and "-json" in argv
        return subprocess.CompletedProcess(argv, 0, _can_json(bitrate=250000, up=False), "")

    report = run_doctor(DoctorOptions(bus="socketcan:can0,bitrate=500000", listen_s=0.1), runner=runner)
    assert report.get("interface").verdict is Verdict.FAIL
    assert report.get("bitrate").verdict is Verdict.FAIL and "500000" in report.get("bitrate").detail
    assert report.get("permissions").verdict is Verdict.SKIP  # down: not opened, nothing to listen to


# ---- real-time probes ----------------------------------------------------------------------------

def _vm_locked_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    return 0


def test_rt_probes_leave_the_process_as_it_was() -> None:
    policy = os.sched_getscheduler(0)
    locked = _vm_locked_kib()
    fifo = check_sched_fifo(80)
    assert fifo.verdict in (Verdict.PASS, Verdict.WARN) and "80" in fifo.value
    assert os.sched_getscheduler(0) == policy  # tried on a throwaway thread
    mlock = check_mlockall()
    assert mlock.verdict in (Verdict.PASS, Verdict.WARN)
    assert _vm_locked_kib() == locked  # munlockall undid it
    from conftest import probe_rt

    caps = probe_rt(80)
    assert (fifo.verdict is Verdict.PASS) == caps.fifo


def test_the_loop_cpus_idle_latency_file_is_checked_not_written(tmp_path: Path) -> None:
    from conftest import probe_rt, profile_resume_paths

    real = check_cpu_idle_latency(tuple(profile_resume_paths()))
    assert (real.verdict is Verdict.PASS) == probe_rt(80).resume, real
    f = tmp_path / "cpu1_resume"
    f.write_text("0")
    ok = check_cpu_idle_latency((str(f),))
    assert ok.verdict is Verdict.PASS and ok.data["files"] == {str(f): "0"} and f.read_text() == "0"
    gone = check_cpu_idle_latency((str(f), str(tmp_path / "cpu7_resume")))
    assert gone.verdict is Verdict.WARN and str(tmp_path / "cpu7_resume") in gone.value
    assert check_cpu_idle_latency(()).verdict is Verdict.SKIP


# ---- CLI -----------------------------------------------------------------------------------------

def test_cli_json_is_strict_and_exit_code_matches(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["doctor", "--bus", "socketcan:mrhilnone9", "--json", "--listen-s", "0.1"])
    out = _strict(capsys.readouterr().out)
    assert rc == 1 == out["exit_code"]
    verdicts = {c["name"]: c["verdict"] for c in out["checks"]}
    assert verdicts["interface"] == "FAIL"


def test_cli_text_one_line_per_check(capsys: pytest.CaptureFixture[str]) -> None:
    spec = _channel()
    with SensorSource(spec, CONTRACT, DBC_RATE_HZ):
        rc = main(["doctor", "--bus", spec, "--listen-s", "0.6"])
    lines = capsys.readouterr().out.splitlines()
    body = lines[1:-1]
    assert rc == 0, lines
    assert all(line.split()[0] in ("PASS", "WARN", "FAIL", "SKIP") for line in body)
    assert any(line.startswith("PASS  sensor-FL-rate") for line in body)
    assert lines[-1].startswith("doctor: ok")


@pytest.mark.parametrize("argv, needle", [
    (["--listen-s", "0"], "--listen-s"),
    (["--corners", "XX"], "XX"),
    (["--sched-fifo", "100"], "--sched-fifo"),
    (["--rate-tolerance", "2"], "--rate-tolerance"),
])
def test_cli_usage_errors_exit_2(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["doctor", "--bus", _channel(), *argv]) == 2
    assert needle in capsys.readouterr().err


def test_cli_bad_bus_and_missing_bus_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["doctor", "--bus", "nosuch:x"]) == 2
    assert "nosuch" in capsys.readouterr().err
    # no bus at all: neither --bus nor --config (whose [bus] would name it) - a usage error
    assert main(["doctor"]) == 2
    err = capsys.readouterr().err
    assert "--bus" in err and "--config" in err


def test_cli_config_corner_rate_and_bad_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "vehicle.toml"
    cfg.write_text("corner = 2\nsensor_rate_hz = 100.0\n[rt]\nsched_fifo_priority = 70\n")
    rc = main(["doctor", "--bus", _channel(), "--config", str(cfg), "--json", "--listen-s", "0.1"])
    out = _strict(capsys.readouterr().out)
    names = {c["name"]: c for c in out["checks"]}
    assert rc == 1  # no traffic
    assert "sensor-RL-rate" in names and "sensor-FL-rate" not in names
    assert names["config"]["verdict"] == "WARN" and names["config"]["data"]["sensor_rate_hz"] == 100.0
    assert names["sched-fifo"]["data"]["priority"] == 70
    from conftest import profile_resume_paths

    assert list(names["cpu-idle-latency"]["data"]["files"]) == profile_resume_paths()  # the profile's CPU
    pinned = tmp_path / "pinned.toml"
    pinned.write_text("[rt]\ncpu_affinity = [0]\n")
    main(["doctor", "--bus", _channel(), "--config", str(pinned), "--json", "--listen-s", "0.1"])
    checks = {c["name"]: c for c in _strict(capsys.readouterr().out)["checks"]}
    files = checks["cpu-idle-latency"]["data"]["files"]
    assert list(files) == ["/sys/devices/system/cpu/cpu0/power/pm_qos_resume_latency_us"]
    bad = tmp_path / "bad.toml"
    bad.write_text("no_such_key = 1\n")
    assert main(["doctor", "--bus", _channel(), "--config", str(bad)]) == 2
    assert "no_such_key" in capsys.readouterr().err


def test_parse_corners() -> None:
    assert parse_corners("FL,rr") == (0, 3)
    assert parse_corners("1,2") == (1, 2)
    for bad in ("", "FL,FL", "4", "XX"):
        with pytest.raises(ValueError):
            parse_corners(bad)


def test_link_monitor_records_one_loss_and_one_recovery() -> None:
    t = [0.0]
    mon = LinkMonitor("plant", clock=lambda: t[0])
    assert mon.ok() is None
    first = mon.failed("Network is down")
    assert first is not None and "link lost" in first and "Network is down" in first
    assert all(mon.failed("again") is None for _ in range(99))
    t[0] = 2.0
    back = mon.ok()
    assert back is not None and "100 failed" in back and "2.000 s" in back
    assert mon.ok() is None and mon.losses == 1 and mon.failures == 100


# ---- --config alone: the vehicle configuration names the bus, contract, corners and rate ----------

def _vehicle(tmp_path: Path, channel: str, extra: str = "") -> Path:
    f = tmp_path / "vehicle.toml"
    f.write_text(f'[bus]\ninterface = "virtual"\nchannel = "{channel}"\n{extra}')
    return f


def test_cli_config_gives_the_bus_contract_corners_and_rate(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """No --bus: [bus] is opened, SENSOR is looked for at the file's ids ([contract.ids]), for the
    file's corner (RR) and at the file's rate (200 Hz, not the DBC's)."""
    channel = f"doctor-{uuid.uuid4().hex[:8]}"
    f = _vehicle(tmp_path, channel, '[contract]\nsensor_rate_hz = 200.0\n[contract.ids]\nSENSOR = 0x150\n'
                                    '[corners]\nactive = ["RR"]\n')
    moved = load_contract(id_overrides={"SENSOR": 0x150})
    assert moved.message("SENSOR", 3).frame_id != CONTRACT.message("SENSOR", 3).frame_id
    with SensorSource(f"virtual:{channel}", moved, 200.0, corner=3) as src:
        rc = main(["doctor", "--config", str(f), "--json", "--listen-s", "1.0"])
    assert src.sent > 0
    out = _strict(capsys.readouterr().out)
    names = {c["name"]: c for c in out["checks"]}
    assert out["bus"] == f"virtual:{channel}"
    assert "sensor-FL-rate" not in names
    rate = names["sensor-RR-rate"]
    assert rate["verdict"] == "PASS" and rate["data"]["expected_hz"] == 200.0, rate
    assert names["sensor-RR-e2e"]["verdict"] == "PASS" and names["sensor-RR-counters"]["verdict"] == "PASS"
    assert names["config"]["verdict"] == "WARN"  # 200 Hz in the file, the DBC's cycle says otherwise
    assert names["config"]["data"]["sensor_rate_hz"] == 200.0
    assert rc == out["exit_code"] == (1 if any(c["verdict"] == "FAIL" for c in out["checks"]) else 0)


def test_cli_flags_win_over_the_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    quiet = f"doctor-{uuid.uuid4().hex[:8]}"  # the file's bus: no traffic there
    live = _channel()
    f = _vehicle(tmp_path, quiet, '[contract]\nsensor_rate_hz = 200.0\n[corners]\nactive = ["RR"]\n')
    with SensorSource(live, CONTRACT, DBC_RATE_HZ):
        main(["doctor", "--config", str(f), "--bus", live, "--corners", "FL", "--expect-rate",
              f"{DBC_RATE_HZ:g}", "--json", "--listen-s", "1.0"])
    out = _strict(capsys.readouterr().out)
    names = {c["name"]: c for c in out["checks"]}
    assert out["bus"] == live and "sensor-RR-rate" not in names
    rate = names["sensor-FL-rate"]
    assert rate["verdict"] == "PASS" and rate["data"]["expected_hz"] == DBC_RATE_HZ, rate


def test_cli_config_with_no_contract_rate_expects_the_dbcs(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    f = _vehicle(tmp_path, f"doctor-{uuid.uuid4().hex[:8]}")
    assert main(["doctor", "--config", str(f), "--json", "--listen-s", "0.1"]) == 1  # no traffic
    names = {c["name"]: c for c in _strict(capsys.readouterr().out)["checks"]}
    assert names["config"]["verdict"] == "PASS" and names["config"]["data"]["sensor_rate_hz"] is None
    assert names["sensor-FL-rate"]["data"]["expected_hz"] == DBC_RATE_HZ


@pytest.mark.parametrize("extra, needles", [
    ("[contract]\nsensor_rate_hz = -5.0\n", ("contract.sensor_rate_hz", "-5")),
    ('[corners]\nactive = ["XX"]\n', ("corners.active", "XX")),
    ("[bus.options]\nfrobnicate = 3\n", ("frobnicate", "3")),
    ("[bus]\nbitrate = 12\n", ("bus.bitrate", "12")),
])
def test_cli_bad_config_values_exit_2_naming_them_and_open_nothing(
        tmp_path: Path, extra: str, needles: tuple[str, ...], monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    spy = SendSpy()
    monkeypatch.setattr(doctor, "open_bus", spy)
    f = tmp_path / "vehicle.toml"
    f.write_text(extra)
    assert main(["doctor", "--config", str(f), "--listen-s", "0.1"]) == 2
    err = capsys.readouterr().err
    assert all(n in err for n in needles), err
    assert spy.opened == 0


def test_run_doctor_takes_the_configs_bus_settings_and_their_bitrate(tmp_path: Path) -> None:
    """``[bus]`` (socketcan, can0, bitrate 500000) as BusSettings: the interface and the expected
    bitrate come from them (the controller runs at 250000: FAIL naming 500000)."""
    from bridge.settings import load_settings

    f = tmp_path / "vehicle.toml"
    f.write_text('[bus]\ninterface = "socketcan"\nchannel = "can0"\nbitrate = 500000\n')
    seen: list[str] = []

    def runner(argv: list[str]) -> subprocess.CompletedProcess[str]:
        seen.append(argv[-1])
        return subprocess.CompletedProcess(argv, 0, _can_json(bitrate=250000, up=False), "")

    report = run_doctor(DoctorOptions(bus=load_settings(f).bus, listen_s=0.1), runner=runner)
    assert seen == ["can0"] and report.bus == "socketcan:can0,bitrate=500000"
    assert report.get("bitrate").verdict is Verdict.FAIL and "500000" in report.get("bitrate").detail
