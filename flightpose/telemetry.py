"""The service's dictionary: every event, counter and stage, declared once (F´ style).

The service raises events and bumps counters only by the names declared here: an event by its name and
the named fields of its format (``Service.event("FRAME_STALE", frame_id=…, age_ms=…, deadline_ms=…)``;
an undeclared name, a missing or an extra field is an EventError), a counter by its name (an
undeclared one is a KeyError). docs/protocol.md is written from these tables, the message models of
:mod:`flightpose.protocol` and the defaults of ``flightpose.service.ServiceConfig``::

    python -m flightpose.telemetry --write-docs docs/protocol.md    # regenerate
    python -m flightpose.telemetry --check-docs docs/protocol.md    # non-zero exit when stale
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import logging
import string
import sys
import threading
import time
import types
import typing
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel

from flightpose import protocol as P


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


#: keys of every event's JSON log line (flightpose.service.log); no event field may take one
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
    name: str
    meaning: str
    budget_share: float  # default stage budget as a share of the end-to-end budget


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
    CounterDef("poses_no_target", "frames", "answered with status no_target"),
    CounterDef("poses_too_few_inliers", "frames", "answered with status too_few_inliers"),
    CounterDef("poses_pnp_failed", "frames", "answered with status pnp_failed"),
    CounterDef("poses_passes_disagree", "frames", "answered with status passes_disagree"),
    CounterDef("fovea_skipped_deadline", "frames", "fovea pass skipped: the budget could not afford it"),
    CounterDef("poses_from_wide", "frames", "answered from the wide pass (no fovea pass, or it was skipped)"),
    CounterDef("poses_from_fovea", "frames", "answered from the fovea pass (not refined)"),
    CounterDef("poses_from_refined", "frames", "answered from the model-based refinement"),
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
    StageDef("queue", "receipt → taken by the estimator (one-slot buffer)", 0.10),
    StageDef("parse", "header parse and validation", 0.05),
    StageDef("decode", "pixel decode (raw view or cv2.imdecode)", 0.15),
    StageDef("warp", "warp to the internal camera", 0.10),
    StageDef("session", "ONNX Runtime session run", 0.60),
    StageDef("fusion", "fusion, RANSAC-PnP, back to the sensor camera", 0.25),
    StageDef("fovea_warp", "the fovea pass: virtual-camera resampling of the raw frame", 0.10),
    StageDef("fovea_session", "the fovea pass: ONNX Runtime session run", 0.60),
    StageDef("fovea_fusion", "the fovea pass: fusion in the virtual camera, back to the sensor", 0.25),
    StageDef("refine", "model-based refinement: the mesh's silhouette aligned to the full frame", 0.40),
    StageDef("total", "receipt → ready to publish: the end-to-end budget", 1.00),
)

EVENT_BY_NAME = {e.name: e for e in EVENTS}


def event_def(name: str) -> EventDef:
    """The declaration of event ``name``; EventError when there is none."""
    try:
        return EVENT_BY_NAME[name]
    except KeyError:
        raise EventError(f"event {name!r} is not declared in flightpose.telemetry.EVENTS") from None


STAGE_NAMES = tuple(s.name for s in STAGES)


class Counters:
    """The declared counters; thread-safe (the receiver and estimator threads both count)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._values = {c.name: 0 for c in COUNTERS}

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            if name not in self._values:
                raise KeyError(f"counter {name!r} is not declared in flightpose.telemetry.COUNTERS")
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


# ---- docs/protocol.md ---------------------------------------------------------------------------


def _type_name(annotation) -> str:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        names = [_type_name(a) for a in args if a is not type(None)]
        return " \\| ".join(names) + (" \\| null" if type(None) in args else "")
    if origin is typing.Literal:
        return "string: " + ", ".join(f"`{a}`" for a in args)
    if origin is list:
        return f"array of {_type_name(args[0])}"
    if origin is dict:
        return f"map {_type_name(args[0])} → {_type_name(args[1])}"
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        return "string: " + ", ".join(f"`{m.value}`" for m in annotation)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return f"map ({annotation.__name__})"
    return {int: "int", float: "float", str: "string", bool: "bool"}.get(annotation, str(annotation))


def _number(x) -> str:
    if isinstance(x, int) and x >= 2**32 and x & (x - 1) == 0:
        return f"2^{x.bit_length() - 1}"
    return f"{x:g}" if isinstance(x, float) else str(x)


def _limits(field) -> str:
    """A field's declared bounds (pydantic ge/gt/le/lt/max_length) as text: what the service checks."""
    words = {"ge": "≥", "gt": ">", "le": "≤", "lt": "<"}
    parts = []
    for m in field.metadata:
        for attr, word in words.items():
            if getattr(m, attr, None) is not None:
                parts.append(f"{word} {_number(getattr(m, attr))}")
        if getattr(m, "max_length", None) is not None:
            parts.append(f"at most {m.max_length} characters")
        if getattr(m, "allow_inf_nan", None) is False:
            parts.append("finite")
    return ", ".join(parts) or "–"


def _message_table(model: type[BaseModel], inbound: bool) -> list[str]:
    doc = " ".join((model.__doc__ or "").split())
    if inbound:
        doc += (
            " Fields marked optional may be absent or null; unknown fields are rejected (header_invalid)."
            ' Types are strict: an int is a msgpack integer (not `1024.0`, not `"1024"`, not `true`), a'
            " float is a msgpack float or integer, a string is a msgpack str (not bin)."
        )
    else:
        doc += " Every field is always present (null where not applicable)."
    head = (
        "| field | type | unit | required | limits | meaning |"
        if inbound
        else "| field | type | unit | meaning |"
    )
    lines = [
        f"### {model.__name__}",
        "",
        doc,
        "",
        head,
        "|---|---|---|---|---|---|" if inbound else "|---|---|---|---|",
    ]
    for name, field in model.model_fields.items():
        unit = (field.json_schema_extra or {}).get("unit", "") or "–"
        required = (" yes |" if field.is_required() else " optional |") if inbound else ""
        limits = f" {_limits(field)} |" if inbound else ""
        lines.append(
            f"| `{field.alias or name}` | {_type_name(field.annotation)} | {unit} |{required}{limits} "
            f"{field.description} |"
        )
    return lines + [""]


def _intro() -> str:
    """The document's head: transport and conventions, with the service's default limits."""
    from flightpose.service import ServiceConfig  # function-local: the service imports this module

    cfg = ServiceConfig()
    return f"""# flightpose wire protocol, version {P.PROTOCOL_VERSION}

Generated by `python -m flightpose.telemetry --write-docs docs/protocol.md` from
`flightpose/protocol.py` (messages), `flightpose/telemetry.py` (events, counters, stages) and the
defaults of `flightpose.service.ServiceConfig` (endpoints, limits). Do not edit by hand;
`tests/test_protocol.py` fails when this file is stale.

## Transport

- ZeroMQ over TCP (or ipc). Every body is **msgpack** (maps with string keys; `null` for absent
  optional fields; numbers as msgpack int/float). No pickle anywhere.
- **Frames in**: the service's frame socket is a **SUB** subscribed to everything (default
  `--frames {cfg.frames}`, bound; prefix an endpoint with `>` to connect instead, `@` to force bind).
  The camera publishes (PUB, or XPUB to learn when the service has subscribed). A frame is either
  - multipart `[b"frame", header, pixels]`, or
  - one part `header ‖ pixels`: the msgpack header immediately followed by the pixel bytes (for
    `ZMQ_CONFLATE` links, which keep only one part).
  `header` is a msgpack map, a **FrameHeader** below; `pixels` is the raw image (row-major, no
  padding: `height × width × channels` bytes) or a JPEG/PNG file.
- Limits: socket `RCVHWM` {cfg.rcvhwm} messages; a message part over {cfg.max_message_bytes} bytes is answered
  `message_too_large`; one over `MAXMSGSIZE` = {cfg.max_transport_bytes} bytes is dropped by ZeroMQ together
  with the sender's connection (no answer: it is counted in `frame_link_drops` from the socket monitor,
  and a connecting frame socket reconnects); header at most {P.MAX_HEADER_BYTES} bytes; sides at most
  {P.MAX_SIDE} px and at most {P.MAX_PIXELS} pixels. A JPEG/PNG is checked by its own SOF / IHDR before
  it is decoded: a stream whose dimensions differ from the header's is rejected (`size_mismatch`) in
  microseconds, so the decoder never allocates more than the header's (bounded) image.
- **Newest frame wins**: a receiver thread drains the socket into a one-slot buffer; a frame replaced
  there before the estimator took it is counted (`frames_superseded`) and not answered. A frame older
  than its deadline when the estimator takes it is dropped and counted (`frames_stale`), not answered.
  **Every other frame (accepted) gets exactly one message on topic `pose`**: a pose, an estimator
  outcome without pose (`no_target`, `too_few_inliers`, `pnp_failed`), or `rejected` with a `reason`.
  `frames_received = frames_superseded + frames_stale + frames_accepted` once the service is idle.
- **Out**: one **PUB** socket (default `--out {cfg.out}`, bound), multipart `[topic, body]` with
  topic `pose`, `event` or `health` (subscribe by prefix) and body a msgpack map below.
- **Sequence numbers and loss**: every output message carries `seq`, counted per topic from 0 at
  start-up (a restarted service starts again at 0, with a new `SERVICE_STARTED`); a gap in a topic's
  `seq` is a message this subscriber lost. The service never blocks on its output: PUB drops messages
  for a subscriber more than `SNDHWM` ({cfg.sndhwm}) behind, and only that subscriber's `seq` shows it. An
  event's `id` is its type (events table); `seq` tells two occurrences apart. What the service cannot
  answer is counted in `health`: `frames_superseded`, `frames_stale`, `frame_link_drops` (a link that
  ended, oversized parts included), `peers_refused` (failed handshakes). A frame the camera's own PUB
  dropped before sending never reaches the service; the camera's `frame_id` gaps show it.
- **Authentication (CURVE)**: off by default (loopback HIL). With `flightpose serve --curve-key
  SECRET --curve-clients DIR` the service is a ZeroMQ CURVE server on both sockets, and a ZAP handler
  admits only clients whose public key file (`*.key`) is in `DIR`. Keys are zmq.auth certificate
  files made by `flightpose keys --out DIR NAME` (`NAME.key` public, `NAME.key_secret` secret). A
  client (camera or consumer) sets `curve_serverkey` to the service's public key and its own pair
  (`zmq.auth.load_certificate`). A peer without CURVE, with another server key or with a key not in
  `DIR` never completes the handshake: nothing it sends is read, nothing is sent to it, and it is
  counted in `peers_refused` and raises `PEER_REFUSED`. The allow-list is read at start-up.
- Shutdown on SIGINT/SIGTERM: stop receiving, answer the frame already taken and the one in the slot,
  publish a final `health` with `final = true`, exit 0.

## Conventions

- Pose: the target's pose in the **camera optical frame** (x right, y down, z forward), model→camera:
  `X_cam = R · X_model + t`. Translation in **metres**, rotation as a unit quaternion **(w, x, y, z)**
  with w ≥ 0.
- Intrinsics `K`: **pixel-edge** coordinates, as every K of the service (the known cameras' too):
  pixel k covers [k, k+1), so the principal point of a centred 1024-px sensor is `cx = 512.0`. A K
  calibrated with OpenCV (`cv2.calibrateCamera`) puts pixel centres at integers (`cx = 511.5` for the
  same sensor): send it with `k_convention: "pixel_centre"` and the service adds 0.5 to `cx` and `cy`
  on receipt, or add 0.5 to `K[0][2]` and `K[1][2]` yourself and send it as it is (`pixel_edge`, the
  default). `k_convention` applies to an explicit K only; with `camera_id` and no K it may be absent
  or `pixel_edge`, and `pixel_centre` is rejected (`header_invalid`).
- Header maps: a key given twice in a map (the header, or `stamp`) is rejected (`header_invalid`),
  never resolved silently.
- Covariance: 6×6 row-major over (x, y, z, rot_x, rot_y, rot_z) as ROS `PoseWithCovariance`;
  translation m², rotation a small left perturbation `exp([δθ]×)·R` about the camera axes, rad².
- Time: a pose carries the **capture stamp of its frame, unchanged** (ROS convention), in the frame's
  own time base. Deadlines, stage times and latencies are measured on the service's **monotonic**
  clock from the moment the receiver thread took the frame off the socket; they never mix with
  capture stamps. Event and health stamps are the service's wall clock (`unix`).
- Deadline: `deadline_ms` of the header, else `--budget-ms` (default {cfg.budget_ms:g} ms). A result past
  it is still published, with `late = true`, `verdict = "late"`, counted in `deadline_misses`, and
  raises `DEADLINE_MISS`. Each stage also has its own budget (a share of the deadline, table below);
  an overrun bumps `stage_misses[stage]` and raises `STAGE_OVERRUN`. High-water marks are in every
  health message.

## Messages
"""


_CLIENT = """## A minimal client (Python, msgpack + pyzmq only)

```python
import time, msgpack, numpy as np, zmq
ctx = zmq.Context()
frames = ctx.socket(zmq.PUB); frames.connect("tcp://127.0.0.1:5555")
out = ctx.socket(zmq.SUB); out.connect("tcp://127.0.0.1:5556")
out.setsockopt(zmq.SUBSCRIBE, b"")              # pose, event and health
# with CURVE on (serve --curve-key …): before connecting, on both sockets,
#   import zmq.auth; s.curve_serverkey = zmq.auth.load_certificate("service.key")[0]
#   s.curve_publickey, s.curve_secretkey = zmq.auth.load_certificate("camera.key_secret")
time.sleep(0.5)                                  # PUB/SUB: let the subscriptions arrive
img = np.zeros((512, 512, 3), np.uint8)          # BGR
t = time.time_ns()
header = {"protocol": @VERSION@, "frame_id": 7, "stamp": {"sec": t // 10**9, "nanosec": t % 10**9, "base": "unix"},
          "width": 512, "height": 512, "encoding": "bgr8",
          "K": [[607.573, 0, 256], [0, 607.573, 256], [0, 0, 1]]}
frames.send_multipart([b"frame", msgpack.packb(header), img.tobytes()])
while True:
    topic, body = out.recv_multipart()
    msg = msgpack.unpackb(body)
    if topic == b"pose" and msg["frame_id"] == 7:
        print(msg["status"], msg["quaternion"], msg["translation_m"], msg["late"])
        break
```
""".replace("@VERSION@", str(P.PROTOCOL_VERSION))


def _code(text: str) -> str:
    return "`" + text.replace("|", "\\|") + "`"  # a pipe inside a table cell, even in code, is escaped


def _event_text(e: EventDef) -> str:
    """An event's text column: its format(s), list fields' items and log-only fields."""
    parts = [" or ".join(_code(f) for f in e.formats)]
    parts += [
        f"`{name}`: {_code(item)} each, joined by {_code(sep)}" for name, (item, sep) in e.lists.items()
    ]
    if e.data:
        parts.append("*log line also*: " + ", ".join(f"`{d}`" for d in e.data))
    return "; ".join(parts)


def _event_tables() -> list[str]:
    lines = [
        "",
        "## Events (topic `event`, and every one a JSON line on stderr)",
        "",
        "An event is declared once (`flightpose/telemetry.py`): its id, severity and text, a format "
        "with named fields (Python `str.format`). On topic `event` it is an **EventMessage** with the "
        "filled-in text; events marked *stderr* are only logged (start-up failures, before there is a "
        "socket, and lines that must not interleave with the published messages). Every event is one "
        "JSON line on stderr: `ts`, `level` (from the severity, below), `component` (`serve`), `event` "
        "(the name), `text`, `event_id`, `severity`, `throttled`, and the fields its row names "
        "*log line also*.",
        "",
        "| id | name | severity | throttle | topic | text | meaning |",
        "|---|---|---|---|---|---|---|",
    ]
    for e in EVENTS:
        thr = f"{e.throttle} per {e.throttle_window_s:g} s" if e.throttle else "none"
        where = "`event`" if e.published else "*stderr*"
        lines.append(
            f"| {e.id} | `{e.name}` | {e.severity.value} | {thr} | {where} | {_event_text(e)} | {e.meaning} |"
        )
    lines += ["", "| severity | log `level` |", "|---|---|"]
    lines += [f"| {s.value} | {s.log_name} |" for s in Severity]
    return lines


#: when each path answers a frame (``pose_from``, ``refine_start``, ``fovea_placed_by``, the skips)
_PATHS = [
    "## Which path answers a frame",
    "",
    "Every pose says which path produced it and carries that path's covariance: the network's (fusion's, "
    "scaled by the artifact's calibration fitted on validation) or the refinement's (the posterior of the "
    "network's pose and the image edges, scaled by its own calibration, `export.refine_spec --calibrate`).",
    "",
    "| step | runs when | if it cannot |",
    "|---|---|---|",
    "| refinement from the track (`refine_start: track`) | `serve --track`, the track confirmed (`mode: "
    "tracking`), the artifact carries a mesh: the prediction starts the refinement, no network pass runs "
    "(`score` 0) | its score is under 0.9 (lost): the network runs, as the rows below |",
    "| wide pass | every frame not answered above, unless the track places the fovea | no confident cell: "
    "`no_target` (`fovea_skipped: no_wide_pose`) |",
    "| fovea pass (`fovea_placed_by`: `wide` or `track`) | the artifact was trained for it; placed by the "
    "wide pose (or its most confident cell) or by a track (confirmed, or tentative) | the time left after "
    "the wide pass is under 1.2× its running cost: the wide pose is answered, `fovea_skipped: deadline`; "
    "a track-placed fovea that finds nothing falls back to the wide pass |",
    "| no-target rule | on the network's pose (wide or fovea) | the rule says no target: `no_target` |",
    "| refinement (`refine_start`: `wide` or `fovea`) | the artifact carries a mesh and the pose is `ok` | "
    "the time left is under 1.2× its running cost: `refine_skipped: deadline`; its score says it did not "
    "converge: `refine_skipped: not_converged`; the target is smaller on the image than the refinement was "
    "calibrated for: `refine_skipped: too_small`; each way the network's pose is answered |",
    "",
    "The running costs decay (×0.9 a frame) while a stage is skipped, so a stage skipped under a burst "
    "of load is tried again. The health message counts the frames each path answered "
    "(`poses_from_*`, `refine_skipped_*`).",
    "",
]


def render_docs() -> str:
    lines = [_intro()]
    for model, inbound in (
        (P.FrameHeader, True),
        (P.Stamp, True),
        (P.PoseMessage, False),
        (P.StageTimes, False),
        (P.EventMessage, False),
        (P.HealthMessage, False),
        (P.LatencyStats, False),
    ):
        lines += _message_table(model, inbound)
    lines += _PATHS
    lines += [
        "## Encodings and camera modes",
        "",
        "A model serves the camera modes it was trained for: its artifact's `input_modes` (`flightpose "
        "info MODEL`; an artifact without the key is `colour` only). A frame of another mode is rejected "
        "(`mode_not_supported`); a JPEG/PNG's mode is the channel count its own SOF / IHDR declares.",
        "",
        "| encoding | payload | mode |",
        "|---|---|---|",
        "| `mono8` | `height × width` bytes, one channel | mono |",
        "| `rgb8` | `height × width × 3` bytes, R, G, B | colour |",
        "| `bgr8` | `height × width × 3` bytes, B, G, R (OpenCV order) | colour |",
        "| `jpeg` | a JPEG file of `width × height` (baseline, progressive; 1, 3 or 4 components) | mono if 1 "
        "component, else colour |",
        "| `png` | a PNG file of `width × height` | mono if grey (colour type 0 or 4), else colour |",
        "",
        "## Known cameras (`camera_id`)",
        "",
        "| camera_id | width | height | K |",
        "|---|---|---|---|",
    ]
    for cam, (K, w, h) in P.KNOWN_CAMERAS.items():
        lines.append(f"| `{cam}` | {w} | {h} | `{K}` |")
    lines += [
        "",
        "## Reject reasons (`reason` of a `rejected` pose message)",
        "",
        "| reason | meaning |",
        "|---|---|",
    ]
    lines += [f"| `{r}` | {m} |" for r, m in P.REJECT_REASONS.items()]
    lines += _event_tables()
    lines += [
        "",
        "## Counters (`counters` of a health message)",
        "",
        "| name | unit | meaning |",
        "|---|---|---|",
    ]
    lines += [f"| `{c.name}` | {c.unit} | {c.meaning} |" for c in COUNTERS]
    lines += [
        "",
        "## Stages (`timings_ms`, `stage_max_ms`, `stage_budget_ms`, `stage_misses`)",
        "",
        "| stage | default budget (share of the deadline) | meaning |",
        "|---|---|---|",
    ]
    lines += [f"| `{s.name}` | {s.budget_share:.0%} | {s.meaning} |" for s in STAGES]
    lines += ["", _CLIENT]
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m flightpose.telemetry", description=__doc__.splitlines()[0]
    )
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--write-docs", metavar="PATH", help="write the protocol document")
    group.add_argument("--check-docs", metavar="PATH", help="exit 1 if the document is not current")
    args = parser.parse_args(argv)
    text = render_docs()
    if args.write_docs:
        with open(args.write_docs, "w", encoding="utf-8") as f:
            f.write(text)
        return 0
    try:
        with open(args.check_docs, encoding="utf-8") as f:
            current = f.read() == text
    except FileNotFoundError:
        current = False
    if not current:
        print(
            f"{args.check_docs} is stale: run python -m flightpose.telemetry --write-docs {args.check_docs}",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
