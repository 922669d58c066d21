"""A new recording never truncates a ``PATH.part`` left by an earlier, killed run (issue #11)."""

from __future__ import annotations

from pathlib import Path

from bridge.mcap_log import LogReader, Recorder


def _record(path: Path, n: int) -> Recorder:
    with Recorder(path, None) as rec:
        for i in range(n):
            rec.plant_state(1_000_000 * (i + 1), step=i, y_m=0.0, z_mps=0.0, x_m=0.0, road_m=0.0, u1=0.0,
                            u2=0.0, fail_safe=False)
    return rec


def test_a_crashed_runs_part_file_is_kept_aside(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    leftover = b"\x89MCAP0\r\n" + bytes(range(256)) * 40  # what a killed writer leaves: no footer
    part = Path(str(log) + ".part")
    part.write_bytes(leftover)
    rec = _record(log, 10)
    kept = Path(str(part) + ".1")
    assert rec.kept_leftover == str(kept)
    assert kept.read_bytes() == leftover  # byte for byte: nothing of the earlier run lost
    with LogReader(log) as reader:  # and the new run is complete
        assert reader.complete
    # a second leftover goes to the next free name; the first one stays
    part.write_bytes(leftover[:100])
    rec2 = _record(log, 3)
    assert rec2.kept_leftover == str(part) + ".2"
    assert kept.read_bytes() == leftover and Path(str(part) + ".2").read_bytes() == leftover[:100]


def test_an_empty_part_file_is_simply_reused(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    Path(str(log) + ".part").write_bytes(b"")
    rec = _record(log, 2)
    assert rec.kept_leftover is None
    assert not list(tmp_path.glob("*.part.*"))
