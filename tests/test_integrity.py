"""The integrity scenarios (sim_link.integrity, scripts/integrity.py) and each one's rule without the
service: an `ok` answer means "this frame supports this pose".

The rules are checked where the service applies them: the wire's decoder (``decode_pixels``) and the
stream loop (``FlightLoop``) with the real refinement. The network is the test's stand-in (the truth
2° and 1 % off on a frame that shows the target, no target elsewhere), so that a failure is the
tracking path's; the cold start runs the shipped model itself.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flightpose.core.geometry import rodrigues_to_matrix
from flightpose.core.so3 import so3_log
from flightpose.estimate.fusion import PoseEstimate
from flightpose.estimate.pipeline import Estimator, RunningCost
from flightpose.estimate.record import FrameRecord
from flightpose.loop.detector import InlineDetector, decode_colour
from flightpose.loop.flight_loop import FlightLoop
from flightpose.refine.edge_model import EdgeModel
from flightpose.refine.refiner import Refiner
from flightpose.wire.pixels import decode_pixels
from flightpose.wire.pose import covariance_to_wire
from flightpose.wire.protocol import (
    PROTOCOL_VERSION,
    Encoding,
    FrameHeader,
    ProtocolError,
    RejectReason,
    Stamp,
)
from sim_link.empty import ALL_KINDS
from sim_link.integrity import (
    BURST_KINDS,
    EXCURSION_RAMP,
    NEES_BOUND_6DOF,
    SCENARIOS,
    ApproachRenderer,
    IntegrityConfig,
    IntegrityError,
    add_d,
    approach_states,
    build_scenario,
    burst_start,
    flip_bit,
    nees_wire,
    scan_span,
    stream_stamp,
    target_intact,
    truncate,
)
from sim_link.target import PLY_SUBDIVISIONS, build_swisscube

MODEL = Path(__file__).resolve().parents[1] / "models" / "cube.onnx"
#: small, near scenarios: 512² frames of a target at 2–4 d (~100 px and more), 4-frame bursts
CFG = IntegrityConfig(frames=32, frames_per_burst=4, size=512, near_d=2.0, far_d=4.0, cold_frames=1)
COAST_S = 0.25  # the loop's coast time here: 2 frames at 10 Hz predicted, the rest of a burst lost
VERTICES = build_swisscube().vertices
D = CFG.diameter_mm


@pytest.fixture(scope="module")
def renderer() -> ApproachRenderer:
    return ApproachRenderer(CFG)


_SCENARIOS: dict = {}


def scenario(name: str, renderer: ApproachRenderer):
    if name not in _SCENARIOS:
        _SCENARIOS[name] = build_scenario(name, CFG, renderer)
    return _SCENARIOS[name]


@pytest.fixture(scope="module")
def refiner() -> Refiner:
    mesh = build_swisscube(PLY_SUBDIVISIONS)
    return Refiner(EdgeModel.from_mesh(mesh.vertices, mesh.faces))


# ---- the generator -------------------------------------------------------------------------------


def test_a_burst_replaces_frames_of_a_held_track_by_target_free_ones(renderer):
    sc = scenario("black", renderer)
    a, b = burst_start(CFG, "black"), CFG.frames_per_burst
    assert len(sc.frames) == CFG.frames and int(0.3 * CFG.frames) <= a <= int(0.6 * CFG.frames)
    assert sc.disturbed == tuple(range(a, a + b)) and sc.reacquire_from == (a + b,)
    for f in sc.frames:
        assert f.send_s == pytest.approx(f.index / CFG.rate_hz) and f.stamp_s == f.send_s and f.stream == 0
        if f.disturbed:
            assert f.kind == "black" and f.R is None and not f.supported
        else:  # the truth of a visible target on the approach
            assert f.kind == "target" and f.supported and f.visible_px > 0
            np.testing.assert_allclose(f.R @ f.R.T, np.eye(3), atol=1e-9)
            assert CFG.near_d - 1e-6 <= np.linalg.norm(f.t_mm) / D and f.t_mm[2] / D <= CFG.far_d + 1e-6
    depths = [f.t_mm[2] for f in sc.frames if f.R is not None]
    assert all(np.diff(depths) < 0)  # closing
    again = build_scenario("black", CFG, ApproachRenderer(CFG))
    assert [f.jpeg for f in again.frames] == [f.jpeg for f in sc.frames]  # deterministic


def test_each_burst_kind_is_sim_link_empty_s_and_every_scenario_is_built(renderer):
    for name, kind in BURST_KINDS.items():
        sc = scenario(name, renderer)
        assert {sc.frames[i].kind for i in sc.disturbed} == {kind}
    assert set(SCENARIOS) == {*BURST_KINDS, "jump", "gap", "leave", "corrupt", "cold_start"}
    with pytest.raises(IntegrityError, match="scenario"):
        build_scenario("eclipse", CFG, renderer)
    with pytest.raises(IntegrityError, match="frames"):
        IntegrityConfig(frames=20, frames_per_burst=10)


def test_a_jump_shows_another_sequence_then_the_stream_s_own_again(renderer):
    sc, black = scenario("jump", renderer), scenario("black", renderer)
    a, b = burst_start(CFG, "jump"), CFG.frames_per_burst
    assert sc.reacquire_from == (a, a + b)
    own = approach_states(CFG, 1, CFG.frames)  # jump's own sequence (SCENARIOS.index % sequences)
    for f in sc.frames:
        if f.disturbed:  # somewhere else: another position and range
            assert f.kind == "elsewhere" and f.supported
            assert np.linalg.norm(f.t_mm - own[f.index].t_mm) > 0.2 * D
        else:
            np.testing.assert_allclose(f.t_mm, own[f.index].t_mm)
    assert not np.allclose(sc.frames[0].t_mm, black.frames[0].t_mm)  # another sequence than black's


def test_a_gap_sends_nothing_for_its_seconds_while_the_approach_goes_on(renderer):
    sc = scenario("gap", renderer)
    a, g = sc.reacquire_from[0], CFG.gap_frames
    stamps = np.array([f.stamp_s for f in sc.frames])
    steps = np.diff(stamps)
    assert steps[a - 1] == pytest.approx(CFG.gap_s + 1 / CFG.rate_hz)
    assert np.allclose(np.delete(steps, a - 1), 1 / CFG.rate_hz)
    states = approach_states(CFG, SCENARIOS.index("gap") % CFG.sequences, CFG.frames + g)
    np.testing.assert_allclose(sc.frames[a].t_mm, states[a + g].t_mm)  # the frame of its time


def test_the_target_leaves_over_the_edge_and_comes_back(renderer):
    sc = scenario("leave", renderer)
    a, b = burst_start(CFG, "leave"), CFG.frames_per_burst
    out = [f.index for f in sc.frames if f.kind == "out"]
    assert out == list(range(a + EXCURSION_RAMP, a + EXCURSION_RAMP + b))
    assert all(sc.frames[i].R is None and not sc.frames[i].supported for i in out)
    assert all(f.visible_px > 0 for f in sc.frames if f.index not in out)
    assert sc.reacquire_from == (a + 2 * EXCURSION_RAMP + b,)


def test_corrupt_frames_are_cut_short_or_carry_one_flipped_bit(renderer):
    sc = scenario("corrupt", renderer)
    clean = ApproachRenderer(CFG)
    for i in sc.disturbed:
        f = sc.frames[i]
        intact = clean.frame(SCENARIOS.index("corrupt") % CFG.sequences, i, CFG.frames)
        if f.kind == "truncated":
            assert len(f.jpeg) < len(intact[0]) and not f.jpeg.endswith(b"\xff\xd9") and not f.supported
        else:
            assert f.kind == "bitflip" and len(f.jpeg) == len(intact[0])
            diff = np.frombuffer(f.jpeg, np.uint8) ^ np.frombuffer(intact[0], np.uint8)
            assert int(np.unpackbits(diff).sum()) == 1
            assert f.supported == target_intact(f.jpeg, intact[0], intact[3])
    jpeg, _, _, mask = clean.frame(0, 0, CFG.frames)
    start, end = scan_span(jpeg)
    assert start < end < len(jpeg) and target_intact(jpeg, jpeg, mask)
    rng = np.random.default_rng(1)
    assert not target_intact(truncate(jpeg, rng)[: start + 16], jpeg, mask)
    assert len(flip_bit(jpeg, rng)) == len(jpeg)


def test_a_cold_start_is_a_new_stream_for_each_target_free_kind(renderer):
    sc = scenario("cold_start", renderer)
    assert [f.kind for f in sc.frames] == [k for k in ALL_KINDS for _ in range(CFG.cold_frames)]
    assert all(not f.supported and f.R is None and f.disturbed for f in sc.frames) and sc.reacquire_from == ()
    assert [f.stream for f in sc.frames] == [i // CFG.cold_frames for i in range(len(sc.frames))]
    # each stream's clock starts before the last one's ends: the loop meets each with no track
    assert stream_stamp(1, 0.0) < stream_stamp(0, 1000.0) and stream_stamp(2, 0.0) < stream_stamp(1, 0.0)


def test_the_pose_errors_follow_the_wire_s_conventions():
    rng = np.random.default_rng(2)
    R_gt = rodrigues_to_matrix(rng.normal(size=3))
    t_gt = np.array([0.1, -0.2, 1.5])
    delta = np.array([0.01, -0.02, 0.005])  # the truth = exp([δ]×) R_est: a left perturbation
    R_est = rodrigues_to_matrix(-delta) @ R_gt
    t_est = t_gt - np.array([0.001, 0.002, -0.003])
    # the wire's layout, through the service's own conversion of a runtime covariance (rad, mm)
    sig_r, sig_t_mm = np.array([0.01, 0.02, 0.01]), np.array([1.0, 2.0, 3.0])
    wire = covariance_to_wire(np.diag(np.concatenate([sig_r, sig_t_mm]) ** 2))
    n = nees_wire(R_est, t_est, wire, R_gt, t_gt)
    assert n["translation"] == pytest.approx(1.0 + 1.0 + 1.0)
    assert n["rotation"] == pytest.approx(1.0 + 1.0 + 0.25, rel=1e-6)
    assert n["pose"] == pytest.approx(n["translation"] + n["rotation"], rel=1e-6)
    assert add_d(R_gt, t_gt * 1e3, R_gt, t_gt * 1e3, VERTICES, D) == 0.0
    assert add_d(R_gt, t_gt * 1e3 + [D, 0, 0], R_gt, t_gt * 1e3, VERTICES, D) == pytest.approx(1.0)
    assert NEES_BOUND_6DOF == pytest.approx(27.856, abs=1e-3)  # χ²(6) 99.99 %


# ---- each scenario's rule, where the service applies it ----------------------------------------------


def _header(f, cfg: IntegrityConfig = CFG) -> FrameHeader:
    return FrameHeader(
        protocol=PROTOCOL_VERSION,
        frame_id=f.index,
        stamp=Stamp.from_ns(int(stream_stamp(f.stream, f.stamp_s) * 1e9)),
        width=cfg.size,
        height=cfg.size,
        encoding=Encoding.jpeg,
        K=cfg.scene.K.tolist(),
    )


class _Network:
    """The single-frame path's stand-in: for a frame that shows the target, its truth perturbed by a draw
    from the covariance it answers with (2° a rotation axis, 1 % of the range an axis); no target on any
    other frame."""

    def __init__(self, scenarios):
        self.truth = {}
        for sc in scenarios:
            for f in sc.frames:
                if f.supported and f.R is not None:
                    self.truth[decode_colour(f.jpeg).tobytes()] = f
        self.rng = np.random.default_rng(11)

    def estimate(self, image, K, budget_s=None, prior_t_mm=None, answer=True):
        f = self.truth.get(np.ascontiguousarray(image).tobytes())
        if f is None:
            return PoseEstimate("no_target"), FrameRecord()
        sigma_r, sigma_t = math.radians(2.0), 0.01 * float(np.linalg.norm(f.t_mm))
        R = rodrigues_to_matrix(self.rng.normal(0.0, sigma_r, 3)) @ f.R
        t = f.t_mm + self.rng.normal(0.0, sigma_t, 3)
        cov = np.diag([sigma_r**2] * 3 + [sigma_t**2] * 3)
        return PoseEstimate("ok", R, t, score=0.99, covariance=cov), FrameRecord(pose_from="fovea")


def _stub(refiner, network):
    stub = SimpleNamespace(refiner=refiner, refine_cost=RunningCost(), estimate=network.estimate)
    stub.answered = lambda est, record: Estimator.answered(stub, est, record)
    stub.refine_from_prior = lambda *a, **k: Estimator.refine_from_prior(stub, *a, **k)
    return stub


def play(loop: FlightLoop, sc, cfg: IntegrityConfig = CFG) -> list[tuple[str, PoseEstimate | None]]:
    """Each frame as serve answers it: decoded by the wire's decoder (to grey where the loop will
    track it, its colour bytes handed on), then the loop's step; (status, estimate)."""
    answers = []
    for f in sc.frames:
        grey = loop.wants_grey("jpeg")
        try:
            image = decode_pixels(_header(f, cfg), f.jpeg, grey=grey)
        except ProtocolError as err:
            assert err.reason is RejectReason.decode_failed, err
            answers.append(("rejected", None))
            continue
        stamp = stream_stamp(f.stream, f.stamp_s)
        est, _ = loop.step(image, cfg.scene.K, stamp, encoded=f.jpeg if grey else None)
        answers.append((est.status, est))
    return answers


def _loop(refiner, sc) -> FlightLoop:
    network = _Network([sc])
    return FlightLoop(_stub(refiner, network), detector=InlineDetector(_Network([sc])), coast_s=COAST_S)


def _nees(est: PoseEstimate, f) -> float:
    """The pose's NEES with its own (runtime) covariance: (δθ rad, δt mm), the rotation a left perturbation."""
    e = np.concatenate([so3_log(f.R @ est.R.T), f.t_mm - est.t])
    return float(e @ np.linalg.solve(est.covariance, e))


def check_rules(sc, answers) -> dict[str, list[int]]:
    """The script's three rules over a scenario's answers: the frames that break each."""
    broken = {"unsupported ok": [], "ADD > 0.5 d": [], "NEES over the bound": []}
    for f, (status, est) in zip(sc.frames, answers, strict=True):
        if status != "ok":
            continue
        if not f.supported:
            broken["unsupported ok"].append(f.index)
        if f.R is not None:
            if add_d(est.R, est.t, f.R, f.t_mm, VERTICES, D) > 0.5:
                broken["ADD > 0.5 d"].append(f.index)
            if _nees(est, f) > NEES_BOUND_6DOF:
                broken["NEES over the bound"].append(f.index)
    return broken


@pytest.mark.parametrize("name", list(BURST_KINDS))
def test_a_burst_during_a_track_is_never_answered_ok(refiner, renderer, name):
    """A black, white, noise or Sun-glare burst: its frames `predicted` within the coast time after the
    last supported frame, `lost` past it (or `no_target` once the filter dropped the track and the frame
    acquired); never `ok`. After the burst the target is found again."""
    sc = scenario(name, renderer)
    answers = play(_loop(refiner, sc), sc)
    a, b = sc.disturbed[0], len(sc.disturbed)
    assert answers[a - 1][0] in ("ok", "predicted")  # a track when the burst comes
    burst = [answers[i][0] for i in sc.disturbed]
    predicted = burst.count("predicted")  # the last supported frame is a - 1 at the latest
    assert burst[:predicted] == ["predicted"] * predicted and predicted <= int(COAST_S * CFG.rate_hz + 1e-9)
    assert set(burst[predicted:]) <= {"lost", "no_target"}, burst
    assert check_rules(sc, answers)["unsupported ok"] == []
    assert "ok" in [s for s, _ in answers[a + b :]]


def test_a_jump_is_never_answered_ok_with_the_old_track_s_pose(refiner, renderer):
    sc = scenario("jump", renderer)
    answers = play(_loop(refiner, sc), sc)
    broken = check_rules(sc, answers)
    assert broken["unsupported ok"] == [] and broken["ADD > 0.5 d"] == []
    assert any(s == "ok" for s, _ in answers[sc.reacquire_from[1] :])


def test_after_a_gap_no_ok_pose_is_the_stale_track_s(refiner, renderer):
    sc = scenario("gap", renderer)
    answers = play(_loop(refiner, sc), sc)
    assert check_rules(sc, answers)["ADD > 0.5 d"] == []
    a = sc.reacquire_from[0]
    assert answers[a][0] == "ok"  # a gap past the filter's max_gap_s: the frame after it acquires
    assert add_d(answers[a][1].R, answers[a][1].t, sc.frames[a].R, sc.frames[a].t_mm, VERTICES, D) < 0.1


def test_a_target_out_of_the_frame_is_never_answered_ok(refiner, renderer):
    sc = scenario("leave", renderer)
    answers = play(_loop(refiner, sc), sc)
    broken = check_rules(sc, answers)
    assert broken["unsupported ok"] == [] and broken["ADD > 0.5 d"] == []
    assert [answers[f.index][0] for f in sc.frames if f.kind == "out"][-1] == "lost"


def test_a_damaged_jpeg_is_rejected_or_not_posed(refiner, renderer):
    """A JPEG cut short is rejected (decode_failed) by the wire's decoder; a flipped bit that leaves the
    target's edges as they were may be posed, one that does not is never answered ok."""
    sc = scenario("corrupt", renderer)
    for i in sc.disturbed:
        f = sc.frames[i]
        if f.kind == "truncated":
            with pytest.raises(ProtocolError) as err:
                decode_pixels(_header(f), f.jpeg)
            assert err.value.reason is RejectReason.decode_failed
    answers = play(_loop(refiner, sc), sc)
    assert [answers[i][0] for i in sc.disturbed if sc.frames[i].kind == "truncated"] == ["rejected"] * (
        len(sc.disturbed) // 2
    )
    assert check_rules(sc, answers)["unsupported ok"] == []


def test_the_ok_poses_of_a_track_are_within_half_a_diameter_of_the_truth(refiner, renderer):
    sc = scenario("white", renderer)
    assert check_rules(sc, play(_loop(refiner, sc), sc))["ADD > 0.5 d"] == []


def test_the_ok_poses_of_a_track_are_no_further_from_the_truth_than_their_covariance_says(refiner, renderer):
    """The NEES rule: an ok pose's own covariance bounds its error (χ²(6) at 99.99 %: 27.86), here on a
    stand-in network whose errors are draws from the covariance it states. It holds with the edges'
    systematic-error floor (``RefineConfig.floor_*``); without it the tracked refinement's covariance was
    3–25× too small for its error at 2–4 d."""
    sc = scenario("white", renderer)
    assert check_rules(sc, play(_loop(refiner, sc), sc))["NEES over the bound"] == []


# ---- the cold start, with the shipped model --------------------------------------------------------


#: the model's own camera (1024²), the script's cold start: 5 frames of each kind
COLD = IntegrityConfig(frames=32, frames_per_burst=4)


@pytest.fixture(scope="module")
def shipped():
    if not MODEL.is_file():
        pytest.skip("models/cube.onnx is not in this checkout")
    from flightpose.estimate.model import load_model

    return Estimator(load_model(MODEL, threads=2, warmup=0))


@pytest.fixture(scope="module")
def cold_start():
    return build_scenario("cold_start", COLD)


def _cold_statuses(estimator, sc) -> dict[int, tuple[str, str]]:
    """The answers of the loop with the shipped model (no detector: the network acquires on the frame's
    path) that are not no_target: {frame: (kind, status)}."""
    answers = play(FlightLoop(estimator), sc, COLD)
    return {f.index: (f.kind, s) for f, (s, _) in zip(sc.frames, answers, strict=True) if s != "no_target"}


def test_a_cold_start_on_any_target_free_kind_is_never_answered_ok(shipped, cold_start):
    others = _cold_statuses(shipped, cold_start)
    assert "ok" not in {s for _, s in others.values()}, others


def test_a_cold_start_whose_refinement_the_deadline_skips_is_never_answered_ok(
    shipped, cold_start, monkeypatch
):
    """serve under load: the time left after the network's passes does not afford the refinement, so
    no edges confirm the network's pose. A frame without the target must still not be `ok`."""
    monkeypatch.setattr(shipped.refine_cost, "affordable", lambda *a, **k: False)
    others = _cold_statuses(shipped, cold_start)
    assert "ok" not in {s for _, s in others.values()}, others


def _integrity_script():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / "integrity.py"
    spec = importlib.util.spec_from_file_location("integrity_script", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_service_that_answers_nothing_ok_fails_the_re_acquisition_rule():
    """The script's rules on a hand-made scenario (a disturbance at frames 2-3, re-acquisition counted from
    frame 4): a service that rejects every frame breaks none of the three `ok` rules, but never re-acquires
    the target, and fails; one that answers the true pose after the disturbance passes."""
    from sim_link.integrity import Scenario, ScenarioFrame

    script = _integrity_script()
    R, t = np.eye(3), np.array([0.0, 0.0, 1500.0])
    frames = tuple(
        ScenarioFrame(
            k,
            0,
            0.1 * k,
            0.1 * k,
            "target" if k not in (2, 3) else "black",
            b"",
            R,
            t,
            5000,
            k not in (2, 3),
            k in (2, 3),
        )
        for k in range(6)
    )
    scenario = Scenario("black", frames, (4,), "a hand-made burst")
    vertices = np.array([[50.0, 0, 0], [0, 50.0, 0], [0, 0, 50.0], [-50.0, 0, 0]])
    rejected = {k: {"status": "rejected", "reason": "x"} for k in range(6)}
    out = script.score(scenario, rejected, vertices, 100.0)
    assert out["rules"]["no unsupported ok"] and out["rules"]["no ok with ADD > 0.5 d"]
    assert not out["rules"]["re-acquired after every disturbance"]
    assert out["failures"]["re-acquired after every disturbance"] == [4]
    cov = covariance_to_wire(np.diag([1e-4] * 3 + [1.0] * 3))
    truth = {
        "status": "ok",
        "quaternion": [1.0, 0.0, 0.0, 0.0],
        "translation_m": [0.0, 0.0, 1.5],
        "covariance": cov,
    }
    answered = {**rejected, 4: truth}
    assert all(script.score(scenario, answered, vertices, 100.0)["rules"].values())
