"""Replay the saved fuzz corpus (fuzz/corpus/<target>/) through each target in the normal test lane.

The targets are those of the atheris harnesses (``fuzz/targets.py``): the frame decoder (+ the
controller core) must never raise and must count every frame; the MCAP reader/recovery and the
.log/.asc/.blf importer may only raise the package's typed errors (``bridge.errors.BridgeError``),
which the targets catch. Anything else propagates here and fails the test with the input's name,
and so does an input still running after 30 s (a reader that never finishes).
No atheris needed: this lane replays, the CI fuzz step (run.sh test) mutates.
"""

from __future__ import annotations

import importlib.util
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest
from matrix_plugin import FaultCase

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "fuzz" / "corpus"
MAX_CORPUS_BYTES = 2 * 2**20
INPUT_LIMIT_S = 30  # one input running longer is a hang (a reader stuck in a loop), reported as such


class InputHang(BaseException):
    """An input ran past INPUT_LIMIT_S (a BaseException: the code under test's ``except Exception``
    must not turn it into a typed error)."""


def _alarm(signum: int, frame: object) -> None:
    raise InputHang(f"still running after {INPUT_LIMIT_S} s")


def _targets() -> ModuleType:
    spec = importlib.util.spec_from_file_location("mrhil_fuzz_targets", ROOT / "fuzz" / "targets.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


TARGETS: dict[str, Callable[[bytes], None]] = _targets().TARGETS
INJECTED = {
    "decoder": "saved fuzz inputs as CAN frames (any id, flags, DLC, payload; CRC-fixed ones)",
    "mcap": "saved fuzz inputs as MCAP files (garbage, mutated and truncated logs)",
    "formats": "saved fuzz inputs as .log/.asc/.blf files",
}
EXPECTED = {
    "decoder": "Decoder.decode never raises, counts every frame; the controller core never raises",
    "mcap": "LogReader/recover raise only the typed LogError/BridgeError",
    "formats": "import_frames raises only the typed FormatError/BridgeError",
}


def _inputs(target: str) -> list[Path]:
    return sorted(p for p in (CORPUS / target).iterdir() if p.is_file() and not p.name.startswith("."))


def test_corpus_is_small_and_has_seeds_for_every_target() -> None:
    total = sum(p.stat().st_size for p in CORPUS.rglob("*") if p.is_file())
    assert total < MAX_CORPUS_BYTES, f"fuzz corpus is {total} bytes (limit {MAX_CORPUS_BYTES})"
    for target in TARGETS:
        names = [p.name for p in _inputs(target)]
        assert any(n.startswith("seed-") for n in names), f"no seed for target {target!r}"


@pytest.mark.parametrize("target", sorted(TARGETS))
def test_corpus_replays_without_untyped_errors(target: str, fault_case: FaultCase) -> None:
    fn = TARGETS[target]
    crashed: list[str] = []
    inputs = _inputs(target)
    previous = signal.signal(signal.SIGALRM, _alarm)
    try:
        for path in inputs:
            signal.alarm(INPUT_LIMIT_S)
            try:
                fn(path.read_bytes())
            except (Exception, InputHang) as err:  # untyped error, broken invariant or hang: name the input
                crashed.append(f"{path.name}: {type(err).__name__}: {err}"[:300])
            finally:
                signal.alarm(0)
    finally:
        signal.signal(signal.SIGALRM, previous)
    fault_case(f"fuzz corpus: {target}", INJECTED[target], EXPECTED[target],
               f"{len(inputs)} inputs replayed, {len(crashed)} untyped errors"
               + (f" (first: {crashed[0]})" if crashed else ""), "n/a (garbage input)")
    assert not crashed, "\n".join(crashed)
