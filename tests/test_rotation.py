"""MCAP rotation (bridge.mcap_log.rotate): split files, each complete with the DBC, concatenated equal
to one unsplit recording - of a synthetic stream and of the same lockstep HIL run."""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest

from bridge.codec import Decoder, Encoder
from bridge.contract import load_contract
from bridge.mcap_log import LogInitializationError, LogReader, Recorder
from bridge.mcap_log.rotate import RotatingRecorder, part_path, recording_files, rotation_metadata
from bridge.mcap_log.timebase import TimeBase

Row = tuple[str, int, bytes]


def _rows(paths: list[Path]) -> list[Row]:
    """Every message of the files as (topic, log time, serialised payload), in file order."""
    from mcap.reader import make_reader

    out: list[Row] = []
    for p in paths:
        with open(p, "rb") as f:
            for _schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
                out.append((channel.topic, msg.log_time, bytes(msg.data)))
    return out


def _feed(rec: Recorder, n: int) -> None:
    """A deterministic stream: per sample k a SENSOR frame (raw + decoded), a controller state, a
    DAMPER_CMD frame and a plant state, stamped on a fixed wall clock."""
    contract = load_contract()
    enc = Encoder(contract, corner=0)
    cenc = Encoder(contract, corner=0)
    dec = Decoder(contract)
    t0 = 1_700_000_000_000_000_000
    for k in range(n):
        t_ns = t0 + k * 10_000_000
        msg = enc.sensor(k % 65536, 0.001 * (k % 97), 0.01)
        msg.timestamp = t_ns / 1e9
        _rej, frame = dec.decode(msg)
        rec.sensor(t_ns, frame)
        rec.frame(msg, "rx")
        rec.controller_state(t_ns + 1000, counter=k % 65536, y_m=0.001 * k, corner=0)
        cmd = cenc.damper_command(k % 65536, 0.5, -0.5, enc_mode())
        cmd.timestamp = (t_ns + 2000) / 1e9
        rec.frame(cmd, "tx")
        rec.plant_state(
            t_ns + 3000, step=10 * (k + 1), y_m=0.001 * k, sim_time_ns=(k + 1) * 10_000_000, corner=0
        )
        if k % 500 == 0:
            rec.event(t_ns, "info", "test", f"sample {k}")


def enc_mode():
    from bridge.vocab import DamperMode

    return DamperMode.ACTIVE


def _recorder(cls: type[Recorder], path: Path, **kw: object) -> Recorder:
    base = TimeBase.lockstep(10_000_000, load_contract().counter_modulo("SENSOR"))
    return cls(
        path, load_contract(), {"run": "rotation test"}, time_base=base, blocking=True, chunk_size=4096, **kw
    )  # type: ignore[arg-type]


def test_split_files_concatenated_equal_the_unsplit_recording(tmp_path: Path) -> None:
    n = 6000
    whole = tmp_path / "whole.mcap"
    with _recorder(Recorder, whole) as rec:
        _feed(rec, n)
    split = tmp_path / "split.mcap"
    rot = _recorder(RotatingRecorder, split, rotate_bytes=40_000)
    assert isinstance(rot, RotatingRecorder)
    with rot:
        _feed(rot, n)
    files = recording_files(split)
    assert files == rot.files
    assert len(files) >= 4, files
    assert not split.exists() and not list(tmp_path.glob("*.part"))
    ref = _rows([whole])
    got = _rows(files)
    assert len(got) == len(ref) == rot.written
    # no message lost or duplicated at a boundary, and the log times are those of the unsplit log
    assert sorted(got) == sorted(ref)
    assert got == ref  # one queue, one writer: even the order is the same
    for i, f in enumerate(files):
        with LogReader(f) as r:
            assert r.complete, f
            assert r.dbc_text() == load_contract().dbc_text
            meta = r.run_metadata()
            assert meta["run"] == "rotation test"
            rot_meta = rotation_metadata(meta)
            assert rot_meta is not None and rot_meta["index"] == i and rot_meta["first"] == files[0].name
            assert sum(r.topics().values()) > 0


def test_rotation_by_time_and_old_parts_removed(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    stale = part_path(path, 7)
    stale.write_bytes(b"old")
    rec = RotatingRecorder(path, None, rotate_s=0.05)
    t0 = time.time()
    for i in range(40):
        rec.frame(can.Message(timestamp=t0 + i, arbitration_id=0x100, data=bytes([i])), "rx")
        time.sleep(0.01)
    rec.close()
    assert not stale.exists()
    assert len(rec.files) >= 3
    frames = [bytes(m.data) for f in rec.files for _d, m in LogReader(f).frames()]
    assert frames == [bytes([i]) for i in range(40)]


@pytest.mark.parametrize(
    ("kw", "text"),
    [
        ({"rotate_bytes": 100}, "rotate_bytes"),
        ({"rotate_s": 0.0}, "rotate_s"),
        ({"rotate_s": float("inf")}, "rotate_s"),
    ],
)
def test_bad_limits_are_named(tmp_path: Path, kw: dict[str, float], text: str) -> None:
    with pytest.raises(LogInitializationError, match=text):
        RotatingRecorder(tmp_path / "x.mcap", None, **kw)  # type: ignore[arg-type]
    assert not list(tmp_path.iterdir())


def _deterministic(paths: list[Path]) -> list[tuple[str, int, bytes]]:
    """Of a lockstep run's files, in file order: the SENSOR and DAMPER_CMD frames (topic, log time =
    simulated time, id + payload) and the plant states (their payload less the wall-clock stamp)."""
    from bridge.mcap_log import schemas as S

    contract = load_contract()
    ids = {contract.frame_id(k, c) for k in ("SENSOR", "DAMPER_CMD") for c in range(4)}
    out: list[tuple[str, int, bytes]] = []
    for p in paths:
        with LogReader(p) as r:
            for m in r.messages(topics=[S.TOPIC_CAN_RX, S.TOPIC_PLANT]):
                msg = m.message
                if m.topic == S.TOPIC_CAN_RX:
                    if msg.id in ids:
                        out.append((m.topic, m.log_time_ns, msg.id.to_bytes(4, "little") + bytes(msg.data)))
                else:
                    msg.timestamp_ns = 0
                    out.append((m.topic, m.log_time_ns, msg.SerializeToString()))
    return out


def test_a_rotated_lockstep_run_equals_the_unsplit_run(tmp_path: Path) -> None:
    import uuid

    from controller.config import ControllerConfig
    from plant_sim.model import SuspensionParams
    from plant_sim.node import PlantConfig
    from rig.config import HilConfig
    from rig.run import run_hil

    def cfg(record: Path, rotate: int | None) -> HilConfig:
        plant = PlantConfig(
            params=SuspensionParams().replace(q1=0.98, q2=0.98, omega=7.78), publish_velocity=True
        )
        return HilConfig(
            plant=plant,
            controller=ControllerConfig(K2=2.0),
            bus=f"virtual:rot-{uuid.uuid4().hex[:8]}",
            before_s=1.0,
            duration_s=3.0,
            transient_s=0.5,
            record=str(record),
            rerun="none",
            corners=(0, 1, 2, 3),
            rotate_bytes=rotate,
        )

    whole = tmp_path / "whole.mcap"
    run_hil(cfg(whole, None))
    split = tmp_path / "split.mcap"
    summary = run_hil(cfg(split, 60_000))
    files = recording_files(split)
    assert len(files) >= 3, files
    assert summary["mcap_files"] == [str(f) for f in files]
    ref = _deterministic([whole])
    got = _deterministic(files)
    assert len(ref) == 400 * 4 * 3  # 400 periods x 4 corners x (sensor, command, plant state)
    assert sorted(got) == sorted(ref)  # no frame lost or duplicated at a boundary
    assert len(set(got)) == len(got)
    for f in files:
        with LogReader(f) as r:
            assert r.complete and r.dbc_text() == load_contract().dbc_text
    # the summary read the split recording: every corner classified from its own states
    assert set(summary["corners"]) == {"FL", "FR", "RL", "RR"}
    assert summary["corners"]["RR"]["segments"][-1]["stats"]["n"] > 0
