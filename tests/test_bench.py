"""`flightpose bench`: its JSON figures, `--vs` ratios, a runtime-only import set, the flight scene it
plays without `--data`, and a stream paced at the camera's rate taking `flightpose eval --track`'s paths.
Structure and paths only: the timing checks are `benchmarks/`'s."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightpose.measure.bench import bench, main
from flightpose.measure.bench_frames import synthetic_frames
from flightpose.measure.bench_report import FOVEA_STAGES, STAGES, TOTAL, format_bench

try:
    from tests.bop_fixture import write_bop_tree, write_constant_model, write_two_pass_model
except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
    from bop_fixture import write_bop_tree, write_constant_model, write_two_pass_model

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "cube.onnx"
needs_model = pytest.mark.skipif(not MODEL.is_file(), reason="models/cube.onnx is not in this checkout")


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from flightpose.core.intrinsics import SWISSCUBE_K_INT, scale_intrinsics

    K_int = scale_intrinsics(np.asarray(SWISSCUBE_K_INT), 0.25)  # 128² internal camera
    return write_constant_model(
        tmp_path_factory.mktemp("bench") / "constant.onnx",
        np.eye(3),
        np.array([0.0, 0.0, 900.0]),
        K_int,
        size_wh=(128, 128),
    )


def test_stages_are_the_services_by_their_wire_names():
    """The bench's columns come from telemetry.STAGES (less queue and parse, which a frame from memory
    skips, plus the pose filter's update), and the end-to-end one is the wire's timings_ms.total."""
    from flightpose.estimate.record import FrameRecord
    from flightpose.wire import protocol as P
    from flightpose.wire import telemetry as T

    assert TOTAL == "total" == list(P.StageTimes.model_fields)[-1]
    wire = ("decode", "warp", "session", "fusion", "fovea_warp", "fovea_session", "fovea_fusion", "refine")
    assert STAGES == (*wire, "track", "total")  # the JSON's latency_ms keys
    assert set(STAGES) - {"track"} == set(T.STAGE_NAMES) - {"queue", "parse"}
    assert FOVEA_STAGES == ("fovea_warp", "fovea_session", "fovea_fusion")
    assert set(FrameRecord().times_ms()) <= set(STAGES)  # every stage the estimator times has a column


def test_json_has_the_figures(model, tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert (
        main(["--model", str(model), "--threads", "2", "--frames", "12", "--warmup", "2", "--json", str(out)])
        == 0
    )
    printed = capsys.readouterr().out
    assert "  total " in printed and "FPS" in printed and "peak RSS" in printed
    doc = json.loads(out.read_text())
    assert doc["scenario"] == "SingleStream" and doc["timed_frames"] == 12 and doc["warmup_frames"] == 2
    (r,) = doc["results"]
    assert r["frames"] == 12 and r["fps"] > 0 and r["first_frame_ms"] > 0
    assert r["model"]["sha256"] and r["model"]["input_size"] == [128, 128]
    for stage in STAGES:
        v = r["latency_ms"][stage]
        if stage in (*FOVEA_STAGES, "refine"):  # a wide-only artifact without a mesh runs neither
            assert v["p50"] is None and r["passes"] == "wide", stage
            continue
        assert 0 <= v["p50"] <= v["p90"] <= v["p99"] <= v["max"], stage
    lat = r["latency_ms"]
    # end to end covers every stage of the same frames
    wide_stages = [s for s in STAGES[:-1] if s not in (*FOVEA_STAGES, "refine")]
    assert lat["total"]["mean"] >= sum(lat[s]["mean"] for s in wide_stages) * 0.999
    assert sum(r["statuses"].values()) == 12
    assert doc["rss_peak_bytes"] > 10 * 2**20
    s = doc["system"]
    assert s["cpu"] and s["cores_usable"] >= 1
    assert s["threads"]["onnxruntime_intra_op"] == 2 and s["threads"]["opencv"] >= 1
    assert s["versions"]["onnxruntime"]


def test_vs_interleaves_and_gives_ratios(model):
    doc = bench(str(model), threads=1, frames=6, warmup=1, vs=str(model))
    a, b = doc["results"]
    assert a["frames"] == b["frames"] == 6
    ratios = doc["ratios"]["vs_over_model"]
    assert set(ratios) >= {"total_p50", "total_p90", "session_p50", "fps"}
    assert ratios["total_p50"] == pytest.approx(
        b["latency_ms"]["total"]["p50"] / a["latency_ms"]["total"]["p50"]
    )


def test_duration_mode_and_missing_model(model, tmp_path, capsys):
    doc = bench(str(model), threads=1, frames=None, duration_s=0.2, warmup=0)
    assert doc["timed_frames"] >= 1 and doc["wall_s"] >= 0.2
    assert main(["--model", str(tmp_path / "nope.onnx")]) == 2
    assert "not found" in capsys.readouterr().err


def test_frames_are_jpeg_of_the_known_camera():
    kp = np.array([[x, y, z] for x in (-50.0, 50.0) for y in (-50.0, 50.0) for z in (-50.0, 50.0)])
    frames, K = synthetic_frames(kp, n=3)
    assert len(frames) == 3 and all(f[:2] == b"\xff\xd8" for f in frames)
    assert K[0, 0] == pytest.approx(607.573)
    assert frames[0] != frames[1]


def test_bench_is_runtime_only(model):
    code = (
        "import sys; from flightpose.measure.bench import bench; bench(sys.argv[1], threads=1, frames=2, warmup=0); "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'export', 'sim_link')]; "
        "assert not bad, bad"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(model)], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_two_pass_model_on_dataset_frames_times_the_fovea_stages(tmp_path):
    """Real frames from a BOP tree (--data) and an artifact trained for the fovea pass: the fovea
    stages are timed on the frames where the wide pass found the target, and end to end covers both."""
    root = write_bop_tree(tmp_path / "bop").root
    two_pass = write_two_pass_model(tmp_path / "two_pass.onnx")
    out = tmp_path / "b.json"
    args = [
        "--model",
        str(two_pass),
        "--data",
        str(root),
        "--frames",
        "6",
        "--warmup",
        "1",
        "--json",
        str(out),
    ]
    assert main(args) == 0
    (r,) = json.loads(out.read_text())["results"]
    assert r["passes"] == "both" and r["pose_from"].get("fovea", 0) == 6
    lat = r["latency_ms"]
    ran = [s for s in STAGES if s != "refine"]  # the test artifact carries no mesh: nothing refined
    assert lat["refine"]["p50"] is None
    for stage in ran:
        assert 0 <= lat[stage]["p50"] <= lat[stage]["max"], stage
    assert lat["total"]["mean"] >= sum(lat[s]["mean"] for s in ran[:-1]) * 0.999
    assert r["fovea"]["rotations"] == 1  # the artifact's (no override)
    # an override of the final pass's quarter-turn views: each view is one more session run
    calls = []
    from flightpose.estimate import model as model_module

    original = model_module.FlightModel.run

    original_many = model_module.FlightModel.run_many

    def counted(self, image):
        calls.append(image.shape)
        return original(self, image)

    def counted_many(self, images):  # the views side by side on single-thread sessions
        calls.extend(image.shape for image in images)
        return original_many(self, images)

    model_module.FlightModel.run = counted
    model_module.FlightModel.run_many = counted_many
    try:
        assert main(args + ["--fovea-rotations", "4"]) == 0
    finally:
        model_module.FlightModel.run = original
        model_module.FlightModel.run_many = original_many
    (r4,) = json.loads(out.read_text())["results"]
    assert r4["fovea"]["rotations"] == 4
    passes = r4["fovea"]["iterations"]
    # per frame (1 warm-up + 6 timed): the wide pass, passes - 1 fovea passes, 4 views in the final one
    assert len(calls) == 7 * (1 + passes - 1 + 4), (len(calls), passes)


def test_track_runs_serve_s_loop_paced_and_closed_loop_is_labelled_time_compressed(tmp_path):
    """--track: the split's frames as a stream in time order; once the filter holds a track (from the
    first pose), its prediction places the fovea pass and those frames skip the wide pass, so the wide
    stages are timed over fewer frames than end to end. Paced by default (the set's 5 Hz, the stream's
    own stamps); --closed-loop takes the same paths here (no detector) and says it compressed time."""
    root = write_bop_tree(tmp_path / "bop", n_scenes=1, frames_per_scene=8).root
    two_pass = write_two_pass_model(tmp_path / "two_pass.onnx")
    for closed in (False, True):
        doc = bench(
            str(two_pass), frames=8, warmup=1, data=str(root), n_images=8, track=True, closed_loop=closed
        )
        (r,) = doc["results"]
        placed = r["pose_from"].get("fovea (placed by the track)", 0)
        # frames 2…8 of the stream: a tentative track (TrackConfig.place_fovea_when_tentative) places it too
        assert placed == 7, r["pose_from"]
        assert r["latency_ms"]["session"]["n"] == 8 - placed and r["latency_ms"]["total"]["n"] == 8
        assert r["latency_ms"]["fovea_session"]["n"] == 8
        assert r["loop"]["frames"] == 8  # the warm-up frame is not counted
        if closed:
            assert "TIME-COMPRESSED" in doc["frames_source"] and r["pacing"]["time_compression"] > 0
            assert "TIME-COMPRESSED" in format_bench(doc)
        else:
            assert doc["scenario"] == "paced stream" and "paced at the camera's 5 Hz" in doc["frames_source"]
            assert r["pacing"]["paced"] and r["pacing"]["frames"] == 8 and r["fps"] <= 5.0 + 1e-9
            assert doc["wall_s"] >= 8 / 5.0 - 1e-9  # eight frame periods of the camera, at least


def test_raw_encodings_go_through_the_services_decode(tmp_path, capsys):
    """--encoding bgr8 / mono8: the same frames sent as raw pixels, decoded by protocol.decode_pixels
    (the service's path) — the same poses as their JPEG files; a mono8 stream to a colour-only model is
    refused as the service refuses it (mode_not_supported), naming the modes."""
    from flightpose.measure.bench_frames import encode_frames

    root = write_bop_tree(tmp_path / "bop", n_scenes=1, frames_per_scene=4).root
    two_pass = write_two_pass_model(tmp_path / "two_pass.onnx")
    docs = {
        enc: bench(str(two_pass), frames=4, warmup=0, data=str(root), n_images=4, encoding=enc)
        for enc in ("jpeg", "bgr8")
    }
    assert docs["bgr8"]["encoding"] == "bgr8" and "raw bgr8" in docs["bgr8"]["frames_source"]
    a, b = (docs[e]["results"][0] for e in ("jpeg", "bgr8"))
    assert a["statuses"] == b["statuses"] and a["pose_from"] == b["pose_from"]
    frames = encode_frames([(p.read_bytes(), np.eye(3)) for p in sorted(root.rglob("*.jpg"))[:1]], "mono8")
    ((frame, _),) = frames
    assert frame.header.encoding == "mono8" and len(frame.payload) == frame.header.width * frame.header.height
    code = main(
        [
            "--model",
            str(two_pass),
            "--data",
            str(root),
            "--encoding",
            "mono8",
            "--frames",
            "1",
            "--warmup",
            "0",
            "--images",
            "1",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "mono8" in err and "colour" in err


def test_the_budget_verdict_divides_by_the_session_alone_where_the_bench_timed_it():
    """The flight budget: met by ≥ 60 FPS with p99 ≤ 30 ms, or by p99 ≤ 5× the session's p50 — the
    session timed alone between the loop's frames where the document has it, else the frames' own
    session stage (the single-frame path runs it every frame)."""
    from flightpose.measure.bench_report import budget_verdict, format_budget

    single = {"fps": 20.0, "latency_ms": {"total": {"p99": 45.0}, "session": {"p50": 10.0}}}
    v = budget_verdict(single)
    assert v["ratio"] == 4.5 and v["met"] and v["session_source"] == "the frames' session stage"
    loop = {
        "fps": 50.0,
        "latency_ms": {"total": {"p99": 33.0}, "session": {"p50": 3.0}},  # one acquisition's session
        "session_reference_ms": {"p50": 11.0},
    }
    v = budget_verdict(loop)
    assert v["session_p50_ms"] == 11.0 and v["ratio"] == 3.0 and v["met"]
    assert "3.0× the session's p50 11.00 ms (the session alone, between frames) — met" in format_budget(v)
    loop["session_reference_ms"] = {"p50": 6.0}
    assert not budget_verdict(loop)["met"]  # 5.5×, and 50 FPS / 33 ms misses the absolute budget
    loop["fps"], loop["latency_ms"]["total"]["p99"] = 61.0, 29.0
    assert budget_verdict(loop)["met"]
    assert budget_verdict({"fps": None, "latency_ms": {}}) is None


def test_a_paced_run_s_verdict_judges_the_camera_s_rate():
    """A paced run's FPS is the rate it answered the camera at: a 10 Hz stream cannot meet the 60 FPS
    half of the budget, only the ratio one; the verdict says it was paced."""
    from flightpose.measure.bench_report import budget_verdict, format_budget

    paced = {
        "fps": 10.0,
        "latency_ms": {"total": {"p99": 25.0}, "session": {"p50": 3.0}},
        "session_reference_ms": {"p50": 10.0},
        "pacing": {"paced": True, "rate_hz": 10.0},
    }
    v = budget_verdict(paced)
    assert v["paced_hz"] == 10.0 and v["met"] and "paced: the camera's 10 Hz" in format_budget(v)
    paced["latency_ms"]["total"]["p99"] = 55.0
    assert not budget_verdict(paced)["met"]


class _SlowRunner:
    """A loop that takes 25 ms a frame (a 100 Hz camera outruns it), the frames it ran in order."""

    def __init__(self):
        self.queued, self.waits, self.ran, self.streams, self.budgeted = 0, [], [], 0, True
        self.detector, self.session_reference = None, []

    def step(self, frame, K, record=True, stamp=None, released=None, index=0):
        import time

        time.sleep(0.025)
        if record:
            self.ran.append(index)
        return 25.0

    def new_stream(self):
        self.streams += 1

    def settle(self):
        pass

    def begin_timing(self):
        pass

    def time_session(self):
        pass


def test_a_paced_run_keeps_the_newest_frame_and_a_superseded_one_fails_the_budget():
    """As serve's queue: a frame a newer one has followed by the time the loop is free is not run
    (superseded), the stream's starts still begin a new stream; the verdict is not met with any."""
    from flightpose.measure.bench_clock import paced_run
    from flightpose.measure.bench_frames import Stream
    from flightpose.measure.bench_report import budget_verdict, format_budget

    runner = _SlowRunner()
    stamps = [k / 100.0 for k in range(10)] * 2  # two sequences of 10 frames at 100 Hz
    got = Stream([(None, None)] * 20, [0, 10], stamps, 100.0, None)
    wall, pacing = paced_run(runner, got, frames=20, duration_s=None, warmup=0)
    assert pacing["superseded_frames"] > 5 and len(runner.ran) + pacing["superseded_frames"] == 20
    assert runner.ran == sorted(runner.ran) and runner.streams == 2 and runner.budgeted
    result = {
        "fps": 40.0,
        "latency_ms": {"total": {"p99": 40.0}},
        "session_reference_ms": {"p50": 10.0},
        "pacing": pacing,
    }
    v = budget_verdict(result)
    assert v["ratio"] == 4.0 and not v["met"] and "superseded (no answer)" in format_budget(v)
    from export.card import _budget_line
    from export.readme import _verdict

    n = pacing["superseded_frames"]  # the card and the README say why, too
    assert f"{n} frames superseded (no answer) — **not met**" in _budget_line(result)[0]
    assert _verdict(v) == f"not met ({n} unanswered)"
    runner = _SlowRunner()
    paced_run(runner, got, frames=20, duration_s=None, warmup=0, lockstep=True)
    assert len(runner.ran) == 20 and not runner.budgeted  # simulated time: every frame, no wall budget


def test_release_offsets_follow_the_stamps_and_chain_the_sequences():
    from flightpose.measure.bench_frames import release_offsets

    offsets, span = release_offsets([0.0, 0.1, 0.3, 0.0, 0.1], [0, 3], 0.1)
    assert offsets == pytest.approx([0.0, 0.1, 0.3, 0.4, 0.5]) and span == pytest.approx(0.6)


def test_the_flight_scene_plays_forth_and_back_as_one_stream(tmp_path):
    """Cycled, the flight scene goes on as one stream (forwards, then backwards: a closed path) with
    the camera's stamps running on, where a BOP split's stream starts over at each pass."""
    from flightpose.measure.bench_frames import Stream, Truth, forth_and_back

    poses = [(np.eye(3), np.array([0.0, 0.0, z])) for z in (1.0, 2.0, 3.0, 4.0)]
    s = forth_and_back(
        Stream(list("abcd"), [0], [5.0, 5.1, 5.2, 5.3], 10.0, Truth(poses, np.zeros((1, 3)), 1.0))
    )
    assert s.frames == list("abcdcb") and s.periodic and s.starts == [0]
    assert s.stamps == pytest.approx([5.0, 5.1, 5.2, 5.3, 5.4, 5.5])
    assert [t[2] for _, t in s.truth.poses] == [1.0, 2.0, 3.0, 4.0, 3.0, 2.0]
    with pytest.raises(ValueError, match="one sequence"):
        forth_and_back(s._replace(starts=[0, 2]))
    two_pass = write_two_pass_model(tmp_path / "two_pass.onnx")  # no mesh: no detector, cheap frames
    doc = bench(str(two_pass), frames=9, warmup=0, n_images=3, track=True, per_frame=True)
    (r,) = doc["results"]
    log = r["frames_log"]
    assert [f["index"] for f in log] == [0, 1, 2, 3, 0, 1, 2, 3, 0]  # a pass: frames 0, 1, 2, 1
    assert [f["stamp"] for f in log] == pytest.approx([k / 10.0 for k in range(9)])  # on, not over
    assert "played forwards then backwards (4 frames a pass" in doc["frames_source"]


def test_the_flight_scene_is_a_shipped_bop_approach_with_ground_truth():
    """The scene bench plays without --data: one sequence of 40 JPEG frames of the 1024² SwissCube camera,
    10 Hz, 10 → 2 diameters, its true poses and mesh; small enough to ship (package data)."""
    from flightpose.bop.layout import recorded_frame_rate_hz
    from flightpose.bop.reader import BopDataset
    from flightpose.measure.bench_frames import SCENE, SCENE_SPLIT, stream

    got = stream(str(SCENE), SCENE_SPLIT, 1000)
    assert (
        len(got.frames) == 40 and got.starts == [0] and got.rate_hz == recorded_frame_rate_hz(SCENE) == 10.0
    )
    assert got.stamps == pytest.approx([k / 10.0 for k in range(40)])
    assert all(jpeg[:2] == b"\xff\xd8" and lens.is_pinhole for jpeg, _, lens in got.frames)
    d = BopDataset(SCENE).diameter(1)
    depths = [t[2] / d for _, t in got.truth.poses]
    assert depths[0] == pytest.approx(10.0, abs=0.05) and depths[-1] == pytest.approx(2.0, abs=0.05)
    assert got.truth.points.shape == (1000, 3) and got.truth.diameter_mm == d
    assert sum(p.stat().st_size for p in SCENE.rglob("*") if p.is_file()) < 4 * 2**20
    # pyproject ships every file of it
    import tomllib

    globs = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    shipped = {p for g in globs["flightpose.measure"] for p in SCENE.parent.glob(g)}
    assert shipped == {p for p in SCENE.rglob("*") if p.is_file()}


def test_the_scene_generator_writes_the_shipped_scene(tmp_path):
    """python -m sim_link.bench_scene at its defaults renders the shipped scene: the same ground truth and
    camera, the same frames (up to the JPEG codec's rounding)."""
    import cv2

    from flightpose.measure.bench_frames import SCENE
    from sim_link.bench_scene import main as scene_main

    assert scene_main(["--out", str(tmp_path / "scene")]) == 0
    for rel in ("testing.txt", ".synth/config.json", "testing/seq_000000/000000/scene_gt.json"):
        assert (tmp_path / "scene" / rel).read_text() == (SCENE / rel).read_text(), rel
    for k in (0, 39):
        rel = f"testing/seq_000000/000000/rgb/{k:06d}.jpg"
        a, b = (cv2.imread(str(root / rel)).astype(np.int16) for root in (tmp_path / "scene", SCENE))
        assert np.abs(a - b).mean() < 0.5, rel


@needs_model
def test_bench_without_data_runs_serve_s_default_path_on_the_flight_scene(tmp_path, capsys):
    """No --data: the shipped artifact through serve's default path (the stream loop, its detector process
    beside it) on the flight scene, paced at its 10 Hz: the loop is given the stream's own stamps, each
    frame's latency counts from its scheduled capture, the answers are scored (ADD-0.1d) and the report
    opens with the path, the latency and the budget's verdict."""
    out = tmp_path / "b.json"
    assert main(["--model", str(MODEL), "--frames", "12", "--warmup", "2", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    head = printed.splitlines()[:5]
    assert "the flight scene" in head[1] and "paced at the camera's 10 Hz" in head[1]
    assert head[2].startswith("path: serve's default: the stream loop") and "detector process" in head[2]
    assert head[3].startswith("latency from capture: p50")
    assert head[4].startswith("flight budget") and head[4].endswith(("— met", "— not met"))
    doc = json.loads(out.read_text())
    (r,) = doc["results"]
    assert doc["data"] is None and doc["scenario"] == "paced stream" and doc["timed_frames"] == 12
    assert r["pacing"]["paced"] and r["pacing"]["rate_hz"] == 10.0 and r["fps"] <= 10.0 + 1e-9
    log = r["frames_log"]
    # a frame a newer one followed before the loop was free is superseded, as serve's queue does (a loaded
    # host: the suite's other workers), counted and not run
    index = [f["index"] for f in log]
    assert index == sorted(set(index)) and set(index) <= set(range(12))
    assert len(index) + r["pacing"]["superseded_frames"] == 12
    assert [f["stamp"] for f in log] == pytest.approx([k / 10.0 for k in index])  # not the wall clock
    assert all(f["total_ms"] >= f["service_ms"] for f in log)  # from the scheduled capture
    assert (
        r["loop"]["frames"] == len(log) and r["loop"]["acquisition"] >= 1 and r["loop"]["detector_runs"] >= 1
    )
    assert sum(r["statuses"].values()) == sum(r["pose_from"].values()) == len(log)
    # the refinement's starts per frame: each frame's count, the distribution in the JSON and the text
    starts = [f["refine_starts"] for f in log]
    assert r["refine_starts"] == {str(k): starts.count(k) for k in sorted(set(starts) - {0})}
    assert any(line.startswith("  refinement starts per frame: ") for line in printed.splitlines())
    assert r["accuracy"]["frames"] == 12 and 0.0 <= r["accuracy"]["add_0.1d_pct"] <= 100.0
    assert r["session_reference_ms"]["n"] >= 8


@needs_model
def test_the_stream_at_the_camera_s_time_takes_eval_s_paths(tmp_path):
    """bench's stream in lock-step at the camera's simulated time (each frame with its own stamp, once
    the detector process is free: its pose of a frame fused at the next) answers the flight scene's first
    12 frames by the paths ``evaluate(track=True)`` takes on them (its InlineDetector: the same lag),
    within one frame, and scores the same ADD-0.1d within one frame."""
    import shutil

    from flightpose.measure.bench_frames import SCENE
    from flightpose.measure.evaluate import evaluate

    doc = bench(str(MODEL), frames=12, warmup=2, n_images=12, track=None, lockstep=True, per_frame=True)
    (r,) = doc["results"]
    assert doc["scenario"] == "lock-step stream" and r["fps"] is None  # paths only: no timing
    assert r["path"].endswith("a network start's further starts in a worker process")  # 2 threads: the pool
    # the same 12 frames as a split of their own
    root = tmp_path / "scene"
    shutil.copytree(SCENE, root)
    lines = (root / "testing.txt").read_text().splitlines()[:12]
    (root / "first.txt").write_text("\n".join(lines) + "\n")
    ev = evaluate(MODEL, root, "first", track=True, threads=2)
    theirs = [(f["status"], f["pose_from"]) for f in ev["frames"]]
    ours = [(f["status"], f["pose_from"]) for f in r["frames_log"]]
    assert len(theirs) == len(ours) == 12
    assert sum(a != b for a, b in zip(theirs, ours, strict=True)) <= 1, (theirs, ours)
    assert abs(r["accuracy"]["add_0.1d_pct"] - ev["add_0.1d"]["all"]) <= 100 / 12 + 1e-9


def test_the_bench_names_the_start_pool_where_it_runs():
    """The path in words says where a network start's further starts are fitted (``refine.pool``)."""
    from flightpose.measure.bench_report import path_words

    assert path_words(False, False, True).endswith(
        "the pose filter's update, a network start's further starts in a worker process"
    )
    assert path_words(False, False, False).endswith("the pose filter's update")
    assert "detector process, a network start's further starts" in path_words(True, True, True)
    assert "worker" not in path_words(True, False, True)  # no mesh: nothing refined
