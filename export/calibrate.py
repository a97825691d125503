"""Fit a model's no-target decision (flightpose.detection.NoTargetRule) on its own outputs.

    python -m export.calibrate --model M.onnx --targets DIR [--split validation] [--limit N] \
        --empty DIR [--empty-split validation] [--holdout-split testing] --out rule.json \
        [--json report.json] [--embed]
    python -m export.calibrate --model M.onnx --targets DIR --split testing --empty DIR \
        --empty-split testing --rule rule.json                  # measure a fitted rule, no fit

The model runs through ``flightpose.pipeline.Estimator(model).estimate(image, K)`` (every pass the
artifact serves, no rule applied) on frames with the target (a BOP split) and without it (a
``sim_link.empty`` set); the rule's features come from the public estimate alone.

The fit (``fit_rule``): a frame of either set can only be a pose when fusion says ``ok``. With k the
false poses allowed on the fit frames, ``floor(max_false_rate · n_empty)`` (default 0), three
families are searched exhaustively for the rule that keeps the most target-frame poses while at most
k target-free frames stay ``ok``: one threshold on one feature; two thresholds on two features (an
AND: a pose must meet both); one line in the plane of two features (``LinearTerm``: ``score`` and
``ln rotation_sigma_deg``, say; 360 directions, features standardised on the target frames). Each
cut is put halfway across the gap between the values it separates, so the counts on the fit data do
not depend on where in the gap it falls. A two-feature rule is chosen only when it keeps more target
frames than the best single threshold, by ``min_gain_fraction`` of them (at least one frame).

Statistics: with zero false poses on n target-free fit frames, a new frame's chance to pass is about
1 / (n + 1); to bound it at 0.1 % with 95 % confidence takes n ≈ 3,000 fit frames without a false pose
(the rule of three). A held-out target-free split says how the fitted rule does on frames it never saw.

The report: false poses per target-free kind (before and after the rule) on the fit split and on
a held-out split, and target-frame detection per depth bin (fixed 1-4, 4-7, 7-10 d) before and after.
``fit_no_target_rule`` is what the shipping step calls; ``set_no_target_rule`` writes the rule into
an artifact's metadata (``flightpose.no_target``).

The pose covariance's calibration is ``export.covariance``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flightpose import metrics
from flightpose.bop import BopDataset, BopFormatError
from flightpose.detection import (
    FEATURES,
    LOG_FEATURES,
    THRESHOLDS,
    LinearTerm,
    NoTargetRule,
    features,
    transformed,
)

DEFAULT_MAX_FALSE_RATE = 0.001
#: The edge evidence: good target detections it must keep, and the edge score under which a pose is
#: unconfirmed (flightpose.refine.RefineConfig.min_score, the refinement's convergence bar)
EDGE_RETAIN = 0.995
EDGE_CONVERGED = 0.55
#: A target-frame pose counts as good when its depth is within this fraction of the true depth.
GOOD_DEPTH_ERROR = 0.25
KINDS_FILE = "empty_kinds.json"  # sim_link.empty.KINDS_FILE (export does not import sim_link here)
#: Features a linear 2-feature term may combine (correspondences: the same as cells).
LINEAR_FEATURES: tuple[str, ...] = tuple(f for f in FEATURES if f != "correspondences")


@dataclass(frozen=True)
class FitConfig:
    """How the rule is searched. Defaults: no false pose on the fit frames, pairs and lines allowed."""

    # false poses allowed on the fit frames: none, so that held-out frames meet the goal
    # (DEFAULT_MAX_FALSE_RATE, 0.1 %) with room; a rate at the goal itself meets it only on the fit frames
    max_false_rate: float = 0.0
    fields: tuple[str, ...] = tuple(THRESHOLDS)  # rule fields the threshold search may set
    max_fields: int = 2  # 1: single thresholds only; 2: also pairs (AND)
    # features a linear 2-feature term may combine (ln of LOG_FEATURES); () for none
    linear_features: tuple[str, ...] = LINEAR_FEATURES
    linear_angles: int = 360  # directions searched in each plane of two features
    # a pair or a line must keep this share of the target frames more than the best single threshold
    # (at least one frame): a more complex rule must earn its place
    min_gain_fraction: float = 0.002

    def __post_init__(self):
        if not 0.0 <= self.max_false_rate < 1.0:
            raise ValueError(f"max_false_rate: expected [0, 1), found {self.max_false_rate}")
        unknown = [f for f in self.fields if f not in THRESHOLDS]
        if unknown or not self.fields:
            raise ValueError(f"fields: expected a non-empty subset of {list(THRESHOLDS)}, found {unknown}")
        if self.max_fields not in (1, 2):
            raise ValueError(f"max_fields: expected 1 or 2, found {self.max_fields}")
        bad = [f for f in self.linear_features if f not in FEATURES]
        if bad:
            raise ValueError(f"linear_features: expected features of {list(FEATURES)}, found {bad}")
        if self.linear_angles < 4:
            raise ValueError(f"linear_angles: expected at least 4, found {self.linear_angles}")


# ------------------------------------------------------------------------------------------ the fit


def _signed(rows: list[dict], field: str) -> np.ndarray:
    """Feature values oriented so that a pose passes ``field`` when the value is ≥ the cut
    (``max_*`` fields are negated); NaN (always fails) becomes −inf."""
    feature, kind = THRESHOLDS[field]
    x = np.array([r.get(feature, math.nan) for r in rows], np.float64)
    s = x if kind == "min" else -x
    return np.where(np.isfinite(s), s, -np.inf)


def _midpoint(lo: float, hi: float) -> float:
    """A cut strictly above ``lo`` and at most ``hi`` (halfway where the floats allow)."""
    if not math.isfinite(lo):
        return hi
    m = 0.5 * (lo + hi)
    return m if lo < m <= hi else hi


def _best_single(sT: np.ndarray, sE: np.ndarray, k: int) -> tuple[float, int, float]:
    """The cut on one oriented value keeping the most targets with ≤ k empties at or above it:
    (cut, targets kept, half-gap). With ≤ k empties no cut is needed: (−inf, all, inf)."""
    if len(sE) <= k:
        return -math.inf, int(len(sT)), math.inf
    e = float(np.partition(sE, len(sE) - 1 - k)[len(sE) - 1 - k])  # the (k+1)-th largest must fail
    above = sT[sT > e]
    if above.size == 0:
        return (math.nextafter(e, math.inf) if math.isfinite(e) else math.inf), 0, 0.0
    t = float(above.min())
    return _midpoint(e, t), int(above.size), (t - e) / 2 if math.isfinite(e) else math.inf


def _spread(s: np.ndarray) -> float:
    f = s[np.isfinite(s)]
    if f.size < 2:
        return 1.0
    w = float(np.percentile(f, 90) - np.percentile(f, 10))
    return w if w > 0 else max(float(np.abs(f).mean()), 1e-12)


def _to_value(field: str, cut: float) -> float:
    return cut if THRESHOLDS[field][1] == "min" else -cut


def _threshold_candidates(T: list[dict], E: list[dict], k: int, config: FitConfig) -> list[dict]:
    """The best single threshold per field and the best pair (AND) per two fields."""
    sig_T = {f: _signed(T, f) for f in config.fields}
    sig_E = {f: _signed(E, f) for f in config.fields}
    scale = {f: _spread(sig_T[f]) for f in config.fields}
    out = []
    for f in config.fields:
        cut, kept, gap = _best_single(sig_T[f], sig_E[f], k)
        out.append({"cuts": {f: cut}, "kept": kept, "margin": gap / scale[f]})
    if config.max_fields < 2:
        return out
    fields = list(config.fields)
    for i, f in enumerate(fields):
        sTf, sEf = sig_T[f], sig_E[f]
        values = np.unique(sTf[np.isfinite(sTf)])  # cuts on f worth trying: at target values
        both = np.unique(np.concatenate([sTf, sEf]))
        for g in fields[i + 1 :]:
            if THRESHOLDS[f] == THRESHOLDS[g]:
                continue
            sTg, sEg = sig_T[g], sig_E[g]
            best = None
            for a in values:
                cut_g, kept, gap_g = _best_single(sTg[sTf >= a], sEg[sEf >= a], k)
                if best is None or kept > best[1]:
                    best = (float(a), kept, cut_g, gap_g)
            if best is None:
                continue
            a, kept, cut_g, gap_g = best
            below = both[both < a]  # lower the cut on f to mid-gap: no frame changes side
            lo = float(below.max()) if below.size else -math.inf
            gap_f = (a - lo) / 2 if math.isfinite(lo) else math.inf
            out.append(
                {
                    "cuts": {f: _midpoint(lo, a), g: cut_g},
                    "kept": kept,
                    "margin": min(gap_f / scale[f], gap_g / scale[g]),
                }
            )
    return out


def _phi(rows: list[dict], feature: str) -> np.ndarray:
    return np.array([transformed(r, feature, feature in LOG_FEATURES) for r in rows], np.float64)


def _linear_candidates(T: list[dict], E: list[dict], k: int, config: FitConfig) -> list[dict]:
    """Per two features, the line ``w·φ ≥ c`` (standardised on the target frames, ``linear_angles``
    directions) that keeps the most targets with ≤ k empties on its side."""
    feats = list(config.linear_features)
    phi_T = {f: _phi(T, f) for f in feats}
    phi_E = {f: _phi(E, f) for f in feats}
    stats = {}
    for f in feats:
        x = phi_T[f][np.isfinite(phi_T[f])]
        stats[f] = (float(x.mean()), float(x.std())) if x.size > 1 and x.std() > 0 else None
    angles = np.linspace(0.0, 2 * np.pi, config.linear_angles, endpoint=False)
    out = []
    for i, f in enumerate(feats):
        for g in feats[i + 1 :]:
            if stats[f] is None or stats[g] is None:
                continue
            (mf, sf), (mg, sg) = stats[f], stats[g]
            zT = np.stack([(phi_T[f] - mf) / sf, (phi_T[g] - mg) / sg], axis=1)
            zE = np.stack([(phi_E[f] - mf) / sf, (phi_E[g] - mg) / sg], axis=1)
            best = None
            for th in angles:
                w = np.array([math.cos(th), math.sin(th)])
                pT, pE = zT @ w, zE @ w
                pT = np.where(np.isfinite(pT), pT, -np.inf)
                pE = np.where(np.isfinite(pE), pE, -np.inf)
                cut, kept, gap = _best_single(pT, pE, k)
                margin = gap / _spread(pT)
                if math.isfinite(cut) and (best is None or (kept, margin) > (best[1], best[2])):
                    best = (w, kept, margin, cut)
            if best is None:
                continue
            w, kept, margin, cut = best
            # back to raw φ: w0 (φf − mf)/sf + w1 (φg − mg)/sg ≥ cut, scaled so that max |weight| = 1
            wf, wg = w[0] / sf, w[1] / sg
            c = cut + w[0] * mf / sf + w[1] * mg / sg
            norm = max(abs(wf), abs(wg))
            out.append(
                {
                    "linear": {
                        "weights": {f: float(wf / norm), g: float(wg / norm)},
                        "log": [x for x in (f, g) if x in LOG_FEATURES],
                        "min": float(c / norm),
                    },
                    "kept": kept,
                    "margin": float(margin),
                }
            )
    return out


def _candidate_rule(c: dict) -> NoTargetRule:
    if "linear" in c:
        return NoTargetRule(linear=LinearTerm(**c["linear"]))
    return NoTargetRule(**{f: _to_value(f, v) for f, v in c["cuts"].items() if math.isfinite(v)})


def _complexity(c: dict) -> int:
    return 2 if "linear" in c else len([v for v in c["cuts"].values() if math.isfinite(v)])


def fit_rule(
    target_rows: list[dict], empty_rows: list[dict], config: FitConfig = FitConfig()
) -> tuple[NoTargetRule, dict[str, Any]]:
    """Fit the rule (see the module docstring) on per-frame rows ``{"status", **features}``.

    Only ``ok`` rows take part (any other status is no pose already). k = floor(max_false_rate ·
    all empty rows) target-free poses may pass. Returns the rule and {"allowed_false", "false_fit",
    "kept_fit", "ok_targets", "ok_empty", "candidates"} (the ten best candidates by targets kept).
    """
    T = [r for r in target_rows if r["status"] == "ok"]
    E = [r for r in empty_rows if r["status"] == "ok"]
    k = int(math.floor(config.max_false_rate * len(empty_rows) + 1e-9))
    info: dict[str, Any] = {"allowed_false": k, "ok_targets": len(T), "ok_empty": len(E)}
    if len(E) <= k:  # fusion alone meets the goal: no rule
        return NoTargetRule(), {**info, "false_fit": len(E), "kept_fit": len(T), "candidates": []}
    candidates = _threshold_candidates(T, E, k, config)
    if config.linear_features:
        candidates += _linear_candidates(T, E, k, config)
    unique: dict[str, dict] = {}
    for c in candidates:
        if "cuts" in c:  # a cut at −inf is no cut; a pair with one cut is a single threshold
            c["cuts"] = {f: float(v) for f, v in c["cuts"].items() if math.isfinite(v)}
        c["margin"] = float(c["margin"])
        key = json.dumps(c.get("cuts") or c.get("linear"), sort_keys=True)
        if key not in unique or c["margin"] > unique[key]["margin"]:
            unique[key] = c
    candidates = [c for c in unique.values() if (c.get("cuts") or c.get("linear")) and c["kept"] > 0]
    if not candidates:  # nothing keeps a target frame: reject every pose
        return NoTargetRule(min_score=2.0), {**info, "false_fit": 0, "kept_fit": 0, "candidates": []}
    singles = [c for c in candidates if _complexity(c) == 1]
    best_single = max(singles, key=lambda c: (c["kept"], c["margin"])) if singles else None
    gain = max(1, int(math.ceil(config.min_gain_fraction * len(target_rows))))
    floor = best_single["kept"] + gain if best_single else 0
    richer = [c for c in candidates if _complexity(c) == 2 and c["kept"] >= floor]
    chosen = max(richer, key=lambda c: (c["kept"], c["margin"])) if richer else best_single
    rule = _candidate_rule(chosen)
    candidates.sort(key=lambda c: (-c["kept"], _complexity(c), -c["margin"]))
    summary = [
        {"rule": _candidate_rule(c).to_dict(), "kept": c["kept"], "margin": c["margin"]}
        for c in candidates[:10]
    ]
    for item in summary:
        item["rule"] = {
            k_: v for k_, v in item["rule"].items() if v is not None and k_ not in ("version", "fit")
        }
    return rule, {
        **info,
        "false_fit": int(sum(not rule.failed(r) for r in E)),
        "kept_fit": int(sum(not rule.failed(r) for r in T)),
        "candidates": summary,
    }


# ----------------------------------------------------------------------------------------- the data


def _raw_estimator(model):
    """The flight Estimator with no no-target rule of its own: the fit must see fusion's answers."""
    import inspect

    from flightpose.pipeline import Estimator

    if "no_target_rule" in inspect.signature(Estimator).parameters:
        est = Estimator(model, no_target_rule=None)
    else:
        est = Estimator(model)
    if getattr(est, "no_target_rule", None) is not None:
        est.no_target_rule = None
    return est


def _subset(n: int, limit: int | None) -> np.ndarray:
    if limit is None or limit >= n:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, max(limit, 1))).astype(np.int64))


def _progress(items, enabled: bool, desc: str):
    if not enabled:
        return items
    try:
        from tqdm import tqdm
    except ImportError:
        return items
    return tqdm(items, desc=desc, file=sys.stderr, leave=False)


def _read(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise BopFormatError(path, "image", "an image OpenCV can decode", "undecodable data")
    return image


def load_kinds(root: str | Path) -> dict[str, str]:
    """{scene id: kind} of a sim_link.empty set (``empty_kinds.json``); {} when the file is absent."""
    path = Path(root) / KINDS_FILE
    if not path.is_file():
        return {}
    try:
        scenes = json.loads(path.read_text()).get("scenes")
    except (json.JSONDecodeError, AttributeError):
        scenes = None
    if not isinstance(scenes, dict):
        raise BopFormatError(path, "scenes", "an object of scene id -> kind", "something else")
    return {str(k): str(v) for k, v in scenes.items()}


def target_rows(estimator, root: str | Path, split: str, limit: int | None = None, progress: bool = False):
    """One row per image of a BOP split with targets: {"image", "gt_depth_mm", "status", **features}."""
    ds = BopDataset(root)
    records, seen = [], set()
    for rec in ds.split(split):
        if rec.image_path not in seen:  # one pipeline answer per image
            seen.add(rec.image_path)
            records.append(rec)
    if not records:
        raise BopFormatError(ds.list_file(split), "images", "at least one image with a target", "none")
    records = [records[i] for i in _subset(len(records), limit)]
    rows = []
    for rec in _progress(records, progress, f"targets {split}"):
        est, times = estimator.estimate(_read(rec.image_path), rec.K)
        rows.append(
            {
                "image": rec.image_path.as_posix(),
                "gt_depth_mm": rec.depth_mm,
                "status": est.status,
                "edge_score": times.edge_score,
                **features(est),
            }
        )
    return rows, ds.diameter(1)


def fit_edge_confirmation(
    rule: NoTargetRule,
    target_rows: list[dict],
    retain: float = EDGE_RETAIN,
    min_edge_score: float = EDGE_CONVERGED,
) -> tuple[NoTargetRule, dict[str, Any]]:
    """The rule with its edge evidence (``NoTargetRule.confirm``) fitted on target frames only: a pose
    whose refinement scored under ``min_edge_score`` (the refinement's own convergence bar) needs a
    network score of at least the bar that keeps ``retain`` of the good detections (depth within
    ``GOOD_DEPTH_ERROR``) the rule lets through; the cut sits halfway between the scores it separates.

    The target-free fit frames take no part: the thresholds already hold them (no false pose), so they
    cannot say how far to go. The bar is set by what the targets can spare, and how it does on kinds
    of target-free frames it never saw is measured apart (``--heldout-empty``)."""
    good = [r for r in target_rows if _passes(rule, r) and _depth_good(r)]
    weak = sorted(
        r["score"]
        for r in good
        if math.isfinite(r.get("edge_score", math.nan)) and r["edge_score"] < min_edge_score
    )
    spare = int(math.floor((1.0 - retain) * len(good) + 1e-9))
    if len(weak) <= spare:  # every unconfirmed pose can go
        bar = 1.0
    else:
        bar = _midpoint(weak[spare - 1], weak[spare]) if spare > 0 else weak[0]
    fitted = rule.model_copy(
        update={"min_edge_score": float(min_edge_score), "unconfirmed_min_score": float(bar)}
    )
    fitted = NoTargetRule.from_dict(fitted.to_dict())  # validated
    lost = sum(1 for r in good if fitted.unconfirmed(r["score"], r.get("edge_score")))
    return fitted, {
        "good": len(good),
        "unconfirmed_good": len(weak),
        "spare": spare,
        "lost_good": lost,
        "retained_pct": 100.0 * (len(good) - lost) / len(good) if good else None,
        "min_edge_score": float(min_edge_score),
        "unconfirmed_min_score": float(bar),
    }


def _has_images(root: str | Path, split: str) -> bool:
    ds = BopDataset(root)
    return ds.list_file(split).is_file() and bool(ds.image_paths(split))


def empty_rows(estimator, root: str | Path, split: str, limit: int | None = None, progress: bool = False):
    """One row per image of a target-free split: {"image", "kind", "status", **features}."""
    ds = BopDataset(root)
    images = ds.images(split)
    if not images:
        raise BopFormatError(ds.list_file(split), "images", "at least one target-free image", "none")
    for im in images:
        if im.objects:
            raise BopFormatError(
                im.image_path.parent.parent / "scene_gt.json",
                f"image {im.image_id}",
                "no objects (a target-free set)",
                f"{len(im.objects)} objects",
            )
    kinds = load_kinds(root)
    images = [images[i] for i in _subset(len(images), limit)]
    rows = []
    for im in _progress(images, progress, f"empty {split}"):
        est, times = estimator.estimate(_read(im.image_path), im.K)
        rows.append(
            {
                "image": im.image_path.as_posix(),
                "kind": kinds.get(im.scene_id, im.scene_id),
                "status": est.status,
                "edge_score": times.edge_score,
                **features(est),
            }
        )
    return rows


# --------------------------------------------------------------------------------------- the report


def _passes(rule: NoTargetRule | None, row: dict) -> bool:
    if row["status"] != "ok" or rule is None:
        return row["status"] == "ok"
    return not rule.failed(row) and not rule.unconfirmed(row["score"], row.get("edge_score"))


def false_pose_table(rule: NoTargetRule, rows: list[dict]) -> dict[str, dict]:
    """Per kind and "all": {"n", "before", "after", "before_pct", "after_pct"} (false poses)."""
    kinds = list(dict.fromkeys(r["kind"] for r in rows))  # in the set's order
    out = {}
    for kind in [*kinds, "all"]:
        sel = [r for r in rows if kind == "all" or r["kind"] == kind]
        before = sum(r["status"] == "ok" for r in sel)
        after = sum(_passes(rule, r) for r in sel)
        n = len(sel)
        out[kind] = {
            "n": n,
            "before": before,
            "after": after,
            "before_pct": 100.0 * before / n,
            "after_pct": 100.0 * after / n,
        }
    return out


def detection_table(rule: NoTargetRule, rows: list[dict], diameter: float) -> dict[str, dict]:
    """Per fixed depth bin (1-4, 4-7, 7-10 d) and "all": {"n", "before_pct", "after_pct",
    "retained_pct", "good", "good_retained_pct"}. Retained: of the frames detected before, the share
    still detected; good: detected before with the pose's depth within GOOD_DEPTH_ERROR of the truth
    (the detections a filter wants kept; the others are wrong poses of a real target)."""
    labels, _ = metrics.depth_bins_fixed([r["gt_depth_mm"] for r in rows], diameter)
    out = {}
    for i, name in enumerate([*metrics.DEPTH_BIN_NAMES, "all"]):
        sel = [r for r, lab in zip(rows, labels, strict=True) if name == "all" or lab == i]
        n = len(sel)
        before = sum(r["status"] == "ok" for r in sel)
        after = sum(_passes(rule, r) for r in sel)
        good = [r for r in sel if r["status"] == "ok" and _depth_good(r)]
        good_after = sum(_passes(rule, r) for r in good)
        out[name] = {
            "n": n,
            "before": before,
            "after": after,
            "before_pct": 100.0 * before / n if n else None,
            "after_pct": 100.0 * after / n if n else None,
            "retained_pct": 100.0 * after / before if before else None,
            "good": len(good),
            "good_retained_pct": 100.0 * good_after / len(good) if good else None,
        }
    return out


def _depth_good(row: dict) -> bool:
    z, z_gt = row.get("depth_mm", math.nan), row.get("gt_depth_mm", math.nan)
    return bool(z_gt > 0 and abs(z - z_gt) <= GOOD_DEPTH_ERROR * z_gt)


def report(rule: NoTargetRule, targets: list[dict], diameter: float, empties: dict[str, list[dict]]) -> dict:
    """{"rule", "targets": detection_table, "empty": {split: false_pose_table}, "goal": {...}}."""
    det = detection_table(rule, targets, diameter)
    empty = {split: false_pose_table(rule, rows) for split, rows in empties.items()}
    worst = max(t["all"]["after_pct"] for t in empty.values()) if empty else None
    return {
        "rule": rule.describe(),
        "thresholds": rule.thresholds,
        "linear": None if rule.linear is None else rule.linear.model_dump(mode="json"),
        "targets": det,
        "empty": empty,
        "goal": {
            "max_false_pct": 100 * DEFAULT_MAX_FALSE_RATE,
            "false_pct_worst_split": worst,
            "false_met": worst is not None and worst <= 100 * DEFAULT_MAX_FALSE_RATE + 1e-9,
            "retained_pct": det["all"]["retained_pct"],
            "retained_met": det["all"]["retained_pct"] is not None and det["all"]["retained_pct"] >= 99.0,
        },
    }


def _pct(v: float | None) -> str:
    return "    -    " if v is None else f"{v:7.1f} %"


def format_report(rep: dict, targets_label: str = "target frames") -> str:
    """The report as the tables the CLI prints."""
    lines = [f"no-target rule: {rep['rule']}"]
    # the fit split, the held-out split, then other sets (a report read back from sorted JSON keeps this)
    rank = {"validation": 0, "testing": 1}
    for split, table in sorted(rep["empty"].items(), key=lambda kv: rank.get(kv[0], 2)):
        lines += [
            f"target-free frames, {split}: false poses (status ok) before -> after",
            f"  {'kind':<12}{'n':>6}  {'before':>16}  {'after':>16}",
        ]
        for kind, r in sorted(table.items(), key=lambda kv: kv[0] == "all"):  # "all" last
            lines.append(
                f"  {kind:<12}{r['n']:>6}  {r['before']:>6} ({r['before_pct']:5.1f} %)  {r['after']:>6} ({r['after_pct']:5.2f} %)"
            )
    lines += [
        f"{targets_label}: detected (status ok) before -> after, per depth bin",
        f"  {'bin':<10}{'n':>6}  {'before':>9}  {'after':>9}  {'retained':>9}  "
        f"{'good':>5}  {'good retained':>13}   (good: depth within {100 * GOOD_DEPTH_ERROR:.0f} %)",
    ]
    names = {"near": "1-4 d", "medium": "4-7 d", "far": "7-10 d", "all": "all"}
    for name, r in sorted(rep["targets"].items(), key=lambda kv: list(names).index(kv[0])):
        lines.append(
            f"  {names[name]:<10}{r['n']:>6}  {_pct(r['before_pct'])}  {_pct(r['after_pct'])}  "
            f"{_pct(r['retained_pct'])}  {r['good']:>5}  {_pct(r['good_retained_pct']):>13}"
        )
    e = rep.get("edge_fit")
    if e:
        lines.append(
            f"edge evidence (fitted on the target frames): of {e['good']} good detections, "
            f"{e['unconfirmed_good']} unconfirmed by their edges (edge score < {e['min_edge_score']:.2f}); "
            f"a score of {e['unconfirmed_min_score']:.4f} keeps all but {e['lost_good']} "
            f"({_pct(e['retained_pct']).strip()} retained)"
        )
    g = rep["goal"]
    if g["false_pct_worst_split"] is not None:
        lines.append(
            f"goal: false poses <= {g['max_false_pct']:.1f} %: {'met' if g['false_met'] else 'NOT met'} "
            f"({g['false_pct_worst_split']:.2f} % worst split); detections retained >= 99 %: "
            f"{'met' if g['retained_met'] else 'NOT met'} ({_pct(g['retained_pct']).strip()})"
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ the entry points


def measure_rule(
    model_path: str | Path,
    rule: NoTargetRule | dict | None,
    target_root: str | Path,
    target_split: str,
    empty_root: str | Path,
    empty_splits: tuple[str, ...] = ("testing",),
    *,
    limit: int | None = None,
    threads: int = 2,
    progress: bool = False,
    heldout_empty: str | Path | None = None,
) -> dict:
    """The report of a given rule (None: fusion alone) on a target split and target-free splits (and
    the testing split of ``heldout_empty``, a set of other kinds)."""
    from flightpose.model import load_model

    rule = NoTargetRule() if rule is None else NoTargetRule.from_dict(rule)
    est = _raw_estimator(load_model(model_path, threads=threads))
    targets, diameter = target_rows(est, target_root, target_split, limit, progress)
    empties = {s: empty_rows(est, empty_root, s, progress=progress) for s in empty_splits}
    if heldout_empty is not None:
        empties[f"held-out kinds ({Path(heldout_empty).name} testing)"] = empty_rows(
            est, heldout_empty, "testing", progress=progress
        )
    return report(rule, targets, diameter, empties)


def fit_no_target_rule(
    model_path: str | Path,
    target_root: str | Path,
    target_split: str = "validation",
    empty_root: str | Path = "data/empty",
    *,
    empty_split: str = "validation",
    holdout_split: str | None = "testing",
    limit: int | None = None,
    config: FitConfig = FitConfig(),
    threads: int = 2,
    progress: bool = False,
    edges: bool = False,
    heldout_empty: str | Path | None = None,
    base_rule: NoTargetRule | None = None,
) -> tuple[dict, dict]:
    """Fit the no-target rule of an artifact: (rule_dict for ArtifactMetadata.no_target, report).

    Runs the artifact on ``target_split`` of ``target_root`` (``limit`` images, spread evenly) and on
    ``empty_split`` of the target-free set ``empty_root`` (sim_link.empty), fits (``fit_rule``), and
    reports the fit split and, where the set has it, the held-out ``holdout_split`` of target-free
    frames. The rule's ``fit`` field records the data and the rates it was fitted with. ``edges``: the
    rule also judges poses by the refinement's edge score (``fit_edge_confirmation``, on the target
    frames). ``heldout_empty``: a target-free set of other kinds (``sim_link.empty --family novel``),
    never fitted on: its testing split is reported beside the others. ``base_rule``: keep its
    thresholds (an artifact's shipped rule) and fit the edge evidence alone (with ``edges``).
    """
    from flightpose.model import load_model

    est = _raw_estimator(load_model(model_path, threads=threads))
    targets, diameter = target_rows(est, target_root, target_split, limit, progress)
    empties = {empty_split: empty_rows(est, empty_root, empty_split, progress=progress)}
    if base_rule is None:
        rule, fit = fit_rule(targets, empties[empty_split], config)
    else:
        rule = base_rule.model_copy(update={"min_edge_score": None, "unconfirmed_min_score": None})
        fit = {"kept_thresholds": rule.thresholds, "thresholds_fit": base_rule.fit}
    edge_fit = None
    if edges:
        rule, edge_fit = fit_edge_confirmation(rule, targets)
    if holdout_split and holdout_split != empty_split and _has_images(empty_root, holdout_split):
        empties[holdout_split] = empty_rows(est, empty_root, holdout_split, progress=progress)
    if heldout_empty is not None:
        empties[f"held-out kinds ({Path(heldout_empty).name} testing)"] = empty_rows(
            est, heldout_empty, "testing", progress=progress
        )
    rep = report(rule, targets, diameter, empties)
    rep["fit"] = {k: v for k, v in fit.items()}
    if edge_fit is not None:
        rep["edge_fit"] = edge_fit
    rep["config"] = asdict(config)
    provenance = {
        **({"thresholds_fit": base_rule.fit} if base_rule is not None else {}),
        "max_false_rate": config.max_false_rate,
        "targets": {"root": Path(target_root).name, "split": target_split, "frames": len(targets)},
        "empty": {"root": Path(empty_root).name, "split": empty_split, "frames": len(empties[empty_split])},
        "false_pct": {s: t["all"]["after_pct"] for s, t in rep["empty"].items()},
        **({"edges": edge_fit} if edge_fit is not None else {}),
        "detected_pct": {
            "before": rep["targets"]["all"]["before_pct"],
            "after": rep["targets"]["all"]["after_pct"],
        },
    }
    rule = rule.model_copy(update={"fit": provenance})
    rep["rule_document"] = rule.to_dict()
    return rule.to_dict(), rep


def render_empty_set(
    root: str | Path, frames: int = 3000, size: int = 1024, seed: int = 0, workers: int = 2
) -> Path:
    """Render (or complete) a target-free set with ``frames`` per split (validation, testing) under
    ``root``. 3,000 fit frames without a false pose bound the rate at 0.1 % (95 %, rule of three)."""
    from sim_link.empty import generate_empty

    generate_empty(root, frames=frames, size=size, seed=seed, workers=workers, progress=False)
    return Path(root)


def set_no_target_rule(model_path: str | Path, rule: NoTargetRule | dict) -> None:
    """Write (or replace) ``flightpose.no_target`` in an ONNX artifact's metadata_props."""
    _set_metadata(model_path, "no_target", NoTargetRule.from_dict(rule).to_dict())


def _set_metadata(model_path: str | Path, field: str, doc: dict) -> None:
    """``export.metadata.set_metadata`` (the one writer of an artifact's metadata)."""
    from export.metadata import set_metadata

    set_metadata(model_path, field, doc)


def _shipped_rule(model_path) -> NoTargetRule:
    """The rule an artifact carries (``--edges-only``); an artifact without one is an error."""
    from flightpose.model import load_model

    rule = NoTargetRule.from_metadata(load_model(model_path, threads=1, warmup=0).metadata)
    if rule is None:
        raise SystemExit(f"python -m export.calibrate: {model_path} carries no no-target rule to keep")
    return rule


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m export.calibrate", description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, help="the ONNX artifact, e.g. models/cube.onnx (required)")
    p.add_argument("--targets", required=True, help="BOP root with target frames (required)")
    p.add_argument("--split", default="validation", help="its split to use (default: %(default)s)")
    p.add_argument(
        "--limit", type=int, help="use N target images, spread evenly over the split (default: all)"
    )
    p.add_argument("--empty", required=True, help="target-free set, from python -m sim_link.empty (required)")
    p.add_argument(
        "--empty-split", default="validation", help="target-free split to fit on (default: %(default)s)"
    )
    p.add_argument(
        "--holdout-split",
        default="testing",
        help="target-free split to report held out, '' for none (default: %(default)s)",
    )
    p.add_argument(
        "--max-false-rate",
        type=float,
        default=0.0,
        help="false poses allowed on the fit frames (default: %(default)s)",
    )
    p.add_argument(
        "--single", action="store_true", help="one threshold on one feature only (no pairs, no lines)"
    )
    p.add_argument(
        "--rule", help="measure this rule JSON instead of fitting one (on --split / --empty-split)"
    )
    p.add_argument(
        "--edges",
        action="store_true",
        help="also judge poses by the refinement's edge score: a pose the target's edges do not confirm "
        "needs a higher network score, the bar set on the target frames to keep 99.5 %% of the good "
        "detections (an artifact that refines)",
    )
    p.add_argument(
        "--edges-only",
        action="store_true",
        help="keep --model's shipped thresholds and fit the edge evidence alone (implies --edges)",
    )
    p.add_argument(
        "--heldout-empty",
        metavar="DIR",
        help="a target-free set of kinds never fitted on (python -m sim_link.empty --family novel): "
        "its testing split's false poses are reported per kind",
    )
    p.add_argument("--out", help="write the fitted rule JSON here")
    p.add_argument("--json", help="write the report JSON here")
    p.add_argument("--embed", action="store_true", help="also write the rule into --model's metadata")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    progress = not args.no_progress
    label = f"target frames, {Path(args.targets).name} {args.split}"
    if args.rule:
        rule = NoTargetRule.from_dict(json.loads(Path(args.rule).read_text()), source=args.rule)
        splits = tuple(s for s in dict.fromkeys([args.empty_split, args.holdout_split]) if s)
        splits = tuple(s for s in splits if _has_images(args.empty, s))
        rep = measure_rule(
            args.model,
            rule,
            args.targets,
            args.split,
            args.empty,
            splits,
            limit=args.limit,
            threads=args.threads,
            progress=progress,
            heldout_empty=args.heldout_empty,
        )
        rule_doc = rule.to_dict()
    else:
        config = FitConfig(max_false_rate=args.max_false_rate)
        if args.single:
            config = FitConfig(max_false_rate=args.max_false_rate, max_fields=1, linear_features=())
        rule_doc, rep = fit_no_target_rule(
            args.model,
            args.targets,
            args.split,
            args.empty,
            empty_split=args.empty_split,
            holdout_split=args.holdout_split or None,
            limit=args.limit,
            config=config,
            threads=args.threads,
            progress=progress,
            edges=args.edges or args.edges_only,
            heldout_empty=args.heldout_empty,
            base_rule=_shipped_rule(args.model) if args.edges_only else None,
        )
    print(format_report(rep, label))
    if args.out:
        Path(args.out).write_text(json.dumps(rule_doc, indent=1, sort_keys=True) + "\n")
        print(f"rule: {args.out}")
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=1, sort_keys=True, default=float) + "\n")
        print(f"report: {args.json}")
    if args.embed:
        set_no_target_rule(args.model, rule_doc)
        print(f"rule written into {args.model} (flightpose.no_target)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
