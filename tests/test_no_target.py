"""The no-target decision: the rule over PoseEstimate features, its JSON and artifact home, the
target-free set (sim_link.empty) read back as BOP, the fit, and the fit on the shipped model."""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from export.calibrate import fit_no_target_rule, set_no_target_rule
from export.calibrate import main as calibrate_main
from export.no_target_fit import FitConfig, fit_rule
from export.no_target_report import detection_table, false_pose_table, report
from flightpose.bop.reader import BopDataset
from flightpose.estimate.artifact import ArtifactMetadata, MetadataError
from flightpose.estimate.detection import (
    FEATURES,
    LinearTerm,
    NoTargetRule,
    NoTargetRuleError,
    apply_rule,
    features,
)
from flightpose.estimate.fusion import PoseEstimate
from sim_link.empty import KINDS, EmptySetError, generate_empty, load_kinds

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "models" / "cube.onnx"


def estimate(
    status="ok",
    score=0.9,
    inliers=40,
    n=48,
    rms=3.0,
    sigma_t=10.0,
    z=1000.0,
    sigma_r_deg=2.0,
    cells=(0, 4, 2, 0, 0),
) -> PoseEstimate:
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * math.radians(sigma_r_deg) ** 2 / 3
    cov[3:, 3:] = np.eye(3) * sigma_t**2 / 3
    return PoseEstimate(
        status=status,
        R=np.eye(3),
        t=np.array([10.0, -5.0, z]),
        score=score,
        inliers=inliers,
        correspondences=n,
        reprojection_rms_px=rms,
        cells_per_level=cells,
        object_size_px=50.0,
        covariance=cov,
    )


# ------------------------------------------------------------------------------------------ features


def test_features_are_what_the_estimate_carries():
    f = features(estimate(inliers=36, n=48, sigma_t=20.0, z=2000.0, sigma_r_deg=3.0))
    assert set(f) == set(FEATURES)
    assert f["score"] == pytest.approx(0.9)
    assert f["inlier_ratio"] == pytest.approx(0.75)
    assert f["cells"] == 6 and f["levels_used"] == 2
    assert f["translation_sigma_rel"] == pytest.approx(20.0 / 2000.0)
    assert f["rotation_sigma_deg"] == pytest.approx(3.0)
    assert f["depth_mm"] == 2000.0
    empty = features(PoseEstimate(status="no_target"))
    assert math.isnan(empty["inlier_ratio"]) and math.isnan(empty["translation_sigma_rel"])


# ----------------------------------------------------------------------------------------- the rule


def test_thresholds_turn_weak_poses_into_no_target():
    rule = NoTargetRule(min_score=0.8, min_inliers=20, max_reprojection_rms_px=8.0)
    assert rule.verdict(estimate())[0] == "ok"
    assert rule.apply(estimate()).status == "ok"
    for weak, failed in (
        (estimate(score=0.6), ["min_score"]),
        (estimate(inliers=12), ["min_inliers"]),
        (estimate(rms=9.0), ["max_reprojection_rms_px"]),
        (estimate(score=0.33, inliers=8, rms=9.0), ["min_score", "min_inliers", "max_reprojection_rms_px"]),
    ):
        assert rule.failed(features(weak)) == failed
        verdict, values = rule.verdict(weak)
        assert verdict == "no_target" and values["score"] == weak.score
        out = rule.apply(weak)
        assert out.status == "no_target" and not out.ok
        assert np.all(np.isnan(out.t)) and np.all(np.isnan(out.R)) and np.all(np.isnan(out.covariance))
        assert out.score == weak.score and out.inliers == weak.inliers  # diagnostics kept
    # thresholds are inclusive
    assert NoTargetRule(min_score=0.9).verdict(estimate(score=0.9))[0] == "ok"


def test_undefined_feature_fails_its_threshold_and_other_statuses_pass_through():
    rule = NoTargetRule(max_translation_sigma_rel=0.05)
    nan_cov = PoseEstimate(**{**estimate().__dict__, "covariance": np.full((6, 6), np.nan)})
    assert rule.verdict(nan_cov)[0] == "no_target"
    for status in ("no_target", "too_few_inliers", "pnp_failed"):
        e = estimate(status=status)
        assert rule.apply(e) is e
        assert rule.verdict(e)[0] == "no_target"
    assert apply_rule(None, estimate(score=0.31)).status == "ok"  # no rule: as today
    assert NoTargetRule().empty and NoTargetRule().apply(estimate(score=0.31)).status == "ok"


def test_linear_term():
    # score − 0.1·ln σ_R ≥ 0.7: a confident cell may have a loose attitude, a weak one may not
    rule = NoTargetRule(
        linear=LinearTerm(
            weights={"score": 1.0, "rotation_sigma_deg": -0.1}, log=["rotation_sigma_deg"], min=0.7
        )
    )
    assert rule.verdict(estimate(score=0.8, sigma_r_deg=2.0))[0] == "ok"  # 0.8 − 0.069
    assert rule.verdict(estimate(score=0.8, sigma_r_deg=5.0))[0] == "no_target"  # 0.8 − 0.161
    assert rule.verdict(estimate(score=0.95, sigma_r_deg=5.0))[0] == "ok"
    assert rule.failed(features(estimate(score=0.5))) == ["linear"]
    assert "ln rotation_sigma_deg" in rule.describe()


def test_rule_json_round_trip_and_typed_errors():
    rule = NoTargetRule(
        min_score=0.77,
        max_rotation_sigma_deg=6.5,
        min_depth_mm=100.0,
        linear=LinearTerm(weights={"score": 1.0, "inliers": 0.1}, log=["inliers"], min=1.1),
        fit={"empty": {"frames": 1000}},
    )
    doc = json.loads(json.dumps(rule.to_dict()))
    back = NoTargetRule.from_dict(doc)
    assert back == rule
    for e in (estimate(), estimate(score=0.7), estimate(sigma_r_deg=8.0)):
        assert back.verdict(e)[0] == rule.verdict(e)[0]
    for bad, field in (
        ({"min_scor": 0.7}, "min_scor"),
        ({"min_score": "high"}, "min_score"),
        ({"max_depth_mm": float("inf")}, "top level"),
        ({"min_depth_mm": 500.0, "max_depth_mm": 100.0}, "top level"),
        ({"linear": {"weights": {"colour": 1.0}, "min": 0.0}}, "linear"),
        ({"version": 2}, "top level"),
    ):
        with pytest.raises(NoTargetRuleError) as info:
            NoTargetRule.from_dict(bad, source="rule.json")
        assert info.value.field == field and "rule.json" in str(info.value)
    with pytest.raises(NoTargetRuleError):
        NoTargetRule.from_dict([0.7])


@pytest.fixture(scope="module")
def props() -> dict[str, str]:
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(MODEL))
    return {p.key: p.value for p in model.metadata_props}


def test_artifact_without_the_key_has_no_rule(props):
    old = {k: v for k, v in props.items() if k != "flightpose.no_target"}
    md = ArtifactMetadata.from_props(old)
    assert md.no_target is None and NoTargetRule.from_metadata(md) is None
    rule = NoTargetRule(min_score=0.8)
    md = ArtifactMetadata.from_props({**old, "flightpose.no_target": json.dumps(rule.to_dict())})
    assert NoTargetRule.from_metadata(md) == rule
    assert ArtifactMetadata.from_props(md.to_props()).no_target == rule  # the exporter's round trip
    with pytest.raises(MetadataError, match="flightpose.no_target"):
        ArtifactMetadata.from_props({**old, "flightpose.no_target": json.dumps({"min_score": "x"})})


def test_set_no_target_rule_writes_the_artifact(tmp_path):
    from flightpose.estimate.model import load_model

    path = tmp_path / "m.onnx"
    shutil.copy(MODEL, path)
    rule = NoTargetRule(min_score=0.8, fit={"note": "test"})
    assert NoTargetRule.from_metadata(load_model(path, threads=1, warmup=0).metadata) != rule
    set_no_target_rule(path, rule)
    set_no_target_rule(path, rule.to_dict())  # replaces, does not duplicate
    assert NoTargetRule.from_metadata(load_model(path, threads=1, warmup=0).metadata) == rule


def test_the_metadata_writer_refuses_what_the_runtime_would_refuse(tmp_path):
    """export.metadata.set_metadata validates the whole set with the runtime's reader before it writes:
    a malformed document raises naming the field, and the file keeps its previous metadata."""
    from export.metadata import get_metadata, set_metadata
    from export.ship import set_fovea_settings

    path = tmp_path / "m.onnx"
    shutil.copy(MODEL, path)
    before = path.read_bytes()
    with pytest.raises(MetadataError):
        set_metadata(path, "diameter_mm", "not a number")
    assert path.read_bytes() == before
    set_fovea_settings(path, 1, rotations=2)
    assert get_metadata(path, "fovea")["iterations"] == 1 and get_metadata(path, "fovea")["rotations"] == 2


# ------------------------------------------------------------------------------------ the empty set


@pytest.fixture(scope="module")
def empty_set(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("empty") / "set"
    generate_empty(root, frames=16, size=128, seed=3, workers=1, progress=False)
    return root


def _digest(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_empty_set_reads_back_as_bop_without_objects(empty_set):
    import cv2

    ds = BopDataset(empty_set)
    kinds = load_kinds(empty_set)
    for split in ("validation", "testing"):
        images = ds.images(split)
        assert len(images) == 16 and all(im.objects == () for im in images)
        assert ds.split(split) == []  # the per-object reader yields nothing: no target
        assert [kinds[im.scene_id] for im in images] == [k for k in KINDS for _ in range(2)]
        assert images[0].K[0, 0] == pytest.approx(128 / 2**0.5 / math.tan(math.radians(50)))
    assert abs(ds.diameter(1) - 178.46) < 0.1
    # the kinds look like what they are called
    img = {(kinds[im.scene_id], im.image_id): cv2.imread(str(im.image_path)) for im in ds.images("testing")}
    assert img["black", 0].max() == 0 and img["black", 1].mean() < 20
    assert img["white", 0].mean() > 240
    assert 30 < img["grey", 0].mean() < 225 and img["grey", 0].std() < 1
    assert img["noise", 0].std() > 40  # uniform bytes (through JPEG)
    assert img["stars", 0].mean() < 30 and img["stars", 0].max() > img["stars", 0].mean() + 20
    assert img["earth_full", 0].min() > img["stars", 0].mean()  # the Earth everywhere
    assert img["sun_glare", 0].max() == 255  # the Sun saturates


def test_empty_set_is_deterministic_resumable_and_refuses_a_mix(empty_set, tmp_path):
    again = tmp_path / "again"
    generate_empty(again, frames=16, size=128, seed=3, workers=1, progress=False)
    assert _digest(again) == _digest(empty_set)
    (again / "testing" / "seq_000004" / "000000" / "rgb" / "000001.jpg").unlink()
    (again / ".empty" / "done" / "testing_stars").unlink()
    assert generate_empty(again, frames=16, size=128, seed=3, progress=False)["rendered"] == 1
    assert _digest(again) == _digest(empty_set)
    with pytest.raises(EmptySetError, match="config.json"):
        generate_empty(again, frames=16, size=128, seed=4, progress=False)
    other = tmp_path / "other"
    generate_empty(other, frames=16, size=128, seed=4, splits=("testing",), progress=False)
    assert (
        _digest(other)["testing/seq_000005/000000/rgb/000000.jpg"]
        != _digest(again)["testing/seq_000005/000000/rgb/000000.jpg"]
    )
    assert (other / "validation.txt").read_text() == ""


# ------------------------------------------------------------------------------------------- the fit


def _rows(rng, n, score, inliers, rot, kind=None, depth=None):
    rows = []
    for i in range(n):
        r = features(
            estimate(score=float(score[i]), inliers=int(inliers[i]), n=64, sigma_r_deg=float(rot[i]))
        )
        r["status"] = "ok"
        if kind is not None:
            r["kind"] = kind
        if depth is not None:
            r["gt_depth_mm"] = float(depth[i])
        rows.append(r)
    return rows


def test_fit_separable_puts_the_threshold_between_the_sets():
    rng = np.random.default_rng(0)
    T = _rows(
        rng,
        200,
        rng.uniform(0.8, 0.99, 200),
        rng.integers(20, 60, 200),
        rng.uniform(1, 4, 200),
        depth=rng.uniform(180, 1780, 200),
    )
    E = _rows(
        rng, 300, rng.uniform(0.3, 0.7, 300), rng.integers(6, 60, 300), rng.uniform(1, 30, 300), kind="noise"
    )
    E += [{**features(PoseEstimate(status="no_target")), "status": "no_target", "kind": "black"}] * 100
    rule, fit = fit_rule(T, E)
    top_empty = max(r["score"] for r in E if r["status"] == "ok")
    low_target = min(r["score"] for r in T)
    assert list(rule.thresholds) == ["min_score"] and rule.linear is None
    assert top_empty < rule.min_score < low_target
    assert rule.min_score == pytest.approx((top_empty + low_target) / 2)
    assert fit["false_fit"] == 0 and fit["kept_fit"] == 200 and fit["ok_empty"] == 300
    rep = report(rule, T, 178.5, {"validation": E})
    assert rep["empty"]["validation"]["noise"] == {
        "n": 300,
        "before": 300,
        "after": 0,
        "before_pct": 100.0,
        "after_pct": 0.0,
    }
    assert rep["empty"]["validation"]["black"]["before"] == 0
    assert rep["empty"]["validation"]["all"]["before_pct"] == 75.0
    assert rep["targets"]["all"]["retained_pct"] == 100.0 and rep["goal"]["false_met"]
    assert sum(rep["targets"][b]["n"] for b in ("near", "medium", "far")) == 200


def test_fit_allows_k_false_poses_and_needs_two_features_where_one_cannot():
    rng = np.random.default_rng(1)
    T = _rows(rng, 100, rng.uniform(0.8, 0.99, 100), rng.integers(20, 60, 100), rng.uniform(1, 4, 100))
    outlier = _rows(rng, 1, [0.95], [30], [3.0], kind="sun_glare")
    E = _rows(
        rng, 999, rng.uniform(0.3, 0.7, 999), rng.integers(6, 60, 999), rng.uniform(1, 30, 999), kind="noise"
    )
    strict, _ = fit_rule(T, E + outlier, FitConfig(max_fields=1, linear_features=()))
    assert strict.min_score > 0.95  # the outlier forces the cut above it
    loose, fit = fit_rule(T, E + outlier, FitConfig(max_false_rate=0.001, max_fields=1, linear_features=()))
    assert loose.min_score < 0.8 and fit["allowed_false"] == 1 and fit["false_fit"] == 1
    # empties as confident as targets but with a loose attitude: score alone cannot, score AND σ_R can
    E2 = _rows(
        rng,
        300,
        rng.uniform(0.85, 0.99, 300),
        rng.integers(20, 60, 300),
        rng.uniform(6, 30, 300),
        kind="sun_glare",
    )
    E2 += _rows(
        rng, 300, rng.uniform(0.3, 0.7, 300), rng.integers(6, 60, 300), rng.uniform(1, 4, 300), kind="noise"
    )
    pair, fit = fit_rule(T, E2, FitConfig(linear_features=()))
    assert set(pair.thresholds) == {"min_score", "max_rotation_sigma_deg"}
    assert 4.0 < pair.max_rotation_sigma_deg < 6.0 and 0.7 < pair.min_score < 0.8
    assert fit["false_fit"] == 0 and fit["kept_fit"] == 100
    single, _ = fit_rule(T, E2, FitConfig(max_fields=1, linear_features=()))
    assert sum(not single.failed(r) for r in T) < 100  # one feature loses targets here


def test_fit_finds_a_line_where_thresholds_cannot():
    rng = np.random.default_rng(2)

    # targets above the line score − 0.15·ln σ_R = 0.4, empties below it, both spread along it
    def along(n, offset):
        ln_rot = rng.uniform(0.0, 3.0, n)
        return 0.4 + 0.15 * ln_rot + offset, np.exp(ln_rot)

    ts, tr = along(200, rng.uniform(0.02, 0.1, 200))
    es, er = along(600, -rng.uniform(0.02, 0.3, 600))
    T = _rows(rng, 200, ts, np.full(200, 30), tr)
    E = _rows(rng, 600, es, np.full(600, 30), er, kind="earth_limb")
    rule, fit = fit_rule(T, E)
    assert rule.linear is not None and set(rule.linear.weights) == {"score", "rotation_sigma_deg"}
    assert fit["false_fit"] == 0 and fit["kept_fit"] >= 198
    w = rule.linear.weights
    assert w["rotation_sigma_deg"] / w["score"] == pytest.approx(-0.15, abs=0.03)
    assert rule.linear.min / w["score"] == pytest.approx(0.4, abs=0.03)
    no_line, _ = fit_rule(T, E, FitConfig(linear_features=()))
    assert sum(not no_line.failed(r) for r in T) < fit["kept_fit"]


def test_fit_needs_no_rule_where_fusion_already_says_no_target():
    T = _rows(None, 3, [0.9, 0.9, 0.9], [30, 30, 30], [2, 2, 2])
    E = [{**features(PoseEstimate(status="no_target")), "status": "no_target", "kind": "black"}] * 5
    rule, fit = fit_rule(T, E)
    assert rule.empty and fit["false_fit"] == 0


def test_tables_count_per_kind_and_depth_bin():
    rule = NoTargetRule(min_score=0.5)
    rows = [
        {"status": s, "kind": k, **features(estimate(score=sc))}
        for s, k, sc in (("ok", "a", 0.9), ("ok", "a", 0.4), ("pnp_failed", "b", 0.9))
    ]
    t = false_pose_table(rule, rows)
    assert (t["a"]["before"], t["a"]["after"], t["b"]["before"], t["all"]["after"]) == (2, 1, 0, 1)
    d = 100.0
    rows = [
        {"status": "ok", "gt_depth_mm": z, **features(estimate(score=sc))}
        for z, sc in ((150, 0.9), (150, 0.4), (500, 0.9), (900, 0.9))
    ]
    rows.append({"status": "too_few_inliers", "gt_depth_mm": 950, **features(estimate(score=0.9))})
    t = detection_table(rule, rows, d)
    assert t["near"]["before_pct"] == 100.0 and t["near"]["after_pct"] == 50.0
    assert t["far"]["before_pct"] == 50.0 and t["far"]["retained_pct"] == 100.0
    assert t["all"]["n"] == 5 and t["all"]["retained_pct"] == 75.0


# ------------------------------------------------------------------------- the fit on the shipped model


@pytest.mark.skipif(not MODEL.is_file(), reason="models/cube.onnx is not in this checkout")
def test_fit_on_the_shipped_model_end_to_end(empty_set, tmp_path, capsys):
    from sim_link.synth import generate

    targets = tmp_path / "targets"
    generate(targets, 0, 0, frames=6, size=256, seed=5, workers=1, val_scenes=1, progress=False)
    rule_doc, rep = fit_no_target_rule(MODEL, targets, "validation", empty_set, threads=1)
    rule = NoTargetRule.from_dict(rule_doc)
    assert rep["empty"]["validation"]["all"]["n"] == 16 and rep["empty"]["testing"]["all"]["n"] == 16
    assert rep["empty"]["validation"]["all"]["after"] == 0  # zero false poses on the fit frames
    assert rep["targets"]["all"]["n"] == 6
    assert rule.fit["empty"]["frames"] == 16 and rule.fit["targets"]["split"] == "validation"
    out = tmp_path / "rule.json"
    assert (
        calibrate_main(
            [
                "--model",
                str(MODEL),
                "--targets",
                str(targets),
                "--empty",
                str(empty_set),
                "--out",
                str(out),
                "--threads",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    assert NoTargetRule.from_dict(json.loads(out.read_text())).thresholds == rule.thresholds
    printed = capsys.readouterr().out
    assert "target-free frames, validation" in printed and "sun_glare" in printed and "7-10 d" in printed


#: The rule `python -m export.calibrate` fitted for the shipped 30k-iteration models/cube.onnx (on
#: data/cube1024 testing, 300 frames, and 1,000 target-free validation frames); a model that
#: carries its own rule (flightpose.no_target) is tested with that one instead.
SHIPPED_RULES = {
    "79e082373f13ae704e6030a5e301ca69aa850b054b8ab88a0c1acb264b59d1be": {
        "linear": {
            "weights": {"score": 1.0, "rotation_sigma_deg": -0.08668677526591681},
            "log": ["rotation_sigma_deg"],
            "min": 0.5936279416089518,
        }
    }
}


@pytest.mark.skipif(not MODEL.is_file(), reason="models/cube.onnx is not in this checkout")
def test_the_clients_noise_frames_get_no_target_and_a_target_stays_ok():
    """Uniform noise, which once came back `ok` (score 0.60, 16 of 80 inliers), gets no target."""
    from flightpose.core.intrinsics import intrinsics_from_fov
    from flightpose.estimate.model import load_model
    from flightpose.estimate.pipeline import Estimator
    from sim_link.scene import SceneConfig, SceneSampler, render_frame

    model = load_model(MODEL, threads=1, warmup=0)
    rule = NoTargetRule.from_metadata(model.metadata)
    if rule is None:
        if model.sha256 not in SHIPPED_RULES:
            pytest.skip("this models/cube.onnx carries no no-target rule and none is recorded for it")
        rule = NoTargetRule.from_dict(SHIPPED_RULES[model.sha256])
    estimator = Estimator(model)
    if getattr(estimator, "no_target_rule", None) is not None:
        estimator.no_target_rule = None  # the raw answer first, then the rule by hand
    K = intrinsics_from_fov(512, 512, 100.0)
    raw = [
        estimator.estimate(np.random.default_rng(s).integers(0, 256, (512, 512, 3), np.uint8), K)[0]
        for s in range(6)
    ]
    # the defect: fusion alone answered ok on noise (3 of 6 with the 30k single-pass model); whatever
    # the raw answer of this model, the artifact's rule leaves none of them ok
    assert all(rule.apply(e).status != "ok" for e in raw)
    assert all(
        Estimator(model)
        .estimate(np.random.default_rng(s).integers(0, 256, (512, 512, 3), np.uint8), K)[0]
        .status
        != "ok"
        for s in range(6)
    )
    cfg = SceneConfig().with_size(512)
    state = SceneSampler(cfg, seed=3).sequence(1, 2, 0)[0]._replace(t_mm=np.array([20.0, -10.0, 800.0]))
    target, _ = estimator.estimate(render_frame(state, cfg).image, cfg.K)
    assert target.ok and rule.apply(target).ok


# ------------------------------------------------------------------------- the refinement's evidence


def test_edges_that_do_not_confirm_a_weak_pose_make_it_no_target():
    rule = NoTargetRule(min_score=0.5, min_edge_score=0.55, unconfirmed_min_score=0.97)
    assert rule.confirms and not rule.empty and "edge score >= 0.55 or score >= 0.97" in rule.describe()
    weak = estimate(score=0.95)
    assert rule.confirm(weak, 0.9).status == "ok"  # confirmed by the edges
    assert rule.confirm(estimate(score=0.98), 0.1).status == "ok"  # the network alone is sure enough
    out = rule.confirm(weak, 0.1)
    assert out.status == "no_target" and np.all(np.isnan(out.R)) and out.score == weak.score
    for no_evidence in (None, float("nan")):  # no refinement ran: not judged by it
        assert rule.confirm(weak, no_evidence).status == "ok"
    assert NoTargetRule(min_score=0.5).confirm(weak, 0.0).status == "ok"  # a rule without the fields
    assert rule.confirm(estimate(status="pnp_failed"), 0.0).status == "pnp_failed"
    # the deadline skipped the refinement: no edges looked at, the network's score alone must carry it
    assert rule.confirm(weak, float("nan"), unchecked=True).status == "no_target"
    assert rule.confirm(estimate(score=0.98), float("nan"), unchecked=True).status == "ok"
    assert NoTargetRule(min_score=0.5).confirm(weak, float("nan"), unchecked=True).status == "ok"
    back = NoTargetRule.from_dict(json.loads(json.dumps(rule.to_dict())))
    assert back == rule
    with pytest.raises(NoTargetRuleError, match="both or neither"):
        NoTargetRule.from_dict({"min_edge_score": 0.5})
    with pytest.raises(NoTargetRuleError, match="unconfirmed_min_score"):
        NoTargetRule.from_dict({"min_edge_score": 0.5, "unconfirmed_min_score": 1.5})


def test_the_pipeline_judges_by_the_edges_only_where_the_refinement_ran():
    """A pose the network finds (score 0.95 against a rule of 0.9) on a frame of noise: the refinement
    scores its edges low and the edge evidence turns it into no_target; with the refinement skipped
    for the deadline no edges were looked at, and the network's 0.95 alone is under the unconfirmed bar
    (0.97): no_target too — an ok stands on evidence; a target too small to refine keeps its pose."""
    from types import SimpleNamespace

    from flightpose.estimate.pipeline import Estimator
    from flightpose.estimate.record import FrameRecord
    from flightpose.refine.config import RefineConfig

    class Stub(Estimator):
        def __init__(self, rule, refine_skipped=""):
            self.no_target_rule, self._skip = rule, refine_skipped
            self.refiner = SimpleNamespace(config=RefineConfig())  # present: the pose is refined

        def _estimate(self, image, K, levels, passes, budget_s, prior_t_mm):
            return estimate(score=0.95), FrameRecord(pose_from="fovea")

        def refined(self, image, K, est, record, left_s=None):  # as Estimator.refined records a run
            record.refine_start = record.pose_from
            record.refine_skipped = self._skip or "not_converged"
            record.refine_score = 0.12 if not self._skip else float("nan")
            record.refine_points = 0 if self._skip else 80
            return est

    rule = NoTargetRule(min_score=0.9, min_edge_score=0.55, unconfirmed_min_score=0.97)
    image, K = np.zeros((64, 64, 3), np.uint8), np.eye(3)
    assert Stub(rule).estimate(image, K)[0].status == "no_target"
    assert Stub(rule, "deadline").estimate(image, K)[0].status == "no_target"
    assert Stub(rule, "too_small").estimate(image, K)[0].status == "ok"
    assert Stub(NoTargetRule(min_score=0.9)).estimate(image, K)[0].status == "ok"


def test_novel_kinds_render_apart_from_the_fitted_ones(tmp_path):
    """The held-out family: its own kinds and sequence folders; the fitted family's frames unchanged."""
    from sim_link.empty import NOVEL_KINDS

    fitted = tmp_path / "fitted"
    generate_empty(fitted, frames=16, size=64, seed=3, workers=1, progress=False, splits=("testing",))
    novel = tmp_path / "novel"
    generate_empty(
        novel, frames=14, size=64, seed=3, workers=1, progress=False, family="novel", splits=("testing",)
    )
    kinds = load_kinds(novel)
    assert sorted(set(kinds.values())) == sorted(NOVEL_KINDS) and not set(kinds.values()) & set(KINDS)
    assert not set(kinds) & set(load_kinds(fitted))  # sequence folders of their own
    images = BopDataset(novel).images("testing")
    assert len(images) == 14 and all(im.objects == () for im in images)
    with pytest.raises(EmptySetError, match="family"):
        generate_empty(tmp_path / "x", frames=4, size=64, family="other", progress=False)


def _fit_row(score, edge, depth=1000.0):
    """A target frame's row as ``export.calibrate`` measures it: status, score, edge score, depths, features."""
    return {
        "status": "ok",
        "score": score,
        "edge_score": edge,
        "depth_mm": depth,
        "gt_depth_mm": 1000.0,
        **{k: v for k, v in features(estimate(score=score)).items() if k not in ("score", "depth_mm")},
    }


def test_edge_bar_keeps_the_share_of_good_detections_it_is_fitted_for():
    """``fit_edge_confirmation``: on target frames only, the network-score bar for poses the edges do
    not confirm loses at most (1 − retain) of the good detections, halfway between the scores it
    separates; confirmed poses, bad-depth poses and frames without a refinement take no part."""
    from export.no_target_fit import fit_edge_confirmation

    row = _fit_row
    confirmed = [row(0.95, 0.9) for _ in range(380)]
    unconfirmed = [row(s, 0.2) for s in np.linspace(0.935, 0.995, 20)]
    other = [row(0.94, float("nan")), row(0.94, 0.1, depth=3000.0)]  # no refinement; a wrong depth
    base = NoTargetRule(min_score=0.93)
    rule, info = fit_edge_confirmation(base, confirmed + unconfirmed + other, retain=0.995)
    assert info["good"] == 401 and info["unconfirmed_good"] == 20 and info["spare"] == 2
    assert info["lost_good"] == 2 and rule.min_edge_score == 0.55
    s = np.linspace(0.935, 0.995, 20)
    assert s[1] < rule.unconfirmed_min_score <= s[2]
    assert not rule.unconfirmed(0.94, float("nan")) and rule.unconfirmed(s[0], 0.2)
    everything, info = fit_edge_confirmation(base, confirmed + unconfirmed[:1], retain=0.99)
    assert everything.unconfirmed_min_score == 1.0 and info["lost_good"] == 1  # all unconfirmed can go


def test_the_edge_floor_rejects_a_pose_whose_edges_are_missing_whatever_its_score():
    """``edge_floor``: a sure network (score 0.99, above the unconfirmed bar) whose refinement found almost
    none of the predicted silhouette is no target; a frame with no silhouette sampled has no evidence."""
    from flightpose.estimate.record import FrameRecord

    rule = NoTargetRule(min_score=0.5, min_edge_score=0.55, unconfirmed_min_score=0.97, edge_floor=0.06)
    sure = estimate(score=0.99)
    assert rule.confirm(sure, 0.1).status == "ok"  # above the floor: the network's score decides
    assert rule.confirm(sure, 0.02).status == "no_target"
    assert rule.confirm(sure, float("nan")).status == "ok"
    assert "edge score >= 0.06" in rule.describe()
    assert NoTargetRule.from_dict(json.loads(json.dumps(rule.to_dict()))) == rule
    with pytest.raises(NoTargetRuleError, match="edge_floor"):
        NoTargetRule.from_dict({"min_edge_score": 0.5, "unconfirmed_min_score": 0.9, "edge_floor": 0.6})
    with pytest.raises(NoTargetRuleError, match="edge_floor"):
        NoTargetRule.from_dict({"edge_floor": 0.05})  # a floor needs the edge evidence
    ran = FrameRecord(
        pose_from="fovea", refine_start="fovea", refine_skipped="not_converged", refine_score=0.0
    )
    assert np.isnan(ran.edge_score)  # nothing sampled (the outline beyond the frame): no evidence
    ran.refine_points = 80
    assert ran.edge_score == 0.0


def test_the_edge_floor_is_half_the_lowest_good_detection_edge_score():
    from export.no_target_fit import fit_edge_confirmation

    row = _fit_row
    rows = [row(0.95, e) for e in np.linspace(0.2, 1.0, 200)] + [row(0.99, float("nan"))]
    rows += [row(0.99, 0.01, depth=3000.0)]  # a wrong depth is no good detection: it sets nothing
    rule, info = fit_edge_confirmation(NoTargetRule(min_score=0.9), rows, retain=0.995)
    assert rule.edge_floor == pytest.approx(0.1) and info["edge_floor"] == rule.edge_floor
    assert not any(rule.unconfirmed(r["score"], r["edge_score"]) for r in rows[:150] if r["edge_score"] > 0.5)
