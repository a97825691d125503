"""The fovea pass's settings and geometry: ``FoveaConfig`` (what it leaves open, the artifact decides), the
quarter turns of the final pass's views, where the wide pass's most confident cell places the fovea when the
wide levels gave no pose, and the bearing test of whether the fovea found the target the wide pass saw. Pure
functions over numpy arrays; the pass itself runs in ``flightpose.estimate.pipeline.Estimator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightpose.estimate.fusion import LevelPrediction, PoseEstimate

#: the quarter-turn view counts of the fovea pass (FoveaConfig.rotations)
ROTATION_VIEWS = (1, 2, 4)


@dataclass(frozen=True)
class FoveaConfig:
    """The fovea pass. ``fill`` defaults to what the artifact was trained for."""

    fill: float | None = None
    # The passes disagree when the fovea pass finds the target more than this many wide-input pixels
    # away from where the wide pass saw it (the bearing of its origin). Only the bearing is compared:
    # the wide pass resolves where a small target is long before its distance or attitude (measured:
    # its position errors of 0.5–3 px at 128², its distance 10–30× off while its corners collapse), so a
    # distance or attitude the fovea pass corrects is no disagreement; a fovea pose elsewhere is.
    max_bearing_px: float = 6.0
    # ... or, for a near target, more than this many of its apparent diameters (seen from the fovea
    # pose's distance): the wide pass's centre errs in proportion to the target's size on the image
    # (measured on validation, models/cube.md: correct fovea poses up to 0.56 apparent diameters
    # from the wide bearing at 1 d, i.e. 38 px, while every wrong pose was within 0.4 of it). The
    # gate asks "the same object?", so a fovea pose inside the wide target's silhouette passes.
    max_bearing_diameters: float = 0.75
    # a frame whose remaining budget is below this many times the fovea pass's running mean cost
    # skips it (the wide pose is answered, marked)
    deadline_margin: float = 1.2
    # fovea passes per frame: a second one re-centres and re-zooms on the first one's pose (for a
    # wide pass whose depth is too far off for the zoom the network was trained on), at one more
    # session's cost
    iterations: int | None = None  # None: what the artifact says (flightpose.fovea.iterations)
    # Quarter-turn views of the final fovea pass: its image is also run turned by 180° (2) or by each
    # quarter turn (4) — exact pixel permutations, inside the ±180° in-plane rotations the network was
    # trained on — and every view's cells are mapped back and fused in ONE PnP (α per view). The
    # views' corner errors are partly independent, so the fused pose is steadier than any one view's.
    rotations: int | None = None  # None: what the artifact says (flightpose.fovea.rotations)
    # The wide pass finds the target's direction well before it resolves its scale: a small target's
    # predicted corners collapse towards their centre and PnP puts it 10–30× too far (measured on the
    # 128² wide pass, models/cube.md). The distance that places the first fovea is therefore clamped to
    # the operating range, in target diameters; the later passes re-zoom on the fovea's own pose.
    min_distance_d: float = 1.0
    max_distance_d: float = 10.0
    # When the wide pass's levels give no pose although a cell is confident (too_few_inliers /
    # pnp_failed: measured on validation, mostly targets nearer than 1.7 d, many truncated by the frame
    # edge, whose confident cells' corners disagree), the fovea is placed by the most confident cell
    # (best_cell_position: its corners' bearing and spread), and the fovea pose must agree with that bearing.
    cell_fallback: bool = True
    # ... only for a cell at least this confident: on validation the frames it recovered had objectness
    # 0.98–0.99, while on target-free frames (Earth limb and disc) a fallback at 0.41 and 0.54 produced the
    # only false poses the no-target rule let through (2 of 1,000 target-free frames in a ship run)
    cell_fallback_min_score: float = 0.85
    # When no cell of the wide pass reaches the objectness threshold at all (fusion's "no_target"), a
    # far target may still be there: at 9–10 d it spans ~8 px of the 128² wide input, and its cells
    # score 0.2–0.4 (measured on validation: 27 of 269 frames beyond 7 d, their best cell's bearing
    # within 0.1–1.5° of the target's). The fovea is then placed by the most confident cell at least
    # this confident (at the range the cell's spread gives, clamped to the operating range); the fovea
    # pose must agree with its bearing, pass the no-target rule, and the refinement must converge on it
    # (on target-free validation frames, Sun glare, the search's only poses the rule let through had
    # fovea scores of 0.94–0.95 and targets too small to refine). None: off.
    faint_cell_min_score: float | None = 0.15
    # Nearer than this many diameters the fill shrinks for perspective (flightpose.core.camera.perspective_fill:
    # a near box's nearest corners keep the size they have there), as the network's training views did:
    # None follows the artifact (flightpose.fovea.perspective_depth_d; 4.0 for artifacts written before
    # the key), 0 a constant fill. Measured on validation (trackval, shipped weights, 1–2.5 d): ADD-0.1d
    # 30 % at a constant 0.5, 39 % with the rule at 4 d (detected 81 → 96 %), 64.0 → 66.4 % at 2.5–4.5 d.
    perspective_depth_d: float | None = None

    def __post_init__(self):
        if self.iterations is not None and self.iterations < 1:
            raise ValueError(f"iterations: expected at least 1 fovea pass, found {self.iterations}")
        if self.rotations is not None and self.rotations not in ROTATION_VIEWS:
            raise ValueError(f"rotations: expected one of {sorted(ROTATION_VIEWS)}, found {self.rotations}")
        if self.faint_cell_min_score is not None and not 0.0 < self.faint_cell_min_score < 1.0:
            raise ValueError(
                f"faint_cell_min_score: expected (0, 1) or None, found {self.faint_cell_min_score}"
            )
        if not 0.0 <= self.cell_fallback_min_score < 1.0:
            raise ValueError(
                f"cell_fallback_min_score: expected [0, 1), found {self.cell_fallback_min_score}"
            )
        d = self.perspective_depth_d
        if d is not None and not (d == 0.0 or d > 0.5):
            raise ValueError(
                f"perspective_depth_d: expected a distance above 0.5 diameters, 0 (constant fill) or None "
                f"(the artifact's), found {d}"
            )
        if not 0.0 < self.min_distance_d <= self.max_distance_d:
            raise ValueError(
                f"min_distance_d, max_distance_d: expected 0 < min <= max, found "
                f"{self.min_distance_d}, {self.max_distance_d}"
            )


def unrotate_quarter_turns(points: np.ndarray, k: int, size_wh: tuple[int, int]) -> np.ndarray:
    """Pixel-edge points (..., 2) of an image turned by ``np.rot90(image, k)`` (k quarter turns
    counter-clockwise), in the unturned image of ``size_wh``. One turn takes the unturned (x, y) to
    (y, w − x); so back: x = w − y', y = x'."""
    w, h = size_wh
    p = np.array(points, dtype=np.float64, copy=True)
    for i in range(k % 4):
        # undo the last remaining turn: it turned an image of width w (an even number of turns in) or h
        width = w if (k - i) % 2 == 1 else h
        x, y = p[..., 0].copy(), p[..., 1].copy()
        p[..., 0], p[..., 1] = width - y, x
    return p


def best_cell_position(
    preds: list[LevelPrediction], keypoints: np.ndarray, K_int: np.ndarray, threshold: float
) -> np.ndarray | None:
    """Where the most confident cell of a pass puts the target, in the pass's camera, or None when no
    cell is above ``threshold`` (or its corners are not numbers). The wide pass's fallback placement
    of the fovea when its levels give no pose: the bearing of the cell's corner centroid and the
    distance at which the keypoints' RMS spread about their centroid (s, mm) would project to the
    corners' (s_px) — seen from a random direction a point set's projected RMS spread is √(2/3) of
    its 3D one, so Z = f·√(2/3)·s / s_px. Not a pose: a cell's corners need not make one rigid box
    (that is why fusion found none), but their centre and size place a view that the fovea re-zooms."""
    best, corners = threshold, None
    for p in preds:
        if len(p.scores):
            j = int(np.argmax(p.scores))
            if float(p.scores[j]) > best:
                best, corners = float(p.scores[j]), np.asarray(p.corners[j], np.float64).reshape(-1, 2)
    if corners is None or not np.all(np.isfinite(corners)):
        return None
    kp = np.asarray(keypoints, np.float64)
    s_mm = float(np.sqrt(np.mean(np.sum((kp - kp.mean(0)) ** 2, axis=1))))
    centre = corners.mean(0)
    s_px = float(np.sqrt(np.mean(np.sum((corners - centre) ** 2, axis=1))))
    if s_px <= 0.0:
        return None
    K = np.asarray(K_int, np.float64)
    z = float(K[0, 0]) * np.sqrt(2.0 / 3.0) * s_mm / s_px
    ray = np.linalg.solve(K, np.array([centre[0], centre[1], 1.0]))
    return ray * z


def bearing_offset_px(a: PoseEstimate | np.ndarray, b: PoseEstimate | np.ndarray, K_int: np.ndarray) -> float:
    """How far apart two estimates (poses, or positions) put the target's origin, as seen by the wide
    pass: the distance between its projections in the internal camera, in pixels (both in the sensor
    frame, whose rays the internal camera keeps)."""
    ta = np.asarray(a.t if isinstance(a, PoseEstimate) else a, np.float64)
    tb = np.asarray(b.t if isinstance(b, PoseEstimate) else b, np.float64)
    if not (in_front(ta) and in_front(tb)):
        return float("nan")
    f = float(K_int[0, 0])
    return float(np.hypot(*(f * (ta[:2] / ta[2] - tb[:2] / tb[2]))))


def in_front(t_mm) -> bool:
    """Whether a position is a finite point in front of the sensor camera (where a fovea can look)."""
    t = np.asarray(t_mm, np.float64).reshape(-1)
    return t.size == 3 and bool(np.all(np.isfinite(t))) and t[2] > 0.0
