"""Pose-error metrics and accuracy tables (BOP-toolkit style: small pure functions over numpy).

Conventions: R maps model to camera (X_cam = R X_model + t), translations and points in mm,
quaternions (w, x, y, z). Accuracies are percentages (0..100), as the published tables are.
A missing prediction (None, or NaN error) is a failure at every threshold.

Names follow the literature: `add` is ADD (Hinterstoisser 2012), `adi` is ADI / ADD-S (the
nearest-neighbour variant for symmetric objects). The WDR paper and its code report "ADI-0.1d"
but compute ADD; `wdr_accuracy` reproduces that protocol under its own name.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from flightpose.core.camera import project

ADD_THRESHOLDS_D = (0.05, 0.1, 0.2, 0.5)
"""ADD thresholds as fractions of the object diameter (docs/method.md, "Evaluation")."""
REP_THRESHOLDS_PX = (2, 5, 10, 20)
"""Reprojection thresholds in pixels of the evaluated camera."""
DEPTH_BIN_NAMES = ("near", "medium", "far")
FIXED_DEPTH_EDGES_D = (1.0, 4.0, 7.0, 10.0)
"""The paper's description of the bins, in object diameters: 1-4, 4-7, 7-10 d."""
SPEED_PLUS_ROT_THRESHOLD_DEG = 0.169
SPEED_PLUS_TRANS_THRESHOLD = 2.173e-3
"""SPEED+ (Park et al. 2023) zeroes errors below the calibration accuracy of its ground truth."""

_ADI_CHUNK_BYTES = 64 * 1024 * 1024


def _transform(R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return np.asarray(pts, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(1, 3)


def add(R_est, t_est, R_gt, t_gt, pts) -> float:
    """Average Distance of model points (ADD).

    e_ADD = mean_{x in M} || (R̂ x + t̂) - (R x + t) ||_2

    `pts` (N, 3) model points (mm); the result is in the units of `pts` and `t`.
    """
    return float(np.linalg.norm(_transform(R_est, t_est, pts) - _transform(R_gt, t_gt, pts), axis=1).mean())


def adi(R_est, t_est, R_gt, t_gt, pts) -> float:
    """Average Distance of model points for objects with Indistinguishable views (ADI, ADD-S).

    e_ADI = mean_{x1 in M} min_{x2 in M} || (R x1 + t) - (R̂ x2 + t̂) ||_2

    Every ground-truth point is matched to its nearest estimated point. The distance matrix is
    computed in chunks of ground-truth points (at most ~64 MiB at a time), so 10k-point meshes fit.
    Always e_ADI <= e_ADD (the nearest neighbour is never farther than the corresponding point).
    """
    est = _transform(R_est, t_est, pts)
    gt = _transform(R_gt, t_gt, pts)
    est_sq = (est * est).sum(axis=1)
    rows = max(1, _ADI_CHUNK_BYTES // (8 * max(1, len(est))))
    total = 0.0
    for start in range(0, len(gt), rows):
        g = gt[start : start + rows]
        # ||g - e||^2 = |g|^2 - 2 g.e + |e|^2, clipped at 0 against rounding.
        d2 = (g * g).sum(axis=1)[:, None] - 2.0 * (g @ est.T) + est_sq[None, :]
        nearest = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
        # Rounding in the expansion can exceed the exact corresponding distance by ~1e-12 relative;
        # the corresponding point is a candidate, so cap by it to keep ADI <= ADD exactly.
        own = np.linalg.norm(g - est[start : start + rows], axis=1)
        total += float(np.minimum(nearest, own).sum())
    return total / len(gt)


def rep(R_est, t_est, R_gt, t_gt, pts, K) -> float:
    """Mean reprojection distance (2D projection error, BOP `proj`), in pixels.

    e_REP = mean_{x in M} || π(K, R̂ x + t̂) - π(K, R x + t) ||_2,  π(K, X) = (K X)_{xy} / (K X)_z
    """
    p_est = project(pts, R_est, t_est, K)
    p_gt = project(pts, R_gt, t_gt, K)
    return float(np.linalg.norm(p_est - p_gt, axis=1).mean())


def rotation_error_deg(R_est, R_gt) -> float:
    """Rotation error (BOP `re`) in degrees: e_RE = arccos((tr(R̂ Rᵀ) - 1) / 2)."""
    c = (np.trace(np.asarray(R_est, np.float64) @ np.asarray(R_gt, np.float64).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def translation_error(t_est, t_gt) -> float:
    """Translation error (BOP `te`): e_TE = || t̂ - t ||_2, in the units of t."""
    return float(np.linalg.norm(np.asarray(t_est, np.float64).ravel() - np.asarray(t_gt, np.float64).ravel()))


def speed_errors(
    q_est, t_est, q_gt, t_gt, rot_threshold_deg: float = 0.0, trans_threshold: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose SPEED errors (e_q in radians, e_t relative), for one pose or a batch (N, 4)/(N, 3).

    e_q = 2 arccos |<q̂, q>|   (q̂, q normalised, (w, x, y, z); the sign of a quaternion is free)
    e_t = || t̂ - t ||_2 / || t ||_2
    SPEED+: e_q = 0 where e_q < rot_threshold_deg (converted to radians), e_t = 0 where
    e_t < trans_threshold. Thresholds 0 give the original SPEED score.
    """
    q_est = np.atleast_2d(np.asarray(q_est, np.float64))
    q_gt = np.atleast_2d(np.asarray(q_gt, np.float64))
    t_est = np.atleast_2d(np.asarray(t_est, np.float64))
    t_gt = np.atleast_2d(np.asarray(t_gt, np.float64))
    q_est = q_est / np.linalg.norm(q_est, axis=1, keepdims=True)
    q_gt = q_gt / np.linalg.norm(q_gt, axis=1, keepdims=True)
    dot = np.clip(np.abs((q_est * q_gt).sum(axis=1)), 0.0, 1.0)
    e_q = 2.0 * np.arccos(dot)
    e_t = np.linalg.norm(t_est - t_gt, axis=1) / np.linalg.norm(t_gt, axis=1)
    e_q = np.where(e_q < np.radians(rot_threshold_deg), 0.0, e_q)
    e_t = np.where(e_t < trans_threshold, 0.0, e_t)
    return e_q, e_t


def speed_score(
    q_est, t_est, q_gt, t_gt, rot_threshold_deg: float = 0.0, trans_threshold: float = 0.0
) -> float:
    """SPEED score (ESA / Stanford pose challenges): mean over poses of e_q + e_t.

    e_q = 2 arccos |<q̂, q>| (radians), e_t = || t̂ - t || / || t ||; see `speed_errors`.
    SPEED+ zeroes e_q below `rot_threshold_deg` and e_t below `trans_threshold`
    (SPEED_PLUS_ROT_THRESHOLD_DEG, SPEED_PLUS_TRANS_THRESHOLD); lower is better.
    """
    e_q, e_t = speed_errors(q_est, t_est, q_gt, t_gt, rot_threshold_deg, trans_threshold)
    return float((e_q + e_t).mean())


def sample_vertices(vertices, n: int = 1000, seed: int = 0) -> np.ndarray:
    """`n` mesh vertices drawn uniformly at random WITH replacement, from a fixed seed (WDR protocol)."""
    vertices = np.asarray(vertices, np.float64)
    if len(vertices) == 0:
        raise ValueError("sample_vertices: the mesh has no vertices")
    idx = np.random.default_rng(seed).integers(0, len(vertices), size=n)
    return vertices[idx]


def depth_bins_equal_thirds(depths) -> tuple[np.ndarray, np.ndarray]:
    """Near / medium / far as three equal-width bins over [min, max] of the given ground-truth depths.

    The published WDR protocol: edges = min + (max - min) * (0, 1/3, 2/3, 1), a depth d goes to
    bin floor((d - min) / width), the maximum to the last bin. Returns (labels (N,) int in {0,1,2},
    edges (4,)). Depth is the camera-frame z of the ground-truth translation.
    """
    depths = np.asarray(depths, np.float64).ravel()
    if depths.size == 0:
        return np.zeros(0, np.int64), np.full(4, np.nan)
    lo, hi = float(depths.min()), float(depths.max())
    edges = np.linspace(lo, hi, 4)
    width = (hi - lo) / 3.0
    if width <= 0:
        return np.zeros(depths.size, np.int64), edges
    labels = np.clip(np.floor((depths - lo) / width).astype(np.int64), 0, 2)
    return labels, edges


def depth_bins_fixed(
    depths, diameter: float, edges_d: Sequence[float] = FIXED_DEPTH_EDGES_D
) -> tuple[np.ndarray, np.ndarray]:
    """Near / medium / far with fixed edges in object diameters (default 1-4, 4-7, 7-10 d).

    Bin i holds edges[i] <= d < edges[i+1] (the last bin includes its upper edge). Depths outside
    [edges[0], edges[-1]] get label -1: they count in "all" only. Returns (labels, edges in mm).
    """
    depths = np.asarray(depths, np.float64).ravel()
    edges = np.asarray(edges_d, np.float64) * float(diameter)
    if len(edges) != 4:
        raise ValueError(f"depth_bins_fixed: expected 4 edges, found {len(edges)}")
    labels = np.searchsorted(edges, depths, side="right") - 1
    labels = np.where(depths == edges[-1], 2, labels)
    labels = np.where((labels < 0) | (labels > 2), -1, labels)
    return labels.astype(np.int64), edges


def binned_accuracy(
    errors, labels, thresholds: Sequence[float], key_format: str
) -> dict[str, dict[str, float | None]]:
    """Percentage of errors strictly below each threshold, per depth bin and over all poses.

    `errors` (N,) with NaN (or inf) for a missing prediction, which fails every threshold.
    `labels` (N,) bin index 0/1/2 (-1: outside every bin). Key per threshold: key_format.format(th)
    -> {"near", "medium", "far", "all"}; an empty bin is None.
    """
    errors = np.asarray(errors, np.float64).ravel()
    labels = np.asarray(labels).ravel()
    if errors.shape != labels.shape:
        raise ValueError(f"binned_accuracy: {errors.shape[0]} errors but {labels.shape[0]} bin labels")
    ok_errors = np.where(np.isfinite(errors), errors, np.inf)
    table: dict[str, dict[str, float | None]] = {}
    selections = [(name, labels == i) for i, name in enumerate(DEPTH_BIN_NAMES)]
    selections.append(("all", np.ones(errors.shape, bool)))
    for th in thresholds:
        row: dict[str, float | None] = {}
        for name, sel in selections:
            n = int(sel.sum())
            row[name] = None if n == 0 else 100.0 * float((ok_errors[sel] < th).sum()) / n
        table[key_format.format(th)] = row
    return table


def accuracy_table(
    add_d,
    rep_px,
    labels,
    add_thresholds_d: Sequence[float] = ADD_THRESHOLDS_D,
    rep_thresholds_px: Sequence[float] = REP_THRESHOLDS_PX,
) -> dict[str, dict[str, float | None]]:
    """The docs/method.md table: ADD at 0.05/0.1/0.2/0.5 d and REP at 2/5/10/20 px, per near/medium/far/all.

    `add_d` (N,) ADD divided by the diameter, `rep_px` (N,) REP in pixels, NaN where the prediction
    is missing (a failure). Keys "add_0.05d" ... "add_0.5d", "rep_2px" ... "rep_20px".
    """
    table = binned_accuracy(add_d, labels, add_thresholds_d, "add_{:g}d")
    table.update(binned_accuracy(rep_px, labels, rep_thresholds_px, "rep_{:g}px"))
    return table


def wdr_accuracy(
    R_est: Sequence[np.ndarray | None],
    t_est: Sequence[np.ndarray | None],
    R_gt: Sequence[np.ndarray],
    t_gt: Sequence[np.ndarray],
    vertices,
    diameter: float,
    n_points: int = 1000,
    seed: int = 0,
    thresholds_d: Sequence[float] = ADD_THRESHOLDS_D,
) -> dict[str, dict[str, float | None]]:
    """The WDR / SwissCube accuracy protocol, the one behind every published SwissCube number.

    The paper and its code call this "ADI-0.1d", but it is ADD (corresponding points, no
    nearest-neighbour matching): e = mean || (R̂ x + t̂) - (R x + t) || over `n_points` mesh
    vertices drawn at random WITH replacement (seed fixed), divided by the diameter (178.46 mm for
    SwissCube); accuracy = % of poses with e < threshold, for thresholds 0.05/0.1/0.2/0.5 d; near /
    medium / far are equal thirds of the ground-truth depth range (t_z) of the evaluated set
    (`depth_bins_equal_thirds`); a missing prediction (R̂ or t̂ None) is a failure.
    Returns {"add_0.1d": {"near", "medium", "far", "all"}, ...} in percent. For the true ADI use `adi`.
    """
    if not (len(R_est) == len(t_est) == len(R_gt) == len(t_gt)):
        raise ValueError("wdr_accuracy: R_est, t_est, R_gt, t_gt must have one entry per pose")
    pts = sample_vertices(vertices, n_points, seed)
    errors = np.array(
        [
            np.nan if (Re is None or te is None) else add(Re, te, Rg, tg, pts) / diameter
            for Re, te, Rg, tg in zip(R_est, t_est, R_gt, t_gt, strict=True)
        ],
        np.float64,
    )
    labels, _ = depth_bins_equal_thirds([np.asarray(t, np.float64).ravel()[2] for t in t_gt])
    return binned_accuracy(errors, labels, thresholds_d, "add_{:g}d")
