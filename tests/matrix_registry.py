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
}
