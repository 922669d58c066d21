"""`mrhil view`'s progress bar: messages read from the log, on stderr when it is a terminal (issue #13)."""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import pytest

from bridge.cli.view import progress_bar
from bridge.views_mcap import PROGRESS_EVERY, load_log
from tests.test_views import N, _write_log


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_load_log_reports_progress_up_to_the_log_message_count(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    _write_log(log)
    seen: list[tuple[int, int]] = []
    load_log(log, progress=lambda done, total: seen.append((done, total)))
    total = 2 * N + 3  # plant and controller states, 3 events (tests.test_views._write_log)
    assert seen[-1] == (total, total)
    assert [d for d, _ in seen[:-1]] == list(range(PROGRESS_EVERY, total + 1, PROGRESS_EVERY))
    assert all(t == total for _, t in seen)


def test_view_bar_only_on_a_terminal_and_not_with_no_progress(tmp_path: Path) -> None:
    on = argparse.Namespace(no_progress=False)
    off = argparse.Namespace(no_progress=True)
    assert progress_bar(on, io.StringIO())[0] is None  # not a terminal: no bar
    assert progress_bar(off, _Tty())[0] is None
    tty = _Tty()
    progress, close = progress_bar(on, tty)
    assert progress is not None
    progress(500, 1000)
    progress(1000, 1000)
    close()
    text = tty.getvalue()
    assert "mrhil view: reading" in text and "1.00k/1.00k" in text


def test_view_cli_accepts_no_progress(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bridge.cli import main

    log = tmp_path / "cli.mcap"
    _write_log(log)
    assert main(["view", str(log), "--out", str(tmp_path / "cli.rrd"), "--no-progress"]) == 0
    assert "mrhil view: reading" not in capsys.readouterr().err  # pytest's stderr is no terminal anyway
