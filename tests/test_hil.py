"""Hardware-in-the-loop: recordings, replay timing, lock-step, and replay accuracy == eval.

Real parts: MCAP files in tmp dirs, ZeroMQ sockets on 127.0.0.1, the real service (in a thread) with
a real ONNX session (tests/bop_fixture.write_constant_model: predicts the pose of frame 0, so the
accuracy is neither 0 nor 100 and a mismatch between the two paths shows).
"""

from __future__ import annotations

import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from flightpose.core.geometry import random_rotation
from flightpose.wire import protocol as P
from flightpose.wire.codec import decode_header, split_frame
from sim_link.camera_link import CameraLink, schedule
from sim_link.recording import Frame, Recording, RecordingWriter, Target, Truth, bop_frames, header_map
from sim_link.replay import build_report, connect_poses, replay, run_replay

try:
    from tests.bop_fixture import write_bop_tree, write_constant_model
except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
    from bop_fixture import write_bop_tree, write_constant_model


def _frames(n: int, gaps_ms, size=(32, 24), seed=0) -> list[Frame]:
    rng = np.random.default_rng(seed)
    w, h = size
    t, out = 1_000_000_000, []
    for i in range(n):
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        R = random_rotation(rng)
        tr = np.array([1.0, -2.0, 500.0 + i])
        header = P.FrameHeader(
            protocol=P.PROTOCOL_VERSION,
            frame_id=i,
            stamp=P.Stamp.from_ns(t, P.TimeBase.sim),
            width=w,
            height=h,
            encoding="bgr8",
            K=[[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]],
            gt_R=R.tolist(),
            gt_t_m=(tr * 1e-3).tolist(),
        )
        out.append(Frame(t, header_map(header), img.tobytes(), Truth(R, tr, 1, f"f{i}", 0)))
        t += int(gaps_ms[i % len(gaps_ms)] * 1e6)
    return out


def test_recording_round_trip_is_identical(tmp_path):
    frames = _frames(12, [33.3, 50.0, 41.7])
    target = Target("box", 1, 173.2, np.random.default_rng(1).normal(size=(50, 3)) * 40)
    path = tmp_path / "rec.mcap"
    with RecordingWriter(path, {"source": "test"}) as w:
        w.set_target(target)
        for f in frames:
            w.add_frame(f)
        w.add_pose(
            P.pack(P.PoseMessage(seq=0, frame_id=3, stamp=P.Stamp.from_ns(7), status="no_target")), 123
        )
    rec = Recording(path)
    back = list(rec.frames())
    assert len(back) == len(frames) == len(rec)
    for a, b in zip(frames, back, strict=True):
        assert a.t_ns == b.t_ns and a.header == b.header and a.pixels == b.pixels
        assert np.array_equal(a.truth.R, b.truth.R) and np.array_equal(a.truth.t_mm, b.truth.t_mm)
        assert a.truth.source == b.truth.source
        # and what goes on the wire is what the protocol decodes
        head, pix = split_frame(b.wire())
        assert decode_header(head).frame_id == a.header["frame_id"] and bytes(pix) == a.pixels
    assert rec.target.name == "box" and np.array_equal(rec.target.vertices_mm, target.vertices_mm)
    assert rec.metadata == {"source": "test"}
    ((t_pose, pose),) = rec.poses()
    assert t_pose == 123 and pose["frame_id"] == 3 and pose["status"] == "no_target"


def test_schedule_follows_rosbag2_rule():
    frames = _frames(4, [100.0, 50.0])
    it = schedule(frames, rate=2.0, loop=True, start_ns=0)
    got = [next(it) for _ in range(6)]
    assert [g[0] for g in got] == list(range(6))
    # t - t0 = 0, 100, 150, 250 ms -> /2; the second pass starts one mean gap (250/3 ms) later
    assert [g[2] / 1e6 for g in got[:4]] == pytest.approx([0, 50, 75, 125])
    assert got[4][2] / 1e6 == pytest.approx((250 + 250 / 3) / 2, abs=1e-3)
    assert got[4][1] is frames[0]
    with pytest.raises(ValueError):
        next(schedule(frames, rate=0))


def _sim_link_imports() -> dict[str, set[str]]:
    """sim_link module → the sim_link modules it imports, function-local imports included."""
    import ast

    package = Path(__file__).resolve().parents[1] / "sim_link"
    graph = {}
    for path in sorted(package.glob("*.py")):
        found = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
            found |= {n.split(".")[1] for n in names if n.startswith("sim_link.")}
        graph[path.stem] = found & {p.stem for p in package.glob("*.py")}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every import circle (as a path that comes back to its start), found by depth-first search."""
    cycles, done = [], set()

    def visit(node, path):
        if node in path:
            cycles.append(path[path.index(node) :] + [node])
            return
        if node in done:
            return
        for nxt in sorted(graph.get(node, ())):
            visit(nxt, [*path, node])
        done.add(node)

    for node in sorted(graph):
        visit(node, [])
    return cycles


def test_sim_link_has_no_import_circle():
    graph = _sim_link_imports()
    assert {"camera_link", "recording"} <= graph["replay"]  # the checker sees the real imports
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]  # and finds a circle
    assert _cycles(graph) == []


def _subscriber(ctx, endpoint, stop, got):
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.SUBSCRIBE, b"")
    sock.setsockopt(zmq.LINGER, 0)
    sock.bind(endpoint)
    got.append(sock.getsockopt_string(zmq.LAST_ENDPOINT))
    while not stop.is_set():
        if sock.poll(20):
            parts = sock.recv_multipart()
            got.append((time.monotonic_ns(), decode_header(split_frame(parts)[0]).frame_id))
    sock.close(linger=0)


def test_replay_at_rate_1_keeps_recorded_gaps():
    frames = _frames(25, [20.0, 45.0, 30.0, 60.0])
    ctx = zmq.Context()
    stop, got = threading.Event(), []
    th = threading.Thread(target=_subscriber, args=(ctx, "tcp://127.0.0.1:*", stop, got), daemon=True)
    th.start()
    while not got:
        time.sleep(0.01)
    # a poses socket with nothing on it: the replayer only sends and listens
    dummy = ctx.socket(zmq.SUB)
    dummy.setsockopt(zmq.LINGER, 0)
    try:
        with CameraLink(got[0], ctx) as link:
            assert link.wait_for_subscriber(5.0)
            run = run_replay(frames, link, dummy, rate=1.0, drain_s=0.0)
        time.sleep(0.1)
    finally:
        stop.set()
        th.join(5)
        dummy.close(linger=0)
        ctx.term()
    received = got[1:]
    assert [fid for _, fid in received] == list(range(25))  # nothing lost, in order
    recorded = np.diff([f.t_ns for f in frames]) / 1e6
    arrived = np.diff([t for t, _ in received]) / 1e6
    # the pacing within a quarter of the typical gap: a loaded machine wakes late by a few ms (5.2 ms
    # median was seen on a shared CI machine), while a replay that ignored the gaps would be ~37 ms off
    assert np.median(np.abs(arrived - recorded)) < 0.25 * np.median(recorded), (recorded, arrived)
    assert abs(run.duration_s - (frames[-1].t_ns - frames[0].t_ns) / 1e9) < 0.5
    report = build_report(run, None)
    assert report["sent"] == 25 and report["dropped"] == 25  # no service: nothing answered, nothing hidden


# ---- through the real service -------------------------------------------------------------------


@pytest.fixture(scope="module")
def bop_and_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("hil_bop")
    tree = write_bop_tree(root, n_scenes=2, frames_per_scene=4)
    f0 = tree.frames[0]
    K_int = np.array([[0.8 * f0["K"][0, 0], 0, 48.0], [0, 0.8 * f0["K"][1, 1], 48.0], [0, 0, 1]])
    model = write_constant_model(root / "constant.onnx", f0["R"], f0["t_mm"], K_int, size_wh=(96, 96))
    return tree, model


@pytest.fixture()
def service(bop_and_model):
    from flightpose.estimate.model import load_model
    from flightpose.estimate.pipeline import Estimator
    from flightpose.service.config import ServiceConfig
    from flightpose.service.service import Service

    _, model_path = bop_and_model
    model = load_model(model_path, threads=2)
    ctx = zmq.Context()
    svc = Service(
        model,
        Estimator(model),
        ServiceConfig(
            frames="tcp://127.0.0.1:*", out="tcp://127.0.0.1:*", health_period_s=0.5, budget_ms=500.0
        ),
        ctx,
    )
    th = threading.Thread(target=svc.run, kwargs={"max_seconds": 60}, daemon=True)
    th.start()
    yield svc, ctx
    svc.request_stop()
    th.join(10)
    ctx.term()


def test_lockstep_loses_no_frame(bop_and_model, service):
    tree, _ = bop_and_model
    svc, ctx = service
    frames, target = bop_frames(tree.root, "testing", rate_hz=1000.0)  # 1 ms apart: far faster than served
    report = replay(frames * 3, target, svc.frames_endpoint, svc.out_endpoint, lockstep=True, context=ctx)
    assert report["sent"] == report["received"] == 24
    assert report["dropped"] == 0 and report["rejected"] == 0
    assert [r["seq"] for r in report["frames"]] == list(range(24))


def test_replay_accuracy_matches_eval(bop_and_model, service, tmp_path):
    from flightpose.measure.evaluate import evaluate

    tree, model_path = bop_and_model
    svc, ctx = service
    path = tmp_path / "bop.mcap"
    from sim_link.recording import bop_main

    assert bop_main(["--data", str(tree.root), "--out", str(path), "--rate", "20"]) == 0
    rec = Recording(path)
    frames = list(rec.frames())
    from sim_link.replay import OverlayCollector, write_overlays

    seen = OverlayCollector()
    report = replay(
        frames, rec.target, svc.frames_endpoint, svc.out_endpoint, lockstep=True, context=ctx, on_answer=seen
    )
    expected = evaluate(model_path, tree.root, "testing", threads=2)
    pictures = write_overlays(seen.shots, rec.target, tmp_path / "overlay", count=4)
    assert len(seen.shots) == 8 and [p.suffix for p in pictures] == [".jpg"] * 4 + [".png"]
    acc = report["accuracy"]
    assert report["dropped"] == 0 and acc["n_frames"] == expected["n_frames"] == 8
    for key in (
        "add_0.05d",
        "add_0.1d",
        "add_0.2d",
        "add_0.5d",
        "rep_2px",
        "rep_5px",
        "rep_10px",
        "rep_20px",
        "adi_0.1d",
        "detected",
    ):
        assert acc[key] == expected[key], key
    assert acc["add_0.1d"]["all"] == pytest.approx(100 / 8)  # frame 0 only: the test can fail
    for mine, theirs in zip(report["frames"], expected["frames"], strict=True):
        assert mine["image"] == theirs["image"] and mine["status"] == theirs["status"]
        # the wire carries a quaternion and metres: equal to rounding (arccos near 0 amplifies it)
        for k, tol in (("add_mm", 1e-9), ("rep_px", 1e-9), ("trans_mm", 1e-9), ("rot_deg", 1e-4)):
            assert mine[k] == pytest.approx(theirs[k], rel=1e-9, abs=tol), k


def test_faster_than_service_drops_instead_of_stalling(bop_and_model, service):
    tree, _ = bop_and_model
    svc, ctx = service
    frames, target = bop_frames(tree.root, "testing", rate_hz=2000.0)
    t0 = time.monotonic()
    report = replay(
        frames * 25, target, svc.frames_endpoint, svc.out_endpoint, rate=1.0, drain_s=1.0, context=ctx
    )
    assert time.monotonic() - t0 < 5.0
    assert report["sent"] == 200
    assert report["dropped"] > 0 and report["received"] + report["dropped"] == 200
    assert report["latency_ms"]["p50"] is not None


def test_connect_poses_times_out_without_service():
    ctx = zmq.Context()
    try:
        with pytest.raises(ConnectionError, match="no service"):
            connect_poses(ctx, "tcp://127.0.0.1:9", timeout_s=0.2)
    finally:
        ctx.term()


def test_record_a_live_stream(tmp_path):
    """The camera link binds; `flightpose record` listens in; what it wrote is what was sent."""
    from sim_link.recording import record_stream

    frames = _frames(8, [40.0])
    ctx = zmq.Context()
    out = tmp_path / "live.mcap"
    try:
        with CameraLink("@tcp://127.0.0.1:*", ctx) as link:
            result = []
            th = threading.Thread(
                target=lambda: result.append(
                    record_stream(
                        link.endpoint, out, duration_s=2.0, context=ctx, stop=lambda: len(result) > 0
                    )
                )
            )
            th.start()
            assert link.wait_for_subscriber(5.0)
            run_replay(frames, link, _null_sub(ctx), rate=1.0, drain_s=0.0)
            time.sleep(0.2)
            result.append("stop")
            th.join(5)
    finally:
        ctx.term()
    assert result[-1] == (8, 0)
    back = list(Recording(out).frames())
    assert [f.pixels for f in back] == [f.pixels for f in frames]
    assert [f.header["frame_id"] for f in back] == list(range(8))
    assert all(np.allclose(b.truth.t_mm, a.truth.t_mm) for a, b in zip(frames, back, strict=True))
    # paced: the receipts (log_time) span the 7 gaps of 40 ms. Load only delays a receipt, which can
    # shorten the gaps after it but not the time the sender took, so the bound is on the span, with
    # room for a first receipt delayed by 180 ms (under two busy loops on 2 cores a 45 ms allowance
    # failed once in ten suite runs); unpaced, 8 small frames arrive within a few ms.
    span_ms = (back[-1].t_ns - back[0].t_ns) / 1e6
    assert span_ms > 100.0, span_ms


def _null_sub(ctx):
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.LINGER, 0)
    return sock


def test_approach_frames_carry_truth():
    from sim_link.camera_link import approach_frames

    frames = list(approach_frames(3, rate_hz=10.0, size=128, t0_ns=0))
    h = decode_header(split_frame(frames[0].wire())[0])
    assert h.encoding == "bgr8" and (h.width, h.height) == (128, 128)
    assert len(frames[0].pixels) == 128 * 128 * 3
    assert [f.t_ns for f in frames] == [0, 100_000_000, 200_000_000]
    d = 178.4829
    assert frames[0].truth.t_mm[2] / d == pytest.approx(10.0, rel=1e-3)
    assert frames[-1].truth.t_mm[2] / d == pytest.approx(1.0, rel=1e-3)
    assert np.allclose(np.asarray(h.gt_t_m) * 1e3, frames[0].truth.t_mm)


def _demo_temp_files() -> set[str]:
    return {p.name for p in Path(tempfile.gettempdir()).iterdir() if p.name.startswith("flightpose-demo")}


def test_demo_runs_and_exits_0(bop_and_model, capsys, tmp_path):
    from sim_link.demo import main

    before = _demo_temp_files()
    assert main(["--model", str(tmp_path / "missing.onnx")]) == 2
    assert "not found" in capsys.readouterr().err
    _, model_path = bop_and_model
    assert (
        main(
            [
                "--model",
                str(model_path),
                "--frames",
                "6",
                "--rate",
                "10",
                "--json",
                str(tmp_path / "d.json"),
                "--overlay",
                str(tmp_path / "ov"),
                "--overlay-count",
                "3",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "overlay: 3 frames" in out and (tmp_path / "ov" / "contact_sheet.png").is_file()
    assert "frame    1/6" in out and "ADD-0.1d" in out and "sent 6" in out
    assert "service exit code 0" in out
    assert "d = the target's diameter, 178.5 mm" in out  # what `d` is, before the first "range … d"
    assert "frames rendered live" in out and "live-rendered camera at 10 Hz" in out
    assert "replay" not in out  # the frames were rendered live, not replayed from a recording
    assert _demo_temp_files() == before  # no log left behind


def test_demo_on_another_camera_shows_the_artifact_s_own_camera_beside_it(bop_and_model, capsys, tmp_path):
    """``--size`` other than the artifact's 1024²: the same approach follows at 1024² through a fresh
    service, and the two cameras' ADD-0.1d stand side by side (and in the JSON)."""
    from sim_link.demo import main

    _, model_path = bop_and_model
    out_json = tmp_path / "d.json"
    argv = [
        "--model",
        str(model_path),
        "--frames",
        "4",
        "--rate",
        "10",
        "--size",
        "256",
        "--json",
        str(out_json),
    ]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "the SwissCube camera at 256x256" in out and "the SwissCube camera at 1024x1024" in out
    assert "for comparison" in out and "| 256² (this run) |" in out and "| 1024² |" in out
    doc = json.loads(out_json.read_text())
    assert doc["native_camera"]["size"] == 1024 and "add_0.1d" in doc["native_camera"]["accuracy"]


def test_recorded_bad_frame_is_replayed_and_reported_rejected(bop_and_model, service):
    tree, _ = bop_and_model
    svc, ctx = service
    frames, target = bop_frames(tree.root, "testing", rate_hz=100.0, limit=2)
    bad = Frame(frames[-1].t_ns + 10_000_000, frames[0].header, frames[0].pixels[:100], frames[0].truth)
    report = replay([*frames, bad], target, svc.frames_endpoint, svc.out_endpoint, lockstep=True, context=ctx)
    assert report["sent"] == report["received"] == 3 and report["rejected"] == 1
    assert [r["status"] for r in report["frames"]][-1] == "rejected"
    assert report["accuracy"]["n_frames"] == 3 and report["accuracy"]["detected"]["all"] == pytest.approx(
        200 / 3
    )
