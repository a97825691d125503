"""Multi-scale fusion (docs/method.md, "Inference"): from per-level corner predictions to one pose.

1. keep cells with objectness above τ;
2. estimate the object size S from the corner spread of the most confident cell;
3. per level keep the N_k most confident cells, N_k = level_quotas(S) (paper eq. 1–2);
4. every kept cell gives 8 correspondences (3D corner ↔ predicted pixel): RANSAC-PnP;
5. a 6×6 covariance from the reprojection residuals and the PnP Jacobian.

No valid pose is an explicit status, never a guess.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal, NamedTuple

import cv2
import numpy as np

from flightpose.core.camera import internal_warp, invert_affine, project, project_camera_points, warp_points
from flightpose.core.geometry import NUM_KEYPOINTS, matrix_to_quaternion, rodrigues_to_matrix
from flightpose.core.status import Status
from flightpose.estimate.quotas import ALPHA, LAMBDA, level_quotas, object_size

_PNP_FLAGS = {"epnp": cv2.SOLVEPNP_EPNP, "sqpnp": cv2.SOLVEPNP_SQPNP}


class LevelPrediction(NamedTuple):
    """One pyramid level's predictions for one class."""

    scores: np.ndarray  # (N,) objectness probabilities
    corners: np.ndarray  # (N, 8, 2) corner pixels in the internal image


@dataclass(frozen=True)
class FusionConfig:
    """Fusion parameters; the defaults are the paper's and its authors' code's."""

    objectness_threshold: float = 0.3  # τ
    alpha: float = ALPHA  # α, total cells kept
    lam: float = LAMBDA  # λ, sharpness of the level assignment
    pnp_method: Literal["epnp", "sqpnp"] = "epnp"
    ransac_threshold_px: float = 5.0
    ransac_iterations: int = 100
    ransac_confidence: float = 0.99
    # Levenberg-Marquardt on the inliers. The paper stops at EPnP; the refinement makes the pose the
    # least-squares one, which the covariance below assumes (measured: 92 % vs 99.5 % of poses inside
    # their 99.9 % ellipsoid) and costs ~0.5 ms.
    refine: bool = True
    # Pose hypotheses scored by inlier count: "cells" (each kept cell's own 8-point pose; exhaustive,
    # deterministic), "ransac" (the paper: cv2.solvePnPRansac alone) or "both".
    hypotheses: Literal["cells", "ransac", "both"] = "cells"
    min_inliers: int = 6

    def __post_init__(self):
        if not 0.0 < self.objectness_threshold < 1.0:
            raise ValueError(f"objectness_threshold: expected (0, 1), found {self.objectness_threshold}")
        if self.pnp_method not in _PNP_FLAGS:
            raise ValueError(f"pnp_method: expected one of {sorted(_PNP_FLAGS)}, found {self.pnp_method!r}")
        if self.hypotheses not in ("cells", "ransac", "both"):
            raise ValueError(f"hypotheses: expected 'cells', 'ransac' or 'both', found {self.hypotheses!r}")
        if self.min_inliers < 4:
            raise ValueError(f"min_inliers: expected at least 4, found {self.min_inliers}")


@dataclass(frozen=True)
class PoseEstimate:
    """The result of fusion. R, t are model→camera; t in the keypoints' unit (mm)."""

    status: Status
    R: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    t: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    score: float = 0.0  # objectness of the most confident cell
    inliers: int = 0
    correspondences: int = 0
    reprojection_rms_px: float = float("nan")
    cells_per_level: tuple[int, ...] = ()
    object_size_px: float = float("nan")
    # 6×6, order (rotation x, y, z [rad, left perturbation in the camera frame], translation x, y, z [mm])
    covariance: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan))

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def quaternion(self) -> np.ndarray:
        """(w, x, y, z); NaN when there is no pose."""
        return matrix_to_quaternion(self.R) if self.ok else np.full(4, np.nan)


def select_cells(
    levels: Sequence[LevelPrediction], reference_sizes: Sequence[float], config: FusionConfig
) -> tuple[list[np.ndarray], float, float]:
    """Steps 1–3: the indices of the cells kept per level, the size estimate S and the best score."""
    tau = config.objectness_threshold
    best_score, best_level, best_cell = -1.0, -1, -1
    above = []
    for k, level in enumerate(levels):
        idx = np.flatnonzero(level.scores > tau)
        above.append(idx)
        if idx.size:
            j = idx[np.argmax(level.scores[idx])]
            if level.scores[j] > best_score:
                best_score, best_level, best_cell = float(level.scores[j]), k, int(j)
    if best_level < 0:
        return [np.empty(0, dtype=np.int64) for _ in levels], float("nan"), 0.0
    size = object_size(levels[best_level].corners[best_cell])
    quotas = level_quotas(size, reference_sizes, config.alpha, config.lam)
    kept = []
    for k, (level, idx) in enumerate(zip(levels, above, strict=True)):
        n = min(int(quotas[k]), idx.size)
        if n == 0:
            kept.append(np.empty(0, dtype=np.int64))
            continue
        order = np.argsort(-level.scores[idx], kind="stable")[:n]
        kept.append(idx[order])
    if sum(len(c) for c in kept) == 0:  # quotas fell on levels with no confident cell
        kept[best_level] = np.array([best_cell])
    return kept, size, best_score


#: 1 / the largest condition number of the PnP normal matrix JᵀJ with which a covariance is given.
#: A well-posed pose of the 8 box corners is at 1e4–1e8 (mm against radians); 1e12 leaves 4 digits.
MAX_CONDITION_INV = 1e-12


def pose_covariance(
    keypoints: np.ndarray, image_points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, float]:
    """Covariance of (δθ, δt) from the Gauss-Newton normal matrix: ``Σ = σ² (JᵀJ)⁻¹``.

    ``σ² = Σ r² / (2n − 6)`` is the residual variance per image coordinate; ``J`` is the Jacobian of
    the projections with respect to a left rotation perturbation ``exp([δθ]×) R`` and ``t + δt``.
    Returns the covariance and the RMS reprojection error (pixels).
    """
    P = keypoints @ R.T  # rotated model points
    X = P + t
    Z = X[:, 2]
    fx, fy = K[0, 0], K[1, 1]
    proj = project_camera_points(X, K)
    residuals = image_points - proj
    n = len(keypoints)
    rms = float(np.sqrt(np.mean(np.sum(residuals**2, axis=1))))
    # d(u,v)/dX, (n, 2, 3)
    dpi = np.zeros((n, 2, 3))
    dpi[:, 0, 0] = fx / Z
    dpi[:, 0, 2] = -fx * X[:, 0] / Z**2
    dpi[:, 1, 1] = fy / Z
    dpi[:, 1, 2] = -fy * X[:, 1] / Z**2
    # dX/dδθ = −[P]×, dX/dδt = I
    skew = np.zeros((n, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -P[:, 2], P[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = P[:, 2], -P[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -P[:, 1], P[:, 0]
    J = np.concatenate([dpi @ -skew, dpi], axis=2).reshape(2 * n, 6)
    dof = max(2 * n - 6, 1)
    sigma2 = float(np.sum(residuals**2)) / dof
    # Inverted through its eigenvalues, so Σ is positive definite by construction. Correspondences
    # that do not fix all six degrees of freedom (the inliers of a near target that fill few corners:
    # measured on held-out 1.1 d frames, 7–14 inliers, condition numbers past 1e17) leave JᵀJ
    # singular to working precision; np.linalg.inv then returned variances of ±1e18, negative ones
    # among them, which a pose filter took as a measurement. Such a pose has no covariance (inf).
    try:
        w, V = np.linalg.eigh(J.T @ J)
    except np.linalg.LinAlgError:
        return np.full((6, 6), np.inf), rms
    if not (np.all(np.isfinite(w)) and w[0] > MAX_CONDITION_INV * w[-1] > 0):
        return np.full((6, 6), np.inf), rms
    cov = sigma2 * (V / w) @ V.T
    return 0.5 * (cov + cov.T), rms


def fuse(
    levels: Sequence[LevelPrediction],
    keypoints: np.ndarray,
    K_int: np.ndarray,
    reference_sizes: Sequence[float],
    config: FusionConfig = FusionConfig(),
) -> PoseEstimate:
    """Fuse per-level corner predictions into one pose in the internal camera (steps 1–5)."""
    if len(levels) != len(reference_sizes):
        raise ValueError(
            f"levels: expected {len(reference_sizes)} (one per reference size), found {len(levels)}"
        )
    kept, size, best = select_cells(levels, reference_sizes, config)
    cells = tuple(int(len(c)) for c in kept)
    if best <= 0.0:
        return PoseEstimate(status="no_target", cells_per_level=cells)
    keypoints = np.asarray(keypoints, dtype=np.float64)
    image_points = np.concatenate(
        [levels[k].corners[idx].reshape(-1, 2) for k, idx in enumerate(kept) if len(idx)]
    ).astype(np.float64)
    object_points = np.tile(keypoints, (len(image_points) // NUM_KEYPOINTS, 1))
    n = len(image_points)
    common = dict(
        status="pnp_failed", score=best, correspondences=n, cells_per_level=cells, object_size_px=size
    )
    if not np.all(np.isfinite(image_points)):
        return PoseEstimate(**common)
    K_int = np.asarray(K_int, dtype=np.float64)
    found = _robust_pnp(object_points, image_points, K_int, config)
    if found is None:
        return PoseEstimate(**common)
    rvec, tvec, inl = found
    if len(inl) < config.min_inliers:
        return PoseEstimate(**{**common, "status": "too_few_inliers", "inliers": int(len(inl))})
    if config.refine:
        rvec, tvec = cv2.solvePnPRefineLM(object_points[inl], image_points[inl], K_int, None, rvec, tvec)
    R, t = rodrigues_to_matrix(rvec), tvec.ravel().astype(np.float64)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))) or t[2] <= 0:
        return PoseEstimate(**common)
    cov, rms = pose_covariance(object_points[inl], image_points[inl], R, t, K_int)
    return PoseEstimate(
        status="ok",
        R=R,
        t=t,
        score=best,
        inliers=int(len(inl)),
        correspondences=n,
        reprojection_rms_px=rms,
        cells_per_level=cells,
        object_size_px=size,
        covariance=cov,
    )


def _inliers(object_points, image_points, K, rvec, tvec, threshold):
    proj = cv2.projectPoints(object_points, rvec, tvec, K, None)[0].reshape(-1, 2)
    return np.flatnonzero(np.sum((proj - image_points) ** 2, axis=1) < threshold**2)


def _robust_pnp(
    object_points: np.ndarray, image_points: np.ndarray, K: np.ndarray, config: FusionConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Robust PnP: score pose hypotheses by their inliers over all correspondences, refit the best.

    The paper runs cv2.solvePnPRansac. Its minimal samples are drawn from correspondences of only 8
    distinct 3D points (the same corner predicted by several cells), so many samples are degenerate:
    a frame with a few wrong cells can end with a poor model, and 100 iterations cost ~3.5 ms. Every
    cell carries a complete, well-conditioned 8-point set, so its own EPnP pose is a strong
    hypothesis; scoring those (≤ α of them, ~0.1 ms each) is exhaustive, deterministic and faster.
    ``config.hypotheses`` picks "cells", the paper's "ransac", or "both".
    """
    flag = _PNP_FLAGS[config.pnp_method]
    candidates = []
    if config.hypotheses in ("ransac", "both"):
        try:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                object_points,
                image_points,
                K,
                None,
                flags=flag,
                reprojectionError=config.ransac_threshold_px,
                iterationsCount=config.ransac_iterations,
                confidence=config.ransac_confidence,
            )
            if ok and inl is not None:
                candidates.append((rvec, tvec))
        except cv2.error:
            pass
    if config.hypotheses in ("cells", "both"):
        for c in range(len(object_points) // NUM_KEYPOINTS):
            sl = slice(NUM_KEYPOINTS * c, NUM_KEYPOINTS * (c + 1))
            ok, rvec, tvec = cv2.solvePnP(object_points[sl], image_points[sl], K, None, flags=flag)
            if ok and tvec[2, 0] > 0:
                candidates.append((rvec, tvec))
    if not candidates:
        return None
    # all hypotheses scored in one pass: (H, n) squared reprojection errors
    Rs = np.stack([cv2.Rodrigues(rvec)[0] for rvec, _ in candidates])
    ts = np.stack([tvec.reshape(3) for _, tvec in candidates])
    X = np.einsum("hij,nj->hni", Rs, object_points) + ts[:, None, :]
    X[..., 2] = np.where(X[..., 2] > 1e-9, X[..., 2], np.nan)  # behind the camera: no projection
    uv = project_camera_points(X, K)
    err2 = (uv[..., 0] - image_points[:, 0]) ** 2 + (uv[..., 1] - image_points[:, 1]) ** 2
    counts = np.sum(err2 < config.ransac_threshold_px**2, axis=1)  # NaN (behind the camera) counts as out
    h = int(np.argmax(counts))  # first of the best, as the loop it replaces
    best = candidates[h]
    best_inl = np.flatnonzero(err2[h] < config.ransac_threshold_px**2)
    if len(best_inl) >= 6:
        ok, rvec, tvec = cv2.solvePnP(object_points[best_inl], image_points[best_inl], K, None, flags=flag)
        if ok and tvec[2, 0] > 0:
            inl = _inliers(object_points, image_points, K, rvec, tvec, config.ransac_threshold_px)
            if len(inl) >= len(best_inl):
                return rvec, tvec, inl
    return best[0], best[1], best_inl


def to_sensor(
    estimate: PoseEstimate, M: np.ndarray, K_int: np.ndarray, K_sensor: np.ndarray, keypoints: np.ndarray
) -> PoseEstimate:
    """Map a pose found in the internal camera back to the sensor camera.

    When ``M`` is the internal warp ``(K_int·K⁻¹)[:2]`` every pixel keeps its viewing ray, so the pose
    is the same in both cameras and only the pixel-unit RMS is rescaled. For any other affine (a crop
    or rotation added by the caller) the internal-image projections of the keypoints are mapped back
    through ``M⁻¹`` and the pose is re-fitted in the sensor camera (iterative PnP from the estimate).
    """
    if not estimate.ok:
        return estimate
    M = np.asarray(M, dtype=np.float64)
    K_sensor = np.asarray(K_sensor, dtype=np.float64)
    if np.allclose(M, internal_warp(K_sensor, K_int), rtol=1e-9, atol=1e-9):
        scale = np.sqrt(abs(np.linalg.det(M[:, :2])))
        return replace(estimate, reprojection_rms_px=estimate.reprojection_rms_px / scale)
    keypoints = np.asarray(keypoints, dtype=np.float64)
    internal_px = project(keypoints, estimate.R, estimate.t, K_int)
    sensor_px = warp_points(internal_px, invert_affine(M))
    rvec0 = cv2.Rodrigues(estimate.R)[0]
    ok, rvec, tvec = cv2.solvePnP(
        keypoints,
        sensor_px,
        K_sensor,
        None,
        rvec0,
        estimate.t.reshape(3, 1).copy(),
        useExtrinsicGuess=True,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok:
        return replace(estimate, status="pnp_failed")
    R, t = rodrigues_to_matrix(rvec), tvec.ravel()
    return replace(estimate, R=R, t=t)
