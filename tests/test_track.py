"""The pose filter (flightpose/track/filter.py) on synthetic measurement streams.

The truth is a known smooth trajectory: a 5°/s tumble about a fixed axis while the range closes from
10 d (1.78 m) at 2 cm/s, sampled at 5 Hz. Each measurement is the truth perturbed by noise drawn from
the covariance the measurement states (left rotation perturbation, order (rotation, translation),
correlated, growing with depth like a PnP covariance). Units are the runtime's: mm and rad. Everything
is seeded; nothing depends on a model.
"""

import json
import math
import time

import numpy as np
import pytest

from flightpose.core.so3 import so3_exp, so3_log
from flightpose.track.config import TrackConfig
from flightpose.track.consistency import (
    CHI2_6DOF_999,
    chi2_quantile,
    jitter,
    lag_frames,
    nees,
    nees_band,
    pose_error,
    temporal_sums,
)
from flightpose.track.filter import Tracker
from flightpose.track.inputs import Measurement, TrackError, measurement_from_estimate
from sim_link.synthetic import DT, RATE_HZ, TUMBLE
from sim_link.synthetic import flip as _flip
from sim_link.synthetic import measure as _measure
from sim_link.synthetic import measurement_stream as _stream


def _run(stamps, meas, config: TrackConfig | None = None):
    tracker = Tracker(config or TrackConfig())
    return tracker, [tracker.update(s, m) for s, m in zip(stamps, meas, strict=True)]


# ------------------------------------------------------------------------------------ building blocks


def test_so3_exp_log_round_trip_including_near_pi():
    rng = np.random.default_rng(0)
    for angle in (0.0, 1e-9, 1e-4, 0.3, 2.0, math.pi - 1e-3, math.pi - 1e-7):
        axis = rng.normal(size=3)
        phi = angle * axis / np.linalg.norm(axis)
        R = so3_exp(phi)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
        back = so3_log(R)
        # at π, φ and −φ are the same rotation
        assert np.allclose(back, phi, atol=1e-6) or (angle > 3 and np.allclose(back, -phi, atol=1e-6))
    # a 180° flip about a body axis has a log of length π
    assert np.linalg.norm(so3_log(np.diag([1.0, -1.0, -1.0]))) == pytest.approx(math.pi)


def test_a_fused_pose_is_measured_in_its_own_units_and_order():
    """The filter works in fusion's units: a PoseEstimate's t (mm) and covariance over (rad, mm),
    rotation first, are its measurement as they are; a pose without a usable covariance is none."""
    from flightpose.estimate.fusion import PoseEstimate

    cov_mm = np.diag([1e-4, 2e-4, 3e-4, 4.0, 9.0, 16.0])  # (rad², mm²) as PoseEstimate.covariance
    cov_mm[0, 3] = cov_mm[3, 0] = 0.01  # rad·mm
    m = measurement_from_estimate(
        PoseEstimate("ok", np.eye(3), np.array([10.0, 20.0, 1780.0]), covariance=cov_mm)
    )
    np.testing.assert_array_equal(m.t, [10.0, 20.0, 1780.0])
    np.testing.assert_array_equal(m.covariance, cov_mm)
    nan = PoseEstimate("ok", np.eye(3), np.array([10.0, 20.0, 1780.0]), covariance=np.full((6, 6), np.nan))
    assert (
        measurement_from_estimate(nan) is None
        and measurement_from_estimate(PoseEstimate("no_target")) is None
    )


def test_errors_name_the_field():
    with pytest.raises(TrackError, match="gate_chi2"):
        TrackConfig(gate_chi2=0.0)
    with pytest.raises(TrackError, match="confirm_updates"):
        TrackConfig(confirm_updates=0)
    with pytest.raises(TrackError, match="covariance"):
        Measurement(np.eye(3), np.zeros(3), np.full((6, 6), np.nan))
    indefinite = np.eye(6) * 1e-4
    indefinite[5, 5] = -1e-4  # a negative variance: what an inverted near-singular JᵀJ gave
    with pytest.raises(TrackError, match="positive semi-definite"):
        Measurement(np.eye(3), [0, 0, 1.0], indefinite)
    tracker = Tracker()
    m = Measurement(np.eye(3), [0, 0, 1.0], np.eye(6) * 1e-4)
    tracker.update(1.0, m)
    with pytest.raises(TrackError, match="stamp"):
        tracker.update(0.5, m)  # older than the state: the filter cannot fuse the past
    with pytest.raises(TrackError, match="stamp"):
        tracker.update(float("nan"), m)


def test_metrics_measure_what_they_say():
    """jitter and lag on hand-made sequences: the truth itself, a copy late by 2 frames."""
    _, Rs, ts, _, _, _ = _stream(1, n=50)
    assert jitter(Rs, ts, Rs, ts)[:2] == pytest.approx((0.0, 0.0), abs=1e-9)
    late_R, late_t = [None, None, *Rs[:-2]], [None, None, *ts[:-2]]
    lag_r, lag_t = lag_frames(late_R, late_t, Rs, ts)
    assert lag_r == pytest.approx(2.0, abs=1e-6) and lag_t == pytest.approx(2.0, abs=1e-6)
    assert jitter(late_R, late_t, Rs, ts)[0] == pytest.approx(
        0.0, abs=1e-9
    )  # constant rate: a delay is smooth
    # Wilson–Hilferty against the tabulated χ² quantiles
    assert chi2_quantile(6, 3.090232) == pytest.approx(CHI2_6DOF_999, rel=0.015)
    lo, hi = nees_band(6, 100)
    assert lo == pytest.approx(5.34, abs=0.02) and hi == pytest.approx(6.70, abs=0.02)


# ------------------------------------------------------------------------------------- consistency


def test_nees_mean_inside_its_95_percent_band_at_irregular_rates():
    """ANEES over 40 independent runs (stamps 0.1–0.4 s apart: irregular rate, dropped frames) inside
    the χ² band; the same filter fed noise 1.5× what the measurements state is flagged."""
    config = TrackConfig()
    runs, n = 40, 60
    good, bad = [], []
    for seed in range(runs):
        rng = np.random.default_rng(1000 + seed)
        stamps = np.cumsum(rng.uniform(0.1, 0.4, n))
        _, Rs, ts, meas, corr, rng = _stream(seed, stamps=stamps, process_noise=config)
        _, results = _run(stamps, meas, config)
        good.append(
            [nees(pose_error(R, t, r.R, r.t), r.covariance) for R, t, r in zip(Rs, ts, results, strict=True)]
        )
        over = [_measure(R, t, corr, rng, noise_scale=1.5) for R, t in zip(Rs, ts, strict=True)]
        _, results = _run(stamps, over, config)
        bad.append(
            [nees(pose_error(R, t, r.R, r.t), r.covariance) for R, t, r in zip(Rs, ts, results, strict=True)]
        )
    lo, hi = nees_band(6, runs)
    anees = np.mean(np.array(good)[:, 5:])  # after the first few updates (prior on the rates)
    assert lo < anees < hi, (lo, anees, hi)
    assert np.mean(np.array(bad)[:, 5:]) > hi


def test_deterministic_tumble_is_never_overconfident():
    """On the exactly constant-rate trajectory the process noise is pessimistic: NEES below 6, never
    above the band (overconfidence is the failure that matters downstream)."""
    values = []
    for seed in range(20):
        stamps, Rs, ts, meas, _, _ = _stream(seed, n=60)
        _, results = _run(stamps, meas)
        values += [
            nees(pose_error(R, t, r.R, r.t), r.covariance)
            for R, t, r in zip(Rs[5:], ts[5:], results[5:], strict=True)
        ]
    assert np.mean(values) < nees_band(6, 20)[1]


# ----------------------------------------------------------------------------------- smoothing, lag


def test_jitter_three_times_lower_and_no_lag_on_a_5_deg_per_s_tumble():
    stamps, Rs, ts, meas, _, _ = _stream(7, n=300)
    _, results = _run(stamps, meas)
    assert all(r.mode == "tracking" for r in results[3:])
    raw_rot, raw_mm, _ = jitter([m.R for m in meas], [m.t for m in meas], Rs, ts)
    trk_rot, trk_mm, pairs = jitter([r.R for r in results], [r.t for r in results], Rs, ts)
    assert pairs == 299
    assert trk_rot * 3 <= raw_rot, (trk_rot, raw_rot)
    assert trk_mm * 3 <= raw_mm, (trk_mm, raw_mm)
    # after convergence of the rate (2 s), the tumble is followed without lag beyond one frame
    k0 = int(2.0 * RATE_HZ)
    lag_r, _ = lag_frames([r.R for r in results][k0:], [r.t for r in results][k0:], Rs[k0:], ts[k0:])
    assert abs(lag_r) <= 1.0, lag_r
    rate = np.linalg.norm(results[-1].angular_velocity)
    assert rate == pytest.approx(TUMBLE, rel=0.1)

    # and the filtered pose is more accurate than the raw one
    def rot_rms_deg(R_est, t_est):
        e = [
            pose_error(R, t, a, b)[:3]
            for R, t, a, b in zip(Rs[k0:], ts[k0:], R_est[k0:], t_est[k0:], strict=True)
        ]
        return math.degrees(math.sqrt(np.mean(np.sum(np.square(e), axis=1))))

    raw_err = rot_rms_deg([m.R for m in meas], [m.t for m in meas])
    assert rot_rms_deg([r.R for r in results], [r.t for r in results]) < 0.5 * raw_err


# -------------------------------------------------------------------------------- outliers and gaps


def test_a_track_started_at_rest_learns_a_half_metre_a_second_closing_within_three_frames():
    """A track starts from one pose at rest; the target closes at 0.52 m/s from 10.9 d (the integrity
    approach at 10 Hz), each pose's range σ 1 %. The default rates' σ (0.4 m/s) lets the third frame's
    prediction lag under 1 %; 0.2 m/s still lagged 1.75 % there (and the tracked fits at 10 d follow it)."""

    def lags(config: TrackConfig) -> list[float]:
        tracker, out = Tracker(config), []
        for k in range(6):
            z = 1940.0 - 52.0 * k
            cov = np.diag([math.radians(1.0) ** 2] * 3 + [(0.002 * z) ** 2] * 2 + [(0.01 * z) ** 2])
            if k:
                out.append(tracker.predict(0.1 * k).t[2] / z - 1.0)
            tracker.update(0.1 * k, Measurement(np.eye(3), np.array([0.0, 0.0, z]), cov))
        return out

    default, slow = lags(TrackConfig()), lags(TrackConfig(initial_velocity_sigma_mm=200.0))
    assert default[0] == pytest.approx(52.0 / 1888.0)  # the first prediction knows no motion
    assert default[2] < 0.01 < slow[2]
    assert max(default[3:]) < 0.005


def test_injected_flips_are_gated_out():
    stamps, Rs, ts, meas, _, rng = _stream(3, n=1500)
    flipped = set(int(k) for k in rng.choice(np.arange(5, 1500), size=150, replace=False))
    stream = [
        Measurement(_flip(m.R, rng), m.t, m.covariance) if k in flipped else m for k, m in enumerate(meas)
    ]
    tracker, results = _run(stamps, stream)
    gated = [results[k].gated_out for k in sorted(flipped)]
    assert np.mean(gated) >= 0.99, np.mean(gated)
    good = [k for k in range(10, 1500) if k not in flipped]
    assert np.mean([results[k].accepted for k in good]) >= 0.99
    assert all(results[k].mahalanobis ** 2 > CHI2_6DOF_999 for k in flipped if results[k].gated_out)
    assert tracker.stats.gated_out == sum(r.gated_out for r in results)
    assert tracker.stats.max_gated_mahalanobis > 30.0
    # the track itself stays on the truth
    err = [
        math.degrees(np.linalg.norm(pose_error(Rs[k], ts[k], results[k].R, results[k].t)[:3])) for k in good
    ]
    assert np.percentile(err, 99) < 3.0


def test_a_track_started_from_a_flip_is_not_confirmed():
    stamps, Rs, ts, meas, _, rng = _stream(4, n=20)
    meas[0] = Measurement(_flip(meas[0].R, rng), meas[0].t, meas[0].covariance)
    tracker, results = _run(stamps, meas)
    assert results[0].mode == "acquisition" and results[1].reacquired  # the good pose restarts it
    assert results[3].mode == "tracking"
    assert math.degrees(np.linalg.norm(pose_error(Rs[-1], ts[-1], results[-1].R, results[-1].t)[:3])) < 3.0


def test_reacquires_after_a_2_s_gap():
    stamps, Rs, ts, meas, _, _ = _stream(5, n=80)
    gap = (stamps >= 6.0) & (stamps < 8.0)  # 2 s without frames, then frames resume
    keep = ~gap
    tracker, results = _run(stamps[keep], [m for m, k in zip(meas, keep, strict=True) if k])
    idx = np.flatnonzero(keep)
    first = int(np.flatnonzero(stamps[keep] >= 8.0)[0])
    assert results[first - 1].mode == "tracking"
    assert results[first].reacquired and results[first].mode == "acquisition"
    assert results[first + TrackConfig().confirm_updates - 1].mode == "tracking"
    assert tracker.stats.dropped_gaps == 1
    k = first + 10
    assert (
        math.degrees(np.linalg.norm(pose_error(Rs[idx[k]], ts[idx[k]], results[k].R, results[k].t)[:3])) < 3.0
    )

    # The same gap with frames that have no pose: the track coasts, then is dropped after max_gap_s.
    tracker = Tracker()
    coast = [tracker.update(s, None if g else m) for s, m, g in zip(stamps, meas, gap, strict=True)]
    in_gap = np.flatnonzero(gap)
    assert coast[in_gap[0]].has_track and not coast[in_gap[0]].measured
    assert not coast[in_gap[-1]].has_track  # 2 s > max_gap_s: no track, not a stale guess
    assert coast[in_gap[-1] + 1].reacquired


def test_n_consecutive_rejections_drop_the_track_and_reacquire():
    """The target's pose jumps 30° for good (a wrong track, or motion the model does not cover)."""
    stamps, Rs, ts, meas, _, _ = _stream(6, n=40)
    turn = so3_exp(np.radians([30.0, 0.0, 0.0]))
    stream = [m if k < 20 else Measurement(turn @ m.R, m.t, m.covariance) for k, m in enumerate(meas)]
    tracker, results = _run(stamps, stream)
    n = TrackConfig().max_consecutive_rejections
    assert all(r.gated_out for r in results[20 : 20 + n])
    assert results[20 + n - 2].mode == "tracking" and results[20 + n - 1].mode == "acquisition"  # dropped
    assert results[20 + n].reacquired
    assert results[-1].mode == "tracking"
    assert tracker.stats.dropped_rejections == 1
    truth_after = turn @ Rs[-1]
    assert math.degrees(np.linalg.norm(so3_log(truth_after @ results[-1].R.T))) < 3.0


def test_predict_is_the_window_and_changes_nothing():
    stamps, Rs, ts, meas, _, _ = _stream(8, n=30)
    tracker, results = _run(stamps[:20], meas[:20])
    before = tracker.predict(stamps[20])
    again = tracker.predict(stamps[20])
    assert np.array_equal(before.R, again.R) and np.array_equal(before.covariance, again.covariance)
    assert before.mode == "tracking"
    later = tracker.predict(stamps[20] + 1.0)
    assert np.all(np.diag(later.covariance) > np.diag(before.covariance))  # uncertainty grows with dt
    # the prediction is close to the truth (it bounds where the target is)
    e = pose_error(Rs[20], ts[20], before.R, before.t)
    assert nees(e, before.covariance) < CHI2_6DOF_999
    # and it is what a gated-out measurement leaves as the pose
    flipped = Measurement(meas[20].R @ so3_exp([math.pi, 0, 0]), meas[20].t, meas[20].covariance)
    r = tracker.update(stamps[20], flipped)
    assert r.gated_out and np.allclose(r.R, before.R) and np.allclose(r.t, before.t)
    assert Tracker().predict(0.0) is None


def test_step_cost_is_constant_along_the_stream():
    """A step's cost does not grow with the track's age (no history kept, nothing re-solved over the
    past). The speed itself (budget 0.2 ms a step) is measured by benchmarks/track_bench.py, not here:
    an absolute time depends on the machine and its load. The bound below is 25× the budget, far above
    any machine's noise, and catches only a step that went from O(1) numpy to something else."""
    stamps, _, _, meas, _, _ = _stream(9, n=2000)
    tracker = Tracker()
    times = []
    for s, m in zip(stamps, meas, strict=True):
        t0 = time.perf_counter()
        tracker.update(s, m)
        times.append(time.perf_counter() - t0)
    assert tracker.mode == "tracking"
    early, late = (1e3 * float(np.median(times[a:b])) for a, b in ((10, 400), (-390, None)))
    print(f"track step: median {early:.3f} ms early, {late:.3f} ms late")
    assert late <= 3.0 * early + 0.05, (early, late)
    assert 1e3 * float(np.median(times[10:])) <= 5.0


# --------------------------------------------------------------------------------- eval --track


def test_temporal_sums_pool_sequences():
    a = _stream(11, n=30)
    b = _stream(12, n=40)
    sa = temporal_sums([m.R for m in a[3]], [m.t for m in a[3]], a[1], a[2])
    sb = temporal_sums([m.R for m in b[3]], [m.t for m in b[3]], b[1], b[2])
    pooled = sa + sb
    assert pooled.pairs == 29 + 39
    expected = math.degrees(math.sqrt((sa.rot_sq + sb.rot_sq) / 68))
    assert pooled.jitter_deg == pytest.approx(expected)
    assert pooled.jitter_deg != pytest.approx(sa.jitter_deg)


@pytest.fixture(scope="module")
def tiny_bop(tmp_path_factory):
    try:
        from tests.bop_fixture import write_bop_tree, write_constant_model
    except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
        from bop_fixture import write_bop_tree, write_constant_model

    root = tmp_path_factory.mktemp("bop_track")
    tree = write_bop_tree(root, n_scenes=2, frames_per_scene=4)
    f0 = tree.frames[0]
    model = write_constant_model(root / "constant.onnx", f0["R"], f0["t_mm"], f0["K"], size_wh=(128, 128))
    return tree, model


def test_eval_track_writes_tracked_tables(tiny_bop, tmp_path):
    """The constant model predicts frame 0's pose everywhere: the filter sees a target at rest."""
    from flightpose.measure.eval_cli import main
    from flightpose.measure.evaluate import evaluate

    tree, model = tiny_bop
    result = evaluate(model, tree.root, "testing", track=True, threads=1)
    tracked = result["tracked"]
    raw_keys = {k for k in result if isinstance(result[k], dict) and set(result[k]) >= {"near", "all"}}
    assert raw_keys >= {"add_0.1d", "rep_5px", "adi_0.1d", "speed", "detected"}
    for key in raw_keys | {"n_frames", "n_per_bin", "depth_edges_mm", "depth_bins"}:
        assert key in tracked, key
    temporal = ("jitter_deg", "jitter_mm", "nees_mean", "lag_frames", "lag_frames_trans")
    assert all(key in tracked for key in (*temporal, "gated_out")) and all(key in result for key in temporal)
    assert tracked["n_frames"] == result["n_frames"] == 8 and tracked["n_per_bin"] == result["n_per_bin"]
    assert tracked["n_sequences"] == 2 and tracked["detected"]["all"] == 100.0
    assert isinstance(tracked["gated_out"], int) and tracked["gated_out"] >= 0
    assert tracked["nees_mean"] > 0 and math.isfinite(tracked["nees_mean"])
    # Frame 0 starts the track from its measurement: the same errors as the raw pose (exact here).
    raw0, trk0 = result["frames"][0], result["tracked_frames"][0]
    assert trk0["image"] == raw0["image"] and trk0["mode"] == "acquisition"
    assert trk0["add_mm"] == pytest.approx(raw0["add_mm"], abs=1e-3) and raw0["add_mm"] < 1e-3
    # Estimates (raw and filtered) at rest while the truth tumbles at random: the same jitter,
    # the truth's own frame-to-frame change.
    assert (
        tracked["jitter_deg"] == pytest.approx(result["jitter_deg"], rel=0.05) and result["jitter_deg"] > 10
    )

    out = tmp_path / "r.json"
    argv = [
        "--model",
        str(model),
        "--data",
        str(tree.root),
        "--track",
        "--track-rate-hz",
        "10",
        "--json",
        str(out),
    ]
    assert main([*argv, "--threads", "1"]) == 0
    data = json.loads(out.read_text())
    assert data["tracked"]["rate_hz"] == 10.0 and "tracked_frames" in data
    assert data["tracked"]["add_0.1d"].keys() == data["add_0.1d"].keys()


def test_eval_track_runs_the_closed_loop_of_serve_track(tmp_path):
    """A two-pass artifact: once the filter confirms a track (3 accepted poses), its prediction places
    the fovea pass and the frame skips the wide pass, as serve --track does; the tracked table is the
    same filter over the same poses (score_tracked reproduces the loop's filter)."""
    try:
        from tests.bop_fixture import write_bop_tree, write_two_pass_model
    except ImportError:
        from bop_fixture import write_bop_tree, write_two_pass_model
    from flightpose.measure.eval_report import format_temporal
    from flightpose.measure.evaluate import evaluate

    tree = write_bop_tree(tmp_path / "bop", n_scenes=2, frames_per_scene=6)
    two_pass = write_two_pass_model(tmp_path / "two_pass.onnx")
    from flightpose.track.config import TrackConfig

    confirmed_only = TrackConfig(place_fovea_when_tentative=False)
    result = evaluate(two_pass, tree.root, "testing", track=True, threads=1, track_config=confirmed_only)
    placed = [f["placed_by"] for f in result["frames"]]
    assert result["track_placed_frames"] == placed.count("track")
    # per sequence of 6: frames 1–3 acquire (wide pass), then the confirmed track places the fovea
    assert 2 <= placed.count("track") <= 6 and placed.count("wide") >= 6, placed
    assert "started from the track's prediction" in format_temporal(result)
    # the default: a tentative track places it too, so only each sequence's first frame runs the wide pass
    default = evaluate(two_pass, tree.root, "testing", track=True, threads=1)
    placed = [f["placed_by"] for f in default["frames"]]
    assert placed.count("wide") == 2 and placed.count("track") == 10, placed
    open_loop = evaluate(two_pass, tree.root, "testing", threads=1)
    assert "track_placed_frames" not in open_loop and {f["placed_by"] for f in open_loop["frames"]} == {
        "wide"
    }


# ------------------------------------------------------------------------------------ serve --track


def test_serve_track_fields_on_a_stream(tmp_path):
    """The service's stream loop (an artifact without a refinement mesh: every frame through the
    single-frame path, here a stand-in answering a 5 Hz stream with one flipped pose, then the filter)
    and the filter's fields of its pose messages."""
    import time
    from types import SimpleNamespace

    from flightpose.estimate.fusion import PoseEstimate
    from flightpose.estimate.record import FrameRecord
    from flightpose.service.config import ServiceConfig
    from flightpose.service.service import Service
    from flightpose.wire import protocol as P

    stamps, Rs, ts, meas, _, rng = _stream(13, n=12)
    answers = [
        PoseEstimate(status="ok", R=_flip(m.R, rng) if k == 8 else m.R, t=m.t, covariance=m.covariance)
        for k, m in enumerate(meas)
    ] + [PoseEstimate(status="no_target")]
    single_frame = SimpleNamespace(
        refiner=None,
        trained_for_fovea=False,
        estimate=lambda image, K, budget_s=None, prior_t_mm=None, answer=True: (
            answers.pop(0),
            FrameRecord(),
        ),
        answered=lambda est, record: est,
    )
    config = ServiceConfig(frames="tcp://127.0.0.1:*", out="tcp://127.0.0.1:*", track=True)
    service = Service(SimpleNamespace(sha256="", metadata=None), single_frame, config)  # real sockets, unused
    assert service.loop is not None and not service.loop.refines

    def answer(k: int, s: float) -> dict:
        ns = 1_700_000_000_000_000_000 + int(round(s * 1e9))
        stamp = P.Stamp(sec=ns // 10**9, nanosec=ns % 10**9, base="sim")
        header = SimpleNamespace(stamp=stamp, frame_id=k, intrinsics=np.eye(3))
        _, stage = service._estimate(header, np.zeros((8, 8, 3), np.uint8), 1e6, {}, time.monotonic_ns())
        return service._track_fields(header, stage)

    try:
        fields = [answer(k, s) for k, s in enumerate(stamps)]
        coast = answer(99, stamps[-1] + DT)
    finally:
        service.pub.close(linger=0)
        service.receiver.sock.close(linger=0)
    assert service.loop.stats.frames == 13 and not answers
    assert [f["mode"] for f in fields[:4]] == ["acquisition", "acquisition", "tracking", "tracking"]
    assert [f["gated_out"] for f in fields] == [k == 8 for k in range(12)]
    assert fields[8]["mahalanobis"] > 30 and fields[0]["mahalanobis"] is None
    last = fields[-1]
    assert len(last["filtered_quaternion"]) == 4 and len(last["filtered_covariance"]) == 36
    # the wire's units and order: translation m (x, y, z first), rotation rad
    cov = np.array(last["filtered_covariance"]).reshape(6, 6)
    stated = np.diag(meas[-1].covariance) * np.array([1, 1, 1, 1e-6, 1e-6, 1e-6])  # (rad², mm²) → (rad², m²)
    assert np.all(np.diag(cov)[:3] < stated[3:]) and np.all(np.diag(cov)[:3] > 0.01 * stated[3:])
    assert np.all(np.diag(cov)[3:] < stated[:3]) and np.all(np.diag(cov)[3:] > 0.01 * stated[:3])
    assert np.allclose(last["filtered_translation_m"], ts[-1] * 1e-3, atol=0.03)
    # a frame without a pose is still answered by the track (its prediction), not gated
    assert coast["mode"] == "tracking" and not coast["gated_out"] and coast["filtered_quaternion"]
    # and the fields are the pose message's own
    msg = P.PoseMessage(seq=0, status="no_target", **coast)
    assert (
        msg.mode == "tracking"
        and P.unpack(P.pack(msg))["filtered_translation_m"] == coast["filtered_translation_m"]
    )


def test_edges_fused_at_60_hz_count_per_correlation_time_not_per_frame():
    """TrackConfig.edge_correlation_s: a refinement's edges repeat their errors frame to frame, so
    twelve 60 Hz frames of the same edges inform the filter about as much as one 5 Hz frame (the
    information is fused × dt / τ), where counted per frame they would make it √12 too confident;
    at 5 Hz nothing changes."""
    from flightpose.track.config import TrackConfig
    from flightpose.track.filter import Tracker
    from flightpose.track.inputs import EdgeInformation, Measurement

    # no process noise and known (zero) rates: the pose alone is estimated, from the edges
    still = dict(angular_accel_psd=1e-12, linear_accel_psd_mm2=1e-6, initial_angular_rate_sigma=1e-9)
    still["initial_velocity_sigma_mm"] = 1e-6
    quiet = TrackConfig(**still)
    start = Measurement(np.eye(3), np.array([0.0, 0.0, 2000.0]), np.diag([1e-4] * 3 + [100.0] * 3))  # mm
    info = np.diag([1e6] * 3 + [1.0] * 3)  # over (rad, mm)

    def after(rate_hz: float, frames: int, config: TrackConfig) -> np.ndarray:
        tr = Tracker(config)
        tr.update(0.0, start)
        for k in range(1, frames + 1):
            pred = tr.predict(k / rate_hz)
            tr.update(k / rate_hz, EdgeInformation(pred.R, pred.t, info, pred.covariance))
        return tr.predict(frames / rate_hz).covariance[:6, :6]

    five_hz, sixty_hz = after(5.0, 1, quiet), after(60.0, 12, quiet)
    np.testing.assert_allclose(np.diag(sixty_hz), np.diag(five_hz), rtol=0.05)
    per_frame = after(60.0, 12, TrackConfig(**still, edge_correlation_s=1e-9))
    assert np.all(np.diag(per_frame) < np.diag(five_hz) / 10)  # each frame whole: ~12× the information
    with pytest.raises(TrackError, match="edge_correlation_s"):
        TrackConfig(edge_correlation_s=0.0)
