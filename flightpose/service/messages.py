"""What the service says, built from what it measured: the JSON lines it logs on stderr (an event's with its
id and severity), and the messages it publishes — an event, a frame's answer (its pose with the pose filter's
fields, or its rejection), the health report's latency statistics and resident memory. Builders only: the
service (``flightpose.service.service``) holds the topics' ``seq`` and the socket, and sends what these return.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time
from collections.abc import Iterable
from typing import Any

import numpy as np

from flightpose.estimate.record import FrameRecord
from flightpose.wire import housekeeping as H
from flightpose.wire import protocol as P
from flightpose.wire import telemetry as T
from flightpose.wire.pose import pose_message

# ---- structured logs ----------------------------------------------------------------------------


def log(level: str, event: str, text: str = "", **fields: Any) -> None:
    """One JSON object per line on stderr."""
    record = {"ts": round(time.time(), 6), "level": level, "component": "serve", "event": event, "text": text}
    record.update(fields)
    try:
        sys.stderr.write(json.dumps(record, default=str) + "\n")
        sys.stderr.flush()
    except (OSError, ValueError):  # stderr closed: logging must never take the service down
        pass


def log_event_line(ev: T.EventDef, text: str, fields: dict[str, Any], throttled: int = 0) -> None:
    """An event's JSON line: its text, id, severity and throttle count, and its ``data`` fields."""
    data = {name: fields[name] for name in ev.data}
    log(
        ev.severity.log_name,
        ev.name,
        text,
        event_id=ev.id,
        severity=ev.severity.value,
        throttled=throttled,
        **data,
    )


def log_event(name: str, /, **fields: Any) -> None:
    """Log a declared stderr-only event (telemetry.EVENTS, ``published`` False) where there is no
    service to raise it: start-up failures, the signal handler. EventError for an undeclared name,
    fields that do not match, or a published event (raise that with :meth:`Service.event`)."""
    ev = T.event_def(name)
    if ev.published:
        raise T.EventError(f"event {name} is published on topic event: raise it with Service.event")
    log_event_line(ev, ev.text(fields), fields)


# ---- published messages -------------------------------------------------------------------------


def event_message(seq: int, ev: T.EventDef, text: str, throttled: int) -> H.EventMessage:
    """Topic event's message for the declared event ``ev`` (its ``text`` filled in; ``throttled``: the
    occurrences its throttle suppressed since the last one sent), stamped now."""
    return H.EventMessage(
        seq=seq,
        id=ev.id,
        name=ev.name,
        severity=ev.severity.value,
        text=text,
        throttled=throttled,
        stamp=P.Stamp.from_ns(time.time_ns()),
    )


def latency_stats(latencies_ms: Iterable[float]) -> H.LatencyStats:
    """A health message's end-to-end latency percentiles (ms) over the window of answered frames."""
    lat = np.asarray(latencies_ms, dtype=np.float64)
    if not lat.size:
        return H.LatencyStats()
    p50, p90, p99 = (float(v) for v in np.percentile(lat, [50, 90, 99]))
    return H.LatencyStats(count=int(lat.size), p50=p50, p90=p90, p99=p99, max=float(lat.max()))


def resident_bytes() -> tuple[int, int]:
    """(current RSS, peak RSS) in bytes, peak ≥ current: the kernel's high-water mark (ru_maxrss) is
    updated lazily and counts a little less than /proc/self/statm, so it can lag the current value."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    try:
        with open("/proc/self/statm") as f:
            rss = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        rss = peak
    return rss, max(peak, rss)


def answer_message(
    header: P.FrameHeader,
    estimate,
    record: FrameRecord,
    *,
    seq: int,
    times: dict[str, float],
    deadline: float,
    late: bool,
    sha256: str,
    track_fields: dict[str, Any],
) -> P.PoseMessage:
    """The answer to an estimated frame: the pose and the path that produced it (``record``), the pose
    filter's fields (``track_fields``, ``filter_fields``'s; empty without --track), the stage times (ms)
    and the deadline's verdict."""
    pose_from = record.pose_from
    placed_by = (record.placed_by or None) if "fovea" in (pose_from, record.refine_start) else None
    has_pose = estimate.status in ("ok", "predicted")  # the frame's own pose, or the track's prediction
    return P.PoseMessage(
        seq=seq,
        frame_id=header.frame_id,
        stamp=header.stamp,
        status=estimate.status,
        pose_from=pose_from,
        fovea_placed_by=placed_by,
        fovea_skipped=record.fovea_skipped,
        refine_start=record.refine_start or None,
        refine_skipped=record.refine_skipped,
        refine_score=P.finite_or_none(float(record.refine_score)),
        **pose_message(estimate.R if has_pose else None, estimate.t, estimate.covariance),
        **track_fields,
        score=float(estimate.score),
        inliers=int(estimate.inliers),
        correspondences=int(estimate.correspondences),
        reprojection_rms_px=P.finite_or_none(float(estimate.reprojection_rms_px)),
        timings_ms=P.StageTimes(**times),
        deadline_ms=deadline,
        late=late,
        verdict="late" if late else "met",
        model_sha256=sha256,
    )


def filter_fields(r) -> dict[str, Any]:
    """A pose message's filter fields from the filter's step ``r`` (a TrackResult)."""
    out: dict[str, Any] = {
        "mode": r.mode,
        "gated_out": bool(r.gated_out),
        "mahalanobis": P.finite_or_none(float(r.mahalanobis)),
    }
    if r.has_track:
        out.update(pose_message(r.R, r.t, r.covariance, filtered=True))  # the filter: mm, as the pose
    return out


def rejection_message(
    err: P.ProtocolError, header: P.FrameHeader | None, *, seq: int, times: dict[str, float], sha256: str
) -> P.PoseMessage:
    """The answer to a rejected frame: its reason and detail, the stage times it took (``header``: None
    when the header itself was the fault; the error then carries what it could read of it)."""
    return P.PoseMessage(
        seq=seq,
        frame_id=header.frame_id if header is not None else err.frame_id,
        stamp=header.stamp if header is not None else err.stamp,
        status="rejected",
        reason=err.reason,
        detail=err.text,
        timings_ms=P.StageTimes(**times),
        model_sha256=sha256,
    )
