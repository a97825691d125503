"""The wire protocol of ``flightpose serve`` (docs/design.md, "The wire protocol").

ZeroMQ carries the bytes, msgpack encodes them, the pydantic models below define them. Every
message carries ``protocol`` (:data:`PROTOCOL_VERSION`); a frame of another version is rejected.

Frames in (to the service's SUB socket), either of:

- multipart ``[b"frame", header, pixels]``: ``header`` a msgpack map (:class:`FrameHeader`),
  ``pixels`` the raw or compressed image bytes;
- one part ``header ‖ pixels``: the msgpack map immediately followed by the pixel bytes (for
  ``ZMQ_CONFLATE`` links, which keep only one part of a message).

Out (from the service's one PUB socket): multipart ``[topic, body]`` with topic ``pose``, ``event`` or
``health`` and body a msgpack map (:class:`PoseMessage`, :class:`EventMessage`, :class:`HealthMessage`),
each with a per-topic ``seq`` (0, 1, 2, … from start-up: a gap is a lost message).

Versions: :data:`PROTOCOL_VERSION` changes whenever a field is added, removed or changes its type or
meaning; a frame must carry exactly the service's version.

docs/protocol.md is generated from this module and :mod:`flightpose.telemetry` (by
:mod:`flightpose.protocol_doc`); do not edit it by hand.
"""

from __future__ import annotations

import math
import os
import re
import struct
import threading
from collections.abc import Callable, Collection
from enum import StrEnum
from typing import Any, Literal, NamedTuple

import msgpack
import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from flightpose.camera import SWISSCUBE_SENSOR, validate_intrinsics
from flightpose.fusion import Status as EstimateStatus
from flightpose.geometry import matrix_to_quaternion, quaternion_to_matrix

#: 2: strict header types; ``seq`` on every message; the ``message_too_large`` and ``mode_not_supported``
#: reasons; a compressed stream's own size checked before decoding. Also 2: the pose filter's fields on
#: pose messages (``mode``, ``gated_out``, ``mahalanobis``, ``filtered_*``; null unless ``serve --track``).
#: Also 2: the fovea pass (``pose_from``, ``fovea_skipped``, ``timings_ms.fovea_*``, ``passes_disagree``).
#: Also 2: the optional ``k_convention`` of a frame header (absent: ``pixel_edge``, the meaning K always had).
PROTOCOL_VERSION = 2
#: served frames the health message's latency percentiles are taken over (the service keeps this many)
LATENCY_WINDOW = 1024

FRAME_TOPIC = b"frame"
POSE_TOPIC = b"pose"
EVENT_TOPIC = b"event"
HEALTH_TOPIC = b"health"
OUT_TOPICS = (POSE_TOPIC, EVENT_TOPIC, HEALTH_TOPIC)

#: Largest accepted image side and pixel count; anything larger is an "absurd size".
MAX_SIDE = 8192
MAX_PIXELS = 4096 * 4096
#: Largest header (bytes), and the largest message part a valid frame needs (the largest raw image and
#: header): a part over it is answered ``message_too_large``.
MAX_HEADER_BYTES = 64 * 1024
MAX_MESSAGE_BYTES = MAX_PIXELS * 3 + MAX_HEADER_BYTES
#: ZMQ_MAXMSGSIZE of the frame socket: libzmq drops a part over it *and the connection* (no message
#: reaches the service). Twice the application limit, so that a merely oversized frame is still answered.
MAX_TRANSPORT_BYTES = 2 * MAX_MESSAGE_BYTES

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


class KConvention(StrEnum):
    """The pixel coordinates a frame's K is written in (docs/protocol.md, "Conventions")."""

    pixel_edge = "pixel_edge"  # this project's: pixel k covers [k, k+1), a W-px sensor's centre at W/2
    pixel_centre = "pixel_centre"  # OpenCV's: pixel k's centre at k, the centre at (W - 1)/2


#: What a K written in each convention needs to become pixel-edge K (added to cx and cy): a point at
#: integer k in pixel-centre coordinates is the centre of pixel k, k + 0.5 in pixel-edge coordinates
#: (flightpose.camera.pixel_centre_matrix: T = +0.5).
K_CONVENTION_SHIFT = {KConvention.pixel_edge: 0.0, KConvention.pixel_centre: 0.5}


#: Why a frame was answered with ``status = rejected`` (the ``reason`` field), with the meaning: the one
#: table of reasons (``RejectReason``, the ``reason`` field's type and docs/protocol.md are made from it).
REJECT_REASONS: dict[str, str] = {
    "multipart": "the message is neither [b'frame', header, pixels] nor one header‖pixels part",
    "message_too_large": (
        f"a message part is over {MAX_MESSAGE_BYTES} bytes (the largest raw frame and header); parts over "
        f"{MAX_TRANSPORT_BYTES} bytes never reach the service (see Transport)"
    ),
    "header_not_msgpack": "the header is truncated, not msgpack, or not a map",
    "header_too_large": (
        f"the header is over {MAX_HEADER_BYTES} bytes (in a one-part frame: its msgpack map does not end "
        f"within the part's first {MAX_HEADER_BYTES} bytes)"
    ),
    "protocol_version": f"`protocol` is absent or not the integer {PROTOCOL_VERSION}",
    "header_invalid": (
        'a header field is missing, unknown, given twice, of the wrong type (no conversions: `1024.0` or `"1024"` '
        "is not an int) or outside its limits, or `k_convention` is `pixel_centre` without K"
    ),
    "unknown_encoding": "`encoding` is a string but not one of mono8, rgb8, bgr8, jpeg, png",
    "absurd_size": f"width or height outside 1..{MAX_SIDE}, or more than {MAX_PIXELS} pixels",
    "bad_intrinsics": (
        "K is not 3×3, holds NaN/inf, has a non-positive focal length or a last row ≠ [0, 0, 1], "
        "or neither K nor camera_id is given"
    ),
    "unknown_camera": "`camera_id` is not a known camera",
    "payload_size": "a raw payload's size is not width × height × channels",
    "mode_not_supported": (
        "the frame's camera mode (mono: mono8 or a 1-channel JPEG/PNG; colour: rgb8, bgr8 or a 3-channel "
        "JPEG/PNG) is not one the model was trained for (its `input_modes`, `flightpose info`)"
    ),
    "decode_failed": (
        "a JPEG/PNG payload that is empty, of the other format, has no readable SOF / IHDR, or that "
        "cv2.imdecode cannot read (corrupt, truncated)"
    ),
    "size_mismatch": (
        "a JPEG/PNG whose own dimensions (its SOF / IHDR, read before decoding) differ from the header's "
        "width × height; it is not decoded"
    ),
    "internal_error": "the estimator raised an exception on this frame (logged); the service goes on",
}
RejectReason = StrEnum("RejectReason", {name: name for name in REJECT_REASONS})


#: Cameras a frame may name by ``camera_id`` instead of sending K: id → (K, width, height).
KNOWN_CAMERAS: dict[str, tuple[list[list[float]], int, int]] = {
    # flightpose.camera's sensor definitions, K as published (SwissCube: fx = fy = 607.573 px)
    c.name: (c.published_K.tolist(), c.width, c.height)
    for c in (SWISSCUBE_SENSOR,)
}


class ProtocolError(ValueError):
    """A frame that cannot be served; ``reason`` is a :class:`RejectReason`; ``frame_id`` and ``stamp``
    when the header held readable ones (echoed in the rejection)."""

    def __init__(
        self, reason: RejectReason, text: str, frame_id: int | None = None, stamp: Stamp | None = None
    ):
        self.reason, self.text, self.frame_id, self.stamp = reason, text, frame_id, stamp
        super().__init__(f"{reason.value}: {text}")


def _f(description: str, unit: str = "", **kwargs: Any) -> Any:
    """A documented field: the description and unit go into docs/protocol.md."""
    return Field(description=description, json_schema_extra={"unit": unit}, **kwargs)


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Inbound(_Message):
    """What a client sends: strict types, as the doc writes them (an int is never a float or a string)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


def _string_enum(v: Any) -> Any:
    """Enums are checked by value (strict mode would want the Python enum); only a string may be one."""
    if not isinstance(v, str):
        raise PydanticCustomError("string_type", "Input should be a valid string")
    return v


class Stamp(_Inbound):
    """A point in time on a named clock (ROS builtin_interfaces/Time plus an F´ time base)."""

    sec: int = _f("whole seconds since the epoch of `base`", "s")
    nanosec: int = _f("nanoseconds within the second", "ns", ge=0, lt=1_000_000_000)
    base: TimeBase = _f("the clock: " + ", ".join(b.value for b in TimeBase), strict=False)

    _base_is_a_string = field_validator("base", mode="before")(_string_enum)

    @classmethod
    def from_ns(cls, ns: int, base: TimeBase = TimeBase.unix) -> Stamp:
        return cls(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000, base=base)

    def to_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec


class FrameHeader(_Inbound):
    """The header of one camera frame (msgpack map, in)."""

    protocol: int = _f(f"protocol version, must be {PROTOCOL_VERSION}")
    frame_id: int = _f("the sender's frame counter, echoed in the answer", ge=0, lt=2**63)
    stamp: Stamp = _f("capture time of the image (mid-exposure), echoed in the pose")
    width: int = _f("image width", "px", ge=1, le=MAX_SIDE)
    height: int = _f("image height", "px", ge=1, le=MAX_SIDE)
    encoding: Encoding = _f("pixel encoding: " + ", ".join(e.value for e in Encoding), strict=False)
    K: list[list[float]] | None = _f(
        "3×3 row-major intrinsics of the sensor image (fx, 0, cx; 0, fy, cy; 0, 0, 1) in the pixel "
        "convention `k_convention` names (pixel-edge unless it says otherwise, see Conventions); "
        "required unless camera_id is given",
        "px",
        default=None,
    )
    camera_id: str | None = _f(
        "a known camera (" + ", ".join(KNOWN_CAMERAS) + ") instead of K", default=None, max_length=64
    )
    k_convention: KConvention = _f(
        "the pixel convention of K: pixel_edge (absent or null: pixel k covers [k, k+1), a centred "
        "1024-px sensor's cx is 512.0) or pixel_centre (OpenCV's calibration: pixel centres at integers, "
        "cx 511.5; the service adds 0.5 to cx and cy on receipt). Applies to an explicit K only: a known "
        "camera's K is pixel-edge, and pixel_centre without K is rejected (header_invalid)",
        default=KConvention.pixel_edge,
        strict=False,
    )
    gt_R: list[list[float]] | None = _f(
        "ground-truth rotation model→camera (3×3 row-major, 9 finite numbers), simulation and replay only",
        default=None,
    )
    gt_t_m: list[float] | None = _f(
        "ground-truth translation model→camera (x, y, z: 3 finite numbers), simulation and replay only",
        "m",
        default=None,
    )
    deadline_ms: float | None = _f(
        "this frame's end-to-end budget from receipt (overrides --budget-ms)",
        "ms",
        default=None,
        gt=0.0,
        le=60_000.0,
        allow_inf_nan=False,
    )

    _encoding_is_a_string = field_validator("encoding", mode="before")(_string_enum)

    @field_validator("k_convention", mode="before")
    @classmethod
    def _k_convention_is_a_string(cls, v):
        return KConvention.pixel_edge.value if v is None else _string_enum(v)

    @field_validator("k_convention")
    @classmethod
    def _k_convention_needs_K(cls, v, info: ValidationInfo):
        # a convention for a K that is not there: the known camera's K is pixel-edge, so a client that
        # says pixel_centre believes something about K that is not so (camera_id and no K at all is left
        # to the bad_intrinsics check below)
        data = info.data
        if v is KConvention.pixel_centre and data.get("K") is None and data.get("camera_id") is not None:
            if "K" not in data:  # K itself failed: its own error comes first
                return v
            raise ValueError(
                "expected pixel_edge or absent when K is not sent (it describes an explicit K; a known "
                f"camera's K is pixel-edge already), found 'pixel_centre' with camera_id {data['camera_id']!r} "
                "and no K"
            )
        return v

    @field_validator("gt_R")
    @classmethod
    def _valid_gt_R(cls, v):
        if v is None:
            return v
        shaped = len(v) == 3 and all(len(r) == 3 for r in v)
        if shaped and all(math.isfinite(x) for r in v for x in r):
            return v
        found = (
            f"non-finite values in {v}" if shaped else f"{len(v)} rows of {[len(r) for r in v][:8]} numbers"
        )
        raise ValueError(f"expected a 3×3 matrix of finite numbers, found {found[:120]}")

    @field_validator("gt_t_m")
    @classmethod
    def _valid_gt_t_m(cls, v):
        if v is None or (len(v) == 3 and all(math.isfinite(x) for x in v)):
            return v
        found = f"non-finite values in {v}" if len(v) == 3 else f"{len(v)} numbers {v}"
        raise ValueError(f"expected 3 finite numbers (x, y, z), found {found[:120]}")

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
            raise ValueError(
                f"absurd_size: width × height: expected at most {MAX_PIXELS} pixels, found "
                f"{self.width}x{self.height} = {self.width * self.height}"
            )
        if self.K is None and self.camera_id is None:
            raise ValueError("bad_intrinsics: K: expected K or camera_id, found neither")
        if self.K is None and self.camera_id not in KNOWN_CAMERAS:
            raise ValueError(
                f"unknown_camera: camera_id: expected one of {sorted(KNOWN_CAMERAS)}, found {self.camera_id!r}"
            )
        return self

    @property
    def intrinsics(self) -> np.ndarray:
        """K as a float64 3×3 array in the pixel-edge convention, the estimator's (from K, converted from
        ``k_convention``: cx, cy + 0.5 for pixel_centre; or the known camera's, pixel-edge already)."""
        if self.K is None:
            return np.asarray(KNOWN_CAMERAS[self.camera_id][0], dtype=np.float64)
        K = np.asarray(self.K, dtype=np.float64)
        shift = K_CONVENTION_SHIFT[self.k_convention]
        if shift:
            K = np.array([[1.0, 0.0, shift], [0.0, 1.0, shift], [0.0, 0.0, 1.0]]) @ K  # T · K (skew kept)
        return K


#: the estimator's outcomes (flightpose.fusion.Status, one list) and the service's own ``rejected``
PoseStatus = Literal[EstimateStatus, "rejected"]
PoseFrom = Literal["wide", "fovea", "refined", "tracked"]
Verdict = Literal["met", "late", "n/a"]


class StageTimes(_Message):
    """Per-stage processing times of one frame (service monotonic clock)."""

    queue: float = _f("receipt → taken by the estimator (time in the one-slot buffer)", "ms", default=0.0)
    parse: float = _f("header parse and validation", "ms", default=0.0)
    decode: float = _f("pixel decode (zero-copy view for raw, cv2.imdecode for JPEG/PNG)", "ms", default=0.0)
    warp: float = _f("warp to the internal camera", "ms", default=0.0)
    session: float = _f("ONNX Runtime session run", "ms", default=0.0)
    fusion: float = _f("multi-scale fusion + RANSAC-PnP + map back to the sensor camera", "ms", default=0.0)
    fovea_warp: float = _f(
        "the fovea pass: the virtual camera's resampling of the raw frame (0 when it did not run)",
        "ms",
        default=0.0,
    )
    fovea_session: float = _f(
        "the fovea pass: ONNX Runtime session run (the same network)", "ms", default=0.0
    )
    fovea_fusion: float = _f(
        "the fovea pass: fusion in the virtual camera, back to the sensor", "ms", default=0.0
    )
    refine: float = _f(
        "model-based refinement: the mesh's silhouette aligned to the full frame (0 when it did not run)",
        "ms",
        default=0.0,
    )
    total: float = _f("receipt → message ready to publish (the budgeted time)", "ms", default=0.0)


class PoseMessage(_Message):
    """One answer per accepted frame (topic ``pose``). Pose of the target in the camera optical frame
    (x right, y down, z forward): X_cam = R · X_model + t."""

    protocol: int = _f("protocol version", default=PROTOCOL_VERSION)
    seq: int = _f("pose message counter, from 0 at start-up, +1 per message: a gap is a lost message")
    frame_id: int | None = _f("the frame's id; null only when the header could not be read", default=None)
    stamp: Stamp | None = _f(
        "the frame's capture time, unchanged (null only when the header held no valid stamp)", default=None
    )
    status: PoseStatus = _f(
        "ok, no_target (the artifact's no-target rule: the network's score, and where the rule asks for "
        "it the refinement's edge score — a pose the target's edges did not confirm, refine_score under "
        "the rule's min_edge_score with a score under its unconfirmed_min_score), too_few_inliers, "
        "pnp_failed, passes_disagree (the wide and fovea passes put the target at positions their "
        "covariances cannot reconcile: no pose) — the estimator's outcome — or rejected (bad input, see "
        "reason)"
    )
    pose_from: PoseFrom | None = _f(
        "which path gave the pose: refined (the network's pose — or, with serve --track in tracking mode, the "
        "pose filter's prediction — aligned to the full frame by the target's mesh, when the artifact carries "
        "one and the refinement converged), fovea (the close pass on a virtual camera pointed at the target), "
        "wide (the whole frame; a model without a fovea pass, or a frame whose fovea pass was skipped) or "
        "tracked (serve --track: the refinement from the prediction did not hold the target on this frame; "
        "the pose is the filter's prediction, its covariance the filter's); each with its own covariance; "
        "null on rejections",
        default=None,
    )
    refine_start: Literal["wide", "fovea", "track"] | None = _f(
        "the pose the refinement started from: the wide or the fovea pass's, or the pose filter's "
        "prediction (serve --track in tracking mode: no network pass ran on the frame's path, score is 0; "
        "the network runs beside it on a detector process and its poses are fused when they arrive); null "
        "when the frame was not refined",
        default=None,
    )
    refine_skipped: str = _f(
        "why the refinement's pose was not taken: deadline (the budget left could not afford it), "
        "not_converged (its score said it did not converge: the network's pose is answered), too_small (the "
        "target smaller on the image than the refinement was calibrated for); empty when "
        "it was taken or the model carries no mesh",
        default="",
    )
    refine_score: float | None = _f(
        "the refinement's convergence score: the fraction of the silhouette found on image edges within "
        "1 px (0–1); null when it did not run",
        default=None,
    )
    fovea_placed_by: Literal["wide", "track"] | None = _f(
        "what pointed the fovea pass: this frame's wide pass (its pose; or, when its levels gave no pose, its "
        "most confident cell's bearing and apparent size), or the pose filter's prediction "
        "(serve --track in tracking mode: the wide pass is skipped); null when the pose came from the wide pass",
        default=None,
    )
    fovea_skipped: str = _f(
        "why the fovea pass did not run: deadline (the budget left after the wide pass could not "
        "afford it), no_wide_pose (the wide pass found no confident cell); empty when it ran or the model has none",
        default="",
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
    timings_ms: StageTimes = _f(
        "per-stage times (a rejection too: the stages it went through, and its total)",
        "ms",
        default_factory=StageTimes,
    )
    deadline_ms: float | None = _f(
        "the budget this frame was held to (end to end, from receipt)", "ms", default=None
    )
    late: bool = _f("true when timings_ms.total exceeded deadline_ms (published anyway)", default=False)
    verdict: Verdict = _f(
        "budget verdict: met, late, or n/a (rejected before the budget applied)", default="n/a"
    )
    model_sha256: str = _f("sha256 of the ONNX file that produced the pose", default="")
    # The pose filter (flightpose.track; `serve --track`, else all null). Filtered fields are present
    # whenever a track exists, also when this frame gave no pose or was gated out (then: the prediction).
    mode: Literal["acquisition", "tracking"] | None = _f(
        "tracker mode after this frame: acquisition (no confirmed track) or tracking", default=None
    )
    gated_out: bool | None = _f(
        "true when the measured pose was rejected by the filter's χ² gate (an outlier, e.g. a symmetry flip)",
        default=None,
    )
    mahalanobis: float | None = _f(
        "Mahalanobis distance of the measured pose from the filter's prediction (default gate 4.74: χ²₆ 99.9 %)",
        default=None,
    )
    filtered_quaternion: list[float] | None = _f(
        "filtered rotation model→camera at the frame's stamp, (w, x, y, z), w ≥ 0", default=None
    )
    filtered_translation_m: list[float] | None = _f(
        "filtered translation model→camera (x, y, z) at the frame's stamp", "m", default=None
    )
    filtered_covariance: list[float] | None = _f(
        "6×6 row-major covariance of the filtered pose, the same layout and units as covariance",
        "m², rad²",
        default=None,
    )


Severity = Literal["DIAGNOSTIC", "ACTIVITY_LO", "ACTIVITY_HI", "WARNING_LO", "WARNING_HI", "FATAL"]


class EventMessage(_Message):
    """A declared event (topic ``event``); ids and severities are in the events table below."""

    protocol: int = _f("protocol version", default=PROTOCOL_VERSION)
    seq: int = _f(
        "event message counter, from 0 at start-up, +1 per message: tells occurrences apart, a gap is a "
        "lost message"
    )
    id: int = _f("the event's type id (events table; every FRAME_REJECTED has the same id)")
    name: str = _f("event name")
    severity: Severity = _f("F´ severity")
    text: str = _f("what happened, with the values")
    throttled: int = _f(
        "occurrences of this event suppressed by its throttle since the last one sent", default=0
    )
    stamp: Stamp = _f("when the service raised it (unix base)")


class LatencyStats(_Message):
    """Percentiles of end-to-end latency (receipt → publication) over the last frames."""

    count: int = _f(f"frames in the window (last {LATENCY_WINDOW} served frames)", default=0)
    p50: float | None = _f("median", "ms", default=None)
    p90: float | None = _f("90th percentile", "ms", default=None)
    p99: float | None = _f("99th percentile", "ms", default=None)
    max: float | None = _f("largest in the window", "ms", default=None)


class HealthMessage(_Message):
    """Periodic housekeeping (topic ``health``), every --health-period seconds and once at shutdown."""

    protocol: int = _f("protocol version", default=PROTOCOL_VERSION)
    seq: int = _f("health message counter, from 0 at start-up, +1 per message: a gap is a lost message")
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
    rss_peak_bytes: int = _f("peak resident set size since start-up (≥ rss_bytes)", "B")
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
        fed = min(len(blob), MAX_HEADER_BYTES + 16)  # a header just over the limit is measured, then refused
        unpacker.feed(blob[:fed])
        try:
            unpacker.skip()
        except msgpack.OutOfData:
            if fed < len(blob):  # the map goes on past what any valid header may take
                raise ProtocolError(
                    RejectReason.header_too_large,
                    f"header: expected at most {MAX_HEADER_BYTES} bytes, found a msgpack map that does not "
                    f"end within the first {fed} bytes of the {len(blob)}-byte single-part frame",
                ) from None
            raise ProtocolError(
                RejectReason.header_not_msgpack,
                f"header: expected a msgpack map followed by the pixels, found one truncated at {fed} bytes",
            ) from None
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
            raise ProtocolError(
                RejectReason.header_not_msgpack,
                f"header: expected a msgpack map followed by the pixels, found {type(exc).__name__}: {exc}",
            ) from None
        n = unpacker.tell()
        return blob[:n], blob[n:]
    topic = bytes(views[0][:16]) if views else b""
    raise ProtocolError(
        RejectReason.multipart,
        f"expected [b'frame', header, pixels] or one part, found {len(views)} parts (first {topic!r})",
    )


_REASON_BY_PREFIX = {r.value + ":": r for r in RejectReason}
_RANGE_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal"}


def _reason_of(err: dict[str, Any]) -> tuple[RejectReason, str]:
    """The reject reason of pydantic's first error and its message: a validator's own ``reason: …``
    prefix, else by field and kind (out-of-range sides, an unknown encoding, bad K), else header_invalid
    (missing, unknown, wrongly typed or out-of-range fields)."""
    msg = err["msg"].removeprefix("Value error, ")
    for prefix, reason in _REASON_BY_PREFIX.items():
        if msg.startswith(prefix):
            return reason, msg[len(prefix) :].strip()
    field = str(err["loc"][0]) if err["loc"] else ""
    kind = err["type"]
    if field in ("width", "height") and kind in _RANGE_ERRORS:
        return RejectReason.absurd_size, msg
    if field == "encoding" and kind == "enum":
        return RejectReason.unknown_encoding, msg
    if field == "K" and kind == "value_error":
        return RejectReason.bad_intrinsics, msg.removeprefix("intrinsics: ")
    return RejectReason.header_invalid, msg


def _readable_stamp(data: dict[str, Any]) -> Stamp | None:
    """The header's stamp if it is valid on its own (echoed in a rejection), else None."""
    stamp = data.get("stamp")
    if not isinstance(stamp, dict):
        return None
    try:
        return Stamp.model_validate(stamp)
    except ValidationError:
        return None


_NAMED = re.compile(r"[\w.]+(?: × [\w.]+)?: expected ")


def _detail(err: dict[str, Any], msg: str) -> str:
    """A pydantic error as the detail "field: expected X, found Y" (``msg``: its message, less any reason
    prefix); a validator's own message already says "expected …, found …"."""
    if not err["loc"] and _NAMED.match(msg):  # a model validator's message names its own field(s)
        return msg
    loc = ".".join(str(p) for p in err["loc"]) or "header"
    kind, value = err["type"], err.get("input")
    if kind == "missing":
        return f"{loc}: expected a value (a required field), found absent"
    found = f"{repr(value)[:60]} ({type(value).__name__})"
    if kind == "extra_forbidden":
        return f"{loc}: expected only the fields of the protocol, found an unknown field = {found}"
    if ", found " in msg or msg.startswith("found "):
        return f"{loc}: {msg}"
    for lead in ("Input should be ", "String should have ", "List should have ", "Input should have "):
        if msg.startswith(lead):
            msg = msg[len(lead) :]
            if msg.startswith(("less", "greater")):
                msg = "a value " + msg
            break
    else:
        msg = msg[:1].lower() + msg[1:]
    return f"{loc}: expected {msg}, found {found}"


def _unpack_header(raw: bytes | memoryview) -> tuple[Any, tuple[str, int] | None]:
    """(the unpacked header, None) or, when a map in it names a key twice, (the header with the last of
    each, (the key as a path, "stamp.sec" in the stamp, and how often it occurs))."""
    twice: list[tuple[dict, str, int]] = []

    def pairs_hook(pairs: list[tuple[Any, Any]]) -> dict:
        d = dict(pairs)
        if len(d) != len(pairs) and not twice:  # linear: a 64 KiB header may hold ~20,000 keys
            seen: set = set()
            key = next(k for k, _ in pairs if k in seen or seen.add(k))
            twice.append((d, key, sum(k == key for k, _ in pairs)))
        return d

    data = msgpack.unpackb(raw, raw=False, strict_map_key=True, object_pairs_hook=pairs_hook)
    if not twice:
        return data, None
    inner, key, n = twice[0]
    if isinstance(data, dict) and inner is not data:
        key = next((f"{k}.{key}" for k, v in data.items() if v is inner), key)
    return data, (str(key), n)


def decode_header(raw: bytes | memoryview) -> FrameHeader:
    """Validate a header; raise :class:`ProtocolError` naming the reason, and the frame id and stamp if
    they are readable. A key given twice in a map is refused (header_invalid), not silently last-wins."""
    if len(raw) > MAX_HEADER_BYTES:
        raise ProtocolError(
            RejectReason.header_too_large,
            f"header: expected at most {MAX_HEADER_BYTES} bytes, found {len(raw)}",
        )
    try:
        data, twice = _unpack_header(raw)
    except Exception as exc:  # msgpack raises several types (ExtraData, ValueError, UnpackValueError…)
        raise ProtocolError(
            RejectReason.header_not_msgpack,
            f"header: expected a msgpack map, found {type(exc).__name__}: {exc or 'unreadable bytes'}",
        ) from None
    if not isinstance(data, dict):
        raise ProtocolError(
            RejectReason.header_not_msgpack, f"header: expected a msgpack map, found a {type(data).__name__}"
        )
    fid = data.get("frame_id")
    frame_id = fid if type(fid) is int and 0 <= fid < 2**63 else None
    version = data.get("protocol")
    if type(version) is not int or version != PROTOCOL_VERSION:  # 2.0 == 2 and True == 1 in Python
        found = "absent" if "protocol" not in data else f"{version!r} ({type(version).__name__})"
        raise ProtocolError(
            RejectReason.protocol_version,
            f"protocol: expected the int {PROTOCOL_VERSION}, found {found}",
            frame_id,
            _readable_stamp(data),
        )
    if twice is not None:  # after the version: another version's header is that first
        key, n = twice
        raise ProtocolError(
            RejectReason.header_invalid,
            f"{key}: expected each key once in a map, found it {n} times",
            None if key == "frame_id" else frame_id,
            None if key == "stamp" or key.startswith("stamp.") else _readable_stamp(data),
        )
    try:
        return FrameHeader.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        reason, msg = _reason_of(err)
        raise ProtocolError(reason, _detail(err, msg), frame_id, _readable_stamp(data)) from None


# ---- pixels -------------------------------------------------------------------------------------

#: Camera modes (artifact ``input_modes``) and the encodings of each; a JPEG/PNG is mono or colour by
#: the channels its own header declares.
RAW_MODE = {Encoding.mono8: "mono", Encoding.rgb8: "colour", Encoding.bgr8: "colour"}
COLOUR_ONLY = ("colour",)

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 1, 6: 3}  # colour type → channels decoded (alpha dropped)
#: JPEG markers with a length but no SOF before it (APPn, DQT, DHT, COM, DRI …) that are looked at; a
#: stream whose SOF comes later is refused (real encoders write it within the first ten).
JPEG_MAX_SEGMENTS = 64
_JPEG_SOF = {m for m in range(0xC0, 0xD0) if m not in (0xC4, 0xC8, 0xCC)}
_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}


def stream_geometry(encoding: Encoding, payload: memoryview | bytes) -> tuple[int, int, int]:
    """(width, height, channels) a JPEG or PNG stream declares in its own header (the SOF segment, the
    IHDR chunk): a few bytes read, nothing decoded. Raises :class:`ProtocolError` (decode_failed)."""
    b = memoryview(payload).cast("B") if not isinstance(payload, bytes) else payload
    n = len(b)

    def fail(text: str) -> ProtocolError:
        return ProtocolError(RejectReason.decode_failed, f"{encoding.value}: {text}")

    if encoding is Encoding.png:
        if n < 8 or bytes(b[:8]) != _PNG_MAGIC:
            raise fail(f"not a PNG stream (starts with {bytes(b[:8])!r})")
        if n < 26:
            raise fail(f"truncated before the IHDR chunk ({n} bytes)")
        length, kind, w, h, _depth, colour = struct.unpack_from(">I4sIIBB", b, 8)
        if kind != b"IHDR" or length != 13:
            raise fail(f"expected the IHDR chunk first, found {kind!r} of {length} bytes")
        if colour not in _PNG_CHANNELS:
            raise fail(f"IHDR colour type {colour} is not one of {sorted(_PNG_CHANNELS)}")
        return w, h, _PNG_CHANNELS[colour]
    if n < 4 or b[0] != 0xFF or b[1] != 0xD8:
        raise fail(f"not a JPEG stream (starts with {bytes(b[:4])!r})")
    i = 2
    for _ in range(JPEG_MAX_SEGMENTS):
        if i + 1 >= n:
            break
        if b[i] != 0xFF:
            raise fail(f"expected a marker at byte {i}, found 0x{b[i]:02x}")
        fill = i
        while i < n and b[i] == 0xFF and i - fill < 16:  # fill bytes before a marker
            i += 1
        if i >= n:
            break
        marker = b[i]
        i += 1
        if marker in _JPEG_STANDALONE:
            continue
        if marker in (0xD9, 0xDA, 0xFF):
            raise fail(f"no SOF segment before marker 0x{marker:02x} at byte {i - 1}")
        if i + 2 > n:
            break
        (length,) = struct.unpack_from(">H", b, i)
        if length < 2:
            raise fail(f"segment 0x{marker:02x} at byte {i - 2} has length {length}")
        if marker in _JPEG_SOF:
            if i + 8 > n or length < 8:
                break
            _precision, h, w, components = struct.unpack_from(">BHHB", b, i + 2)
            if w == 0 or h == 0:
                raise fail(f"SOF declares {w}x{h} (a height defined later by DNL is not supported)")
            if components not in (1, 3, 4):
                raise fail(f"SOF declares {components} components, expected 1, 3 or 4")
            return w, h, 1 if components == 1 else 3
        i += length
    raise fail(f"no SOF segment within the first {JPEG_MAX_SEGMENTS} segments and {min(i, n)} bytes")


_quiet_lock = threading.Lock()
_quiet_pipe: tuple[int, int] | None = None


def imdecode_quiet(buf: np.ndarray, flags: int) -> tuple[np.ndarray | None, str]:
    """cv2.imdecode with what libjpeg, libpng and OpenCV print on stderr during the call captured and
    returned (they write to file descriptor 2 directly, bypassing any logging): (image or None, text).

    File descriptor 2 points at a non-blocking pipe for the duration of the call (microseconds), so a
    decoder that prints a lot loses the excess instead of blocking; nothing else of the service writes
    to stderr from another thread meanwhile (the receiver thread never logs)."""
    import cv2

    global _quiet_pipe
    with _quiet_lock:
        if _quiet_pipe is None:
            r, w = os.pipe()
            os.set_blocking(r, False)
            os.set_blocking(w, False)
            _quiet_pipe = (r, w)
        r, w = _quiet_pipe
        try:
            saved = os.dup(2)
        except OSError:  # no stderr at all (a daemon with fd 2 closed): nothing to keep clean
            return cv2.imdecode(buf, flags), ""
        try:
            os.dup2(w, 2)
            image = cv2.imdecode(buf, flags)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        chunks = []
        while True:
            try:
                chunk = os.read(r, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            chunks.append(chunk)
    return image, b"".join(chunks).decode("utf-8", "replace").strip()


def decode_pixels(
    header: FrameHeader,
    payload: memoryview | bytes,
    modes: Collection[str] = COLOUR_ONLY,
    on_message: Callable[[str], None] | None = None,
) -> np.ndarray:
    """The image as uint8, H×W (mono) or H×W×3 (BGR). Raw payloads are a read-only view, no copy except
    rgb8 → BGR. A JPEG/PNG is checked against the header by its own SOF / IHDR before it is decoded (so a
    small file that declares a huge image costs microseconds, not a decode), then goes through
    cv2.imdecode; what the decoder prints on stderr goes to ``on_message`` instead. ``modes``: the camera
    modes the model accepts (artifact ``input_modes``). Raises :class:`ProtocolError`."""
    import cv2

    w, h, enc = header.width, header.height, header.encoding
    if enc in RAW_CHANNELS:
        if RAW_MODE[enc] not in modes:
            raise ProtocolError(
                RejectReason.mode_not_supported,
                f"encoding: {enc.value} is {RAW_MODE[enc]}, the model takes {', '.join(modes)}",
                header.frame_id,
            )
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
    try:
        sw, sh, channels = stream_geometry(enc, payload)
    except ProtocolError as err:
        raise ProtocolError(err.reason, err.text, header.frame_id) from None
    if (sw, sh) != (w, h):
        over = (
            f", over the limit of {MAX_SIDE} px a side and {MAX_PIXELS} pixels"
            if max(sw, sh) > MAX_SIDE or sw * sh > MAX_PIXELS
            else ""
        )
        own = "IHDR" if enc is Encoding.png else "SOF"
        raise ProtocolError(
            RejectReason.size_mismatch,
            f"header says {w}x{h}, the {enc.value} stream's {own} says {sw}x{sh}{over}; not decoded",
            header.frame_id,
        )
    mode = "mono" if channels == 1 else "colour"
    if mode not in modes:
        raise ProtocolError(
            RejectReason.mode_not_supported,
            f"the {enc.value} stream has {channels} channel(s), {mode}; the model takes {', '.join(modes)}",
            header.frame_id,
        )
    flags = cv2.IMREAD_GRAYSCALE if channels == 1 else cv2.IMREAD_COLOR
    image, chatter = imdecode_quiet(np.frombuffer(payload, dtype=np.uint8), flags)
    if chatter and on_message is not None:
        on_message(chatter)
    if image is None:
        raise ProtocolError(
            RejectReason.decode_failed,
            f"cv2.imdecode could not read {len(payload)} bytes as {enc.value}"
            + (f" ({chatter.splitlines()[-1][:120]})" if chatter else ""),
            header.frame_id,
        )
    if image.shape[:2] != (h, w):
        raise ProtocolError(
            RejectReason.size_mismatch,
            f"header says {w}x{h}, {enc.value} is {image.shape[1]}x{image.shape[0]}",
            header.frame_id,
        )
    return image


# ---- poses: the runtime's units <-> the wire's ---------------------------------------------------

#: The translation units a pose may be given or read in: "mm" (fusion's ``PoseEstimate``, the metrics)
#: or "m" (the wire, the pose filter). A covariance is over (δθ rad, δt in the same unit), rotation first.
LengthUnit = Literal["mm", "m"]
_WIRE_ORDER = [3, 4, 5, 0, 1, 2]  # (rot, trans) <-> the wire's (trans, rot), either way
_MM_PER_M = np.array([1.0, 1.0, 1.0, 1e3, 1e3, 1e3])  # scales a (rot, trans) vector from m to mm


class Pose(NamedTuple):
    """A pose read off the wire: ``R`` model → camera (3×3), ``t`` in the unit asked for, ``covariance``
    6×6 over (δθ rad, δt in that unit), rotation first, or None where the message had none."""

    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray | None


def _check_unit(unit: str) -> None:
    if unit not in ("mm", "m"):
        raise ValueError(f"unit: expected 'mm' or 'm', found {unit!r}")


def covariance_to_wire(cov_rot_trans_mm: np.ndarray) -> list[float] | None:
    """Fusion's 6×6 (rot rad, trans mm) → the wire's row-major (x, y, z [m], rot x, y, z [rad])."""
    cov = np.asarray(cov_rot_trans_mm, dtype=np.float64)
    scale = np.array([1e-3, 1e-3, 1e-3, 1.0, 1.0, 1.0])
    out = cov[np.ix_(_WIRE_ORDER, _WIRE_ORDER)] * np.outer(scale, scale)
    if not np.all(np.isfinite(out)):
        return None
    return out.ravel().tolist()


def covariance_from_wire(values: list[float] | None, unit: LengthUnit = "mm") -> np.ndarray | None:
    """The wire's row-major 6×6 (x, y, z [m], rot x, y, z [rad]) → (rot rad, trans ``unit``), or None."""
    _check_unit(unit)
    if values is None:
        return None
    cov = np.asarray(values, np.float64).reshape(6, 6)[np.ix_(_WIRE_ORDER, _WIRE_ORDER)]
    return cov * np.outer(_MM_PER_M, _MM_PER_M) if unit == "mm" else cov


def pose_message(
    R: np.ndarray | None,
    t: np.ndarray | None,
    covariance: np.ndarray | None = None,
    *,
    unit: LengthUnit = "mm",
    filtered: bool = False,
) -> dict[str, Any]:
    """The pose fields of a :class:`PoseMessage` from a pose in the runtime's units: ``R`` model →
    camera, ``t`` in ``unit`` ("mm": a ``PoseEstimate``; "m": the pose filter's), ``covariance`` 6×6 over
    (δθ rad, δt ``unit``). ``quaternion``, ``translation_m``, ``covariance`` (or with ``filtered`` the
    ``filtered_*`` three); all null when ``R`` is None (no pose), the covariance null when absent or
    not finite. :func:`pose_from_message` reads them back."""
    _check_unit(unit)
    prefix = "filtered_" if filtered else ""
    fields: dict[str, Any] = dict.fromkeys(
        (f"{prefix}quaternion", f"{prefix}translation_m", f"{prefix}covariance")
    )
    if R is None:
        return fields
    fields[f"{prefix}quaternion"] = [float(v) for v in matrix_to_quaternion(R)]
    if unit == "mm":
        fields[f"{prefix}translation_m"] = [float(v) * 1e-3 for v in t]
        cov_mm = covariance
    else:
        fields[f"{prefix}translation_m"] = [float(v) for v in t]
        # through mm, so the wire values are those covariance_to_wire gives a fusion covariance
        cov_mm = None if covariance is None else covariance * np.outer(_MM_PER_M, _MM_PER_M)
    fields[f"{prefix}covariance"] = None if cov_mm is None else covariance_to_wire(cov_mm)
    return fields


def pose_from_message(msg: dict[str, Any], *, unit: LengthUnit = "mm", filtered: bool = False) -> Pose | None:
    """The pose of an unpacked pose message in the runtime's units (``pose_message``'s inverse): the
    measured pose of an ``ok`` message, or with ``filtered`` the filter's pose (``serve --track``,
    whatever the status); None where the message has none."""
    _check_unit(unit)
    prefix = "filtered_" if filtered else ""
    q, t = msg.get(f"{prefix}quaternion"), msg.get(f"{prefix}translation_m")
    if q is None or t is None or (not filtered and msg.get("status") != "ok"):
        return None
    t_m = np.asarray(t, np.float64)
    return Pose(
        quaternion_to_matrix(np.asarray(q, np.float64)),
        t_m * 1e3 if unit == "mm" else t_m,
        covariance_from_wire(msg.get(f"{prefix}covariance"), unit),
    )


def finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None
