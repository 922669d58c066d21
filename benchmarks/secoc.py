"""SecOC cost per frame and extra bus load, against the unauthenticated codec measured in the same run.

Per frame (SENSOR and DAMPER_CMD, classical CAN and CAN FD), best of ``--repeat`` runs of ``--n``
frames, in thread CPU time:

* ``encode``: ``Encoder.sensor`` / ``damper_command`` alone (the unauthenticated path);
* ``encode+sign``: the same plus ``SecureEndpoint.protect`` (one AES-128-CMAC and the
  authenticator frame, or the 32-byte FD frame); ``sign`` is the difference;
* ``decode``: ``Decoder.decode`` alone; ``verify+decode``: ``SecureEndpoint.handle`` (the
  authenticator, classical CAN) + ``verify`` (one CMAC, constant-time compare) + ``decode``.

Bus load at ``--rate-hz`` (1 kHz) per corner, 4 corners, one SENSOR and one DAMPER_CMD per corner and
period, from the frames the codec and the endpoint really produce, each laid out bit by bit
(ISO 11898-1): classical frames with the real CRC-15 and the dynamic stuff bits counted on the
actual bits; CAN FD frames with dynamic stuffing up to the end of the data, the stuff count, the
CRC-17/21 field with its fixed stuff bits, and the data phase (BRS) at the data bit rate.
Classical: one extra 8-byte frame per data frame. FD: the data frame grows from 8 to 32 bytes.

    .venv/bin/python benchmarks/secoc.py [--n 20000] [--repeat 5] [--rate-hz 1000]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from collections.abc import Callable, Iterator
from typing import Any

import can

from bridge.codec import DamperMode, Decoder, Encoder
from bridge.contract import Contract, load_contract
from bridge.secoc import AuthResult, Role, SecureEndpoint

CLOCK = time.thread_time_ns
CORNERS = 4


def per_call_ns(fn: Callable[[int], object], n: int, repeat: int) -> float:
    """Best-of-``repeat`` mean CPU time of ``fn(i)`` for ``i`` in ``range(n)``, ns."""
    best = math.inf
    for _ in range(repeat):
        t0 = CLOCK()
        for i in range(n):
            fn(i)
        best = min(best, (CLOCK() - t0) / n)
    return best


def session(contract: Contract) -> tuple[SecureEndpoint, SecureEndpoint]:
    """A controller and a plant endpoint sharing a session (the handshake run frame by frame)."""
    key = os.urandom(16)
    ctl = SecureEndpoint(key, contract, Role.CONTROLLER)
    plant = SecureEndpoint(key, contract, Role.PLANT)
    queue = list(ctl.poll(0.0))
    while queue:
        frame = queue.pop(0)
        for ep in (ctl, plant):
            if frame.arbitration_id in ep.rx_ids:
                queue.extend(ep.handle(frame))
    assert ctl.established and plant.established
    return ctl, plant


def _sensor(enc: Encoder, i: int) -> can.Message:
    return enc.sensor(i, 0.01 * math.sin(i * 1e-3), 0.1 * math.cos(i * 1e-3))


def _command(enc: Encoder, i: int) -> can.Message:
    return enc.damper_command(i, 0.2 * math.sin(i * 1e-3), -0.1, DamperMode.ACTIVE)


MAKERS: dict[str, Callable[[Encoder, int], can.Message]] = {"SENSOR": _sensor, "DAMPER_CMD": _command}


def cost_row(contract: Contract, kind: str, n: int, repeat: int) -> dict[str, Any]:
    """µs per frame of encode, encode+sign, decode and verify+decode of ``kind``, and the ratios."""
    make = MAKERS[kind]
    ctl, plant = session(contract)
    sender, receiver = (plant, ctl) if kind == "SENSOR" else (ctl, plant)
    enc_a, enc_b, src = Encoder(contract), Encoder(contract), Encoder(contract)
    t_enc = per_call_ns(lambda i: make(enc_a, i), n, repeat)
    t_sign = per_call_ns(lambda i: sender.protect(make(enc_b, i)), n, repeat)
    plain = [make(src, i) for i in range(n)]
    dec_plain = Decoder(contract)
    t_dec = per_call_ns(lambda i: dec_plain.decode(plain[i]), n, repeat)
    ctl, plant = session(contract)  # a fresh session: the timing above advanced the sender's counter
    sender, receiver = (plant, ctl) if kind == "SENSOR" else (ctl, plant)
    signer = Encoder(contract)
    secured = iter([sender.protect(make(signer, i)) for i in range(n * repeat)])
    dec = Decoder(contract)

    def verify_decode(_i: int, frames: Iterator[tuple[can.Message, ...]] = secured) -> object:
        *auth, data = next(frames)
        for a in auth:
            receiver.handle(a)
        authentic = receiver.verify(data)
        return None if authentic is None else dec.decode(authentic)

    t_ver = per_call_ns(verify_decode, n, repeat)
    assert receiver.counts[AuthResult.OK] == n * repeat, receiver.rejected()
    return {"kind": kind, "fd": contract.fd, "encode_us": t_enc / 1e3, "encode_sign_us": t_sign / 1e3,
            "sign_us": (t_sign - t_enc) / 1e3, "sign_ratio": t_sign / t_enc, "decode_us": t_dec / 1e3,
            "verify_decode_us": t_ver / 1e3, "verify_us": (t_ver - t_dec) / 1e3,
            "verify_ratio": t_ver / t_dec}


# ---- bit-level frame lengths (ISO 11898-1) -------------------------------------------------------
def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - k)) & 1 for k in range(width)]


def _crc(bits: list[int], poly: int, width: int, init: int = 0) -> int:
    crc = init
    top = 1 << (width - 1)
    mask = (1 << width) - 1
    for b in bits:
        fb = b ^ (1 if crc & top else 0)
        crc = (crc << 1) & mask
        if fb:
            crc ^= poly
    return crc


def _dynamic_stuff(bits: list[int]) -> int:
    """Stuff bits inserted after every 5 equal bits (the stuff bit counts in the next run)."""
    count = 0
    run = 0
    last = -1
    for b in bits:
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            count += 1
            last, run = 1 - b, 1  # the stuff bit is the complement and starts a new run
    return count


def classical_bits(msg: can.Message) -> int:
    """Bits on the bus of a classical standard data frame (stuff bits counted, + 3 bits IFS)."""
    data = bytes(msg.data)
    head = [0, *_bits(msg.arbitration_id, 11), 0, 0, 0, *_bits(len(data), 4)]
    body = head + [b for byte in data for b in _bits(byte, 8)]
    body += _bits(_crc(body, 0x4599, 15), 15)
    return len(body) + _dynamic_stuff(body) + 1 + 2 + 7 + 3  # CRC delim, ACK slot+delim, EOF, IFS


_FD_DLC = {8: 8, 12: 9, 16: 10, 20: 11, 24: 12, 32: 13, 48: 14, 64: 15}


def fd_bits(msg: can.Message) -> tuple[int, int]:
    """``(nominal-rate bits, data-rate bits)`` of a CAN FD standard frame with bit-rate switch.

    Arbitration phase: SOF, id, RRS, IDE, FDF, res, BRS; data phase: ESI, DLC, data, stuff count
    (4 bits), CRC-17 (<= 16 data bytes) or CRC-21 with one fixed stuff bit per 4 bits, CRC delimiter;
    then ACK, EOF and IFS at the nominal rate. Dynamic stuffing up to the end of the data.
    """
    data = bytes(msg.data)
    arb = [0, *_bits(msg.arbitration_id, 11), 0, 0, 1, 0, 1]
    dat = [0, *_bits(_FD_DLC[len(data)], 4), *[b for byte in data for b in _bits(byte, 8)]]
    stuff = _dynamic_stuff(arb + dat)
    crc_len = 17 if len(data) <= 16 else 21
    fixed = math.ceil((4 + crc_len) / 4) + 1
    n_arb = len(arb) + stuff * len(arb) // (len(arb) + len(dat))
    n_dat = len(dat) + (stuff - stuff * len(arb) // (len(arb) + len(dat))) + 4 + crc_len + fixed + 1
    return n_arb + 2 + 7 + 3, n_dat


def frame_bits(rate_hz: float, n: int = 2000) -> list[dict[str, Any]]:
    """Mean bits per period and corner of the loop (one SENSOR + one DAMPER_CMD) without and with
    SecOC: ``plain`` / ``auth`` as ``[nominal-rate bits, data-rate bits]`` (data-rate: FD only)."""
    rows = []
    for fd in (False, True):
        contract = load_contract(fd=fd)
        plain_bits = [0.0, 0.0]
        auth_bits = [0.0, 0.0]
        for kind, make in MAKERS.items():
            ctl, plant = session(contract)
            sender = plant if kind == "SENSOR" else ctl
            enc, enc_s = Encoder(contract), Encoder(contract)
            for i in range(n):
                pairs = ((plain_bits, (make(enc, i),)), (auth_bits, sender.protect(make(enc_s, i))))
                for target, frames in pairs:
                    for f in frames:
                        if fd:
                            nb, db = fd_bits(f)
                            target[0] += nb / n
                            target[1] += db / n
                        else:
                            target[0] += classical_bits(f) / n
        rows.append({"fd": fd, "plain": plain_bits, "auth": auth_bits, "rate_hz": rate_hz,
                     "extra_bits_per_s_per_corner": rate_hz * (sum(auth_bits) - sum(plain_bits))})
    return rows


def occupancy_pct(row: dict[str, Any], bits: str, nominal_bps: float, data_bps: float) -> float:
    """Bus time used by ``CORNERS`` corners at ``row['rate_hz']``, % (``bits``: "plain" | "auth")."""
    nom, dat = row[bits]
    return 100 * row["rate_hz"] * CORNERS * (nom / nominal_bps + (dat / data_bps if row["fd"] else 0.0))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=20000, help="frames per timed run")
    p.add_argument("--repeat", type=int, default=5, help="timed runs (the best counts)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="sensor/command rate per corner")
    a = p.parse_args(argv)
    print(f"python {platform.python_version()} on {platform.machine()}; n={a.n} best of {a.repeat}")
    print(f"{'bus':<10} {'kind':<11} {'encode':>8} {'+sign':>8} {'sign':>7} {'ratio':>6}   "
          f"{'decode':>8} {'+verify':>8} {'verify':>7} {'ratio':>6}   (us per frame)")
    for fd in (False, True):
        contract = load_contract(fd=fd)
        for kind in MAKERS:
            r = cost_row(contract, kind, a.n, a.repeat)
            bus = "FD" if fd else "classical"
            print(f"{bus:<10} {kind:<11} {r['encode_us']:8.2f} {r['encode_sign_us']:8.2f} "
                  f"{r['sign_us']:7.2f} {r['sign_ratio']:6.2f}   {r['decode_us']:8.2f} "
                  f"{r['verify_decode_us']:8.2f} {r['verify_us']:7.2f} {r['verify_ratio']:6.2f}")
    print(f"\nbus load at {a.rate_hz:g} Hz per corner (SENSOR + DAMPER_CMD; stuffing counted), "
          f"and the bus time {CORNERS} corners use:")
    rates = {False: ((500e3, 0.0), (1e6, 0.0)), True: ((500e3, 2e6), (1e6, 5e6))}
    for r in frame_bits(a.rate_hz):
        plain, auth = sum(r["plain"]), sum(r["auth"])
        extra_kbps = r["extra_bits_per_s_per_corner"] / 1e3
        print(f"  {'CAN FD' if r['fd'] else 'classical CAN':<14} bits per period and corner: "
              f"{plain:6.1f} plain, {auth:6.1f} authenticated; extra {extra_kbps:6.1f} kbit/s per corner")
        for nom, dat in rates[r["fd"]]:
            where = f"{nom / 1e3:g} kbit/s" + (f" / {dat / 1e6:g} Mbit/s data" if r["fd"] else "")
            print(f"      {where:<28} load {occupancy_pct(r, 'plain', nom, dat):6.1f} % -> "
                  f"{occupancy_pct(r, 'auth', nom, dat):6.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
