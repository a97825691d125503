"""The scores of `flightpose eval` and of a replay: per-frame errors, the per-bin accuracy tables, the
refinement's paths, and the temporal scores of a pose stream (jitter, lag, NEES) with the pose filter's
own tracked scoring. The metric definitions live here once; `flightpose.measure.evaluate` (the pipeline over a
BOP split), `sim_link.replay` (the poses a service published) and training's validation all call them.

Protocol (metrics.wdr_accuracy): ADD over 1,000 mesh vertices drawn with replacement (seed fixed),
divided by the diameter from models_info.json; near / medium / far are equal thirds of the
ground-truth depth range of the evaluated frames; a frame without a pose fails every threshold.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from flightpose.core.geometry import matrix_to_quaternion
from flightpose.measure import metrics
from flightpose.track.consistency import TemporalSums, nees, pose_error, temporal_sums

BIN_KEYS = (*metrics.DEPTH_BIN_NAMES, "all")
PER_LEVEL_KEY = "add_0.1d"


def frame_errors(
    R: np.ndarray | None,
    t_mm: np.ndarray | None,
    R_true: np.ndarray,
    t_true_mm: np.ndarray,
    K: np.ndarray,
    pts: np.ndarray,
) -> dict[str, float | None]:
    """The per-frame errors of an estimate (R, t_mm; R None: no pose, every error None) against the
    truth (R_true, t_true_mm), on the model points `pts` (mm), REP in the camera K: add_mm, adi_mm,
    rep_px, rot_deg, trans_mm and the SPEED terms e_q, e_t."""
    if R is None:
        return dict(add_mm=None, adi_mm=None, rep_px=None, rot_deg=None, trans_mm=None, e_q=None, e_t=None)
    e_q, e_t = metrics.speed_errors(matrix_to_quaternion(R), t_mm, matrix_to_quaternion(R_true), t_true_mm)
    return dict(
        add_mm=metrics.add(R, t_mm, R_true, t_true_mm, pts),
        adi_mm=metrics.adi(R, t_mm, R_true, t_true_mm, pts),
        rep_px=metrics.rep(R, t_mm, R_true, t_true_mm, pts, K),
        rot_deg=metrics.rotation_error_deg(R, R_true),
        trans_mm=metrics.translation_error(t_mm, t_true_mm),
        e_q=float(e_q[0]),
        e_t=float(e_t[0]),
    )


def record_errors(R, t_mm, rec, pts) -> dict[str, float | None]:
    """`frame_errors` against a BOP record's ground truth and camera."""
    return frame_errors(R, t_mm, rec.R, rec.t_mm, rec.K, pts)


def column(frames: list[dict], key: str, scale: float = 1.0) -> np.ndarray:
    return np.array([np.nan if f[key] is None else f[key] / scale for f in frames], np.float64)


def _speed_by_bin(frames: list[dict], labels: np.ndarray) -> dict[str, float | None]:
    score = column(frames, "e_q") + column(frames, "e_t")
    out: dict[str, float | None] = {}
    for i, name in enumerate(BIN_KEYS):
        sel = np.ones(len(frames), bool) if name == "all" else labels == i
        s = score[sel]
        s = s[np.isfinite(s)]
        out[name] = float(s.mean()) if s.size else None
    return out


def _detected_by_bin(frames: list[dict], labels: np.ndarray) -> dict[str, float | None]:
    ok = np.array([f["status"] == "ok" for f in frames], bool)
    out: dict[str, float | None] = {}
    for i, name in enumerate(BIN_KEYS):
        sel = np.ones(len(frames), bool) if name == "all" else labels == i
        out[name] = 100.0 * float(ok[sel].mean()) if sel.any() else None
    return out


def _range_error_by_bin(frames: list[dict], labels: np.ndarray) -> dict[str, dict[str, float | None]]:
    """The error of the estimated range (‖t‖) relative to the true one, % — median (its bias) and
    median absolute — per bin over frames with a pose: the error along the line of sight, which
    dominates the translation error of a monocular pose (0.1 d at 9 d is 1.1 % of range)."""
    rel = np.array(
        [
            np.linalg.norm(f["t_mm"]) / np.linalg.norm(f["t_true_mm"]) - 1.0
            if f.get("t_mm") is not None and f.get("t_true_mm") is not None
            else np.nan
            for f in frames
        ],
        np.float64,
    )
    return {
        "median": _median_by_bin(100.0 * rel, labels),
        "median_abs": _median_by_bin(100.0 * np.abs(rel), labels),
    }


def _median_by_bin(values: np.ndarray, labels: np.ndarray) -> dict[str, float | None]:
    """Median of the finite ``values`` per depth bin and over all (None where a bin has none)."""
    out: dict[str, float | None] = {}
    for i, name in enumerate(BIN_KEYS):
        v = values if name == "all" else values[labels == i]
        v = v[np.isfinite(v)]
        out[name] = float(np.median(v)) if v.size else None
    return out


def depth_labels(
    frames: list[dict], diameter: float, depth_bins: str = "thirds"
) -> tuple[np.ndarray, np.ndarray]:
    """The near / medium / far label of each frame (0, 1, 2; -1 outside every fixed bin) and the bins'
    edges (mm): equal thirds of the frames' depth range ("thirds") or 1-4-7-10 d ("fixed")."""
    depths = np.array([f["depth_mm"] for f in frames], np.float64)
    if depth_bins == "thirds":
        return metrics.depth_bins_equal_thirds(depths)
    if depth_bins == "fixed":
        return metrics.depth_bins_fixed(depths, diameter)
    raise ValueError(f"depth_bins: expected 'thirds' or 'fixed', found {depth_bins!r}")


def summarize(frames: list[dict], diameter: float, depth_bins: str = "thirds") -> dict[str, Any]:
    """Accuracy tables from per-frame errors (the `frames` list that `evaluate` returns)."""
    labels, edges = depth_labels(frames, diameter, depth_bins)
    add_d, rep_px = column(frames, "add_mm", diameter), column(frames, "rep_px")
    out: dict[str, Any] = metrics.accuracy_table(add_d, rep_px, labels)
    out.update(
        metrics.binned_accuracy(
            column(frames, "adi_mm", diameter), labels, metrics.ADD_THRESHOLDS_D, "adi_{:g}d"
        )
    )
    out["speed"] = _speed_by_bin(frames, labels)
    out["detected"] = _detected_by_bin(frames, labels)
    if frames and all("t_true_mm" in f for f in frames):  # the pipeline's frames carry both translations
        out["range_error_pct"] = _range_error_by_bin(frames, labels)
    out["rotation_error_deg_median"] = _median_by_bin(column(frames, "rot_deg"), labels)
    out["depth_bins"] = "equal_thirds" if depth_bins == "thirds" else "fixed_1_4_7_10_d"
    out["depth_edges_mm"] = [float(e) for e in edges]
    out["n_frames"] = len(frames)
    out["n_per_bin"] = {name: int((labels == i).sum()) for i, name in enumerate(metrics.DEPTH_BIN_NAMES)}
    return out


def temporal_scores(sums, nees_values) -> dict[str, Any]:
    """Jitter, lag and NEES of one pose stream (``flightpose.track.filter.temporal_sums`` over its sequences and
    the per-frame NEES values), the keys and units of ``flightpose eval --track``."""
    from flightpose.track.consistency import nees_band

    v = np.asarray([x for x in nees_values if np.isfinite(x)], np.float64)

    def num(x: float) -> float | None:
        return float(x) if np.isfinite(x) else None

    return {
        "jitter_deg": num(sums.jitter_deg),
        "jitter_mm": num(sums.jitter_trans),
        "jitter_pairs": sums.pairs,
        "lag_frames": num(sums.lag_frames_rot),
        "lag_frames_trans": num(sums.lag_frames_trans),
        "nees_mean": float(v.mean()) if v.size else None,
        "nees_median": float(np.median(v)) if v.size else None,
        # indicative: one sequence's NEES values are correlated in time (flightpose.track.filter.nees_band)
        "nees_band": list(nees_band(6, v.size)) if v.size else None,
    }


class StreamPose(NamedTuple):
    """A pose of a stream as the pose filter keeps it: ``R`` model → camera, ``t`` in mm, ``covariance``
    6×6 over (δθ rad, δt mm) or None. ``track.Measurement``, ``track.TrackResult`` and a
    ``protocol.Pose`` (read in mm, its default) have the same three fields and serve as well."""

    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray | None = None


@dataclass
class TrackedScores:
    """The temporal scores of a raw pose stream and of the pose filter's, pooled over sequences: the
    one scorer behind ``flightpose eval --track`` (its own filter over the measurements,
    `score_tracked`) and a replay of ``serve --track`` (the poses the service's filter published,
    ``sim_link.replay.tracked_report``), so both measure jitter, lag and NEES alike.

    Frames come through `add` in time order; `end_sequence` closes a sequence (jitter and lag pairs
    never straddle two; ``flightpose.track.filter.temporal_sums`` per sequence, pooled). NEES is each pose's
    error under its own covariance, ``nees(pose_error(truth, pose), covariance)``, wherever the pose has
    one. Poses are `StreamPose`-like (R, t in mm, covariance or None)."""

    raw_sums: TemporalSums = field(default_factory=TemporalSums)  # of the closed sequences
    tracked_sums: TemporalSums = field(default_factory=TemporalSums)
    raw_nees: list[float] = field(default_factory=list)
    tracked_nees: list[float] = field(default_factory=list)
    _open: list[tuple] = field(default_factory=list, repr=False)  # (R_true, t_true, raw, tracked)

    def add(self, R_true: np.ndarray, t_true_mm: np.ndarray, raw, tracked, measured) -> float | None:
        """One frame of the open sequence against its truth (R, t in mm): the raw pose (jitter and lag;
        None: none), the filtered pose (None: no track), and what the filter measured, whose NEES is
        the raw stream's (None: nothing; a replay's raw pose is its measurement). Returns the filtered
        pose's NEES (None where it has no pose or no covariance; not finite for a far-off pose)."""
        self._open.append((R_true, t_true_mm, raw, tracked))
        if measured is not None and measured.covariance is not None:
            error = pose_error(R_true, t_true_mm, measured.R, measured.t)
            self.raw_nees.append(nees(error, measured.covariance))
        if tracked is None or tracked.covariance is None:
            return None
        value = nees(pose_error(R_true, t_true_mm, tracked.R, tracked.t), tracked.covariance)
        self.tracked_nees.append(value)
        return value

    def end_sequence(self) -> None:
        """Close the open sequence (none open: nothing to do)."""
        if not self._open:
            return
        R_true, t_true = [f[0] for f in self._open], [f[1] for f in self._open]
        for k, name in ((2, "raw_sums"), (3, "tracked_sums")):
            poses = [f[k] for f in self._open]
            R = [p.R if p is not None else None for p in poses]
            t = [p.t if p is not None else None for p in poses]
            setattr(self, name, getattr(self, name) + temporal_sums(R, t, R_true, t_true))
        self._open = []

    def raw(self) -> dict[str, Any]:
        """The raw stream's `temporal_scores` (closed sequences)."""
        return temporal_scores(self.raw_sums, self.raw_nees)

    def tracked(self) -> dict[str, Any]:
        """The filtered stream's `temporal_scores` (closed sequences)."""
        return temporal_scores(self.tracked_sums, self.tracked_nees)


def frame_stamp(rec, rate_hz: float) -> float:
    """A frame's time (s): the reader's stamp where it gives one, else image_id / rate_hz."""
    s = getattr(rec, "stamp", None)
    return float(s) if s is not None else rec.image_id / rate_hz


def split_sequences(records: Sequence, rate_hz: float) -> list[list[int]]:
    """Indices of `records` per sequence (scene_id, gt_index), each in time order."""
    sequences: dict[tuple, list[int]] = {}
    for i, rec in enumerate(records):
        sequences.setdefault((rec.scene_id, rec.gt_index), []).append(i)
    return [
        sorted(idx, key=lambda i: (frame_stamp(records[i], rate_hz), records[i].image_id))
        for idx in sequences.values()
    ]


def _filter_sequence(
    records: Sequence, estimates: Sequence, config, rate_hz: float, measurements: Sequence | None = None
) -> list[tuple]:
    """One sequence through a fresh pose filter: (measurement or None, tracker result) per frame."""
    from flightpose.track.filter import Tracker
    from flightpose.track.inputs import measurement_from_estimate

    tracker = Tracker(config)
    steps = []
    for k, (rec, est) in enumerate(zip(records, estimates, strict=True)):
        m = measurements[k] if measurements is not None and measurements[k] is not None else None
        m = m if m is not None else measurement_from_estimate(est)
        steps.append((m, tracker.update(frame_stamp(rec, rate_hz), m)))
    return steps


def _tracked_frame(
    rec, est, r, pts: np.ndarray, image: str, nees_value: float | None = None
) -> dict[str, Any]:
    """The per-frame record of a filtered pose (tracker result `r`; `nees_value` its NEES against the truth),
    as `evaluate` writes a raw one."""
    has = r.has_track
    return {
        "image": image,
        "gt_index": rec.gt_index,
        "depth_mm": rec.depth_mm,
        "status": "ok" if has else est.status,
        "mode": r.mode,
        "gated_out": bool(r.gated_out),
        "mahalanobis": float(r.mahalanobis) if np.isfinite(r.mahalanobis) else None,
        "nees": float(nees_value) if nees_value is not None and np.isfinite(nees_value) else None,
        **record_errors(r.R if has else None, r.t if has else None, rec, pts),
    }


def _sequence_steps(
    idx: list[int],
    records: Sequence,
    estimates: Sequence,
    config,
    rate_hz: float,
    measurements: Sequence | None,
    results: Sequence | None,
) -> list[tuple]:
    """The (measurement or None, tracker result) per frame of the sequence `idx`: the loop's own steps
    where `results` holds them, else a fresh filter's over the estimates (`_filter_sequence`)."""
    given = [measurements[i] for i in idx] if measurements is not None else None
    if results is not None:
        return list(zip(given or [None] * len(idx), [results[i] for i in idx], strict=True))
    return _filter_sequence([records[i] for i in idx], [estimates[i] for i in idx], config, rate_hz, given)


def _loop_counts(track_results: Sequence, n_frames: int) -> dict[str, Any]:
    """What the filter did over the scored frames: gated_out and reacquisitions (frames), tracking_pct."""
    gated = reacquired = tracking = 0
    for r in track_results:
        gated += r.gated_out
        reacquired += r.reacquired
        tracking += r.mode == "tracking"
    return dict(
        gated_out=int(gated),
        reacquisitions=int(reacquired),
        tracking_pct=100.0 * tracking / max(1, n_frames),
    )


def score_tracked(
    records: Sequence,
    estimates: Sequence,
    pts: np.ndarray,
    diameter: float,
    *,
    depth_bins: str = "thirds",
    rate_hz: float = 5.0,
    config=None,
    images: Sequence[str] | None = None,
    measurements: Sequence | None = None,
    results: Sequence | None = None,
) -> tuple[dict[str, Any], dict[str, Any], list[dict]]:
    """`eval --track`: the pose filter (flightpose.track.filter) over each sequence in time order.

    `records[i]` (a BOP FrameRecord) and `estimates[i]` (its raw PoseEstimate: R, t in mm, 6×6
    covariance over (rad, mm)) are one frame; how the estimates were produced does not matter here.
    Sequences are (scene_id, gt_index); a frame's time is `rec.stamp` (s) where the reader gives one,
    else `image_id / rate_hz` (BOP has no stamps; a missing image id is a dropped frame, which the
    filter sees as a longer step). Returns (raw temporal scores, the tracked table: `summarize`'s keys
    plus jitter_deg, jitter_mm, lag_frames, lag_frames_trans, nees_mean, nees_band, gated_out, ...,
    and the tracked per-frame errors, in the order of `records` so both tables share depth bins;
    `images` names them as the raw frames do). `measurements[i]`: what the filter fuses of frame i where
    it is not the estimate itself (a refinement's edges: ``TrackResult.measurement``; None: the estimate).
    `results[i]`: the filter's own step on frame i where a loop already ran it (``FrameRecord.track_result``
    of ``flightpose.loop.flight_loop``, whose filter also fused late detections): scored as they are, with
    `measurements[i]` (None: the frame fused nothing) as the raw measurement, instead of re-filtering.
    """
    from flightpose.track.config import TrackConfig

    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise ValueError(f"rate_hz: expected a finite number > 0, found {rate_hz}")
    config = config or TrackConfig()
    sequences = split_sequences(records, rate_hz)
    tracked: list[dict | None] = [None] * len(records)
    scores = TrackedScores()
    track_results = []
    for idx in sequences:
        steps = _sequence_steps(idx, records, estimates, config, rate_hz, measurements, results)
        for i, (m, r) in zip(idx, steps, strict=True):
            rec, est = records[i], estimates[i]
            raw = StreamPose(est.R, est.t) if est.ok else None
            value = scores.add(rec.R, rec.t_mm, raw, r if r.has_track else None, m)
            track_results.append(r)
            image = images[i] if images is not None else str(rec.image_path)
            tracked[i] = _tracked_frame(rec, est, r, pts, image, value)
        scores.end_sequence()

    frames = [f for f in tracked if f is not None]
    table = summarize(frames, diameter, depth_bins)
    table.update(scores.tracked())
    table.update(
        _loop_counts(track_results, len(frames)),
        n_sequences=len(sequences),
        rate_hz=float(rate_hz),
        diameter_mm=diameter,
    )
    return scores.raw(), table, frames


def path_report(frames: list[dict], diameter: float) -> dict[str, Any]:
    """Which path answered each frame and how well each path's covariance holds, with what the
    refinement did: {"pose_from": {path: frames}, "refine_skipped": {why: frames}, "refine_score":
    quantiles of the refinement's score where it ran, "nees": {path: {n, median, mean, inside_95_pct}},
    "made_worse" / "made_better": frames the refinement moved across ADD-0.1d from the network's pose
    (and their % of the frames it answered), "alternative": refined poses an alternative start won,
    "turned": refined poses a turned start won, "faint_cell": poses the faint-cell search found}."""
    from flightpose.track.consistency import CHI2_6DOF_95

    ok = [f for f in frames if f["status"] == "ok"]

    def counts(key: str, rows: list[dict]) -> dict[str, int]:
        return {k: sum(f[key] == k for f in rows) for k in dict.fromkeys(f[key] for f in rows)}

    scores = np.array([f["refine_score"] for f in frames if f.get("refine_score") is not None], np.float64)
    out: dict[str, Any] = {
        "pose_from": counts("pose_from", ok),
        "refine_skipped": counts("refine_skipped", [f for f in frames if f.get("refine_skipped")]),
        "refine_score": (
            {f"p{q}": float(np.percentile(scores, q)) for q in (10, 25, 50, 75, 90)} if scores.size else {}
        ),
        "nees": {},
    }
    for path in out["pose_from"]:
        v = np.array([f["nees"] for f in ok if f["pose_from"] == path and f.get("nees") is not None])
        if v.size:
            out["nees"][path] = {
                "n": int(v.size),
                "median": float(np.median(v)),
                "mean": float(v.mean()),
                "inside_95_pct": float(100.0 * np.mean(v <= CHI2_6DOF_95)),
            }
    refined = [f for f in ok if f["pose_from"] == "refined" and f.get("network_add_mm") is not None]
    cut = 0.1 * diameter
    worse = sum(f["network_add_mm"] < cut <= f["add_mm"] for f in refined)
    better = sum(f["add_mm"] < cut <= f["network_add_mm"] for f in refined)
    n = max(len(refined), 1)
    out["made_worse"] = {"frames": worse, "pct": 100.0 * worse / n}
    out["made_better"] = {"frames": better, "pct": 100.0 * better / n}
    # the refined poses an alternative start won, and the poses the faint-cell search found
    out["alternative"] = sum(bool(f.get("refine_alternative")) for f in ok if f["pose_from"] == "refined")
    out["turned"] = sum(bool(f.get("refine_turned")) for f in ok if f["pose_from"] == "refined")
    out["faint_cell"] = sum(bool(f.get("faint_cell")) for f in ok)
    out["refine_starts"] = starts_distribution(frames)
    return out


def starts_distribution(frames: list[dict]) -> dict[str, int]:
    """How many frames the refinement fitted each number of starts on (``refine_starts``: the first, then
    its restarts or alternatives), by that number in ascending order; frames it did not run on left out."""
    starts = [int(f["refine_starts"]) for f in frames if f.get("refine_starts")]
    return {str(k): starts.count(k) for k in sorted(set(starts))}
