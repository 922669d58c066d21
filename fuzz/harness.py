"""The atheris entry point shared by ``fuzz_decoder.py``, ``fuzz_mcap.py`` and ``fuzz_formats.py``.

``run(name)`` instruments the code under test (``bridge``, ``controller``; coverage feedback for
libFuzzer), then fuzzes ``targets.TARGETS[name]`` with the libFuzzer options on the command line::

    .venv/bin/python fuzz/fuzz_decoder.py /tmp/new fuzz/corpus/decoder -max_total_time=15

The first corpus directory receives the new inputs libFuzzer keeps; pass a scratch directory first
so the committed corpus (``fuzz/corpus/<target>``) is only read. See ``fuzz/README.md``.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]


def run(name: str) -> None:
    """Fuzz target ``name`` until libFuzzer stops (time/run limit or a crash)."""
    import atheris

    # numba kernels cannot be compiled from instrumented bytecode: load them uninstrumented first
    import controller.estimator

    instrumented = ["bridge", "controller", "targets"]
    with atheris.instrument_imports(include=instrumented, exclude=["controller.estimator"]):
        import targets  # the target functions

        import bridge.codec  # their lazy imports, instrumented here
        import bridge.formats
        import bridge.mcap_log.reader
        import bridge.mcap_log.recover  # noqa: F401
        import controller.core  # noqa: F401

    target = targets.TARGETS[name]
    targets.contract()  # load the DBC before the first input (not part of any input's cost)

    def test_one_input(data: bytes) -> None:
        target(data)

    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()
