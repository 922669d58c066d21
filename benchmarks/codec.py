"""Codec cost per frame: bridge.codec (precompiled shift/mask plans) against cantools, same run.

For each frame kind it times, per frame:

* ``ours encode``: ``Encoder.sensor`` / ``damper_command`` / ``status`` -- values -> protected
  ``can.Message`` (quantise, saturate, E2E profile 2 CRC + alive counter, Message construction);
* ``cantools+e2e encode``: the same bytes via cantools ``Message.encode`` (strict) +
  ``cantools.autosar.apply_profile2_crc`` + ``can.Message`` (checked equal before timing);
* ``cantools bare encode``: ``Message.encode`` alone (no E2E, no ``can.Message``);
* ``ours decode``: ``Decoder.decode`` -- id lookup, DLC, CRC, alive-counter check, range checks,
  frame construction;
* ``cantools+e2e decode``: ``Database.decode_message`` + ``check_profile2_crc`` (no counter or
  range checks, no frame object); ``cantools bare decode``: ``Message.decode`` alone.

Best of ``--repeat`` runs of ``--n`` frames each, in thread CPU time (``time.thread_time_ns``, so
other load on a shared machine counts less); ratios are cantools / ours (> 1: ours faster).

    .venv/bin/python benchmarks/codec.py [--n 20000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable
from typing import Any

import can
from cantools.autosar import apply_profile2_crc, check_profile2_crc

from bridge.codec import DamperMode, Decoder, Encoder, Reject
from bridge.contract import Contract, load_contract

CORNER = 1


CLOCK = time.thread_time_ns
"""This thread's CPU time: on a shared machine it leaves out the time other processes take the core."""


def per_call_ns(
    fn: Callable[[int], object], n: int, repeat: int, before: Callable[[], None] | None = None
) -> float:
    """Best-of-``repeat`` mean CPU time of ``fn(i)`` for ``i`` in ``range(n)``, in ns."""
    best = float("inf")
    for _ in range(repeat):
        if before is not None:
            before()
        t0 = CLOCK()
        for i in range(n):
            fn(i)
        best = min(best, (CLOCK() - t0) / n)
    return best


def ours_encoder(kind: str, enc: Encoder) -> Callable[[int], can.Message]:
    if kind == "SENSOR":
        return lambda i: enc.sensor(i, 0.0123 + 1e-6 * (i & 255), -0.456)
    if kind == "DAMPER_CMD":
        return lambda i: enc.damper_command(i, 1.234 + 1e-4 * (i & 255), -2.5, DamperMode.ACTIVE)
    return lambda i: enc.status(kind, 2, i & 0xFF, i)


def cantools_values(kind: str, i: int) -> dict[str, Any]:
    """The same logical values as :func:`ours_encoder`, as cantools signal values."""
    if kind == "SENSOR":
        return {
            "VelocityValid": 1,
            "Displacement": 0.0123 + 1e-6 * (i & 255),
            "Velocity": -0.456,
            "SampleCounter": i & 0xFFFF,
        }
    if kind == "DAMPER_CMD":
        return {
            "Mode": "ACTIVE",
            "Current1": 1.234 + 1e-4 * (i & 255),
            "Current2": -2.5,
            "CounterEcho": i & 0xFFFF,
        }
    return {"State": 2, "Faults": i & 0xFF, "LoopOverruns": i}


def bench_kind(contract: Contract, kind: str, n: int, repeat: int) -> list[tuple[str, float, float, float]]:
    msg_def = contract.cantools_message(kind, CORNER)
    frame_id = msg_def.frame_id

    def cantools_encode(i: int) -> bytes:
        return msg_def.encode(
            {"E2E_CRC": 0, "E2E_AliveCounter": i & 15, **cantools_values(kind, i)}, strict=True
        )

    def cantools_encode_e2e(i: int) -> can.Message:
        data = apply_profile2_crc(cantools_encode(i), msg_def)
        return can.Message(arbitration_id=frame_id, is_extended_id=False, data=data, check=False)

    check = ours_encoder(kind, Encoder(contract, CORNER))
    for i in range(64):  # both pipelines must produce the same bytes before we time them
        if bytes(check(i).data) != bytes(cantools_encode_e2e(i).data):
            raise SystemExit(f"{kind}: ours and cantools disagree at i={i}")

    rows = []
    ours = ours_encoder(kind, Encoder(contract, CORNER))
    rows.append(
        (
            "encode",
            per_call_ns(ours, n, repeat),
            per_call_ns(cantools_encode_e2e, n, repeat),
            per_call_ns(cantools_encode, n, repeat),
        )
    )

    gen = ours_encoder(kind, Encoder(contract, CORNER))
    msgs = [gen(i) for i in range(n)]  # consecutive alive counters: every decode is OK
    dec = Decoder(contract)

    def ours_decode(i: int) -> object:
        return dec.decode(msgs[i])

    def cantools_decode_e2e(i: int) -> object:
        m = msgs[i]
        return check_profile2_crc(m.data, msg_def), contract.db.decode_message(m.arbitration_id, m.data)

    def cantools_decode(i: int) -> object:
        return msg_def.decode(msgs[i].data)

    t_ours = per_call_ns(ours_decode, n, repeat, before=dec.reset)
    if dec.counts[Reject.OK] != n * repeat:
        raise SystemExit(f"{kind}: decoder rejected frames: {dec.counts}")
    rows.append(
        (
            "decode",
            t_ours,
            per_call_ns(cantools_decode_e2e, n, repeat),
            per_call_ns(cantools_decode, n, repeat),
        )
    )
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20000, help="frames per timed run")
    parser.add_argument("--repeat", type=int, default=5, help="timed runs; the best is reported")
    args = parser.parse_args()

    contract = load_contract()
    print(
        f"bridge.codec vs cantools, CPU ns per frame, best of {args.repeat} x {args.n}; "
        f"python {platform.python_version()} on {platform.machine()}"
    )
    cols = ("kind", "op", "ours ns", "cantools+e2e ns", "ratio", "cantools bare ns", "ratio")
    print(f"{cols[0]:<12} {cols[1]:<7} {cols[2]:>8} {cols[3]:>16} {cols[4]:>6} {cols[5]:>17} {cols[6]:>6}")
    for kind in ("SENSOR", "DAMPER_CMD", "CTRL_STATUS"):
        for op, ours, full, bare in bench_kind(contract, kind, args.n, args.repeat):
            ratios = f"{full:16.0f} {full / ours:6.2f} {bare:17.0f} {bare / ours:6.2f}"
            print(f"{kind:<12} {op:<7} {ours:8.0f} {ratios}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
