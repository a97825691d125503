"""The no-target decision: is there a target behind a pose that fusion found?

Fusion answers ``ok`` whenever some cell clears τ and PnP fits its corners, and on a frame with no
target (black, noise, Earth, Sun glare) the network still puts a few cells above τ: the independent
client got ``ok`` on a black frame (score 0.33, 8 inliers) and on uniform noise (0.60, 16 of 80).
``NoTargetRule`` turns such an ``ok`` into ``no_target`` from what the estimate already carries:

=========================  =========================================================================
feature                    meaning
=========================  =========================================================================
``score``                  objectness probability of the most confident cell (the wire's ``score``)
``inliers``                correspondences within the RANSAC threshold of the pose
``correspondences``        8 per kept cell
``inlier_ratio``           inliers / correspondences: do the kept cells agree on one pose?
``cells``                  kept cells (≤ α): how many cells cleared τ within the level quotas
``levels_used``            pyramid levels that contributed a kept cell (agreement between levels)
``reprojection_rms_px``    RMS residual of the inliers (sensor pixels)
``translation_sigma_rel``  √trace(Σ_t) / t_z: the translation's 1-σ size relative to its depth
``rotation_sigma_deg``     √trace(Σ_R) in degrees
``depth_mm``               t_z of the pose
=========================  =========================================================================

A threshold left ``None`` is not applied; a pose passes when every set threshold holds (and the
optional ``LinearTerm``, a line in the plane of two features such as ``score`` and
``ln rotation_sigma_deg``), and a NaN feature fails whatever uses it.

What a consumer should gate on: ``status == "ok"`` after the rule. ``score`` alone is the network's
objectness of its most confident cell (a probability that the cell holds the target's centre, as
trained), not a probability that the pose is right: on target-free frames the shipped model reaches
0.88 (Earth limb) and 0.81 (Sun glare), on far targets it goes down to 0.74.

The thresholds are data, fitted per model (``export.calibrate``) and carried by the artifact under
``flightpose.no_target`` (``ArtifactMetadata.no_target``); an artifact without the key has no rule
and answers as before. numpy and pydantic only.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from flightpose.core.geometry import NUM_KEYPOINTS

if TYPE_CHECKING:
    from flightpose.estimate.fusion import PoseEstimate

RULE_VERSION = 1
Verdict = Literal["ok", "no_target"]

FEATURES: tuple[str, ...] = (
    "score",
    "inliers",
    "correspondences",
    "inlier_ratio",
    "cells",
    "levels_used",
    "reprojection_rms_px",
    "translation_sigma_rel",
    "rotation_sigma_deg",
    "depth_mm",
)

#: rule field -> (feature, "min" | "max"): ``min_x`` keeps poses with x ≥ the value, ``max_x`` x ≤ it.
THRESHOLDS: dict[str, tuple[str, str]] = {
    "min_score": ("score", "min"),
    "min_inliers": ("inliers", "min"),
    "min_inlier_ratio": ("inlier_ratio", "min"),
    "min_cells": ("cells", "min"),
    "min_levels_used": ("levels_used", "min"),
    "max_reprojection_rms_px": ("reprojection_rms_px", "max"),
    "max_translation_sigma_rel": ("translation_sigma_rel", "max"),
    "max_rotation_sigma_deg": ("rotation_sigma_deg", "max"),
    "min_depth_mm": ("depth_mm", "min"),
    "max_depth_mm": ("depth_mm", "max"),
}


class NoTargetRuleError(ValueError):
    """A rule document is malformed: the field (``source``: ``field``), expected and found."""

    def __init__(self, field: str, expected: str, found: Any, source: str = "no_target rule"):
        self.field, self.expected, self.found, self.source = field, expected, found, source
        super().__init__(f"{source}: {field}: expected {expected}, found {str(found)[:120]}")


def features(estimate: PoseEstimate) -> dict[str, float]:
    """The decision's features of one estimate (see the module table); NaN where undefined."""
    n = int(estimate.correspondences)
    cells_per_level = tuple(int(c) for c in estimate.cells_per_level)
    t = np.asarray(estimate.t, dtype=np.float64).reshape(-1)
    cov = np.asarray(estimate.covariance, dtype=np.float64)
    depth = float(t[2]) if t.size == 3 else math.nan
    sigma_t = sigma_r = math.nan
    if cov.shape == (6, 6) and np.all(np.isfinite(cov)):
        sigma_r = math.degrees(math.sqrt(max(float(np.trace(cov[:3, :3])), 0.0)))
        sigma_t = math.sqrt(max(float(np.trace(cov[3:, 3:])), 0.0))
    return {
        "score": float(estimate.score),
        "inliers": float(estimate.inliers),
        "correspondences": float(n),
        "inlier_ratio": float(estimate.inliers) / n if n > 0 else math.nan,
        "cells": float(n // NUM_KEYPOINTS),
        "levels_used": float(sum(1 for c in cells_per_level if c > 0)),
        "reprojection_rms_px": float(estimate.reprojection_rms_px),
        "translation_sigma_rel": sigma_t / depth if depth > 0 and math.isfinite(sigma_t) else math.nan,
        "rotation_sigma_deg": sigma_r,
        "depth_mm": depth,
    }


#: Features whose scale is multiplicative (positive, spread over decades): a linear term uses ln of them.
LOG_FEATURES: tuple[str, ...] = (
    "inliers",
    "correspondences",
    "cells",
    "reprojection_rms_px",
    "translation_sigma_rel",
    "rotation_sigma_deg",
    "depth_mm",
)


def transformed(values: dict[str, float], feature: str, log: bool) -> float:
    """``ln x`` (NaN unless x > 0) when ``log``, else ``x``."""
    x = float(values.get(feature, math.nan))
    if not log:
        return x
    return math.log(x) if x > 0 and math.isfinite(x) else math.nan


class LinearTerm(BaseModel):
    """A pose passes when ``Σ_f weights[f] · φ_f(x_f) ≥ min``, ``φ_f = ln`` for the features in ``log``
    and the identity for the others (a line in a plane of two features: the "2-feature rule")."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    weights: dict[str, float]
    log: tuple[str, ...] = ()
    min: float

    @model_validator(mode="after")
    def _check(self):
        unknown = sorted(set(self.weights) - set(FEATURES))
        if not self.weights or unknown:
            raise ValueError(
                f"weights: expected one or more of {list(FEATURES)}, found {sorted(self.weights)}"
            )
        stray = sorted(set(self.log) - set(self.weights))
        if stray:
            raise ValueError(
                f"log: expected features among the weights {sorted(self.weights)}, found {stray}"
            )
        if not all(math.isfinite(w) for w in [*self.weights.values(), self.min]):
            raise ValueError(f"weights, min: expected finite numbers, found {self.weights}, {self.min}")
        return self

    def value(self, values: dict[str, float]) -> float:
        """``Σ_f weights[f] · φ_f(x_f)`` (NaN when a feature is undefined)."""
        return float(sum(w * transformed(values, f, f in self.log) for f, w in self.weights.items()))

    def passes(self, values: dict[str, float]) -> bool:
        v = self.value(values)
        return math.isfinite(v) and v >= self.min


class NoTargetRule(BaseModel):
    """Thresholds on the features that an ``ok`` pose must meet to stay ``ok``, and optionally one
    linear term over two features (``LinearTerm``).

    Every threshold defaults to ``None`` (not applied) and ``linear`` to ``None``: the default rule
    passes every pose, so a rule changes answers only through fitted values. ``fit`` records how the
    values were found (data, rates), for the model card; it does not take part in the decision.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    version: int = RULE_VERSION
    # thresholds; None: not applied (THRESHOLDS gives each one's feature and direction)
    min_score: float | None = None
    min_inliers: float | None = None
    min_inlier_ratio: float | None = None
    min_cells: float | None = None
    min_levels_used: float | None = None
    max_reprojection_rms_px: float | None = None
    max_translation_sigma_rel: float | None = None
    max_rotation_sigma_deg: float | None = None
    min_depth_mm: float | None = None
    max_depth_mm: float | None = None
    linear: LinearTerm | None = None
    # The refinement's evidence, applied after it (``confirm``) to the poses the fields above let
    # through: a pose the target's edges did not confirm (its refinement scored below
    # ``min_edge_score``) is no target unless the network's score reaches ``unconfirmed_min_score``.
    # A frame with no refinement (none in the artifact, skipped for the deadline or a target too small)
    # has no such evidence and is not judged by it. None: not applied.
    min_edge_score: float | None = None
    unconfirmed_min_score: float | None = None
    # ... and a pose whose edges scored under ``edge_floor`` is no target whatever the network's score:
    # the refinement sampled the silhouette the pose predicts and found almost none of it (fitted on
    # target frames to keep every good detection). None: not applied.
    edge_floor: float | None = None
    fit: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check(self):
        if self.version != RULE_VERSION:
            raise ValueError(f"version: expected {RULE_VERSION}, found {self.version}")
        for name in THRESHOLDS:
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"{name}: expected a finite number or null, found {v}")
        for name in ("min_edge_score", "unconfirmed_min_score", "edge_floor"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name}: expected a number in [0, 1] or null, found {v}")
        if (self.min_edge_score is None) != (self.unconfirmed_min_score is None):
            raise ValueError(
                "min_edge_score, unconfirmed_min_score: expected both or neither, found "
                f"{self.min_edge_score}, {self.unconfirmed_min_score}"
            )
        if self.edge_floor is not None and not (self.confirms and self.edge_floor <= self.min_edge_score):
            raise ValueError(
                f"edge_floor: expected null or at most min_edge_score ({self.min_edge_score}), found {self.edge_floor}"
            )
        if self.min_depth_mm is not None and self.max_depth_mm is not None:
            if self.min_depth_mm >= self.max_depth_mm:
                raise ValueError(
                    f"min_depth_mm, max_depth_mm: expected min < max, found {self.min_depth_mm}, {self.max_depth_mm}"
                )
        return self

    # ---- the decision ---------------------------------------------------------------------------
    @property
    def thresholds(self) -> dict[str, float]:
        """The applied thresholds: {rule field: value}."""
        return {name: getattr(self, name) for name in THRESHOLDS if getattr(self, name) is not None}

    def failed(self, values: dict[str, float]) -> list[str]:
        """The rule fields (thresholds, ``linear``) that a feature dict does not meet; [] when it passes."""
        out = []
        for name, value in self.thresholds.items():
            feature, kind = THRESHOLDS[name]
            x = values.get(feature, math.nan)
            if not math.isfinite(x) or (x < value if kind == "min" else x > value):
                out.append(name)
        if self.linear is not None and not self.linear.passes(values):
            out.append("linear")
        return out

    def describe(self) -> str:
        """One line for people: ``score >= 0.77, ln(rotation_sigma_deg)·-0.087 + score >= 0.59``."""
        parts = [
            f"{THRESHOLDS[n][0]} {'>=' if THRESHOLDS[n][1] == 'min' else '<='} {v:.4g}"
            for n, v in self.thresholds.items()
        ]
        if self.linear is not None:
            terms = " + ".join(
                f"{w:.4g}·{'ln ' if f in self.linear.log else ''}{f}" for f, w in self.linear.weights.items()
            )
            parts.append(f"{terms} >= {self.linear.min:.4g}")
        if self.confirms:
            floor = "" if self.edge_floor is None else f", edge score >= {self.edge_floor:.4g}"
            parts.append(
                f"edge score >= {self.min_edge_score:.4g} or score >= {self.unconfirmed_min_score:.4g}{floor} "
                "(after the refinement)"
            )
        return ", ".join(parts) if parts else "none (every pose passes)"

    @property
    def empty(self) -> bool:
        """True when the rule applies nothing (every pose passes)."""
        return not self.thresholds and self.linear is None and not self.confirms

    @property
    def confirms(self) -> bool:
        """Whether the rule judges poses by the refinement's edge score too (``confirm``)."""
        return self.min_edge_score is not None

    def unconfirmed(self, score: float, edge_score: float | None, unchecked: bool = False) -> bool:
        """Whether a pose of network ``score`` whose refinement scored ``edge_score`` (None or NaN: no
        refinement ran) fails the edge evidence. ``unchecked``: the refinement that would have judged the
        edges did not run for want of time — no evidence either way, so the pose stands on the network's
        score alone, as one its edges did not confirm."""
        if not self.confirms:
            return False
        if unchecked:
            return not score >= self.unconfirmed_min_score
        if edge_score is None or not math.isfinite(edge_score):
            return False
        if self.edge_floor is not None and edge_score < self.edge_floor:
            return True
        return edge_score < self.min_edge_score and not score >= self.unconfirmed_min_score

    def confirm(
        self, estimate: PoseEstimate, edge_score: float | None, unchecked: bool = False
    ) -> PoseEstimate:
        """After the refinement: an ``ok`` estimate whose edges did not confirm it (``unconfirmed``;
        ``unchecked``: the deadline skipped the refinement) turned into ``no_target``, its pose cleared as
        ``apply`` clears it; others unchanged."""
        if estimate.status != "ok" or not self.unconfirmed(float(estimate.score), edge_score, unchecked):
            return estimate
        return no_target(estimate)

    def verdict(self, estimate: PoseEstimate) -> tuple[Verdict, dict[str, float]]:
        """("ok" | "no_target", the features). Only an ``ok`` estimate can be ``ok``; any other
        status (no cell above τ, PnP failed, …) has no pose to keep and reads ``no_target``."""
        values = features(estimate)
        if estimate.status != "ok":
            return "no_target", values
        return ("no_target" if self.failed(values) else "ok"), values

    def apply(self, estimate: PoseEstimate) -> PoseEstimate:
        """The estimate, with an ``ok`` that fails the rule turned into ``no_target``.

        The pose (R, t, covariance) of a rejected estimate is cleared, as fusion's own no-target
        answer has none; the scalar diagnostics (score, inliers, RMS, cells) are kept for telemetry.
        Other statuses pass through unchanged.
        """
        if estimate.status != "ok" or not self.failed(features(estimate)):
            return estimate
        return no_target(estimate)

    # ---- data -------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (the artifact's ``flightpose.no_target`` value)."""
        return self.model_dump(mode="json")

    @classmethod
    def from_dict(cls, data: Any, source: str = "no_target rule") -> NoTargetRule:
        """Validate a rule document; a malformed one raises NoTargetRuleError naming the field."""
        if isinstance(data, NoTargetRule):
            return data
        if not isinstance(data, dict):
            raise NoTargetRuleError("top level", "an object of thresholds", type(data).__name__, source)
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            err = exc.errors()[0]
            field = ".".join(str(x) for x in err["loc"]) or "top level"
            raise NoTargetRuleError(field, err["msg"], err.get("input"), source) from None

    @classmethod
    def from_metadata(cls, metadata: Any) -> NoTargetRule | None:
        """The rule an artifact carries (``ArtifactMetadata.no_target``), or None when it has none."""
        value = getattr(metadata, "no_target", None)
        if value is None:
            return None
        return cls.from_dict(value, source="model metadata 'flightpose.no_target'")


def no_target(estimate: PoseEstimate) -> PoseEstimate:
    """``estimate`` as a ``no_target`` answer: its pose (R, t, covariance) cleared, as fusion's own
    no-target answer has none; the scalar diagnostics (score, inliers, RMS, cells) kept for telemetry."""
    return replace(
        estimate,
        status="no_target",
        R=np.full((3, 3), np.nan),
        t=np.full(3, np.nan),
        covariance=np.full((6, 6), np.nan),
    )


def apply_rule(rule: NoTargetRule | None, estimate: PoseEstimate) -> PoseEstimate:
    """``rule.apply(estimate)``, or the estimate unchanged when there is no rule."""
    return estimate if rule is None else rule.apply(estimate)
