"""Decode a raw frame with :class:`bridge.codec.Decoder` and record the signals it carries."""

from __future__ import annotations

from typing import Any

import can


def record_decoded(rec: Any, decoder: Any, msg: can.Message, t_ns: int | None = None) -> Any:
    """Decode ``msg`` and queue the frame on ``rec`` (sensor, command or status channel).

    ``t_ns`` defaults to ``msg.timestamp`` in nanoseconds. Returns the :class:`bridge.codec.Reject`
    of the decode; rejected frames are not recorded as signals (their raw frame still is, by the
    caller). Never raises.
    """
    from bridge.codec import DamperCommandFrame, Reject, SensorFrame, StatusFrame

    reject, frame = decoder.decode(msg)
    if reject is not Reject.OK or frame is None:
        return reject
    t = round(msg.timestamp * 1e9) if t_ns is None else t_ns
    if isinstance(frame, SensorFrame):
        rec.sensor(t, frame)
    elif isinstance(frame, DamperCommandFrame):
        rec.command(t, frame)
    elif isinstance(frame, StatusFrame):
        rec.status(t, frame)
    return reject
