"""The service's housekeeping messages (docs/protocol.md): a declared event (topic ``event``) and the
periodic health report (topic ``health``), beside the frame and pose messages of
:mod:`flightpose.wire.protocol`, whose version, stamp and field conventions they share. The events and
counters they carry are declared in :mod:`flightpose.wire.telemetry`.
"""

from __future__ import annotations

from typing import Literal

from flightpose.wire.protocol import LATENCY_WINDOW, PROTOCOL_VERSION, Stamp, WireMessage, described

Severity = Literal["DIAGNOSTIC", "ACTIVITY_LO", "ACTIVITY_HI", "WARNING_LO", "WARNING_HI", "FATAL"]


class EventMessage(WireMessage):
    """A declared event (topic ``event``); ids and severities are in the events table below."""

    protocol: int = described("protocol version", default=PROTOCOL_VERSION)
    seq: int = described(
        "event message counter, from 0 at start-up, +1 per message: tells occurrences apart, a gap is a "
        "lost message"
    )
    id: int = described("the event's type id (events table; every FRAME_REJECTED has the same id)")
    name: str = described("event name")
    severity: Severity = described("F´ severity")
    text: str = described("what happened, with the values")
    throttled: int = described(
        "occurrences of this event suppressed by its throttle since the last one sent", default=0
    )
    stamp: Stamp = described("when the service raised it (unix base)")


class LatencyStats(WireMessage):
    """Percentiles of end-to-end latency (receipt → publication) over the last frames."""

    count: int = described(f"frames in the window (last {LATENCY_WINDOW} served frames)", default=0)
    p50: float | None = described("median", "ms", default=None)
    p90: float | None = described("90th percentile", "ms", default=None)
    p99: float | None = described("99th percentile", "ms", default=None)
    max: float | None = described("largest in the window", "ms", default=None)


class HealthMessage(WireMessage):
    """Periodic housekeeping (topic ``health``), every --health-period seconds and once at shutdown."""

    protocol: int = described("protocol version", default=PROTOCOL_VERSION)
    seq: int = described(
        "health message counter, from 0 at start-up, +1 per message: a gap is a lost message"
    )
    stamp: Stamp = described("when it was sent (unix base)")
    uptime_s: float = described("time since the service started (monotonic)", "s")
    final: bool = described("true for the last message, sent while shutting down", default=False)
    state: Literal["running", "draining"] = described("service state")
    counters: dict[str, int] = described("every counter of the counters table, by name")
    rejections: dict[str, int] = described("rejected frames by reason")
    latency_ms: LatencyStats = described("end-to-end latency, receipt → publication", "ms")
    deadline_misses: int = described("frames whose result was late (same as counters.deadline_misses)")
    stage_max_ms: dict[str, float] = described("high-water mark of each stage since start-up, by stage", "ms")
    stage_budget_ms: dict[str, float] = described("budget of each stage, by stage", "ms")
    stage_misses: dict[str, int] = described("frames in which a stage exceeded its own budget, by stage")
    budget_ms: float = described("the default end-to-end budget (--budget-ms)", "ms")
    threads: int = described("compute threads (ORT intra-op, OpenCV, BLAS), --threads")
    rss_bytes: int = described("resident set size of the process", "B")
    rss_peak_bytes: int = described("peak resident set size since start-up (≥ rss_bytes)", "B")
    model_sha256: str = described("sha256 of the ONNX file in use")
    model_name: str = described("the object the model was trained for")
