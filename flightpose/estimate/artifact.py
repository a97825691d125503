"""The artifact contract: what an exported model file must carry (docs/design.md, "The artifact contract").

One ONNX file, static input shape:

- input ``image``: uint8 ``[1, H, W, 3]``, BGR, already warped to the internal camera. The graph
  does BGR→RGB, /255, mean/std and NHWC→NCHW itself.
- outputs, for each level name ``L`` of ``levels`` in order:
  ``scores_L`` float32 ``[1, H_L·W_L, C]`` (sigmoid objectness probabilities) and
  ``corners_L`` float32 ``[1, H_L·W_L, C, 8, 2]`` (decoded (u, v) pixels in the internal image);
  cell index ``i·W_L + j``, cell centre ``(j·σ + σ/2, i·σ + σ/2)``.

Everything else the runtime needs is in ``metadata_props`` under ``flightpose.<field>``, each value
a JSON document. The runtime trusts nothing else and refuses a file that lacks a key, naming it.
"""

from __future__ import annotations

import json
import math
from typing import Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeFloat,
    ValidationError,
    field_validator,
    model_validator,
)

from flightpose.core.geometry import NUM_KEYPOINTS
from flightpose.core.grid import level_grid
from flightpose.estimate.detection import NoTargetRule
from flightpose.estimate.fusion import FusionConfig
from flightpose.refine.edge_model import RefineSpec

FORMAT_VERSION = 1
PREFIX = "flightpose."
INPUT_NAME = "image"


def score_output(level: str) -> str:
    return f"scores_{level}"


def corner_output(level: str) -> str:
    return f"corners_{level}"


class MetadataError(ValueError):
    """An artifact's metadata is missing a key or holds a malformed value."""

    def __init__(self, key: str, problem: str, source: str = "model"):
        self.key, self.problem, self.source = key, problem, source
        super().__init__(f"{source}: metadata key '{PREFIX}{key}' {problem}")


_FUSION = FusionConfig()  # the one home of the τ/α/λ defaults


class FusionDefaults(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    objectness_threshold: float = Field(_FUSION.objectness_threshold, gt=0.0, lt=1.0)
    alpha: float = Field(_FUSION.alpha, gt=0.0)
    lam: float = Field(_FUSION.lam, ge=0.0)


class Normalization(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    order: str = "RGB"  # channel order the mean/std apply to; the input is always BGR


class FoveaSpec(BaseModel):
    """Present when the network was trained for the fovea pass as well as the wide one: the same
    network is run a second time on a virtual camera (flightpose.core.camera.virtual_camera) that makes the
    target's diameter span ``fill`` of the input width."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    fill: float = Field(gt=0.0, le=4.0)
    # the training views' jitter (documentation): one value, or one per view of each training image
    centre_jitter: NonNegativeFloat | tuple[NonNegativeFloat, ...] = 0.0
    zoom_jitter: NonNegativeFloat | tuple[NonNegativeFloat, ...] = 0.0
    # fovea passes per frame the shipping step measured best (the later ones re-centre on the former)
    iterations: int = Field(2, ge=1, le=4)
    # quarter-turn views of the final fovea pass fused in one PnP (flightpose.estimate.fovea.FoveaConfig)
    rotations: Literal[1, 2, 4] = 1
    # nearer than this many diameters the fovea's fill shrinks for perspective, as the network's training
    # views did (flightpose.core.camera.perspective_fill); 0: a constant fill. An artifact written before the
    # key was trained and served at 4.0.
    perspective_depth_d: float = 4.0

    @model_validator(mode="after")
    def _check_perspective(self):
        d = self.perspective_depth_d
        if not (d == 0.0 or (math.isfinite(d) and d > 0.5)):
            raise ValueError(
                f"perspective_depth_d: expected 0 (constant fill) or a distance above 0.5 d, found {d}"
            )
        return self


InputMode = Literal["colour", "mono"]

COVARIANCE_VERSION = 1


class CovarianceCalibration(BaseModel):
    """How much larger the pose errors are than fusion's covariance says: ``Σ_cal = D Σ D`` with
    ``D = diag(√a, √a, √a, √b, √b, √b)``, a = ``scale_rotation``, b = ``scale_translation``, over
    fusion's (δθ rad, left perturbation in the camera frame; δt mm). The rotation block scales by a,
    the translation block by b, their cross terms by √(ab): Σ stays positive definite, and a scale per
    block commutes with turning both blocks by one camera rotation (the fovea's virtual camera), so it
    applies as well before as after the pose returns to the sensor frame. ``model`` says which fit
    gave it: ``one_scale`` (a = b) or ``per_block``. Fitted by ``export.calibrate`` on validation
    poses (``fitted_on``: the data; ``n``: the poses; ``nees``: the fit's before/after, documentation)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    version: int = COVARIANCE_VERSION
    model: Literal["one_scale", "per_block"] = "one_scale"
    scale_rotation: float
    scale_translation: float
    fitted_on: dict[str, Any] = Field(default_factory=dict)
    n: int = 0
    nees: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check(self):
        if self.version != COVARIANCE_VERSION:
            raise ValueError(f"version: expected {COVARIANCE_VERSION}, found {self.version}")
        for name in ("scale_rotation", "scale_translation"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name}: expected a finite number > 0, found {v}")
        if self.model == "one_scale" and self.scale_rotation != self.scale_translation:
            raise ValueError(
                f"scale_rotation, scale_translation: expected equal scales for model 'one_scale', found "
                f"{self.scale_rotation}, {self.scale_translation}"
            )
        if self.n < 0:
            raise ValueError(f"n: expected the number of poses fitted on (>= 0), found {self.n}")
        return self

    def apply(self, covariance: np.ndarray) -> np.ndarray:
        """The calibrated 6×6 covariance ``D Σ D`` (NaN stays NaN)."""
        d = np.sqrt(np.array([self.scale_rotation] * 3 + [self.scale_translation] * 3))
        return np.asarray(covariance, dtype=np.float64) * np.outer(d, d)


class ArtifactMetadata(BaseModel):
    """Every fact the runtime needs about a model, as the exporter writes it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    format_version: int
    object_name: str
    class_names: list[str]
    keypoints_mm: list[tuple[float, float, float]]  # the 8 the network regresses (box corners, maybe scaled)
    diameter_mm: float = Field(gt=0.0)
    internal_K: list[tuple[float, float, float]]
    input_size: tuple[int, int]  # (width, height)
    levels: list[str]
    strides: list[int]
    reference_sizes: list[float]
    fusion: FusionDefaults
    normalization: Normalization
    backbone: str
    train_config: dict[str, Any]
    dataset: dict[str, Any]
    eval_summary: dict[str, Any]
    # optional keys (an artifact without them is read as before they existed)
    fovea: FoveaSpec | None = None
    #: The camera modes the network was trained for: ``colour`` (bgr8, rgb8, a 3-channel JPEG/PNG) and/or
    #: ``mono`` (mono8, a 1-channel JPEG/PNG, fed to the network as three equal channels). The service
    #: rejects frames of any other mode (reason ``mode_not_supported``). Absent: colour only.
    input_modes: tuple[InputMode, ...] = ("colour",)
    #: The calibrated no-target decision (flightpose.estimate.detection.NoTargetRule: thresholds an ``ok`` pose must
    #: meet, fitted by export.calibrate on the model's own outputs). Absent: no rule, poses as fusion gives them.
    no_target: NoTargetRule | None = None
    #: The calibrated pose covariance (``CovarianceCalibration``: fusion's 6×6 scaled per block, fitted by
    #: export.calibrate on validation poses). Absent: the covariance as fusion gives it.
    covariance: CovarianceCalibration | None = None
    #: The target's mesh and what validation measured of it, for model-based refinement against the
    #: full-resolution frame (flightpose.refine.refiner). Absent: the network's pose is the answer.
    refine: RefineSpec | None = None

    @field_validator("format_version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v != FORMAT_VERSION:
            raise ValueError(f"expected format version {FORMAT_VERSION}, found {v}")
        return v

    @field_validator("keypoints_mm")
    @classmethod
    def _eight_keypoints(cls, v):
        if len(v) != NUM_KEYPOINTS:
            raise ValueError(f"expected {NUM_KEYPOINTS} keypoints, found {len(v)}")
        return v

    @field_validator("internal_K")
    @classmethod
    def _k(cls, v):
        if len(v) != 3 or not np.all(np.isfinite(np.asarray(v))) or v[0][0] <= 0 or v[1][1] <= 0:
            raise ValueError("expected a finite 3x3 matrix with positive focal lengths")
        return v

    @field_validator("input_size")
    @classmethod
    def _size(cls, v):
        if min(v) <= 0:
            raise ValueError(f"expected positive (width, height), found {v}")
        return v

    @field_validator("input_modes")
    @classmethod
    def _modes(cls, v):
        if not v or len(set(v)) != len(v):
            raise ValueError(f"expected one or more distinct modes of colour, mono, found {list(v)}")
        return v

    @model_validator(mode="after")
    def _levels_agree(self):
        n = len(self.levels)
        if n == 0 or len(self.strides) != n or len(self.reference_sizes) != n:
            raise ValueError(
                f"levels, strides and reference_sizes must have the same non-zero length, found "
                f"{n}, {len(self.strides)}, {len(self.reference_sizes)}"
            )
        if not self.class_names:
            raise ValueError("class_names: expected at least one class")
        return self

    # ---- convenient numpy views -------------------------------------------------------------
    @property
    def K_int(self) -> np.ndarray:
        return np.asarray(self.internal_K, dtype=np.float64)

    @property
    def keypoints(self) -> np.ndarray:
        return np.asarray(self.keypoints_mm, dtype=np.float64)

    def level_shape(self, k: int) -> tuple[int, int]:
        """(rows, cols) of level k's grid for the static input size."""
        return level_grid(self.input_size, self.strides[k])

    # ---- (de)serialisation into ONNX metadata_props -----------------------------------------
    def to_props(self) -> dict[str, str]:
        data = self.model_dump(mode="json")
        return {PREFIX + key: json.dumps(value, sort_keys=True) for key, value in data.items()}

    @classmethod
    def from_props(cls, props: dict[str, str], source: str = "model") -> ArtifactMetadata:
        values: dict[str, Any] = {}
        for key in cls.model_fields:
            full = PREFIX + key
            if full not in props:
                if not cls.model_fields[key].is_required():
                    continue
                raise MetadataError(key, "is missing", source)
            try:
                values[key] = json.loads(props[full])
            except json.JSONDecodeError as exc:
                raise MetadataError(key, f"is not valid JSON ({exc.msg})", source) from None
        try:
            return cls.model_validate(values)
        except ValidationError as exc:
            err = exc.errors()[0]
            key = str(err["loc"][0]) if err["loc"] else "?"
            inner = ".".join(str(x) for x in err["loc"][1:])  # the field inside a document value
            raise MetadataError(
                key,
                f"is malformed: {inner + ': ' if inner else ''}{err['msg']} (found {str(err.get('input'))[:80]})",
                source,
            ) from None
