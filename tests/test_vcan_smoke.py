"""Two separate processes exchange 1,000 frames over a real vcan0 through python-can's ``socketcan``.

The initiator sends request ``i`` and waits for reply ``i``; the responder checks every request
(id, extended flag, DLC, data, sequence) and answers. Both sides check every frame they get, so a
lost, duplicated, reordered or corrupted frame in either direction fails the test. Runs in CI's
VM lane (``mrhil vcan run``); this file is also the peers' script (``python THIS ROLE N CHANNEL``).
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

N_FRAMES = 1000
REQUEST, REPLY = 0, 1
RECV_TIMEOUT_S = 10.0


def expected(i: int, direction: int) -> tuple[int, bool, bytes]:
    """(arbitration id, extended?, data) of frame ``i`` in ``direction``: ids and lengths vary with i."""
    extended = i % 2 == 1
    if extended:
        arb_id = (0x18DA0000 if direction == REQUEST else 0x18DB0000) | i
    else:
        arb_id = (0x200 if direction == REQUEST else 0x600) + i % 0x100
    filler = bytes((i * 31 + k * 7 + direction * 101) & 0xFF for k in range(i % 7))
    return arb_id, extended, struct.pack(">H", i) + filler


def filters(direction: int) -> list[dict[str, int | bool]]:
    base_std, base_ext = (0x200, 0x18DA0000) if direction == REQUEST else (0x600, 0x18DB0000)
    return [
        {"can_id": base_std, "can_mask": 0x700, "extended": False},
        {"can_id": base_ext, "can_mask": 0x1FFF0000, "extended": True},
    ]


def check(msg: object, i: int, direction: int) -> str | None:
    """Return why ``msg`` is not frame ``i`` of ``direction``, or None if it is."""
    import can

    if msg is None:
        return f"frame {i}: timed out after {RECV_TIMEOUT_S} s"
    assert isinstance(msg, can.Message)
    arb_id, extended, data = expected(i, direction)
    got = (msg.arbitration_id, msg.is_extended_id, msg.dlc, bytes(msg.data), msg.is_remote_frame,
           msg.is_error_frame)
    want = (arb_id, extended, len(data), data, False, False)
    return None if got == want else f"frame {i}: got {got}, want {want}"


def peer(role: str, n: int, channel: str) -> int:
    import can

    mine, theirs = (REQUEST, REPLY) if role == "initiator" else (REPLY, REQUEST)
    with can.Bus(interface="socketcan", channel=channel, can_filters=filters(theirs)) as bus:
        if role == "responder":
            print("ready", flush=True)
        last_ts = 0.0
        for i in range(n):
            if role == "initiator":
                bus.send(_message(can, i, mine))
            msg = bus.recv(timeout=RECV_TIMEOUT_S)
            problem = check(msg, i, theirs)
            if problem is None and msg is not None and msg.timestamp < last_ts:
                problem = f"frame {i}: timestamp went backwards ({msg.timestamp} < {last_ts})"
            if problem:
                print(f"{role}: {problem}", flush=True)
                return 1
            assert msg is not None
            last_ts = msg.timestamp
            if role == "responder":
                bus.send(_message(can, i, mine))
        extra = bus.recv(timeout=0.2)
        if extra is not None:
            print(f"{role}: unexpected extra frame {extra}", flush=True)
            return 1
    print(f"{role}: ok {n}", flush=True)
    return 0


def _message(can: object, i: int, direction: int) -> object:
    arb_id, extended, data = expected(i, direction)
    return can.Message(arbitration_id=arb_id, is_extended_id=extended, data=data)  # type: ignore[attr-defined]


def test_expected_frames_are_distinct_per_direction() -> None:
    # The check must be able to fail: requests never look like replies, and ids/data vary.
    for i in range(N_FRAMES):
        assert expected(i, REQUEST) != expected(i, REPLY)
    assert len({expected(i, REQUEST)[2] for i in range(N_FRAMES)}) == N_FRAMES


@pytest.mark.vcan
def test_two_processes_exchange_1000_frames_over_vcan(tmp_path: Path) -> None:
    from conftest import vcan_channel

    channel = vcan_channel()
    me = str(Path(__file__).resolve())
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    responder = subprocess.Popen(
        [sys.executable, me, "responder", str(N_FRAMES), channel],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )
    try:
        assert responder.stdout is not None
        first = responder.stdout.readline()
        assert first.strip() == "ready", f"responder did not start: {first}{responder.stdout.read()}"
        initiator = subprocess.run(
            [sys.executable, me, "initiator", str(N_FRAMES), channel],
            capture_output=True, text=True, env=env, timeout=300,
        )
        rest, _ = responder.communicate(timeout=60)
    finally:
        if responder.poll() is None:
            responder.kill()
            responder.wait()
    assert initiator.returncode == 0, initiator.stdout + initiator.stderr
    assert initiator.stdout.strip().endswith(f"initiator: ok {N_FRAMES}")
    assert responder.returncode == 0, rest
    assert rest.strip().endswith(f"responder: ok {N_FRAMES}")


if __name__ == "__main__":
    sys.exit(peer(sys.argv[1], int(sys.argv[2]), sys.argv[3]))
