"""Acquisition and tracking (flightpose.loop.flight_loop) with the detector beside it (flightpose.loop.detector),
and the filter's retrodiction of late measurements (Tracker.update_late)."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flightpose.core.geometry import rodrigues_to_matrix
from flightpose.estimate.fusion import PoseEstimate
from flightpose.estimate.pipeline import Estimator, RunningCost
from flightpose.estimate.record import FrameRecord
from flightpose.loop.detector import Detection, InlineDetector
from flightpose.loop.flight_loop import FlightLoop
from flightpose.measure.metrics import add
from flightpose.refine.edge_model import EdgeModel
from flightpose.refine.refiner import Refiner
from flightpose.track.config import TrackConfig
from flightpose.track.filter import Tracker
from flightpose.track.inputs import Measurement
from sim_link.scene import render_frame
from sim_link.target import PLY_SUBDIVISIONS, build_swisscube
from tests.test_refine import _perturbed, _state

D = build_swisscube().diameter
MODEL = Path(__file__).resolve().parents[1] / "models" / "cube.onnx"


# ---- the filter's retrodiction -----------------------------------------------------------------


def _meas(k: int, rng: np.random.Generator, sigma_deg=0.5, sigma_mm=2.0) -> Measurement:
    """A pose of a target turning 0.02 rad and receding 10 mm a frame at 1 m (mm, rad)."""
    R = rodrigues_to_matrix(np.array([0.0, 0.02 * k, 0.0]) + rng.normal(0, math.radians(sigma_deg), 3))
    t = np.array([0.0, 0.0, 1000.0 + 10.0 * k]) + rng.normal(0, sigma_mm, 3)
    cov = np.diag([math.radians(sigma_deg) ** 2] * 3 + [sigma_mm**2] * 3)
    return Measurement(R, t, cov)


def test_a_late_measurement_is_fused_as_if_it_had_come_in_time():
    rng = np.random.default_rng(3)
    ms = [_meas(k, rng) for k in range(8)]
    late = _meas(5, rng)
    in_time, retro = Tracker(), Tracker()
    for k, m in enumerate(ms):
        if k == 5:  # a late measurement goes before the frame's own at its stamp
            in_time.update(0.2 * k, late)
        in_time.update(0.2 * k, m)
    for k, m in enumerate(ms):
        retro.update(0.2 * k, m)
    r = retro.update_late(0.2 * 5, late)
    assert r is not None and r.accepted
    a, b = in_time.predict(1.6), retro.predict(1.6)
    np.testing.assert_allclose(a.R, b.R, atol=1e-12)
    np.testing.assert_allclose(a.t, b.t, atol=1e-9)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-9, atol=1e-12)
    assert retro.stats.accepted == in_time.stats.accepted and retro.stats.late_fused == 1


def test_a_measurement_older_than_the_history_is_not_fused():
    rng = np.random.default_rng(4)
    tracker = Tracker(TrackConfig(history=4))
    for k in range(10):
        tracker.update(0.2 * k, _meas(k, rng))
    before = tracker.predict(2.0)
    assert tracker.update_late(0.2, _meas(1, rng)) is None
    assert tracker.stats.late_too_old == 1
    np.testing.assert_array_equal(tracker.predict(2.0).t, before.t)


def test_a_trusted_late_measurement_the_gate_rejects_restarts_the_track_from_itself():
    rng = np.random.default_rng(5)
    ms = [_meas(k, rng) for k in range(6)]
    flip = rodrigues_to_matrix(np.array([0.0, 0.0, math.pi / 2]))
    flipped = Measurement(flip @ ms[4].R, ms[4].t, ms[4].covariance)
    kept, restarted = Tracker(), Tracker()
    for tracker in (kept, restarted):
        for k, m in enumerate(ms):
            tracker.update(0.2 * k, m)
        assert tracker.mode == "tracking"
    r = kept.update_late(0.8, flipped)  # untrusted: gated out, the track goes on
    assert r.gated_out and kept.mode == "tracking" and kept.stats.late_restarts == 0
    r = restarted.update_late(0.8, flipped, restart_if_gated=True)
    assert r.reacquired and restarted.stats.late_restarts == 1 and restarted.mode == "acquisition"
    for tracker, R_ref in ((kept, ms[5].R), (restarted, flipped.R)):
        R = tracker.predict(1.0).R
        angle = math.degrees(math.acos(np.clip((np.trace(R @ R_ref.T) - 1) / 2, -1, 1)))
        assert angle < 5.0, angle


def test_an_unconfirmed_late_pose_the_gate_rejects_does_not_restart_even_a_tentative_track():
    rng = np.random.default_rng(6)
    ms = [_meas(k, rng) for k in range(2)]
    flip = rodrigues_to_matrix(np.array([0.0, 0.0, math.radians(120.0)]))
    flipped = Measurement(flip @ ms[1].R, ms[1].t, ms[1].covariance)
    kept, restarted = Tracker(), Tracker()
    for tracker in (kept, restarted):
        tracker.update(0.0, ms[0])
        tracker.update(0.2, ms[1])
        assert tracker.mode == "acquisition"  # tentative: not yet confirmed
    r = restarted.update_late(0.2, flipped)  # a tentative track restarts from a pose that disagrees
    assert r.reacquired
    r = kept.update_late(0.2, flipped, may_restart=False)  # ... unless nothing confirmed that pose
    assert r.gated_out and not r.reacquired and kept.stats.gated_out == 1
    R = kept.predict(0.4).R
    assert math.degrees(math.acos(np.clip((np.trace(R @ ms[1].R.T) - 1) / 2, -1, 1))) < 5.0


# ---- the loop on rendered frames ---------------------------------------------------------------


@pytest.fixture(scope="module")
def refiner() -> Refiner:
    mesh = build_swisscube(PLY_SUBDIVISIONS)
    return Refiner(EdgeModel.from_mesh(mesh.vertices, mesh.faces))


@pytest.fixture(scope="module")
def frames():
    """Five frames of a target turning 0.5° and closing 0.3 % per frame at 3 d, on black."""
    base = _state(False, 3.0)
    out = []
    for k in range(5):
        R = rodrigues_to_matrix(np.array([0.0, math.radians(0.5 * k), 0.0])) @ np.asarray(base.R)
        out.append(render_frame(base._replace(R=R, t_mm=np.asarray(base.t_mm) * (1.0 - 0.003 * k))))
    return out


def _key(image: np.ndarray) -> str:
    """A frame's identity: the digest of all its pixels (its corners are black space in every frame)."""
    return hashlib.blake2b(np.ascontiguousarray(image).tobytes(), digest_size=16).hexdigest()


class _Network:
    """The single-frame path's stand-in: the truth 2° and 1 % off, with a covariance that says so."""

    def __init__(self, frames):
        self.truth = {_key(f.image): f for f in frames}
        self.calls = 0

    def estimate(self, image, K, budget_s=None, prior_t_mm=None, answer=True):
        self.calls += 1
        f = self.truth.get(_key(image))
        if f is None:
            return PoseEstimate("no_target"), FrameRecord()
        R, t = _perturbed(f.R, f.t_mm, deg=2.0, range_frac=0.01, lateral_frac=0.002)
        cov = np.diag([math.radians(2.0) ** 2] * 3 + [(0.01 * np.linalg.norm(t)) ** 2] * 3)
        return PoseEstimate("ok", R, t, score=0.99, covariance=cov), FrameRecord(pose_from="fovea")


def _stub(refiner, network):
    stub = SimpleNamespace(refiner=refiner, refine_cost=RunningCost(), estimate=network.estimate)
    stub.answered = lambda est, record: Estimator.answered(stub, est, record)
    stub.refine_from_prior = lambda *a, **k: Estimator.refine_from_prior(stub, *a, **k)
    return stub


def test_the_loop_acquires_once_then_tracks_with_the_network_off_the_frame_path(refiner, frames):
    on_path, beside = _Network(frames), _Network(frames)
    loop = FlightLoop(_stub(refiner, on_path), detector=InlineDetector(beside))
    answers = [loop.step(f.image, f.K, 0.2 * k) for k, f in enumerate(frames)]
    assert on_path.calls == 1 and answers[0][1].pose_from == "fovea"  # acquisition: the network's pose
    for (est, record), f in zip(answers[1:], frames[1:], strict=True):
        assert record.pose_from == "refined" and record.refine_start == "track"
        assert (
            record.times["session"] == 0.0 and record.times["fovea_session"] == 0.0
        )  # no network on the frame's path
        assert add(est.R, est.t, f.R, f.t_mm, refiner.model.vertices) / D < 0.02
        assert record.track_result is not None and record.track_result.has_track
    # every tracked frame was offered to the detector; its results came back a frame later
    assert beside.calls == 4 and loop.stats.offered == 4 and loop.stats.detections == 3
    assert loop.tracker.stats.late_fused == 3


class _FlippingNetwork(_Network):
    """A detector whose network turns the box 120° (a near-symmetric flip) and whose refinement did not
    confirm it (``pose_from`` "fovea")."""

    def estimate(self, image, K, budget_s=None, prior_t_mm=None, answer=True):
        est, record = super().estimate(image, K, budget_s)
        flip = rodrigues_to_matrix(np.array([0.0, 0.0, math.radians(120.0)]))
        return PoseEstimate("ok", flip @ est.R, est.t, score=0.99, covariance=est.covariance), record


def test_an_unconfirmed_detector_pose_does_not_restart_the_tentative_track(refiner, frames):
    """The tentative track (not yet confirmed) and its refined frames hold the target while the detector
    beside answers flipped poses its refinement did not confirm: those are gated out, not restarted from."""
    loop = FlightLoop(_stub(refiner, _Network(frames)), detector=InlineDetector(_FlippingNetwork(frames)))
    for k, f in enumerate(frames):
        est, record = loop.step(f.image, f.K, 0.2 * k)
        # the acquisition answers the stand-in network's pose (2° and 1 % off); the track, refined poses
        assert add(est.R, est.t, f.R, f.t_mm, refiner.model.vertices) / D < (0.02 if k else 0.05), k
        if k:
            assert record.pose_from == "refined" and record.refine_start == "track"
    assert loop.tracker.stats.gated_out >= 2 and loop.stats.restarts == 0


@pytest.mark.parametrize("alternatives", [True, False])
def test_a_tracked_refinement_tries_the_alternative_starts_unless_told_not_to(refiner, frames, alternatives):
    """A tracked frame's refinement from the prediction may run the alternative starts (a face-on box's
    turned-and-further fit: ``test_a_face_on_box_with_dark_sides_is_held_in_its_true_basin_by_the_alternative_starts``);
    the loop asks for them by default, and ``track_alternatives=False`` keeps one start."""
    stub = _stub(refiner, _Network(frames))
    seen = []
    refine = refiner.refine

    def spy(*a, **k):
        if k.get("sized_by_prior"):
            seen.append(k.get("try_alternatives"))
        return refine(*a, **k)

    kept = ("config", "model", "track_prior", "wants_colour")
    stub.refiner = SimpleNamespace(**{n: getattr(refiner, n) for n in kept}, refine=spy)
    loop = FlightLoop(stub, track_alternatives=alternatives)
    for k, f in enumerate(frames[:3]):
        est, record = loop.step(f.image, f.K, 0.2 * k)
        if k:
            assert record.pose_from == "refined" and est.ok
    assert seen == [alternatives, alternatives]


def test_tracked_frames_decoded_to_grey_refine_as_well_and_the_detector_gets_the_colour_bytes(
    refiner, frames
):
    """What serve does with a JPEG/PNG stream: a frame the loop will track (``wants_grey``) is decoded to
    grey and stepped with its encoded bytes; the refinement reads the grey frame, the detector (and an
    acquisition) the colour decode of the bytes — here lossless PNG, so the stand-in network sees the
    very frames it knows."""
    import cv2

    on_path, beside = _Network(frames), _Network(frames)
    loop = FlightLoop(_stub(refiner, on_path), detector=InlineDetector(beside))
    assert not loop.wants_grey()  # no track yet: the first frame acquires, in colour
    for k, f in enumerate(frames):
        png = cv2.imencode(".png", f.image)[1].tobytes()
        grey = loop.wants_grey()
        assert grey == (k > 0)
        image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE) if grey else f.image
        est, record = loop.step(image, f.K, 0.2 * k, encoded=png if grey else None)
        if k:
            assert record.pose_from == "refined" and record.refine_start == "track"
            assert add(est.R, est.t, f.R, f.t_mm, refiner.model.vertices) / D < 0.02
    assert on_path.calls == 1 and beside.calls == 4 and loop.stats.detections == 3
    assert loop.stats.detections_without_pose == 0  # the detector saw colour frames it recognised
    # a grey frame that has to acquire (a new stream: the clock went back) is decoded in colour
    png = cv2.imencode(".png", frames[0].image)[1].tobytes()
    grey = cv2.cvtColor(frames[0].image, cv2.COLOR_BGR2GRAY)
    est, record = loop.step(grey, frames[0].K, 0.0, encoded=png)
    assert on_path.calls == 2 and record.pose_from == "fovea" and est.ok


def test_a_frame_tracked_against_the_earth_is_decoded_in_colour(refiner, frames):
    """Against a background as bright as the Earth's (``Refiner.wants_colour``) the refinement reads the
    silhouette in colour, so the loop asks for the next frame in colour; against black space, grey."""
    ocean = []
    for f in frames:
        image = f.image.copy()
        image[image.max(axis=2) < 12] = (70, 47, 28)  # the black around the target: a blue ocean
        ocean.append(f._replace(image=image))
    for shown, grey_next in ((frames, True), (ocean, False)):
        loop = FlightLoop(_stub(refiner, _Network(shown)))
        for k, f in enumerate(shown[:3]):
            est, record = loop.step(f.image, f.K, 0.2 * k)
            assert est.ok
            assert loop.wants_grey("jpeg") == grey_next
            if k:
                assert add(est.R, est.t, f.R, f.t_mm, refiner.model.vertices) / D < 0.02
    loop.reset()
    assert not loop._colour_next


def test_a_frame_the_refinement_loses_is_answered_by_the_prediction_and_marked(refiner, frames):
    network = _Network(frames)
    loop = FlightLoop(_stub(refiner, network))  # no detector: the network acquires only
    loop.step(frames[0].image, frames[0].K, 0.0)
    loop.step(frames[1].image, frames[1].K, 0.2)
    est, record = loop.step(np.zeros_like(frames[2].image), frames[2].K, 0.4)
    assert record.pose_from == "tracked" and est.status == "predicted" and record.refine_skipped
    assert np.all(np.isfinite(est.covariance)) and np.all(np.linalg.eigvalsh(est.covariance) > 0)
    assert add(est.R, est.t, frames[2].R, frames[2].t_mm, refiner.model.vertices) / D < 0.1
    est, record = loop.step(frames[3].image, frames[3].K, 0.6)
    assert record.pose_from == "refined" and record.refine_start == "track"
    # the lost frame ran the single-frame path too (it found no target there): 2 network calls
    assert network.calls == 2 and loop.stats.snapshot()["tracked"] == 1
    assert loop.stats.reacquired == 0


def test_a_blind_camera_is_never_answered_ok_and_coasts_then_is_lost(refiner, frames):
    """A dead camera during a track: the prediction answers `predicted` within the coast time after the
    last supported frame, `lost` (no pose) past it — never `ok`, which means the frame supports the pose;
    the detector's pose of a seen target supports the track again."""
    network = _Network(frames)
    detector = InlineDetector(_Network(frames))
    loop = FlightLoop(_stub(refiner, network), detector=detector, coast_s=0.25)
    loop.step(frames[0].image, frames[0].K, 0.0)
    statuses = []
    for k in range(1, 7):  # 0.1 s apart: 0.1, 0.2 within the coast time, 0.3 … 0.6 past it
        detector.clear()
        est, record = loop.step(np.zeros_like(frames[1].image), frames[1].K, 0.1 * k)
        assert record.pose_from == "tracked"
        assert (est.status == "predicted") == np.all(np.isfinite(est.t))
        statuses.append(est.status)
    assert statuses == ["predicted"] * 2 + ["lost"] * 4, statuses
    stats = loop.stats.snapshot()
    assert stats["predicted"] == 2 and stats["lost"] == 4 and stats["tracked"] == 6


def test_the_coast_time_is_checked():
    with pytest.raises(ValueError, match="coast_s"):
        FlightLoop(SimpleNamespace(refiner=None, trained_for_fovea=False), coast_s=float("nan"))


def test_a_clock_that_goes_back_starts_a_new_stream(refiner, frames):
    network = _Network(frames)
    loop = FlightLoop(_stub(refiner, network), detector=InlineDetector(_Network(frames)))
    for k, f in enumerate(frames[:3]):
        loop.step(f.image, f.K, 10.0 + 0.2 * k)
    est, record = loop.step(frames[3].image, frames[3].K, 0.0)
    assert network.calls == 2 and record.pose_from == "fovea"  # acquired again


@pytest.mark.skipif(not MODEL.is_file(), reason="models/cube.onnx is not in this checkout")
def test_the_process_detector_gives_the_single_frame_path_s_answer(frames):
    import time

    from flightpose.estimate.model import load_model
    from flightpose.loop.detector import ProcessDetector

    f = frames[0]
    det = ProcessDetector(MODEL, threads=1)
    try:
        assert det.wait_ready(120.0), det.stats.last_error
        assert det.submit(1.5, f.image, f.K) and not det.idle()
        got, end = [], time.monotonic() + 60.0
        while not got and time.monotonic() < end:
            got = det.poll()
            time.sleep(0.01)
        assert len(got) == 1 and got[0].key == 1.5
        here, _ = Estimator(load_model(MODEL, threads=1)).estimate(f.image, f.K)
        there = got[0].estimate
        assert there.status == here.status
        if here.ok:
            assert add(there.R, there.t, here.R, here.t, build_swisscube().vertices) / D < 1e-3
        assert det.idle()
    finally:
        det.close()
    assert not det.alive()


def test_a_target_lost_for_max_lost_frames_is_acquired_again_on_the_frame_path(refiner, frames):
    network = _Network(frames)
    loop = FlightLoop(_stub(refiner, network), max_lost=2, reacquire_on_loss=False)
    loop.step(frames[0].image, frames[0].K, 0.0)
    black = np.zeros_like(frames[1].image)
    paths = [loop.step(black, frames[1].K, 0.2 * k)[1].pose_from for k in (1, 2)]
    assert paths == ["tracked", "tracked"] and network.calls == 1
    est, record = loop.step(frames[3].image, frames[3].K, 0.6)
    assert network.calls == 2 and record.pose_from == "fovea"  # acquired again, from a fresh track
    assert record.track_result.reacquired and loop.stats.acquisition == 2


class _RefinedNetwork(_Network):
    """The single-frame path whose refinement converged: the truth, ``pose_from`` "refined"."""

    def estimate(self, image, K, budget_s=None, prior_t_mm=None, answer=True):
        self.calls += 1
        f = self.truth.get(_key(image))
        if f is None:
            return PoseEstimate("no_target"), FrameRecord()
        cov = np.diag([math.radians(0.3) ** 2] * 3 + [(0.002 * np.linalg.norm(f.t_mm)) ** 2] * 3)
        record = FrameRecord(pose_from="refined", refine_score=0.95)
        return PoseEstimate("ok", f.R, f.t_mm, score=0.99, covariance=cov), record


def test_a_frame_the_track_loses_is_answered_by_its_own_single_frame_path_and_the_track_restarts(
    refiner, frames
):
    """A jump (the target elsewhere: a slew, a camera switch): the refinement from the prediction loses
    the target; the single-frame path on that very frame finds and confirms it, answers it ``ok`` and
    restarts the track there (the gate rejects it against the old track); the next frame is tracked from
    the new track. Without ``reacquire_on_loss`` the frame is answered from the prediction."""
    base = _state(False, 3.0)
    jumped = render_frame(
        base._replace(t_mm=np.asarray(base.t_mm) + np.array([0.25, -0.2, 0.0]) * base.t_mm[2])
    )
    moved = render_frame(base._replace(t_mm=np.asarray(jumped.t_mm) * 0.997, R=frames[1].R))
    seq = [frames[0], frames[1], jumped, moved]
    for reacquire in (True, False):
        network = _RefinedNetwork(seq)
        loop = FlightLoop(_stub(refiner, network), reacquire_on_loss=reacquire)
        loop.step(frames[0].image, frames[0].K, 0.0)
        assert loop.step(frames[1].image, frames[1].K, 0.2)[1].refine_start == "track"
        est, record = loop.step(jumped.image, jumped.K, 0.4)
        if not reacquire:
            assert est.status == "predicted" and record.pose_from == "tracked" and network.calls == 1
            continue
        assert est.status == "ok" and record.pose_from == "refined" and network.calls == 2
        assert add(est.R, est.t, jumped.R, jumped.t_mm, refiner.model.vertices) / D < 0.01
        assert record.track_result.reacquired and loop.stats.reacquired == 1 and loop.stats.tracked == 0
        est, record = loop.step(moved.image, moved.K, 0.6)  # tracked again, from the restarted track
        assert record.refine_start == "track" and record.pose_from == "refined" and network.calls == 2
        assert add(est.R, est.t, moved.R, moved.t_mm, refiner.model.vertices) / D < 0.02


# ---- without a refinement mesh -------------------------------------------------------------------


class _SingleFrame:
    """The single-frame path of an artifact without a refinement mesh: the poses of ``_meas`` one
    frame after another, and where each frame's fovea pass was placed (``prior_t_mm``)."""

    refiner = None

    def __init__(self, trained_for_fovea: bool = True):
        self.trained_for_fovea = trained_for_fovea
        self.rng = np.random.default_rng(7)
        self.priors: list = []

    def estimate(self, image, K, budget_s=None, prior_t_mm=None, answer=True):
        m = _meas(len(self.priors), self.rng)
        self.priors.append(prior_t_mm)
        record = FrameRecord(pose_from="fovea", placed_by="wide" if prior_t_mm is None else "track")
        return PoseEstimate("ok", m.R, m.t, score=0.99, covariance=m.covariance), record

    def answered(self, est, record):
        return est


def test_without_a_refiner_every_frame_runs_the_single_frame_path_its_fovea_placed_by_the_track():
    """An estimator without a refiner is a mode of the loop: each frame runs the single-frame path on
    the frame's thread with the filter's predicted position (mm) as its fovea's prior, and its pose is
    the filter's next measurement — the same steps as a filter driven by hand. No grey decode, no
    detector; a clock that goes back starts a new stream; a wide-only artifact gets no prior."""
    network = _SingleFrame()
    loop = FlightLoop(network)
    twin = Tracker()  # the same filter by hand: predict the fovea's place, then fuse the frame's pose
    image, K = np.zeros((8, 8, 3), np.uint8), np.eye(3)
    for k in range(6):
        expected = twin.fovea_prior_mm(0.2 * k)
        est, record = loop.step(image, K, 0.2 * k)
        assert (network.priors[-1] is None) == (expected is None) == (k == 0)
        if k:
            np.testing.assert_array_equal(network.priors[-1], expected)
        r = twin.update(0.2 * k, Measurement(est.R, est.t, est.covariance))
        np.testing.assert_array_equal(record.track_result.t, r.t)
        np.testing.assert_array_equal(record.track_result.covariance, r.covariance)
        assert not loop.wants_grey("jpeg")  # the network reads colour
    assert record.track_result.mode == "tracking" and record.placed_by == "track"
    s = loop.stats
    assert s.frames == s.acquisition == 6 and s.refined == s.tracked == s.offered == 0
    loop.step(image, K, 0.0)  # the camera's clock went back: a new stream, its first frame placed by nothing
    assert network.priors[-1] is None and loop.tracker.stats.reacquisitions == 2
    wide = _SingleFrame(trained_for_fovea=False)
    wide_loop = FlightLoop(wide)
    for k in range(4):
        wide_loop.step(image, K, 0.2 * k)
    assert wide.priors == [None] * 4 and wide_loop.tracker.mode == "tracking"
    with pytest.raises(ValueError, match="detector"):
        FlightLoop(_SingleFrame(), detector=InlineDetector(_SingleFrame()))


def test_a_filter_error_resets_the_track_and_the_single_frame_pose_goes_out_unfiltered(monkeypatch, capsys):
    """The single-frame path's pose does not need the filter: where the filter raises, the loop resets
    the track and answers the pose with the error (``track_error``); serve publishes it without the
    filter's fields and raises TRACKER_ERROR; the next frame starts a new track."""
    from flightpose.service.config import ServiceConfig
    from flightpose.service.service import Service

    network = _SingleFrame()
    config = ServiceConfig(frames="tcp://127.0.0.1:*", out="tcp://127.0.0.1:*", track=True)
    service = Service(SimpleNamespace(sha256="", metadata=None), network, config)  # real sockets, unused
    try:
        loop, image, K = service.loop, np.zeros((8, 8, 3), np.uint8), np.eye(3)
        loop.step(image, K, 0.0)
        loop.step(image, K, 0.2)

        def broken(stamp, measurement):
            raise FloatingPointError("the filter's state is not a number")

        monkeypatch.setattr(loop.tracker, "update", broken)
        est, record = loop.step(image, K, 0.4)
        assert est.ok and record.track_result is None and isinstance(record.track_error, FloatingPointError)
        assert not loop.tracker.has_track
        assert service._track_fields(SimpleNamespace(frame_id=7), record) == {}
        assert "TRACKER_ERROR" in capsys.readouterr().err
        monkeypatch.undo()
        est, record = loop.step(image, K, 0.6)
        assert record.track_result.reacquired and service._track_fields(SimpleNamespace(frame_id=8), record)
    finally:
        service.pub.close(linger=0)
        service.receiver.sock.close(linger=0)


# ---- serve, bench and eval run this loop -----------------------------------------------------------


def test_serve_bench_and_eval_run_the_flight_loop(monkeypatch, tmp_path):
    """``serve --track``, ``eval --track`` and ``bench --track`` answer every frame through
    ``FlightLoop.step`` (here with artifacts without a refinement mesh: the loop's prediction places
    the fovea pass), not a loop of their own."""
    from flightpose.measure.bench import bench
    from flightpose.measure.evaluate import evaluate
    from tests.bop_fixture import write_bop_tree, write_two_pass_model
    from tests.test_service import Running, build_target_model, header

    stepped = []
    step = FlightLoop.step
    monkeypatch.setattr(FlightLoop, "step", lambda self, *a, **k: stepped.append(self) or step(self, *a, **k))
    with Running(build_target_model(tmp_path / "target.onnx"), track=True) as r:
        for fid in range(3):
            r.client.send(header(fid))
            msg = r.client.next(b"pose")
            assert msg["status"] == "ok" and msg["mode"] in ("acquisition", "tracking"), msg
    assert len(stepped) == 3 and stepped[0] is stepped[2]  # the service's one loop
    tree = write_bop_tree(tmp_path / "bop", n_scenes=1, frames_per_scene=4)
    two_pass = write_two_pass_model(tmp_path / "two_pass.onnx")
    stepped.clear()
    result = evaluate(two_pass, tree.root, "testing", track=True, threads=1)
    assert len(stepped) == 4 and result["tracked"]["n_frames"] == 4
    stepped.clear()
    doc = bench(str(two_pass), threads=1, frames=4, warmup=0, data=str(tree.root), n_images=4, track=True)
    (res,) = doc["results"]
    assert len(stepped) == 4 and res["loop"]["frames"] == res["loop"]["acquisition"] == 4


class _SlowNetwork(_Network):
    """The stand-in single-frame path taking ``seconds`` a frame."""

    def __init__(self, frames, seconds: float):
        super().__init__(frames)
        self.seconds = seconds

    def estimate(self, image, K, budget_s=None, prior_t_mm=None, answer=True):
        import time

        time.sleep(self.seconds)
        return super().estimate(image, K, budget_s, prior_t_mm)


@pytest.mark.parametrize(
    "rate_hz, budget_s, runs", [(60.0, 0.2, False), (5.0, 0.2, True), (60.0, None, True)]
)
def test_a_lost_frame_re_acquires_only_where_the_camera_s_period_affords_the_single_frame_path(
    refiner, frames, rate_hz, budget_s, runs
):
    """The single-frame path (30 ms here) on a lost frame runs where the frame's budget and the camera's
    frame period (from the stamps) leave 1.2× its running cost: at 5 Hz, not at 60 Hz (it would delay every
    frame after it); with no budget (an offline caller) always."""
    network = _SlowNetwork(frames, 0.03)
    loop = FlightLoop(_stub(refiner, network))
    dt = 1.0 / rate_hz
    for k in range(4):  # acquisition, then tracked frames: the period is learnt from the stamps
        loop.step(frames[k].image, frames[k].K, k * dt, budget_s=budget_s)
    assert network.calls == 1 and loop._period_s == pytest.approx(dt)
    est, record = loop.step(np.zeros_like(frames[4].image), frames[4].K, 4 * dt, budget_s=budget_s)
    assert record.pose_from == "tracked" and est.status == "predicted"
    assert network.calls == (2 if runs else 1)


# ---- a track in another basin, and the frame's vote ------------------------------------------------


class _Answers:
    """A detector whose answers are given: ``poll`` hands them over once."""

    def __init__(self):
        self.done = []

    def submit(self, key, image, K, encoded=None):
        return False

    def poll(self):
        out, self.done = self.done, []
        return out

    def clear(self):
        self.done = []


def _tracked_in(loop, seq, further: float) -> None:
    """The loop's track built from fits of ``seq`` ``further`` along the line of sight (sure of them:
    0.2°, 0.2 % of range), each frame kept with that fit as the detector's frame would be."""
    for k, f in enumerate(seq):
        t = np.asarray(f.t_mm) * further
        cov = np.diag([math.radians(0.2) ** 2] * 3 + [(0.002 * np.linalg.norm(t)) ** 2] * 3)
        loop.tracker.update(0.1 * k, Measurement(np.asarray(f.R), t, cov))
        loop._offered[0.1 * k] = (f.image, f.K, np.asarray(f.R), t)
        loop._scores[0.1 * k] = 0.97


@pytest.mark.parametrize("track_right", [False, True], ids=["track-in-another-basin", "detection-in-it"])
def test_the_frame_s_appearance_decides_between_a_gated_detection_and_the_track_s_own_fit(
    refiner, track_right
):
    """A confirmed detection the gate rejects, scoring under the track's own fit of its frame (0.9 against
    0.97): where the track's fits lie in another basin (6 % further: a box near face-on with a dark side
    fits its edges as well there) and the detection is the truth, the silhouettes' disputed pixels look
    like the target, the frame votes for the detection (``voted_in``) and the track restarts from it
    keeping its rates; where the detection is the one 6 % further, the frame votes for the track
    (``voted_out``) and nothing restarts."""
    base = _state(True, 3.0)
    seq = [render_frame(base._replace(t_mm=np.asarray(base.t_mm) * (1.0 - 0.005 * k))) for k in range(6)]
    detector = _Answers()
    loop = FlightLoop(_stub(refiner, _Network(seq)), detector=detector)
    detector.clear = lambda: None
    _tracked_in(loop, seq, 1.0 if track_right else 1.06)
    f = seq[-1]
    t = np.asarray(f.t_mm) * (1.06 if track_right else 1.0)
    cov = np.diag([math.radians(1.0) ** 2] * 3 + [(0.005 * np.linalg.norm(t)) ** 2] * 3)
    answer = PoseEstimate("ok", np.asarray(f.R), t, score=0.99, covariance=cov)
    detector.done = [Detection(0.5, answer, FrameRecord(pose_from="refined", refine_score=0.9), 0.05)]
    assert loop.tracker.gates_out(0.5, Measurement(answer.R, answer.t, cov))
    loop._fuse_detections(0.6)
    predicted = loop.tracker.predict(0.6).t
    if track_right:
        assert loop.stats.voted_out == 1 and loop.stats.voted_in == 0 and loop.stats.restarts == 0
        assert abs(np.linalg.norm(predicted) / np.linalg.norm(f.t_mm) - 1.0) < 0.01
    else:
        assert loop.stats.voted_in == 1 and loop.stats.restarts == 1
        # restarted from the detection, moving as the track did (0.5 % closer a frame; at rest: 1.005)
        assert abs(np.linalg.norm(predicted) / (0.995 * np.linalg.norm(f.t_mm)) - 1.0) < 0.002


def test_a_restart_that_keeps_the_rates_starts_the_new_track_moving_and_the_gate_can_be_asked_first():
    """A late measurement the gate rejects restarts the track from itself; with ``keep_rates`` the new
    track moves as the old one did (10 mm a frame), without it it starts at rest. ``gates_out`` says
    beforehand what the gate will do there and changes nothing."""
    rng = np.random.default_rng(7)
    ms = [_meas(k, rng, sigma_mm=0.5) for k in range(8)]
    shifted = Measurement(ms[6].R, ms[6].t + np.array([0.0, 0.0, 60.0]), ms[6].covariance)
    moving, resting = Tracker(), Tracker()
    for tracker in (moving, resting):
        for k, m in enumerate(ms):
            tracker.update(0.2 * k, m)
        before = tracker.predict(1.6)
        assert tracker.gates_out(1.2, shifted) and not tracker.gates_out(1.2, ms[6])
        after = tracker.predict(1.6)
        np.testing.assert_array_equal(before.t, after.t)
        np.testing.assert_array_equal(before.covariance, after.covariance)
    assert moving.update_late(1.2, shifted, restart_if_gated=True, keep_rates=True).reacquired
    assert resting.update_late(1.2, shifted, restart_if_gated=True).reacquired
    ahead = 0.4  # s after the restart: two frames of 10 mm at 0.2 s
    assert abs(moving.predict(1.2 + ahead).t[2] - (shifted.t[2] + 20.0)) < 5.0
    assert abs(resting.predict(1.2 + ahead).t[2] - shifted.t[2]) < 1e-6


def test_a_refined_answer_scoring_under_the_bar_carries_an_inflated_covariance_the_filter_does_not_fuse():
    """``Estimator.answered``: a refined pose scoring 0.7 is answered with its covariance × ((1 − 0.7) / 0.1)²
    = 9; one scoring 0.95, a network pose and a pose without a refinement as they are. The stream loop's
    filter fuses the fit's own covariance: its track is the same whatever the answer says."""
    mesh = build_swisscube(PLY_SUBDIVISIONS)
    stub = SimpleNamespace(refiner=Refiner(EdgeModel.from_mesh(mesh.vertices, mesh.faces)))
    cov = np.diag([1e-4] * 3 + [4.0] * 3)
    est = PoseEstimate("ok", np.eye(3), np.array([0.0, 0.0, 1000.0]), covariance=cov)
    low = Estimator.answered(stub, est, FrameRecord(pose_from="refined", refine_score=0.7))
    np.testing.assert_allclose(low.covariance, cov * 9.0)
    for record in (
        FrameRecord(pose_from="refined", refine_score=0.95),
        FrameRecord(pose_from="fovea", refine_score=0.7),
    ):
        assert Estimator.answered(stub, est, record) is est
    assert Estimator.answered(SimpleNamespace(refiner=None), est, FrameRecord(pose_from="refined")) is est
    lost = PoseEstimate("predicted", np.eye(3), np.array([0.0, 0.0, 1000.0]), covariance=cov)
    assert Estimator.answered(stub, lost, FrameRecord(pose_from="refined", refine_score=0.7)) is lost


def test_a_tracked_answer_its_prediction_did_not_expect_carries_a_covariance_inflated_by_its_innovation():
    """``Estimator.answered``: a fit from the filter's prediction (``refine_start`` "track") whose NIS against
    it is 24 is answered with its covariance × 24 / 6 (and × the score's factor too where it scored under the
    bar); a NIS of 3, and a single-frame fit's gate NIS, leave it as it is."""
    mesh = build_swisscube(PLY_SUBDIVISIONS)
    stub = SimpleNamespace(refiner=Refiner(EdgeModel.from_mesh(mesh.vertices, mesh.faces)))
    cov = np.diag([1e-4] * 3 + [4.0] * 3)
    est = PoseEstimate("ok", np.eye(3), np.array([0.0, 0.0, 1000.0]), covariance=cov)

    def record(nis: float, start="track", score=0.95) -> FrameRecord:
        r = FrameRecord(pose_from="refined", refine_score=score, refine_start=start)
        r.track_result = SimpleNamespace(nis=nis)
        return r

    np.testing.assert_allclose(Estimator.answered(stub, est, record(24.0)).covariance, cov * 4.0)
    np.testing.assert_allclose(Estimator.answered(stub, est, record(24.0, score=0.7)).covariance, cov * 36.0)
    for r in (record(3.0), record(24.0, start="fovea"), record(float("nan"))):
        assert Estimator.answered(stub, est, r) is est


class _LowScoreNetwork(_RefinedNetwork):
    """The single-frame path whose refinement converged on the truth with a score of 0.7, its answer
    inflated as the estimator's is (``answer``)."""

    def __init__(self, frames, stub_ref):
        super().__init__(frames)
        self.stub_ref = stub_ref

    def estimate(self, image, K, budget_s=None, prior_t_mm=None, answer=True):
        est, record = super().estimate(image, K, budget_s)
        record.refine_score = 0.7
        return (Estimator.answered(self.stub_ref[0], est, record) if answer else est), record


def test_the_loop_answers_the_inflated_covariance_once_and_its_filter_fuses_the_fit_s_own(refiner, frames):
    """A refined pose scoring 0.7 (× 9 answered): the loop's acquisition answers it × 9, once, and the track
    starts from the fit's own covariance; without the loop the estimator answers it × 9 itself."""
    stub_ref = []
    network = _LowScoreNetwork(frames, stub_ref)
    stub = _stub(refiner, network)
    stub_ref.append(stub)
    loop = FlightLoop(stub)
    est, record = loop.step(frames[0].image, frames[0].K, 0.0)
    fit, _ = network.estimate(frames[0].image, frames[0].K, answer=False)
    assert record.pose_from == "refined" and loop.stats.acquisition == 1
    np.testing.assert_allclose(est.covariance, 9.0 * fit.covariance)
    np.testing.assert_allclose(loop.tracker.predict(0.0).covariance, fit.covariance)
    single, _ = network.estimate(frames[0].image, frames[0].K)
    np.testing.assert_allclose(single.covariance, 9.0 * fit.covariance)
