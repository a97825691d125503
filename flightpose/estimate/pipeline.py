"""One frame through the flight pipeline: detect wide, estimate close.

The wide pass warps the whole sensor frame to the network's internal camera, runs the network and
fuses its levels into a first pose. When the artifact was trained for it (``metadata.fovea``), the
fovea pass points a virtual camera at that pose (``flightpose.core.camera.virtual_camera``), resamples the
raw frame so the target fills the same-size input, runs the *same* network again, fuses in the virtual
camera and turns the pose back to the sensor frame exactly. The fovea pose is the answer; the passes
must see the target in the same direction (``FoveaConfig.max_bearing_px`` / ``max_bearing_diameters``),
or the frame gets the explicit ``passes_disagree`` result. A frame whose deadline leaves no room for
the fovea pass gets the wide pose, marked. The fovea pass's settings and its placement geometry (the
cell fallback, the bearing test, the quarter-turn views) are ``flightpose.estimate.fovea``'s.

Then, when the artifact carries the target's mesh (``metadata.refine``), the answer is refined against
the full-resolution frame (``flightpose.refine.refiner``: the mesh's silhouette aligned to the image's edges).
A refinement that converges gives the pose (``pose_from`` "refined", its own covariance); one that
does not keeps the network's pose (``refine_skipped`` "not_converged"), and a deadline that cannot
afford it skips it (``refine_skipped`` "deadline"); its restarts along range run only while the
frame's deadline leaves the time its first start took. Every pose says which path produced it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Literal

import cv2
import numpy as np

from flightpose.core.camera import VirtualCamera, internal_warp, perspective_fill, virtual_camera, warp_image
from flightpose.core.intrinsics import validate_intrinsics
from flightpose.estimate.artifact import CovarianceCalibration
from flightpose.estimate.detection import NoTargetRule, apply_rule, no_target
from flightpose.estimate.fovea import (
    FoveaConfig,
    bearing_offset_px,
    best_cell_position,
    in_front,
    unrotate_quarter_turns,
)
from flightpose.estimate.fusion import FusionConfig, LevelPrediction, PoseEstimate, fuse, to_sensor
from flightpose.estimate.model import FlightModel
from flightpose.estimate.record import FOVEA_STAGES, FrameRecord
from flightpose.refine.config import RefineConfig
from flightpose.refine.refiner import Refiner

Passes = Literal["wide", "fovea", "both"]
PASSES: tuple[str, ...] = ("wide", "fovea", "both")


@dataclass
class RunningCost:
    """A stage's running mean cost (~20-frame exponential memory). A stage skipped for the deadline
    is not measured, so its estimate also decays on every skip (``skipped``): a cost learnt while the
    computer was loaded does not keep the stage off for ever once the load is gone — after ~7 skips
    in a row the estimate has halved, the stage runs again and is measured anew."""

    mean: float = 0.0
    n: int = 0
    decay: float = 0.9

    def add(self, seconds: float) -> None:
        self.n += 1
        self.mean += (seconds - self.mean) / min(self.n, 20)

    def skipped(self) -> None:
        self.mean *= self.decay

    def affordable(self, left_s: float | None, margin: float) -> bool:
        """Whether ``left_s`` seconds afford the stage (always without a budget); counts a skip."""
        if left_s is None or left_s >= margin * self.mean:
            return True
        self.skipped()
        return False


class Estimator:
    """The per-frame path shared by `serve`, `eval`, `bench` and `replay`."""

    def __init__(
        self,
        model: FlightModel,
        fusion_config: FusionConfig | None = None,
        class_index: int = 0,
        passes: Passes | None = None,
        fovea_config: FoveaConfig | None = None,
        no_target_rule: NoTargetRule | None | str = "artifact",
        covariance_calibration: CovarianceCalibration | None | str = "artifact",
        refine: bool | None = None,
        refine_config: RefineConfig | None = None,
        refine_pool: bool = False,
    ):
        self.model = model
        m = model.metadata
        self.config = fusion_config or FusionConfig(
            objectness_threshold=m.fusion.objectness_threshold, alpha=m.fusion.alpha, lam=m.fusion.lam
        )
        self.K_int = m.K_int
        self.keypoints = m.keypoints
        self.diameter = float(m.diameter_mm)
        self.reference_sizes = tuple(m.reference_sizes)
        self.class_index = class_index
        self.trained_for_fovea = m.fovea is not None
        self.passes: str = passes or ("both" if self.trained_for_fovea else "wide")
        if self.passes not in PASSES:
            raise ValueError(f"passes: expected one of {list(PASSES)}, found {self.passes!r}")
        if self.passes != "wide" and not self.trained_for_fovea:
            raise ValueError(
                f"passes: {self.passes!r} needs a model trained for the fovea pass; "
                f"{model.path} has no 'flightpose.fovea' metadata (use passes='wide')"
            )
        self.fovea_config = self._resolved_fovea(fovea_config or FoveaConfig())
        if self.fovea_config.rotations > 1:  # the views run side by side (FlightModel.run_many)
            model.prepare_lanes()
        self.fovea_cost = RunningCost()
        # the calibrated no-target decision the shipping step fitted (flightpose.estimate.detection); None: off
        self.no_target_rule = (
            NoTargetRule.from_metadata(m) if no_target_rule == "artifact" else no_target_rule
        )
        # the calibrated covariance the shipping step fitted (flightpose.estimate.artifact); None: fusion's own
        self.covariance_calibration = (
            m.covariance if covariance_calibration == "artifact" else covariance_calibration
        )
        self._warp_cache: tuple[bytes, np.ndarray] | None = None
        self.refiner = self._make_refiner(refine, refine_config)
        if refine_pool and self.refiner is not None:  # a network start's alternatives on a second core
            self.refiner.pool = _start_pool(self.refiner)
        self.refine_cost = RunningCost()

    def close(self) -> None:
        """Stop what the estimator started beside this process (the refinement's start pool)."""
        if self.refiner is not None and self.refiner.pool is not None:
            self.refiner.pool.close()
            self.refiner.pool = None

    def _resolved_fovea(self, fc: FoveaConfig) -> FoveaConfig:
        """``fc`` with what it leaves open (None) taken from the artifact's ``fovea`` metadata (the
        defaults of an artifact without one), its quarter-turn views checked against the input size."""
        model, m = self.model, self.model.metadata
        fill = fc.fill if fc.fill is not None else (m.fovea.fill if m.fovea else 0.6)
        its = fc.iterations if fc.iterations is not None else (m.fovea.iterations if m.fovea else 1)
        rot = fc.rotations if fc.rotations is not None else (m.fovea.rotations if m.fovea else 1)
        w, h = model.input_size
        if rot == 4 and w != h:
            raise ValueError(f"rotations: 4 quarter-turn views need a square input, found {w}x{h}")
        depth = fc.perspective_depth_d
        if depth is None:
            depth = m.fovea.perspective_depth_d if m.fovea else 0.0
        return replace(fc, fill=fill, iterations=its, rotations=rot, perspective_depth_d=depth)

    def _make_refiner(self, refine: bool | None, refine_config: RefineConfig | None) -> Refiner | None:
        """Model-based refinement (flightpose.refine.refiner): None follows the artifact (its mesh, and
        whether the shipping step enabled it); True needs the artifact's mesh."""
        spec = self.model.metadata.refine
        if refine and spec is None:
            raise ValueError(f"refine: {self.model.path} carries no 'flightpose.refine' mesh to refine with")
        if spec is None or not (refine if refine is not None else spec.enabled):
            return None
        return Refiner.from_spec(spec, refine_config)

    # ---- the wide pass ---------------------------------------------------------------------------
    def warp(self, image: np.ndarray, K_sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = np.asarray(K_sensor, dtype=np.float64).tobytes()
        if self._warp_cache is None or self._warp_cache[0] != key:  # one camera: check and compute M once
            self._warp_cache = (key, internal_warp(validate_intrinsics(K_sensor), self.K_int))
        M = self._warp_cache[1]
        return warp_image(_bgr(image), M, self.model.input_size), M

    def _fuse(
        self, preds: list[LevelPrediction], K: np.ndarray, levels: list[int] | None, views: int = 1
    ) -> PoseEstimate:
        """Fuse a pass's per-level predictions (merged over ``views`` turned views: each view keeps
        its own α cells)."""
        refs = self.reference_sizes
        if levels is not None:
            preds, refs = [preds[k] for k in levels], [refs[k] for k in levels]
        config = self.config if views == 1 else replace(self.config, alpha=self.config.alpha * views)
        return fuse(preds, self.keypoints, K, refs, config)

    # ---- the fovea pass --------------------------------------------------------------------------
    def fovea_camera(self, t_mm: np.ndarray) -> VirtualCamera:
        """The virtual camera pointed at a target estimated at ``t_mm`` (sensor frame)."""
        return virtual_camera(t_mm, self.diameter, self.model.input_size, self.fovea_fill(t_mm))

    def fovea_fill(self, t_mm: np.ndarray) -> float:
        """The fill of a fovea placed at ``t_mm``: the configured one, shrunk for perspective nearer than
        ``perspective_depth_d`` (FoveaConfig)."""
        fc = self.fovea_config
        z = float(np.linalg.norm(t_mm)) / self.diameter
        return perspective_fill(fc.fill, z, fc.perspective_depth_d or None, fc.min_distance_d)

    def placement(self, t_mm: np.ndarray) -> np.ndarray:
        """Where the first fovea looks: the estimate's direction, its distance clamped to the range."""
        t = np.asarray(t_mm, np.float64)
        fc, d = self.fovea_config, self.diameter
        dist = float(np.linalg.norm(t))
        return t * (np.clip(dist, fc.min_distance_d * d, fc.max_distance_d * d) / dist)

    def fovea_to_sensor(self, est: PoseEstimate, cam: VirtualCamera, K_sensor: np.ndarray) -> PoseEstimate:
        """A pose fused in the virtual camera, in the sensor camera (exact: only the camera turned)."""
        if not est.ok:
            return est
        R, t = cam.pose_to_sensor(est.R, est.t)
        if not in_front(t):
            # in front of the virtual camera but not of the sensor: a virtual camera turned far off the
            # axis (placed by a wrong cue) let PnP fit a box beside or behind the sensor — no pose, and
            # no place to put the next fovea (measured on a validation frame: t_z = −2 mm)
            return replace(est, status="pnp_failed")
        return replace(
            est,
            R=R,
            t=t,
            covariance=cam.covariance_to_sensor(est.covariance),
            reprojection_rms_px=est.reprojection_rms_px * float(K_sensor[0, 0]) / float(cam.K_v[0, 0]),
        )

    def calibrated(self, est: PoseEstimate) -> PoseEstimate:
        """A sensor-frame pose with the artifact's covariance calibration applied (once, where each pass
        produces its pose, so before the no-target rule); unchanged without one or without a pose."""
        if self.covariance_calibration is None or not est.ok:
            return est
        return replace(est, covariance=self.covariance_calibration.apply(est.covariance))

    def estimate(
        self,
        image: np.ndarray,
        K_sensor: np.ndarray,
        levels: list[int] | None = None,
        passes: Passes | None = None,
        budget_s: float | None = None,
        prior_t_mm: np.ndarray | None = None,
        answer: bool = True,
    ) -> tuple[PoseEstimate, FrameRecord]:
        """Pose of the target in the sensor camera for one BGR (or mono) image and its intrinsics, and
        the frame's record (its path and stage times). ``answer``: the pose as answered, its covariance
        the answer's (:meth:`answered`); False: the fit's own, as a pose filter fuses it (the stream loop,
        the detector beside it).

        ``levels`` restricts fusion to those pyramid levels (the paper's per-level ablation): the
        quotas are then shared among those levels alone, so one level gets all α cells. ``passes``
        overrides the estimator's default; ``budget_s`` is the time left for this call: the fovea pass
        is skipped (``record.fovea_skipped = "deadline"``) when the wide pass leaves too little of it.
        ``prior_t_mm`` (a confident track's predicted position, sensor frame) places the fovea without
        a wide pass; if the fovea pass then finds no pose, the frame falls back to the wide pass.
        The artifact's no-target rule decides the network's answers (not applied to per-level ablations).
        """
        started = time.perf_counter()
        est, record = self._estimate(image, K_sensor, levels, passes, budget_s, prior_t_mm)
        if levels is not None:  # a per-level ablation is the network's alone
            return est, record
        est = apply_rule(self.no_target_rule, est)
        if self.refiner is not None and est.ok:
            left = None if budget_s is None else budget_s - (time.perf_counter() - started)
            est = self.refined(image, K_sensor, est, record, left)
            if self.no_target_rule is not None and self.no_target_rule.confirms:
                unchecked = record.refine_skipped == "deadline"  # no time to look at the edges
                est = self.no_target_rule.confirm(est, record.edge_score, unchecked)
        if est.ok and record.faint_cell and record.pose_from != "refined":
            # a pose the faint-cell search found stands on its edges alone: no converged refinement
            # (none, skipped, or not converged), no pose (FoveaConfig.faint_cell_min_score)
            est = no_target(est)
        return (self.answered(est, record) if answer else est), record

    def answered(self, est: PoseEstimate, record: FrameRecord) -> PoseEstimate:
        """``est`` as it is answered: a refined pose (``record.pose_from`` "refined") scoring under
        ``RefineConfig.answer_inflation_below`` with its covariance inflated by
        ``((1 − score) / (1 − below)) ** answer_inflation_power`` (a fit meeting fewer of its edges is more
        often a self-consistent wrong one than its residuals say), and a fit from a filter's prediction
        (``refine_start`` "track") whose innovation against it (``record.track_result.nis``) exceeds
        ``RefineConfig.answer_inflation_nis`` inflated by NIS / that; any other answer as it is. What a filter
        fuses is the fit's own covariance: the stream loop calls this on its answers only."""
        c = None if self.refiner is None else self.refiner.config
        score = float(record.refine_score)
        if c is None or not est.ok or record.pose_from != "refined":
            return est
        factor = 1.0
        if c.answer_inflation_below is not None and np.isfinite(score) and score < c.answer_inflation_below:
            factor = ((1.0 - score) / (1.0 - c.answer_inflation_below)) ** c.answer_inflation_power
        dof, r = c.answer_inflation_nis, record.track_result
        if (
            dof is not None
            and record.refine_start == "track"
            and r is not None
            and np.isfinite(r.nis)
            and r.nis > dof
        ):
            factor *= r.nis / dof
        if factor == 1.0:
            return est
        return replace(est, covariance=np.asarray(est.covariance, np.float64) * factor)

    def refine_from_prior(
        self,
        image,
        K_sensor,
        prior_pose,
        budget_s=None,
        *,
        min_score: float,
        failed=None,
        alternatives=False,
        alternatives_s: float | None = None,
    ):
        """(estimate, record, the refinement's result) of the refinement started from a track's
        prediction ``prior_pose`` = (R, t mm, 6×6 covariance over (rad, mm); weighed as ``Refiner.track_prior``)
        with no network pass (``refine_start`` "track"; what the filter fuses of it is the result's edges alone:
        ``flightpose.loop.flight_loop``), or None when it did not hold the target: not converged, or a
        score under ``min_score``. ``failed``: a FrameRecord that receives the attempt's time and score
        when it returns None. ``alternatives``: a fit that holds with a middling score is tried again
        from the refinement's alternative starts (``flightpose.refine.starts``) while the budget allows,
        and within ``alternatives_s`` of the refinement's start where given (the camera's period)."""
        R0, t0, cov0 = (np.asarray(v, np.float64) for v in prior_pose)
        if not (np.all(np.isfinite(R0)) and np.all(np.isfinite(t0)) and in_front(t0)):
            return None
        cov0 = self.refiner.track_prior(t0, cov0)  # the range no surer than the edges allow (idempotent)
        # a grey frame (the loop decodes tracked JPEGs to grey against black space) is refined as it is;
        # a colour frame against the Earth is read along its band's colour contrast (Refiner.wants_colour)
        K = np.asarray(K_sensor, dtype=np.float64).reshape(3, 3)
        record = FrameRecord(refine_start="track", placed_by="track", refine_from=(R0, t0))
        t_start = time.perf_counter()
        deadline = None if budget_s is None else t_start + budget_s
        # one start: a track the refinement does not hold at once is handed to the network (the
        # range hypotheses would cost up to 5 starts on the frames that then run the network too)
        # its pyramid only as coarse as the prediction's covariance needs (at 60 Hz: full resolution)
        res = self.refiner.refine(
            image,
            K,
            R0,
            t0,
            cov0,
            deadline=deadline,
            restarts=False,
            sized_by_prior=True,
            prior_rotation_scale=self.refiner.config.track_prior_rotation_scale,
            try_alternatives=bool(alternatives),
            further_by=None if alternatives_s is None else t_start + alternatives_s,
        )
        record.times["refine"] = time.perf_counter() - t_start
        record.refine_score, record.refine_points, record.refine_starts = res.score, res.points, res.starts
        self.refine_cost.add(record.times["refine"])
        if not (res.converged and res.score >= min_score):
            if failed is not None:
                failed.times["refine"] = record.times["refine"]
                failed.refine_score, failed.refine_points = res.score, res.points
                failed.refine_starts = res.starts
                failed.refine_start = "track"
                failed.refine_skipped = res.skipped or ("deadline" if res.out_of_time else "not_converged")
            return None
        record.pose_from = "refined"
        est = PoseEstimate("ok", res.R, res.t, covariance=res.covariance, reprojection_rms_px=res.rms_px)
        return est, record, res

    def refined(
        self, image: np.ndarray, K_sensor: np.ndarray, est: PoseEstimate, record: FrameRecord, left_s=None
    ) -> PoseEstimate:
        """The network's pose ``est`` refined against the full frame (``record`` records the stage): the
        refined pose with its covariance when the refinement converged, else ``est`` unchanged."""
        record.refine_start = record.pose_from
        if not self.refine_cost.affordable(left_s, self.fovea_config.deadline_margin):
            record.refine_skipped = "deadline"
            return est
        record.refine_from = (est.R, est.t)
        t0 = time.perf_counter()
        deadline = None if left_s is None else t0 + left_s
        res = self.refiner.refine(image, K_sensor, est.R, est.t, est.covariance, deadline=deadline)
        record.times["refine"] = time.perf_counter() - t0
        self.refine_cost.add(record.times["refine"])
        record.refine_score, record.refine_points, record.refine_starts = res.score, res.points, res.starts
        if not res.converged:  # a fit the deadline stopped is the deadline's, not the fit's, verdict
            record.refine_skipped = res.skipped or ("deadline" if res.out_of_time else "not_converged")
            return est
        record.pose_from = "refined"
        record.refine_alternative = res.alternative
        record.refine_turned = res.turned
        return replace(est, R=res.R, t=res.t, covariance=res.covariance, reprojection_rms_px=res.rms_px)

    def _estimate(self, image, K_sensor, levels, passes, budget_s, prior_t_mm):
        passes = passes or self.passes
        image = _bgr(image)  # once: a mono frame is then not converted again by every pass
        K_sensor = np.asarray(K_sensor, dtype=np.float64).reshape(3, 3)
        record = FrameRecord()
        # a track predicted behind the sensor places nothing: the wide pass looks
        if prior_t_mm is not None and in_front(prior_t_mm) and passes != "wide":
            close = self._track_placed(image, K_sensor, prior_t_mm, levels, record)
            if close is not None:
                return close, record
        t0 = time.perf_counter()
        internal, M = self.warp(image, K_sensor)
        t1 = time.perf_counter()
        outputs = self.model.run(internal)
        t2 = time.perf_counter()
        preds = self.model.levels_for_class(outputs, self.class_index)
        wide = to_sensor(self._fuse(preds, self.K_int, levels), M, self.K_int, K_sensor, self.keypoints)
        wide = self.calibrated(wide)
        t3 = time.perf_counter()
        record.times.update(warp=t1 - t0, session=t2 - t1, fusion=t3 - t2)
        record.wide_status = wide.status
        if passes == "wide":
            return wide, record
        cue = wide.t if wide.ok else None
        floor = None if cue is not None else self._cell_floor(wide.status)
        if floor is not None:  # no wide pose: the most confident cell places the fovea
            cells = preds if levels is None else [preds[k] for k in levels]
            cue = best_cell_position(cells, self.keypoints, self.K_int, floor)
            record.faint_cell = cue is not None and wide.status == "no_target"
        if cue is None:
            record.fovea_skipped = "no_wide_pose"
            return wide, record
        left = None if budget_s is None else budget_s - (t3 - t0)
        if not self.fovea_cost.affordable(left, self.fovea_config.deadline_margin):
            record.fovea_skipped = "deadline"
            return wide, record
        n_passes = self.fovea_config.iterations
        close, ft = self.estimate_fovea(image, K_sensor, self.placement(cue), levels, final=n_passes == 1)
        for i in range(n_passes - 1):
            if not close.ok:
                break
            again, more = self.estimate_fovea(image, K_sensor, close.t, levels, final=i == n_passes - 2)
            ft = tuple(a + b for a, b in zip(ft, more, strict=True))
            if not again.ok:  # a re-zoom that loses the target keeps the pass that found it
                break
            close = again
        record.times.update(zip(FOVEA_STAGES, ft, strict=True))
        self.fovea_cost.add(sum(ft))
        record.pose_from, record.placed_by = "fovea", "wide"
        if passes == "fovea" or not close.ok:
            return close, record
        if not self.same_target(cue, close):
            return replace(close, status="passes_disagree"), record
        return close, record

    def _track_placed(self, image, K_sensor, prior_t_mm, levels, record: FrameRecord) -> PoseEstimate | None:
        """The fovea pass placed at a track's predicted position, without a wide pass (its stages in
        ``record``), or None where it found no pose the no-target rule lets through: the frame then
        falls back to the wide pass."""
        close, ft = self.estimate_fovea(
            image, K_sensor, np.asarray(prior_t_mm, np.float64), levels, final=True
        )
        if levels is None:  # a track-placed fovea pose the rule rejects falls back to the wide pass
            close = apply_rule(self.no_target_rule, close)
        if not close.ok:
            return None
        record.times.update(zip(FOVEA_STAGES, ft, strict=True))
        record.pose_from, record.placed_by = "fovea", "track"
        self.fovea_cost.add(sum(ft))
        return close

    def _cell_floor(self, wide_status: str) -> float | None:
        """The objectness the wide pass's most confident cell needs to place the fovea when the pass gave
        no pose of status ``wide_status``: the cell fallback's where its levels gave none (too_few_inliers,
        pnp_failed), the faint-cell search's where no cell reached the threshold (no_target); None where
        no cell places it."""
        fc = self.fovea_config
        if fc.cell_fallback and wide_status in ("too_few_inliers", "pnp_failed"):
            return max(self.config.objectness_threshold, fc.cell_fallback_min_score)
        if fc.faint_cell_min_score is not None and wide_status == "no_target":
            return fc.faint_cell_min_score
        return None

    def same_target(self, wide: PoseEstimate | np.ndarray, close: PoseEstimate) -> bool:
        """Whether the fovea pose is the target the wide pass saw (its pose, or the position its most
        confident cell gave): their bearings within the larger of ``max_bearing_px`` and
        ``max_bearing_diameters`` of the target's apparent size (wide input px)."""
        off = bearing_offset_px(wide, close, self.K_int)
        if not np.isfinite(off):
            return False
        fc = self.fovea_config
        apparent_px = float(self.K_int[0, 0]) * self.diameter / float(np.linalg.norm(close.t))
        return off <= max(fc.max_bearing_px, fc.max_bearing_diameters * apparent_px)

    def estimate_fovea(
        self,
        image: np.ndarray,
        K_sensor: np.ndarray,
        t_mm: np.ndarray,
        levels: list[int] | None = None,
        final: bool = True,
    ) -> tuple[PoseEstimate, tuple[float, float, float]]:
        """The fovea pass alone around a target estimate (the wide pose, or a tracker's prediction);
        the ``final`` pass of a frame runs its ``rotations`` quarter-turn views."""
        t0 = time.perf_counter()
        cam = self.fovea_camera(t_mm)
        view = cam.view(_bgr(image), K_sensor)
        t1 = time.perf_counter()
        views = self.fovea_config.rotations if final else 1
        if views == 1:
            preds = self.model.levels_for_class(self.model.run(view), self.class_index)
        else:
            preds = self._turned_levels(view, views)
        t2 = time.perf_counter()
        fused = self._fuse(preds, cam.K_v, levels, views)
        est = self.calibrated(self.fovea_to_sensor(fused, cam, K_sensor))
        t3 = time.perf_counter()
        return est, (t1 - t0, t2 - t1, t3 - t2)

    def _turned_levels(self, view: np.ndarray, views: int) -> list[LevelPrediction]:
        """Per level, the cells of ``view`` run turned by each of ``views`` evenly spaced quarter
        turns, their corners mapped back to ``view``'s pixels (scores and corners concatenated)."""
        size = self.model.input_size
        turns = range(0, 4, 4 // views)
        images = [np.ascontiguousarray(np.rot90(view, k)) if k else view for k in turns]
        outputs = self.model.run_many(images)
        per_view = []
        for k, out in zip(turns, outputs, strict=True):
            preds = self.model.levels_for_class(out, self.class_index)
            per_view.append(
                [LevelPrediction(p.scores, unrotate_quarter_turns(p.corners, k, size)) for p in preds]
            )
        return [
            LevelPrediction(
                np.concatenate([p.scores for p in level]), np.concatenate([p.corners for p in level])
            )
            for level in zip(*per_view, strict=True)
        ]

    def estimate_outputs(self, image: np.ndarray, K_sensor: np.ndarray):
        """The raw network outputs and the warp, for callers that fuse several ways (per-level eval)."""
        internal, M = self.warp(image, K_sensor)
        return self.model.run(internal), M


def _start_pool(refiner: Refiner):
    """The refiner's worker process (``flightpose.refine.pool.StartPool``), or None when it does not
    come up (the refiner then fits every start itself)."""
    from flightpose.refine.pool import StartPool

    pool = StartPool(refiner)
    if pool.alive:
        return pool
    pool.close()
    return None


def _bgr(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image
