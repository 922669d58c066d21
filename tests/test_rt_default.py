"""The real-time profile a deployment gets by default (``mrhil control``, ``controller.rt.service_rt``).

Where the process has the privileges (root, CAP_SYS_NICE or an RLIMIT_RTPRIO that permits the
priority) the profile is applied without being asked for, reported at start and recorded in the MCAP
(the metadata's ``rt_decision`` and a ``controller.rt`` record on ``/events``); without them it is
reported as not applied and the run goes on. The privileges and the OS calls are faked here
(``controller.rt.rt_privileges``, ``set_scheduler``, ``lock_memory``, ``CPU_DMA_LATENCY_PATH``), so the
test process's own scheduling and memory are never touched, whoever runs it.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path
from typing import Any

import pytest

import controller.rt as rt
from bridge.cli import main
from bridge.mcap_log import LogReader
from controller.config import RtOptions
from controller.rt import RtPrivileges, merge_rt, realtime_profile, service_rt

ROOT_PRIV = RtPrivileges(root=True, cap_sys_nice=True, rtprio_limit=0)
CAP_ONLY = RtPrivileges(root=False, cap_sys_nice=True, rtprio_limit=0)
NONE = RtPrivileges(root=False, cap_sys_nice=False, rtprio_limit=0)


def test_auto_applies_the_profile_only_with_the_privileges() -> None:
    explicit = RtOptions(cpu_affinity=(0,))
    for priv in (ROOT_PRIV, CAP_ONLY, RtPrivileges(False, False, 99), RtPrivileges(False, False, 80)):
        d = service_rt(explicit, "auto", priv)
        assert d.profile and d.options == merge_rt(explicit, realtime_profile()), priv
        assert d.options.cpu_affinity == (0,)  # the explicit setting wins over the profile
        assert "applied by default" in d.reason
    for priv in (NONE, RtPrivileges(False, False, 79)):
        d = service_rt(explicit, "auto", priv)
        assert not d.profile and d.options == explicit, priv
        assert "not applied" in d.reason and f"RLIMIT_RTPRIO {priv.rtprio_limit}" in d.reason
    # an explicit lower priority needs only that much of the limit
    low = RtOptions(sched_fifo_priority=40)
    assert service_rt(low, "auto", RtPrivileges(False, False, 50)).profile
    assert not service_rt(low, "auto", RtPrivileges(False, False, 39)).profile


def test_on_and_off_and_a_bad_mode() -> None:
    on = service_rt(RtOptions(), "on", NONE)
    assert on.profile and on.options == realtime_profile()
    off = service_rt(RtOptions(mlockall=True), "off", ROOT_PRIV)
    assert not off.profile and off.options == RtOptions(mlockall=True) and "off" in off.reason
    with pytest.raises(ValueError, match="'fast'"):
        service_rt(RtOptions(), "fast", ROOT_PRIV)


def test_privileges_read_from_the_capability_mask(tmp_path: Path) -> None:
    status = tmp_path / "status"
    status.write_text("Name:\tx\nCapEff:\t0000000000800000\n")  # bit 23: CAP_SYS_NICE
    assert rt._cap_eff(str(status)) == 1 << 23
    status.write_text("Name:\tx\nCapEff:\t0000000000000000\n")
    assert rt._cap_eff(str(status)) == 0
    assert rt._cap_eff(str(tmp_path / "missing")) == 0
    priv = rt.rt_privileges()
    assert priv.root == (os.geteuid() == 0)


class FakeOs:
    """Stands in for the OS calls of ``controller.rt``: records them, succeeds or refuses."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, tmp_path: Path, privileges: RtPrivileges,
                 permitted: bool) -> None:
        self.calls: list[tuple[int, int]] = []
        self.locked = 0
        self.permitted = permitted
        qos = tmp_path / "cpu_dma_latency"
        self.resume = tmp_path / "cpu{cpu}_pm_qos_resume_latency_us"
        if permitted:
            qos.write_bytes(b"")  # a plain file takes the 4-byte request
            for cpu in os.sched_getaffinity(0):  # each CPU's resume latency, "0": no constraint
                Path(str(self.resume).format(cpu=cpu)).write_text("0")
        monkeypatch.setattr(rt, "CPU_RESUME_LATENCY_PATH", str(self.resume))
        monkeypatch.setattr(rt, "rt_privileges", lambda: privileges)
        monkeypatch.setattr(rt, "set_scheduler", self.set_scheduler)
        monkeypatch.setattr(rt, "lock_memory", self.lock_memory)
        monkeypatch.setattr(rt, "CPU_DMA_LATENCY_PATH", str(qos))

    def set_scheduler(self, policy: int, priority: int) -> None:
        if not self.permitted and policy == os.SCHED_FIFO:
            raise PermissionError(1, "Operation not permitted")
        self.calls.append((policy, priority))

    def lock_memory(self) -> int:
        if not self.permitted:
            return 12  # ENOMEM: RLIMIT_MEMLOCK
        self.locked += 1
        return 0


def _control(tmp_path: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str, Path]:
    mcap = tmp_path / f"control-{uuid.uuid4().hex[:6]}.mcap"
    code = main(["control", "--bus", f"virtual:rtdef-{uuid.uuid4().hex[:8]}", "--duration", "0.3",
                 "--record", str(mcap), *extra])
    err = capsys.readouterr().err
    return code, err, mcap


def _recorded(mcap: Path) -> tuple[dict[str, Any], list[tuple[str, dict[str, Any]]]]:
    with LogReader(mcap) as reader:
        meta = reader.run_metadata()
        records = [(m.message.level, json.loads(m.message.message))
                   for m in reader.messages(topics=["/events"]) if m.message.name == "controller.rt"]
    return json.loads(meta["rt_decision"]), records


def _level_name(level: int) -> str:
    from bridge.mcap_log.foxglove.Log_pb2 import Log

    return str(Log.Level.Name(level))


def test_control_applies_the_profile_by_default_with_privileges(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    fake = FakeOs(monkeypatch, tmp_path, ROOT_PRIV, permitted=True)
    code, err, mcap = _control(tmp_path, capsys)
    assert code == 0, err
    assert "real-time profile applied by default" in err
    # the process's main thread first (the recorder's writer inherits it, as under the unit's
    # CPUSchedulingPolicy=fifo), then the loop's thread; both got their old policy back at the end
    assert fake.calls[0] == (os.SCHED_FIFO, 80) and fake.calls.count((os.SCHED_FIFO, 80)) == 2, fake.calls
    assert fake.calls[-1][0] != os.SCHED_FIFO and len(fake.calls) == 4
    assert fake.locked == 1
    decision, records = _recorded(mcap)
    assert decision["profile"] is True and "applied by default" in decision["reason"]
    assert decision["process"] == "process SCHED_FIFO:80"
    assert len(records) == 1
    level, rec = records[0]
    assert rec["record"] == "rt" and rec["profile"] is True and rec["refused"] == []
    cpu = rt.profile_cpu()
    held = [cpu] if cpu is not None else sorted(os.sched_getaffinity(0))
    assert {"SCHED_FIFO:80", "mlockall", "gc frozen+disabled", f"cpu_resume_latency=0us cpus {held}"} \
        <= set(rec["applied"])
    if cpu is not None:  # the loop pinned to the highest CPU, the recorder process on the others
        assert f"affinity=[{cpu}]" in rec["applied"]
    for c in held:  # held for the run, then put back
        assert Path(str(fake.resume).format(cpu=c)).read_text() == "0"
    assert "WARN" not in _level_name(level)


def test_control_without_privileges_reports_the_profile_not_applied(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    fake = FakeOs(monkeypatch, tmp_path, NONE, permitted=False)
    code, err, mcap = _control(tmp_path, capsys)
    assert code == 0, err
    assert "real-time profile not applied" in err and "CAP_SYS_NICE no" in err
    assert fake.calls == [] and fake.locked == 0  # nothing was tried
    decision, records = _recorded(mcap)
    assert decision["profile"] is False and "not applied" in decision["reason"]
    assert decision["process"] is None
    assert [r for _, r in records] == [{"record": "rt", "applied": [], "refused": [], "profile": False,
                                        "reason": decision["reason"]}]


def test_control_rt_on_without_privileges_records_what_was_refused(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    FakeOs(monkeypatch, tmp_path, NONE, permitted=False)
    with pytest.warns(rt.RtWarning):
        code, err, mcap = _control(tmp_path, capsys, "--rt", "on")
    assert code == 0, err
    _, records = _recorded(mcap)
    level, rec = records[0]
    assert rec["profile"] is True
    assert any("SCHED_FIFO" in w for w in rec["refused"]) and any("mlockall" in w for w in rec["refused"])
    assert "gc frozen+disabled" in rec["applied"]  # what needs no privilege still went in
    assert "WARN" in _level_name(level)


def test_control_rt_off_keeps_the_defaults_even_as_root(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    fake = FakeOs(monkeypatch, tmp_path, ROOT_PRIV, permitted=True)
    code, err, mcap = _control(tmp_path, capsys, "--rt", "off")
    assert code == 0, err
    assert fake.calls == [] and fake.locked == 0
    decision, records = _recorded(mcap)
    assert decision["profile"] is False and records[0][1]["applied"] == []
