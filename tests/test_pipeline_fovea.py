"""The two-pass Estimator (detect wide, estimate close): the fovea camera is placed by the wide pose,
the fovea pose returns to the sensor frame exactly, the passes' agreement check, the deadline's skip.

The network is an oracle (duck-typed FlightModel) that predicts the true corners, with noise, in
whichever camera produced the image it is given: the internal camera for the wide pass, the virtual
camera the Estimator chose for the fovea pass (recorded by wrapping ``Estimator.fovea_camera``)."""

import cv2
import numpy as np
import pytest

from flightpose.core.camera import project
from flightpose.core.geometry import random_rotation, rodrigues_to_matrix
from flightpose.core.intrinsics import SWISSCUBE_K_INT, intrinsics_from_fov, scale_intrinsics
from flightpose.estimate.artifact import FORMAT_VERSION, ArtifactMetadata
from flightpose.estimate.fovea import FoveaConfig, bearing_offset_px
from flightpose.estimate.model import LevelOutput
from flightpose.estimate.pipeline import Estimator

SIZE = (128, 128)
STRIDES = (8, 16, 32)
KP = np.array([[x, y, z] for x in (-50.0, 50.0) for y in (-50.0, 50.0) for z in (-50.0, 50.0)])
DIAMETER = float(np.linalg.norm(np.ptp(KP, axis=0)))
K_SENSOR = intrinsics_from_fov(1024, 1024, 100.0)
K_INT = scale_intrinsics(SWISSCUBE_K_INT, SIZE[0] / 512)


def metadata(fovea: bool) -> ArtifactMetadata:
    return ArtifactMetadata(
        format_version=FORMAT_VERSION,
        object_name="box",
        class_names=["box"],
        keypoints_mm=KP.tolist(),
        diameter_mm=DIAMETER,
        internal_K=K_INT.tolist(),
        input_size=SIZE,
        levels=["P3", "P4", "P5"],
        strides=list(STRIDES),
        reference_sizes=[4.0 * s for s in STRIDES],
        fusion={"objectness_threshold": 0.3, "alpha": 10.0, "lam": 1.0},
        normalization={},
        backbone="oracle",
        train_config={},
        dataset={},
        eval_summary={},
        fovea={"fill": 0.6} if fovea else None,
    )


class OracleModel:
    """Predicts the corners of pose (R, t) in the camera of the current pass, plus pixel noise σ
    (the fovea pass's pose may be replaced by ``fovea_pose`` to make the passes disagree)."""

    def __init__(self, R, t, sigma_wide=0.6, sigma_fovea=0.3, seed=0, fovea=True, wide_score=0.9):
        self.metadata = metadata(fovea)
        self.wide_score = wide_score  # the target's cells' objectness in the wide pass (the fovea's: 0.9)
        self.path = "oracle.onnx"
        self.input_size = SIZE
        self.R, self.t = R, t
        self.sigma = (sigma_wide, sigma_fovea)
        self.rng = np.random.default_rng(seed)
        self.camera = None  # set by the Estimator wrapper before a fovea run
        self.fovea_pose = None
        self.calls = []

    def run(self, image):
        assert image.shape == (SIZE[1], SIZE[0], 3) and image.dtype == np.uint8
        if self.camera is None:
            K, (R, t), sigma = K_INT, (self.R, self.t), self.sigma[0]
        else:
            K, sigma = self.camera.K_v, self.sigma[1]
            R, t = self.camera.pose_to_virtual(*(self.fovea_pose or (self.R, self.t)))
        self.calls.append("fovea" if self.camera is not None else "wide")
        uv = project(KP, R, t, K)
        outs = []
        for k, s in enumerate(STRIDES):
            rows, cols = (SIZE[1] + s - 1) // s, (SIZE[0] + s - 1) // s
            scores = np.full((rows * cols, 1), 0.01, np.float32)
            c = uv.mean(0)
            i, j = int(np.clip(c[1] // s, 0, rows - 1)), int(np.clip(c[0] // s, 0, cols - 1))
            near = [
                (a, b)
                for a in (i - 1, i, i + 1)
                for b in (j - 1, j, j + 1)
                if 0 <= a < rows and 0 <= b < cols
            ]
            visible = 0 <= c[0] < SIZE[0] and 0 <= c[1] < SIZE[1] and np.all(np.asarray(t)[2:] > 0)
            for a, b in near if visible else []:  # a target outside the view is not detected
                scores[a * cols + b, 0] = 0.9 if self.camera is not None else self.wide_score
            corners = uv[None, None] + self.rng.normal(0, sigma, (rows * cols, 1, 8, 2))
            outs.append(LevelOutput(f"P{3 + k}", scores, corners.astype(np.float32)))
        self.camera = None
        return outs

    def prepare_lanes(self):  # FlightModel's: nothing to put side by side here
        pass

    def run_many(self, images):  # FlightModel's, one after another (the turned-view oracle needs the order)
        return [self.run(image) for image in images]

    @staticmethod
    def levels_for_class(outputs, c=0):
        from flightpose.estimate.fusion import LevelPrediction

        return [LevelPrediction(o.scores[:, c], o.corners[:, c]) for o in outputs]


def estimator_for(model, **kw) -> Estimator:
    est = Estimator(model, **kw)
    original = est.fovea_camera

    def spy(t_mm):
        cam = original(t_mm)
        model.camera = cam
        return cam

    est.fovea_camera = spy
    return est


def frame():
    return np.full((1024, 1024, 3), 40, np.uint8)


def errors(est, R, t):
    rot = np.degrees(np.linalg.norm(cv2.Rodrigues(est.R @ R.T)[0]))
    return rot, np.linalg.norm(est.t - t) / np.linalg.norm(t)


def test_fovea_pass_returns_an_exact_sensor_pose_and_beats_the_wide_pass():
    rng = np.random.default_rng(3)
    wide_err, fovea_err = [], []
    for n in range(40):
        R = random_rotation(rng)
        z = rng.uniform(3, 10) * DIAMETER
        t = np.array([rng.uniform(-0.4, 0.4) * z, rng.uniform(-0.4, 0.4) * z, z])
        model = OracleModel(R, t, seed=n)
        est = estimator_for(model)
        assert est.passes == "both"
        pose, record = est.estimate(frame(), K_SENSOR)
        assert model.calls == ["wide"] + ["fovea"] * est.fovea_config.iterations
        assert record.pose_from == "fovea"
        assert pose.ok, pose.status
        assert record.times["fovea_session"] > 0 and record.times["fovea_warp"] > 0
        wide, _ = estimator_for(OracleModel(R, t, seed=n)).estimate(frame(), K_SENSOR, passes="wide")
        wide_err.append(errors(wide, R, t)[1])
        fovea_err.append(errors(pose, R, t)[1])
    # the same pixel noise on a target zoomed to fill the fovea: a far better depth
    assert np.median(fovea_err) < 0.5 * np.median(wide_err), (np.median(fovea_err), np.median(wide_err))


def test_noise_free_fovea_pose_is_the_truth():
    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([400.0, -250.0, 1500.0])
    model = OracleModel(R, t, sigma_wide=0.5, sigma_fovea=0.0)
    pose, _ = estimator_for(model).estimate(frame(), K_SENSOR)
    rot, te = errors(pose, R, t)
    assert rot < 1e-5 and te < 1e-7  # the corners are float32, as the artifact outputs them


def test_disagreeing_passes_give_the_explicit_no_pose_result():
    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([200.0, 100.0, 1200.0])
    model = OracleModel(R, t)
    # "the target" 0.8 d aside (8.7 wide px): in view of the fovea (±0.83 d) but beyond 0.75 of its size
    model.fovea_pose = (R, t + np.array([0.8 * DIAMETER, 0.0, 0.0]))
    pose, record = estimator_for(model).estimate(frame(), K_SENSOR)
    assert pose.status == "passes_disagree" and record.pose_from == "fovea"
    # and agreeing passes stay well under the threshold
    # an attitude the wide pass could not resolve (a 90° flip) is the fovea pass's to correct
    flipped = OracleModel(R, t)
    flipped.fovea_pose = (rodrigues_to_matrix(np.array([0.0, 0.0, np.pi / 2])) @ R, t)
    assert estimator_for(flipped).estimate(frame(), K_SENSOR)[0].ok
    ok_pose, _ = estimator_for(OracleModel(R, t)).estimate(frame(), K_SENSOR)
    wide, _ = estimator_for(OracleModel(R, t)).estimate(frame(), K_SENSOR, passes="wide")
    assert ok_pose.ok and bearing_offset_px(wide, ok_pose, K_INT) < FoveaConfig().max_bearing_px
    # a distance the wide pass got wrong (its corners collapsed) is the fovea pass's to correct
    farther = OracleModel(R, t)
    farther.fovea_pose = (R, t * 1.6)
    assert estimator_for(farther).estimate(frame(), K_SENSOR)[0].ok


def test_deadline_skips_the_fovea_pass_and_marks_the_wide_pose():
    R, t = np.eye(3), np.array([0.0, 0.0, 1000.0])
    model = OracleModel(R, t)
    est = estimator_for(model)
    est.estimate(frame(), K_SENSOR, budget_s=10.0)  # learns what the fovea pass costs
    model.calls.clear()
    pose, record = est.estimate(frame(), K_SENSOR, budget_s=1e-6)
    assert model.calls == ["wide"] and record.fovea_skipped == "deadline" and record.pose_from == "wide"
    assert pose.ok  # the wide pose is answered
    pose, record = est.estimate(frame(), K_SENSOR, budget_s=10.0)
    assert record.pose_from == "fovea" and record.fovea_skipped == ""


def test_wide_only_artifact_refuses_the_fovea_pass():
    model = OracleModel(np.eye(3), np.array([0.0, 0.0, 1000.0]), fovea=False)
    assert Estimator(model).passes == "wide"
    with pytest.raises(ValueError, match="fovea"):
        Estimator(model, passes="both")


def test_a_second_fovea_pass_recentres_on_the_first():
    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([400.0, -250.0, 1500.0])
    model = OracleModel(R, t, sigma_wide=1.0, sigma_fovea=0.0)
    est = estimator_for(model, fovea_config=FoveaConfig(iterations=2))
    pose, record = est.estimate(frame(), K_SENSOR)
    assert model.calls == ["wide", "fovea", "fovea"] and pose.ok
    assert errors(pose, R, t)[1] < 1e-7
    with pytest.raises(ValueError, match="iterations"):
        FoveaConfig(iterations=0)


def test_a_track_prior_places_the_fovea_without_a_wide_pass():
    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([400.0, -250.0, 1500.0])
    model = OracleModel(R, t)
    est = estimator_for(model)
    pose, record = est.estimate(frame(), K_SENSOR, prior_t_mm=t + np.array([20.0, -10.0, 60.0]))
    assert model.calls == ["fovea"] and pose.ok
    assert record.pose_from == "fovea" and record.placed_by == "track" and record.times["session"] == 0.0
    # a prior that points the fovea away from the target finds nothing there: back to the wide pass
    model.calls.clear()
    pose, record = est.estimate(frame(), K_SENSOR, prior_t_mm=np.array([-1500.0, 1500.0, 1500.0]))
    assert model.calls[:2] == ["fovea", "wide"] and record.placed_by == "wide" and pose.ok


def test_the_first_fovea_is_placed_within_the_operating_range():
    """A collapsed wide pass puts a far target 10–30× too far: the first fovea's distance is clamped."""
    est = Estimator(OracleModel(np.eye(3), np.array([0.0, 0.0, 1000.0])))
    d = DIAMETER
    far = est.placement(np.array([30.0, -40.0, 80.0 * d]))
    assert np.linalg.norm(far) == pytest.approx(10.0 * d)
    assert far / np.linalg.norm(far) == pytest.approx(
        np.array([30.0, -40.0, 80.0 * d]) / np.linalg.norm([30.0, -40.0, 80.0 * d])
    )
    near = np.array([0.0, 0.0, 3.0 * d])
    assert est.placement(near) == pytest.approx(near)
    assert np.linalg.norm(est.placement(np.array([0.0, 0.0, 0.2 * d]))) == pytest.approx(d)
    with pytest.raises(ValueError, match="min_distance_d"):
        FoveaConfig(min_distance_d=5.0, max_distance_d=2.0)


def test_a_near_target_may_be_its_own_size_off_the_wide_bearing_but_not_beyond():
    """The gate asks "the same object?": for a near target the wide centre errs by a share of its
    apparent size, far more than the fixed pixel floor (max_bearing_px)."""
    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([30.0, -20.0, 350.0])  # ~2 d: ~38 wide px across
    apparent_px = K_INT[0, 0] * DIAMETER / np.linalg.norm(t)
    for aside_d, same in ((0.5, True), (0.8, False)):  # the fovea view spans ±0.83 d at fill 0.6
        model = OracleModel(R, t)
        model.fovea_pose = (R, t + np.array([aside_d * DIAMETER, 0.0, 0.0]))
        est = estimator_for(model)
        pose, _ = est.estimate(frame(), K_SENSOR)
        wide, _ = estimator_for(OracleModel(R, t)).estimate(frame(), K_SENSOR, passes="wide")
        off = bearing_offset_px(wide, pose, K_INT)
        assert off > FoveaConfig().max_bearing_px  # the fixed floor alone would reject both
        assert (pose.status == "ok") is same, (aside_d, off, apparent_px, pose.status)


class LosesItOnTheSecondFovea(OracleModel):
    """Finds the target in the wide pass and the first fovea pass, sees nothing in the second."""

    def run(self, image):
        second = self.camera is not None and self.calls.count("fovea") == 1
        outs = super().run(image)
        if second:
            outs = [LevelOutput(o.name, np.full_like(o.scores, 0.01), o.corners) for o in outs]
        return outs


def test_a_second_fovea_pass_that_loses_the_target_keeps_the_first():
    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([400.0, -250.0, 1500.0])
    model = LosesItOnTheSecondFovea(R, t, sigma_wide=1.0, sigma_fovea=0.0)
    pose, record = estimator_for(model, fovea_config=FoveaConfig(iterations=2)).estimate(frame(), K_SENSOR)
    assert model.calls == ["wide", "fovea", "fovea"]
    assert pose.ok and record.pose_from == "fovea" and errors(pose, R, t)[1] < 1e-7


class TurnedViewOracle(OracleModel):
    """The oracle for quarter-turned fovea views: it recomputes the unturned view of its camera from
    the sensor frame, finds which ``np.rot90`` turn the image it is given is, and predicts the corners
    in that turned image's pixels (one camera serves all the views of a pass)."""

    def __init__(self, R, t, frame_bgr, **kw):
        super().__init__(R, t, **kw)
        self.frame = frame_bgr
        self.turns = []
        self.pass_camera = None

    def run(self, image):
        if self.camera is not None:
            self.pass_camera = self.camera
        if self.pass_camera is None:  # the wide pass (a frame's first run, before any fovea camera)
            return super().run(image)
        cam = self.pass_camera
        reference = cam.view(self.frame, K_SENSOR)
        k = next(k for k in range(4) if np.array_equal(np.ascontiguousarray(np.rot90(reference, k)), image))
        self.turns.append(k)
        self.camera = cam
        outs = super().run(reference)
        self.camera = None
        turned = []
        for o in outs:
            c = o.corners.astype(np.float64)
            for _ in range(k):  # (x, y) in an image of width w -> (y, w - x) in np.rot90 of it
                c = np.stack([c[..., 1], SIZE[0] - c[..., 0]], axis=-1)
            turned.append(LevelOutput(o.name, o.scores, c.astype(np.float32)))
        return turned


def textured_frame():
    y, x = np.mgrid[0:1024, 0:1024]
    grey = (40 + 60 * np.sin(x / 37.0) + 50 * np.cos(y / 23.0 + x / 91.0)).clip(0, 255).astype(np.uint8)
    return np.dstack([grey, np.roll(grey, 7, 0), np.roll(grey, 13, 1)])


def test_quarter_turned_views_map_back_exactly():
    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([400.0, -250.0, 1500.0])
    img = textured_frame()
    for rotations, turns in ((4, [0, 1, 2, 3]), (2, [0, 2])):
        model = TurnedViewOracle(R, t, img, sigma_wide=0.5, sigma_fovea=0.0)
        est = estimator_for(model, fovea_config=FoveaConfig(iterations=2, rotations=rotations))
        pose, _ = est.estimate(img, K_SENSOR)
        # the first pass runs one view, the final pass every turn
        assert model.turns == [0] + turns, model.turns
        rot, te = errors(pose, R, t)
        assert pose.ok and rot < 1e-5 and te < 1e-7, (rotations, rot, te)
        # every view's corners land on the same pose (a wrong turn back would leave views outliers)
        assert pose.inliers == pose.correspondences, (pose.inliers, pose.correspondences)
        assert sum(pose.cells_per_level) > 10  # each view keeps its own alpha cells


def test_quarter_turned_views_average_independent_corner_noise():
    img = textured_frame()
    rng = np.random.default_rng(5)
    err = {1: [], 4: []}
    for n in range(12):
        R = random_rotation(rng)
        z = rng.uniform(3, 9) * DIAMETER
        t = np.array([rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.3, 0.3) * z, z])
        for rotations in err:
            model = TurnedViewOracle(R, t, img, sigma_fovea=1.0, seed=n)
            est = estimator_for(model, fovea_config=FoveaConfig(iterations=1, rotations=rotations))
            err[rotations].append(errors(est.estimate(img, K_SENSOR)[0], R, t)[1])
    assert np.median(err[4]) < 0.8 * np.median(err[1]), {k: np.median(v) for k, v in err.items()}


def test_rotation_views_are_validated():
    with pytest.raises(ValueError, match="rotations"):
        FoveaConfig(rotations=3)


def test_a_wide_pass_without_a_pose_places_the_fovea_by_its_most_confident_cell():
    """Confident wide cells whose corners do not make one rigid box (too_few_inliers, as near and
    truncated targets give): the best cell's own pose points the fovea; without the fallback, none."""
    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([150.0, -100.0, 1.4 * DIAMETER])
    for seed in range(5):
        model = OracleModel(R, t, sigma_wide=25.0, sigma_fovea=0.3, seed=seed)
        est = estimator_for(model)
        wide, _ = est.estimate(frame(), K_SENSOR, passes="wide")
        assert wide.status == "too_few_inliers", wide.status
        pose, record = est.estimate(frame(), K_SENSOR)
        assert pose.ok, pose.status
        assert record.wide_status == "too_few_inliers" and record.pose_from == "fovea"
        assert record.placed_by == "wide" and record.fovea_skipped == ""
        assert errors(pose, R, t)[1] < 0.02
        off = estimator_for(
            OracleModel(R, t, sigma_wide=25.0, seed=seed), fovea_config=FoveaConfig(cell_fallback=False)
        )
        pose, record = off.estimate(frame(), K_SENSOR)
        assert pose.status == "too_few_inliers" and record.fovea_skipped == "no_wide_pose"
    # a cell below the fallback's confidence (the oracle's cells score 0.9) places nothing
    unsure = estimator_for(
        OracleModel(R, t, sigma_wide=25.0), fovea_config=FoveaConfig(cell_fallback_min_score=0.95)
    )
    pose, record = unsure.estimate(frame(), K_SENSOR)
    assert pose.status == "too_few_inliers" and record.fovea_skipped == "no_wide_pose"


def test_a_far_target_the_wide_pass_scores_under_the_threshold_is_looked_for_by_its_faint_cell():
    """A far target whose wide cells all score under the objectness threshold (fusion: no_target) is
    looked for by the fovea at its most confident cell's bearing, when that cell reaches
    ``faint_cell_min_score``; the pose stands only where the refinement converged on it. A wide pass
    with nothing that confident, or with the search off, places nothing."""
    from flightpose.refine.config import RefineConfig, RefineResult

    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([250.0, -180.0, 8.5 * DIAMETER])
    est = estimator_for(OracleModel(R, t, wide_score=0.25))
    wide, _ = est.estimate(frame(), K_SENSOR, passes="wide")
    assert wide.status == "no_target"
    pose, record = est._estimate(frame(), K_SENSOR, None, None, None, None)  # the network's answer
    assert pose.ok and record.faint_cell and record.pose_from == "fovea" and record.placed_by == "wide"
    assert errors(pose, R, t)[1] < 0.02
    # no refinement to confirm it (this oracle's artifact has no mesh): no pose
    pose, record = est.estimate(frame(), K_SENSOR)
    assert pose.status == "no_target" and record.faint_cell

    class Converges:  # a refinement that confirms the pose it is given
        config = RefineConfig()

        def refine(self, image, K, R0, t0, covariance=None, deadline=None):
            return RefineResult(R0, t0, 0.9, 100, True, np.eye(6), 0.3, 4)

    est.refiner = Converges()
    pose, record = est.estimate(frame(), K_SENSOR)
    assert pose.ok and record.faint_cell and record.pose_from == "refined"
    for config in (FoveaConfig(faint_cell_min_score=None), FoveaConfig(faint_cell_min_score=0.3)):
        pose, record = estimator_for(OracleModel(R, t, wide_score=0.25), fovea_config=config).estimate(
            frame(), K_SENSOR
        )
        assert pose.status == "no_target" and record.fovea_skipped == "no_wide_pose"
    pose, record = estimator_for(OracleModel(R, t, wide_score=0.01)).estimate(frame(), K_SENSOR)
    assert pose.status == "no_target" and record.fovea_skipped == "no_wide_pose" and not record.faint_cell
    with pytest.raises(ValueError, match="faint_cell_min_score"):
        FoveaConfig(faint_cell_min_score=1.5)


def test_the_best_cell_position_is_its_bearing_and_apparent_size():
    from flightpose.estimate.fovea import best_cell_position
    from flightpose.estimate.fusion import LevelPrediction

    rng = np.random.default_rng(5)
    ratios = []
    for _ in range(200):
        R = random_rotation(rng)
        t = np.array([rng.uniform(-300, 300), rng.uniform(-300, 300), rng.uniform(2, 9) * DIAMETER])
        uv = project(KP, R, t, K_INT)
        good = LevelPrediction(np.array([0.2, 0.95]), np.stack([uv + 7.0, uv]))
        worse = LevelPrediction(np.array([0.9]), (uv + 30.0)[None])
        found = best_cell_position([worse, good], KP, K_INT, 0.3)
        # the bearing of the corners' centroid: the box centre's, to a tenth of its size off the axis
        assert bearing_offset_px(found, t, K_INT) < 0.1 * K_INT[0, 0] * DIAMETER / t[2]
        ratios.append(np.linalg.norm(found) / np.linalg.norm(t))
    # the distance from the apparent size: unbiased over attitudes, within the fovea's zoom tolerance
    assert abs(np.median(ratios) - 1.0) < 0.05 and 0.75 < min(ratios) and max(ratios) < 1.3, (
        np.median(ratios),
        min(ratios),
        max(ratios),
    )
    # nothing above the threshold, or corners that are not numbers: no position
    assert best_cell_position([worse, good], KP, K_INT, 0.96) is None
    nan = LevelPrediction(np.array([0.99]), np.full((1, 8, 2), np.nan))
    assert best_cell_position([nan, good], KP, K_INT, 0.3) is None


def test_a_near_fovea_shrinks_its_fill_so_the_nearest_corners_keep_their_size():
    est = Estimator(OracleModel(np.eye(3), np.array([0.0, 0.0, 1000.0])))
    fc, d = est.fovea_config, DIAMETER
    assert fc.perspective_depth_d == 4.0  # the artifact's (an artifact without the key: 4.0)
    # beyond the reference distance: the artifact's fill
    for z in (4.0, 6.5, 10.0, 30.0):
        assert est.fovea_fill(np.array([0.0, 0.0, z * d])) == pytest.approx(fc.fill)

    # nearer: the nearest corner's apparent size f·(d/2)/(Z − d/2) is the one at the reference distance
    def nearest_corner_px(z):
        fill = est.fovea_fill(np.array([0.3 * d, 0.0, z * d]) / np.linalg.norm([0.3, 0.0, z]) * z)
        return fill * SIZE[0] * z / 2.0 / (z - 0.5)  # f_v = fill·w·Z/d, times (d/2)/(Z − d/2)

    for z in (1.0, 1.5, 2.5, 3.9):
        assert nearest_corner_px(z) == pytest.approx(nearest_corner_px(4.0))
    # never below the operating range's nearest distance; off: constant
    assert est.fovea_fill(np.array([0.0, 0.0, 0.3 * d])) == pytest.approx(
        est.fovea_fill(np.array([0.0, 0.0, d]))
    )
    flat = Estimator(
        OracleModel(np.eye(3), np.array([0.0, 0.0, 1000.0])),
        fovea_config=FoveaConfig(perspective_depth_d=0.0),
    )
    assert flat.fovea_fill(np.array([0.0, 0.0, d])) == flat.fovea_config.fill
    with pytest.raises(ValueError, match="perspective_depth_d"):
        FoveaConfig(perspective_depth_d=0.4)


def test_the_fovea_follows_the_perspective_rule_its_artifact_was_trained_with():
    """flightpose.fovea.perspective_depth_d is the training's rule, and the runtime's default follows it."""
    from flightpose.estimate.artifact import FoveaSpec

    assert FoveaSpec(fill=0.6).perspective_depth_d == 4.0  # written before the key: served at 4 d
    assert FoveaSpec(fill=0.6, perspective_depth_d=0.0).perspective_depth_d == 0.0
    with pytest.raises(ValueError, match="perspective_depth_d"):
        FoveaSpec(fill=0.6, perspective_depth_d=0.3)
    model = OracleModel(np.eye(3), np.array([0.0, 0.0, 1000.0]))
    spec = model.metadata.fovea.model_copy(update={"perspective_depth_d": 2.5})
    model.metadata = model.metadata.model_copy(update={"fovea": spec})
    assert Estimator(model).fovea_config.perspective_depth_d == 2.5
    assert (
        Estimator(model, fovea_config=FoveaConfig(perspective_depth_d=0.0)).fovea_config.perspective_depth_d
        == 0.0
    )


def test_a_fovea_pose_beside_or_behind_the_sensor_is_no_pose_and_places_nothing():
    """A virtual camera turned far off the axis can fit a box in front of itself but behind the sensor
    (found on validation: t_z = −2 mm); that is no pose — not a place for the next fovea (which would
    raise) — and a track predicted behind the sensor leaves the frame to the wide pass."""
    from flightpose.core.camera import virtual_camera
    from flightpose.estimate.fusion import PoseEstimate

    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([400.0, -250.0, 1500.0])
    model = OracleModel(R, t)
    est = estimator_for(model)
    cam = virtual_camera(np.array([1500.0, 0.0, 300.0]), DIAMETER, SIZE, 0.6)  # ~79° off the axis
    behind = cam.R_v @ np.array([900.0, 50.0, -20.0])  # its coordinates in the virtual camera
    assert behind[2] > 0  # in front of the virtual camera
    pose = est.fovea_to_sensor(PoseEstimate("ok", R, behind, covariance=np.eye(6)), cam, K_SENSOR)
    assert pose.status == "pnp_failed"
    ahead = cam.R_v @ np.array([900.0, 50.0, 200.0])
    assert est.fovea_to_sensor(PoseEstimate("ok", R, ahead, covariance=np.eye(6)), cam, K_SENSOR).ok
    model.calls.clear()
    pose, record = est.estimate(frame(), K_SENSOR, prior_t_mm=np.array([100.0, 100.0, -5.0]))
    assert model.calls[0] == "wide" and record.placed_by == "wide" and pose.ok
