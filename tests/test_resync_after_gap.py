"""The controller core after a link gap (issue #12: link loss ridden through; issue #11: gating kept).

Drives ``controller.core.Controller`` directly (no bus) with the frame sequence a link loss produces
in realtime: the plant keeps sampling (and encoding: its E2E alive counter advances) while nothing
reaches the bus; the controller's loop counts a timeout per sensor period once ``timeout_periods``
have passed (fail-safe); then the frames resume with the sample counter jumped by the samples lost
and the alive counter skipped. Variants: the plant's rate (100 Hz and 1 kHz), the alive counter
skipped / matching by chance / repeated by chance, the gap landing while a re-synchronisation is
pending (after an alive-counter skip, or inside a counter-jump run), a gap longer than the counter
modulo (the counter lands ahead, behind, or exactly on the expected value), the plant's state moved
by more than the per-sample limits across the gap, velocity in the frame or estimated, other
``resync_frames`` / ``recover_after``, and a single forged jump frame sent into the silence.

Each must be ACTIVE again - the law's command for the sample - within
``resync_frames + recover_after + SLACK`` sensor periods of the first frame after the gap, and from
then on every frame is answered with the law's command for its own sample. Nothing forged is adopted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest

from bridge.codec import Decoder, Encoder, SensorFrame
from bridge.contract import load_contract
from controller.config import ControllerConfig
from controller.core import Controller, ControlOutput
from controller.law import Law, LawParams
from controller.safety import State

CONTRACT = load_contract()
M = CONTRACT.counter_modulo("SENSOR")
SLACK = 2  # sensor periods beyond resync_frames + recover_after
# the bad events a gap explains besides its timeouts: the alive counter of the frames lost
EXPLAINED = frozenset({"COUNTER_SKIPPED", "COUNTER_REPEATED"})
# the plant's motion: 2 s of it, and 65.536 s (the modulo at 1 kHz; 23.75 cycles), move y by ~0.5 m and
# z by more than 1 m/s - beyond max_step_m and max_accel_mps2 * T at 100 Hz and 1 kHz
AMPLITUDE_M, FREQ_HZ = 0.5, 23.75 / 65.536
BASE = ControllerConfig(K1=0.5, K2=2.0, fail_safe_current1_a=0.1, fail_safe_current2_a=0.2)
BEFORE_S, AFTER_PERIODS = 0.5, 60


def motion(t_s: float) -> tuple[float, float]:
    """The plant's displacement y (m) and velocity z = dy/dt (m/s) at t_s (s; 0: the link drops)."""
    w = 2.0 * math.pi * FREQ_HZ
    return AMPLITUDE_M * math.sin(w * t_s), AMPLITUDE_M * w * math.cos(w * t_s)


@dataclass
class Gap:
    """One link-gap scenario (see the module docstring).

    lost: samples the plant took while the link was down (frames encoded, never delivered);
    start: the sensor's first sample counter; before: what happens just before the link drops
    ("alive-skip": one frame lost to a bad CRC, so an alive-counter skip starts a clean run;
    "jump": the sensor restarts its counter ``resync_frames - 1`` frames before the drop, so the
    re-synchronisation run is incomplete); forged: a valid frame with a counter of its own, from
    another encoder, sent into the silence; velocity: z in the frames (else estimated); pause: periods
    the sensor took no sample at all (the plant moved on; its next frame carries the next counter).
    """

    rate_hz: float = 100.0
    lost: int = 200
    start: int = 0
    before: str = ""
    forged: bool = False
    velocity: bool = True
    pause: int = 0
    config: dict[str, float] = field(default_factory=dict)


@dataclass
class Run:
    cfg: ControllerConfig
    ctl: Controller
    first_counter: int  # sample counter of the first frame after the gap
    state_at_return: State
    reasons_at_return: dict[str, int]
    post: list[tuple[int, float, float | None, ControlOutput | None]]  # (counter, y, z, output)
    outs: list[ControlOutput]  # every output, in order
    enc: Encoder  # the sensor's encoder and the controller's decoder, to go on with the stream
    dec: Decoder
    forged_counter: int = -1
    jump_y: float = 0.0
    jump_z: float = 0.0


def _keep(out: ControlOutput | None, outs: list[ControlOutput]) -> ControlOutput | None:
    """A copy of ``out`` (the controller overwrites its one output object), appended to ``outs``."""
    if out is not None:
        out = out.copy()
        outs.append(out)
    return out


def run_gap(g: Gap) -> Run:
    """Feed the frames of scenario ``g`` to a fresh controller, as the loop would (see the docstring)."""
    cfg = BASE.replace(sensor_rate_hz=g.rate_hz, **g.config)
    T = cfg.period_ns
    ctl, enc, dec = Controller(cfg, CONTRACT), Encoder(CONTRACT, corner=cfg.corner), Decoder(CONTRACT)
    outs: list[ControlOutput] = []
    n_before = round(BEFORE_S * g.rate_hz)
    counter = g.start
    k = -n_before  # sample index; sample k is taken at k * T (0: the first one the link loses)
    for _ in range(n_before):
        y, z = motion(k * T / 1e9)
        if g.before == "jump" and k == -(cfg.resync_frames - 1):
            counter += 5000  # the sensor restarted its counter: a run of resync_frames adopts it
        msg = enc.sensor(counter % M, y, z if g.velocity else None)
        if g.before == "alive-skip" and k == -1:
            msg.data[0] ^= 0xFF  # the last frame before the drop is lost to a bad CRC
        _keep(ctl.on_sensor(*dec.decode(msg), k * T), outs)
        counter += 1
        k += 1
    t_last = (k - 1) * T
    forged_counter = -1
    for _ in range(g.lost):  # the link is down: sampled and encoded, never delivered
        enc.sensor(counter % M, 0.0, None)
        counter += 1
        k += 1
    k += g.pause  # time goes on, the counter does not
    t_back = k * T
    deadline = t_last + round(cfg.timeout_periods * T)
    if g.forged:  # one frame of another sender's own in the silence, halfway through
        forger = Encoder(CONTRACT, corner=cfg.corner)
        forged_counter = (counter + 30000) % M
        t_forged = (t_last + t_back) // 2
        while deadline <= t_forged:
            _keep(ctl.on_timeout(deadline), outs)
            deadline += T
        forged = forger.sensor(forged_counter, 0.05, 0.0 if g.velocity else None)
        if _keep(ctl.on_sensor(*dec.decode(forged), t_forged), outs) is not None:
            deadline = t_forged + round(cfg.timeout_periods * T)
    while deadline <= t_back - T // 2:  # the loop: one timeout per period once the deadline passed
        _keep(ctl.on_timeout(deadline), outs)
        deadline += T
    run = Run(cfg, ctl, counter % M, ctl.state, ctl.safety.counts_by_reason(), [], outs, enc, dec,
              forged_counter)
    y0, z0 = motion((-1) * T / 1e9)
    y1, z1 = motion(k * T / 1e9)
    run.jump_y, run.jump_z = abs(y1 - y0), abs(z1 - z0)
    for _ in range(AFTER_PERIODS):
        y, z = motion(k * T / 1e9)
        zf = z if g.velocity else None
        msg = enc.sensor(counter % M, y, zf)
        _, frame = Decoder(CONTRACT).decode(msg)  # the values as the controller decodes them
        assert isinstance(frame, SensorFrame)
        out = _keep(ctl.on_sensor(*dec.decode(msg), k * T), outs)
        run.post.append((counter % M, frame.displacement_m, frame.velocity_mps, out))
        counter += 1
        k += 1
    return run


def _law(cfg: ControllerConfig) -> Law:
    return Law(LawParams.from_contract(CONTRACT, cfg.K1, cfg.K2, cfg.rate_limit_a_per_s, cfg.period_s,
                                       cfg.semi_active))


def assert_recovered(run: Run, explained: frozenset[str] = EXPLAINED) -> int:
    """ACTIVE again with the law's command within the bound, and every later frame answered with the
    law's command for its own sample; returns the sensor periods it took."""
    cfg = run.cfg
    assert run.state_at_return is State.FAIL_SAFE, "the gap did not make the controller fail safe"
    assert run.reasons_at_return.get("TIMEOUT", 0) > 0
    law = _law(cfg)
    first = next((i for i, (_, _, _, out) in enumerate(run.post)
                  if out is not None and out.state is State.ACTIVE and out.cause == "sensor"
                  and out.z_source != "hold"), None)
    trail = [(c, None if o is None else (o.cause, o.state.name, o.counter_echo))
             for c, _, _, o in run.post[:20]]
    assert first is not None, f"never ACTIVE after the gap: {trail} {run.ctl.safety.counts_by_reason()}"
    periods = (run.post[first][0] - run.first_counter) % M
    bound = cfg.resync_frames + cfg.recover_after + SLACK
    assert periods <= bound, f"ACTIVE only {periods} sensor periods after the gap (bound {bound}): {trail}"
    reasons = run.ctl.safety.counts_by_reason()
    spurious = {r: n - run.reasons_at_return.get(r, 0) for r, n in reasons.items()
                if r not in explained and n > run.reasons_at_return.get(r, 0)}
    assert not spurious, f"faults the gap does not explain: {spurious} ({trail})"
    prev = run.outs[run.outs.index(run.post[first][3]) - 1]  # type: ignore[arg-type]
    for counter, y, z, out in run.post[first:]:
        assert out is not None and out.cause == "sensor" and out.z_source != "hold", (counter, out)
        assert out.state is State.ACTIVE and out.mode.name == "ACTIVE" and out.counter_echo == counter, out
        assert out.y_m == y, (counter, out.y_m, y)  # computed from this sample's displacement ...
        if z is not None:
            assert out.z_source == "frame" and out.z_mps == z  # ... and its velocity
        ref = law.compute(out.y_m, out.z_mps, prev.current1_a, prev.current2_a)
        assert (out.current1_a, out.current2_a) == (ref.current1_a, ref.current2_a), (counter, out)
        prev = out
    assert run.ctl.safety.counts_by_reason() == reasons  # no bad event once it is back
    return periods


CASES = {
    "100Hz-2s-alive-skipped": Gap(),
    "1kHz-2s-alive-skipped": Gap(rate_hz=1000.0, lost=2003),
    "alive-counter-matches": Gap(lost=208),  # 208 frames never sent: the next alive value, by chance
    "alive-counter-repeats": Gap(lost=207),  # the very alive value of the last frame, by chance
    "1kHz-2s-alive-matches": Gap(rate_hz=1000.0, lost=2000),  # exactly 2 s at 1 kHz: 2001 = 125*16 + 1
    "mid-resync-after-alive-skip": Gap(before="alive-skip"),
    "mid-jump-resync-run": Gap(before="jump"),
    "longer-than-modulo-ahead": Gap(rate_hz=1000.0, lost=M + 2003),
    "longer-than-modulo-behind": Gap(rate_hz=1000.0, lost=2 * M - 2003),
    "exactly-the-modulo": Gap(rate_hz=1000.0, lost=M),  # the counter lands on the expected value
    "exactly-the-modulo-fractional": Gap(rate_hz=1000.0, lost=M, config={"q": 0.98}),
    "exactly-the-modulo-estimated-fractional": Gap(rate_hz=1000.0, lost=M, velocity=False, config={"q": 0.7}),
    "counter-wraps-in-the-gap": Gap(start=M - 100),
    "estimated-velocity": Gap(velocity=False),
    "estimated-velocity-1kHz": Gap(rate_hz=1000.0, lost=2003, velocity=False),
    "resync-longer-than-recovery": Gap(config={"resync_frames": 6, "recover_after": 4}),
    "forged-jump-in-the-silence": Gap(forged=True),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_active_again_after_a_link_gap(case: str) -> None:
    run = run_gap(CASES[case])
    assert_recovered(run)


def test_the_plant_moved_beyond_the_per_sample_limits_across_the_gap() -> None:
    """The first frames after the gap differ from the last before it by more than max_step_m and
    max_accel_mps2 * T: they are not compared with the stale reference as if one sample had passed."""
    for g in (Gap(), Gap(rate_hz=1000.0, lost=2003), Gap(rate_hz=1000.0, lost=M), Gap(lost=207)):
        run = run_gap(g)
        assert run.jump_y > run.cfg.max_step_m
        assert run.jump_z > run.cfg.max_accel_mps2 * run.cfg.period_s
        assert_recovered(run)


@pytest.mark.parametrize(("rate_hz", "q", "velocity"), [(100.0, 1.0, True), (1000.0, 1.0, True),
                                                   (1000.0, 0.7, False)])
def test_a_sensor_that_took_no_samples_is_one_sample_on_and_its_jump_resynchronises(
        rate_hz: float, q: float, velocity: bool) -> None:
    """The counter is the sensor's clock: a sensor that took no sample for 2 s and goes on with the
    next counter is checked as one sample on - the plant moved, so its step is a range fault
    (STEP_TOO_LARGE, never scaled) - and a run of resync_frames frames re-synchronises to the new
    values: ACTIVE within the bound, the law's commands after. (With a fractional estimator and the
    frame's z the y/z check then waits for the estimator's memory of the old values to fade: it is
    not restarted on a value discontinuity, which would switch the check off for a forged stream.)"""
    run = run_gap(Gap(rate_hz=rate_hz, lost=0, pause=round(2 * rate_hz), velocity=velocity, config={"q": q}))
    assert run.jump_y > run.cfg.max_step_m
    assert_recovered(run, EXPLAINED | {"STEP_TOO_LARGE"})
    assert run.ctl.safety.counts_by_reason().get("STEP_TOO_LARGE", 0) >= 1


def test_a_frame_forged_into_the_silence_is_never_adopted_or_acted_on() -> None:
    run = run_gap(Gap(forged=True))
    assert run.forged_counter >= 0
    assert all(o.counter_echo != run.forged_counter for o in run.outs)
    assert not any(o.cause == "sensor" and o.z_source != "hold" and o.y_m == pytest.approx(0.05, abs=1e-3)
                   for o in run.outs)
    assert_recovered(run)


def test_timeouts_keep_coming_while_the_link_is_down_and_each_counts() -> None:
    """The gap itself: one timeout (a hold) per period once timeout_periods have passed, FAIL_SAFE
    (fail-safe currents, mode PASSIVE) from the fail_safe_after-th on, each echoing the last sample."""
    g = Gap()
    run = run_gap(g)
    cfg = run.cfg
    holds = [o for o in run.outs if o.cause == "timeout"]
    assert len(holds) == run.reasons_at_return["TIMEOUT"] == g.lost - math.ceil(cfg.timeout_periods) + 1
    last_before = (run.first_counter - g.lost - 1) % M
    assert all(o.counter_echo == last_before for o in holds)
    late = holds[cfg.fail_safe_after - 1:]
    assert all(o.state is State.FAIL_SAFE and o.mode.name == "PASSIVE" for o in late)
    fail_safe = (cfg.fail_safe_current1_a, cfg.fail_safe_current2_a)
    assert all((o.current1_a, o.current2_a) == fail_safe for o in late)


def test_a_forged_single_jump_after_the_link_is_back_is_still_not_adopted() -> None:
    """Gating kept: once ACTIVE again, one valid frame with counter + 30000 taking the real stream's
    next alive counter is neither echoed nor acted on; the real stream goes on after its clean run."""
    run = run_gap(Gap())
    assert_recovered(run)
    cfg, ctl, enc, dec = run.cfg, run.ctl, run.enc, run.dec
    T = cfg.period_ns
    last = run.post[-1][0]
    t0 = run.outs[-1].t_ns
    probe = enc.sensor((last + 1) % M, 0.0, 0.0)  # the real frame the forgery displaces (never sent)
    forger = Encoder(CONTRACT, corner=cfg.corner)
    while (forger.sensor(0, 0.0, 0.0).data[1] & 0x0F) != (probe.data[1] & 0x0F):
        pass  # the forger takes exactly that alive value with its next frame
    forged = (last + 30000) % M
    outs = [ctl.on_sensor(*dec.decode(forger.sensor(forged, 0.9, 0.0)), t0 + T // 3)]
    for i in range(1, 30):
        y, z = motion((t0 + i * T) / 1e9)
        out = ctl.on_sensor(*dec.decode(enc.sensor((last + 1 + i) % M, y, z)), t0 + i * T)
        outs.append(None if out is None else out.copy())
    assert all(o is None or o.counter_echo != forged for o in outs)
    assert not any(o is not None and o.cause == "sensor" and o.z_source != "hold" and o.y_m > 0.8
                   for o in outs)
    assert ctl.safety.reason_counts[7] == 0  # no real frame refused as stale after the forgery
    assert outs[-1] is not None and outs[-1].cause == "sensor" and outs[-1].z_source != "hold"
    assert outs[-1].counter_echo == (last + 30) % M and outs[-1].state is State.ACTIVE
