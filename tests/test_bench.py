"""`flightpose bench` (issue 7, item 5): its JSON figures, `--vs` ratios, and a runtime-only import set."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightpose.bench import STAGES, bench, main, synthetic_frames

try:
    from tests.bop_fixture import write_constant_model
except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
    from bop_fixture import write_constant_model

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from flightpose.camera import SWISSCUBE_K_INT, scale_intrinsics

    K_int = scale_intrinsics(np.asarray(SWISSCUBE_K_INT), 0.25)  # 128² internal camera
    return write_constant_model(
        tmp_path_factory.mktemp("bench") / "constant.onnx",
        np.eye(3),
        np.array([0.0, 0.0, 900.0]),
        K_int,
        size_wh=(128, 128),
    )


def test_json_has_the_figures(model, tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert (
        main(["--model", str(model), "--threads", "2", "--frames", "12", "--warmup", "2", "--json", str(out)])
        == 0
    )
    printed = capsys.readouterr().out
    assert "end_to_end" in printed and "FPS" in printed and "peak RSS" in printed
    doc = json.loads(out.read_text())
    assert doc["scenario"] == "SingleStream" and doc["timed_frames"] == 12 and doc["warmup_frames"] == 2
    (r,) = doc["results"]
    assert r["frames"] == 12 and r["fps"] > 0 and r["first_frame_ms"] > 0
    assert r["model"]["sha256"] and r["model"]["input_size"] == [128, 128]
    for stage in STAGES:
        v = r["latency_ms"][stage]
        assert 0 <= v["p50"] <= v["p90"] <= v["p99"] <= v["max"], stage
    lat = r["latency_ms"]
    # end to end covers every stage of the same frames
    assert lat["end_to_end"]["mean"] >= sum(lat[s]["mean"] for s in STAGES[:-1]) * 0.999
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
    assert set(ratios) >= {"end_to_end_p50", "end_to_end_p90", "session_p50", "fps"}
    assert ratios["end_to_end_p50"] == pytest.approx(
        b["latency_ms"]["end_to_end"]["p50"] / a["latency_ms"]["end_to_end"]["p50"]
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
        "import sys; from flightpose.bench import bench; bench(sys.argv[1], threads=1, frames=2, warmup=0); "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'export', 'sim_link')]; "
        "assert not bad, bad"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(model)], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
