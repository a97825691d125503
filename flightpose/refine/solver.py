"""The robust estimator of the refinement: robust Gauss-Newton over SE(3), the maximum a posteriori of
the start's Gaussian prior and the silhouette's edges (``flightpose.refine.features``), one pyramid level
at a time.

- **Update**: residual ``d_i`` (the found edge's offset along ``n_i``, less the edge bias), Jacobian
  ``J_i = n_iᵀ · ∂π/∂X · [−[X − t]× | I]`` for the perturbation ``R ← exp([δθ]×) R``, ``t ← t + δt``
  (the convention of ``flightpose.estimate.fusion``'s covariance), Tukey IRLS weights on ``d/σ`` with
  ``σ = 1.4826·MAD``, and a Levenberg-Marquardt step ``(JᵀWJ + μ·diag(JᵀWJ)) δ = JᵀW d``. Each level
  iterates until the pose moves less than ``stop_px``; the silhouette is re-sampled once the pose has
  moved ``resample_px``.
- **Score**: the fraction of the sampled silhouette found within ``inlier_px`` of its predicted place
  (full-resolution pixels) with an edge above the noise. A low score means "not converged" (a wrong
  basin, an unseen edge); what the caller then tries is ``flightpose.refine.starts``.
- **Covariance** — the refined pose *fuses* the network's measurement with the edges', it does not
  replace it: the estimate is the maximum a posteriori of the start's Gaussian (the network's pose and
  calibrated covariance, its rotation block at a tenth of its information: the network's rotation errors
  are heavy-tailed and go with its range error, and at full weight the prior held the network's turn of
  the box while the range traded against it; ``RefineConfig.prior_rotation_scale``) and the edges, so its
  covariance is the posterior's, ``Σ = (JᵀWJ / (c·σ²) + Σ₀⁻¹)⁻¹`` (``σ²`` the weighted residual variance,
  ``c`` the correlation of neighbouring samples, which share blur and noise; ``Σ₀`` the start's
  covariance). The artifact's refinement spec scales its rotation and translation blocks to what
  validation measured (``RefineSpec.covariance_scales``, fitted by ``python -m export.refine_spec
  --calibrate``): ``covariance_factor``, ``D Dᵀ`` with ``D = diag(√a ×3, √b ×3)``.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from flightpose.core.geometry import matrix_to_rodrigues, rodrigues_to_matrix, rotation_angle_deg
from flightpose.refine.config import RefineConfig, RefineResult
from flightpose.refine.edge_search import median
from flightpose.refine.features import SilhouetteFeatures, project_samples
from flightpose.refine.roi_pyramid import Level

__all__ = [
    "exp_so3",
    "final_result",
    "fit_level",
    "floor_covariance",
    "jacobian",
    "posterior",
    "prior_information",
    "weights",
]


def exp_so3(w: np.ndarray) -> np.ndarray:
    """The rotation ``exp([w]×)`` of the update ``R ← exp([δθ]×) R`` (``w`` radians)."""
    return rodrigues_to_matrix(np.asarray(w, np.float64))


def jacobian(X: np.ndarray, t: np.ndarray, n: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 6): the derivative of each point's image position along its normal, ``n·∂π(X)/∂ξ``, for
    ``R ← exp([δθ]×) R``, ``t ← t + δt`` (so ``∂X/∂δθ = −[X − t]×``, ``∂X/∂δt = I``)."""
    fx, fy = K[0, 0], K[1, 1]
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    J = np.empty((len(X), 6))
    # n·∂π/∂X  (N, 3), the last three columns
    a0, a1, a2 = J[:, 3], J[:, 4], J[:, 5]
    a0[:], a1[:], a2[:] = n[:, 0] * fx / z, n[:, 1] * fy / z, -(n[:, 0] * fx * x + n[:, 1] * fy * y) / z**2
    # a·(−[P]× δθ) = a·(δθ × P) = δθ·(P × a), the first three
    P = X - t
    p0, p1, p2 = P[:, 0], P[:, 1], P[:, 2]
    J[:, 0], J[:, 1], J[:, 2] = p1 * a2 - p2 * a1, p2 * a0 - p0 * a2, p0 * a1 - p1 * a0
    return J


def weights(d: np.ndarray, found: np.ndarray, c: RefineConfig) -> tuple[np.ndarray, float]:
    """Tukey IRLS weights on ``d/σ``, ``σ = 1.4826·MAD`` of the found residuals (at least
    ``min_sigma_px``), and σ; zero weights and NaN when fewer than 6 points are found."""
    if found.sum() < 6:
        return np.zeros_like(d), float("nan")
    df = d[found]
    sigma = max(1.4826 * median(np.abs(df - median(df))), c.min_sigma_px)
    u = d / (c.tukey_c * sigma)
    w = np.where(found & (np.abs(u) < 1.0), (1.0 - u**2) ** 2, 0.0)
    return w, sigma


def prior_information(
    t0: np.ndarray, covariance: np.ndarray | None, c: RefineConfig, rotation_scale: float = 1.0
) -> np.ndarray:
    """The 6×6 information matrix of the start (the inverse of its covariance; a default one where
    it has none), its rotation block scaled by ``rotation_scale`` (``RefineConfig.prior_rotation_scale``
    for a network start)."""
    info = _start_information(t0, covariance, c)
    if rotation_scale != 1.0:
        d = np.array([math.sqrt(rotation_scale)] * 3 + [1.0] * 3)
        info = info * np.outer(d, d)
    return info


def _start_information(t0: np.ndarray, covariance: np.ndarray | None, c: RefineConfig) -> np.ndarray:
    """The inverse of the start's covariance, or ``default_prior_deg`` and ``default_prior_range`` where
    it has no finite positive-definite one."""
    if covariance is not None:
        cov = np.asarray(covariance, np.float64)
        if np.all(np.isfinite(cov)):
            try:
                ev, V = np.linalg.eigh(0.5 * (cov + cov.T))
                if ev[0] > 0:
                    return (V / ev) @ V.T
            except np.linalg.LinAlgError:
                pass
    s_rot = math.radians(c.default_prior_deg)
    s_t = c.default_prior_range * float(np.linalg.norm(t0))
    return np.diag([s_rot**-2] * 3 + [s_t**-2] * 3)


def fit_level(
    features: SilhouetteFeatures,
    L: Level,
    R,
    t,
    R0,
    tp,
    info,
    cache: dict,
    deadline=None,
    profile=True,
    coarseness: int = 0,
    stop=None,
):
    """The iterations at one pyramid level from pose (R, t): robust Gauss-Newton (Levenberg-Marquardt
    damped; the MAP with the start's prior about (R0, ``tp``) when ``info``), the silhouette
    re-sampled once the pose has moved ``resample_px``, until a step moves no point ``stop_px``.
    Returns the pose, the iterations taken and whether ``deadline`` (or ``stop()``: a fit nobody waits
    for any longer) stopped them; ``cache`` keeps the
    level's shading judgement and its region model; ``profile`` False: the bare peak (a coarse level);
    ``coarseness``: the levels between this one and the finest (the region term's temperature)."""
    c = features.config
    its, late = 0, False
    samples, moved, bias = None, 0.0, None
    for _ in range(c.iterations):
        if (deadline is not None and time.perf_counter() > deadline) or (stop is not None and stop()):
            late = True
            break
        if samples is None or moved > c.resample_px:  # visibility re-drawn when the pose moved
            samples = features.samples(R, t, L.K, L.image.shape[:2], c.step_px, L.image, cache)
            moved, bias = 0.0, None  # the profile model fitted once per sampling
        X, p, n = project_samples(samples, R, t, L.K)
        eid = samples[-1]
        if len(p) < c.min_points:
            break
        band = features.band_px(samples, R, t, L.K, n) if bias is None and profile else None
        if "region" not in cache:  # the level's appearance, from the pose it starts at
            cache["region"] = features.region_model(L, R, t)
        region = features.region_weights(cache["region"], L, p, n, coarseness)
        d, found, _, bias = features.search(L.image, p, n, eid, band, bias, region)
        d = d - features.bias_px(L.K, t)
        w, sigma = weights(d, found, c)
        J = jacobian(X, t, n, L.K)
        H = J.T @ (J * w[:, None])
        g = J.T @ (w * d)
        if info is not None and np.isfinite(sigma):
            # MAP: edges as σ²·correlation px² each, plus the start's Gaussian prior
            s2 = sigma**2 * c.correlation
            e = np.concatenate([matrix_to_rodrigues(R @ R0.T), t - tp])
            H, g = H / s2 + info, g / s2 - info @ e
        H[np.diag_indices(6)] *= 1.0 + c.damping
        try:
            delta = np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(delta)):
            break
        R = exp_so3(delta[:3]) @ R
        t = t + delta[3:]
        its += 1
        step = float(np.max(np.abs(J @ delta)))
        moved += step
        if step < c.stop_px:
            break
    if samples is not None:  # what the final scoring re-uses while the pose stayed within resample_px
        cache["sampled"] = (samples, bias, moved, profile)
    return R, t, its, late


def final_result(
    features: SilhouetteFeatures, covariance_factor, L: Level, R, t, R0, t0, info, cache, its, levels, failed
) -> RefineResult:
    """The result at pose (R, t) from the start (R0, t0): its score and posterior covariance at the
    finest level ``L``, and whether it converged."""
    c = features.config
    samples, bias, moved, profile = cache.get("sampled", (None, None, math.inf, False))
    if moved > c.resample_px or not profile:  # the last iterations' samples, while still valid
        samples, bias = features.samples(R, t, L.K, L.image.shape[:2], c.step_px, L.image, cache), None
    X, p, n = project_samples(samples, R, t, L.K)
    if len(p) < c.min_points:
        return replace(failed, iterations=its, levels=tuple(levels))
    band = features.band_px(samples, R, t, L.K, n) if bias is None else None
    if "region" not in cache:
        cache["region"] = features.region_model(L, R, t)
    region = features.region_weights(cache["region"], L, p, n)
    d, found, _, _ = features.search(L.image, p, n, samples[-1], band, bias, region)
    d = d - features.bias_px(L.K, t)
    w, sigma = weights(d, found, c)
    inlier = found & (np.abs(d) * L.scale <= c.inlier_px)
    score = float(inlier.mean())
    J = jacobian(X, t, n, L.K)
    H = J.T @ (J * w[:, None])
    cov, information, rms = posterior(H, w, d, info, L.scale, c, covariance_factor, t)
    moved_deg = rotation_angle_deg(R, R0)
    range_change = abs(float(np.linalg.norm(t)) / float(np.linalg.norm(t0)) - 1.0)
    converged = (
        score >= c.min_score
        and len(p) >= c.min_points
        and moved_deg <= c.max_rotation_deg
        and range_change <= c.max_range_change
        and bool(np.all(np.isfinite(cov)))
    )
    return RefineResult(
        R, t, score, len(p), converged, cov, rms, its, levels=tuple(levels), information=information
    )


def posterior(
    H, w, d, info, scale, c: RefineConfig, covariance_factor: np.ndarray, t: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """The refined pose's covariance (calibrated), the edges' own information and the weighted RMS
    residual (full-resolution pixels) from the Gauss-Newton matrix ``H = JᵀWJ`` of the final samples
    (weights ``w``, residuals ``d``) and the prior's information ``info``; (∞, 0, NaN) when the
    samples do not determine the pose. The edges' calibrated information ``Iₑ`` is bounded by the
    floor ``F`` at pose ``t`` (``floor_covariance``): ``(Iₑ⁻¹ + F)⁻¹ = (I + IₑF)⁻¹Iₑ``, no inverse of
    ``Iₑ`` needed (it may be singular)."""
    wsum = float(w.sum())
    cov = np.full((6, 6), np.inf)
    information = np.zeros((6, 6))
    rms = float("nan")
    if wsum > 6:
        s2 = float(np.sum(w * d**2)) / max(wsum - 6.0, 1.0)
        rms = math.sqrt(s2) * scale
        # the edges' information (each sample 1/correlation of an independent one), calibrated
        edges = (H / (s2 * c.correlation)) / covariance_factor
        edges = 0.5 * (edges + edges.T)
        F = floor_covariance(c, t)
        if F is not None:
            edges = np.linalg.solve(np.eye(6) + edges @ F, edges)
            edges = 0.5 * (edges + edges.T)
        # with the prior, the start's (calibrated as the edges are)
        info_post = edges + (info / covariance_factor if info is not None else 0.0)
        try:
            ev, V = np.linalg.eigh(0.5 * (info_post + info_post.T))
            if ev[0] > 1e-12 * ev[-1] > 0:
                cov = (V / ev) @ V.T
                information = edges
        except np.linalg.LinAlgError:
            pass
    return cov, information, rms


def range_floored(covariance: np.ndarray, t: np.ndarray, fraction: float | None) -> np.ndarray:
    """``covariance`` (6×6 over (rad, mm)) with its variance along the line of sight ``t`` (mm) raised to at
    least (``fraction``·|t|)² (a copy; the matrix itself where ``fraction`` is None or already met, to
    rounding: flooring twice is flooring once)."""
    z = float(np.linalg.norm(t))
    if fraction is None or not (z > 0 and np.all(np.isfinite(covariance))):
        return covariance
    u = np.asarray(t, np.float64) / z
    want = (fraction * z) ** 2
    short = want - float(u @ covariance[3:, 3:] @ u)
    if short <= 1e-12 * want:
        return covariance
    out = np.array(covariance, np.float64)
    out[3:, 3:] += short * np.outer(u, u)
    return out


def rotation_floored(covariance: np.ndarray, floor_deg: float | None) -> np.ndarray:
    """``covariance`` (6×6 over (rad, mm)) with its rotation block's variance raised to at least
    ``floor_deg``² on every axis: the block's eigenvalues below it lifted to it, their eigenvectors kept, the
    rest as it was (a copy; the matrix itself where ``floor_deg`` is None or already met: flooring twice is
    flooring once)."""
    if floor_deg is None or not np.all(np.isfinite(covariance)):
        return covariance
    want = math.radians(floor_deg) ** 2
    block = 0.5 * (covariance[:3, :3] + covariance[:3, :3].T)
    lam, V = np.linalg.eigh(block)
    short = np.maximum(want - lam, 0.0)
    if not np.any(short > 1e-9 * want):
        return covariance
    out = np.array(covariance, np.float64)
    out[:3, :3] = block + (V * short) @ V.T
    return out


def floor_covariance(c: RefineConfig, t: np.ndarray | None) -> np.ndarray | None:
    """The floor covariance (6×6 over (rad, mm)) of the edges at pose translation ``t`` (mm):
    ``floor_deg`` on each rotation axis, ``floor_lateral``·|t| across the line of sight and
    ``floor_range``·|t| along it (``RefineConfig``); None where the config sets none."""
    if c.floor_deg is None and c.floor_lateral is None and c.floor_range is None:
        return None
    F = np.zeros((6, 6))
    F[:3, :3] = np.eye(3) * math.radians(c.floor_deg or 0.0) ** 2
    if t is not None:
        z = float(np.linalg.norm(t))
        u = np.asarray(t, np.float64) / z
        along = np.outer(u, u)
        F[3:, 3:] = (c.floor_lateral or 0.0) ** 2 * z * z * (np.eye(3) - along) + (
            c.floor_range or 0.0
        ) ** 2 * z * z * along
    return F
