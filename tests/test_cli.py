"""The ``mrhil`` dispatcher: help, version, usage errors, and that every subcommand imports."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import entry_points, version
from pathlib import Path

import pytest

from bridge.cli import GROUP, build_parser, main

ROOT = Path(__file__).resolve().parent.parent


def mrhil(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "bridge", *args], capture_output=True, text=True, cwd=cwd, timeout=120
    )


def installed_commands() -> dict[str, str]:
    return {ep.name: ep.value for ep in entry_points(group=GROUP)}


def declared_commands() -> dict[str, str]:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # as controller.config does: the backport on 3.10
        import tomli as tomllib
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return dict(pyproject["project"]["entry-points"][GROUP])


def test_help_lists_every_declared_command() -> None:
    proc = mrhil("--help")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: mrhil")
    assert installed_commands(), f"no {GROUP} entry points installed: pip install -e ."
    for name in installed_commands():
        assert f"    {name} " in proc.stdout or f"    {name}\n" in proc.stdout, name


def test_version_matches_distribution_metadata() -> None:
    proc = mrhil("--version")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"mrhil {version('mrhil')}"


def test_unknown_option_exits_2_and_names_it() -> None:
    proc = mrhil("--no-such-option-xyz")
    assert proc.returncode == 2
    assert "--no-such-option-xyz" in proc.stderr


def test_unknown_command_exits_2_and_names_it() -> None:
    proc = mrhil("frobnicate")
    assert proc.returncode == 2
    assert "frobnicate" in proc.stderr


def test_no_command_prints_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "usage: mrhil" in capsys.readouterr().out


def test_installed_entry_points_match_pyproject() -> None:
    # A stale editable install (pyproject changed, no reinstall) shows up here, not as a mystery.
    assert installed_commands() == declared_commands(), "reinstall: pip install -e ."


def test_every_subcommand_imports() -> None:
    _, broken = build_parser()
    assert broken == {}, f"subcommands that fail to import: {broken}"
    assert "(unavailable" not in mrhil("--help").stdout


@pytest.mark.parametrize(
    ("args", "offending"),
    [
        (("vcan", "run", "--timeout", "soon", "--", "true"), "soon"),
        (("vcan", "run", "--timeout", "-3", "--", "true"), "-3"),
        (("vcan", "run", "--memory", "lots", "--", "true"), "lots"),
        (("bench", "no_such_benchmark_xyz"), "no_such_benchmark_xyz"),
        (("hil", "--bus", "nosuch:thing"), "nosuch"),
        (("control", "--bus", "virtual"), "'virtual'"),
        (("plant", "--bus", "virtual:x,bitrate"), "bitrate"),
        (("record", "--bus", "nosuch:x", "--out", "never.mcap"), "nosuch"),
        (("simulate", "--q", "1.5"), "1.5"),
        (("hil", "--sensor-rate", "333"), "333"),
    ],
)
def test_bad_values_exit_2_and_name_the_value(
    args: tuple[str, ...], offending: str, tmp_path: Path
) -> None:
    proc = mrhil(*args, cwd=ROOT if args[0] == "bench" else tmp_path)  # keep runs out of the checkout
    assert proc.returncode == 2, proc.stderr
    assert offending in proc.stderr
    assert "Traceback" not in proc.stderr
    if args[0] != "bench":
        assert not any(tmp_path.iterdir()), "a rejected command must not write anything"


def test_vcan_run_without_command_is_a_usage_error() -> None:
    proc = mrhil("vcan", "run")
    assert proc.returncode == 2
    assert "no command given" in proc.stderr


def test_bench_lists_runs_and_reports_failures(tmp_path: Path) -> None:
    bench = tmp_path / "benchmarks"
    bench.mkdir()
    (bench / "fine.py").write_text('"""Prints a figure."""\nprint("figure 42")\n')
    (bench / "broken.py").write_text('"""Always fails."""\nraise SystemExit(3)\n')
    (bench / "_helper.py").write_text("")
    listing = mrhil("bench", "--root", str(tmp_path))
    assert listing.returncode == 0, listing.stderr
    assert listing.stdout.split("\n")[0].split() == ["broken", "Always", "fails."]
    assert listing.stdout.split("\n")[1].split() == ["fine", "Prints", "a", "figure."]
    assert "_helper" not in listing.stdout
    ok = mrhil("bench", "--root", str(tmp_path), "fine")
    assert ok.returncode == 0, ok.stderr
    assert "figure 42" in ok.stdout
    bad = mrhil("bench", "--root", str(tmp_path), "fine", "broken")
    assert bad.returncode == 1
    assert "failed: broken" in bad.stderr


def test_bench_outside_a_checkout_says_so(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from bridge.cli import CommandError, bench

    monkeypatch.setattr(bench, "BENCH_DIR", "no-such-benchmarks-dir")
    with pytest.raises(CommandError, match="inside a mrhil checkout"):
        bench.find_root(tmp_path)
