"""A SENSOR frame source for the doctor tests: valid frames at a rate, optionally with a bad CRC.

Pacing catches up (each wake-up sends every frame due by now), so the average rate holds on a loaded
host or a 1-CPU VM whose sleeps overshoot; the frames come from ``bridge.codec.Encoder``.

:class:`ProcessSensorSource` sends from a child process (this file run as a script) with the frames
encoded before it starts: on a slow 1-CPU VM a source thread sharing the GIL with the process under
test cannot hold 1 kHz (CI measured 748 Hz), which says nothing about the process under test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

from bridge.bus import open_bus, send
from bridge.contract import Contract


class SensorSource:
    """Sends corner ``corner``'s SENSOR frames on ``spec`` at ``rate_hz`` from a thread.

    ``corrupt_crc``: flip the E2E CRC byte of every frame (the decoder rejects them BAD_CRC).
    ``sent``: frames sent so far.
    """

    def __init__(self, spec: str, contract: Contract, rate_hz: float, *, corner: int = 0,
                 corrupt_crc: bool = False) -> None:
        from bridge.codec import Encoder

        self.bus: can.BusABC = open_bus(spec, contract=contract, kinds=())
        self.encoder = Encoder(contract, corner=corner)
        self.rate_hz = rate_hz
        self.corrupt_crc = corrupt_crc
        self.sent = 0
        self.failed = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sensor-source", daemon=True)

    def __enter__(self) -> SensorSource:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.bus.shutdown()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set():
            due = int((time.monotonic() - t0) * self.rate_hz) + 1
            while self.sent < due:
                msg = self.encoder.sensor(self.sent, 0.0, 0.0)  # at rest: plausible to any controller
                if self.corrupt_crc:
                    msg.data[0] ^= 0xFF
                if send(self.bus, msg, timeout=0.05) is None:
                    self.sent += 1
                else:
                    self.failed += 1
                    break
            time.sleep(0.001)


class SecureSensorSource(SensorSource):
    """:class:`SensorSource` behind SecOC: every ``handshake_every_s`` it runs a new session handshake
    between a (new) controller and the plant endpoint of ``key_file`` (every handshake frame goes on
    the bus, for an observer that starts listening at any time to follow), and sends each SENSOR frame
    behind its authenticator.
    ``forge``: corrupt every authenticator's MAC (the observer counts BAD_MAC)."""

    def __init__(self, spec: str, contract: Contract, rate_hz: float, key_file: str, *,
                 handshake_every_s: float = 0.2, forge: bool = False) -> None:
        from bridge.secoc import open_endpoint

        super().__init__(spec, contract, rate_hz)
        self._open = lambda role: open_endpoint(key_file, contract, role, 0)
        self.handshake_every_s = handshake_every_s
        self.forge = forge

    def _handshake(self) -> None:
        from bridge.secoc import Role

        self.controller = self._open(Role.CONTROLLER)  # a controller (re)started: a new session
        frames = list(self.controller.poll(time.monotonic()))  # HELLO
        while frames:
            msg = frames.pop(0)
            assert send(self.bus, msg, timeout=0.05) is None
            for ep in (self.plant, self.controller):
                if msg.arbitration_id in ep.rx_ids:
                    frames += ep.handle(msg)
        assert self.plant.established and self.controller.established

    def _run(self) -> None:
        from bridge.secoc import Role

        self.plant = self._open(Role.PLANT)
        t0 = time.monotonic()
        next_handshake = t0
        while not self._stop.is_set():
            if time.monotonic() >= next_handshake:
                self._handshake()
                next_handshake += self.handshake_every_s
            due = int((time.monotonic() - t0) * self.rate_hz) + 1
            while self.sent < due:
                msg = self.encoder.sensor(self.sent, 0.0, 0.0)
                for frame in self.plant.protect(msg):
                    if self.forge and frame is not msg:
                        frame.data[7] ^= 0xFF
                    send(self.bus, frame, timeout=0.05)
                self.sent += 1
            time.sleep(0.001)


class ProcessSensorSource:
    """:class:`SensorSource`'s frames from a separate process (for a bus other processes can see:
    socketcan, udp_multicast). After the context exits: ``sent``, the frames the child sent, and
    ``lags``, when it ran more than 5 ms behind its schedule (a starved host), see :meth:`max_lag_s`.

    The child encodes ``prepare_s`` seconds of frames before it reports ready (sample counters
    continue past them, encoded on the fly), then sends them paced with catch-up until stdin closes,
    at nice -15 where it may (root): it stands for a separate ECU, which no host load can slow.
    """

    def __init__(self, spec: str, rate_hz: float, *, corner: int = 0, corrupt_crc: bool = False,
                 prepare_s: float = 8.0) -> None:
        args = [sys.executable, __file__, spec, str(rate_hz), "--corner", str(corner),
                "--prepare-s", str(prepare_s)] + (["--corrupt-crc"] if corrupt_crc else [])
        root = Path(__file__).resolve().parents[1]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
        self._proc = subprocess.Popen(args, cwd=root, env=env, text=True, stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.sent = 0
        self.lags: list[tuple[float, float]] = []  # (wall time s, lag behind schedule s) over 5 ms

    def max_lag_s(self, t0_wall: float, t1_wall: float) -> float:
        """The source's largest lag behind its schedule (s) between two wall times (after exit)."""
        return max((lag for t, lag in self.lags if t0_wall <= t <= t1_wall), default=0.0)

    def __enter__(self) -> ProcessSensorSource:
        assert self._proc.stdout is not None
        line = self._proc.stdout.readline()
        if line.strip() != "ready":
            self._proc.kill()
            _, err = self._proc.communicate(timeout=10)
            raise RuntimeError(f"sensor source process did not start: {line!r} {err[-2000:]}")
        return self

    def __exit__(self, *exc: object) -> None:
        out, err = self._proc.communicate("", timeout=30)
        if self._proc.returncode != 0:
            raise RuntimeError(f"sensor source process exit {self._proc.returncode}: {err[-2000:]}")
        report = json.loads(out.strip().splitlines()[-1])
        self.sent = report["sent"]
        self.lags = [(t, lag) for t, lag in report["lags"]]


def _child(argv: list[str]) -> int:
    from bridge.codec import Encoder
    from bridge.contract import load_contract

    ap = argparse.ArgumentParser(description="send SENSOR frames until stdin closes")
    ap.add_argument("spec")
    ap.add_argument("rate_hz", type=float)
    ap.add_argument("--corner", type=int, default=0)
    ap.add_argument("--prepare-s", type=float, default=8.0)
    ap.add_argument("--corrupt-crc", action="store_true")
    args = ap.parse_args(argv)
    contract = load_contract()
    encoder = Encoder(contract, corner=args.corner)

    def frame(n: int) -> can.Message:
        msg = encoder.sensor(n, 0.0, 0.0)  # at rest: plausible to any controller
        if args.corrupt_crc:
            msg.data[0] ^= 0xFF
        return msg

    frames = [frame(n) for n in range(int(args.prepare_s * args.rate_hz))]
    try:  # the source stands for another ECU: on a 1-CPU VM it must not queue behind the process under test
        os.nice(-15)
    except OSError:
        pass  # not root: the default priority
    bus = open_bus(args.spec, contract=contract, kinds=())
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    print("ready", flush=True)
    sent = 0
    lags: list[tuple[float, float]] = []
    t0 = time.monotonic()
    while not stop.is_set():
        now = time.monotonic()
        due = int((now - t0) * args.rate_hz) + 1
        if (lag := now - t0 - sent / args.rate_hz) > 5e-3:
            lags.append((time.time(), lag))
        while sent < due:
            msg = frames[sent] if sent < len(frames) else frame(sent)
            if send(bus, msg, timeout=0.05) is not None:
                break  # a full queue: retried on the next wake-up
            sent += 1
        time.sleep(0.0005)
    bus.shutdown()
    print(json.dumps({"sent": sent, "lags": lags}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1:]))
