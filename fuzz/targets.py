"""The fuzz targets: one function per target, ``target(data: bytes) -> None``.

Shared by the atheris harnesses (``fuzz/fuzz_*.py``, coverage-guided, CI-bounded and long runs) and
by ``tests/test_fuzz_corpus.py`` (replays the saved corpus in the normal test lane without atheris).
A target returns normally when the code under test behaved (decoded, or refused with the package's
typed error) and raises otherwise: any other exception propagates (the fuzzer reports it as a
crash), and a broken invariant is an ``AssertionError``.

Targets
-------
``decoder``  ``bridge.codec.Decoder.decode`` on arbitrary frames (id, flags, DLC, data; optionally
             with a correct E2E CRC so the counter and range checks are reached), each decoded
             result handed to ``controller.core.Controller.on_sensor``. Must never raise; every frame
             is counted once; an OK frame is a contract id with 8 bytes and a valid CRC.
``mcap``     ``bridge.mcap_log.LogReader`` (every accessor) and ``recover`` on arbitrary bytes
             (the seeds are valid logs, so the fuzzer also mutates real ones). Only
             ``bridge.errors.BridgeError`` subclasses (``LogError`` ...) may escape.
``formats``  ``bridge.formats.import_frames`` of a candump ``.log``, a Vector ``.asc`` or a ``.blf``
             (the first input byte picks the suffix). Only ``BridgeError`` subclasses (``FormatError``
             ...) may escape.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import can

from bridge.codec import Decoder, Reject
from bridge.contract import Contract, load_contract
from bridge.e2e import profile2_crc
from bridge.errors import BridgeError

__all__ = ["TARGETS", "decoder_target", "formats_target", "mcap_target", "workdir"]

_CONTRACT: Contract | None = None
_WORKDIR: Path | None = None
_DECODER: Decoder | None = None
FORMAT_SUFFIXES = (".log", ".asc", ".blf")
MAX_FRAMES = 64


def contract() -> Contract:
    """The packaged contract, loaded once per process."""
    global _CONTRACT
    if _CONTRACT is None:
        _CONTRACT = load_contract()
    return _CONTRACT


def workdir() -> Path:
    """A private scratch directory (tmpfs when there is one), removed at interpreter exit."""
    global _WORKDIR
    if _WORKDIR is None:
        base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
        _WORKDIR = Path(tempfile.mkdtemp(prefix="mrhil-fuzz-", dir=base))
        import atexit

        atexit.register(shutil.rmtree, _WORKDIR, True)
    return _WORKDIR


# ------------------------------------------------------------------------------------ decoder
def frames_from_bytes(data: bytes) -> list[can.Message]:
    """Parse fuzz input into up to 64 frames.

    Per frame: a header byte ``h`` (bits 0-1: id source -- 0/3 a contract id picked by the next
    byte, 1 an 11-bit id from 2 bytes, 2 a 29-bit id from 4 bytes; bit 2 extended; bit 3 remote;
    bit 4 error frame; bit 5 FD; bit 6 fix the E2E CRC of an 8-byte payload), a length byte
    (mod 65) and that many data bytes (fewer when the input ends), and a DLC byte (mod 16).
    """
    c = contract()
    known = sorted(c.by_frame_id)
    out: list[can.Message] = []
    i, n = 0, len(data)
    while i < n and len(out) < MAX_FRAMES:
        h = data[i]
        i += 1
        sel = h & 3
        if sel in (0, 3):
            fid = known[(data[i] if i < n else 0) % len(known)]
            i += 1
        elif sel == 1:
            fid = int.from_bytes(data[i : i + 2], "little") & 0x7FF
            i += 2
        else:
            fid = int.from_bytes(data[i : i + 4], "little") & 0x1FFFFFFF
            i += 4
        length = (data[i] if i < n else 8) % 65
        i += 1
        payload = bytearray(data[i : i + length])
        i += length
        dlc = (data[i] if i < n else len(payload)) % 16
        i += 1
        spec = c.by_frame_id.get(fid)
        if h & 0x40 and spec is not None and len(payload) == 8:
            payload[0] = profile2_crc(payload, spec.e2e.data_ids[payload[1] & 0x0F])
        ext = bool(h & 4) if sel != 3 else (spec.is_extended_id if spec is not None else False)
        out.append(can.Message(arbitration_id=fid, is_extended_id=ext, is_remote_frame=bool(h & 8),
                               is_error_frame=bool(h & 16), is_fd=bool(h & 32), dlc=dlc,
                               data=bytes(payload), check=False))
    return out


def _decoder() -> Decoder:
    """One Decoder per process (building one costs ~0.7 ms), reset to a fresh one's counter state."""
    global _DECODER
    if _DECODER is None:
        _DECODER = Decoder(contract())
    _DECODER.reset()
    return _DECODER


def decoder_target(data: bytes) -> None:
    """Decode every frame of the input; the decoder never raises and counts each frame once."""
    from controller.config import ControllerConfig
    from controller.core import Controller

    c = contract()
    dec = _decoder()
    before = sum(dec.counts.values())
    ctl = Controller(ControllerConfig(K1=1.0, K2=2.0, estimator_window=64, latency_capacity=16), c)
    msgs = frames_from_bytes(data)
    for k, msg in enumerate(msgs):
        reject, frame = dec.decode(msg)
        assert isinstance(reject, Reject), reject
        assert (frame is None) == (reject is not Reject.OK), (reject, frame)
        if reject is Reject.OK:
            spec = c.by_frame_id[msg.arbitration_id]
            assert len(msg.data) == 8 and spec.e2e.check_crc(msg.data) and not msg.is_error_frame, msg
        ctl.on_sensor(reject, frame, k * 10_000_000)
    assert sum(dec.counts.values()) - before == len(msgs), (dec.counts, before, len(msgs))


# ------------------------------------------------------------------------------------ mcap
def mcap_target(data: bytes) -> None:
    """Read arbitrary bytes as an MCAP log with every accessor, then recover them."""
    from bridge.mcap_log import LogReader, recover

    d = workdir()
    src, out = d / "in.mcap", d / "out.mcap"
    src.write_bytes(data)
    for p in (out, d / "in.recovered.mcap"):
        p.unlink(missing_ok=True)
    try:
        with LogReader(src) as reader:
            for _ in reader.messages():
                pass
            for _ in reader.frames():
                pass
            for _ in reader.controller_events():
                pass
            reader.metadata()
            reader.attachments()
            reader.dbc_text()
            reader.topics()
    except BridgeError:
        pass
    try:
        recover(src, out)
    except BridgeError:
        pass


# ------------------------------------------------------------------------------------ formats
def formats_target(data: bytes) -> None:
    """Import the input as a .log / .asc / .blf file (picked by its first byte) into MCAP."""
    from bridge.formats import import_frames

    if not data:
        return
    d = workdir()
    src = d / f"in{FORMAT_SUFFIXES[data[0] % len(FORMAT_SUFFIXES)]}"
    out = d / "imported.mcap"
    src.write_bytes(data[1:])
    out.unlink(missing_ok=True)
    try:
        import_frames(src, out, contract())
    except BridgeError:
        pass


TARGETS: dict[str, Callable[[bytes], None]] = {
    "decoder": decoder_target,
    "mcap": mcap_target,
    "formats": formats_target,
}
