"""The CAN contract: DBC content against the requirements, overrides, FD, filters, vocabulary."""

from __future__ import annotations

from pathlib import Path

import cantools
import pytest

from bridge.contract import KINDS, load_contract
from bridge.errors import BridgeError, ContractError

DBC = Path(__file__).resolve().parents[1] / "bridge" / "mrhil.dbc"


@pytest.fixture(scope="module")
def contract():
    return load_contract()


def test_every_kind_and_corner_has_a_unique_id(contract) -> None:
    ids = [contract.frame_id(k, c) for k in KINDS for c in range(contract.corners)]
    assert contract.corners == 4
    assert len(set(ids)) == len(ids) == 16
    for kind in KINDS:
        base = contract.frame_id(kind, 0)
        assert [contract.frame_id(kind, c) for c in range(4)] == [base + c for c in range(4)]
        for corner in range(4):
            msg = contract.cantools_message(kind, corner)
            assert msg.frame_id == contract.frame_id(kind, corner)
            assert msg.dbc.attributes["MessageKind"].value == kind
            assert msg.dbc.attributes["Corner"].value == corner
            assert msg.length == 8 and not msg.is_fd and not msg.is_extended_frame


def test_documented_default_ids(contract) -> None:
    # The base ids documented in the DBC comment and in bridge/contract.py.
    assert contract.frame_id("DAMPER_CMD", 0) == 0x100
    assert contract.frame_id("SENSOR", 0) == 0x110
    assert contract.frame_id("CTRL_STATUS", 0) == 0x180
    assert contract.frame_id("PLANT_STATUS", 0) == 0x190


def _span(sig):
    return sig.raw_min * sig.scale + sig.offset, sig.raw_max * sig.scale + sig.offset


def test_signal_ranges_meet_the_requirements(contract) -> None:
    s = contract.message("SENSOR").signals
    lo, hi = _span(s["Displacement"])
    assert lo <= -2.0 and hi >= 2.0 and s["Displacement"].scale <= 10e-6 and s["Displacement"].unit == "m"
    lo, hi = _span(s["Velocity"])
    assert lo <= -20.0 and hi >= 20.0 and s["Velocity"].scale <= 1e-3 and s["Velocity"].unit == "m/s"
    assert s["VelocityValid"].length == 1
    assert s["SampleCounter"].length >= 16
    for ch in (1, 2):
        lo, hi = contract.current_range(ch)
        assert lo < 0 < hi
        assert contract.current_resolution(ch) <= 1e-3
    d = contract.message("DAMPER_CMD").signals
    assert set(d["Mode"].choices.values()) == {"ACTIVE", "PASSIVE", "LISTEN_ONLY", "TEST"}
    for kind in ("CTRL_STATUS", "PLANT_STATUS"):
        assert {"State", "Faults", "LoopOverruns"} <= set(contract.message(kind).signals)
    for spec in contract.messages.values():
        assert spec.signals["E2E_CRC"].length == 8 and spec.signals["E2E_AliveCounter"].length == 4


def test_actuator_gains_cover_the_paper_feedback(contract) -> None:
    # Paper: |y| ~ 0.1 m, |z| ~ 1 m/s, gains up to ~10 -> |u1| ~ 1..2 m/s, |u2| ~ 10..20 m/s^2.
    assert contract.actuator_gain_unit(1) == "(m/s)/A"
    assert contract.actuator_gain_unit(2) == "(m/s^2)/A"
    assert contract.actuator_gain(1) * contract.current_range(1)[1] >= 2.0
    assert contract.actuator_gain(2) * contract.current_range(2)[1] >= 20.0
    assert -contract.actuator_gain(1) * contract.current_range(1)[0] >= 2.0
    with pytest.raises(ValueError, match="channel"):
        contract.actuator_gain(3)


def test_gains_come_from_the_dbc(tmp_path) -> None:
    text = DBC.read_text().replace("Current1 0.5;", "Current1 0.25;")
    path = tmp_path / "g.dbc"
    path.write_text(text)
    assert load_contract(path).actuator_gain(1) == 0.25
    one = 'BA_ "ActuatorGain" SG_ 257 Current1'
    text = DBC.read_text().replace(f"{one} 0.5;", f"{one} 0.7;")
    path.write_text(text)
    with pytest.raises(ContractError, match="differs between corners"):
        load_contract(path)


def test_lookup_errors_name_the_value(contract) -> None:
    with pytest.raises(ValueError, match="'BOGUS'"):
        contract.frame_id("BOGUS", 0)
    with pytest.raises(ValueError, match="corner 7"):
        contract.frame_id("SENSOR", 7)
    with pytest.raises(ValueError, match="'NOPE'"):
        contract.receive_filters(["SENSOR", "NOPE"])
    assert contract.receive_filters([]) == []


def test_receive_filters(contract) -> None:
    f = contract.receive_filters(("SENSOR",))
    assert [x["can_id"] for x in f] == [contract.frame_id("SENSOR", c) for c in range(4)]
    assert all(x["can_mask"] == 0x7FF and x["extended"] is False for x in f)
    assert contract.receive_filters("SENSOR") == f
    assert len(contract.receive_filters()) == 16 + 20  # every kind, and the SecOC messages (a monitor's view)
    both = contract.receive_filters(["SENSOR", "PLANT_STATUS"])
    expected = {contract.frame_id(k, c) for k in ("SENSOR", "PLANT_STATUS") for c in range(4)}
    assert {x["can_id"] for x in both} == expected


def test_dbc_text_is_the_file_and_parses(contract) -> None:
    assert contract.dbc_text == DBC.read_text()
    db = cantools.database.load_string(contract.dbc_text)
    assert len(db.messages) == 16 + 20  # 4 data kinds and 5 SecOC kinds (docs/security.md), 4 corners each
    assert sum(m.dbc.attributes["MessageKind"].value in KINDS for m in db.messages) == 16


def test_id_overrides_by_kind_and_by_name() -> None:
    c = load_contract(id_overrides={"SENSOR": 0x200, "DAMPER_CMD_RR": 0x300})
    assert [c.frame_id("SENSOR", k) for k in range(4)] == [0x200, 0x201, 0x202, 0x203]
    assert c.frame_id("DAMPER_CMD", 3) == 0x300
    assert c.frame_id("DAMPER_CMD", 0) == load_contract().frame_id("DAMPER_CMD", 0)
    assert c.db.get_message_by_frame_id(0x202).name == "SENSOR_RL"
    # the DBC text attached to logs carries the overridden ids
    db = cantools.database.load_string(c.dbc_text)
    assert db.get_message_by_name("DAMPER_CMD_RR").frame_id == 0x300
    assert db.get_message_by_name("SENSOR_FL").frame_id == 0x200
    assert db.get_message_by_name("DAMPER_CMD_RR").get_signal_by_name("Current1").dbc.attributes[
        "ActuatorGain"
    ].value == pytest.approx(0.5)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"SENSOR": 0x100}, "used by both"),
        ({"SENSORS": 0x100}, "'SENSORS'"),
        ({"SENSOR": "0x100"}, "'0x100'"),
        ({"SENSOR": True}, "True"),
        ({"SENSOR": 0x800}, "0x800"),
        ({"SENSOR": 0x7FE}, "corner 2"),
        ({"SENSOR_FL": -1}, "SENSOR_FL"),
    ],
)
def test_bad_id_overrides(overrides, match) -> None:
    with pytest.raises(ContractError, match=match):
        load_contract(id_overrides=overrides)


def test_fd_variant() -> None:
    c = load_contract(fd=True)
    assert c.fd
    assert all(m.is_fd for m in c.db.messages)
    db = cantools.database.load_string(c.dbc_text)
    assert len(db.messages) == 16 + 20  # 4 data kinds and 5 SecOC kinds, 4 corners each
    assert all(m.is_fd for m in db.messages)  # the attached DBC says FD (VFrameFormat StandardCAN_FD)
    assert not any(m.is_fd for m in load_contract().db.messages)


def test_bad_dbc_files(tmp_path) -> None:
    with pytest.raises(ContractError, match=r"missing.dbc"):
        load_contract(tmp_path / "missing.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a dbc {")
    with pytest.raises(ContractError, match=r"bad.dbc"):
        load_contract(bad)
    text = DBC.read_text().replace('BA_ "MessageKind" BO_ 274 "SENSOR";', "")
    bad.write_text(text)
    with pytest.raises(ContractError, match=r"SENSOR_RL.*MessageKind"):
        load_contract(bad)
    text = DBC.read_text().replace(" SG_ SampleCounter : 48|16@1+", " SG_ SampleCounter : 55|16@0+", 1)
    bad.write_text(text)
    with pytest.raises(ContractError, match="little-endian"):
        load_contract(bad)
    assert issubclass(ContractError, BridgeError)


# ---- vocabulary, counters, DBC text ------------------------------------------------------------


def test_vocabulary_matches_the_dbc(contract) -> None:
    from bridge.vocab import DamperMode, Fault, NodeState

    states = contract.message("CTRL_STATUS").signals["State"].choices
    assert {name: raw for raw, name in states.items()} == {s.name: int(s) for s in NodeState}
    modes = contract.message("DAMPER_CMD").signals["Mode"].choices
    assert {name: raw for raw, name in modes.items()} == {m.name: int(m) for m in DamperMode}
    assert [f.name for f in Fault] == [
        "SENSOR_TIMEOUT", "E2E_ERROR", "RANGE_ERROR", "LOOP_OVERRUN", "BUS_ERROR", "BUS_OFF",
        "NOT_FINITE", "WATCHDOG", "DIVERGED", "CONTESTED",
    ]


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        # a renamed node state: in the value table and in every State signal
        ('5 "STOPPED"', '5 "HALTED"', r"NodeState.STOPPED"),
        # a renumbered node state
        ('4 "FAIL_SAFE" 3 "DEGRADED"', '3 "FAIL_SAFE" 4 "DEGRADED"', r"DEGRADED is 4 in the DBC"),
        # a renamed damper mode
        ('3 "TEST"', '3 "BENCH"', r"DamperMode.TEST"),
        # a fault bit moved, one renamed, one added
        ("8 DIVERGED", "9 DIVERGED", r"DIVERGED at bit 9"),
        ("7 WATCHDOG", "7 WATCHDOG_EXPIRED", r"WATCHDOG"),
        ("9 CONTESTED, 10..15", "9 CONTESTED, 10 OVERHEAT, 11..15", r"'OVERHEAT'"),
    ],
)
def test_a_dbc_that_disagrees_with_the_vocabulary_fails_to_load(old, new, match) -> None:
    text = DBC.read_text()
    assert old in text
    with pytest.raises(ContractError, match=match):
        load_contract(dbc_text=text.replace(old, new))


def test_one_status_message_with_another_fault_comment_fails(tmp_path) -> None:
    text = DBC.read_text()
    one = 'CM_ SG_ 401 Faults "Fault bits: 0 SENSOR_TIMEOUT'
    assert one in text
    path = tmp_path / "f.dbc"
    path.write_text(text.replace(one, 'CM_ SG_ 401 Faults "Fault bits: 1 SENSOR_TIMEOUT'))
    with pytest.raises(ContractError, match=r"PLANT_STATUS_FR\.Faults.*SENSOR_TIMEOUT at bit 1"):
        load_contract(path)


def test_counter_modulo_comes_from_the_signal_length(contract) -> None:
    assert contract.counter_modulo("SENSOR") == 1 << 16
    assert contract.counter_modulo("DAMPER_CMD") == 1 << 16
    assert contract.alive_modulo("SENSOR") == 16 == contract.alive_modulo("CTRL_STATUS")
    with pytest.raises(ValueError, match="'CTRL_STATUS'"):
        contract.counter_modulo("CTRL_STATUS")
    old, new = "SampleCounter : 48|16@1+ (1,0) [0|65535]", "SampleCounter : 48|12@1+ (1,0) [0|4095]"
    text = DBC.read_text().replace(old, new)
    assert load_contract(dbc_text=text).counter_modulo("SENSOR") == 1 << 12


def test_load_contract_from_text(contract) -> None:
    c = load_contract(dbc_text=contract.dbc_text, id_overrides={"SENSOR": 0x200})
    assert c.frame_id("SENSOR", 1) == 0x201 and c.source == "<dbc text>"
    assert load_contract(dbc_text=contract.dbc_text).dbc_text == contract.dbc_text
    with pytest.raises(ContractError, match="not both"):
        load_contract(DBC, dbc_text=contract.dbc_text)
    with pytest.raises(ContractError, match="<dbc text>"):
        load_contract(dbc_text="this is not a dbc {")
