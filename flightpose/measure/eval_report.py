"""`flightpose eval`'s tables and plot: the docs/method.md accuracy table, ADD by the sky behind the
target, the raw-against-tracked temporal table (shared with the replay report), the refinement's paths,
accuracy against depth. Text and pictures only: the numbers come from `flightpose.measure.scoring` and
`flightpose.measure.background`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from flightpose.measure import metrics
from flightpose.measure.background import BACKGROUNDS, UNKNOWN
from flightpose.measure.scoring import BIN_KEYS, PER_LEVEL_KEY, column


def _fmt(v: float | None, digits: int = 1) -> str:
    return "   -  " if v is None else f"{v:6.{digits}f}"


def format_table(result: dict[str, Any]) -> str:
    """The docs/method.md table as text, percentages per near / medium / far / all."""
    e = result["depth_edges_mm"]
    d = result["diameter_mm"]
    head = f"{'':22s}" + "".join(f"{k:>8s}" for k in BIN_KEYS)
    n = result["n_per_bin"]
    lines = [
        f"{result['n_frames']} frames of {result.get('split', '?')}; depth bins "
        f"({result['depth_bins']}): near {e[0] / d:.2f}-{e[1] / d:.2f} d ({n['near']}), "
        f"medium {e[1] / d:.2f}-{e[2] / d:.2f} d ({n['medium']}), far {e[2] / d:.2f}-{e[3] / d:.2f} d ({n['far']})",
        head,
    ]

    def row(label, values, digits=1):
        lines.append(f"{label:22s}" + "".join(f"  {_fmt(values[k], digits)}" for k in BIN_KEYS))

    for th in metrics.ADD_THRESHOLDS_D:
        row(f"ADD-{th:g}d %", result[f"add_{th:g}d"])
    for th in metrics.REP_THRESHOLDS_PX:
        row(f"REP-{th:g}px %", result[f"rep_{th:g}px"])
    row("ADI-0.1d % (true ADI)", result["adi_0.1d"])
    row("SPEED (detected)", result["speed"], 3)
    row("detected %", result["detected"])
    if "range_error_pct" in result:
        row("range bias % (median)", result["range_error_pct"]["median"], 2)
        row("range |error| % (med)", result["range_error_pct"]["median_abs"], 2)
    if "rotation_error_deg_median" in result:
        row("rotation error (med °)", result["rotation_error_deg_median"], 2)
    if "per_level" in result:
        lines += [
            "",
            f"single level vs fusion, {PER_LEVEL_KEY.replace('add_', 'ADD-')} % (paper: L1..L5)",
            head,
        ]
        for i, (name, v) in enumerate(result["per_level"].items()):
            label = name if name == "fusion" else f"L{i + 1} ({name})"
            row(label, v[PER_LEVEL_KEY])
    return "\n".join(lines)


def format_background(table: dict[str, Any], key: str = "add_0.1d") -> str:
    """``background_table`` as text: ``key`` (ADD-0.1d) per class of the sky behind the target and depth
    bin, and the frames of each class."""
    head = f"{'background, ' + key.replace('add_', 'ADD-') + ' %':22s}"
    lines = [head + "".join(f"{k:>8s}" for k in BIN_KEYS) + f"{'frames':>8s}"]
    for name in BACKGROUNDS:
        row = table[name]
        lines.append(f"{name:22s}" + "".join(f"  {_fmt(row[key][k])}" for k in BIN_KEYS) + f"{row['n']:8d}")
    if table.get(UNKNOWN):
        lines.append(f"no class (no readable mask, or no ring in the image): {table[UNKNOWN]} frames")
    return "\n".join(lines)


TEMPORAL_ROWS = (
    ("jitter_deg", "jitter rotation (deg)", 3),
    ("jitter_mm", "jitter translation (mm)", 2),
    ("lag_frames", "lag, rotation (frames)", 2),
    ("lag_frames_trans", "lag, translation (frames)", 2),
    ("nees_mean", "NEES mean (6 dof)", 2),
    ("nees_median", "NEES median", 2),
)


def temporal_rows(raw: dict[str, Any], tracked: dict[str, Any]) -> list[str]:
    """The raw-against-tracked table lines (jitter, lag, NEES), shared by eval and replay reports."""

    def cell(table, key, digits):
        v = table.get(key)
        if v is None:
            return f"{'-':>10s}"
        return f"{v:10.{digits}f}" if abs(v) < 1e5 else f"{v:10.3g}"  # NEES of a wrong pose is huge

    lines = [f"{'':28s}{'raw':>10s}{'tracked':>10s}"]
    return lines + [f"{label:28s}{cell(raw, k, d)}{cell(tracked, k, d)}" for k, label, d in TEMPORAL_ROWS]


def format_temporal(result: dict[str, Any]) -> str:
    """Raw against tracked: jitter, lag, NEES, gated-out measurements (`evaluate(..., track=True)`)."""
    t = result["tracked"]
    lines = temporal_rows(result, t)
    lines.append(
        f"gated out {t['gated_out']}, tracks started {t['reacquisitions']}, in tracking mode "
        f"{t['tracking_pct']:.1f} % of {t['n_frames']} frames over {t['n_sequences']} sequences"
    )
    by_track = result.get("track_placed_frames")
    if by_track:  # the closed loop: those frames were placed (or refined) from the track's prediction
        lines.append(
            f"started from the track's prediction (no wide pass) in {by_track} of {result['n_frames']} frames"
        )
    return "\n".join(lines)


def format_paths(rep: dict[str, Any]) -> str:
    """``path_report`` as text lines."""
    lines = ["pose from: " + ", ".join(f"{k} {v}" for k, v in rep["pose_from"].items())]
    if rep["refine_skipped"]:
        lines.append(
            "refinement not taken: " + ", ".join(f"{k} {v}" for k, v in rep["refine_skipped"].items())
        )
    if rep["refine_score"]:
        lines.append("refine score " + " ".join(f"{k} {v:.2f}" for k, v in rep["refine_score"].items()))
        lines.append(
            f"refinement across ADD-0.1d: made better {rep['made_better']['frames']} "
            f"({rep['made_better']['pct']:.1f} %), made worse {rep['made_worse']['frames']} "
            f"({rep['made_worse']['pct']:.1f} %) of the frames it answered"
        )
    if rep.get("alternative") or rep.get("turned") or rep.get("faint_cell"):
        lines.append(
            f"alternative starts won {rep.get('alternative', 0)} refined poses, turned starts "
            f"{rep.get('turned', 0)}; the faint-cell search found {rep.get('faint_cell', 0)} poses"
        )
    if rep.get("refine_starts"):
        lines.append(format_starts(rep["refine_starts"]))
    for path, v in rep["nees"].items():
        lines.append(
            f"NEES ({path}, 6 DoF, chi2(6) median 5.35): median {v['median']:.2f}, mean {v['mean']:.2f}, "
            f"{v['inside_95_pct']:.1f} % <= 12.59 (of {v['n']})"
        )
    return "\n".join(lines)


def format_starts(distribution: dict[str, int]) -> str:
    """``starts_distribution`` as a text line: frames per number of starts, their mean and maximum."""
    counts = {int(k): v for k, v in distribution.items()}
    n = sum(counts.values())
    mean = sum(k * v for k, v in counts.items()) / n
    return (
        "refinement starts per frame: "
        + ", ".join(f"{k}: {v}" for k, v in counts.items())
        + f" (mean {mean:.2f}, max {max(counts)}, of {n} frames)"
    )


def plot_accuracy_vs_depth(result: dict[str, Any], path: str | Path, n_bins: int = 10) -> Path:
    """Accuracy (ADD-0.1d, REP-5px; single levels dashed) against ground-truth depth in diameters."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = result["diameter_mm"]

    def curve(frames, key, threshold, scale):
        depth = np.array([f["depth_mm"] for f in frames]) / d
        err = column(frames, key, scale)
        edges = np.linspace(depth.min(), depth.max() + 1e-9, n_bins + 1)
        idx = np.clip(np.digitize(depth, edges) - 1, 0, n_bins - 1)
        centres = 0.5 * (edges[1:] + edges[:-1])
        acc = [
            100.0 * float((np.nan_to_num(err[idx == b], nan=np.inf) < threshold).mean())
            if (idx == b).any()
            else np.nan
            for b in range(n_bins)
        ]
        counts = np.bincount(idx, minlength=n_bins)
        return centres, np.array(acc), counts, edges

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    frames = result["frames"]
    x, add_acc, counts, edges = curve(frames, "add_mm", 0.1, d)
    _, rep_acc, _, _ = curve(frames, "rep_px", 5.0, 1.0)
    ax2 = ax.twinx()
    ax2.bar(x, counts, width=np.diff(edges) * 0.9, color="0.85", zorder=0)
    ax2.set_ylabel("frames per bin")
    ax.set_zorder(ax2.get_zorder() + 1)
    ax.patch.set_visible(False)
    ax.plot(x, add_acc, "o-", color="C0", lw=2, label="ADD-0.1d (fusion)")
    ax.plot(x, rep_acc, "s-", color="C1", lw=2, label="REP-5px (fusion)")
    for i, name in enumerate(result.get("level_frames", {})):
        _, acc, _, _ = curve(result["level_frames"][name], "add_mm", 0.1, d)
        ax.plot(x, acc, "--", color=f"C{i + 2}", lw=1, label=f"ADD-0.1d {name} alone")
    for e in result["depth_edges_mm"][1:-1]:
        ax.axvline(e / d, color="0.5", ls=":", lw=1)
    ax.set_xlabel("ground-truth depth (object diameters)")
    ax.set_ylabel("accuracy (%)")
    ax.set_ylim(-2, 102)
    ax.set_title(f"{result.get('split', '')}: accuracy against depth ({result['n_frames']} frames)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
