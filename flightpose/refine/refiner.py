"""Model-based refinement: align the target's known mesh to the full-resolution image.

The network's pose is good to a few degrees and ~1.5 % of range; the mesh and the image together
hold far more. ``Refiner`` moves the pose until the mesh's projected outer silhouette lies on the
image's edges — *moving edges* (RAPiD; Harris 1992; Drummond & Cipolla 2002; Comport et al. 2006,
ViSP's MBT) with robust Gauss-Newton over SE(3), coarse to fine. It composes, as ViSP's tracker does,
a set of features and one estimator:

1. **Model** (``EdgeModel`` in ``flightpose.refine.edge_model``, built at export from the mesh and carried
   by the artifact as its ``RefineSpec``): the welded mesh, its contour-candidate edges, the face normals
   and regions, per edge its part and that part's width.
2. **Features** (``flightpose.refine.features``): the outer silhouette's samples at a pose — visibility,
   the shading test that leaves an unlit side's outer edges out, the 1-D edge search with the profile
   model and the region term (``flightpose.refine.region``: which side of each line looks like the
   target), the edge bias.
3. **Estimator** (``flightpose.refine.solver``): the Jacobian, Tukey IRLS weights and the
   Levenberg-Marquardt step of one level, the maximum a posteriori with the start's Gaussian prior, the
   score and the posterior covariance.
4. **Coarse to fine** (here): the image pyramid (``flightpose.refine.roi_pyramid``: 2×2 area averages,
   exact in pixel-edge coordinates) from a level where the target spans ~``coarse_px`` down to the
   finest level at which it spans at most ``fine_px``; each level iterates until the pose moves less than
   ``stop_px``. A pose filter's prediction starts no coarser than the level whose search lines still
   cover the 3σ contour displacement its covariance allows (``prior_extent_px``; at 60 Hz the finer
   levels only: the prior's rotation floor keeps a near target's coarser ones). A target smaller on the image than the edge bias was measured for is not refined.
5. **Starts** (``flightpose.refine.starts``): restarts along range, then turned, when the first start
   does not converge; alternative starts when it converged with a middling score. With a start pool
   (``flightpose.refine.pool``, ``Refiner.pool``) a network start's further starts are shared with a
   worker process, the answer the sequential search's.

Settings and result: ``flightpose.refine.config``.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from flightpose.refine import edge_search
from flightpose.refine.config import RefineConfig, RefineResult
from flightpose.refine.edge_model import REFINE_VERSION, EdgeModel, RefineSpec
from flightpose.refine.features import SilhouetteFeatures, project_samples
from flightpose.refine.roi_pyramid import BORDER_PX, CLEAR_PX, background_colour, roi_pyramid
from flightpose.refine.solver import (
    final_result,
    fit_level,
    floor_covariance,
    jacobian,
    prior_information,
    range_floored,
    rotation_floored,
)
from flightpose.refine.starts import alternative_poses, alternatives, restart

__all__ = ["Refiner"]


def _reads_colour(config: RefineConfig) -> bool:
    """Whether the refinement reads the frame's colours too (the region term is on)."""
    return config.region_temperature is not None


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
        a, b = (float(v) for v in covariance_scales)
        if not (a > 0.0 and b > 0.0 and math.isfinite(a) and math.isfinite(b)):
            raise ValueError(f"covariance_scales: expected two finite numbers > 0, found {covariance_scales}")
        d = np.sqrt(np.array([a, a, a, b, b, b]))
        self.covariance_factor = np.outer(d, d)
        self.features = SilhouetteFeatures(model, self.config, edge_bias, band_mm)
        edge_search.warm()  # the search's kernels compiled (or loaded) now, not at the first frame
        g = model.response_gamma
        self.lut = ((np.arange(256, dtype=np.float32) / 255.0) ** np.float32(g)).astype(np.float32)
        self.diameter = self.features.diameter  # the mesh's box diagonal: what schedules the levels
        # a worker process for a network start's further starts (flightpose.refine.pool); None: all here
        self.pool = None

    def __getstate__(self) -> dict:  # a copy for a worker process: its own refiner has no pool
        return {**self.__dict__, "pool": None}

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
        """The expected outward offset of the image edge (``SilhouetteFeatures.bias_px``)."""
        return self.features.bias_px(K, t)

    def track_prior(self, t: np.ndarray, covariance: np.ndarray) -> np.ndarray:
        """The prior covariance a fit from a filter's prediction at ``t`` (mm) is weighed against: the
        prediction's ``covariance``, its range σ at least ``RefineConfig.track_prior_range_floor``, its
        rotation σ at least ``RefineConfig.track_prior_rotation_floor_deg`` on every axis."""
        c = self.config
        floored = range_floored(np.asarray(covariance, np.float64), t, c.track_prior_range_floor)
        return rotation_floored(floored, c.track_prior_rotation_floor_deg)

    def _pyramid(
        self, image: np.ndarray, K: np.ndarray, box, levels: list[int], R: np.ndarray, t: np.ndarray
    ):
        """The region of interest's levels (``roi_pyramid``) as this refiner reads them, the band's colour
        judged at pose (R, t)."""
        c = self.config

        def silhouette(Kf: np.ndarray, shape_hw) -> np.ndarray | None:
            return self._silhouette(R, t, Kf, shape_hw)

        return roi_pyramid(
            image, K, box, levels, self.lut, _reads_colour(c), c.colour_background_min, silhouette
        )

    def _silhouette(self, R: np.ndarray, t: np.ndarray, K: np.ndarray, shape_hw) -> np.ndarray | None:
        """The target's filled projection at pose (R, t) on an image of camera ``K`` (uint8); None behind."""
        uv = self._vertices_px(R, t, K)
        return None if uv is None else self.features.mask(uv, shape_hw)

    def _vertices_px(self, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray | None:
        """The mesh's vertices at pose (R, t) on the image of camera ``K`` (N × 2 px); None where any is
        behind the camera or not a number."""
        Xc = self.model.vertices @ R.T + t
        if not np.all(np.isfinite(Xc)) or np.any(Xc[:, 2] <= 1e-6):
            return None
        return Xc[:, :2] / Xc[:, 2:] * np.diag(K)[:2] + K[:2, 2]

    def too_small(self, K: np.ndarray, t: np.ndarray) -> bool:
        """Whether the target at ``t`` is smaller on the image of camera ``K`` than the edge bias was
        measured for (``RefineConfig.min_size_ratio``; never without a table)."""
        if not len(self.features.edge_bias) or not (np.all(np.isfinite(t)) and t[2] > 0):
            return False
        size = float(K[0, 0]) * self.diameter / float(t[2])
        return size < self.config.min_size_ratio * float(self.features.edge_bias[0, 0])

    # ---- the schedule ------------------------------------------------------------------------------
    def prior_extent_px(self, K: np.ndarray, t: np.ndarray, covariance: np.ndarray | None) -> float | None:
        """The 3σ contour displacement (full-resolution px) a start's ``covariance`` (6×6 over (rad, mm))
        allows at ``t``: rotation × radius, lateral, and range (scale δz / z) in quadrature, less the edges'
        systematic-error floor (``floor_covariance``: an error the last frame's fit shares with this one,
        so this frame's contour lies where that fit put it); None without a finite covariance."""
        C, z = np.asarray(covariance if covariance is not None else np.nan, np.float64), float(t[2])
        if C.shape != (6, 6) or not np.all(np.isfinite(C)) or not z > 0:
            return None
        F = floor_covariance(self.config, t)
        if F is not None:
            C = C - F
        f = float(K[0, 0])
        radius_px = 0.5 * f * self.diameter / z
        rot2 = radius_px**2 * max(float(np.trace(C[:3, :3])), 0.0)
        lateral2 = f**2 * max(float(C[3, 3] + C[4, 4]), 0.0) / z**2
        depth2 = radius_px**2 * max(float(C[5, 5]), 0.0) / z**2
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

    def wants_colour(self, image: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> bool:
        """Whether a frame like ``image`` (BGR or grey) of camera ``K`` with the target at (R, t) is read
        in colour (``RefineConfig.colour_background_min``: its background around the target
        as bright as the Earth's, ``roi_pyramid.background_colour``; the silhouette then read along the
        band's colour contrast): what a loop decodes its next frame by."""
        c = self.config
        R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
        if c.colour_background_min is None or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            return False
        K = np.asarray(K, np.float64).reshape(3, 3)
        box = self._roi(R, t, K, image.shape, self._levels(K, t))
        if box is None:
            return False
        x0, y0, x1, y1 = box
        Kb = K.copy()
        Kb[:2, 2] -= (x0, y0)
        uv = self._vertices_px(R, t, Kb)
        if uv is None:
            return False
        # the silhouette is drawn only where it may reach the border ring (a box the frame's edge cut:
        # the ROI's margin keeps it clear otherwise), as every tracked frame asks this
        reach = BORDER_PX + CLEAR_PX + 2
        clear = uv.min() >= reach and uv[:, 0].max() <= x1 - x0 - reach and uv[:, 1].max() <= y1 - y0 - reach
        mask = None if clear else self.features.mask(uv, (y1 - y0, x1 - x0))
        crop = image[y0:y1, x0:x1]
        return background_colour(crop, mask, self.lut, c.colour_background_min) is not None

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

    # ---- the features and the estimator's pieces, as tests and export probe them --------------------
    def silhouette(
        self, R: np.ndarray, t: np.ndarray, K: np.ndarray, shape_hw, step_px: float, image=None, cache=None
    ):
        """Outer-silhouette samples at pose (R, t) (``SilhouetteFeatures.silhouette``): camera-frame
        points, pixels, outward unit normals, edge ids."""
        return self.features.silhouette(R, t, K, shape_hw, step_px, image, cache)

    def samples(
        self, R: np.ndarray, t: np.ndarray, K: np.ndarray, shape_hw, step_px: float, image=None, cache=None
    ):
        """The outer-silhouette samples at pose (R, t), in the model frame (``SilhouetteFeatures.samples``)."""
        return self.features.samples(R, t, K, shape_hw, step_px, image, cache)

    def mask(self, uv: np.ndarray, shape_hw) -> np.ndarray:
        """The filled projection of the mesh (``SilhouetteFeatures.mask``)."""
        return self.features.mask(uv, shape_hw)

    def _unseen_regions(self, image, uv, Xc, front, mask) -> np.ndarray | None:
        """Per flat region, whether it is unseen at this pose (``SilhouetteFeatures.unseen_regions``)."""
        return self.features.unseen_regions(image, uv, Xc, front, mask)

    @staticmethod
    def jacobian(X: np.ndarray, t: np.ndarray, n: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N, 6): ``n·∂π(X)/∂ξ`` (``flightpose.refine.solver.jacobian``)."""
        return jacobian(X, t, n, K)

    def prior_information(
        self, t0: np.ndarray, covariance: np.ndarray | None, rotation_scale: float = 1.0
    ) -> np.ndarray:
        """The 6×6 information matrix of the start, its rotation block scaled by ``rotation_scale``
        (``flightpose.refine.solver.prior_information``)."""
        return prior_information(t0, covariance, self.config, rotation_scale)

    def offsets_at(self, image: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
        """At pose (R, t), the finest level's apparent extent (pixels of that level) and the found edges'
        outward offsets (pixels of that level; no bias applied), or None when too little silhouette is
        seen: what ``RefineSpec.edge_bias`` is measured from at true poses."""
        K = np.asarray(K, np.float64).reshape(3, 3)
        levels = self._levels(K, t)
        box = self._roi(R, t, K, image.shape, levels)
        if box is None:
            return None
        L = self._pyramid(image, K, box, levels, R, t)[levels[-1]]
        samples = self.features.samples(R, t, L.K, L.image.shape[:2], self.config.step_px, L.image)
        X, p, n = project_samples(samples, R, t, L.K)
        if len(p) < self.config.min_points:
            return None
        region = self.features.region_weights(self.features.region_model(L, R, t), L, p, n)
        d, found, _, _ = self.features.search(
            L.image, p, n, samples[-1], self.features.band_px(samples, R, t, L.K, n), region=region
        )
        return float(L.K[0, 0]) * self.diameter / float(t[2]), d[found]

    # ---- the refinement ------------------------------------------------------------------------------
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
        try_alternatives: bool | None = None,
        further_by: float | None = None,
    ) -> RefineResult:
        """Refine the pose (R0, t0) (model → camera, mm; ``covariance`` its 6×6, fusion's convention)
        against ``image`` (BGR or grey, uint8, the full frame of camera ``K``); with restarts along range,
        then turned (``RefineConfig.rotation_hypotheses``), when the first start does not converge, each
        only while ``deadline`` (``time.perf_counter`` seconds) leaves the time the first start took (``restarts`` False: none; None: the config's).
        ``sized_by_prior``: the coarsest level only as coarse as ``covariance`` needs (a filter's prediction).
        ``prior_rotation_scale``: the prior's rotation information scaled by this (None: the config's, for
        a network start). ``try_alternatives``: whether a converged first start is tried from the
        alternative starts (None: as ``restarts``). ``further_by``: starts after the first only while
        this (``time.perf_counter`` seconds) leaves the time the first took, as ``deadline`` does."""
        K = np.asarray(K, np.float64).reshape(3, 3)
        R0, t0 = np.asarray(R0, np.float64), np.asarray(t0, np.float64).reshape(3)
        if self.too_small(K, t0):
            nan6 = np.full((6, 6), np.inf)
            return RefineResult(R0, t0, 0.0, 0, False, nan6, float("nan"), 0, starts=0, skipped="too_small")
        c = self.config
        scale = c.prior_rotation_scale if prior_rotation_scale is None else prior_rotation_scale
        info = self.prior_information(t0, covariance, scale) if c.prior else None
        started = time.perf_counter()
        extent = self.prior_extent_px(K, t0, covariance) if sized_by_prior else None
        shared = self._shares(restarts, try_alternatives, further_by)
        first_job = self._speculate(image, K, R0, t0, info) if shared else None
        best = self._refine_one(image, K, R0, t0, info, deadline=deadline, extent_px=extent)
        further = c.restarts if restarts is None else restarts
        if best.converged and try_alternatives is not None:
            further = try_alternatives
        if best.out_of_time or not further:
            return self._dropping(best, shared)
        one = time.perf_counter() - started
        if shared:  # the worker's starts the search ended without are dropped
            return self._dropping(self._shared_search(image, K, R0, t0, info, best, one, deadline, first_job))

        def fit(R: np.ndarray, t: np.ndarray) -> RefineResult:  # a further start, the prior's t still t0
            return self._refine_one(image, K, R, t, info, prior_t=t0)

        search = alternatives if best.converged else restart
        if further_by is not None:
            deadline = further_by if deadline is None else min(deadline, further_by)
        res, n = search(fit, c, R0, t0, best, one, deadline)
        return replace(res, starts=1 + n)

    # ---- the further starts shared with the worker process (flightpose.refine.pool) ------------------
    def _shares(self, restarts, try_alternatives, further_by) -> bool:
        """Whether a refinement shares its further starts with the pool: a network start's (the config's
        restarts and alternatives, no bound but the deadline) while the worker lives."""
        plain = restarts is None and try_alternatives is None and further_by is None
        pool = self.pool
        live = pool is not None and pool.alive and pool.config is self.config  # the worker's settings
        return plain and self.config.restarts and live

    def _dropping(self, res: RefineResult, shared: bool = True) -> RefineResult:
        """``res``, the pool's jobs that the search ended without dropped when it ``shared`` the frame."""
        if shared and self.pool is not None:
            self.pool.drop()
        return res

    def _speculate(self, image, K, R0, t0, info) -> int | None:
        """The frame into the pool and its first alternative start submitted, before the first start runs
        (the job's number; None without alternatives)."""
        self.pool.load(image)
        poses = alternative_poses(R0, t0, self.config)
        return self.pool.submit(K, *poses[0], info, t0, None) if poses else None

    def _shared_search(self, image, K, R0, t0, info, best, one, deadline, first_job) -> RefineResult:
        """The further starts of the first start ``best`` shared with the worker: its alternatives when it
        converged under the bar (the even-numbered ones there, the first already submitted as
        ``first_job``), its restarts in waves of two when it did not (``starts.alternatives``,
        ``starts.restart``)."""
        c = self.config

        def fit(R: np.ndarray, t: np.ndarray) -> RefineResult:  # a further start, the prior's t still t0
            return self._refine_one(image, K, R, t, info, prior_t=t0)

        def submit(R: np.ndarray, t: np.ndarray) -> int | None:
            return self.pool.submit(K, R, t, info, t0, None)

        def fetch(job: int | None, R: np.ndarray, t: np.ndarray) -> RefineResult | None:
            res = self.pool.result(job, deadline)
            in_time = deadline is None or time.perf_counter() < deadline
            if res is None and not self.pool.alive and in_time:  # the worker died: its start fitted here
                res = fit(R, t)
            return res

        if not best.converged:
            res, n = restart(fit, c, R0, t0, best, one, deadline, submit, fetch)
        elif best.score < c.alternatives_below:
            poses = alternative_poses(R0, t0, c)
            jobs = {0: first_job} | {k: submit(*poses[k]) for k in range(2, len(poses), 2)}
            res, n = alternatives(fit, c, R0, t0, best, one, deadline, jobs, fetch)
        else:
            return best
        return replace(res, starts=1 + n)

    def _refine_one(
        self, image, K, R0, t0, info=None, prior_t=None, deadline=None, extent_px=None, stop=None
    ) -> RefineResult:
        """One start. ``info``: the prior's information matrix about (R0, ``prior_t`` or t0). Past
        ``deadline`` (``time.perf_counter`` seconds), or once ``stop()`` is true, no further iteration
        runs: the result is scored where the fit stands, marked ``out_of_time`` (a frame's budget bounds
        the refinement, not only its restarts)."""
        tp = t0 if prior_t is None else prior_t
        failed = RefineResult(R0, t0, 0.0, 0, False, np.full((6, 6), np.inf), float("nan"), 0)
        if not (np.all(np.isfinite(R0)) and np.all(np.isfinite(t0)) and t0[2] > 0):
            return failed
        levels = self._levels(K, t0, extent_px)
        box = self._roi(R0, t0, K, image.shape, levels)
        if box is None:
            return failed
        pyramid = self._pyramid(image, K, box, levels, R0, t0)
        R, t = R0.copy(), t0.copy()
        its = 0
        late = False
        for lv in levels:
            cache = {}
            finest = lv == levels[-1]  # the profile model where it decides the pose
            R, t, n, late = fit_level(
                self.features, pyramid[lv], R, t, R0, tp, info, cache, deadline, finest, lv - levels[-1], stop
            )
            its += n
            if late:
                break
        L, factor = pyramid[levels[-1]], self.covariance_factor
        res = final_result(self.features, factor, L, R, t, R0, t0, info, cache, its, levels, failed)
        return replace(res, out_of_time=True) if late else res
