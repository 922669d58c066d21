"""Matrix rows for tests that carry no ``@pytest.mark.matrix`` decorator of their own.

``tests/matrix_plugin.py`` adds the ``matrix`` marker to each test named here at collection time
(test id without its parameters -> the marker's texts; ``{name}`` fields are filled from the test's
parameters), exactly as the decorator would. Used for test files that were being written by other
work when the matrix landed (the attack and SecOC tests); a decorator on the test itself wins.
Each row's ``observed`` is the verdict of that test's own assertions.
"""

from __future__ import annotations

ATTACKS = "tests/test_attacks.py::"
SECOC = "tests/test_secoc.py::"

GATING = "tests/test_gating.py::"
AUTH = "tests/test_attacks_auth.py::"


def _row(case: str, injected: str, expected: str, data_lost: str = "none") -> dict[str, str]:
    return {"case": case, "injected": injected, "expected": expected, "data_lost": data_lost}


REGISTRY: dict[str, dict[str, str]] = {
    ATTACKS + "test_forged_commands_do_not_take_over_the_plant": dict(
        case="forged DAMPER_CMD, auth off ({order})",
        injected="300 forged +-5 A commands, alive counter +1 after each real one",
        expected="0 forged commands applied; current within range and di/dt limit; CONTESTED -> fail-safe; "
                 "period-1 again after the attack",
        data_lost="the real commands of the contested periods (fail-safe instead)"),
    ATTACKS + "test_a_second_controller_on_the_bus_is_detected_and_fails_safe": dict(
        case="second controller on the bus, auth off",
        injected="a second controller (K2 = -6) answering every SENSOR frame, racing the real one",
        expected="detected within contest_after periods; fail-safe + CONTESTED; <= 1 of its commands applied",
        data_lost="commands while contested (fail-safe)"),
    ATTACKS + "test_forged_sensor_stream_after_the_sensor_goes_quiet": dict(
        case="forged SENSOR stream, auth off",
        injected="real sensor quiet; 400 forged frames (own counter, values that commanded 3.5 A+); then "
                 "interleaved with the real sensor",
        expected="no command computed from a forged frame; FAIL_SAFE; interleaving -> CONTESTED",
        data_lost="none (forged frames only)"),
    ATTACKS + "test_one_forged_counter_jump_does_not_lock_the_controller_out": dict(
        case="counter-jump forgery (+30000), auth off",
        injected="one valid SENSOR frame, sample counter +30000, taking the next alive counter",
        expected="not acted on, not adopted; real stream re-synchronised after resync_frames; no lock-out",
        data_lost="the real frame whose alive counter was taken + resync_frames periods held"),
    ATTACKS + "test_a_velocity_jump_is_refused": dict(
        case="velocity jump 0.05 -> 32 m/s, auth off",
        injected="one SENSOR frame with z = 32 m/s between 0.05 m/s frames",
        expected="refused as implausible (range and step); no 5 A command; RANGE_ERROR",
        data_lost="the implausible sample"),
    ATTACKS + "test_a_garbage_flood_triggers_no_extra_commands": dict(
        case="garbage flood on the SENSOR id, auth off",
        injected="100 random frames per period between the real ones (40,000 in 400 periods)",
        expected="at most one command per period; ACTIVE and period-1 after the flood",
        data_lost="periods whose real frame followed a CRC-valid garbage frame (no command)"),
    ATTACKS + "test_live_loop_under_a_garbage_flood_sends_one_command_per_sensor_frame": dict(
        case="garbage flood, live loop on a virtual bus",
        injected="CRC-valid-looking garbage between real 100 Hz SENSOR frames",
        expected="commands out = sensor frames answered, not frames in",
        data_lost="none"),
    ATTACKS + "test_attacks_across_processes_in_a_private_network_namespace": dict(
        case="{attacker} as a separate process (udp_multicast, private netns)",
        injected="plant, controller and the attacker as separate processes on one bus",
        expected="gating holds across processes: no forged command acted on, fail-safe while contested",
        data_lost="commands while contested"),
    SECOC + "test_a_node_with_another_key_gets_no_session": dict(
        case="SecOC: a node with another key",
        injected="handshake attempted with a different AES-128 key",
        expected="no session established", data_lost="none"),
    SECOC + "test_replayed_handshake_does_not_move_the_plant": dict(
        case="SecOC: replayed handshake",
        injected="a recorded handshake replayed to the plant",
        expected="the plant's session does not move", data_lost="none"),
    SECOC + "test_replay_forgery_and_missing_authenticators_are_rejected_and_counted": dict(
        case="SecOC: replay, forgery, missing authenticator ({contract})",
        injected="replayed, forged and unauthenticated frames",
        expected="each rejected and counted", data_lost="the rejected frames"),
    SECOC + "test_a_frame_of_another_session_does_not_verify": dict(
        case="SecOC: cross-session replay",
        injected="a frame signed in another session",
        expected="verification fails", data_lost="the replayed frame"),
    SECOC + "test_no_session_frames_go_out_unsigned_and_are_not_accepted": dict(
        case="SecOC: frames before a session",
        injected="frames sent with no session established",
        expected="not accepted", data_lost="frames before the handshake"),
    GATING + "test_gate_applies_one_fresh_command_per_sample_and_refuses_the_rest": _row(
        "damper gate: several commands for one sample", "more than one DAMPER_CMD per sensor sample",
        "one fresh command applied, the rest refused and counted", "the refused commands"),
    GATING + "test_gate_is_contested_by_two_sequences_and_recovers_after_clean_periods": _row(
        "damper gate: two command sequences", "two interleaved DAMPER_CMD alive sequences",
        "contested -> fail-safe current; recovers after clean periods", "commands while contested"),
    GATING + "test_gate_test_mode_only_when_expected": _row(
        "damper gate: unexpected TEST mode", "TEST-mode commands when TEST is not expected",
        "not acted on", "the TEST commands"),
    GATING + "test_plant_core_holds_fail_safe_while_contested_and_reports_it": _row(
        "damper: contested command stream", "a second command sender",
        "fail-safe held while contested; PLANT_STATUS reports CONTESTED", "commands while contested"),
    GATING + "test_actuator_rate_limit_bounds_di_dt_through_the_lag_and_not_the_fall_to_fail_safe": _row(
        "damper: current step (di/dt)", "a full-scale current step command",
        "|dI/dt| within the gate's limit; the fall to the fail-safe current is not rate limited"),
    GATING + "test_a_counter_is_adopted_only_from_a_frame_that_passed_every_check": _row(
        "controller: counter adoption", "a frame with a new sample counter that fails a check",
        "its counter is not adopted", "the failing frame"),
    GATING + "test_the_step_limit_is_not_scaled_by_a_counter_jump": _row(
        "controller: step limit vs counter jump", "a counter jump with a large displacement step",
        "the per-sample step limit is not multiplied by the jump", "the implausible frame"),
    GATING + "test_velocity_range_and_step": _row(
        "controller: velocity plausibility", "velocities outside the range / with too large a step",
        "refused as implausible", "the implausible samples"),
    GATING + "test_second_sensor_sender_is_contested_and_fails_safe": _row(
        "controller: second SENSOR sender", "two interleaved SENSOR counter sequences",
        "CONTESTED -> FAIL_SAFE", "samples while contested"),
    GATING + "test_rejected_frames_add_no_command_to_a_period_and_holds_keep_the_period_rate": _row(
        "controller: rejected frames and the command rate", "rejected frames between the real ones",
        "no extra command in a period; holds at the period rate", "the rejected frames"),
    AUTH + "test_forged_commands_are_never_applied": _row(
        "SecOC on: forged DAMPER_CMD", "forged commands without a valid MAC", "0 applied; loop unaffected",
        "the forged frames"),
    AUTH + "test_forged_sensor_stream_is_never_used": _row(
        "SecOC on: forged SENSOR stream", "forged sensor frames without a valid MAC", "never used",
        "the forged frames"),
    AUTH + "test_a_node_without_the_key_gets_nothing_through": _row(
        "SecOC on: a node without the key", "frames from a node without the key", "nothing accepted",
        "its frames"),
    AUTH + "test_cross_session_replay_between_processes": _row(
        "SecOC on: cross-session replay (processes)", "a recorded session replayed into a new one",
        "0 replayed frames acted on", "the replayed frames"),
    AUTH + "test_forged_commands_between_processes": _row(
        "SecOC on: forged commands (processes)", "a forger process on the shared bus",
        "0 forged commands acted on; the legitimate loop stays period-1", "the forged frames"),
}
