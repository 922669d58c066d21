"""The command line a person can use (issue #13): defaults in every ``--help``, strict JSON out of every
command, output files with the process umask, a progress bar on ``hil``, ``tomli`` on Python < 3.11,
readable figures, and JSON (not Python repr) metadata in the logs.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import stat
import sys
import uuid
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from typing import Any

import pytest

from bridge.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("bridge", "controller", "plant_sim", "rig", "benchmarks")
# `mrhil view` belongs to another owner: only its options with an argparse default are checked
WEAK = {("view",)}


def strict_loads(text: str) -> Any:
    """json.loads that rejects NaN, Infinity and -Infinity (RFC 8259)."""
    def no_constant(name: str) -> None:
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=no_constant)


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


# ------------------------------------------------------------------------------------------ --help
def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...],
                                                                                      argparse.ArgumentParser]]:
    found = [(path, parser)]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                found.extend(_commands(child, (*path, name)))
    return found


def _help_blocks(text: str) -> dict[str, str]:
    """``{option string: its help block}`` parsed from a --help page."""
    blocks: dict[str, str] = {}
    current: list[str] | None = None
    for line in text.splitlines():
        m = re.match(r"^  (-[^\s,]+)((?:, -[^\s,]+)*)", line)
        if m:
            current = [line]
            names = [m.group(1), *re.findall(r"-[^\s,]+", m.group(2))]
            for n in names:
                blocks[n] = ""
            current_names = names
        elif current is not None and line.startswith("   "):
            current.append(line)
        else:
            current = None
            continue
        for n in current_names:
            blocks[n] = " ".join(current)
    return blocks


COMMANDS = [path for path, _ in _commands(build_parser()[0]) if path]


@pytest.mark.parametrize("path", COMMANDS, ids=lambda p: " ".join(p))
def test_every_help_page_shows_the_defaults(path: tuple[str, ...],
                                            capsys: pytest.CaptureFixture[str]) -> None:
    parser = dict(_commands(build_parser()[0]))[path]
    # one option of a required group must be given: it has no default to show
    chosen = {id(a) for g in parser._mutually_exclusive_groups if g.required for a in g._group_actions}
    with pytest.raises(SystemExit) as exc:
        main([*path, "--help"])
    assert exc.value.code == 0
    blocks = _help_blocks(capsys.readouterr().out)
    checked = 0
    for action in parser._actions:
        if (not action.option_strings or action.nargs == 0 or action.required or id(action) in chosen
                or action.help is argparse.SUPPRESS or isinstance(action, argparse._SubParsersAction)):
            continue
        if path in WEAK and action.default is None:
            continue
        block = blocks.get(action.option_strings[0])
        assert block is not None, f"{' '.join(path)} --help lists no {action.option_strings[0]}"
        assert "default" in block, f"mrhil {' '.join(path)} --help: {block.strip()!r} shows no default"
        if action.default not in (None, "") and "%(default)" not in (action.help or "") \
                and "default" not in (action.help or "").lower():
            assert str(action.default) in block, block  # the value itself, not only the word
        checked += 1
    if parser._actions and any(a.option_strings and a.nargs != 0 and not a.required for a in parser._actions
                               if a.help is not argparse.SUPPRESS):
        assert checked > 0


# ------------------------------------------------------------------------------------------ JSON
@pytest.fixture(scope="module")
def hil_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    folder = tmp_path_factory.mktemp("hil")
    mcap = folder / "run.mcap"
    rc, out, _ = _run(["hil", "--bus", f"virtual:{uuid.uuid4().hex}", "--before", "0", "--duration", "1",
                       "--transient", "0.2", "--record", str(mcap), "--rerun", "none", "--json", "--quiet"])
    assert rc == 0
    return mcap, strict_loads(out)


def test_hil_json_is_strict(hil_log: tuple[Path, dict[str, Any]]) -> None:
    _, summary = hil_log
    assert summary["segments"] and summary["mcap"]


def test_control_json_writes_null_not_nan() -> None:
    # no sensor frames: the latency figures are undefined (NaN inside), printed as null
    rc, out, _ = _run(["control", "--bus", f"virtual:{uuid.uuid4().hex}", "--duration", "0.2", "--json"])
    assert rc == 0
    doc = strict_loads(out)
    assert doc["latency_p50_us"] is None and doc["sensor_frames"] == 0


def test_replay_json_is_strict(hil_log: tuple[Path, dict[str, Any]]) -> None:
    mcap, _ = hil_log
    rc, out, _ = _run(["replay", str(mcap), "--controller", "--json"])
    assert rc == 0
    doc = strict_loads(out)
    assert doc["identical"] is True
    rc, out, _ = _run(["replay", str(mcap), "--controller", "--K2", "3.5", "--json"])
    assert rc == 0
    div = strict_loads(out)["first_divergence"]
    assert div["t_s"] >= 0.0 and div["sim_time_s"] is not None  # seconds, not epoch nanoseconds
    rc, text, _ = _run(["replay", str(mcap), "--controller", "--K2", "3.5"])
    assert rc == 0 and "s after the log start" in text and "simulated t = " in text
    assert not re.search(r"t = \d{10,}", text)  # no raw epoch nanoseconds
    rc, out, _ = _run(["replay", str(mcap), "--bus", f"virtual:{uuid.uuid4().hex}", "--speed", "0", "--json"])
    assert rc == 0
    assert strict_loads(out)["frames_sent"] > 0


def test_plant_json_and_its_metadata_are_strict(tmp_path: Path) -> None:
    from bridge.mcap_log import LogReader

    mcap = tmp_path / "plant.mcap"
    rc, out, _ = _run(["plant", "--bus", f"virtual:{uuid.uuid4().hex}", "--duration", "0.1", "--record",
                       str(mcap), "--json"])
    assert rc == 0
    assert strict_loads(out)["periods"] > 0
    with LogReader(mcap) as reader:
        plant = strict_loads(reader.run_metadata()["plant"])
    assert isinstance(plant, dict)  # JSON, not a Python repr
    assert plant["h"] == 0.001 and isinstance(plant["actuator"], dict)


def test_hil_metadata_is_strict_json_and_replays(hil_log: tuple[Path, dict[str, Any]]) -> None:
    import math

    from bridge.mcap_log import LogReader
    from controller.replay import replay_through_controller

    mcap, _ = hil_log
    with LogReader(mcap) as reader:
        meta = reader.run_metadata()
    for key in ("controller", "segments", "actuator"):
        strict_loads(meta[key])
    for value in meta.values():
        number = re.fullmatch(r"-?\d+(\.\d+)?([eE][+-]?\d+)?", value)
        if value[:1] in "{[" or value in ("true", "false", "null") or number:
            strict_loads(value)  # every JSON value of the record is strict
    # the controller's "off" rate limit (inf) survives the strict encoding
    assert strict_loads(meta["controller"])["rate_limit_a_per_s"] == "inf"
    assert math.isinf(replay_through_controller(mcap).config.rate_limit_a_per_s)


def test_analyze_classify_json_is_strict() -> None:
    rc, out, _ = _run(["analyze", "classify", "--t-end", "20", "--transient", "5", "--no-lyapunov",
                       "--no-separation", "--json"])
    assert rc == 0
    assert strict_loads(out)["class"]


def test_strict_json_helper() -> None:
    import numpy as np

    from bridge.strict_json import dumps

    text = dumps({"a": float("nan"), "b": [np.float64("inf"), np.float32(1.5)], "c": np.array([1.0, np.nan])})
    assert strict_loads(text) == {"a": None, "b": [None, 1.5], "c": [1.0, None]}


# ------------------------------------------------------------------------------------------ file modes
@pytest.fixture
def umask_022() -> Any:
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_output_files_get_the_umask_mode(tmp_path: Path, hil_log: tuple[Path, dict[str, Any]],
                                         umask_022: Any) -> None:
    mcap, _ = hil_log
    out = tmp_path / "export.log"
    assert _run(["record", "--export", str(mcap), "--out", str(out)])[0] == 0
    assert _mode(out) == 0o644
    npz = tmp_path / "sim.npz"
    assert _run(["simulate", "--t-end", "1", "--out", str(npz), "--no-progress"])[0] == 0
    assert _mode(npz) == 0o644
    from bridge.mcap_log import Recorder

    small = tmp_path / "small_chunks.mcap"
    with Recorder(small, None, chunk_size=2048) as rec:
        for i in range(300):
            rec.plant_state(1_000_000 * (i + 1), step=i, y_m=0.001 * i)
    cut = tmp_path / "cut.mcap"
    raw = small.read_bytes()
    cut.write_bytes(raw[: len(raw) // 2])
    fixed = tmp_path / "fixed.mcap"
    assert _run(["record", "--recover", str(cut), "--out", str(fixed)])[0] == 0
    assert _mode(fixed) == 0o644
    rrd = tmp_path / "view.rrd"
    assert _run(["view", str(mcap), "--out", str(rrd)])[0] == 0
    assert _mode(rrd) == 0o644
    os.umask(0o077)
    private = tmp_path / "private.log"
    assert _run(["record", "--export", str(mcap), "--out", str(private)])[0] == 0
    assert _mode(private) == 0o600  # the umask decides, not a fixed mode


# ------------------------------------------------------------------------------------------ progress
class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


class _Sink:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def plant_state(self, t_ns: int, **fields: Any) -> None:
        self.calls.append("plant_state")

    def frame(self, msg: Any, direction: str = "rx") -> None:
        self.calls.append("frame")

    dropped = 0


def test_progress_bar_counts_simulated_seconds() -> None:
    from rig.progress import ProgressSink, progress_enabled, sim_progress_bar

    assert progress_enabled(True, _Tty()) and not progress_enabled(True, io.StringIO())
    assert not progress_enabled(False, _Tty())
    screen = _Tty()
    bar = sim_progress_bar(10.0, screen)
    inner = _Sink()
    sink = ProgressSink(inner, bar, h_s=0.001)  # type: ignore[arg-type]
    for step in range(0, 5001, 10):
        sink.plant_state(0, step=step, y_m=0.0)
    sink.frame(object())
    assert inner.calls.count("plant_state") == 501 and inner.calls[-1] == "frame"
    assert bar.n == pytest.approx(5.0, abs=0.11)
    bar.refresh()
    assert "sim s" in screen.getvalue() and "10.0" in screen.getvalue()
    sink.close()


def test_hil_shows_its_bar_on_a_terminal(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    screen = _Tty()
    monkeypatch.setattr(sys, "stderr", screen)
    rc = main(["hil", "--bus", f"virtual:{uuid.uuid4().hex}", "--before", "1", "--duration", "2",
               "--record", str(tmp_path / "bar.mcap"), "--rerun", "none"])
    assert rc == 0
    text = screen.getvalue()
    assert "sim s" in text and "/3.0 sim s" in text  # before + duration, in simulated seconds
    assert re.search(r"\b[12]\.\d/3\.0 sim s", text)  # it moved while the run went on


def test_hil_shows_no_bar_off_a_terminal_and_quiet_is_quiet(tmp_path: Path) -> None:
    base = ["hil", "--bus", f"virtual:{uuid.uuid4().hex}", "--before", "0", "--duration", "0.5",
            "--record", str(tmp_path / "q.mcap"), "--rerun", "none"]
    rc, _, err = _run(base)
    assert rc == 0 and "mrhil hil:" in err and "sim s" not in err  # stderr is no terminal here
    rc, _, err = _run([*base, "--quiet"])
    assert rc == 0 and err == ""


# ------------------------------------------------------------------------------------------ tomli
def test_tomli_is_declared_and_every_tomllib_import_falls_back() -> None:
    text = (ROOT / "pyproject.toml").read_text()
    assert re.search(r'''"tomli>=2; python_version < '3\.11'"''', text)
    for package in SOURCES:
        for path in (ROOT / package).rglob("*.py"):
            src = path.read_text(encoding="utf-8")
            if re.search(r"^\s*import tomllib\b", src, re.M):
                assert "import tomli as tomllib" in src, f"{path} imports tomllib without the tomli fallback"


# ------------------------------------------------------------------------------------------ figures
def test_bifurcation_markers_are_visible_and_z_has_a_unit() -> None:
    pytest.importorskip("matplotlib")
    from plant_sim.analysis.bifurcation import bifurcation_figure

    results = [{"class": "period-1", "section_x": [0.01 * i], "section_z": [0.02 * i]} for i in range(5)]
    for coord in ("x", "z"):
        fig = bifurcation_figure("omega", [7.0 + 0.1 * i for i in range(5)], results, coord=coord)
        ax = fig.axes[0]
        dots = ax.collections[0]
        assert min(dots.get_sizes()) >= 2.0  # pt^2: at least ~2 px at 150 dpi, not one pixel
        assert "(m" in ax.get_ylabel()  # a unit on the section axis
        import matplotlib.pyplot as plt

        plt.close(fig)


def test_report_figures_label_z_with_its_unit() -> None:
    pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt
    import numpy as np

    from plant_sim.analysis.report_figs import Case, case_figure

    t = np.linspace(0, 10, 1001)
    c = Case("a", t, np.sin(t), np.sin(t), np.cos(t), np.sin(t[::100]), np.cos(t[::100]), 1.0, "period-1")
    fig = case_figure(c, "test")
    labels = [ax.get_ylabel() for ax in fig.axes]
    z_labels = [lab for lab in labels if lab.startswith("z")]
    assert z_labels and all("(m/s" in lab for lab in z_labels)
    assert min(fig.axes[2].collections[0].get_sizes()) >= 4.0
    plt.close(fig)


if sys.version_info < (3, 11):  # pragma: no cover - the project venv is 3.11+
    def test_tomli_installed_on_old_python() -> None:
        import tomli  # noqa: F401
