"""Calibrate a model's pose covariance on validation poses (``flightpose.covariance``).

The pose covariance (``fit_covariance_calibration``): fusion's 6×6 covariance is the
Gauss-Newton one of its inlier residuals, which takes every predicted corner for an independent
measurement while the cells that predict one corner share much of their error, so it is far too
small (NEES ~300 against 6). On validation poses the error in the covariance's own
parametrisation (``pose_error_mm``: δθ a left perturbation in the camera frame, δt in mm) gives each
pose's NEES; one scale s (``Σ·s``) makes their median the χ²(6) median, 5.35 — a median, because the
gross outliers (a flipped attitude, a wrong depth) that the tracker's gate exists for must not set
it. Two scales (rotation and translation block, each matched on its 3-DoF median 2.37) are chosen
only when they bring the 6-DoF NEES distribution clearly closer to χ²(6) (Kolmogorov–Smirnov distance
lower by ``PER_BLOCK_MIN_GAIN``). ``set_covariance_calibration`` writes ``flightpose.covariance``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from export.calibrate import _progress, _read, _set_metadata, _subset
from flightpose.bop.layout import BopFormatError
from flightpose.bop.reader import BopDataset
from flightpose.estimate.artifact import CovarianceCalibration
from flightpose.track.consistency import CHI2_6DOF_95, nees, pose_error

#: χ² quantiles (exact to 6 digits: the closed-form CDFs of 3 and 6 dof, ``chi2_cdf``)
CHI2_3_MEDIAN = 2.365974
CHI2_6_MEDIAN = 5.348121
CHI2_6_95 = CHI2_6DOF_95
#: per-block scales must lower the KS distance of the 6-DoF NEES to χ²(6) by this much to be chosen
PER_BLOCK_MIN_GAIN = 0.02
COVARIANCE_MODELS = ("auto", "one_scale", "per_block")


def chi2_cdf(x: np.ndarray, dof: int) -> np.ndarray:
    """χ² CDF for 3 or 6 degrees of freedom (closed forms: no scipy at run time)."""
    x = np.maximum(np.asarray(x, dtype=np.float64), 0.0)
    if dof == 6:
        return 1.0 - np.exp(-x / 2) * (1.0 + x / 2 + x**2 / 8)
    if dof == 3:
        erf = np.vectorize(math.erf, otypes=[np.float64])
        return erf(np.sqrt(x / 2)) - np.sqrt(2 * x / math.pi) * np.exp(-x / 2)
    raise ValueError(f"dof: expected 3 or 6, found {dof}")


def pose_error_mm(R_true: np.ndarray, t_true_mm: np.ndarray, R: np.ndarray, t_mm: np.ndarray) -> np.ndarray:
    """The 6-vector error of an estimate (R, t mm) in its covariance's parametrisation
    (``PoseEstimate.covariance``, ``flightpose.track.filter``): δθ with ``R_true = exp([δθ]×) R`` (a left
    perturbation about the camera axes, rad) and ``δt = t_true − t`` (mm)."""
    return pose_error(R_true, np.asarray(t_true_mm, np.float64), R, np.asarray(t_mm, np.float64))


def nees_values(errors: np.ndarray, covariances: np.ndarray, block: slice = slice(0, 6)) -> np.ndarray:
    """Per pose ``e_bᵀ Σ_bb⁻¹ e_b`` over the block (all 6, rotation 0:3, translation 3:6)."""
    return np.array([nees(e[block], c[block, block]) for e, c in zip(errors, covariances, strict=True)])


def nees_summary(values: np.ndarray) -> dict[str, float | int | None]:
    """Mean, median, share inside the χ²(6) 95 % bound and KS distance to χ²(6) of 6-DoF NEES values."""
    v = np.sort(np.asarray(values, np.float64)[np.isfinite(values)])
    if v.size == 0:
        return {"n": 0, "mean": None, "median": None, "inside_95_pct": None, "ks": None}
    F, n = chi2_cdf(v, 6), v.size
    ks = max(float(np.max(np.arange(1, n + 1) / n - F)), float(np.max(F - np.arange(n) / n)))
    return {
        "n": int(n),
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "inside_95_pct": 100.0 * float(np.mean(v <= CHI2_6_95)),
        "ks": ks,
    }


def fit_covariance_scales(
    errors: np.ndarray, covariances: np.ndarray, model: str = "auto"
) -> tuple[tuple[float, float], str, dict[str, Any]]:
    """The scales (rotation a, translation b) of ``Σ_cal = D Σ D`` (``CovarianceCalibration``) from
    (n, 6) errors and (n, 6, 6) covariances: ``one_scale`` a = b = median NEES / χ²(6) median;
    ``per_block`` each block's median 3-DoF NEES / χ²(3) median; ``auto`` the per-block pair only
    where its 6-DoF NEES is ``PER_BLOCK_MIN_GAIN`` closer to χ²(6) (KS). Returns (scales, the model
    chosen, {"before", "one_scale", "per_block": nees_summary, "block_medians_before", ...})."""
    if model not in COVARIANCE_MODELS:
        raise ValueError(f"model: expected one of {list(COVARIANCE_MODELS)}, found {model!r}")
    E, C = (
        np.asarray(errors, np.float64).reshape(-1, 6),
        np.asarray(covariances, np.float64).reshape(-1, 6, 6),
    )
    n6 = nees_values(E, C)
    finite = np.isfinite(n6)
    if not finite.any():
        raise ValueError("errors, covariances: expected at least one pose with a finite NEES, found none")
    E, C, n6 = E[finite], C[finite], n6[finite]
    s = float(np.median(n6)) / CHI2_6_MEDIAN
    med_r = float(np.median(nees_values(E, C, slice(0, 3))))
    med_t = float(np.median(nees_values(E, C, slice(3, 6))))
    a, b = med_r / CHI2_3_MEDIAN, med_t / CHI2_3_MEDIAN
    per_block = nees_values(
        E, CovarianceCalibration(model="per_block", scale_rotation=a, scale_translation=b).apply(C)
    )
    info = {
        "before": nees_summary(n6),
        "one_scale": nees_summary(n6 / s),
        "per_block": nees_summary(per_block),
        "block_medians_before": {"rotation": med_r, "translation": med_t},
        "scales": {"one_scale": s, "per_block": [a, b]},
    }
    if model == "auto":
        gain = info["one_scale"]["ks"] - info["per_block"]["ks"]
        model = "per_block" if gain >= PER_BLOCK_MIN_GAIN else "one_scale"
    info["after"] = info[model]
    return ((a, b) if model == "per_block" else (s, s)), model, info


def covariance_rows(
    estimator, root: str | Path, split: str, limit: int | None = None, progress: bool = False
):
    """Per image of a BOP split: {"image", "depth_mm", "status", "pose_from", "error", "covariance"}
    (error and covariance only for an ``ok`` pose; error: ``pose_error_mm`` against the truth)."""
    ds = BopDataset(root)
    records, seen = [], set()
    for rec in ds.split(split):
        if rec.image_path not in seen:  # one pipeline answer per image (the first object's truth)
            seen.add(rec.image_path)
            records.append(rec)
    if not records:
        raise BopFormatError(ds.list_file(split), "images", "at least one image with a target", "none")
    rows = []
    for rec in _progress([records[i] for i in _subset(len(records), limit)], progress, f"covariance {split}"):
        # the fit's own covariance: what the calibration scales (the answer's is inflated after it)
        est, frame_record = estimator.estimate(_read(rec), rec.K, answer=False)
        row = {"image": rec.image_path.as_posix(), "depth_mm": rec.depth_mm, "status": est.status}
        if est.ok:
            row.update(
                pose_from=frame_record.pose_from,
                error=pose_error_mm(rec.R, rec.t_mm, est.R, est.t),
                covariance=np.asarray(est.covariance, np.float64),
            )
        rows.append(row)
    return rows


def fit_covariance_calibration(
    model_path: str | Path,
    root: str | Path,
    split: str = "validation",
    threads: int = 2,
    limit: int | None = None,
    *,
    model: str = "auto",
    progress: bool = False,
) -> tuple[dict, dict]:
    """Fit an artifact's covariance calibration: (document for ArtifactMetadata.covariance, report).

    Runs the artifact (every pass it serves; no no-target rule, no calibration of its own: the fit
    sees fusion's covariance) on ``split`` of ``root`` (``limit`` images spread evenly; validation,
    never the test split), and fits the scales on every ``ok`` pose (``fit_covariance_scales``).
    """
    from flightpose.estimate.model import load_model
    from flightpose.estimate.pipeline import Estimator

    est = Estimator(load_model(model_path, threads=threads), no_target_rule=None, covariance_calibration=None)
    rows = covariance_rows(est, root, split, limit, progress)
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok:
        raise ValueError(
            f"{root} {split}: expected at least one ok pose to fit the covariance on, found none"
        )
    scales, chosen, info = fit_covariance_scales(
        np.stack([r["error"] for r in ok]), np.stack([r["covariance"] for r in ok]), model
    )
    fitted_on = {"root": Path(root).name, "split": split, "frames": len(rows), "limit": limit}
    nees_doc = {k: info[k] for k in ("before", "after")}
    cal = CovarianceCalibration(
        model=chosen, scale_rotation=scales[0], scale_translation=scales[1], fitted_on=fitted_on,
        n=info["before"]["n"], nees=nees_doc,
    )  # fmt: skip
    rep = {**info, "model": chosen, "frames": len(rows), "ok": len(ok), "fitted_on": fitted_on}
    rep["pose_from"] = {
        p: sum(r["pose_from"] == p for r in ok) for p in dict.fromkeys(r["pose_from"] for r in ok)
    }
    rep["calibration"] = cal.model_dump(mode="json")
    return rep["calibration"], rep


def format_covariance_report(rep: dict) -> str:
    """The fit's before/after lines (the CLI and the card)."""
    cal = rep["calibration"]
    lines = [
        f"covariance calibration ({cal['model']}): rotation block x{cal['scale_rotation']:.4g}, translation "
        f"block x{cal['scale_translation']:.4g}; fitted on {rep['ok']} ok poses of {rep['frames']} frames "
        f"({rep['fitted_on']['root']} {rep['fitted_on']['split']})",
        f"  {'6-DoF NEES':<22}{'mean':>9}{'median':>9}{'<= 12.59 (95 %)':>17}{'KS to chi2(6)':>15}",
    ]
    for name, label in (("before", "before"), ("one_scale", "one scale"), ("per_block", "per block")):
        v = rep[name]
        lines.append(
            f"  {label:<22}{v['mean']:>9.2f}{v['median']:>9.2f}{v['inside_95_pct']:>15.1f} %{v['ks']:>15.3f}"
        )
    lines.append(f"  expected (chi2(6))    {6.0:>9.2f}{CHI2_6_MEDIAN:>9.2f}{95.0:>15.1f} %{0.0:>15.3f}")
    return "\n".join(lines)


def set_covariance_calibration(model_path: str | Path, calibration: CovarianceCalibration | dict) -> None:
    """Write (or replace) ``flightpose.covariance`` in an ONNX artifact's metadata_props."""
    cal = CovarianceCalibration.model_validate(calibration)
    _set_metadata(model_path, "covariance", cal.model_dump(mode="json"))
