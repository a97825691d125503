"""The service's dictionary: every event, counter and stage, declared once (F´ style).

The service raises events and bumps counters only by the names declared here: an event by its name and
the named fields of its format (``Service.event("FRAME_STALE", frame_id=…, age_ms=…, deadline_ms=…)``;
an undeclared name, a missing or an extra field is an EventError), a counter by its name (an
undeclared one is a KeyError). The wire's stage times (``protocol.StageTimes``, a pose message's
``timings_ms``) and the estimator's (``flightpose.estimate.record.FrameRecord.times``) are built from
``STAGES``. docs/protocol.md is written from these tables, the message models of
:mod:`flightpose.wire.protocol` and the defaults of ``flightpose.service.config.ServiceConfig`` by
:mod:`flightpose.service.protocol_doc`; this module imports neither the service nor the document, so
that the service can import it.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import string
import threading
import time
from dataclasses import dataclass
from typing import Any


class Severity(enum.Enum):
    """An F´ event severity (``protocol.Severity`` on the wire) with the Python log level of its
    stderr line."""

    DIAGNOSTIC = ("DIAGNOSTIC", logging.DEBUG)
    ACTIVITY_LO = ("ACTIVITY_LO", logging.INFO)
    ACTIVITY_HI = ("ACTIVITY_HI", logging.INFO)
    WARNING_LO = ("WARNING_LO", logging.WARNING)
    WARNING_HI = ("WARNING_HI", logging.ERROR)
    FATAL = ("FATAL", logging.CRITICAL)

    def __new__(cls, wire: str, log_level: int):
        member = object.__new__(cls)
        member._value_ = wire
        member.log_level = log_level
        return member

    @property
    def log_name(self) -> str:
        """The ``level`` of the JSON log line: debug, info, warning, error or critical."""
        return logging.getLevelName(self.log_level).lower()


#: keys of every event's JSON log line (flightpose.service.messages.log); no event field may take one
LOG_KEYS = ("ts", "level", "component", "event", "text", "event_id", "severity", "throttled")


class EventError(ValueError):
    """An event raised by an undeclared name, or with fields that do not match its declaration."""


def _format_fields(fmt: str) -> frozenset[str]:
    """The named fields of a ``str.format`` string (``{name}``, ``{name:spec}``)."""
    return frozenset(name for _, name, _, _ in string.Formatter().parse(fmt) if name is not None)


@dataclass(frozen=True)
class EventDef:
    """One event, declared once (F´ Events.fppi): id, severity, and the format of its text.

    ``format`` is ``str.format`` text with named fields; a tuple of formats is a choice, made by which
    fields are given (exactly those of one format). ``lists``: {field: (item format, separator)} for a
    list-valued field, whose items (a map filled by name, else a value filled into ``{}``) are joined
    before the text is filled. ``data``: fields that go to the log line only, not into the text.
    ``published`` False: the event is logged to stderr and never sent on topic ``event`` (start-up
    failures, before there is a socket; lines that must not interleave with the estimator's sends).
    """

    id: int
    name: str
    severity: Severity
    format: str | tuple[str, ...]
    meaning: str
    throttle: int = 0  # at most this many sent per throttle_window_s (0: never throttled)
    throttle_window_s: float = 1.0
    lists: dict[str, tuple[str, str]] = dataclasses.field(default_factory=dict)
    data: tuple[str, ...] = ()
    published: bool = True

    def __post_init__(self):
        names = set(self.data).union(*(_format_fields(f) for f in self.formats))
        bad = sorted(n for n in names if not n.isidentifier())
        clash = sorted(names & set(LOG_KEYS))
        lists = sorted(set(self.lists) - names)
        if bad or clash or lists:
            raise ValueError(
                f"event {self.name}: expected named fields that are not log keys {LOG_KEYS}, found "
                f"not names {bad}, log keys {clash}, lists of no field {lists}"
            )

    @property
    def formats(self) -> tuple[str, ...]:
        return (self.format,) if isinstance(self.format, str) else self.format

    def text(self, fields: dict[str, Any]) -> str:
        """The event's text with ``fields`` filled in; EventError when they are not exactly the fields
        of one of its formats (plus ``data``) or do not fit its format specs."""
        given = set(fields)
        choices = [_format_fields(f) | set(self.data) for f in self.formats]
        if given not in choices:
            expected = " or ".join(str(sorted(c)) for c in choices)
            near = min(choices, key=lambda c: len(c ^ given))  # the format the caller most likely meant
            raise EventError(
                f"event {self.name}: expected fields {expected}, found {sorted(given)}: "
                f"missing {sorted(near - given)}, extra {sorted(given - near)}"
            )
        fmt = self.formats[choices.index(given)]
        try:
            values = {k: self._join(k, v) for k, v in fields.items() if k not in self.data}
            return fmt.format(**values)
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise EventError(f"event {self.name}: the fields do not fit {fmt!r}: {exc!r}") from None

    def _join(self, name: str, value: Any) -> Any:
        if name not in self.lists:
            return value
        item, sep = self.lists[name]
        wanted = _format_fields(item)
        parts = []
        for v in value:
            if isinstance(v, dict):
                if set(v) != wanted:
                    raise KeyError(f"{name} items: expected keys {sorted(wanted)}, found {sorted(v)}")
                parts.append(item.format(**v))
            else:
                parts.append(item.format(v))
        return sep.join(parts)


@dataclass(frozen=True)
class CounterDef:
    name: str
    unit: str
    meaning: str


@dataclass(frozen=True)
class StageDef:
    """One stage of a frame, declared once: its name (the key of the pose message's ``timings_ms``, the
    wire's ``StageTimes`` field), what it spans (that field's description), its default budget, and who
    times it: the estimator (``estimator``: ``flightpose.estimate.record.FrameRecord.times``, seconds)
    or the service around it (ms)."""

    name: str
    meaning: str
    budget_share: float  # default stage budget as a share of the end-to-end budget
    estimator: bool = False


_STARTED = (
    "model {model} sha256 {sha256:.16}… frames {frames} out {out} budget {budget_ms:g} ms threads {threads} "
    "modes {modes} curve "
)
_LINK_ENDED = "a frame connection ended (peer closed or restarted, or a part over MAXMSGSIZE)"

EVENTS: tuple[EventDef, ...] = (
    EventDef(
        1,
        "SERVICE_STARTED",
        Severity.ACTIVITY_HI,
        (_STARTED + "off", _STARTED + "on ({curve_clients} client keys)"),
        "the service is up: model, sha256, endpoints, budget, threads",
        lists={"modes": ("{}", ",")},
    ),
    EventDef(
        2,
        "SERVICE_STOPPING",
        Severity.ACTIVITY_HI,
        "draining: answering the frame in the slot, then the final health",
        "SIGINT/SIGTERM received: draining, final health follows",
    ),
    EventDef(
        3,
        "FRAME_REJECTED",
        Severity.WARNING_LO,
        "frame {frame_id}: {reason}: {detail}",
        "a frame was answered with status rejected (reason in text)",
        throttle=5,
    ),
    EventDef(
        4,
        "DEADLINE_MISS",
        Severity.WARNING_HI,
        "frame {frame_id}: {total_ms:.1f} ms, deadline {deadline_ms:g} ms (session {session_ms:.1f} ms)",
        "a result was published after its deadline (marked late)",
        throttle=1,
    ),
    EventDef(
        5,
        "STAGE_OVERRUN",
        Severity.WARNING_LO,
        "frame {frame_id}: {stages}",
        "a stage took longer than its own budget",
        throttle=1,
        lists={"stages": ("{stage} {took_ms:.1f}/{budget_ms:.1f} ms", ", ")},
    ),
    EventDef(
        6,
        "FRAME_STALE",
        Severity.WARNING_LO,
        "frame {frame_id}: {age_ms:.1f} ms old at dequeue, deadline {deadline_ms:g} ms: dropped",
        "a frame was older than its deadline when the estimator took it: dropped, not answered",
        throttle=1,
    ),
    EventDef(
        7,
        "FRAMES_SUPERSEDED",
        Severity.ACTIVITY_LO,
        "{replaced} frames replaced by newer ones before the estimator took them ({total} in all)",
        "newer frames replaced ones the estimator had not taken yet (overrun / cycle slip)",
        throttle=1,
        throttle_window_s=5.0,
    ),
    EventDef(
        8,
        "ESTIMATOR_ERROR",
        Severity.WARNING_HI,
        "frame {frame_id}: {error}: {detail}",
        "the estimator raised on a frame (answered internal_error)",
        throttle=1,
    ),
    EventDef(
        9,
        "MODEL_LOAD_FAILED",
        Severity.FATAL,
        "cannot load model {path}: {detail}",
        "start-up: the model file is missing or invalid; exit code 2",
        data=("error",),
        published=False,
    ),
    EventDef(
        10,
        "ENDPOINT_FAILED",
        Severity.FATAL,
        "cannot open {frames} / {out}: {detail}",
        "start-up: an endpoint could not be bound/connected; exit code 2",
        published=False,
    ),
    EventDef(
        11,
        "PEER_REFUSED",
        Severity.WARNING_HI,
        (
            "{socket} socket: the ZAP handler refused the client's key (status {status})",
            "{socket} socket: handshake protocol error {error} (no CURVE, or another server key)",
            "{socket} socket: handshake failed ({cause})",
        ),
        "a connection to the frame or output socket failed its handshake: no CURVE, another server key, "
        "a client key not in the allow-list, or a peer that broke off (socket monitor)",
        throttle=1,
        throttle_window_s=5.0,
    ),
    EventDef(
        12,
        "FRAME_LINK_DROPPED",
        Severity.WARNING_LO,
        (_LINK_ENDED, _LINK_ENDED + "; reconnected to {endpoint}"),
        "a frame-socket connection ended after its handshake: the camera closed or restarted, or it sent a "
        "message part over MAXMSGSIZE, which libzmq drops with the connection (socket monitor); a "
        "connecting frame socket is reconnected",
        throttle=1,
    ),
    EventDef(
        13,
        "DECODER_MESSAGE",
        Severity.WARNING_LO,
        "frame {frame_id}: {lines:.400}",
        "libjpeg, libpng or OpenCV printed a message while decoding a frame (captured from stderr; the "
        "text is in the event)",
        throttle=1,
        throttle_window_s=5.0,
        lists={"lines": ("{}", " | ")},
    ),
    EventDef(
        14,
        "AUTH_SETUP_FAILED",
        Severity.FATAL,
        "cannot set up CURVE: {detail}",
        "start-up: the --curve-key file or the --curve-clients directory is missing or invalid; exit code 2",
        published=False,
    ),
    EventDef(
        15,
        "ENDPOINTS",
        Severity.ACTIVITY_HI,
        "listening",
        "start-up: the sockets are open; the log line gives the endpoints in use (a `*` port resolved), "
        "the thread pools and the model's sha256",
        data=("frames", "out", "threads", "sha256"),
        published=False,
    ),
    EventDef(
        16,
        "SIGNAL",
        Severity.ACTIVITY_HI,
        "received {signal}",
        "SIGINT or SIGTERM arrived; SERVICE_STOPPING follows (logged from the signal handler, which "
        "must not publish)",
        published=False,
    ),
    EventDef(
        17,
        "SERVICE_STOPPED",
        Severity.ACTIVITY_HI,
        "final health sent",
        "the final health is out (the last message published); the log line gives the counters",
        data=("counters",),
        published=False,
    ),
    EventDef(
        18,
        "TRACKER_ERROR",
        Severity.WARNING_HI,
        "frame {frame_id}: {error}: {detail}",
        "the pose filter (--track) raised on a frame: the track is reset and the pose published unfiltered",
        published=False,
    ),
    EventDef(
        19,
        "REFINE_POOL_LOST",
        Severity.WARNING_HI,
        "frame {frame_id}: the refinement's start pool worker is gone; its starts run in the service",
        "the worker process that fits a network start's further starts (--threads 2 or more) died: the "
        "answers stay the same, acquisition and re-acquisition take longer (raised once)",
    ),
)

COUNTERS: tuple[CounterDef, ...] = (
    CounterDef("frames_received", "frames", "messages taken off the frame socket by the receiver thread"),
    CounterDef(
        "frames_superseded",
        "frames",
        "replaced in the one-slot buffer by a newer frame before the estimator took them",
    ),
    CounterDef("frames_stale", "frames", "older than their deadline when taken by the estimator: dropped"),
    CounterDef("frames_accepted", "frames", "taken by the estimator and answered (one pose message each)"),
    CounterDef("frames_rejected", "frames", "accepted frames answered with status rejected"),
    CounterDef("poses_ok", "frames", "answered with status ok"),
    CounterDef(
        "poses_predicted",
        "frames",
        "answered with status predicted (a held track's prediction: the frame supports no pose)",
    ),
    CounterDef("poses_lost", "frames", "answered with status lost (a track past its coast time)"),
    CounterDef("poses_no_target", "frames", "answered with status no_target"),
    CounterDef("poses_too_few_inliers", "frames", "answered with status too_few_inliers"),
    CounterDef("poses_pnp_failed", "frames", "answered with status pnp_failed"),
    CounterDef("poses_passes_disagree", "frames", "answered with status passes_disagree"),
    CounterDef("fovea_skipped_deadline", "frames", "fovea pass skipped: the budget could not afford it"),
    CounterDef("poses_from_wide", "frames", "answered from the wide pass (no fovea pass, or it was skipped)"),
    CounterDef("poses_from_fovea", "frames", "answered from the fovea pass (not refined)"),
    CounterDef("poses_from_refined", "frames", "answered from the model-based refinement"),
    CounterDef(
        "poses_from_tracked",
        "frames",
        "answered from the pose filter's prediction (serve --track: the refinement lost the target)",
    ),
    CounterDef("detector_offered", "frames", "tracked frames the detector process took (serve --track)"),
    CounterDef("detector_fused", "poses", "detector poses fused at their frame's stamp (serve --track)"),
    CounterDef("detector_restarts", "tracks", "tracks restarted from a detector pose the gate rejected"),
    CounterDef(
        "detector_voted_in",
        "poses",
        "detector poses whose silhouette the frame's appearance favoured over the track's own fit (trusted "
        "over the track where the gate rejected them)",
    ),
    CounterDef(
        "detector_voted_out",
        "poses",
        "detector poses the gate rejected whose silhouette the frame's appearance did not favour over the "
        "track's own fit (a confirmed track kept; a tentative one restarts from them, without its rates)",
    ),
    CounterDef(
        "refine_pool_starts",
        "starts",
        "refinement starts sent to the start pool's worker process (--threads 2 or more)",
    ),
    CounterDef(
        "loop_reacquired",
        "frames",
        "tracked frames the refinement lost the target on, answered by the single-frame path on the frame "
        "itself (its refinement confirmed the pose)",
    ),
    CounterDef("refine_skipped_deadline", "frames", "refinement skipped: the budget could not afford it"),
    CounterDef("refine_skipped_not_converged", "frames", "refinement ran but did not converge: network pose"),
    CounterDef(
        "refine_skipped_too_small",
        "frames",
        "refinement not run: the target smaller than it was calibrated for",
    ),
    CounterDef("deadline_misses", "frames", "answers published late (after their deadline)"),
    CounterDef("stage_overruns", "stages", "stage executions over their stage budget (all stages)"),
    CounterDef("estimator_errors", "frames", "frames on which the estimator raised"),
    CounterDef("pose_messages", "messages", "messages published on topic pose"),
    CounterDef("event_messages", "messages", "messages published on topic event"),
    CounterDef("events_throttled", "events", "events suppressed by their throttle"),
    CounterDef("health_messages", "messages", "messages published on topic health (before this one)"),
    CounterDef(
        "peers_refused",
        "connections",
        "connection attempts to the frame or output socket that failed their handshake (PEER_REFUSED)",
    ),
    CounterDef(
        "frame_link_drops",
        "connections",
        "frame-socket connections that ended after their handshake, oversized parts included "
        "(FRAME_LINK_DROPPED)",
    ),
    CounterDef("decoder_messages", "messages", "decoder messages captured from stderr (DECODER_MESSAGE)"),
)

STAGES: tuple[StageDef, ...] = (
    StageDef("queue", "receipt → taken by the estimator (time in the one-slot buffer)", 0.10),
    StageDef("parse", "header parse and validation", 0.05),
    StageDef("decode", "pixel decode (zero-copy view for raw, cv2.imdecode for JPEG/PNG)", 0.15),
    StageDef("warp", "warp to the internal camera", 0.10, estimator=True),
    StageDef("session", "ONNX Runtime session run", 0.60, estimator=True),
    StageDef(
        "fusion", "multi-scale fusion + RANSAC-PnP + map back to the sensor camera", 0.25, estimator=True
    ),
    StageDef(
        "fovea_warp",
        "the fovea pass: the virtual camera's resampling of the raw frame (0 when it did not run)",
        0.10,
        estimator=True,
    ),
    StageDef(
        "fovea_session", "the fovea pass: ONNX Runtime session run (the same network)", 0.60, estimator=True
    ),
    StageDef(
        "fovea_fusion",
        "the fovea pass: fusion in the virtual camera, back to the sensor",
        0.25,
        estimator=True,
    ),
    StageDef(
        "refine",
        "model-based refinement: the mesh's silhouette aligned to the full frame (0 when it did not run)",
        0.40,
        estimator=True,
    ),
    StageDef("total", "receipt → message ready to publish: the end-to-end budget", 1.00),
)

EVENT_BY_NAME = {e.name: e for e in EVENTS}


def event_def(name: str) -> EventDef:
    """The declaration of event ``name``; EventError when there is none."""
    try:
        return EVENT_BY_NAME[name]
    except KeyError:
        raise EventError(f"event {name!r} is not declared in flightpose.wire.telemetry.EVENTS") from None


STAGE_NAMES = tuple(s.name for s in STAGES)
#: the stages the estimator times (``flightpose.estimate.record.FrameRecord.times``), in order
ESTIMATOR_STAGES = tuple(s.name for s in STAGES if s.estimator)


class Counters:
    """The declared counters; thread-safe (the receiver and estimator threads both count)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._values = {c.name: 0 for c in COUNTERS}

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            if name not in self._values:
                raise KeyError(f"counter {name!r} is not declared in flightpose.wire.telemetry.COUNTERS")
            self._values[name] += n

    def __getitem__(self, name: str) -> int:
        return self._values[name]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


class EventThrottle:
    """Per-event throttle: at most ``throttle`` sends per window; suppressed ones are counted and
    reported in the ``throttled`` field of the next one sent."""

    def __init__(self, clock=time.monotonic):
        self._clock = clock
        self._window: dict[str, tuple[float, int]] = {}
        self._suppressed: dict[str, int] = {}

    def admit(self, name: str) -> tuple[bool, int]:
        """(send?, suppressed count to report) for one occurrence of event ``name``."""
        ev = EVENT_BY_NAME[name]
        if ev.throttle <= 0:
            return True, 0
        now = self._clock()
        start, sent = self._window.get(name, (now, 0))
        if now - start >= ev.throttle_window_s:
            start, sent = now, 0
        if sent >= ev.throttle:
            self._window[name] = (start, sent)
            self._suppressed[name] = self._suppressed.get(name, 0) + 1
            return False, 0
        self._window[name] = (start, sent + 1)
        return True, self._suppressed.pop(name, 0)
