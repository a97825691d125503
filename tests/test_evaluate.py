"""`flightpose eval` gives the numbers its own metrics functions give.

The artifact is a real ONNX file (tests/bop_fixture.write_constant_model) that predicts one fixed pose:
the pose of frame 0. So frame 0 is right, every other frame is wrong, and the expected table is known
by hand as well as through flightpose.measure.metrics.
"""

import json

import cv2
import numpy as np
import pytest

from flightpose.bop.reader import BopDataset
from flightpose.core.geometry import matrix_to_quaternion
from flightpose.estimate.model import load_model
from flightpose.estimate.pipeline import Estimator
from flightpose.measure import metrics
from flightpose.measure.eval_cli import main
from flightpose.measure.evaluate import evaluate

try:
    from tests.bop_fixture import tiny_tree_and_model, write_constant_model
except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
    from bop_fixture import tiny_tree_and_model, write_constant_model


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_tree_and_model(tmp_path_factory.mktemp("bop"), silent_levels=(2,))


def test_eval_matches_metrics_functions(tiny):
    tree, model_path = tiny
    model = load_model(model_path, threads=1)
    result = evaluate(model, tree.root, "testing", per_level=True)

    # The same numbers, straight from the metrics functions.
    ds = BopDataset(tree.root)
    records = ds.split("testing")
    pts = metrics.sample_vertices(ds.load_mesh(1).vertices, 1000, seed=0)
    d = ds.diameter(1)
    est = Estimator(model)
    R_est, t_est, add_d, adi_d, rep_px, speed = [], [], [], [], [], []
    for r in records:
        pose, _ = est.estimate(cv2.imread(str(r.image_path)), r.K)
        assert pose.ok
        R_est.append(pose.R)
        t_est.append(pose.t)
        add_d.append(metrics.add(pose.R, pose.t, r.R, r.t_mm, pts) / d)
        adi_d.append(metrics.adi(pose.R, pose.t, r.R, r.t_mm, pts) / d)
        rep_px.append(metrics.rep(pose.R, pose.t, r.R, r.t_mm, pts, r.K))
        speed.append(
            metrics.speed_score(matrix_to_quaternion(pose.R), pose.t, matrix_to_quaternion(r.R), r.t_mm)
        )
    labels, edges = metrics.depth_bins_equal_thirds([r.t_mm[2] for r in records])
    table = metrics.accuracy_table(add_d, rep_px, labels)
    for key, row in table.items():
        for b, v in row.items():
            assert result[key][b] == pytest.approx(v), (key, b)
    wdr = metrics.wdr_accuracy(
        R_est, t_est, [r.R for r in records], [r.t_mm for r in records], ds.load_mesh(1).vertices, d
    )
    for key, row in wdr.items():
        assert result[key] == pytest.approx(row)
    adi_table = metrics.binned_accuracy(adi_d, labels, metrics.ADD_THRESHOLDS_D, "adi_{:g}d")
    assert result["adi_0.1d"] == pytest.approx(adi_table["adi_0.1d"])
    assert result["speed"]["all"] == pytest.approx(np.mean(speed))
    assert result["depth_edges_mm"] == pytest.approx(edges.tolist())
    assert result["n_frames"] == 6 and result["n_per_bin"] == {"near": 2, "medium": 2, "far": 2}

    # And by hand: only frame 0 (near) has the model's pose.
    assert add_d[0] < 1e-6 and min(add_d[1:]) > 0.5
    assert result["add_0.1d"] == pytest.approx({"near": 50.0, "medium": 0.0, "far": 0.0, "all": 100 / 6})
    assert result["rep_2px"]["all"] == pytest.approx(100 / 6)
    # Per level: P3 and P4 alone see the target, P5 is silent -> no pose -> a failure everywhere.
    per = result["per_level"]
    assert list(per) == ["P3", "P4", "P5", "fusion"]
    assert per["P3"]["add_0.1d"]["near"] == 50.0 and per["P5"]["add_0.1d"]["all"] == 0.0
    assert per["P5"]["detected"]["all"] == 0.0 and per["fusion"]["add_0.1d"] == result["add_0.1d"]


def test_missing_prediction_is_a_failure(tiny, tmp_path):
    tree, _ = tiny
    f0 = tree.frames[0]
    silent = write_constant_model(
        tmp_path / "silent.onnx", f0["R"], f0["t_mm"], f0["K"], silent_levels=(0, 1, 2)
    )
    result = evaluate(silent, tree.root, limit=3)
    assert result["n_frames"] == 3
    assert result["add_0.5d"]["all"] == 0.0 and result["rep_20px"]["all"] == 0.0
    assert result["detected"]["all"] == 0.0 and result["speed"]["all"] is None
    assert [f["status"] for f in result["frames"]] == ["no_target"] * 3


def test_cli_prints_table_and_writes_json_and_plot(tiny, tmp_path, capsys):
    tree, model_path = tiny
    out, png = tmp_path / "eval.json", tmp_path / "eval.png"
    rc = main(
        [
            "--model",
            str(model_path),
            "--data",
            str(tree.root),
            "--json",
            str(out),
            "--plot",
            str(png),
            "--per-level",
            "--threads",
            "1",
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "ADD-0.1d %" in text and "REP-5px %" in text and "ADI-0.1d" in text and "SPEED" in text
    assert "L3 (P5)" in text and "fusion" in text
    data = json.loads(out.read_text())
    assert set(data["add_0.1d"]) == {"near", "medium", "far", "all"}
    for key in (
        "add_0.05d",
        "add_0.2d",
        "add_0.5d",
        "rep_2px",
        "rep_5px",
        "rep_10px",
        "rep_20px",
        "adi_0.1d",
        "speed",
        "per_level",
        "n_frames",
    ):
        assert key in data
    assert data["add_0.1d"]["near"] == 50.0 and len(data["frames"]) == 6
    assert cv2.imread(str(png)) is not None


def test_cli_errors_name_the_file(tiny, capsys):
    tree, model_path = tiny
    assert main(["--model", str(model_path), "--data", str(tree.root), "--split", "validation"]) == 2
    assert "validation.txt" in capsys.readouterr().err
    assert main(["--model", str(tree.root / "nope.onnx"), "--data", str(tree.root)]) == 2
    assert "nope.onnx" in capsys.readouterr().err


def test_summary_gives_the_range_error_along_the_line_of_sight():
    from flightpose.measure.eval_report import format_table
    from flightpose.measure.scoring import summarize

    rng = np.random.default_rng(1)
    frames = []
    for k in range(30):
        depth = 200.0 + 40.0 * k
        t_true = np.array([0.1, -0.2, 1.0]) * depth
        scale = 1.03 if k < 10 else 1.0 + rng.choice([-0.01, 0.01])  # near: 3 % long; else ±1 %
        frames.append(
            {
                "depth_mm": depth,
                "status": "ok",
                "t_mm": list(t_true * scale),
                "t_true_mm": list(t_true),
                **dict(
                    add_mm=1.0, adi_mm=1.0, rep_px=1.0, rot_deg=2.0 + k % 3, trans_mm=1.0, e_q=0.0, e_t=0.0
                ),
            }
        )
    frames.append({**frames[-1], "status": "no_target", "t_mm": None, "rot_deg": None, "add_mm": None})
    out = summarize(frames, 100.0)
    r = out["range_error_pct"]
    assert r["median"]["near"] == pytest.approx(3.0) and r["median_abs"]["near"] == pytest.approx(3.0)
    assert r["median_abs"]["far"] == pytest.approx(1.0)
    assert out["rotation_error_deg_median"]["all"] == pytest.approx(3.0)
    text = format_table({**out, "diameter_mm": 100.0})
    assert "range bias %" in text and "rotation error" in text


def test_path_report_counts_paths_scores_nees_and_frames_made_worse():
    from flightpose.measure.eval_report import format_paths
    from flightpose.measure.scoring import path_report

    def frame(path, add, net=None, score=None, nees=5.0, skipped="", status="ok"):
        return dict(status=status, pose_from=path, add_mm=add, network_add_mm=net, refine_score=score,
                    refine_skipped=skipped, nees=nees)  # fmt: skip

    frames = [
        frame("refined", 5.0, 30.0, 0.9, 4.0),  # made better (diameter 100: cut 10 mm)
        frame("refined", 20.0, 5.0, 0.8, 20.0),  # made worse
        frame("refined", 3.0, 4.0, 0.95, 6.0),
        frame("fovea", 8.0, 8.0, 0.3, 9.0, "not_converged"),
        frame("wide", None, None, None, None, status="no_target"),
    ]
    rep = path_report(frames, 100.0)
    assert rep["pose_from"] == {"refined": 3, "fovea": 1}
    assert rep["refine_skipped"] == {"not_converged": 1}
    assert rep["made_better"] == {"frames": 1, "pct": pytest.approx(100 / 3)}
    assert rep["made_worse"] == {"frames": 1, "pct": pytest.approx(100 / 3)}
    assert rep["nees"]["refined"]["median"] == 6.0 and rep["nees"]["refined"][
        "inside_95_pct"
    ] == pytest.approx(200 / 3)
    assert rep["refine_score"]["p50"] == pytest.approx(0.85)
    text = format_paths(rep)
    assert "made worse 1" in text and "NEES (refined" in text
    assert rep["alternative"] == 0 and rep["faint_cell"] == 0 and "alternative starts" not in text
    frames[0]["refine_alternative"] = True  # an alternative start won it
    frames[1]["faint_cell"] = True  # the faint-cell search placed it
    frames[4]["faint_cell"] = True  # ... and found nothing the refinement confirmed: not a pose
    frames[2]["refine_turned"] = True  # a turned start won it
    rep = path_report(frames, 100.0)
    assert rep["alternative"] == 1 and rep["turned"] == 1 and rep["faint_cell"] == 1
    assert (
        "alternative starts won 1 refined poses, turned starts 1; the faint-cell search found 1 poses"
        in format_paths(rep)
    )
    # the starts the refinement fitted per frame: counted by number, frames it did not run on left out
    assert rep["refine_starts"] == {} and "starts per frame" not in format_paths(rep)
    for f, n in zip(frames, (6, 1, 6, 17, 0), strict=True):
        f["refine_starts"] = n
    rep = path_report(frames, 100.0)
    assert rep["refine_starts"] == {"1": 1, "6": 2, "17": 1}
    line = "refinement starts per frame: 1: 1, 6: 2, 17: 1 (mean 7.50, max 17, of 4 frames)"
    assert line in format_paths(rep)


def test_data_fingerprint_changes_with_an_image_or_a_pose(tiny, tmp_path):
    """An evaluation records a hash of what it read: the same frames give the same hash, a changed image
    byte or ground-truth pose another."""
    import shutil

    from flightpose.bop.reader import BopDataset
    from flightpose.measure.evaluate import data_fingerprint

    tree, _ = tiny
    copy = tmp_path / "copy"
    shutil.copytree(tree.root, copy)
    records = BopDataset(copy).split("testing", obj_id=1)
    first = data_fingerprint(records)
    assert data_fingerprint(BopDataset(copy).split("testing", obj_id=1)) == first
    image = records[0].image_path
    data = bytearray(image.read_bytes())
    data[-3] ^= 0xFF
    image.write_bytes(bytes(data))
    assert data_fingerprint(BopDataset(copy).split("testing", obj_id=1)) != first
    from dataclasses import replace

    moved = replace(records[0], t_mm=records[0].t_mm + 1.0)
    assert data_fingerprint([moved]) != data_fingerprint(records[:1])
