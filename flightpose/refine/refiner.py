"""Model-based refinement: align the target's known mesh to the full-resolution image.

The network's pose is good to a few degrees and ~1.5 % of range; the mesh and the image together
hold far more. This module moves the pose until the mesh's projected outer silhouette lies on the
image's edges — *moving edges* (RAPiD; Harris 1992; Drummond & Cipolla 2002; Comport et al. 2006,
ViSP's MBT) with robust Gauss-Newton over SE(3), coarse to fine:

1. **Model** (``EdgeModel`` in ``flightpose.refine.edge_model``, built at export from the mesh and carried
   by the artifact as its ``RefineSpec``; both re-exported here): the welded mesh, its edges whose two
   faces meet at an angle (contour candidates), the face normals and, per edge, the connected part it
   belongs to and that part's width (a thin part — a tape antenna — is used only where it is wide
   enough on the image to have two separable edges).
2. **Visibility** (per iteration): an edge is on the *contour generator* when one of its faces
   faces the camera and the other does not; a point sampled on it is on the *outer silhouette* when
   the filled projection of the whole mesh (``cv2.fillPoly``: the union of a closed mesh's triangles
   is its silhouette) is empty just outside it and full just inside. Occluded contour points and
   points where another part sticks out are dropped, so a hidden edge is never sampled.
   *Shading*: the image shows the outline of what is lit, not always the mesh's silhouette. Per flat
   region (a box side: faces joined across non-crease edges) seen at the pose, its mean brightness
   on the level's image (regions drawn far to near, ``cv2.fillConvexPoly``) against the background's
   median: a region whose contrast is under ``unseen_contrast`` of the most contrasted region's is
   *unseen* (an unlit side against black space). Its outer edges are not sampled — no image edge
   lies there, and the fit would otherwise pull them onto the lit side's edge, turning and shrinking
   the box — and its creases with seen regions are sampled instead, as the outline of the lit part.
3. **Search** along each point's outward normal ``n`` on a 1-D profile of the linearised grey image
   (the camera's response curve undone, so the optics blur is a symmetric kernel): the derivative's
   peak of the model edge's voted polarity (``flightpose.refine.edge_search``; a bright Earth behind one edge
   and black space behind the next each get their own sign). Where the artifact knows the band of
   another material framing the faces (``RefineSpec.edge_band_mm``: the rails), the *profile model*
   places the silhouette step itself — two blurred steps, background → band → panel, fitted per point
   — instead of the bare peak, which the band's inner step pulls off the silhouette by a frame's
   lighting; the model is fitted once per sampling of the silhouette and its offsets reused while
   the pose moves less than ``resample_px``.
4. **Update**: residual ``d_i`` (the found edge's offset along ``n_i``), Jacobian
   ``J_i = n_iᵀ · ∂π/∂X · [−[X − t]× | I]`` for the perturbation ``R ← exp([δθ]×) R``, ``t ← t + δt``
   (the convention of ``flightpose.estimate.fusion``'s covariance), Tukey IRLS weights on ``d/σ`` with
   ``σ = 1.4826·MAD``, and a Levenberg-Marquardt step ``(JᵀWJ + μ·diag(JᵀWJ)) δ = JᵀW d``.
5. **Coarse to fine**: the image pyramid (2×2 area averages, exact in pixel-edge coordinates) from
   a level where the target spans ~``coarse_px`` down to the finest level at which it spans at most
   ``fine_px``; each level iterates until the pose moves less than ``stop_px``. A pose filter's
   prediction starts no coarser than the level whose search lines still cover the 3σ contour
   displacement its covariance allows (``prior_extent_px``; at 60 Hz: full resolution only).
6. **Score**: the fraction of the sampled silhouette found within ``inlier_px`` of its predicted
   place (full-resolution pixels) with an edge above the noise. A low score means "not converged"
   (a wrong basin, an unseen edge); the caller then tries hypotheses along range (the network's
   largest error), then the start turned 15° and 30° about each camera axis (a network pose 15–35°
   off lies outside the basin), and keeps the network's pose when none converges. A fit that
   converged with a middling score may still be the wrong one of several self-consistent fits: a box seen nearly
   face-on with unlit sides shows the outline of its lit side, which a fit matches either with the
   dark sides where they are (their creases sampled) or with the box turned a few degrees so other
   sides show, at a longer range (which sides show flips with a few degrees of tilt, less than the
   network's error at far). Such a fit is tried again from *alternative starts* — the start tilted
   about the image axes, nearer in range — and the best-scoring converged fit is kept
   (``RefineConfig.alternative_starts``); its score, not the prior, tells them apart (measured on
   validation: of 98 frames the fit lost from the network's pose but held from the true one, the true
   basin scored higher in 79, the prior favoured it in 15).
7. **Covariance** — the refined pose *fuses* the network's measurement with the edges', it does not
   replace it: the estimate is the maximum a posteriori of the start's Gaussian (the network's pose
   and calibrated covariance, its rotation block at a tenth of its information: the network's rotation
   errors are heavy-tailed and go with its range error, and at full weight the prior held the network's
   turn of the box while the range traded against it; ``RefineConfig.prior_rotation_scale``) and the
   edges, so its covariance is the posterior's,
   ``Σ = (JᵀWJ / (c·σ²) + Σ₀⁻¹)⁻¹`` (``σ²`` the weighted residual variance, ``c`` the correlation of
   neighbouring samples, which share blur and noise; ``Σ₀`` the start's covariance). The artifact's
   refinement spec scales its rotation and translation blocks to what validation measured
   (``RefineSpec.covariance_scales``, fitted by ``python -m export.refine_spec --calibrate``).

Pixel convention: pixel-edge coordinates, pixel k covers [k, k+1) (``flightpose.core.camera``); OpenCV's
samplers take pixel centres at integers, so positions are shifted by ½ where they are sampled.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from flightpose.core.geometry import matrix_to_rodrigues, rodrigues_to_matrix, rotation_angle_deg
from flightpose.refine.edge_model import REFINE_VERSION, EdgeModel, RefineSpec
from flightpose.refine.edge_search import band_widths_px, search_edges
from flightpose.refine.roi_pyramid import Level, roi_pyramid

__all__ = [
    "REFINE_VERSION",
    "EdgeModel",
    "RefineConfig",
    "RefineResult",
    "RefineSpec",
    "Refiner",
]


def _axis_turns(degrees: tuple[float, ...]) -> tuple[tuple[float, float, float], ...]:
    """Turns about the camera's x, y, z axes, (angle, 0, 0), (−angle, 0, 0), (0, angle, 0), … for each angle
    in ``degrees`` in turn (``RefineConfig.rotation_hypotheses``)."""
    return tuple(
        tuple(sign * a if k == axis else 0.0 for k in range(3))
        for a in degrees
        for axis in range(3)
        for sign in (1.0, -1.0)
    )


@dataclass(frozen=True)
class RefineConfig:
    """Refinement settings (defaults measured on validation; see models/cube.md)."""

    search_px: int = 6  # half-length of each search line, pixels of the level
    sample_px: float = 1.0  # spacing of the samples along each search line, pixels of the level
    step_px: float = 2.0  # sample spacing along the contour, pixels of the level (at most max_points)
    max_points: int = 320
    coarse_px: float = 80.0  # the coarsest level shows the target about this wide
    fine_px: float = 400.0  # the finest level used shows it at most this wide (a near target: level 1+)
    iterations: int = 8  # per level
    resample_px: float = 1.0  # the silhouette is re-sampled once the pose has moved this far
    stop_px: float = 0.05  # a step that moves no contour point more than this ends the level
    outer_px: float = 1.5  # visibility test: mask probed this far outside / inside the point
    min_width_px: float = 4.0  # a part narrower than this on the image gives no contour points
    tukey_c: float = 4.685
    min_sigma_px: float = 0.35
    damping: float = 1e-3
    noise_k: float = 3.0  # an edge is found when |g| exceeds this many noise deviations
    # Shading: a flat region (a box side) whose mean brightness differs from the background's by less
    # than this fraction of the most contrasted seen region's is *unseen* (an unlit side against black
    # space): its outer edges give no image edge, so they are not sampled; its creases with seen regions
    # are, as the outline of what the image shows. None: geometry alone.
    # Measured on validation (valwide, 200 frames from the network's poses): from the true pose, the
    # frames beyond 4 d that the fit loses fall from 10 to 2 of 134; from the network's pose 107 → 109
    # of 134 within ADD-0.1d at 5 → 8 iterations, on a second valwide subset 160 → 165 of 193 and on
    # trackval 122 → 124 of 150.
    unseen_contrast: float | None = 0.15
    region_min_px: int = 6  # a region covering fewer pixels of the level is not judged
    crease_min_cos: float = 0.1  # ... and a crease is sampled only where both faces are seen this well
    inlier_px: float = 1.0  # a final point within this many full-resolution pixels is an inlier
    min_score: float = 0.55  # converged: at least this inlier fraction ...
    # a refinement started from a pose filter's prediction holds the target at this score or above
    # (below it, the network runs: the fovea placed by the prediction, then the wide pass). Measured on
    # validation, eval --track: trackval tracked ADD-0.1d 78.2 (the track placing the fovea) → 76.0
    # (0.8), 79.0 (0.9), 79.8 (0.95, with more network passes); valwide 84.3 → 85.5 at 0.9.
    track_min_score: float = 0.9
    # The edge bias is measured on validation for the apparent sizes validation holds; a target smaller
    # than this fraction of the smallest (one table step: 7 %) is not refined. Measured on the demo's
    # 512² camera, whose far and medium targets lie below the table: ADD-0.1d 46.7 (network) → 35.0
    # refined without this rule (medium 50 → 10, far ADD-0.5d 80 → 45).
    min_size_ratio: float = 0.93
    min_points: int = 24  # ... of at least this many silhouette points
    max_rotation_deg: float = 20.0  # ... and the pose moved at most this far from its start
    max_range_change: float = 0.2  # ... (fraction of range)
    # tried in turn when not converged (measured on validation, 550 frames of valwide and trackval:
    # these 4 hold 3 frames more than (0.94, 1.06), at 5 starts instead of 3 in the worst case)
    range_hypotheses: tuple[float, ...] = (0.94, 1.06, 0.88, 1.12)
    # ... then, when none converges either, the start turned about the camera's x, y, z axes through
    # the target (degrees; the prior about the turned start), the first that converges winning: a
    # network pose 15–35° off (a backlit box near face-on, the antenna face seen square-on at 1 d)
    # lies outside the fit's basin. Measured on validation from cached network poses, ADD-0.1d near /
    # medium / far / all: valwide 95.7 / 94.6 / 72.2 / 88.9 → 96.7 / 94.6 / 73.7 / 89.6 (21 of the 31
    # frames no start held now converge), trackval 94.7 / 83.3 / 73.6 / 86.5 → 95.8 / 84.6 / 73.6 / 87.5;
    # the best-scoring of all twelve instead of the first: 89.8 / 87.7 at 1.6× the starts; 10 / 20 / 30°:
    # 89.9; 20 / 40°: 89.4.
    rotation_hypotheses: tuple[tuple[float, float, float], ...] = _axis_turns((15.0, 30.0))
    restarts: bool = True
    # A converged fit scoring under ``alternatives_below`` is tried again from each alternative start
    # (rotation about the camera's x, y, z axes through the target, degrees; range factor) in turn, with
    # the prior still about the first start; an alternative replaces it when it converges with a score
    # ``alternative_margin`` higher, and the search ends once one scores ``alternatives_below`` (module
    # docstring, 6). Only with restarts (not from a track's prediction), and only while the deadline
    # leaves the time the first start took.
    # Measured on validation, ADD-0.1d: valwide single frames 84.4 → 86.7 (made worse 1.9 → 1.3 %),
    # trackval the loop 84.0 → 85.8; tilts of 6° instead of 4°, or no early end, no better.
    alternatives_below: float = 0.95
    alternative_margin: float = 0.03
    alternative_starts: tuple[tuple[float, float, float, float], ...] = (
        (0.0, 0.0, 0.0, 0.96),
        (4.0, 0.0, 0.0, 0.98),
        (-4.0, 0.0, 0.0, 0.98),
        (0.0, 4.0, 0.0, 0.98),
        (0.0, -4.0, 0.0, 0.98),
    )
    # The start's covariance as a Gaussian prior (maximum a posteriori): a box's silhouette leaves some
    # rotations nearly free (measured on validation: silhouette-only fits 8–18° off with good scores
    # where the network was 2–4° off), and the prior holds those while the edges fix range and bearing.
    # Neighbouring samples share blur and noise: each counts as 1/correlation of an independent one.
    prior: bool = True
    correlation: float = 4.0
    # ... its rotation block's information scaled by this (σ × 1/√scale) where a network pose starts the
    # fit: the network's covariance is calibrated for the filter (its NEES consistent on average), but
    # its rotation errors are heavy-tailed and follow its range error, and at that weight the prior held
    # the fit where the network turned the box, the range then trading against the rotation (far: the
    # refined range within a point of the network's, however wrong). Measured on validation, single
    # frames, ADD-0.1d near / medium / far / all: valwide 94.4 / 92.5 / 69.3 / 86.8 (scale 1) →
    # 95.7 / 94.6 / 72.2 / 88.9 (0.1; made worse 12 → 3 of 1,000); 0.05: 87.9, 0.18: 88.9, 0.25: 87.8;
    # trackval 84.0 → 86.5 (far 65.5 → 73.6). The translation block as it is (× 0.5: 88.9, × 2: 87.0).
    prior_rotation_scale: float = 0.1
    # ... and where a pose filter's prediction starts it (its covariance is the filter's own). Measured on
    # validation, eval --track: valwide 85.6 (before) → 91.0 at 1 (the network's starts at 0.1), 87.8 at 0.1;
    # trackval, whose far bin is one sequence: 84.8 and 87.8; stream60val 99.1 and 99.9.
    track_prior_rotation_scale: float = 1.0
    # the prior when the start has no finite covariance: rotation (deg) and translation (fraction of range)
    default_prior_deg: float = 4.0
    default_prior_range: float = 0.02


@dataclass(frozen=True)
class RefineResult:
    R: np.ndarray
    t: np.ndarray
    score: float  # inlier fraction of the final silhouette samples
    points: int  # silhouette samples at the finest level
    converged: bool
    covariance: np.ndarray  # 6×6 (δθ rad, δt mm), fusion's convention
    rms_px: float  # weighted RMS of the inliers' residuals, full-resolution pixels
    iterations: int
    hypothesis: float = 1.0  # the range factor of the start that won
    alternative: bool = False  # won by an alternative start (RefineConfig.alternative_starts)
    turned: bool = False  # won by a turned start (RefineConfig.rotation_hypotheses)
    out_of_time: bool = False  # the deadline stopped the fit or its restarts before they were done
    # why it did not run: "too_small" (the target smaller on the image than the edge bias was measured
    # for: RefineConfig.min_size_ratio); empty when it ran
    skipped: str = ""
    # the edges' own information about the pose (6×6, the covariance's convention and calibration),
    # without the start's prior: what a filter whose prediction was the prior fuses (flightpose.track.filter)
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    levels: tuple[int, ...] = field(default=())


def _exp_so3(w: np.ndarray) -> np.ndarray:
    return rodrigues_to_matrix(np.asarray(w, np.float64))


class Refiner:
    """Refines poses of one target (an ``EdgeModel``) in full-resolution frames."""

    def __init__(
        self,
        model: EdgeModel,
        config: RefineConfig | None = None,
        covariance_scales: tuple[float, float] = (1.0, 1.0),
        edge_bias: list[tuple[float, float]] | tuple = (),
        band_mm: float = 0.0,
    ):
        self.model = model
        self.config = config or RefineConfig()
        self.band_mm = float(band_mm)  # the profile model's band (RefineSpec.edge_band_mm); 0: the bare peak
        a, b = (float(v) for v in covariance_scales)
        if not (a > 0.0 and b > 0.0 and math.isfinite(a) and math.isfinite(b)):
            raise ValueError(f"covariance_scales: expected two finite numbers > 0, found {covariance_scales}")
        d = np.sqrt(np.array([a, a, a, b, b, b]))
        self.covariance_factor = np.outer(d, d)
        table = np.asarray(edge_bias, np.float64).reshape(-1, 2)
        self.edge_bias = table[np.argsort(table[:, 0])] if len(table) else table
        g = model.response_gamma
        self.lut = ((np.arange(256, dtype=np.float32) / 255.0) ** np.float32(g)).astype(np.float32)
        # the mesh's box diagonal (antennas included): the apparent extent that schedules the levels
        self.diameter = float(np.linalg.norm(np.ptp(model.vertices, axis=0)))
        c = self.config
        n_half = int(round(c.search_px / c.sample_px))
        self.offsets = (np.arange(-n_half, n_half + 1) * c.sample_px).astype(np.float32)

    @classmethod
    def from_spec(cls, spec: RefineSpec, config: RefineConfig | None = None) -> Refiner:
        if spec.version != REFINE_VERSION:
            raise ValueError(
                f"flightpose.refine.refiner version: expected {REFINE_VERSION}, found {spec.version}"
            )
        return cls(
            EdgeModel.from_spec(spec), config, spec.covariance_scales, spec.edge_bias, spec.edge_band_mm
        )

    def bias_px(self, K: np.ndarray, t: np.ndarray) -> float:
        """The expected outward offset of the image edge (pixels of the level whose camera is ``K``)."""
        if not len(self.edge_bias):
            return 0.0
        size = float(K[0, 0]) * self.diameter / max(float(t[2]), 1e-6)
        return float(np.interp(size, self.edge_bias[:, 0], self.edge_bias[:, 1]))

    def too_small(self, K: np.ndarray, t: np.ndarray) -> bool:
        """Whether the target at ``t`` is smaller on the image of camera ``K`` than the edge bias was
        measured for (``RefineConfig.min_size_ratio``; never without a table)."""
        if not len(self.edge_bias) or not (np.all(np.isfinite(t)) and t[2] > 0):
            return False
        size = float(K[0, 0]) * self.diameter / float(t[2])
        return size < self.config.min_size_ratio * float(self.edge_bias[0, 0])

    # ---- the schedule ------------------------------------------------------------------------------
    def prior_extent_px(self, K: np.ndarray, t: np.ndarray, covariance: np.ndarray | None) -> float | None:
        """The 3σ contour displacement (full-resolution px) a start's ``covariance`` (6×6 over (rad, mm))
        allows at ``t``: rotation × radius, lateral, and range (scale δz / z) in quadrature; None without
        a finite covariance."""
        C, z = np.asarray(covariance if covariance is not None else np.nan, np.float64), float(t[2])
        if C.shape != (6, 6) or not np.all(np.isfinite(C)) or not z > 0:
            return None
        f = float(K[0, 0])
        radius_px = 0.5 * f * self.diameter / z
        rot2 = radius_px**2 * float(np.trace(C[:3, :3]))
        lateral2, depth2 = f**2 * float(C[3, 3] + C[4, 4]) / z**2, radius_px**2 * float(C[5, 5]) / z**2
        return 3.0 * math.sqrt(max(rot2 + lateral2 + depth2, 0.0))

    def _levels(self, K: np.ndarray, t: np.ndarray, extent_px: float | None = None) -> list[int]:
        size = float(K[0, 0]) * self.diameter / max(float(t[2]), 1e-6)  # apparent diameter, px
        c = self.config
        fine = max(0, math.ceil(math.log2(max(size / c.fine_px, 1.0))))
        coarse = max(fine, int(math.floor(math.log2(max(size / c.coarse_px, 1.0)))))
        if extent_px is not None and math.isfinite(extent_px):  # no coarser than the start needs
            need = math.ceil(math.log2(max(extent_px / c.search_px, 1.0)))
            coarse = max(fine, min(coarse, need))
        return list(range(coarse, fine - 1, -1))

    def _roi(self, R, t, K, shape, levels) -> tuple[int, int, int, int] | None:
        X = self.model.vertices @ R.T + t
        if np.any(X[:, 2] <= 1.0):
            return None
        uv = X[:, :2] / X[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
        lo, hi = uv.min(0), uv.max(0)
        size = float(np.max(hi - lo))
        margin = 0.25 * size + (self.config.search_px + 4) * (1 << max(levels))
        h, w = shape[:2]
        q = 1 << max(levels)
        x0 = int(max(0, math.floor((lo[0] - margin) / q) * q))
        y0 = int(max(0, math.floor((lo[1] - margin) / q) * q))
        x1 = int(min(w // q * q, math.ceil((hi[0] + margin) / q) * q))
        y1 = int(min(h // q * q, math.ceil((hi[1] + margin) / q) * q))
        if x1 - x0 < 4 * q or y1 - y0 < 4 * q:
            return None
        return x0, y0, x1, y1

    # ---- one iteration's pieces ------------------------------------------------------------------------
    def silhouette(
        self, R: np.ndarray, t: np.ndarray, K: np.ndarray, shape_hw, step_px: float, image=None, cache=None
    ):
        """Outer-silhouette samples at pose (R, t) in a camera K over an image of ``shape_hw``:
        (X camera-frame points (N, 3), p pixels (N, 2), n outward unit normals (N, 2), edge ids (N,)).
        """
        samples = self.samples(R, t, K, shape_hw, step_px, image, cache)
        return (*self.project_samples(samples, R, t, K), samples[-1])

    def project_samples(self, samples, R: np.ndarray, t: np.ndarray, K: np.ndarray):
        """Model-frame samples (``samples``) at pose (R, t): camera points, pixels, outward normals. The
        samples stay on the outer silhouette while the pose moves a little, so an iteration re-projects
        them and re-draws visibility only when the pose has moved (``Refiner._fit_level``)."""
        Xm, Am, Bm, Om, _ = samples
        f, c = np.diag(K)[:2], K[:2, 2]
        X = Xm @ R.T + t
        P = np.stack([X, Am @ R.T + t, Bm @ R.T + t, Om @ R.T + t])
        uv = P[..., :2] / P[..., 2:3] * f + c
        p, pa, pb, po = uv
        d = pb - pa
        d /= np.maximum(np.linalg.norm(d, axis=1), 1e-9)[:, None]
        n = np.stack([-d[:, 1], d[:, 0]], 1)
        n[np.einsum("ij,ij->i", po - pa, n) > 0] *= -1.0  # outward: away from the seen face's far vertex
        return X, p, n

    def samples(
        self, R: np.ndarray, t: np.ndarray, K: np.ndarray, shape_hw, step_px: float, image=None, cache=None
    ):
        """The outer-silhouette samples at pose (R, t), in the model frame: (points (N, 3), their edges'
        end points (N, 3) × 2, the seen face's vertex off the edge (N, 3), edge ids (N,)). With the
        level's ``image`` and ``RefineConfig.unseen_contrast``, the outline of what the image shows:
        an unseen region's outer edges are left out and its creases with seen regions sampled; a
        ``cache`` dict keeps that judgement for the next calls (one level of the refinement: the
        pose moves by a pixel or two between them, the regions' brightness does not; measured on
        validation: the refinement 2.6× faster, 3 of 550 frames fewer within ADD-0.1d)."""
        Xc, uv, mask, e, seen_face, outline = self._sampled_edges(R, t, K, shape_hw, image, cache)
        z3 = np.zeros((0, 3))
        empty = (z3, z3, z3, z3, np.zeros(0, np.int64))
        if len(e) == 0:
            return empty
        found = self._edge_samples(R, t, K, Xc, uv, mask, e, seen_face, outline, step_px)
        return empty if found is None else found

    def _sampled_edges(self, R, t, K, shape_hw, image, cache):
        """The edges to sample at pose (R, t): the contour generator's (less an unseen region's outer
        edges) and the outline creases of what the image shows, without parts too narrow on the image;
        with the camera-frame vertices ``Xc``, their pixels ``uv``, the mesh's filled projection, per
        edge the face whose far vertex is inward, and which edges are outline creases."""
        m, c = self.model, self.config
        Xc = m.vertices @ R.T + t
        z = Xc[:, 2]
        uv = Xc[:, :2] / z[:, None] * np.diag(K)[:2] + K[:2, 2]
        nc = m.face_normals @ R.T
        centroid = Xc[m.faces].mean(1)
        front = np.einsum("ij,ij->i", nc, centroid) < 0.0
        f0, f1 = m.edge_faces[:, 0], m.edge_faces[:, 1]
        contour = front[f0] != front[f1]
        contour |= (f0 == f1) & front[f0]
        seen_face = np.where(front[f0], f0, f1)
        h, w = shape_hw
        mask = self.mask(uv, (h, w))
        outline = np.zeros(len(f0), bool)
        if image is not None and c.unseen_contrast is not None:
            if cache is not None and "unseen" in cache:
                unseen = cache["unseen"]
            else:
                unseen = self._unseen_regions(image, uv, Xc, front, mask)
                if cache is not None:
                    cache["unseen"] = unseen
            if unseen is not None:
                r0, r1 = m.face_region[f0], m.face_region[f1]
                contour &= ~unseen[m.face_region[seen_face]]
                facing = -np.einsum("ij,ij->i", nc, centroid) / np.linalg.norm(centroid, axis=1)
                outline = (r0 != r1) & front[f0] & front[f1] & (unseen[r0] != unseen[r1])
                outline &= (facing[f0] > c.crease_min_cos) & (facing[f1] > c.crease_min_cos)
                seen_face = np.where(outline & unseen[r0], f1, seen_face)
                seen_face = np.where(outline & unseen[r1], f0, seen_face)
        e = np.flatnonzero(contour | outline)
        if len(e):  # parts too narrow on the image to show two separable edges
            zmid = 0.5 * (z[m.edges[e, 0]] + z[m.edges[e, 1]])
            e = e[m.edge_width_mm[e] * K[0, 0] / zmid >= c.min_width_px]
        return Xc, uv, mask, e, seen_face, outline

    def _edge_samples(self, R, t, K, Xc, uv, mask, e, seen_face, outline, step_px):
        """Points spaced along the edges ``e`` (``_sampled_edges``) that lie on the outer silhouette, in
        the model frame (the ``samples`` tuple); None when the edges are too short to hold one."""
        m, c = self.model, self.config
        f0 = m.edge_faces[:, 0]
        h, w = mask.shape
        a, b = m.edges[e, 0], m.edges[e, 1]
        pa, pb = uv[a], uv[b]
        length = np.linalg.norm(pb - pa, axis=1)
        total = float(length.sum())
        step = max(step_px, total / c.max_points)
        n_per = np.floor(length / step).astype(np.int64)
        n_per = np.where(length >= 0.5 * step, np.maximum(n_per, 1), 0)
        if n_per.sum() == 0:
            return None
        idx = np.repeat(np.arange(len(e)), n_per)
        first = np.repeat(np.cumsum(n_per) - n_per, n_per)
        u = (np.arange(len(idx)) - first + 0.5) / n_per[idx]
        X = Xc[a[idx]] + u[:, None] * (Xc[b[idx]] - Xc[a[idx]])
        p = X[:, :2] / X[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
        d = (pb - pa)[idx] / np.maximum(length[idx], 1e-9)[:, None]
        n = np.stack([-d[:, 1], d[:, 0]], 1)
        # outward: away from the seen face's vertex off the edge
        seen = np.where(seen_face[e] == f0[e], 0, 1)
        opp = uv[m.edge_opposite[e, seen]][idx]
        flip = np.einsum("ij,ij->i", opp - pa[idx], n) > 0
        n[flip] *= -1.0
        # the outer silhouette: the mesh's filled projection empty just outside, full just inside (an
        # unseen region's crease: full inside, the unseen region outside)
        out = p + c.outer_px * n
        inn = p - c.outer_px * n
        oi, ii = np.floor(out).astype(np.int64), np.floor(inn).astype(np.int64)
        inside = (oi[:, 0] >= 0) & (oi[:, 0] < w) & (oi[:, 1] >= 0) & (oi[:, 1] < h)
        inside &= (ii[:, 0] >= 0) & (ii[:, 0] < w) & (ii[:, 1] >= 0) & (ii[:, 1] < h)
        keep = np.zeros(len(p), bool)
        k = np.flatnonzero(inside)
        keep[k] = ((mask[oi[k, 1], oi[k, 0]] == 0) | outline[e][idx[k]]) & (mask[ii[k, 1], ii[k, 0]] == 1)
        ka = idx[keep]
        to_model = lambda Y: (Y - t) @ R  # noqa: E731
        return (
            to_model(X[keep]),
            m.vertices[a[ka]],
            m.vertices[b[ka]],
            m.vertices[m.edge_opposite[e, seen][ka]],
            e[ka],
        )

    def _unseen_regions(self, image, uv, Xc, front, mask) -> np.ndarray | None:
        """Per flat region, whether it is unseen at this pose: seen from the camera but as bright as
        the background (``RefineConfig.unseen_contrast``); None when nothing can be judged."""
        m, c = self.model, self.config
        h, w = mask.shape
        labels = np.zeros((h, w), np.uint8)
        q = np.round(uv * 16.0 - 8.0).astype(np.int32)
        faces = np.flatnonzero(front)
        for fi in faces[np.argsort(-Xc[m.faces[faces]].mean(1)[:, 2])]:  # far to near: nearer on top
            cv2.fillConvexPoly(labels, q[m.faces[fi]], int(m.face_region[fi]) + 1, cv2.LINE_8, 4)
        n_regions = int(m.face_region.max()) + 1
        lab = labels.reshape(-1)
        px = np.bincount(lab, minlength=n_regions + 1)[1:]
        pixels = image.reshape(h * w, -1)
        mean = (
            np.stack(
                [
                    np.bincount(lab, weights=pixels[:, k], minlength=n_regions + 1)[1:]
                    for k in range(pixels.shape[1])
                ],
                1,
            )
            / np.maximum(px, 1)[:, None]
        )
        background = pixels[mask.reshape(-1) == 0]
        if len(background) < 16:
            return None
        judged = px >= c.region_min_px
        if not judged.any():
            return None
        contrast = np.linalg.norm(mean - np.median(background, axis=0), axis=1)
        unseen = judged & (contrast < c.unseen_contrast * float(contrast[judged].max()))
        return unseen

    def mask(self, uv: np.ndarray, shape_hw) -> np.ndarray:
        """The filled projection of the mesh (vertices projected to ``uv``, pixel-edge coordinates): a
        convex part's silhouette is its vertices' hull, any other part is filled triangle by triangle."""
        m = self.model
        mask = np.zeros(shape_hw, np.uint8)
        q = np.round(uv * 16.0 - 8.0).astype(np.int32)  # 4 sub-pixel bits, pixel-centre convention
        for p, convex in enumerate(m.part_convex):
            if convex:
                hull = cv2.convexHull(q[m.vertex_part == p])
                cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
            else:
                for tri in q[m.faces[m.vertex_part[m.faces[:, 0]] == p]]:
                    cv2.fillConvexPoly(mask, tri, 1, lineType=cv2.LINE_8, shift=4)
        return mask

    def search(self, image, p: np.ndarray, n: np.ndarray, edge_ids: np.ndarray, band_px=None, bias=None):
        """Per point, the signed offset along ``n`` of the image edge of its model edge's polarity,
        and whether one stands above the noise: (d (N,), found (N,) bool, strength (N,), bias (N,));
        with the points' band widths ``band_px``, the silhouette step under the profile model, or a
        ``bias`` already fitted for these samples (``flightpose.refine.edge_search.search_edges``)."""
        c = self.config
        return search_edges(image, p, n, edge_ids, self.offsets, c.search_px, c.noise_k, band_px, bias)

    def band_px(self, samples, R: np.ndarray, t: np.ndarray, K: np.ndarray, n: np.ndarray):
        """The samples' band widths for the profile model (pixels of camera ``K``); None without a band."""
        if not self.band_mm > 0.0:
            return None
        return band_widths_px(samples, R, t, K, n, self.band_mm)

    @staticmethod
    def jacobian(X: np.ndarray, t: np.ndarray, n: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N, 6): the derivative of each point's image position along its normal, ``n·∂π(X)/∂ξ``, for
        ``R ← exp([δθ]×) R``, ``t ← t + δt`` (so ``∂X/∂δθ = −[X − t]×``, ``∂X/∂δt = I``)."""
        fx, fy = K[0, 0], K[1, 1]
        x, y, z = X[:, 0], X[:, 1], X[:, 2]
        # n·∂π/∂X  (N, 3)
        a = np.stack([n[:, 0] * fx / z, n[:, 1] * fy / z, -(n[:, 0] * fx * x + n[:, 1] * fy * y) / z**2], 1)
        P = X - t
        # a·(−[P]× δθ) = a·(δθ × P) = δθ·(P × a)
        return np.concatenate([np.cross(P, a), a], axis=1)

    def _weights(self, d: np.ndarray, found: np.ndarray) -> tuple[np.ndarray, float]:
        c = self.config
        if found.sum() < 6:
            return np.zeros_like(d), float("nan")
        df = d[found]
        sigma = max(1.4826 * float(np.median(np.abs(df - np.median(df)))), c.min_sigma_px)
        u = d / (c.tukey_c * sigma)
        w = np.where(found & (np.abs(u) < 1.0), (1.0 - u**2) ** 2, 0.0)
        return w, sigma

    def offsets_at(self, image: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
        """At pose (R, t), the finest level's apparent extent (pixels of that level) and the found edges'
        outward offsets (pixels of that level; no bias applied), or None when too little silhouette is
        seen: what ``RefineSpec.edge_bias`` is measured from at true poses."""
        K = np.asarray(K, np.float64).reshape(3, 3)
        levels = self._levels(K, t)
        box = self._roi(R, t, K, image.shape, levels)
        if box is None:
            return None
        L = roi_pyramid(image, K, box, levels, self.lut)[levels[-1]]
        samples = self.samples(R, t, L.K, L.image.shape[:2], self.config.step_px, L.image)
        X, p, n = self.project_samples(samples, R, t, L.K)
        if len(p) < self.config.min_points:
            return None
        d, found, _, _ = self.search(L.image, p, n, samples[-1], self.band_px(samples, R, t, L.K, n))
        return float(L.K[0, 0]) * self.diameter / float(t[2]), d[found]

    # ---- the refinement ------------------------------------------------------------------------------
    def prior_information(
        self, t0: np.ndarray, covariance: np.ndarray | None, rotation_scale: float = 1.0
    ) -> np.ndarray:
        """The 6×6 information matrix of the start (the inverse of its covariance; a default one where
        it has none), its rotation block scaled by ``rotation_scale`` (``RefineConfig.prior_rotation_scale``
        for a network start)."""
        info = self._start_information(t0, covariance)
        if rotation_scale != 1.0:
            d = np.array([math.sqrt(rotation_scale)] * 3 + [1.0] * 3)
            info = info * np.outer(d, d)
        return info

    def _start_information(self, t0: np.ndarray, covariance: np.ndarray | None) -> np.ndarray:
        c = self.config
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

    def refine(
        self,
        image: np.ndarray,
        K: np.ndarray,
        R0: np.ndarray,
        t0: np.ndarray,
        covariance: np.ndarray | None = None,
        deadline: float | None = None,
        restarts: bool | None = None,
        sized_by_prior: bool = False,
        prior_rotation_scale: float | None = None,
    ) -> RefineResult:
        """Refine the pose (R0, t0) (model → camera, mm; ``covariance`` its 6×6, fusion's convention)
        against ``image`` (BGR or grey, uint8, the full frame of camera ``K``); with restarts along range,
        then turned (``RefineConfig.rotation_hypotheses``), when the first start does not converge, each
        only while ``deadline`` (``time.perf_counter`` seconds) leaves the time the first start took (``restarts`` False: none; None: the config's).
        ``sized_by_prior``: the coarsest level only as coarse as ``covariance`` needs (a filter's prediction).
        ``prior_rotation_scale``: the prior's rotation information scaled by this (None: the config's, for
        a network start)."""
        K = np.asarray(K, np.float64).reshape(3, 3)
        R0, t0 = np.asarray(R0, np.float64), np.asarray(t0, np.float64).reshape(3)
        if self.too_small(K, t0):
            nan6 = np.full((6, 6), np.inf)
            return RefineResult(R0, t0, 0.0, 0, False, nan6, float("nan"), 0, skipped="too_small")
        c = self.config
        scale = c.prior_rotation_scale if prior_rotation_scale is None else prior_rotation_scale
        info = self.prior_information(t0, covariance, scale) if c.prior else None
        started = time.perf_counter()
        extent = self.prior_extent_px(K, t0, covariance) if sized_by_prior else None
        best = self._refine_one(image, K, R0, t0, info, deadline=deadline, extent_px=extent)
        if best.out_of_time or not (c.restarts if restarts is None else restarts):
            return best
        one = time.perf_counter() - started
        if best.converged:
            return self._alternatives(image, K, R0, t0, info, best, one, deadline)
        # the restarts in turn: along range (the prior about the start), then turned (the prior about the
        # turned start); the first that converges wins
        starts = [(R0, factor, False) for factor in c.range_hypotheses]
        starts += [(_exp_so3(np.radians(angles)) @ R0, 1.0, True) for angles in c.rotation_hypotheses]
        for R, factor, turned in starts:
            if deadline is not None and time.perf_counter() + one > deadline:
                return replace(best, out_of_time=True)
            res = replace(self._refine_one(image, K, R, t0 * factor, info, prior_t=t0), hypothesis=factor)
            if res.converged:
                return replace(res, turned=turned)
            if res.score > best.score:
                best = res
        return best

    def _alternatives(self, image, K, R0, t0, info, best: RefineResult, one: float, deadline) -> RefineResult:
        """A converged fit ``best`` (from (R0, t0); ``one`` the seconds it took) tried again from the
        alternative starts while its score is under ``alternatives_below`` (``RefineConfig``): the
        best-scoring converged fit, by ``alternative_margin``."""
        c = self.config
        for rx, ry, rz, factor in c.alternative_starts:
            if best.score >= c.alternatives_below:
                break
            if deadline is not None and time.perf_counter() + one > deadline:
                return replace(best, out_of_time=True)
            R = _exp_so3(np.radians([rx, ry, rz])) @ R0
            res = self._refine_one(image, K, R, t0 * factor, info, prior_t=t0)
            if res.converged and res.score >= best.score + c.alternative_margin:
                best = replace(res, hypothesis=factor, alternative=True)
        return best

    def _refine_one(
        self, image, K, R0, t0, info=None, prior_t=None, deadline=None, extent_px=None
    ) -> RefineResult:
        """One start. ``info``: the prior's information matrix about (R0, ``prior_t`` or t0). Past
        ``deadline`` (``time.perf_counter`` seconds) no further iteration runs: the result is scored where
        the fit stands, marked ``out_of_time`` (a frame's budget bounds the refinement, not only its
        restarts)."""
        tp = t0 if prior_t is None else prior_t
        failed = RefineResult(R0, t0, 0.0, 0, False, np.full((6, 6), np.inf), float("nan"), 0)
        if not (np.all(np.isfinite(R0)) and np.all(np.isfinite(t0)) and t0[2] > 0):
            return failed
        levels = self._levels(K, t0, extent_px)
        box = self._roi(R0, t0, K, image.shape, levels)
        if box is None:
            return failed
        pyramid = roi_pyramid(image, K, box, levels, self.lut)
        R, t = R0.copy(), t0.copy()
        its = 0
        late = False
        for lv in levels:
            cache = {}
            finest = lv == levels[-1]  # the profile model where it decides the pose
            R, t, n, late = self._fit_level(pyramid[lv], R, t, R0, tp, info, cache, deadline, finest)
            its += n
            if late:
                break
        res = self._final(pyramid[levels[-1]], R, t, R0, t0, info, cache, its, levels, failed)
        return replace(res, out_of_time=True) if late else res

    def _fit_level(self, L: Level, R, t, R0, tp, info, cache: dict, deadline=None, profile: bool = True):
        """The iterations at one pyramid level from pose (R, t): robust Gauss-Newton (Levenberg-Marquardt
        damped; the MAP with the start's prior about (R0, ``tp``) when ``info``), the silhouette
        re-sampled once the pose has moved ``resample_px``, until a step moves no point ``stop_px``.
        Returns the pose, the iterations taken and whether ``deadline`` stopped them; ``cache`` keeps the
        level's shading judgement; ``profile`` False: the bare peak (a coarse level)."""
        c = self.config
        its, late = 0, False
        samples, moved, bias = None, 0.0, None
        for _ in range(c.iterations):
            if deadline is not None and time.perf_counter() > deadline:
                late = True
                break
            if samples is None or moved > c.resample_px:  # visibility re-drawn when the pose moved
                samples = self.samples(R, t, L.K, L.image.shape[:2], c.step_px, L.image, cache)
                moved, bias = 0.0, None  # the profile model fitted once per sampling
            X, p, n = self.project_samples(samples, R, t, L.K)
            eid = samples[-1]
            if len(p) < c.min_points:
                break
            band = self.band_px(samples, R, t, L.K, n) if bias is None and profile else None
            d, found, _, bias = self.search(L.image, p, n, eid, band, bias)
            d = d - self.bias_px(L.K, t)
            w, sigma = self._weights(d, found)
            J = self.jacobian(X, t, n, L.K)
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
            R = _exp_so3(delta[:3]) @ R
            t = t + delta[3:]
            its += 1
            step = float(np.max(np.abs(J @ delta)))
            moved += step
            if step < c.stop_px:
                break
        if samples is not None:  # what the final scoring re-uses while the pose stayed within resample_px
            cache["sampled"] = (samples, bias, moved, profile)
        return R, t, its, late

    def _final(self, L: Level, R, t, R0, t0, info, cache, its, levels, failed) -> RefineResult:
        """The result at pose (R, t) from the start (R0, t0): its score and posterior covariance at the
        finest level ``L``, and whether it converged."""
        c = self.config
        samples, bias, moved, profile = cache.get("sampled", (None, None, math.inf, False))
        if moved > c.resample_px or not profile:  # the last iterations' samples, while still valid
            samples, bias = self.samples(R, t, L.K, L.image.shape[:2], c.step_px, L.image, cache), None
        X, p, n = self.project_samples(samples, R, t, L.K)
        if len(p) < c.min_points:
            return replace(failed, iterations=its, levels=tuple(levels))
        band = self.band_px(samples, R, t, L.K, n) if bias is None else None
        d, found, _, _ = self.search(L.image, p, n, samples[-1], band, bias)
        d = d - self.bias_px(L.K, t)
        w, sigma = self._weights(d, found)
        inlier = found & (np.abs(d) * L.scale <= c.inlier_px)
        score = float(inlier.mean())
        J = self.jacobian(X, t, n, L.K)
        H = J.T @ (J * w[:, None])
        cov, information, rms = self._posterior(H, w, d, info, L.scale)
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

    def _posterior(self, H, w, d, info, scale) -> tuple[np.ndarray, np.ndarray, float]:
        """The refined pose's covariance (calibrated), the edges' own information and the weighted RMS
        residual (full-resolution pixels) from the Gauss-Newton matrix ``H = JᵀWJ`` of the final samples
        (weights ``w``, residuals ``d``) and the prior's information ``info``; (∞, 0, NaN) when the
        samples do not determine the pose."""
        c = self.config
        wsum = float(w.sum())
        cov = np.full((6, 6), np.inf)
        information = np.zeros((6, 6))
        rms = float("nan")
        if wsum > 6:
            s2 = float(np.sum(w * d**2)) / max(wsum - 6.0, 1.0)
            rms = math.sqrt(s2) * scale
            # the posterior's information: the edges' (each sample 1/correlation of an independent one)
            # and, with the prior, the start's
            edges = H / (s2 * c.correlation)
            info_post = edges + (info if info is not None else 0.0)
            try:
                ev, V = np.linalg.eigh(0.5 * (info_post + info_post.T))
                if ev[0] > 1e-12 * ev[-1] > 0:
                    cov = self.covariance_factor * ((V / ev) @ V.T)
                    information = 0.5 * (edges + edges.T) / self.covariance_factor
            except np.linalg.LinAlgError:
                pass
        return cov, information, rms
