"""SIGTERM and SIGINT end every long-running command the same clean way (bridge.signals, issue #11):
the loop stops, the fail-safe command goes out (control, hil: the last DAMPER_CMD in the MCAP is
PASSIVE, with its STOPPED event), the MCAP is finalized (readable, summary and footer), the summary
is printed, and the exit status is 0 after SIGTERM (a service manager's normal stop), 130 after SIGINT.

Each command runs as a subprocess. Where it needs traffic on its virtual bus (``control``: a sensor;
``replay --bus``: a listener), a driver in the same subprocess provides it and prints ``LIVE`` on
stderr once the command answers; the test sends the signal after that line (or after the command's
own start line), never after a fixed sleep.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest
from mcap.reader import make_reader

from bridge.codec import DamperCommandFrame, Decoder
from bridge.contract import load_contract
from bridge.mcap_log import LogReader, Recorder
from bridge.signals import EXIT_SIGINT, EXIT_SIGTERM, StopSignals
from bridge.vocab import ControllerEventKind, DamperMode

CONTRACT = load_contract()
MRHIL = [sys.executable, "-m", "bridge"]
EXPECTED = {signal.SIGTERM: EXIT_SIGTERM, signal.SIGINT: EXIT_SIGINT}
SIGNALS = [pytest.param(signal.SIGTERM, id="SIGTERM"), pytest.param(signal.SIGINT, id="SIGINT")]

# a driver around the real CLI: sensor frames at 100 Hz on the command's virtual bus, LIVE on stderr at
# the first DAMPER_CMD that answers one (mode "sensor"), or at the first frame seen (mode "listen")
DRIVER = textwrap.dedent("""
    import sys, threading, time
    from bridge.bus import open_bus
    from bridge.cli import main
    from bridge.codec import DamperCommandFrame, Decoder, Encoder
    from bridge.contract import load_contract

    mode, spec, argv = sys.argv[1], sys.argv[2], sys.argv[3:]
    contract = load_contract()

    def drive():
        bus = open_bus(spec, contract=contract)
        enc, dec, k, live = Encoder(contract, corner=0), Decoder(contract), 0, False
        while True:
            if mode == "sensor":
                bus.send(enc.sensor(k % 65536, 0.0, 0.0))
                k += 1
            t_end = time.monotonic() + 0.01
            while time.monotonic() < t_end:
                msg = bus.recv(0.005)
                if msg is None or live:
                    continue
                if mode == "listen" or isinstance(dec.decode(msg)[1], DamperCommandFrame):
                    live = True
                    print("LIVE", file=sys.stderr, flush=True)

    threading.Thread(target=drive, daemon=True).start()
    sys.exit(main(argv))
""")


class Run:
    """A command as a subprocess; stderr and stdout are collected by threads (no pipe ever blocks)."""

    def __init__(self, argv: list[str], cwd: Path) -> None:
        import threading

        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     cwd=cwd, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.out: list[str] = []
        self.err: list[str] = []
        self._threads = [threading.Thread(target=self._pump, args=(s, buf), daemon=True)
                         for s, buf in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))]
        for t in self._threads:
            t.start()

    @staticmethod
    def _pump(stream: object, buf: list[str]) -> None:
        for line in stream:  # type: ignore[attr-defined]
            buf.append(line)

    def wait_for(self, cond: object, what: str, timeout_s: float = 240.0) -> None:
        """Poll ``cond()`` until true; fail naming ``what`` (and the output so far) on timeout or exit."""
        t_end = time.monotonic() + timeout_s
        while not cond():  # type: ignore[operator]
            assert self.proc.poll() is None, f"exited {self.proc.returncode} before {what}: {self.text()}"
            assert time.monotonic() < t_end, f"no {what} within {timeout_s} s: {self.text()}"
            time.sleep(0.05)

    def line(self, text: str) -> bool:
        return any(text in line for line in self.out + self.err)

    def stop(self, sig: int, timeout_s: float = 120.0) -> int:
        self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"did not stop within {timeout_s} s after {sig!r}: {self.text()}") from None
        for t in self._threads:
            t.join(timeout=10)
        return rc

    def text(self) -> str:
        return "".join(self.out) + "\n--- stderr ---\n" + "".join(self.err)


def _complete(path: Path) -> None:
    """``path`` is a finished MCAP: no .part beside it, summary and footer readable, our reader agrees."""
    assert path.is_file(), f"{path} missing"
    assert not Path(str(path) + ".part").exists()
    with open(path, "rb") as fh:
        assert make_reader(fh).get_summary() is not None
    with LogReader(path) as reader:
        assert reader.complete


def _last_command_is_fail_safe(path: Path) -> None:
    """The last DAMPER_CMD of corner 0 in ``path`` (either direction) is PASSIVE, and a STOPPED event
    echoing its counter was recorded."""
    cmd_id = CONTRACT.frame_id("DAMPER_CMD", corner=0)
    last: DamperCommandFrame | None = None
    with LogReader(path) as reader:
        frames = sorted((m.timestamp, m) for _, m in reader.frames() if m.arbitration_id == cmd_id)
        assert frames, "no DAMPER_CMD recorded"
        decoded = Decoder(CONTRACT).decode(frames[-1][1])[1]
        assert isinstance(decoded, DamperCommandFrame)
        last = decoded
        stops = list(reader.controller_events([ControllerEventKind.STOPPED]))
    assert last.mode is DamperMode.PASSIVE, last
    assert [e.counter for e in stops] == [last.counter_echo]


@pytest.mark.parametrize("sig", SIGNALS)
def test_control_stops_cleanly_with_the_fail_safe_last(tmp_path: Path, sig: int) -> None:
    spec = f"virtual:sig-{uuid.uuid4().hex[:8]}"
    log = tmp_path / "control.mcap"
    run = Run([sys.executable, "-c", DRIVER, "sensor", spec, "control", "--bus", spec, "--sensor-rate", "100",
               "--record", str(log)], tmp_path)
    run.wait_for(lambda: run.line("LIVE"), "a command answering a sensor frame")
    assert run.stop(sig) == EXPECTED[sig], run.text()
    out = "".join(run.out)
    assert "controller:" in out and "final state" in out, run.text()  # the summary
    assert f"stopped by {signal.Signals(sig).name}" in out and f"wrote {log}" in out, run.text()
    _complete(log)
    _last_command_is_fail_safe(log)


@pytest.mark.parametrize("sig", SIGNALS)
def test_hil_stops_cleanly_with_summary_and_the_fail_safe_last(tmp_path: Path, sig: int) -> None:
    log = tmp_path / "hil.mcap"
    run = Run([*MRHIL, "hil", "--before", "60", "--duration", "60", "--record", str(log), "--rerun", "none",
               "--no-progress"], tmp_path)
    part = Path(str(log) + ".part")
    # live: the first segment runs and the log grows past its header (the DBC attachment, ~65 kB)
    run.wait_for(lambda: run.line("segment before") and part.exists() and part.stat().st_size > 150_000,
                 "the run's log growing")
    assert run.stop(sig) == EXPECTED[sig], run.text()
    out = "".join(run.out)
    assert "MCAP:" in out and "latency" in out, run.text()  # the summary
    assert f"stopped by {signal.Signals(sig).name}" in out, run.text()
    _complete(log)
    _last_command_is_fail_safe(log)


@pytest.mark.parametrize("sig", SIGNALS)
def test_plant_stops_cleanly(tmp_path: Path, sig: int) -> None:
    log = tmp_path / "plant.mcap"
    run = Run([*MRHIL, "plant", "--bus", f"virtual:{uuid.uuid4().hex[:8]}", "--record", str(log)], tmp_path)
    part = Path(str(log) + ".part")
    run.wait_for(lambda: part.exists() and part.stat().st_size > 150_000, "the plant's log growing")
    assert run.stop(sig) == EXPECTED[sig], run.text()
    out = "".join(run.out)
    assert "mrhil plant:" in out and "periods" in out, run.text()
    assert f"stopped by {signal.Signals(sig).name}" in out and f"wrote {log}" in out, run.text()
    _complete(log)


@pytest.mark.parametrize("sig", SIGNALS)
def test_record_stops_cleanly(tmp_path: Path, sig: int) -> None:
    log = tmp_path / "rec.mcap"
    run = Run([*MRHIL, "record", "--bus", f"virtual:{uuid.uuid4().hex[:8]}", "--out", str(log)], tmp_path)
    run.wait_for(lambda: run.line("recording"), "the start line")
    assert run.stop(sig) == EXPECTED[sig], run.text()
    out = "".join(run.out)
    assert "recorded 0 frames" in out and f"stopped by {signal.Signals(sig).name}" in out, run.text()
    assert f"wrote {log}" in out, run.text()
    _complete(log)


def _long_log(path: Path, seconds: float = 60.0, rate_hz: float = 50.0) -> None:
    from bridge.codec import Encoder

    enc = Encoder(CONTRACT, corner=0)
    t0 = 1_700_000_000.0
    with Recorder(path, CONTRACT, blocking=True) as rec:
        for k in range(int(seconds * rate_hz)):
            msg = enc.sensor(k % 65536, 0.0, 0.0)
            msg.timestamp = t0 + k / rate_hz
            rec.frame(msg, "rx")


@pytest.mark.parametrize("sig", SIGNALS)
def test_replay_onto_a_bus_stops_cleanly(tmp_path: Path, sig: int) -> None:
    log = tmp_path / "long.mcap"
    _long_log(log)
    spec = f"virtual:rp-{uuid.uuid4().hex[:8]}"
    run = Run([sys.executable, "-c", DRIVER, "listen", spec, "replay", str(log), "--bus", spec], tmp_path)
    run.wait_for(lambda: run.line("LIVE"), "the first replayed frame")
    t_signal = time.monotonic()
    assert run.stop(sig) == EXPECTED[sig], run.text()
    assert time.monotonic() - t_signal < 30  # not at the end of the 60 s log
    out = "".join(run.out)
    assert "replayed" in out and "stopped early" in out, run.text()
    assert f"stopped by {signal.Signals(sig).name}" in out, run.text()


@pytest.mark.parametrize("sig", SIGNALS)
def test_view_web_stops_cleanly(tmp_path: Path, sig: int) -> None:
    import socket

    log = tmp_path / "w.mcap"
    _long_log(log, seconds=1.0)
    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    run = Run([*MRHIL, "view", str(log), "--web", "--web-port", str(ports[0]), "--grpc-port", str(ports[1])],
              tmp_path)
    run.wait_for(lambda: run.line("Ctrl-C stops it"), "the viewer's URL")
    assert run.stop(sig) == EXPECTED[sig], run.text()
    assert f"stopped by {signal.Signals(sig).name}" in "".join(run.out), run.text()


def test_stop_signals_in_process() -> None:
    """The helper itself: the first signal sets the event and names itself; a second raises
    KeyboardInterrupt; the previous handlers come back; exit codes 0 / 130; a failure code wins."""
    before = signal.getsignal(signal.SIGTERM)
    with StopSignals("t") as stop:
        assert not stop.stopped and stop.exit_code() == 0
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.event.wait(5.0) and stop.name == "SIGTERM" and stop.note() == "t: stopped by SIGTERM"
        assert stop.exit_code() == EXIT_SIGTERM and stop.exit_code(1) == 1
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)
    assert signal.getsignal(signal.SIGTERM) is before
    with StopSignals("t") as stop:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.event.wait(5.0) and stop.exit_code() == EXIT_SIGINT
