"""The calibrated pose covariance: the error parametrisation fusion's covariance is defined
in, the fit of its scale on synthetic errors, the artifact key, and the Estimator applying it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from export.covariance import (
    CHI2_3_MEDIAN,
    CHI2_6_95,
    CHI2_6_MEDIAN,
    chi2_cdf,
    fit_covariance_scales,
    format_covariance_report,
    nees_summary,
    nees_values,
    pose_error_mm,
    set_covariance_calibration,
)
from flightpose.core.camera import project, virtual_camera
from flightpose.core.geometry import rodrigues_to_matrix
from flightpose.core.intrinsics import SWISSCUBE_K_INT, scale_intrinsics
from flightpose.core.so3 import so3_exp
from flightpose.estimate.artifact import ArtifactMetadata, CovarianceCalibration, MetadataError
from flightpose.estimate.fusion import pose_covariance
from flightpose.estimate.pipeline import Estimator
from flightpose.track.consistency import CHI2_6DOF_999, nees
from tests.test_pipeline_fovea import K_SENSOR, OracleModel, estimator_for, frame, metadata

MODEL = Path(__file__).resolve().parents[1] / "models" / "cube.onnx"
KP = np.array([[x, y, z] for x in (-50.0, 50.0) for y in (-50.0, 50.0) for z in (-50.0, 50.0)])
K_INT = scale_intrinsics(SWISSCUBE_K_INT, 128 / 512)


def test_chi2_constants_are_the_quantiles():
    assert chi2_cdf(CHI2_6_MEDIAN, 6) == pytest.approx(0.5, abs=1e-6)
    assert chi2_cdf(CHI2_3_MEDIAN, 3) == pytest.approx(0.5, abs=1e-6)
    assert chi2_cdf(CHI2_6_95, 6) == pytest.approx(0.95, abs=1e-6)
    assert chi2_cdf(CHI2_6DOF_999, 6) == pytest.approx(0.999, abs=1e-5)  # the tracker's gate
    with pytest.raises(ValueError, match="dof"):
        chi2_cdf(1.0, 4)


# ------------------------------------------------------------------------------ the parametrisation


def test_pose_error_is_a_left_perturbation_about_the_camera_axes_in_mm():
    R_true = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t_true = np.array([120.0, -80.0, 900.0])
    dtheta, dt = np.array([0.02, -0.01, 0.03]), np.array([1.5, -2.0, 7.0])
    R_est, t_est = so3_exp(-dtheta) @ R_true, t_true - dt  # truth = exp([δθ]×) · estimate
    assert pose_error_mm(R_true, t_true, R_est, t_est) == pytest.approx(
        np.concatenate([dtheta, dt]), abs=1e-12
    )
    # the same angle as a right (body-frame) perturbation is another vector: the convention matters
    e_right = pose_error_mm(R_true, t_true, R_true @ so3_exp(-dtheta), t_true)[:3]
    assert np.linalg.norm(e_right) == pytest.approx(np.linalg.norm(dtheta))
    assert np.linalg.norm(e_right - dtheta) > 0.01


def _first_order_check(R, t, K, cov, sigma2, e):
    """eᵀ Σ⁻¹ e against ‖Δu‖² / σ², Δu the keypoints' pixel change from the estimate to the truth."""
    R_true, t_true = so3_exp(e[:3]) @ R, t + e[3:]
    du = project(KP, R_true, t_true, K) - project(KP, R, t, K)
    return nees(e, cov), float(np.sum(du**2)) / sigma2


def test_the_error_is_in_the_parametrisation_of_fusions_covariance():
    """Σ = σ²(JᵀJ)⁻¹, so for a small error e in Σ's own parametrisation eᵀΣ⁻¹e = ‖J e‖²/σ², and J e is
    the keypoints' pixel change from the estimate to the truth: exact to first order for the left
    perturbation, not for a right one; and the fovea's covariance turned to the sensor frame keeps it."""
    rng = np.random.default_rng(4)
    R, t = rodrigues_to_matrix(np.array([0.7, 0.2, -0.9])), np.array([60.0, -40.0, 700.0])
    uv = project(KP, R, t, K_INT) + rng.normal(0, 0.5, (8, 2))
    cov, _ = pose_covariance(KP, uv, R, t, K_INT)
    sigma2 = float(np.sum((uv - project(KP, R, t, K_INT)) ** 2)) / (2 * 8 - 6)
    for _ in range(5):
        e = np.concatenate([rng.normal(0, 1e-4, 3), rng.normal(0, 1e-2, 3)])
        got, want = _first_order_check(R, t, K_INT, cov, sigma2, e)
        assert got == pytest.approx(want, rel=2e-3)
        # the error as pose_error_mm computes it from that truth is e itself
        R_true, t_true = so3_exp(e[:3]) @ R, t + e[3:]
        assert pose_error_mm(R_true, t_true, R, t) == pytest.approx(e, rel=1e-6, abs=1e-12)
    # a right (body-frame) perturbation of the same numbers is not what Σ describes: along the rotation
    # Σ pins down best (about the line of sight), R turns it into a tilt, 30 % less well known
    _, V = np.linalg.eigh(np.linalg.inv(cov)[:3, :3])
    e = np.concatenate([2e-4 * V[:, -1], np.zeros(3)])
    du = project(KP, R @ so3_exp(e[:3]), t, K_INT) - project(KP, R, t, K_INT)
    assert nees(e, cov) > 1.2 * float(np.sum(du**2)) / sigma2

    # the fovea pass: fused in a virtual camera, turned to the sensor frame (VirtualCamera)
    t_s = np.array([400.0, -250.0, 1500.0])
    cam = virtual_camera(t_s, float(np.linalg.norm(np.ptp(KP, axis=0))), (128, 128), 0.6)
    R_v, t_v = cam.pose_to_virtual(R, t_s)
    uv = project(KP, R_v, t_v, cam.K_v) + rng.normal(0, 0.5, (8, 2))
    cov_v, _ = pose_covariance(KP, uv, R_v, t_v, cam.K_v)
    sigma2 = float(np.sum((uv - project(KP, R_v, t_v, cam.K_v)) ** 2)) / (2 * 8 - 6)
    cov_s = cam.covariance_to_sensor(cov_v)
    for _ in range(5):
        e = np.concatenate([rng.normal(0, 1e-4, 3), rng.normal(0, 1e-2, 3)])  # sensor frame
        R_true, t_true = cam.pose_to_virtual(so3_exp(e[:3]) @ R, t_s + e[3:])
        du = project(KP, R_true, t_true, cam.K_v) - project(KP, R_v, t_v, cam.K_v)
        assert nees(e, cov_s) == pytest.approx(float(np.sum(du**2)) / sigma2, rel=2e-3)


# ------------------------------------------------------------------------------------------ the fit


def _random_covariances(rng, n):
    """n SPD 6×6 matrices of realistic spread: rad² ~1e-4, mm² ~1e2, correlated."""
    out = []
    for _ in range(n):
        A = rng.normal(size=(6, 6))
        S = A @ A.T + 0.5 * np.eye(6)
        d = np.array([1e-2] * 3 + [10.0] * 3) * np.exp(rng.normal(0, 0.7))
        out.append(S * np.outer(d, d))
    return np.stack(out)


def _draw(rng, covs):
    return np.stack([rng.multivariate_normal(np.zeros(6), c) for c in covs])


def test_fit_recovers_a_known_scale_and_ignores_gross_outliers():
    rng = np.random.default_rng(0)
    covs = _random_covariances(rng, 2000)
    errors = _draw(rng, 40.0 * covs)  # the errors are 40x what the covariance says
    (a, b), model, info = fit_covariance_scales(errors, covs)
    assert model == "one_scale" and a == b
    assert a == pytest.approx(40.0, rel=0.08)
    assert info["before"]["median"] == pytest.approx(40.0 * CHI2_6_MEDIAN, rel=0.08)
    assert info["after"]["median"] == pytest.approx(CHI2_6_MEDIAN)
    assert info["after"]["inside_95_pct"] == pytest.approx(95.0, abs=2.0)
    assert info["after"]["mean"] == pytest.approx(6.0, rel=0.08)
    # 10 % gross outliers (a flipped attitude, a wrong depth): the median barely moves, a mean would not
    bad = rng.random(len(errors)) < 0.1
    errors[bad] *= 30.0
    (a, _), _, info = fit_covariance_scales(errors, covs)
    assert a == pytest.approx(40.0, rel=0.15)
    assert info["before"]["mean"] / 6.0 > 3 * 40.0


def test_fit_finds_per_block_scales_where_one_scale_cannot_fit():
    rng = np.random.default_rng(1)
    covs = _random_covariances(rng, 2000)
    truth = CovarianceCalibration(model="per_block", scale_rotation=80.0, scale_translation=5.0)
    errors = _draw(rng, truth.apply(covs))
    (a, b), model, info = fit_covariance_scales(errors, covs)
    assert model == "per_block"
    assert a == pytest.approx(80.0, rel=0.1) and b == pytest.approx(5.0, rel=0.1)
    assert info["per_block"]["ks"] < info["one_scale"]["ks"] - 0.02
    (s, s2), model, _ = fit_covariance_scales(errors, covs, model="one_scale")
    assert model == "one_scale" and s == s2
    with pytest.raises(ValueError, match="model"):
        fit_covariance_scales(errors, covs, model="mean")
    with pytest.raises(ValueError, match="finite NEES"):
        fit_covariance_scales(errors[:2], np.full((2, 6, 6), np.nan))


def test_nees_helpers_and_report():
    rng = np.random.default_rng(2)
    covs = _random_covariances(rng, 50)
    errors = _draw(rng, covs)
    v = nees_values(errors, covs)
    assert v[3] == pytest.approx(errors[3] @ np.linalg.solve(covs[3], errors[3]))
    r = nees_values(errors, covs, slice(0, 3))
    assert r[0] == pytest.approx(errors[0, :3] @ np.linalg.solve(covs[0][:3, :3], errors[0, :3]))
    s = nees_summary(np.array([1.0, 5.0, 20.0, np.nan]))
    assert s["n"] == 3 and s["median"] == 5.0 and s["inside_95_pct"] == pytest.approx(200 / 3)
    assert nees_summary(np.array([np.nan]))["median"] is None
    _, model, info = fit_covariance_scales(errors, covs)
    rep = {
        **info,
        "ok": 50,
        "frames": 60,
        "fitted_on": {"root": "x", "split": "validation"},
        "calibration": {"model": model, "scale_rotation": 1.0, "scale_translation": 1.0},
    }
    text = format_covariance_report(rep)
    assert "before" in text and "one scale" in text and "per block" in text and "5.35" in text


# ----------------------------------------------------------------------------------- the artifact key


def test_calibration_scales_each_block_and_commutes_with_the_camera_rotation():
    rng = np.random.default_rng(5)
    cov = _random_covariances(rng, 1)[0]
    cal = CovarianceCalibration(model="per_block", scale_rotation=9.0, scale_translation=4.0)
    out = cal.apply(cov)
    assert out[:3, :3] == pytest.approx(9.0 * cov[:3, :3])
    assert out[3:, 3:] == pytest.approx(4.0 * cov[3:, 3:])
    assert out[:3, 3:] == pytest.approx(6.0 * cov[:3, 3:])
    assert np.all(np.linalg.eigvalsh(out) > 0)
    cam = virtual_camera(np.array([300.0, -200.0, 1200.0]), 173.0, (128, 128), 0.6)
    assert cam.covariance_to_sensor(cal.apply(cov)) == pytest.approx(cal.apply(cam.covariance_to_sensor(cov)))
    assert np.all(np.isnan(cal.apply(np.full((6, 6), np.nan))))


def _props(covariance) -> dict[str, str]:
    props = metadata(True).to_props()
    props.pop("flightpose.covariance")
    if covariance is not None:
        props["flightpose.covariance"] = json.dumps(covariance)
    return props


def test_metadata_round_trip_and_errors_that_name_key_expected_and_found():
    assert ArtifactMetadata.from_props(_props(None)).covariance is None  # an older artifact
    cal = CovarianceCalibration(
        scale_rotation=52.4, scale_translation=52.4, fitted_on={"split": "validation"}, n=181
    )
    md = ArtifactMetadata.from_props(_props(cal.model_dump(mode="json")))
    assert md.covariance == cal
    assert ArtifactMetadata.from_props(md.to_props()).covariance == cal  # the exporter's round trip
    bad = [
        ({"scale_rotation": -1.0, "scale_translation": -1.0}, "scale_rotation: expected a finite number > 0, found -1.0"),
        ({"scale_rotation": 2.0, "scale_translation": 3.0}, "expected equal scales for model 'one_scale', found 2.0, 3.0"),
        ({"scale_rotation": "x", "scale_translation": 1.0, "model": "per_block"}, "scale_rotation: .*found x"),
        ({"scale_rotation": 1.0}, "scale_translation: Field required"),
        ({"scale_rotation": 1.0, "scale_translation": 1.0, "version": 7}, "version: expected 1, found 7"),
        ({"scale_rotation": 1.0, "scale_translation": 1.0, "gain": 2}, "gain: Extra inputs"),
    ]  # fmt: skip
    for doc, message in bad:
        with pytest.raises(MetadataError, match="flightpose.covariance") as err:
            ArtifactMetadata.from_props(_props(doc))
        assert err.value.key == "covariance"
        assert err.match(message), str(err.value)


@pytest.mark.skipif(not MODEL.is_file(), reason="models/cube.onnx is not in this checkout")
def test_set_covariance_calibration_writes_the_artifact(tmp_path):
    from flightpose.estimate.model import load_model

    path = tmp_path / "m.onnx"
    shutil.copy(MODEL, path)
    cal = CovarianceCalibration(model="per_block", scale_rotation=70.0, scale_translation=30.0, n=3)
    set_covariance_calibration(path, cal)
    set_covariance_calibration(path, cal.model_dump(mode="json"))  # replaces, does not duplicate
    import onnx

    keys = [p.key for p in onnx.load(str(path)).metadata_props]
    assert keys.count("flightpose.covariance") == 1
    assert load_model(path, threads=1, warmup=0).metadata.covariance == cal
    with pytest.raises(ValueError, match="scale_rotation"):
        set_covariance_calibration(path, {"scale_rotation": 0.0, "scale_translation": 0.0})


# ---------------------------------------------------------------------------------- the Estimator


def _oracle(calibration=None, seed=0):
    R = rodrigues_to_matrix(np.array([0.3, -1.1, 0.4]))
    t = np.array([400.0, -250.0, 1500.0])
    model = OracleModel(R, t, seed=seed)
    if calibration is not None:
        model.metadata = model.metadata.model_copy(update={"covariance": calibration})
    return model, R, t


def test_the_estimator_applies_the_artifacts_calibration_once_to_every_pose():
    cal = CovarianceCalibration(model="per_block", scale_rotation=50.0, scale_translation=20.0)
    d = np.sqrt(np.array([50.0] * 3 + [20.0] * 3))
    model, R, t = _oracle(cal)
    est = estimator_for(model)
    assert est.covariance_calibration == cal
    plain_model, _, _ = _oracle(cal)
    plain = estimator_for(plain_model, covariance_calibration=None)
    for kwargs in ({}, {"passes": "wide"}, {"prior_t_mm": t + np.array([20.0, -10.0, 60.0])}):
        got, times = est.estimate(frame(), K_SENSOR, **kwargs)
        raw, _ = plain.estimate(frame(), K_SENSOR, **kwargs)
        assert got.ok and raw.ok, kwargs
        np.testing.assert_array_equal(got.R, raw.R)  # the same oracle noise: the same pose
        assert got.covariance == pytest.approx(raw.covariance * np.outer(d, d), rel=1e-12), kwargs
    # a frame without a pose has no covariance to scale
    model.R, model.t = R, np.array([0.0, 0.0, -1000.0])  # behind the camera: not detected
    assert not est.estimate(frame(), K_SENSOR)[0].ok


def test_an_artifact_without_the_key_answers_as_before():
    model, R, t = _oracle(None, seed=3)
    est = estimator_for(model)
    assert est.covariance_calibration is None
    same_model, _, _ = _oracle(None, seed=3)
    ref = estimator_for(same_model, covariance_calibration=None)
    a, _ = est.estimate(frame(), K_SENSOR)
    b, _ = ref.estimate(frame(), K_SENSOR)
    np.testing.assert_array_equal(a.covariance, b.covariance)
    np.testing.assert_array_equal(a.t, b.t)


def test_calibrated_oracle_poses_are_consistent_when_the_noise_is_what_fusion_assumes():
    """Fusion's covariance of an oracle with independent pixel noise is already right (NEES ≈ 6, the
    error taken as pose_error_mm takes it); a calibration of k divides every NEES by k."""
    model, R, t = _oracle(None, seed=7)
    est = estimator_for(model)
    cal = CovarianceCalibration(scale_rotation=4.0, scale_translation=4.0)
    values, scaled = [], []
    for _ in range(60):
        pose, _ = est.estimate(frame(), K_SENSOR)
        e = pose_error_mm(R, t, pose.R, pose.t)
        values.append(nees(e, pose.covariance))
        scaled.append(nees(e, cal.apply(pose.covariance)))
    assert 4.0 < np.mean(values) < 8.5, np.mean(values)
    assert np.array(scaled) == pytest.approx(np.array(values) / 4.0)


@pytest.mark.skipif(not MODEL.is_file(), reason="models/cube.onnx is not in this checkout")
def test_fit_on_the_shipped_model_end_to_end(tmp_path):
    from export.covariance import fit_covariance_calibration
    from flightpose.estimate.model import load_model
    from sim_link.synth import generate

    root = tmp_path / "targets"
    generate(root, 0, 0, frames=6, size=512, seed=5, workers=1, val_scenes=1, progress=False)
    doc, rep = fit_covariance_calibration(MODEL, root, "validation", threads=1, model="one_scale")
    cal = CovarianceCalibration.model_validate(doc)
    assert rep["frames"] == 6 and cal.n == rep["ok"] > 0
    assert cal.fitted_on["split"] == "validation" and cal.fitted_on["root"] == "targets"
    assert rep["after"]["median"] == pytest.approx(CHI2_6_MEDIAN, rel=1e-6)
    assert rep["before"]["median"] == pytest.approx(cal.scale_rotation * CHI2_6_MEDIAN, rel=1e-6)
    path = tmp_path / "m.onnx"
    shutil.copy(MODEL, path)
    set_covariance_calibration(path, doc)
    model = load_model(path, threads=1, warmup=0)
    assert Estimator(model).covariance_calibration == cal
    # refitting the calibrated artifact sees fusion's covariance again, not its own calibration
    doc2, _ = fit_covariance_calibration(path, root, "validation", threads=1, model="one_scale")
    assert doc2["scale_rotation"] == pytest.approx(doc["scale_rotation"])
