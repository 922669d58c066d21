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
    """:class:`SensorSource` behind SecOC: after ``handshake_after_s`` it runs the session handshake
    between a controller and a plant endpoint of ``key_file`` (every handshake frame goes on the bus,
    for an observer to follow), then sends each SENSOR frame behind its authenticator.
    ``forge``: corrupt every authenticator's MAC (the observer counts BAD_MAC)."""

    def __init__(self, spec: str, contract: Contract, rate_hz: float, key_file: str, *,
                 handshake_after_s: float = 0.2, forge: bool = False) -> None:
        from bridge.secoc import Role, open_endpoint

        super().__init__(spec, contract, rate_hz)
        self.plant = open_endpoint(key_file, contract, Role.PLANT, 0)
        self.controller = open_endpoint(key_file, contract, Role.CONTROLLER, 0)
        self.handshake_after_s = handshake_after_s
        self.forge = forge

    def _handshake(self) -> None:
        frames = list(self.controller.poll(time.monotonic()))  # HELLO
        while frames:
            msg = frames.pop(0)
            assert send(self.bus, msg, timeout=0.05) is None
            for ep in (self.plant, self.controller):
                if msg.arbitration_id in ep.rx_ids:
                    frames += ep.handle(msg)
        assert self.plant.established and self.controller.established

    def _run(self) -> None:
        time.sleep(self.handshake_after_s)
        self._handshake()
        t0 = time.monotonic()
        while not self._stop.is_set():
            due = int((time.monotonic() - t0) * self.rate_hz) + 1
            while self.sent < due:
                msg = self.encoder.sensor(self.sent, 0.0, 0.0)
                for frame in self.plant.protect(msg):
                    if self.forge and frame is not msg:
                        frame.data[7] ^= 0xFF
                    send(self.bus, frame, timeout=0.05)
                self.sent += 1
            time.sleep(0.001)
