"""The wire protocol of ``flightpose serve`` (DESIGN.md, "The wire protocol").

ZeroMQ carries the bytes, msgpack encodes them, the pydantic models below define them. Every
message carries ``protocol`` (:data:`PROTOCOL_VERSION`); a frame of another version is rejected.

Frames in (to the service's SUB socket), either of:

- multipart ``[b"frame", header, pixels]``: ``header`` a msgpack map (:class:`FrameHeader`),
  ``pixels`` the raw or compressed image bytes;
- one part ``header ‖ pixels``: the msgpack map immediately followed by the pixel bytes (for
  ``ZMQ_CONFLATE`` links, which keep only one part of a message).

Out (from the service's one PUB socket): multipart ``[topic, body]`` with topic ``pose``, ``event`` or
``health`` and body a msgpack map (:class:`PoseMessage`, :class:`EventMessage`, :class:`HealthMessage`).

docs/protocol.md is generated from this module and :mod:`flightpose.telemetry`; do not edit it by hand.
"""

from __future__ import annotations

import math
import os
from enum import StrEnum
from typing import Any, Literal

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from flightpose.camera import validate_intrinsics

PROTOCOL_VERSION = 1

FRAME_TOPIC = b"frame"
POSE_TOPIC = b"pose"
EVENT_TOPIC = b"event"
HEALTH_TOPIC = b"health"
OUT_TOPICS = (POSE_TOPIC, EVENT_TOPIC, HEALTH_TOPIC)

#: Largest accepted image side and pixel count; anything larger is an "absurd size".
MAX_SIDE = 8192
MAX_PIXELS = 4096 * 4096
#: Largest header (bytes); the transport limit (ZMQ_MAXMSGSIZE) is derived from these.
MAX_HEADER_BYTES = 64 * 1024
MAX_MESSAGE_BYTES = MAX_PIXELS * 3 + MAX_HEADER_BYTES

# OpenCV's own decompression-bomb guard reads this on its first decode; keep it at our limit.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(MAX_PIXELS))


class Encoding(StrEnum):
    """Pixel encodings of a frame payload."""

    mono8 = "mono8"  # H×W bytes, one channel
    rgb8 = "rgb8"  # H×W×3 bytes, R, G, B
    bgr8 = "bgr8"  # H×W×3 bytes, B, G, R (OpenCV order)
    jpeg = "jpeg"  # a JPEG file, decoded with cv2.imdecode
    png = "png"  # a PNG file, decoded with cv2.imdecode


RAW_CHANNELS = {Encoding.mono8: 1, Encoding.rgb8: 3, Encoding.bgr8: 3}


class TimeBase(StrEnum):
    """The clock a capture time is read from (F´ time bases; times of different bases never mix)."""

    unix = "unix"  # UTC wall clock, seconds since 1970-01-01 (CLOCK_REALTIME)
    spacecraft = "spacecraft"  # the spacecraft clock (MET), mission epoch
    monotonic = "monotonic"  # the sender's monotonic clock, arbitrary epoch
    sim = "sim"  # simulation time (sim_link, replay)
    none = "none"  # no meaningful time


#: Why a frame was answered with ``status = rejected`` (the ``reason`` field), with the meaning.
REJECT_REASONS: dict[str, str] = {
    "multipart": "the message is neither [b'frame', header, pixels] nor one header‖pixels part",
    "header_not_msgpack": "the header is truncated, not msgpack, or not a map",
    "header_too_large": f"the header is over {MAX_HEADER_BYTES} bytes",
    "protocol_version": f"`protocol` is absent or not {PROTOCOL_VERSION}",
    "header_invalid": "a header field is missing or of the wrong type",
    "unknown_encoding": "`encoding` is not one of mono8, rgb8, bgr8, jpeg, png",
    "absurd_size": f"width or height outside 1..{MAX_SIDE}, or more than {MAX_PIXELS} pixels",
    "bad_intrinsics": (
        "K is not 3×3, holds NaN/inf, has a non-positive focal length or a last row ≠ [0, 0, 1], "
        "or neither K nor camera_id is given"
    ),
    "unknown_camera": "`camera_id` is not a known camera",
    "payload_size": "a raw payload's size is not width × height × channels",
    "decode_failed": "a JPEG/PNG payload that cv2.imdecode cannot read (corrupt, truncated, empty)",
    "size_mismatch": "a decoded JPEG/PNG whose dimensions differ from the header's width × height",
    "internal_error": "the estimator raised an exception on this frame (logged); the service goes on",
}
RejectReason = StrEnum("RejectReason", {name: name for name in REJECT_REASONS})


#: Cameras a frame may name by ``camera_id`` instead of sending K: id → (K, width, height).
KNOWN_CAMERAS: dict[str, tuple[list[list[float]], int, int]] = {
    # SwissCube sensor: 1024², fx = fy = 607.573 px (twice the internal camera's 303.7865)
    "swisscube": ([[607.573, 0.0, 512.0], [0.0, 607.573, 512.0], [0.0, 0.0, 1.0]], 1024, 1024),
}


class ProtocolError(ValueError):
    """A frame that cannot be served; ``reason`` is a :class:`RejectReason`, ``frame_id`` if known."""

    def __init__(self, reason: RejectReason, text: str, frame_id: int | None = None):
        self.reason, self.text, self.frame_id = reason, text, frame_id
        super().__init__(f"{reason.value}: {text}")


def _f(description: str, unit: str = "", **kwargs: Any) -> Any:
    """A documented field: the description and unit go into docs/protocol.md."""
    return Field(description=description, json_schema_extra={"unit": unit}, **kwargs)


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Stamp(_Message):
    """A point in time on a named clock (ROS builtin_interfaces/Time plus an F´ time base)."""

    sec: int = _f("whole seconds since the epoch of `base`", "s")
    nanosec: int = _f("nanoseconds within the second, 0 ≤ nanosec < 1e9", "ns", ge=0, lt=1_000_000_000)
    base: TimeBase = _f("the clock: " + ", ".join(b.value for b in TimeBase))

    @classmethod
    def from_ns(cls, ns: int, base: TimeBase = TimeBase.unix) -> Stamp:
        return cls(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000, base=base)

    def to_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec


class FrameHeader(_Message):
    """The header of one camera frame (msgpack map, in)."""

    protocol: int = _f(f"protocol version, must be {PROTOCOL_VERSION}")
    frame_id: int = _f("the sender's frame counter, echoed in the answer", ge=0, lt=2**63)
    stamp: Stamp = _f("capture time of the image (mid-exposure), echoed in the pose")
    width: int = _f("image width", "px", ge=1, le=MAX_SIDE)
    height: int = _f("image height", "px", ge=1, le=MAX_SIDE)
    encoding: Encoding = _f("pixel encoding: " + ", ".join(e.value for e in Encoding))
    K: list[list[float]] | None = _f(
        "3×3 row-major intrinsics of the sensor image (fx, 0, cx; 0, fy, cy; 0, 0, 1); "
        "required unless camera_id is given",
        "px",
        default=None,
    )
    camera_id: str | None = _f(
        "a known camera (" + ", ".join(KNOWN_CAMERAS) + ") instead of K", default=None, max_length=64
    )
    gt_R: list[list[float]] | None = _f(
        "ground-truth rotation model→camera (3×3 row-major), simulation and replay only", default=None
    )
    gt_t_m: list[float] | None = _f(
        "ground-truth translation model→camera, simulation and replay only", "m", default=None
    )
    deadline_ms: float | None = _f(
        "this frame's end-to-end budget from receipt (overrides --budget-ms)",
        "ms",
        default=None,
        gt=0.0,
        le=60_000.0,
    )

    @field_validator("K")
    @classmethod
    def _valid_K(cls, v):
        if v is None:
            return v
        # the common case checked in plain Python (this runs per frame); camera.validate_intrinsics words
        # the error when something is wrong
        if (
            len(v) == 3
            and all(len(r) == 3 for r in v)
            and all(math.isfinite(x) for r in v for x in r)
            and v[0][0] > 0
            and v[1][1] > 0
            and v[2] == [0.0, 0.0, 1.0]
            and v[1][0] == 0.0
        ):
            return v
        validate_intrinsics(np.asarray(v, dtype=np.float64) if len({len(r) for r in v}) == 1 else np.zeros(0))
        return v

    @model_validator(mode="after")
    def _intrinsics_given(self):
        if self.width * self.height > MAX_PIXELS:
            raise ValueError(f"absurd_size: {self.width}x{self.height} is more than {MAX_PIXELS} pixels")
        if self.K is None and self.camera_id is None:
            raise ValueError("bad_intrinsics: expected K or camera_id, found neither")
        if self.K is None and self.camera_id not in KNOWN_CAMERAS:
            raise ValueError(
                f"unknown_camera: expected one of {sorted(KNOWN_CAMERAS)}, found {self.camera_id!r}"
            )
        return self

    @property
    def intrinsics(self) -> np.ndarray:
        """K as a float64 3×3 array (from K or the known camera)."""
        return np.asarray(
            self.K if self.K is not None else KNOWN_CAMERAS[self.camera_id][0], dtype=np.float64
        )


PoseStatus = Literal["ok", "no_target", "too_few_inliers", "pnp_failed", "rejected"]
Verdict = Literal["met", "late", "n/a"]


class StageTimes(_Message):
    """Per-stage processing times of one frame (service monotonic clock)."""

    queue: float = _f("receipt → taken by the estimator (time in the one-slot buffer)", "ms", default=0.0)
    parse: float = _f("header parse and validation", "ms", default=0.0)
    decode: float = _f("pixel decode (zero-copy view for raw, cv2.imdecode for JPEG/PNG)", "ms", default=0.0)
    warp: float = _f("warp to the internal camera", "ms", default=0.0)
    session: float = _f("ONNX Runtime session run", "ms", default=0.0)
    fusion: float = _f("multi-scale fusion + RANSAC-PnP + map back to the sensor camera", "ms", default=0.0)
    total: float = _f("receipt → message ready to publish (the budgeted time)", "ms", default=0.0)


class PoseMessage(_Message):
    """One answer per accepted frame (topic ``pose``). Pose of the target in the camera optical frame
    (x right, y down, z forward): X_cam = R · X_model + t."""

    protocol: int = _f("protocol version", default=PROTOCOL_VERSION)
    frame_id: int | None = _f("the frame's id; null only when the header could not be read", default=None)
    stamp: Stamp | None = _f("the frame's capture time, unchanged (null when unreadable)", default=None)
    status: PoseStatus = _f(
        "ok, no_target, too_few_inliers, pnp_failed (the estimator's outcome) or "
        "rejected (bad input, see reason)"
    )
    reason: RejectReason | None = _f("why the frame was rejected (rejected only)", default=None)
    detail: str = _f("a human-readable explanation (rejected only)", default="")
    quaternion: list[float] | None = _f("rotation model→camera, (w, x, y, z), w ≥ 0; ok only", default=None)
    translation_m: list[float] | None = _f("translation model→camera (x, y, z); ok only", "m", default=None)
    covariance: list[float] | None = _f(
        "6×6 row-major covariance over (x, y, z, rot_x, rot_y, rot_z) as in ROS PoseWithCovariance: "
        "translation in m², rotation a small-angle left perturbation exp([δθ]×)·R about the camera "
        "axes in rad²; ok only",
        "m², rad²",
        default=None,
    )
    score: float = _f("objectness probability of the most confident cell", default=0.0)
    inliers: int = _f("RANSAC-PnP inlier correspondences", default=0)
    correspondences: int = _f("2D-3D correspondences given to PnP", default=0)
    reprojection_rms_px: float | None = _f(
        "RMS reprojection error of the inliers in the sensor image", "px", default=None
    )
    timings_ms: StageTimes = _f("per-stage times", "ms", default_factory=StageTimes)
    deadline_ms: float | None = _f(
        "the budget this frame was held to (end to end, from receipt)", "ms", default=None
    )
    late: bool = _f("true when timings_ms.total exceeded deadline_ms (published anyway)", default=False)
    verdict: Verdict = _f(
        "budget verdict: met, late, or n/a (rejected before the budget applied)", default="n/a"
    )
    model_sha256: str = _f("sha256 of the ONNX file that produced the pose", default="")


Severity = Literal["DIAGNOSTIC", "ACTIVITY_LO", "ACTIVITY_HI", "WARNING_LO", "WARNING_HI", "FATAL"]


class EventMessage(_Message):
    """A declared event (topic ``event``); ids and severities are in the events table below."""

    protocol: int = _f("protocol version", default=PROTOCOL_VERSION)
    id: int = _f("event id, unique within the service")
    name: str = _f("event name")
    severity: Severity = _f("F´ severity")
    text: str = _f("what happened, with the values")
    throttled: int = _f(
        "occurrences of this event suppressed by its throttle since the last one sent", default=0
    )
    stamp: Stamp = _f("when the service raised it (unix base)")


class LatencyStats(_Message):
    """Percentiles of end-to-end latency (receipt → publication) over the last frames."""

    count: int = _f("frames in the window (last 1024 served frames)", default=0)
    p50: float | None = _f("median", "ms", default=None)
    p90: float | None = _f("90th percentile", "ms", default=None)
    p99: float | None = _f("99th percentile", "ms", default=None)
    max: float | None = _f("largest in the window", "ms", default=None)


class HealthMessage(_Message):
    """Periodic housekeeping (topic ``health``), every --health-period seconds and once at shutdown."""

    protocol: int = _f("protocol version", default=PROTOCOL_VERSION)
    seq: int = _f("health message counter, from 0")
    stamp: Stamp = _f("when it was sent (unix base)")
    uptime_s: float = _f("time since the service started (monotonic)", "s")
    final: bool = _f("true for the last message, sent while shutting down", default=False)
    state: Literal["running", "draining"] = _f("service state")
    counters: dict[str, int] = _f("every counter of the counters table, by name")
    rejections: dict[str, int] = _f("rejected frames by reason")
    latency_ms: LatencyStats = _f("end-to-end latency, receipt → publication", "ms")
    deadline_misses: int = _f("frames whose result was late (same as counters.deadline_misses)")
    stage_max_ms: dict[str, float] = _f("high-water mark of each stage since start-up, by stage", "ms")
    stage_budget_ms: dict[str, float] = _f("budget of each stage, by stage", "ms")
    stage_misses: dict[str, int] = _f("frames in which a stage exceeded its own budget, by stage")
    budget_ms: float = _f("the default end-to-end budget (--budget-ms)", "ms")
    threads: int = _f("compute threads (ORT intra-op, OpenCV, BLAS), --threads")
    rss_bytes: int = _f("resident set size of the process", "B")
    rss_peak_bytes: int = _f("peak resident set size", "B")
    model_sha256: str = _f("sha256 of the ONNX file in use")
    model_name: str = _f("the object the model was trained for")


# ---- codec --------------------------------------------------------------------------------------


def pack(message: BaseModel) -> bytes:
    """msgpack bytes of a message (field names as in the docs, enums as strings)."""
    return msgpack.packb(message.model_dump(mode="json", by_alias=True), use_bin_type=True)


def unpack(body: bytes | memoryview) -> dict[str, Any]:
    return msgpack.unpackb(body, raw=False)


def encode_frame(
    header: FrameHeader, pixels: bytes | memoryview | np.ndarray, single_part: bool = False
) -> list[bytes | memoryview]:
    """The parts of a frame message; numpy pixels are sent without a copy."""
    if isinstance(pixels, np.ndarray):
        pixels = memoryview(np.ascontiguousarray(pixels)).cast("B")
    head = pack(header)
    if single_part:
        return [head + bytes(pixels)]
    return [FRAME_TOPIC, head, pixels]


def split_frame(parts: list) -> tuple[memoryview, memoryview]:
    """(header bytes, pixel bytes) of a received frame message, either form, without copying pixels."""
    views = [memoryview(p.buffer if hasattr(p, "buffer") else p) for p in parts]
    if len(views) == 3 and bytes(views[0]) == FRAME_TOPIC:
        return views[1], views[2]
    if len(views) == 1:
        blob = views[0]
        unpacker = msgpack.Unpacker(raw=False, max_buffer_size=len(blob) or 1)
        unpacker.feed(blob[: MAX_HEADER_BYTES + 16])
        try:
            unpacker.skip()
        except (
            msgpack.OutOfData,
            ValueError,
            msgpack.ExtraData,
            msgpack.FormatError,
            msgpack.StackError,
        ) as exc:
            raise ProtocolError(RejectReason.header_not_msgpack, f"single-part frame: {exc!r}") from None
        n = unpacker.tell()
        return blob[:n], blob[n:]
    topic = bytes(views[0][:16]) if views else b""
    raise ProtocolError(
        RejectReason.multipart,
        f"expected [b'frame', header, pixels] or one part, found {len(views)} parts (first {topic!r})",
    )


_REASON_BY_PREFIX = {r.value + ":": r for r in RejectReason}
_REASON_BY_FIELD = {
    "width": RejectReason.absurd_size,
    "height": RejectReason.absurd_size,
    "K": RejectReason.bad_intrinsics,
    "encoding": RejectReason.unknown_encoding,
    "protocol": RejectReason.protocol_version,
}


def decode_header(raw: bytes | memoryview) -> FrameHeader:
    """Validate a header; raise :class:`ProtocolError` naming the reason and the frame id if readable."""
    if len(raw) > MAX_HEADER_BYTES:
        raise ProtocolError(RejectReason.header_too_large, f"{len(raw)} bytes, limit {MAX_HEADER_BYTES}")
    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types (ExtraData, ValueError, UnpackValueError…)
        raise ProtocolError(
            RejectReason.header_not_msgpack, f"{type(exc).__name__}: {exc or 'unreadable'}"
        ) from None
    if not isinstance(data, dict):
        raise ProtocolError(RejectReason.header_not_msgpack, f"expected a map, found {type(data).__name__}")
    fid = data.get("frame_id")
    frame_id = fid if isinstance(fid, int) and not isinstance(fid, bool) and 0 <= fid < 2**63 else None
    if data.get("protocol") != PROTOCOL_VERSION:
        raise ProtocolError(
            RejectReason.protocol_version,
            f"expected protocol {PROTOCOL_VERSION}, found {data.get('protocol')!r}",
            frame_id,
        )
    try:
        return FrameHeader.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        reason = next((r for p, r in _REASON_BY_PREFIX.items() if msg.startswith(p)), None)
        if reason is not None:
            msg = msg[len(reason.value) + 1 :].strip()
        else:
            reason = _REASON_BY_FIELD.get(
                str(err["loc"][0]) if err["loc"] else "", RejectReason.header_invalid
            )
        if reason is RejectReason.bad_intrinsics:
            msg = msg.removeprefix("intrinsics: ")
        found = f" (found {str(err.get('input'))[:60]})" if loc else ""
        raise ProtocolError(reason, f"{loc or 'header'}: {msg}{found}", frame_id) from None


def decode_pixels(header: FrameHeader, payload: memoryview | bytes) -> np.ndarray:
    """The image as uint8, H×W (mono8) or H×W×3 (BGR): raw payloads are a read-only view, no copy
    except rgb8 → BGR; JPEG/PNG go through cv2.imdecode. Raises :class:`ProtocolError`."""
    import cv2

    w, h, enc = header.width, header.height, header.encoding
    if enc in RAW_CHANNELS:
        c = RAW_CHANNELS[enc]
        expected = w * h * c
        if len(payload) != expected:
            raise ProtocolError(
                RejectReason.payload_size,
                f"{enc.value} {w}x{h}x{c} needs {expected} bytes, found {len(payload)}",
                header.frame_id,
            )
        image = np.frombuffer(payload, dtype=np.uint8)
        if c == 1:
            return image.reshape(h, w)
        image = image.reshape(h, w, 3)
        return cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if enc is Encoding.rgb8 else image
    if len(payload) == 0:
        raise ProtocolError(RejectReason.decode_failed, f"empty {enc.value} payload", header.frame_id)
    image = cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ProtocolError(
            RejectReason.decode_failed,
            f"cv2.imdecode could not read {len(payload)} bytes as {enc.value}",
            header.frame_id,
        )
    if image.shape[:2] != (h, w):
        raise ProtocolError(
            RejectReason.size_mismatch,
            f"header says {w}x{h}, {enc.value} is {image.shape[1]}x{image.shape[0]}",
            header.frame_id,
        )
    return image


def covariance_to_wire(cov_rot_trans_mm: np.ndarray) -> list[float] | None:
    """Fusion's 6×6 (rot rad, trans mm) → the wire's row-major (x, y, z [m], rot x, y, z [rad])."""
    cov = np.asarray(cov_rot_trans_mm, dtype=np.float64)
    order = [3, 4, 5, 0, 1, 2]
    scale = np.array([1e-3, 1e-3, 1e-3, 1.0, 1.0, 1.0])
    out = cov[np.ix_(order, order)] * np.outer(scale, scale)
    if not np.all(np.isfinite(out)):
        return None
    return out.ravel().tolist()


def finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None
