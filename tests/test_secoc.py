"""SecOC building blocks: the key file, AES-CMAC, the DBC layout, the handshake, signing and verifying.

Keys are generated here at run time (``tmp_path``), never committed. The attacks on running loops
are in ``tests/test_attacks_auth.py``.
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import can
import pytest

from bridge.codec import DamperMode, Decoder, Encoder, Reject
from bridge.contract import load_contract
from bridge.errors import ContractError
from bridge.secoc import (
    AuthResult,
    KeyFileError,
    Role,
    SecOCError,
    SecureEndpoint,
    load_key,
    new_key_file,
    open_endpoint,
)
from bridge.secoc.endpoint import REKEY_MIN_FAILURES
from bridge.secoc.mac import Mac

DBC = Path(__file__).resolve().parents[1] / "bridge" / "mrhil.dbc"
CONTRACT = load_contract()
FD = load_contract(fd=True)


def _deliver(frames: list[can.Message], *endpoints: SecureEndpoint) -> None:
    """Hand ``frames`` to every endpoint that takes them, and their answers too, until quiet."""
    queue = list(frames)
    while queue:
        frame = queue.pop(0)
        for ep in endpoints:
            if frame.arbitration_id in ep.rx_ids:
                queue.extend(ep.handle(frame))


def _pair(key: bytes | None = None,
          contract=CONTRACT) -> tuple[SecureEndpoint, SecureEndpoint, list[can.Message]]:
    """A controller and a plant with an established session; returns the handshake frames too."""
    key = key or os.urandom(16)
    ctl = SecureEndpoint(key, contract, Role.CONTROLLER)
    plant = SecureEndpoint(key, contract, Role.PLANT)
    log: list[can.Message] = []
    queue = list(ctl.poll(0.0))
    while queue:
        frame = queue.pop(0)
        log.append(frame)
        for ep in (ctl, plant):
            if frame.arbitration_id in ep.rx_ids:
                queue.extend(ep.handle(frame))
    assert ctl.established and plant.established
    return ctl, plant, log


def _receive(ep: SecureEndpoint, frames: tuple[can.Message, ...] | list[can.Message]) -> can.Message | None:
    """Feed one sender's frames to ``ep`` the way a node does; the authentic data frame or None."""
    out = None
    for f in frames:
        if f.arbitration_id in ep.rx_ids:
            ep.handle(f)
        elif f.arbitration_id in ep.data_ids:
            out = ep.verify(f)
    return out


# ---- AES-CMAC ---------------------------------------------------------------------------------
def test_cmac_matches_rfc4493_vectors() -> None:
    mac = Mac(bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c"))
    assert mac.tag(b"").hex() == "bb1d6929e95937287fa37d129b756746"
    block = bytes.fromhex("6bc1bee22e409f96e93d7e117393172a")
    assert mac.tag(block).hex() == "070a16b46b4d4144f79bdd9dd04a287c"
    msg40 = bytes.fromhex("6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e5130c81c46a35ce411")
    assert mac.tag(msg40).hex() == "dfa66747de9ae63030ca32611497c827"
    with pytest.raises(ValueError, match="16-byte key"):
        Mac(b"short")


# ---- key file ---------------------------------------------------------------------------------
def test_new_key_file_is_0600_random_and_loads(tmp_path: Path) -> None:
    a, b = tmp_path / "a.key", tmp_path / "b.key"
    new_key_file(a)
    new_key_file(b)
    assert stat.S_IMODE(a.stat().st_mode) == 0o600
    ka, kb = load_key(a), load_key(b)
    assert len(ka) == 16 and ka != kb
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.key", "b.key"]  # no temp file left


def test_new_key_file_never_overwrites_without_force(tmp_path: Path) -> None:
    path = tmp_path / "k"
    new_key_file(path)
    before = path.read_bytes()
    with pytest.raises(KeyFileError, match=r"exists.*--force"):
        new_key_file(path)
    assert path.read_bytes() == before
    new_key_file(path, force=True)
    assert path.read_bytes() != before and stat.S_IMODE(path.stat().st_mode) == 0o600


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644, 0o660, 0o602])
def test_key_file_open_to_others_is_refused(tmp_path: Path, mode: int) -> None:
    path = tmp_path / "k"
    new_key_file(path)
    os.chmod(path, mode)
    with pytest.raises(KeyFileError) as err:
        load_key(path)
    assert str(path) in str(err.value) and f"{mode:04o}" in str(err.value)


@pytest.mark.parametrize(("text", "match"), [
    ("", "exactly one line"), ("00" * 15 + "\n", "exactly one line"), ("zz" * 16 + "\n", "not hexadecimal"),
    ("00" * 16 + "\n" + "11" * 16 + "\n", "exactly one line"),
])
def test_malformed_key_files(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "k"
    path.write_text(text)
    os.chmod(path, 0o600)
    with pytest.raises(KeyFileError, match=match):
        load_key(path)
    with pytest.raises(KeyFileError, match="cannot open"):
        load_key(tmp_path / "missing")


def _mrhil(*args: str) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "bridge", *args]
    return subprocess.run(argv, capture_output=True, text=True, timeout=120)


def test_key_cli_new_check_and_refusals(tmp_path: Path) -> None:
    path = tmp_path / "rig.key"
    ok = _mrhil("key", "new", str(path))
    assert ok.returncode == 0, ok.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and len(load_key(path)) == 16
    before = path.read_bytes()
    again = _mrhil("key", "new", str(path))
    assert again.returncode == 2 and "--force" in again.stderr and str(path) in again.stderr
    assert path.read_bytes() == before
    os.chmod(path, 0o644)
    open_ = _mrhil("key", "check", str(path))
    assert open_.returncode == 2 and "0644" in open_.stderr and str(path) in open_.stderr
    assert "Traceback" not in open_.stderr
    assert _mrhil("key", "new", str(path), "--force").returncode == 0
    assert _mrhil("key", "check", str(path)).returncode == 0


# ---- the layout in the DBC --------------------------------------------------------------------
def test_security_layout_from_the_dbc() -> None:
    sec = CONTRACT.security
    assert sec is not None
    for corner in range(4):
        s_auth, c_auth = sec.auth[("SENSOR", corner)], sec.auth[("DAMPER_CMD", corner)]
        assert s_auth.data_frame_id == CONTRACT.frame_id("SENSOR", corner)
        assert c_auth.data_frame_id == CONTRACT.frame_id("DAMPER_CMD", corner)
        # the authenticator wins arbitration over (so it precedes) the frame it authenticates
        assert s_auth.frame_id < s_auth.data_frame_id and c_auth.frame_id < c_auth.data_frame_id
        assert (s_auth.freshness.length, s_auth.mac.length) == (16, 48)
        assert s_auth.fd_length == 32 and s_auth.fd_mac_bits == 128
    ids = sec.frame_ids() + [CONTRACT.frame_id(k, c) for k in CONTRACT.kinds for c in range(4)]
    assert len(set(ids)) == len(ids) == 36
    assert CONTRACT.by_frame_id.keys().isdisjoint(sec.frame_ids())  # the data decoder ignores them


def test_a_dbc_without_security_messages_loads_and_refuses_auth() -> None:
    lines = DBC.read_text().splitlines()
    keep, skip = [], False
    sec_ids = {str(i) for i in CONTRACT.security.frame_ids()}
    for line in lines:
        if line.startswith("BO_ "):
            skip = line.split()[1] in sec_ids
        elif not line.strip():
            skip = False
        words = line.split()
        refers = (line.startswith(("CM_ BO_", "CM_ SG_")) and words[2] in sec_ids) or (
            line.startswith("BA_ ") and len(words) > 3 and words[2] == "BO_" and words[3] in sec_ids)
        if not skip and not refers:
            keep.append(line)
    old = load_contract(dbc_text="\n".join(keep) + "\n")
    assert old.security is None and len(old.db.messages) == 16
    with pytest.raises(SecOCError, match="no SecOC messages"):
        SecureEndpoint(os.urandom(16), old, Role.PLANT)


def test_bad_security_layouts_are_contract_errors() -> None:
    text = DBC.read_text()
    with pytest.raises(ContractError, match="SecOC_DataMessage"):
        load_contract(dbc_text=text.replace('"SecOC_DataMessage" BO_ 268 "SENSOR_FL"',
                                            '"SecOC_DataMessage" BO_ 268 "SENSOR_FR"'))
    with pytest.raises(ContractError, match="used by both"):
        load_contract(id_overrides={"SENSOR": 0x10C})  # onto SENSOR_AUTH_FL
    with pytest.raises(ContractError, match="AuthMac"):
        load_contract(dbc_text=text.replace(" SG_ AuthMac : 16|48@1+ (1,0) [0|281474976710655]",
                                            " SG_ AuthMac : 16|24@1+ (1,0) [0|16777215]", 1))


# ---- handshake --------------------------------------------------------------------------------
def test_handshake_establishes_one_session_on_both_sides() -> None:
    ctl, plant, log = _pair()
    kinds = [CONTRACT.db.get_message_by_frame_id(f.arbitration_id).name for f in log]
    assert kinds == ["AUTH_HELLO_FL", "AUTH_REPLY_FL", "AUTH_CONFIRM_FL"]
    assert ctl.sessions == plant.sessions == 1
    assert all(len(f.data) == 8 for f in log)


def test_a_node_with_another_key_gets_no_session() -> None:
    ctl = SecureEndpoint(os.urandom(16), CONTRACT, Role.CONTROLLER)
    plant = SecureEndpoint(os.urandom(16), CONTRACT, Role.PLANT)
    _deliver(list(ctl.poll(0.0)), ctl, plant)
    assert not ctl.established and not plant.established
    assert ctl.counts[AuthResult.BAD_HANDSHAKE] == 1  # the reply's tag does not verify


def test_replayed_handshake_does_not_move_the_plant() -> None:
    key = os.urandom(16)
    _, _, old_log = _pair(key)  # a recorded earlier session
    ctl, plant, _ = _pair(key)
    session = plant._session
    _deliver(old_log, plant)  # replay the old HELLO, REPLY and CONFIRM
    assert plant._session is session and plant.sessions == 1
    assert plant.counts[AuthResult.BAD_HANDSHAKE] == 1  # the old CONFIRM
    frames = ctl.protect(Encoder(CONTRACT).damper_command(0, 0.1, 0.2))
    assert _receive(plant, frames) is not None  # the live session still works


def test_controller_repeats_hello_and_rekeys_when_nothing_verifies() -> None:
    ctl = SecureEndpoint(os.urandom(16), CONTRACT, Role.CONTROLLER, hello_period_s=0.05, rekey_after_s=0.5)
    first = ctl.poll(0.0)
    assert len(first) == 1 and ctl.poll(0.01) == ()
    again = ctl.poll(0.06)
    assert len(again) == 1 and bytes(again[0].data) == bytes(first[0].data)  # same nonce until a reply
    enc = Encoder(CONTRACT)
    for k in range(REKEY_MIN_FAILURES - 1):  # unverifiable sensor frames (no session) ...
        ctl.verify(enc.sensor(k, 0.0))
    assert bytes(ctl.poll(0.6)[0].data) == bytes(first[0].data)  # ... too few to start over
    ctl.verify(enc.sensor(9, 0.0))
    new = ctl.poll(0.7)
    assert len(new) == 1 and bytes(new[0].data) != bytes(first[0].data)  # a fresh nonce


# ---- signing and verifying --------------------------------------------------------------------
@pytest.mark.parametrize("contract", [CONTRACT, FD], ids=["classical", "fd"])
def test_signed_frames_verify_and_decode_to_the_same_payload(contract) -> None:
    ctl, plant, _ = _pair(contract=contract)
    enc, dec = Encoder(contract), Decoder(contract)
    ref = Encoder(contract)
    for k in range(50):
        msg = enc.sensor(k, 0.001 * k, -0.01 * k)
        plain = bytes(ref.sensor(k, 0.001 * k, -0.01 * k).data)
        frames = plant.protect(msg)
        assert bytes(msg.data) == plain  # the unauthenticated payload is untouched
        if contract.fd:
            assert len(frames) == 1 and len(frames[0].data) == 32 and bytes(frames[0].data[:8]) == plain
        else:
            assert [len(f.data) for f in frames] == [8, 8] and frames[1] is msg
        authentic = _receive(ctl, frames)
        assert authentic is not None and bytes(authentic.data) == plain
        reject, frame = dec.decode(authentic)
        assert reject is Reject.OK and frame.counter == k
    assert ctl.counts[AuthResult.OK] == 50 and not ctl.rejected()


@pytest.mark.parametrize("contract", [CONTRACT, FD], ids=["classical", "fd"])
def test_replay_forgery_and_missing_authenticators_are_rejected_and_counted(contract) -> None:
    ctl, plant, _ = _pair(contract=contract)
    enc = Encoder(contract)
    first = plant.protect(enc.sensor(1, 0.01))
    assert _receive(ctl, first) is not None
    assert _receive(ctl, first) is None  # the same frames again
    assert ctl.counts[AuthResult.REPLAY] == 1
    genuine = plant.protect(enc.sensor(2, 0.02))
    forged = [f.__deepcopy__({}) for f in genuine]
    forged[-1].data[3] ^= 0x01  # one payload bit
    assert _receive(ctl, forged) is None and ctl.counts[AuthResult.BAD_MAC] == 1
    # classical: the authenticator survives a forged frame slipped in before the genuine one
    assert _receive(ctl, genuine[-1:] if not contract.fd else genuine) is not None
    unsigned = Encoder(contract).sensor(3, 0.03)  # a node without the key: no authenticator
    assert _receive(ctl, [unsigned]) is None and ctl.counts[AuthResult.MISSING] == 1
    assert _receive(ctl, plant.protect(enc.sensor(4, 0.04))) is not None  # the stream goes on


def test_a_frame_of_another_session_does_not_verify() -> None:
    key = os.urandom(16)
    _, plant_old, _ = _pair(key)
    recorded = [plant_old.protect(Encoder(CONTRACT).sensor(k, 0.0)) for k in range(5)]
    ctl, _, _ = _pair(key)  # both sides restarted: a new session
    for frames in recorded:
        assert _receive(ctl, frames) is None
    assert ctl.counts[AuthResult.BAD_MAC] == 5 and ctl.counts[AuthResult.OK] == 0


def test_no_session_frames_go_out_unsigned_and_are_not_accepted() -> None:
    plant = SecureEndpoint(os.urandom(16), CONTRACT, Role.PLANT)
    ctl = SecureEndpoint(os.urandom(16), CONTRACT, Role.CONTROLLER)
    msg = Encoder(CONTRACT).sensor(0, 0.0)
    assert plant.protect(msg) == (msg,)
    assert ctl.verify(msg) is None and ctl.counts[AuthResult.NO_SESSION] == 1


def test_truncated_freshness_survives_lost_frames_and_the_16_bit_wrap() -> None:
    ctl, plant, _ = _pair()
    enc = Encoder(CONTRACT)
    plant._session.tx_fv = 65530  # near the wrap of the 16 transmitted bits
    ctl._session.rx_fv[CONTRACT.frame_id("SENSOR")] = 65530
    for k in range(12):
        assert _receive(ctl, plant.protect(enc.sensor(k, 0.0))) is not None
    for _ in range(40000):  # frames the receiver never sees (fewer than 2^16)
        plant._session.tx_fv += 1
    assert _receive(ctl, plant.protect(enc.sensor(99, 0.0))) is not None
    assert ctl._session.rx_fv[CONTRACT.frame_id("SENSOR")] == 65530 + 12 + 40001


def test_observer_with_the_key_follows_the_session_and_verifies_both_directions() -> None:
    key = os.urandom(16)
    ctl = SecureEndpoint(key, CONTRACT, Role.CONTROLLER)
    plant = SecureEndpoint(key, CONTRACT, Role.PLANT)
    obs = SecureEndpoint(key, CONTRACT, Role.OBSERVER)
    queue = list(ctl.poll(0.0))
    while queue:
        frame = queue.pop(0)
        if frame.arbitration_id in obs.rx_ids:
            obs.handle(frame)
        for ep in (ctl, plant):
            if frame.arbitration_id in ep.rx_ids:
                queue.extend(ep.handle(frame))
    assert obs.established
    enc = Encoder(CONTRACT)
    assert _receive(obs, plant.protect(enc.sensor(0, 0.0))) is not None
    assert _receive(obs, ctl.protect(enc.damper_command(0, 0.1, 0.1, DamperMode.ACTIVE))) is not None
    assert obs.counts[AuthResult.OK] == 2


def test_open_endpoint_refuses_an_open_key_file(tmp_path: Path) -> None:
    path = tmp_path / "k"
    new_key_file(path)
    assert open_endpoint(path, CONTRACT, Role.PLANT).role is Role.PLANT
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match="0644"):
        open_endpoint(path, CONTRACT, Role.PLANT)


# ---- replay mode 2 of an authenticated log ----------------------------------------------------
def test_replay_mode_2_of_an_authenticated_log_needs_and_uses_the_key(tmp_path: Path) -> None:
    import uuid

    from controller.errors import ControllerOperationError
    from controller.replay import replay_through_controller

    key, other = tmp_path / "rig.key", tmp_path / "other.key"
    new_key_file(key)
    new_key_file(other)
    mcap = tmp_path / "auth.mcap"
    run = _mrhil("hil", "--bus", f"virtual:{uuid.uuid4().hex}", "--before", "1", "--duration", "2",
                 "--transient", "0.5", "--sensor-rate", "100", "--record", str(mcap), "--rerun", "none",
                 "--quiet", "--key", str(key))
    assert run.returncode == 0, run.stderr
    with pytest.raises(ControllerOperationError, match=r"authenticated frames.*--key"):
        replay_through_controller(mcap)
    report = replay_through_controller(mcap, key_file=key)
    assert report.identical and report.matched == report.recorded_commands == 300, report.summary()
    with pytest.raises(ControllerOperationError, match="no SENSOR frames"):
        replay_through_controller(mcap, key_file=other)  # nothing verifies under another key
