"""Replay onto a virtual bus reproduces the frames and their order, with reported timing error."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from bridge.bus import open_bus
from bridge.mcap_log import Recorder
from bridge.replay import ReplayError, replay_onto_bus

N = 400
DT_S = 0.0005  # 2,000 frames/s in the log
GAP_S = 0.05
T0 = 1_700_000_000.0


def _log_frames() -> list[tuple[str, can.Message]]:
    out = []
    for i in range(N):
        msg = can.Message(
            timestamp=T0 + i * DT_S + (GAP_S if i >= N // 2 else 0.0),  # a gap half-way
            arbitration_id=0x110 + (i % 4) if i % 5 else 0x100 + (i % 4),
            is_extended_id=False,
            data=bytes((i + k) % 256 for k in range(8)),
        )
        out.append(("tx" if i % 5 == 0 else "rx", msg))
    return out


@pytest.fixture
def log_path(tmp_path: Path) -> Path:
    path = tmp_path / "replay.mcap"
    with Recorder(path, None) as rec:
        for direction, msg in _log_frames():
            rec.frame(msg, direction)
    return path


def _drain(bus: can.BusABC) -> list[can.Message]:
    got = []
    while (msg := bus.recv(0.2)) is not None:
        got.append(msg)
    return got


@pytest.fixture
def channel(request: pytest.FixtureRequest) -> Iterator[tuple[str, can.BusABC]]:
    spec = f"virtual:replay_{request.node.name}_{os.getpid()}"
    bus = open_bus(spec)
    try:
        yield spec, bus
    finally:
        bus.shutdown()


def _key(m: can.Message) -> tuple[int, bytes]:
    return (m.arbitration_id, bytes(m.data))


def test_real_time_replay_reproduces_frames_order_and_timing(log_path: Path, channel: tuple) -> None:
    spec, rx = channel
    report = replay_onto_bus(log_path, spec, speed=1.0)
    got = _drain(rx)
    expected = [m for _, m in _log_frames()]
    assert [_key(m) for m in got] == [_key(m) for m in expected]
    assert report.frames_sent == N and report.frames_failed == 0 and report.in_order and report.log_complete
    span = expected[-1].timestamp - expected[0].timestamp
    assert report.log_span_s == pytest.approx(span, abs=1e-6)
    assert report.wall_s >= 0.95 * span  # it really waited for the recorded timing
    assert report.timing_error_median_us is not None and report.timing_error_p99_us is not None
    assert 0 <= report.timing_error_median_us <= report.timing_error_p99_us <= report.timing_error_max_us
    # Load can make the player late, never early: every frame arrives no sooner than its recorded
    # offset from the first one, so the half-way gap was waited out (a fast replay would fail this).
    t0_got, t0_log = got[0].timestamp, expected[0].timestamp
    early = [
        i
        for i, (g, e) in enumerate(zip(got, expected, strict=True))
        if (g.timestamp - t0_got) < (e.timestamp - t0_log) - 1e-3
    ]
    assert not early, f"frames sent ahead of the recorded timing: {early[:5]}"
    # how late a frame may be under load is a benchmark's business (benchmarks/replay_timing.py); that
    # the player adds no delay of its own is checked in simulated time below
    assert "median" in report.summary() and "p99" in report.summary()


class SimClock:
    """A stand-in for the ``time`` module inside ``bridge.replay``: simulated seconds.

    ``perf_counter()`` advances by ``tick_s`` per call (a spin iteration costs time), ``sleep(dt)``
    advances by exactly ``dt``: the player's schedule is then free of load, so its own lateness is
    measurable to the microsecond.
    """

    def __init__(self, tick_s: float = 1e-6) -> None:
        self.now = 1000.0
        self.tick_s = tick_s
        self.sleeps: list[float] = []

    def perf_counter(self) -> float:
        self.now += self.tick_s
        return self.now

    def sleep(self, dt: float) -> None:
        assert dt >= 0, f"negative sleep {dt}"
        self.sleeps.append(dt)
        self.now += dt


@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_each_frame_is_sent_at_its_recorded_offset_in_simulated_time(
        log_path: Path, channel: tuple, monkeypatch: pytest.MonkeyPatch, speed: float) -> None:
    import bridge.bus
    import bridge.replay

    spec, rx = channel
    clock = SimClock()
    sent_at: list[float] = []
    real_send = bridge.bus.send

    def timed_send(bus: can.BusABC, msg: can.Message) -> object:
        sent_at.append(clock.now)
        return real_send(bus, msg)

    monkeypatch.setattr(bridge.replay, "time", clock)
    monkeypatch.setattr(bridge.bus, "send", timed_send)
    report = replay_onto_bus(log_path, spec, speed=speed)
    assert len(_drain(rx)) == N and report.frames_sent == N
    due = [(m.timestamp - T0) / speed for _, m in _log_frames()]
    offsets = [t - sent_at[0] for t in sent_at]
    late = [o - d for o, d in zip(offsets, due, strict=True)]
    # 2 us: one clock tick (frame 0 went out a tick after its due time) plus the float resolution of
    # timestamps near 1.7e9 s; sending before the spin (_SPIN_S = 200 us early) would be far outside it
    assert min(late) >= -2e-6, f"a frame went out {-min(late) * 1e6:.1f} us before its recorded offset"
    assert max(late) < 20e-6, f"the player itself made a frame {max(late) * 1e6:.1f} us late"
    gap = offsets[N // 2] - offsets[N // 2 - 1]  # the half-way gap, waited out and no more
    assert gap == pytest.approx((GAP_S + DT_S) / speed, abs=20e-6)
    assert max(clock.sleeps) == pytest.approx((GAP_S + DT_S) / speed - bridge.replay._SPIN_S, abs=20e-6)
    assert report.wall_s == pytest.approx(due[-1], abs=1e-3)  # on the same simulated clock
    assert report.timing_error_max_us is not None and report.timing_error_max_us < 20.0


def test_scaled_and_fast_replay(log_path: Path, channel: tuple) -> None:
    spec, rx = channel
    span = (N - 1) * DT_S + GAP_S
    fast = replay_onto_bus(log_path, spec, speed=0)
    assert fast.frames_sent == N and fast.timing_error_median_us is None
    assert len(_drain(rx)) == N
    double = replay_onto_bus(log_path, spec, speed=4.0)
    assert double.frames_sent == N
    assert double.wall_s >= 0.95 * span / 4
    assert len(_drain(rx)) == N


def test_remap_filter_window_and_directions(log_path: Path, channel: tuple) -> None:
    spec, rx = channel
    expected = [(d, m) for d, m in _log_frames()]
    rep = replay_onto_bus(log_path, spec, speed=0, id_filter=[0x110, 0x111], id_map={0x110: 0x7F0})
    got = _drain(rx)
    want = [m for _, m in expected if m.arbitration_id in (0x110, 0x111)]
    assert [m.arbitration_id for m in got] == [0x7F0 if m.arbitration_id == 0x110 else 0x111 for m in want]
    assert rep.frames_filtered == N - len(want) and rep.ids_remapped == sum(
        m.arbitration_id == 0x110 for m in want
    )

    rep = replay_onto_bus(log_path, spec, speed=0, start_s=0.05, end_s=0.1)
    got = _drain(rx)
    want = [m for _, m in expected if 0.05 <= m.timestamp - T0 < 0.1]
    assert want
    assert [_key(m) for m in got] == [_key(m) for m in want] and rep.frames_sent == len(want)

    rep = replay_onto_bus(log_path, spec, speed=0, directions=("tx",))
    assert [_key(m) for m in _drain(rx)] == [_key(m) for d, m in expected if d == "tx"]


def test_channel_map_routes_to_another_bus(tmp_path: Path, channel: tuple) -> None:
    spec, rx = channel
    other_spec = spec + "_b"
    path = tmp_path / "two.mcap"
    with Recorder(path, None) as rec:
        for i in range(20):
            chan = "can0" if i % 2 else "can1"
            rec.frame(can.Message(timestamp=T0 + i * 1e-3, arbitration_id=0x100 + i, channel=chan), "rx")
    other = open_bus(other_spec)
    try:
        rep = replay_onto_bus(path, spec, speed=0, channel_map={"can1": other_spec})
        assert [m.arbitration_id for m in _drain(rx)] == [0x100 + i for i in range(1, 20, 2)]
        assert [m.arbitration_id for m in _drain(other)] == [0x100 + i for i in range(0, 20, 2)]
        assert rep.frames_by_bus == {spec: 10, other_spec: 10}
    finally:
        other.shutdown()


def test_damaged_log_replays_what_survived(log_path: Path, tmp_path: Path, channel: tuple) -> None:
    spec, rx = channel
    small = tmp_path / "small_chunks.mcap"
    with Recorder(small, None, chunk_size=2048) as rec:
        for direction, msg in _log_frames():
            rec.frame(msg, direction)
    raw = small.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: len(raw) // 2])
    rep = replay_onto_bus(cut, spec, speed=0)
    got = _drain(rx)
    assert not rep.log_complete and 0 < rep.frames_sent == len(got) < N
    assert [_key(m) for m in got] == [_key(m) for _, m in _log_frames()[: len(got)]]
    assert "no footer" in rep.summary() and rep.lost_bytes > 0


def test_bad_arguments_are_named(log_path: Path, tmp_path: Path) -> None:
    with pytest.raises(ReplayError, match="speed"):
        replay_onto_bus(log_path, "virtual:x", speed=-1)
    with pytest.raises(ReplayError, match="end_s"):
        replay_onto_bus(log_path, "virtual:x", start_s=2, end_s=1)
    with pytest.raises(ReplayError, match=r"missing\.mcap"):
        replay_onto_bus(tmp_path / "missing.mcap", "virtual:x")


def test_decoding_never_delays_a_send(log_path: Path, channel: tuple,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """The log is read ahead (issue #13): decoding costs 1 ms per frame here, twice the 0.5 ms between
    frames, charged to the same simulated clock the player sends by. Decoding inline would make
    every frame later than the last; read ahead, the sends keep the recorded offsets."""
    import bridge.bus
    import bridge.mcap_log.reader
    import bridge.replay

    spec, rx = channel
    clock = SimClock()
    sent_at: list[float] = []
    real_send = bridge.bus.send
    real_decode = bridge.mcap_log.reader.to_can_message

    def slow_decode(frame: object) -> can.Message:
        clock.now += 1e-3
        return real_decode(frame)

    def timed_send(bus: can.BusABC, msg: can.Message) -> object:
        sent_at.append(clock.now)
        return real_send(bus, msg)

    monkeypatch.setattr(bridge.replay, "time", clock)
    monkeypatch.setattr(bridge.bus, "send", timed_send)
    monkeypatch.setattr(bridge.mcap_log.reader, "to_can_message", slow_decode)
    report = replay_onto_bus(log_path, spec, speed=1.0)
    assert len(_drain(rx)) == N and report.frames_sent == N
    due = [m.timestamp - T0 for _, m in _log_frames()]
    late = [(t - sent_at[0]) - d for t, d in zip(sent_at, due, strict=True)]
    assert max(late) < 20e-6, f"decoding made a frame {max(late) * 1e6:.1f} us late"
    assert report.wall_s == pytest.approx(due[-1], abs=1e-3)
