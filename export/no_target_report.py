"""The report of a no-target rule on rows of features: what it keeps, what it lets through.

False poses per target-free kind (before and after the rule) on each target-free split given (the
fit split, a held-out split, a set of other kinds), and target-frame detection per depth bin (fixed
1-4, 4-7, 7-10 d) before and after, with the good detections (depth within ``GOOD_DEPTH_ERROR``) a
filter wants kept. ``report`` builds it as a dict (the JSON report), ``format_report`` as the tables
the CLI prints. The rows come from :mod:`export.calibrate`.

Statistics: with zero false poses on n target-free fit frames, a new frame's chance to pass is about
1 / (n + 1); to bound it at 0.1 % with 95 % confidence takes n ≈ 3,000 fit frames without a false pose
(the rule of three). A held-out target-free split says how the fitted rule does on frames it never saw.
"""

from __future__ import annotations

import math

from flightpose.estimate.detection import NoTargetRule
from flightpose.measure import metrics

DEFAULT_MAX_FALSE_RATE = 0.001
#: A target-frame pose counts as good when its depth is within this fraction of the true depth.
GOOD_DEPTH_ERROR = 0.25


def passes(rule: NoTargetRule | None, row: dict) -> bool:
    """Whether a row's frame is answered with a pose: fusion said ``ok`` and the rule (None: no rule)
    neither fails it on its thresholds nor finds it unconfirmed by its edges."""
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
        after = sum(passes(rule, r) for r in sel)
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
        after = sum(passes(rule, r) for r in sel)
        good = [r for r in sel if r["status"] == "ok" and depth_good(r)]
        good_after = sum(passes(rule, r) for r in good)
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


def depth_good(row: dict) -> bool:
    """Whether a target-frame row's pose depth is within ``GOOD_DEPTH_ERROR`` of the true depth."""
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
            + (
                f"; under an edge score of {e['edge_floor']:.4f} (half the lowest of a good detection) no score keeps a pose"
                if e.get("edge_floor") is not None
                else ""
            )
        )
    g = rep["goal"]
    if g["false_pct_worst_split"] is not None:
        lines.append(
            f"goal: false poses <= {g['max_false_pct']:.1f} %: {'met' if g['false_met'] else 'NOT met'} "
            f"({g['false_pct_worst_split']:.2f} % worst split); detections retained >= 99 %: "
            f"{'met' if g['retained_met'] else 'NOT met'} ({_pct(g['retained_pct']).strip()})"
        )
    return "\n".join(lines)
