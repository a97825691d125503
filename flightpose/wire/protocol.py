"""The wire protocol of ``flightpose serve`` (docs/design.md, "The wire protocol").

ZeroMQ carries the bytes, msgpack encodes them, the pydantic models below define them. Every
message carries ``protocol`` (:data:`PROTOCOL_VERSION`); a frame of another version is rejected.

Frames in (to the service's SUB socket), either of:

- multipart ``[b"frame", header, pixels]``: ``header`` a msgpack map (:class:`FrameHeader`),
  ``pixels`` the raw or compressed image bytes;
- one part ``header ‖ pixels``: the msgpack map immediately followed by the pixel bytes (for
  ``ZMQ_CONFLATE`` links, which keep only one part of a message).

Out (from the service's one PUB socket): multipart ``[topic, body]`` with topic ``pose``, ``event`` or
``health`` and body a msgpack map (:class:`PoseMessage`; the housekeeping ``EventMessage`` and ``HealthMessage``
of :mod:`flightpose.wire.housekeeping`),
each with a per-topic ``seq`` (0, 1, 2, … from start-up: a gap is a lost message).

Versions: :data:`PROTOCOL_VERSION` changes whenever a field is added, removed or changes its type or
meaning; a frame must carry exactly the service's version.

This module holds the declarations: the version, topics and limits, the encodings and clocks, the
reject reasons, the known cameras and the frame and pose models, with their msgpack codec (the event and
health models: :mod:`flightpose.wire.housekeeping`). The code that
turns bytes into them lives beside it, each in its own module, which builds on this one:
:mod:`flightpose.wire.codec` (a frame's parts and its header), :mod:`flightpose.wire.pixels` (its payload)
and :mod:`flightpose.wire.pose` (pose fields in the runtime's units).

docs/protocol.md is generated from this module and :mod:`flightpose.wire.telemetry` (by
:mod:`flightpose.service.protocol_doc`); do not edit it by hand.
"""

from __future__ import annotations

import math
import os
from enum import StrEnum
from typing import Any, Literal

import msgpack
import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    create_model,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from flightpose.core.distortion import COEFFICIENT_NAMES, PINHOLE, Distortion
from flightpose.core.intrinsics import SWISSCUBE_SENSOR, validate_intrinsics
from flightpose.core.status import PoseFrom
from flightpose.core.status import Status as EstimateStatus
from flightpose.wire.telemetry import STAGES

#: 2: strict header types; ``seq`` on every message; the ``message_too_large`` and ``mode_not_supported``
#: reasons; a compressed stream's own size checked before decoding. Also 2: the pose filter's fields on
#: pose messages (``mode``, ``gated_out``, ``mahalanobis``, ``filtered_*``; null unless ``serve --track``).
#: Also 2: the fovea pass (``pose_from``, ``fovea_skipped``, ``timings_ms.fovea_*``, ``passes_disagree``).
#: Also 2: the optional ``k_convention`` of a frame header (absent: ``pixel_edge``, the meaning K always had).
#: Also 2: the optional ``distortion`` of a frame header (absent: pinhole) and the ``bad_distortion`` reason.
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
    mono16 = (
        "mono16"  # H×W little-endian 16-bit words, one channel: a raw sensor's linear samples (bit_depth)
    )
    rgb8 = "rgb8"  # H×W×3 bytes, R, G, B
    bgr8 = "bgr8"  # H×W×3 bytes, B, G, R (OpenCV order)
    jpeg = "jpeg"  # a JPEG file, decoded with cv2.imdecode
    png = "png"  # a PNG file, decoded with cv2.imdecode


RAW_CHANNELS = {Encoding.mono8: 1, Encoding.mono16: 1, Encoding.rgb8: 3, Encoding.bgr8: 3}
#: bytes of one sample of a raw encoding
SAMPLE_BYTES = {Encoding.mono8: 1, Encoding.mono16: 2, Encoding.rgb8: 1, Encoding.bgr8: 1}
#: encodings whose samples are 16-bit words: a header's ``bit_depth`` (9–16) applies to these (and to a PNG
#: whose IHDR declares 16 bits)
WIDE_ENCODINGS = (Encoding.mono16, Encoding.png)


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
#: (flightpose.core.camera.pixel_centre_matrix: T = +0.5).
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
    "unknown_encoding": "`encoding` is a string but not one of " + ", ".join(e.value for e in Encoding),
    "absurd_size": f"width or height outside 1..{MAX_SIDE}, or more than {MAX_PIXELS} pixels",
    "bad_intrinsics": (
        "K is not 3×3, holds NaN/inf, has a non-positive focal length or a last row ≠ [0, 0, 1], "
        "or neither K nor camera_id is given"
    ),
    "bad_distortion": "`distortion`'s model is unknown, or its coefficients are not the model's count or hold NaN/inf",
    "unknown_camera": "`camera_id` is not a known camera",
    "payload_size": "a raw payload's size is not width × height × channels × bytes a sample (2 for mono16)",
    "sample_range": (
        "a mono16 sample or 16-bit PNG value above 2^bit_depth − 1 (the header's `bit_depth`, 16 when absent), "
        "or a `bit_depth` over 8 for a PNG whose IHDR declares 8 bits"
    ),
    "mode_not_supported": (
        "the frame's camera mode (mono: mono8, mono16 or a 1-channel JPEG/PNG; colour: rgb8, bgr8 or a 3-channel "
        "JPEG/PNG) is not one the model was trained for (its `input_modes`, `flightpose info`)"
    ),
    "decode_failed": (
        "a JPEG/PNG payload that is empty, of the other format, has no readable SOF / IHDR, or that "
        "cv2.imdecode cannot read (corrupt, truncated), or whose decoder reports damaged data (a partly "
        "filled-in image: never posed)"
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
    # flightpose.core.intrinsics' sensor definitions, K as published (SwissCube: fx = fy = 607.573 px)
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


def described(description: str, unit: str = "", **kwargs: Any) -> Any:
    """A documented field: the description and unit go into docs/protocol.md."""
    return Field(description=description, json_schema_extra={"unit": unit}, **kwargs)


class WireMessage(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Inbound(WireMessage):
    """What a client sends: strict types, as the doc writes them (an int is never a float or a string)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


def _string_enum(v: Any) -> Any:
    """Enums are checked by value (strict mode would want the Python enum); only a string may be one."""
    if not isinstance(v, str):
        raise PydanticCustomError("string_type", "Input should be a valid string")
    return v


class Stamp(_Inbound):
    """A point in time on a named clock (ROS builtin_interfaces/Time plus an F´ time base)."""

    sec: int = described("whole seconds since the epoch of `base`", "s")
    nanosec: int = described("nanoseconds within the second", "ns", ge=0, lt=1_000_000_000)
    base: TimeBase = described("the clock: " + ", ".join(b.value for b in TimeBase), strict=False)

    _base_is_a_string = field_validator("base", mode="before")(_string_enum)

    @classmethod
    def from_ns(cls, ns: int, base: TimeBase = TimeBase.unix) -> Stamp:
        return cls(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000, base=base)

    def to_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec


class LensDistortion(_Inbound):
    """The lens distortion of a frame's pixels, OpenCV's models (K is the lens's pinhole part)."""

    model: str = described("the camera model: " + ", ".join(COEFFICIENT_NAMES) + " (fisheye: Kannala–Brandt)")
    coefficients: list[float] = described(
        "finite, in OpenCV's order: none (pinhole), k1 k2 p1 p2 k3 [k4 k5 k6] (plumb_bob), k1 k2 k3 k4 (fisheye)"
    )

    @model_validator(mode="after")
    def _a_valid_lens(self):
        Distortion(self.model, self.coefficients)  # its ValueError names the field, expected and found
        return self


class FrameHeader(_Inbound):
    """The header of one camera frame (msgpack map, in)."""

    protocol: int = described(f"protocol version, must be {PROTOCOL_VERSION}")
    frame_id: int = described("the sender's frame counter, echoed in the answer", ge=0, lt=2**63)
    stamp: Stamp = described("capture time of the image (mid-exposure), echoed in the pose")
    width: int = described("image width", "px", ge=1, le=MAX_SIDE)
    height: int = described("image height", "px", ge=1, le=MAX_SIDE)
    encoding: Encoding = described("pixel encoding: " + ", ".join(e.value for e in Encoding), strict=False)
    K: list[list[float]] | None = described(
        "3×3 row-major intrinsics of the sensor image (fx, 0, cx; 0, fy, cy; 0, 0, 1) in the pixel "
        "convention `k_convention` names (pixel-edge unless it says otherwise, see Conventions); "
        "required unless camera_id is given",
        "px",
        default=None,
    )
    camera_id: str | None = described(
        "a known camera (" + ", ".join(KNOWN_CAMERAS) + ") instead of K", default=None, max_length=64
    )
    k_convention: KConvention = described(
        "the pixel convention of K: pixel_edge (absent or null: pixel k covers [k, k+1), a centred "
        "1024-px sensor's cx is 512.0) or pixel_centre (OpenCV's calibration: pixel centres at integers, "
        "cx 511.5; the service adds 0.5 to cx and cy on receipt). Applies to an explicit K only: a known "
        "camera's K is pixel-edge, and pixel_centre without K is rejected (header_invalid)",
        default=KConvention.pixel_edge,
        strict=False,
    )
    distortion: LensDistortion | None = described(
        "the lens's distortion (absent or null: pinhole); the service remaps the frame to K's pinhole camera",
        default=None,
        exclude_if=lambda v: v is None,  # a frame without it packs as before the field
    )
    bit_depth: int | None = described(
        "significant bits of each sample of a mono16 frame or a 16-bit PNG (a 10-, 12- or 14-bit sensor's linear "
        "counts in the low bits of 16-bit words; absent or null: 16); with an 8-bit encoding absent, null or 8",
        default=None,
        ge=8,
        le=16,
        exclude_if=lambda v: v is None,  # a frame without it packs as before the field
    )
    gt_R: list[list[float]] | None = described(
        "ground-truth rotation model→camera (3×3 row-major, 9 finite numbers), simulation and replay only",
        default=None,
    )
    gt_t_m: list[float] | None = described(
        "ground-truth translation model→camera (x, y, z: 3 finite numbers), simulation and replay only",
        "m",
        default=None,
    )
    deadline_ms: float | None = described(
        "this frame's end-to-end budget from receipt (overrides --budget-ms)",
        "ms",
        default=None,
        gt=0.0,
        le=60_000.0,
        allow_inf_nan=False,
    )

    _encoding_is_a_string = field_validator("encoding", mode="before")(_string_enum)

    @field_validator("bit_depth")
    @classmethod
    def _bit_depth_of_the_encoding(cls, v, info: ValidationInfo):
        enc = info.data.get("encoding")
        if v is None or v == 8 or enc is None or enc in WIDE_ENCODINGS:
            return v
        raise ValueError(f"expected absent or 8 for the 8-bit encoding {enc.value}, found {v}")

    @property
    def significant_bits(self) -> int:
        """The bits of a 16-bit sample that carry the image (``bit_depth``, 16 when absent)."""
        return 16 if self.bit_depth is None else int(self.bit_depth)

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
        # the common case checked in plain Python (this runs per frame); intrinsics.validate_intrinsics words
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

    @property
    def lens(self) -> Distortion:
        """The frame's lens distortion (pinhole when the header has none)."""
        return PINHOLE if self.distortion is None else Distortion(**self.distortion.model_dump())


#: the estimator's outcomes (flightpose.core.status.Status, one list) and the service's own ``rejected``
PoseStatus = Literal[EstimateStatus, "rejected"]
Verdict = Literal["met", "late", "n/a"]


#: Per-stage processing times of one frame: a field per stage of ``telemetry.STAGES``, in its order, in ms
StageTimes = create_model(
    "StageTimes",
    __base__=WireMessage,
    __module__=__name__,
    __doc__="Per-stage processing times of one frame (service monotonic clock).",
    **{s.name: (float, described(s.meaning, "ms", default=0.0)) for s in STAGES},
)


class PoseMessage(WireMessage):
    """One answer per accepted frame (topic ``pose``). Pose of the target in the camera optical frame
    (x right, y down, z forward): X_cam = R · X_model + t."""

    protocol: int = described("protocol version", default=PROTOCOL_VERSION)
    seq: int = described("pose message counter, from 0 at start-up, +1 per message: a gap is a lost message")
    frame_id: int | None = described(
        "the frame's id; null only when the header could not be read", default=None
    )
    stamp: Stamp | None = described(
        "the frame's capture time, unchanged (null only when the header held no valid stamp)", default=None
    )
    status: PoseStatus = described(
        "ok (this frame supports this pose: the network's, or the refinement's that converged on the frame), "
        "predicted (serve --track, a held track: the refinement from the filter's prediction lost the target "
        "on this frame, which supports no pose; the prediction and its grown covariance, pose_from tracked, "
        "for at most the loop's coast time after the last frame that supported the track), lost (serve "
        "--track: such a frame past the coast time; no pose), no_target (the artifact's no-target rule: the network's score, and where the rule asks for "
        "it the refinement's edge score — a pose the target's edges did not confirm, refine_score under "
        "the rule's min_edge_score with a score under its unconfirmed_min_score, or under its edge_floor "
        "whatever the score), too_few_inliers, "
        "pnp_failed, passes_disagree (the wide and fovea passes put the target at positions their "
        "covariances cannot reconcile: no pose) — the estimator's outcome — or rejected (bad input, see "
        "reason)"
    )
    pose_from: PoseFrom | None = described(
        "which path gave the pose: refined (the network's pose — or, with serve --track in tracking mode, the "
        "pose filter's prediction — aligned to the full frame by the target's mesh, when the artifact carries "
        "one and the refinement converged), fovea (the close pass on a virtual camera pointed at the target), "
        "wide (the whole frame; a model without a fovea pass, or a frame whose fovea pass was skipped) or "
        "tracked (serve --track: the refinement from the prediction did not hold the target on this frame; "
        "status predicted with the filter's prediction and its covariance, or lost with none); each with "
        "its own covariance; "
        "null on rejections",
        default=None,
    )
    refine_start: Literal["wide", "fovea", "track"] | None = described(
        "the pose the refinement started from: the wide or the fovea pass's, or the pose filter's "
        "prediction (serve --track in tracking mode: no network pass ran on the frame's path, score is 0; "
        "the network runs beside it on a detector process and its poses are fused when they arrive); null "
        "when the frame was not refined",
        default=None,
    )
    refine_skipped: str = described(
        "why the refinement's pose was not taken: deadline (the budget left could not afford it), "
        "not_converged (its score said it did not converge: the network's pose is answered), too_small (the "
        "target smaller on the image than the refinement was calibrated for); empty when "
        "it was taken or the model carries no mesh",
        default="",
    )
    refine_score: float | None = described(
        "the refinement's convergence score: the fraction of the silhouette found on image edges within "
        "1 px (0–1); null when it did not run",
        default=None,
    )
    fovea_placed_by: Literal["wide", "track"] | None = described(
        "what pointed the fovea pass: this frame's wide pass (its pose; or, when its levels gave no pose or no "
        "cell reached the objectness threshold, its most confident cell's bearing and apparent size), or the "
        "pose filter's prediction "
        "(serve --track in tracking mode: the wide pass is skipped); null when the pose came from the wide pass",
        default=None,
    )
    fovea_skipped: str = described(
        "why the fovea pass did not run: deadline (the budget left after the wide pass could not "
        "afford it), no_wide_pose (the wide pass found no confident cell); empty when it ran or the model has none",
        default="",
    )
    reason: RejectReason | None = described("why the frame was rejected (rejected only)", default=None)
    detail: str = described("a human-readable explanation (rejected only)", default="")
    quaternion: list[float] | None = described(
        "rotation model→camera, (w, x, y, z), w ≥ 0; ok and predicted only", default=None
    )
    translation_m: list[float] | None = described(
        "translation model→camera (x, y, z); ok and predicted only", "m", default=None
    )
    covariance: list[float] | None = described(
        "6×6 row-major covariance over (x, y, z, rot_x, rot_y, rot_z) as in ROS PoseWithCovariance: "
        "translation in m², rotation a small-angle left perturbation exp([δθ]×)·R about the camera "
        "axes in rad²; ok and predicted only",
        "m², rad²",
        default=None,
    )
    score: float = described("objectness probability of the most confident cell", default=0.0)
    inliers: int = described("RANSAC-PnP inlier correspondences", default=0)
    correspondences: int = described("2D-3D correspondences given to PnP", default=0)
    reprojection_rms_px: float | None = described(
        "RMS reprojection error of the inliers in the sensor image", "px", default=None
    )
    timings_ms: StageTimes = described(
        "per-stage times (a rejection too: the stages it went through, and its total)",
        "ms",
        default_factory=StageTimes,
    )
    deadline_ms: float | None = described(
        "the budget this frame was held to (end to end, from receipt)", "ms", default=None
    )
    late: bool = described(
        "true when timings_ms.total exceeded deadline_ms (published anyway)", default=False
    )
    verdict: Verdict = described(
        "budget verdict: met, late, or n/a (rejected before the budget applied)", default="n/a"
    )
    model_sha256: str = described("sha256 of the ONNX file that produced the pose", default="")
    # The pose filter (flightpose.track.filter; `serve --track`, else all null). Filtered fields are present
    # whenever a track exists, also when this frame gave no pose or was gated out (then: the prediction).
    mode: Literal["acquisition", "tracking"] | None = described(
        "tracker mode after this frame: acquisition (no confirmed track) or tracking", default=None
    )
    gated_out: bool | None = described(
        "true when the measured pose was rejected by the filter's χ² gate (an outlier, e.g. a symmetry flip)",
        default=None,
    )
    mahalanobis: float | None = described(
        "Mahalanobis distance of the measured pose from the filter's prediction (default gate 4.74: χ²₆ 99.9 %)",
        default=None,
    )
    filtered_quaternion: list[float] | None = described(
        "filtered rotation model→camera at the frame's stamp, (w, x, y, z), w ≥ 0", default=None
    )
    filtered_translation_m: list[float] | None = described(
        "filtered translation model→camera (x, y, z) at the frame's stamp", "m", default=None
    )
    filtered_covariance: list[float] | None = described(
        "6×6 row-major covariance of the filtered pose, the same layout and units as covariance",
        "m², rad²",
        default=None,
    )


# ---- codec --------------------------------------------------------------------------------------


def pack(message: BaseModel) -> bytes:
    """msgpack bytes of a message (field names as in the docs, enums as strings)."""
    return msgpack.packb(message.model_dump(mode="json", by_alias=True), use_bin_type=True)


def unpack(body: bytes | memoryview) -> dict[str, Any]:
    return msgpack.unpackb(body, raw=False)


def finite_or_none(x: float) -> float | None:
    """``x`` as a float for an optional message field, or None (null) where it is None, NaN or infinite."""
    return float(x) if x is not None and math.isfinite(x) else None
