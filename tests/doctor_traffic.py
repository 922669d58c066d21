"""A SENSOR frame source for the doctor tests: valid frames at a rate, optionally with a bad CRC.

Pacing catches up (each wake-up sends every frame due by now), so the average rate holds on a loaded
host or a 1-CPU VM whose sleeps overshoot; the frames come from ``bridge.codec.Encoder``.
"""

from __future__ import annotations

import threading
import time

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
