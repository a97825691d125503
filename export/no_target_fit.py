"""The search for a no-target rule (flightpose.estimate.detection.NoTargetRule) on rows of features.

The fit (``fit_rule``): a frame of either set can only be a pose when fusion says ``ok``. With k the
false poses allowed on the fit frames, ``floor(max_false_rate · n_empty)`` (default 0), three
families are searched exhaustively for the rule that keeps the most target-frame poses while at most
k target-free frames stay ``ok``: one threshold on one feature; two thresholds on two features (an
AND: a pose must meet both); one line in the plane of two features (``LinearTerm``: ``score`` and
``ln rotation_sigma_deg``, say; 360 directions, features standardised on the target frames). Each
cut is put halfway across the gap between the values it separates, so the counts on the fit data do
not depend on where in the gap it falls. A two-feature rule is chosen only when it keeps more target
frames than the best single threshold, by ``min_gain_fraction`` of them (at least one frame).

The edge evidence (``fit_edge_confirmation``) is fitted after it, on the target frames alone. The rows
come from :mod:`export.calibrate` (the model run on the frames), which also holds the entry points.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from export.no_target_report import depth_good, passes
from flightpose.estimate.detection import (
    FEATURES,
    LOG_FEATURES,
    THRESHOLDS,
    LinearTerm,
    NoTargetRule,
    transformed,
)

#: The edge evidence: good target detections it must keep, and the edge score under which a pose is
#: unconfirmed (flightpose.refine.config.RefineConfig.min_score, the refinement's convergence bar)
EDGE_RETAIN = 0.995
EDGE_CONVERGED = 0.55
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


# ---------------------------------------------------------------------------------- the edge evidence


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

    Below the bar, ``edge_floor``: half the lowest edge score of any good detection whose refinement
    sampled the silhouette — a pose whose edges are almost all missing is no target whatever its score
    (every good detection keeps it).

    The target-free fit frames take no part: the thresholds already hold them (no false pose), so they
    cannot say how far to go. The bar is set by what the targets can spare, and how it does on kinds
    of target-free frames it never saw is measured apart (``--heldout-empty``)."""
    good = [r for r in target_rows if passes(rule, r) and depth_good(r)]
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
    # the floor: half the lowest edge score of a good detection, so that every one of them keeps it
    sampled = [r["edge_score"] for r in good if math.isfinite(r.get("edge_score", math.nan))]
    floor = 0.5 * min(sampled) if sampled else None
    fitted = rule.model_copy(
        update={
            "min_edge_score": float(min_edge_score),
            "unconfirmed_min_score": float(bar),
            "edge_floor": None if floor is None else float(min(floor, min_edge_score)),
        }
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
        "edge_floor": fitted.edge_floor,
    }
