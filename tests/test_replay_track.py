"""`flightpose replay` against `flightpose serve --track`: the report's `tracked` section.

Real parts: ZeroMQ on 127.0.0.1, the real service (in a thread) with the pose filter on, a real ONNX
session and the real fusion. The model is tests/bop_fixture.write_constant_model (it predicts the pose
of the fixture's frame 0) with a fixed random linear function of the image added to its corners, so a
noise image gives noisy corners: each frame's fused pose scatters about that pose with a covariance
from its own residuals, as a real network's does. The sequence is the smoothest there is, a target at
rest at that pose, 10 Hz: the filter has something to smooth, and the truth is what the model means.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest
import zmq

from flightpose.core.geometry import quaternion_to_matrix
from flightpose.measure import metrics
from flightpose.wire import protocol as P
from sim_link.recording import Frame, RecordingWriter, Target, Truth, header_map
from sim_link.replay import format_report, main, replay

try:
    from tests.bop_fixture import write_bop_tree, write_constant_model
except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
    from bop_fixture import write_bop_tree, write_constant_model

N, RATE_HZ = 30, 10.0
SENSOR = 128  # px, the fixture's image
INTERNAL = 96  # px, the model's input
CORNER_NOISE_PX = 1.5  # ~1σ of a corner coordinate in the internal image, for a uniform noise image
T0_NS = 1_000_000_000
ACCURACY_KEYS = (
    "add_0.05d",
    "add_0.1d",
    "add_0.2d",
    "add_0.5d",
    "rep_2px",
    "rep_5px",
    "rep_10px",
    "rep_20px",
    "adi_0.1d",
    "speed",
    "detected",
)
TEMPORAL_KEYS = ("jitter_deg", "jitter_mm", "lag_frames", "lag_frames_trans", "nees_mean", "nees_median")


def add_image_noise_to_corners(path, sigma_px: float, seed: int = 0) -> None:
    """Rewrite a constant model so that its corners are the constant ones plus W · (image − 127.5):
    W a fixed random (pixels × 16) matrix scaled so that an image of uniform noise moves each corner
    coordinate by about ``sigma_px`` (the warp to the internal camera smooths it somewhat)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model = onnx.load(str(path))
    graph = model.graph
    n = INTERNAL * INTERNAL * 3
    rng = np.random.default_rng(seed)
    W = (rng.normal(size=(n, 16)) * sigma_px / (73.9 * math.sqrt(n))).astype(np.float32)
    consts = {
        "noise_W": W,
        "noise_mid": np.array(127.5, np.float32),
        "noise_flat": np.array([1, n], np.int64),
        "noise_shape": np.array([1, 1, 1, 8, 2], np.int64),
    }
    nodes = [
        helper.make_node("Constant", [], [k], value=numpy_helper.from_array(v)) for k, v in consts.items()
    ]
    nodes += [
        helper.make_node("Cast", ["image"], ["noise_f"], to=TensorProto.FLOAT),
        helper.make_node("Sub", ["noise_f", "noise_mid"], ["noise_c"]),
        helper.make_node("Reshape", ["noise_c", "noise_flat"], ["noise_v"]),
        helper.make_node("MatMul", ["noise_v", "noise_W"], ["noise_16"]),
        helper.make_node("Reshape", ["noise_16", "noise_shape"], ["noise_off"]),
    ]
    for node in graph.node:
        if node.output[0].startswith("corners_"):
            name = node.output[0]
            node.output[0] = f"{name}_base"
            nodes.append(helper.make_node("Add", [f"{name}_base", "noise_off"], [name]))
    graph.node.extend(nodes)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


@pytest.fixture(scope="module")
def at_rest(tmp_path_factory):
    """(frames, target, model path): N frames of a target at rest, each a fresh noise image."""
    root = tmp_path_factory.mktemp("replay_track")
    tree = write_bop_tree(root, n_scenes=1, frames_per_scene=1)
    f0 = tree.frames[0]
    c = INTERNAL / 2
    K_int = np.array([[0.8 * f0["K"][0, 0], 0, c], [0, 0.8 * f0["K"][1, 1], c], [0, 0, 1]])
    model = write_constant_model(
        root / "noisy.onnx", f0["R"], f0["t_mm"], K_int, size_wh=(INTERNAL, INTERNAL)
    )
    add_image_noise_to_corners(model, CORNER_NOISE_PX)
    rng = np.random.default_rng(1)
    frames = []
    for k in range(N):
        t_ns = T0_NS + int(round(k / RATE_HZ * 1e9))
        header = P.FrameHeader(
            protocol=P.PROTOCOL_VERSION,
            frame_id=k,
            stamp=P.Stamp.from_ns(t_ns, P.TimeBase.sim),
            width=SENSOR,
            height=SENSOR,
            encoding="bgr8",
            K=np.asarray(f0["K"], np.float64).tolist(),
            gt_R=np.asarray(f0["R"]).tolist(),
            gt_t_m=(np.asarray(f0["t_mm"]) * 1e-3).tolist(),
        )
        pixels = rng.integers(0, 256, (SENSOR, SENSOR, 3), dtype=np.uint8).tobytes()
        truth = Truth(f0["R"], f0["t_mm"], 1, f"seq_000000/000000/rgb/{k:06d}.png", 0)
        frames.append(Frame(t_ns, header_map(header), pixels, truth))
    target = Target("box", 1, tree.diameter, tree.vertices)
    return frames, target, model


@contextlib.contextmanager
def running_service(model_path, track: bool):
    from flightpose.estimate.model import load_model
    from flightpose.estimate.pipeline import Estimator
    from flightpose.service.config import ServiceConfig
    from flightpose.service.service import Service

    model = load_model(model_path, threads=1)
    ctx = zmq.Context()
    config = ServiceConfig(
        frames="tcp://127.0.0.1:*",
        out="tcp://127.0.0.1:*",
        health_period_s=0.5,
        budget_ms=1000.0,
        threads=1,
        track=track,
    )
    svc = Service(model, Estimator(model), config, ctx)
    th = threading.Thread(target=svc.run, kwargs={"max_seconds": 60}, daemon=True)
    th.start()
    try:
        yield svc, ctx
    finally:
        svc.request_stop()
        th.join(10)
        ctx.term()


def _eval_track(frames, target, report):
    """`flightpose eval --track`'s scoring (score_tracked, its own filter) of the raw poses the
    service published: the service's filter saw the same measurements at the same stamps."""
    from flightpose.estimate.fusion import PoseEstimate
    from flightpose.measure.scoring import score_tracked

    records, estimates = [], []
    order = [3, 4, 5, 0, 1, 2]
    to_mm = np.array([1.0, 1.0, 1.0, 1e3, 1e3, 1e3])
    for k, (f, msg) in enumerate(zip(frames, report["messages"], strict=True)):
        stamp = f.header["stamp"]
        records.append(
            SimpleNamespace(
                scene_id="seq_000000/000000",
                gt_index=0,
                image_id=k,
                stamp=stamp["sec"] + stamp["nanosec"] * 1e-9,
                R=f.truth.R,
                t_mm=f.truth.t_mm,
                K=np.asarray(f.header["K"]),
                depth_mm=float(f.truth.t_mm[2]),
                image_path=f.truth.source,
            )
        )
        cov = np.asarray(msg["covariance"], np.float64).reshape(6, 6)[np.ix_(order, order)]
        estimates.append(
            PoseEstimate(
                status="ok",
                R=quaternion_to_matrix(np.asarray(msg["quaternion"])),
                t=np.asarray(msg["translation_m"]) * 1e3,
                covariance=cov * np.outer(to_mm, to_mm),
            )
        )
    pts = metrics.sample_vertices(target.vertices_mm, 1000, 0)
    return score_tracked(records, estimates, pts, target.diameter_mm, rate_hz=RATE_HZ)


def _replay(svc, ctx, frames, target, messages=None):
    on_answer = None
    if messages is not None:
        on_answer = lambda send, frame, msg, now: messages.append(msg)  # noqa: E731
    return replay(
        frames,
        target,
        svc.frames_endpoint,
        svc.out_endpoint,
        lockstep=True,
        context=ctx,
        on_answer=on_answer,
    )


def test_replay_with_track_reports_the_tracked_section(at_rest):
    frames, target, model = at_rest
    messages: list[dict] = []
    with running_service(model, track=True) as (svc, ctx):
        report = _replay(svc, ctx, frames, target, messages)
    assert report["sent"] == report["received"] == N and report["dropped"] == 0
    assert all(m["mode"] in ("acquisition", "tracking") and m["filtered_quaternion"] for m in messages)
    tracked, acc = report["tracked"], report["accuracy"]

    # the filtered poses' table: the raw table's keys, frames and depth bins
    for key in (*ACCURACY_KEYS, "n_frames", "n_per_bin", "depth_edges_mm", "depth_bins"):
        assert key in tracked, key
        if isinstance(acc[key], dict):
            assert tracked[key].keys() == acc[key].keys(), key
    assert tracked["n_frames"] == acc["n_frames"] == N and tracked["n_per_bin"] == acc["n_per_bin"]
    assert tracked["depth_edges_mm"] == acc["depth_edges_mm"] and tracked["detected"]["all"] == 100.0
    assert len(report["tracked_frames"]) == N and report["tracked_frames"][0]["mode"] == "acquisition"
    # frame 0 starts the track from its measurement: the same errors as the raw pose
    assert report["tracked_frames"][0]["add_mm"] == pytest.approx(report["frames"][0]["add_mm"], abs=1e-6)
    # the filtered poses are at least as accurate as the noisy raw ones
    assert tracked["add_0.05d"]["all"] >= acc["add_0.05d"]["all"]
    assert tracked["speed"]["all"] < acc["speed"]["all"]

    # temporal scores, raw against tracked
    raw = tracked["raw"]
    assert raw["jitter_pairs"] == tracked["jitter_pairs"] == N - 1
    assert raw["nees_n"] == tracked["nees_n"] == N and len(tracked["nees_band"]) == 2
    assert raw["jitter_deg"] > 1.0 and raw["jitter_mm"] > 2.0  # the corner noise shows
    # rotation halved; translation by less since linear_accel_psd_mm2 is 2.5e3 (flightpose/track/filter.py:
    # measured ranges err in runs of frames, so the filter follows them more closely than independent noise
    # would need)
    assert tracked["jitter_deg"] < raw["jitter_deg"] / 2 and tracked["jitter_mm"] < raw["jitter_mm"] / 1.5
    assert tracked["lag_frames"] is None and raw["lag_frames"] is None  # the truth does not move
    for table in (raw, tracked):  # NEES under each pose's own covariance: finite, of the order of 6 dof
        assert 1.0 < table["nees_mean"] < 100.0 and 1.0 < table["nees_median"] < 100.0
    # each filtered frame carries its own NEES, the values the table's statistics are made of
    per_frame = [f["nees"] for f in report["tracked_frames"]]
    assert all(v is not None and v > 0 for v in per_frame)
    assert np.median(per_frame) == pytest.approx(tracked["nees_median"], rel=1e-9)
    assert isinstance(tracked["gated_out"], int) and 0 <= tracked["gated_out"] < N // 2
    assert tracked["n_messages"] == N and tracked["n_sequences"] == 1
    assert tracked["tracking_pct"] > 50.0  # confirmed after 3 agreeing measurements
    assert tracked["tracking_pct"] == pytest.approx(
        100.0 * sum(m["mode"] == "tracking" for m in messages) / N
    )
    assert tracked["gated_out"] == sum(m["gated_out"] for m in messages)

    # the same numbers as `flightpose eval --track` scoring the same measurements with its own filter
    raw_eval, tracked_eval, frames_eval = _eval_track(frames, target, {"messages": messages})
    for key in ACCURACY_KEYS:
        if key == "speed":  # a mean of floats; None in the empty bins
            for b, v in tracked_eval[key].items():
                assert tracked[key][b] == (None if v is None else pytest.approx(v, rel=1e-6)), b
        else:
            assert tracked[key] == tracked_eval[key], key
    for key in TEMPORAL_KEYS:
        for mine, theirs in ((tracked, tracked_eval), (raw, raw_eval)):
            if theirs[key] is None:
                assert mine[key] is None, key
            else:
                assert mine[key] == pytest.approx(theirs[key], rel=1e-6), key
    assert tracked["gated_out"] == tracked_eval["gated_out"]
    assert tracked["tracking_pct"] == pytest.approx(tracked_eval["tracking_pct"])
    for mine, theirs in zip(report["tracked_frames"], frames_eval, strict=True):
        assert mine["mode"] == theirs["mode"] and mine["gated_out"] == theirs["gated_out"]
        assert mine["add_mm"] == pytest.approx(theirs["add_mm"], rel=1e-6)

    text = format_report(report)
    raw_at, tracked_at = text.index("ADD-0.1d"), text.index("tracked (the service's pose filter")
    assert raw_at < tracked_at < text.rindex("ADD-0.1d") < text.index("latency capture")
    assert "jitter rotation (deg)" in text and "NEES mean" in text
    assert f"in tracking mode {tracked['tracking_pct']:.1f} % of {N} pose messages" in text


def test_replay_without_track_has_no_tracked_section(at_rest):
    frames, target, model = at_rest
    messages: list[dict] = []
    with running_service(model, track=False) as (svc, ctx):
        report = _replay(svc, ctx, frames, target, messages)
    assert report["received"] == N and all(m["mode"] is None for m in messages)
    assert "tracked" not in report and "tracked_frames" not in report
    assert report["accuracy"]["n_frames"] == N
    assert "tracked" not in format_report(report)


def test_replay_command_json_holds_the_tracked_section(at_rest, tmp_path, capsys):
    frames, target, model = at_rest
    path, out = tmp_path / "at_rest.mcap", tmp_path / "r.json"
    with RecordingWriter(path, {"source": "test"}) as w:
        w.set_target(target)
        for f in frames:
            w.add_frame(f)
    with running_service(model, track=True) as (svc, ctx):
        argv = [str(path), "--to", svc.frames_endpoint, "--poses", svc.out_endpoint, "--lockstep"]
        assert main([*argv, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "tracked (the service's pose filter" in text
    data = json.loads(out.read_text())
    assert (
        data["tracked"]["n_frames"] == N
        and data["tracked"]["add_0.1d"].keys() == data["accuracy"]["add_0.1d"].keys()
    )
    assert data["tracked"]["raw"]["jitter_pairs"] == N - 1 and len(data["tracked_frames"]) == N
