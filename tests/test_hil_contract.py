"""``mrhil hil --config`` runs on the configuration's ``[contract]`` (issue #12, one configuration):
the ids a ``[contract.ids]`` table moves are the ids on the bus and in the MCAP, for the plant, the
controller and the recorder alike - not the packaged DBC's."""

from __future__ import annotations

import io
import json
import uuid
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

from bridge.cli import main
from bridge.contract import load_contract
from bridge.mcap_log import LogReader

PACKAGED = load_contract()
MOVED_SENSOR = 0x150  # SENSOR FL's id in the file (the packaged DBC's is another)
MOVED_CMD = 0x160


def test_hil_config_contract_ids_are_the_ids_on_the_bus(tmp_path: Path) -> None:
    assert PACKAGED.message("SENSOR", 0).frame_id != MOVED_SENSOR
    assert PACKAGED.message("DAMPER_CMD", 0).frame_id != MOVED_CMD
    car = tmp_path / "car.toml"
    car.write_text(f'[bus]\ninterface = "virtual"\nchannel = "ids-{uuid.uuid4().hex}"\n'
                   f'[contract]\nsensor_rate_hz = 100.0\n[contract.ids]\nSENSOR = {MOVED_SENSOR:#x}\n'
                   f'DAMPER_CMD = {MOVED_CMD:#x}\n', encoding="utf-8")
    mcap = tmp_path / "ids.mcap"
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main(["hil", "--config", str(car), "--before", "0", "--duration", "1.0", "--transient", "0.1",
                   "--record", str(mcap), "--rerun", "none", "--json", "--quiet"])
    assert rc == 0, err.getvalue()
    summary = json.loads(out.getvalue())
    ids: dict[int, int] = {}
    with LogReader(mcap) as reader:
        for _direction, frame in reader.frames():
            ids[frame.arbitration_id] = ids.get(frame.arbitration_id, 0) + 1
    assert ids.get(MOVED_SENSOR, 0) >= 90, ids  # 1 s at 100 Hz
    assert ids.get(MOVED_CMD, 0) >= 90, ids  # the controller answered on the moved id
    assert PACKAGED.message("SENSOR", 0).frame_id not in ids
    assert PACKAGED.message("DAMPER_CMD", 0).frame_id not in ids
    assert summary["sensor_rate_hz"] == 100.0
