"""``[record] rotate_bytes`` / ``rotate_s`` reach ``mrhil record`` and ``mrhil control`` (issue #12):
the log of a ``--config`` run is split as the file says, ``--rotate-mb`` / ``--rotate-s`` win over
it, every frame recorded is in exactly one file, and a bad limit is an error naming the value
before anything is opened or written."""

from __future__ import annotations

import io
import re
import uuid
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest
from doctor_traffic import SensorSource

from bridge.cli import main
from bridge.contract import load_contract
from bridge.mcap_log import LogReader
from bridge.mcap_log.rotate import recording_files, rotation_metadata

CONTRACT = load_contract()
RATE_HZ = 1000.0 / CONTRACT.message("SENSOR", 0).cycle_time_ms
LIMIT = 4096  # bytes: the smallest limit; the DBC attachment alone is larger, so a split comes soon


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def _car(tmp_path: Path, record: str) -> tuple[Path, str]:
    channel = f"rot-{uuid.uuid4().hex[:8]}"
    f = tmp_path / "car.toml"
    f.write_text(f'[bus]\ninterface = "virtual"\nchannel = "{channel}"\n'
                 f'[record]\npath = "log.mcap"\n{record}')
    return f, f"virtual:{channel}"


def _files(tmp_path: Path) -> list[tuple[Path, dict, int]]:
    """(file, its rotation metadata, its raw frames) of every file of ``log.mcap``, in order."""
    out = []
    for p in recording_files(tmp_path / "log.mcap"):
        with LogReader(p) as log:
            rot = rotation_metadata(log.run_metadata())
            frames = sum(1 for _ in log.frames())
        out.append((p, rot, frames))
    return out


def test_record_splits_as_the_config_says(tmp_path: Path) -> None:
    car, spec = _car(tmp_path, f"rotate_bytes = {LIMIT}\n")
    with SensorSource(spec, CONTRACT, RATE_HZ) as src:
        rc, out, err = _run(["record", "--config", str(car), "--duration", "1.0"])
    assert rc == 0, err
    assert src.sent > 0
    files = _files(tmp_path)
    assert len(files) >= 2, files
    for i, (_, rot, _) in enumerate(files):
        assert rot is not None and rot["index"] == i and rot["rotate_bytes"] == LIMIT
    recorded = int(re.search(r"recorded (\d+) frames", out).group(1))  # type: ignore[union-attr]
    assert recorded > 0 and sum(n for *_, n in files) == recorded  # none lost or doubled at a split


def test_record_flag_wins_over_the_config(tmp_path: Path) -> None:
    car, spec = _car(tmp_path, f"rotate_bytes = {LIMIT}\n")
    with SensorSource(spec, CONTRACT, RATE_HZ):
        rc, _, err = _run(["record", "--config", str(car), "--duration", "0.5", "--rotate-mb", "1000"])
    assert rc == 0, err
    files = _files(tmp_path)
    assert len(files) == 1 and files[0][1]["rotate_bytes"] == 1_000_000_000, files


def test_record_rotates_by_time_from_the_flag_without_a_config(tmp_path: Path) -> None:
    spec = f"virtual:rot-{uuid.uuid4().hex[:8]}"
    with SensorSource(spec, CONTRACT, RATE_HZ):
        rc, _, err = _run(["record", "--bus", spec, "--out", str(tmp_path / "log.mcap"), "--duration", "1.2",
                           "--rotate-s", "0.3"])
    assert rc == 0, err
    files = _files(tmp_path)
    assert len(files) >= 2 and all(rot["rotate_s"] == 0.3 for _, rot, _ in files), files


def test_control_splits_as_the_config_says(tmp_path: Path) -> None:
    car, spec = _car(tmp_path, f"rotate_bytes = {LIMIT}\n")
    with SensorSource(spec, CONTRACT, RATE_HZ) as src:
        rc, _, err = _run(["control", "--config", str(car), "--duration", "1.0"])
    assert rc == 0, err
    assert src.sent > 0
    files = _files(tmp_path)
    assert len(files) >= 2, files
    assert all(rot["rotate_bytes"] == LIMIT for _, rot, _ in files)
    assert sum(n for *_, n in files) > 0


@pytest.mark.parametrize("command", [["record", "--duration", "0.1"], ["control", "--duration", "0.1"]])
@pytest.mark.parametrize("record, needles", [
    ("rotate_bytes = 100\n", ("record.rotate_bytes", "100")),
    ("rotate_s = 0.0\n", ("record.rotate_s", "0")),
    ("rotate_s = -inf\n", ("record.rotate_s", "-inf")),
])
def test_bad_rotation_in_the_config_exits_2_naming_it(tmp_path: Path, command: list[str], record: str,
                                                      needles: tuple[str, ...]) -> None:
    car, _ = _car(tmp_path, record)
    rc, _, err = _run([command[0], "--config", str(car), *command[1:]])
    assert rc == 2 and all(n in err for n in needles), err
    assert recording_files(tmp_path / "log.mcap") == [] and not list(tmp_path.glob("*.part"))


@pytest.mark.parametrize("flag, value", [("--rotate-mb", "-1"), ("--rotate-s", "nan"), ("--rotate-s", "0")])
def test_bad_rotation_flag_exits_2_naming_it(tmp_path: Path, flag: str, value: str) -> None:
    car, _ = _car(tmp_path, "")
    rc, _, err = _run(["record", "--config", str(car), "--duration", "0.1", flag, value])
    assert rc == 2 and flag in err and value in err, err
    assert recording_files(tmp_path / "log.mcap") == []
