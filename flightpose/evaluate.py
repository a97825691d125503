"""`flightpose eval`: the flight pipeline (ONNX artifact + runtime fusion) over a BOP split.

Prints the docs/method.md table (ADD at 0.05/0.1/0.2/0.5 d and REP at 2/5/10/20 px per near / medium /
far / all), the true ADI and the SPEED score; `--per-level` adds the paper's single-level table
(L1..L5: each level fused alone) next to the fusion; `--plot` draws accuracy against depth; `--json`
writes the same numbers. `evaluate()` is the reusable entry point (training validation, CI floors).

Protocol (metrics.wdr_accuracy): ADD over 1,000 mesh vertices drawn with replacement (seed fixed),
divided by the diameter from models_info.json; near / medium / far are equal thirds of the
ground-truth depth range of the evaluated frames; a frame without a pose fails every threshold.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flightpose import metrics
from flightpose.bop import BopDataset, BopFormatError
from flightpose.fusion import FusionConfig
from flightpose.geometry import matrix_to_quaternion

BIN_KEYS = (*metrics.DEPTH_BIN_NAMES, "all")
PER_LEVEL_KEY = "add_0.1d"


def evenly_spaced(n: int, limit: int | None) -> np.ndarray:
    """`limit` indices spread evenly over range(n) (covers every sequence and depth), or all: the frames
    of `flightpose eval --limit` (and of `bop2mcap --limit`, so a replay scores the same ones)."""
    if limit is None or limit >= n:
        return np.arange(n)
    if limit <= 0:
        return np.arange(0)
    return np.unique(np.round(np.linspace(0, n - 1, limit)).astype(np.int64))


def _progress(iterable, total: int, enabled: bool):
    if not enabled:
        return iterable
    try:
        from tqdm import tqdm  # optional: not a runtime dependency
    except ImportError:
        return iterable
    return tqdm(iterable, total=total, desc="eval", file=sys.stderr, leave=False)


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


def _record_errors(R, t_mm, rec, pts) -> dict[str, float | None]:
    """`frame_errors` against a BOP record's ground truth and camera."""
    return frame_errors(R, t_mm, rec.R, rec.t_mm, rec.K, pts)


def fovea_placement_errors(frames: list[dict], fill: float, diameter: float) -> dict[str, Any]:
    """How far off a pass's poses would place the fovea (``virtual_camera(t, d, size, fill)``), in the
    units the training views are jittered in: the target's centre offset as a fraction of the fovea
    width (each axis; the angle between the estimated and the true direction × f_v / w) and the zoom
    error log(‖t̂‖ / ‖t‖). ``frames`` are evaluate()'s per-frame records (with ``t_mm``)."""
    off, zoom = [], []
    for f in frames:
        if f.get("t_mm") is None or f.get("t_true_mm") is None:
            continue
        t, g = np.asarray(f["t_mm"], np.float64), np.asarray(f["t_true_mm"], np.float64)
        angle = float(np.arccos(np.clip(t @ g / (np.linalg.norm(t) * np.linalg.norm(g)), -1.0, 1.0)))
        off.append(angle * fill * np.linalg.norm(t) / diameter / np.sqrt(2.0))  # per axis
        zoom.append(float(np.log(np.linalg.norm(t) / np.linalg.norm(g))))
    if not off:
        return {"n": 0}
    off_a, zoom_a = np.asarray(off), np.asarray(zoom)
    return {
        "n": len(off),
        "centre_rms": float(np.sqrt(np.mean(off_a**2))),
        "centre_p95": float(np.percentile(off_a, 95)),
        "zoom_log_std": float(zoom_a.std()),
        "zoom_log_mean": float(zoom_a.mean()),
        "zoom_log_p95_abs": float(np.percentile(np.abs(zoom_a), 95)),
    }


def _column(frames: list[dict], key: str, scale: float = 1.0) -> np.ndarray:
    return np.array([np.nan if f[key] is None else f[key] / scale for f in frames], np.float64)


def _speed_by_bin(frames: list[dict], labels: np.ndarray) -> dict[str, float | None]:
    score = _column(frames, "e_q") + _column(frames, "e_t")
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


def summarize(frames: list[dict], diameter: float, depth_bins: str = "thirds") -> dict[str, Any]:
    """Accuracy tables from per-frame errors (the `frames` list that `evaluate` returns)."""
    depths = np.array([f["depth_mm"] for f in frames], np.float64)
    if depth_bins == "thirds":
        labels, edges = metrics.depth_bins_equal_thirds(depths)
    elif depth_bins == "fixed":
        labels, edges = metrics.depth_bins_fixed(depths, diameter)
    else:
        raise ValueError(f"depth_bins: expected 'thirds' or 'fixed', found {depth_bins!r}")
    add_d, rep_px = _column(frames, "add_mm", diameter), _column(frames, "rep_px")
    out: dict[str, Any] = metrics.accuracy_table(add_d, rep_px, labels)
    out.update(
        metrics.binned_accuracy(
            _column(frames, "adi_mm", diameter), labels, metrics.ADD_THRESHOLDS_D, "adi_{:g}d"
        )
    )
    out["speed"] = _speed_by_bin(frames, labels)
    out["detected"] = _detected_by_bin(frames, labels)
    if frames and all("t_true_mm" in f for f in frames):  # the pipeline's frames carry both translations
        out["range_error_pct"] = _range_error_by_bin(frames, labels)
    out["rotation_error_deg_median"] = _median_by_bin(_column(frames, "rot_deg"), labels)
    out["depth_bins"] = "equal_thirds" if depth_bins == "thirds" else "fixed_1_4_7_10_d"
    out["depth_edges_mm"] = [float(e) for e in edges]
    out["n_frames"] = len(frames)
    out["n_per_bin"] = {name: int((labels == i).sum()) for i, name in enumerate(metrics.DEPTH_BIN_NAMES)}
    return out


def temporal_scores(sums, nees_values) -> dict[str, Any]:
    """Jitter, lag and NEES of one pose stream (``flightpose.track.temporal_sums`` over its sequences and
    the per-frame NEES values), the keys and units of ``flightpose eval --track``."""
    from flightpose.track import nees_band

    v = np.asarray([x for x in nees_values if np.isfinite(x)], np.float64)

    def num(x: float) -> float | None:
        return float(x) if np.isfinite(x) else None

    return {
        "jitter_deg": num(sums.jitter_deg),
        "jitter_mm": num(sums.jitter_trans * 1e3),
        "jitter_pairs": sums.pairs,
        "lag_frames": num(sums.lag_frames_rot),
        "lag_frames_trans": num(sums.lag_frames_trans),
        "nees_mean": float(v.mean()) if v.size else None,
        "nees_median": float(np.median(v)) if v.size else None,
        # indicative: one sequence's NEES values are correlated in time (flightpose.track.nees_band)
        "nees_band": list(nees_band(6, v.size)) if v.size else None,
    }


def _stamp(rec, rate_hz: float) -> float:
    """A frame's time (s): the reader's stamp where it gives one, else image_id / rate_hz."""
    s = getattr(rec, "stamp", None)
    return float(s) if s is not None else rec.image_id / rate_hz


def _sequences(records: Sequence, rate_hz: float) -> list[list[int]]:
    """Indices of `records` per sequence (scene_id, gt_index), each in time order."""
    sequences: dict[tuple, list[int]] = {}
    for i, rec in enumerate(records):
        sequences.setdefault((rec.scene_id, rec.gt_index), []).append(i)
    return [
        sorted(idx, key=lambda i: (_stamp(records[i], rate_hz), records[i].image_id))
        for idx in sequences.values()
    ]


def _filter_sequence(
    records: Sequence, estimates: Sequence, config, rate_hz: float, measurements: Sequence | None = None
) -> list[tuple]:
    """One sequence through a fresh pose filter: (measurement or None, tracker result) per frame."""
    from flightpose.track import Tracker, measurement_from_estimate

    tracker = Tracker(config)
    steps = []
    for k, (rec, est) in enumerate(zip(records, estimates, strict=True)):
        m = measurements[k] if measurements is not None and measurements[k] is not None else None
        m = m if m is not None else measurement_from_estimate(est)
        steps.append((m, tracker.update(_stamp(rec, rate_hz), m)))
    return steps


def _tracked_frame(rec, est, r, pts: np.ndarray, image: str) -> dict[str, Any]:
    """The per-frame record of a filtered pose (tracker result `r`), as `evaluate` writes a raw one."""
    has = r.has_track
    return {
        "image": image,
        "gt_index": rec.gt_index,
        "depth_mm": rec.depth_mm,
        "status": "ok" if has else est.status,
        "mode": r.mode,
        "gated_out": bool(r.gated_out),
        "mahalanobis": float(r.mahalanobis) if np.isfinite(r.mahalanobis) else None,
        **_record_errors(r.R if has else None, r.t * 1e3 if has else None, rec, pts),
    }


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
) -> tuple[dict[str, Any], dict[str, Any], list[dict]]:
    """`eval --track`: the pose filter (flightpose.track) over each sequence in time order.

    `records[i]` (a BOP FrameRecord) and `estimates[i]` (its raw PoseEstimate: R, t in mm, 6×6
    covariance over (rad, mm)) are one frame; how the estimates were produced does not matter here.
    Sequences are (scene_id, gt_index); a frame's time is `rec.stamp` (s) where the reader gives one,
    else `image_id / rate_hz` (BOP has no stamps; a missing image id is a dropped frame, which the
    filter sees as a longer step). Returns (raw temporal scores, the tracked table: `summarize`'s keys
    plus jitter_deg, jitter_mm, lag_frames, lag_frames_trans, nees_mean, nees_band, gated_out, ...,
    and the tracked per-frame errors, in the order of `records` so both tables share depth bins;
    `images` names them as the raw frames do). `measurements[i]`: what the filter fuses of frame i where
    it is not the estimate itself (``StageTimes.filter_measurement``; None: the estimate).
    """
    from flightpose.track import TemporalSums, TrackConfig, nees, pose_error, temporal_sums

    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise ValueError(f"rate_hz: expected a finite number > 0, found {rate_hz}")
    config = config or TrackConfig()
    sequences = _sequences(records, rate_hz)
    tracked: list[dict | None] = [None] * len(records)
    raw_sums, trk_sums = TemporalSums(), TemporalSums()
    raw_nees, trk_nees = [], []
    gated = reacquired = tracking = 0
    for idx in sequences:
        recs, ests = [records[i] for i in idx], [estimates[i] for i in idx]
        given = [measurements[i] for i in idx] if measurements is not None else None
        steps = _filter_sequence(recs, ests, config, rate_hz, given)
        truth = [(rec.R, rec.t_mm * 1e-3) for rec in recs]
        R_true, t_true = [Rt for Rt, _ in truth], [tt for _, tt in truth]
        raw_nees += [
            nees(pose_error(Rt, tt, m.R, m.t), m.covariance)
            for (m, _), (Rt, tt) in zip(steps, truth, strict=True)
            if m is not None
        ]
        trk_nees += [
            nees(pose_error(Rt, tt, r.R, r.t), r.covariance)
            for (_, r), (Rt, tt) in zip(steps, truth, strict=True)
            if r.has_track
        ]
        raw_R = [e.R if e.ok else None for e in ests]
        raw_t = [e.t * 1e-3 if e.ok else None for e in ests]
        trk_R = [r.R if r.has_track else None for _, r in steps]
        trk_t = [r.t if r.has_track else None for _, r in steps]
        raw_sums = raw_sums + temporal_sums(raw_R, raw_t, R_true, t_true)
        trk_sums = trk_sums + temporal_sums(trk_R, trk_t, R_true, t_true)
        gated += sum(r.gated_out for _, r in steps)
        reacquired += sum(r.reacquired for _, r in steps)
        tracking += sum(r.mode == "tracking" for _, r in steps)
        for i, rec, est, (_, r) in zip(idx, recs, ests, steps, strict=True):
            image = images[i] if images is not None else str(rec.image_path)
            tracked[i] = _tracked_frame(rec, est, r, pts, image)

    frames = [f for f in tracked if f is not None]
    table = summarize(frames, diameter, depth_bins)
    table.update(temporal_scores(trk_sums, trk_nees))
    table.update(
        gated_out=int(gated),
        reacquisitions=int(reacquired),
        tracking_pct=100.0 * tracking / max(1, len(frames)),
        n_sequences=len(sequences),
        rate_hz=float(rate_hz),
        diameter_mm=diameter,
    )
    return temporal_scores(raw_sums, raw_nees), table, frames


def evaluate(
    model,
    dataset_root: str | Path,
    split: str = "testing",
    *,
    per_level: bool = False,
    limit: int | None = None,
    threads: int = 2,
    fusion_config: FusionConfig | None = None,
    obj_id: int = 1,
    class_index: int = 0,
    n_points: int = 1000,
    seed: int = 0,
    depth_bins: str = "thirds",
    progress: bool = False,
    passes: str | None = None,
    track: bool = False,
    track_rate_hz: float = 5.0,
    track_config=None,
    fovea_config=None,
    mono: bool = False,
    refine: bool | None = None,
    refine_config=None,
) -> dict[str, Any]:
    """Run the flight pipeline over a BOP split and score it with flightpose.metrics.

    `model`: an artifact path or a loaded `flightpose.model.FlightModel`. Each listed image is read
    with cv2.imread and passed to `pipeline.Estimator(model, fusion_config).estimate(image, K)`; the
    sensor-camera pose is compared with scene_gt.json on `n_points` vertices of
    models/obj_{obj_id:06d}.ply (drawn with replacement, `seed`), ADD divided by the diameter of
    models_info.json. Returns {"add_0.1d": {"near", "medium", "far", "all"}, ..., "rep_5px", ...,
    "adi_0.1d" (true ADI), "speed" (mean e_q + e_t over frames with a pose), "detected" (% frames with
    a pose), "per_level" ({level: {"add_0.1d": {...}}}, with per_level: the whole pipeline, both
    passes, with fusion restricted to that level), "n_frames", "frames" (per-frame errors), ...}.
    Accuracies are percentages; an empty bin is None. `passes`: "wide", "fovea" or "both" (default:
    what the artifact serves). `track`: the loop of ``serve --track``: each sequence in time order
    beside a pose filter (at `track_rate_hz` where the dataset has no stamps, `track_config` a
    flightpose.track.TrackConfig), the track placing the fovea pass of a two-pass artifact
    (the frame skips the wide pass; "track_placed_frames" counts them); the raw table, now of the
    poses the filter was fed, gains the temporal scores, "tracked" holds the filtered poses' table
    (`score_tracked`) and "tracked_frames" their per-frame errors. `mono`: each frame is read as
    one grey channel (cv2.IMREAD_GRAYSCALE), as a monochrome camera delivers it, so the same frames
    score colour and mono. `refine`: model-based refinement against the full frame on (True) or off
    (False); None: what the artifact says (`refine_config`: a flightpose.refine.RefineConfig). The
    result's "paths" section (``path_report``) counts the
    frames each path answered, the refinement's score distribution, the frames it made worse or better
    than the network's pose, and each path's NEES.
    """
    from flightpose.bench import library_versions
    from flightpose.model import load_model
    from flightpose.pipeline import Estimator

    if isinstance(model, (str, Path)):
        model_path = str(model)
        model = load_model(model, threads=threads)
    else:
        model_path = getattr(model, "path", None)
    dataset = BopDataset(dataset_root)
    records = _split_records(dataset, split, obj_id, limit)
    diameter = dataset.diameter(obj_id)
    pts = metrics.sample_vertices(dataset.load_mesh(obj_id).vertices, n_points, seed)
    levels = model.metadata.levels
    estimator = Estimator(
        model,
        fusion_config=fusion_config,
        class_index=class_index,
        passes=passes,
        fovea_config=fovea_config,
        refine=refine,
        refine_config=refine_config,
    )
    config = estimator.config  # the artifact's fusion defaults unless overridden

    started = time.perf_counter()
    # with track, the track places the fovea pass as it does in `serve --track` (closed loop)
    loop = (track_rate_hz, track_config) if track and estimator.trained_for_fovea else None
    runs, n_images = _run_pipeline(estimator, records, len(levels) if per_level else 0, mono, progress, loop)
    images = [_image_name(rec, dataset.root) for rec in records]
    frames = [
        _frame(rec, image, estimate, times, pts)
        for rec, image, (estimate, _, times) in zip(records, images, runs, strict=True)
    ]
    level_frames = _level_frames(records, images, runs, levels, pts) if per_level else {}
    elapsed = time.perf_counter() - started

    result = summarize(frames, diameter, depth_bins)
    result["paths"] = path_report(frames, diameter)
    # frames whose fovea the wide pass's most confident cell placed (its levels gave no pose)
    result["cell_placed_frames"] = sum(
        times.pose_from == "fovea" and times.placed_by == "wide" and times.wide_status not in ("", "ok")
        for _, _, times in runs
    )
    if per_level:
        result["per_level"] = _per_level_table(level_frames, result, diameter, depth_bins)
        result["level_frames"] = level_frames
    if track:
        estimates = [estimate for estimate, _, _ in runs]
        given = [getattr(times, "filter_measurement", None) for _, _, times in runs]
        tracking = dict(
            depth_bins=depth_bins,
            rate_hz=track_rate_hz,
            config=track_config,
            images=images,
            measurements=given,
        )
        result.update(_tracked_sections(records, estimates, pts, diameter, split, **tracking))
        result["track_placed_frames"] = sum(times.placed_by == "track" for _, _, times in runs)
    result.update(
        split=split,
        dataset=str(Path(dataset_root)),
        model=model_path,
        model_sha256=getattr(model, "sha256", None),
        passes=estimator.passes,
        refined=estimator.refiner is not None,
        mono=mono,
        diameter_mm=diameter,
        n_points=n_points,
        seed=seed,
        fusion={k: getattr(config, k) for k in ("objectness_threshold", "alpha", "lam")},
        seconds_per_frame=elapsed / max(1, n_images),
        data_sha256=data_fingerprint(records),
        versions=library_versions(),
        frames=frames,
    )
    return result


def _tracked_sections(records, estimates, pts, diameter, split, **tracking) -> dict[str, Any]:
    """`evaluate(track=True)`'s additions: the raw temporal scores, "tracked" (`score_tracked`'s table
    and the split) and "tracked_frames"; `tracking` are score_tracked's keyword arguments."""
    raw_temporal, tracked, tracked_frames = score_tracked(records, estimates, pts, diameter, **tracking)
    return {**raw_temporal, "tracked": {**tracked, "split": split}, "tracked_frames": tracked_frames}


def data_fingerprint(records: Sequence) -> str:
    """SHA-256 over what an evaluation read: each record's image bytes, in order, with its ground truth
    (R, t) and camera K. Two runs with the same fingerprint scored the same frames against the same
    truth (a re-render that moved a pixel or a pose changes it)."""
    import hashlib

    h = hashlib.sha256()
    seen: set[Path] = set()
    for rec in records:
        if rec.image_path not in seen:
            seen.add(rec.image_path)
            h.update(Path(rec.image_path).read_bytes())
        for a in (rec.R, rec.t_mm, rec.K):
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
    return h.hexdigest()


def _split_records(dataset: BopDataset, split: str, obj_id: int, limit: int | None) -> list:
    """The split's records of `obj_id`, `limit` of them spread evenly (`evenly_spaced`); at least one."""
    records = dataset.split(split, obj_id=obj_id)
    records = [records[i] for i in evenly_spaced(len(records), limit)]
    if not records:
        raise BopFormatError(
            dataset.list_file(split), "images", f"at least one image of obj_id {obj_id}", "none"
        )
    return records


def _run_pipeline(
    estimator, records: Sequence, n_levels: int, mono: bool, progress: bool, loop: tuple | None = None
) -> tuple[list[tuple], int]:
    """(estimate, single-level estimates, stage times) per record, and the number of images run: one
    pipeline run per image, whatever its number of instances. With `n_levels`, each level also alone
    (all α cells of the quota go to it, one reference size: the paper's single-level rows).

    `loop` = (rate_hz, TrackConfig or None): the closed loop of ``serve --track``. Each sequence runs
    in time order beside its own pose filter, and a frame that finds the track confirmed has the
    fovea placed by the track's prediction (no wide pass; ``placed_by`` "track"). The filter sees
    the same stamps, sequences and poses as `score_tracked`, which then reproduces it exactly."""
    from flightpose.track import TrackConfig, Tracker, filter_measurement

    cache: dict[Path, tuple] = {}
    order = [i for seq in _sequences(records, loop[0]) for i in seq] if loop else range(len(records))
    tracker, sequence = None, None
    for i in _progress(order, len(records), progress):
        rec = records[i]
        if loop and (rec.scene_id, rec.gt_index) != sequence:
            tracker, sequence = Tracker(loop[1] or TrackConfig()), (rec.scene_id, rec.gt_index)
        if rec.image_path in cache:
            continue
        image = cv2.imread(str(rec.image_path), cv2.IMREAD_GRAYSCALE if mono else cv2.IMREAD_COLOR)
        if image is None:
            raise BopFormatError(rec.image_path, "image", "an image OpenCV can decode", "undecodable data")
        stamp = _stamp(rec, loop[0]) if tracker else None
        prior = tracker.fovea_prior_mm(stamp) if tracker else None
        pose = tracker.refine_prior_mm(stamp) if tracker else None
        estimate, times = estimator.estimate(image, rec.K, prior_t_mm=prior, prior_pose=pose)
        if tracker:
            tracker.update(stamp, filter_measurement(estimate, times))
        singles = [estimator.estimate(image, rec.K, levels=[k])[0] for k in range(n_levels)]
        cache[rec.image_path] = (estimate, singles, times)
    return [cache[rec.image_path] for rec in records], len(cache)


def _image_name(rec, root: Path) -> str:
    """The record's image as the per-frame errors name it: relative to the dataset root where it can be."""
    path = rec.image_path
    return path.relative_to(root).as_posix() if path.is_relative_to(root) else str(path)


def _frame(rec, image: str, estimate, times, pts: np.ndarray) -> dict[str, Any]:
    """The per-frame record of the pipeline's pose: status, score, pass, translations, errors."""
    ok = estimate.ok
    return {
        "image": image,
        "gt_index": rec.gt_index,
        "depth_mm": rec.depth_mm,
        "status": estimate.status,
        "score": float(estimate.score),
        "pose_from": times.pose_from,
        "placed_by": times.placed_by,
        "refine_start": times.refine_start,
        "refine_skipped": times.refine_skipped,
        "refine_score": float(times.refine_score) if np.isfinite(times.refine_score) else None,
        "refine_ms": times.refine * 1e3,
        "wide_status": times.wide_status,
        "t_mm": [float(v) for v in estimate.t] if ok else None,
        "R": [float(v) for v in np.asarray(estimate.R).reshape(9)] if ok else None,
        "t_true_mm": [float(v) for v in rec.t_mm],
        # the pose's error against its covariance (6-DoF NEES: χ²(6) for a consistent covariance)
        "nees": _nees(rec, estimate) if ok else None,
        # the network's pose the refinement started from, scored the same way (None: not refined)
        "network_add_mm": (
            metrics.add(*times.refine_from, rec.R, rec.t_mm, pts) if times.refine_from is not None else None
        ),
        **_record_errors(estimate.R if ok else None, estimate.t if ok else None, rec, pts),
    }


def _nees(rec, estimate) -> float | None:
    from flightpose.track import nees, pose_error

    cov = np.asarray(estimate.covariance, np.float64)
    if not np.all(np.isfinite(cov)):
        return None
    v = nees(pose_error(rec.R, rec.t_mm, estimate.R, estimate.t), cov)
    return float(v) if np.isfinite(v) else None


def path_report(frames: list[dict], diameter: float) -> dict[str, Any]:
    """Which path answered each frame and how well each path's covariance holds, with what the
    refinement did: {"pose_from": {path: frames}, "refine_skipped": {why: frames}, "refine_score":
    quantiles of the refinement's score where it ran, "nees": {path: {n, median, mean, inside_95_pct}},
    "made_worse" / "made_better": frames the refinement moved across ADD-0.1d from the network's pose
    (and their % of the frames it answered)}."""
    from flightpose.track import CHI2_6DOF_95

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
    return out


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
    for path, v in rep["nees"].items():
        lines.append(
            f"NEES ({path}, 6 DoF, chi2(6) median 5.35): median {v['median']:.2f}, mean {v['mean']:.2f}, "
            f"{v['inside_95_pct']:.1f} % <= 12.59 (of {v['n']})"
        )
    return "\n".join(lines)


def _level_frames(
    records: Sequence, images: Sequence[str], runs: Sequence[tuple], levels: Sequence[str], pts: np.ndarray
) -> dict[str, list[dict]]:
    """The per-frame records of each level fused alone, by level name."""
    out: dict[str, list[dict]] = {name: [] for name in levels}
    for rec, image, (_, singles, _) in zip(records, images, runs, strict=True):
        for name, est in zip(levels, singles, strict=False):
            out[name].append(
                {
                    "image": image,
                    "gt_index": rec.gt_index,
                    "depth_mm": rec.depth_mm,
                    "status": est.status,
                    **_record_errors(est.R if est.ok else None, est.t if est.ok else None, rec, pts),
                }
            )
    return out


def _per_level_table(
    level_frames: dict[str, list[dict]], fused: dict[str, Any], diameter: float, depth_bins: str
) -> dict[str, dict]:
    """ADD-0.1d and detection of each level alone, and of the fusion (`fused`, the summarized table)."""
    per = {}
    for name, frames in level_frames.items():
        s = summarize(frames, diameter, depth_bins)  # same frames, so the same depth bins
        per[name] = {PER_LEVEL_KEY: s[PER_LEVEL_KEY], "detected": s["detected"]}
    per["fusion"] = {PER_LEVEL_KEY: fused[PER_LEVEL_KEY], "detected": fused["detected"]}
    return per


# ---------------------------------------------------------------------------------------- reporting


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
    if by_track:  # the closed loop: those frames ran the fovea pass alone, placed by the track
        lines.append(f"fovea placed by the track (no wide pass) in {by_track} of {result['n_frames']} frames")
    return "\n".join(lines)


def plot_accuracy_vs_depth(result: dict[str, Any], path: str | Path, n_bins: int = 10) -> Path:
    """Accuracy (ADD-0.1d, REP-5px; single levels dashed) against ground-truth depth in diameters."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = result["diameter_mm"]

    def curve(frames, key, threshold, scale):
        depth = np.array([f["depth_mm"] for f in frames]) / d
        err = _column(frames, key, scale)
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


# --------------------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    from flightpose.pipeline import ROTATION_VIEWS

    p = argparse.ArgumentParser(
        prog="flightpose eval",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--model", required=True, help="the ONNX artifact, e.g. models/cube.onnx (required)")
    p.add_argument(
        "--data", required=True, help="BOP dataset root, holding testing.txt, models/, seq_*/ (required)"
    )
    p.add_argument("--split", default="testing", help="list file name without .txt (default: %(default)s)")
    p.add_argument("--json", metavar="OUT", help="write the numbers (and per-frame errors) as JSON")
    p.add_argument("--plot", metavar="PNG", help="plot accuracy against depth (needs matplotlib)")
    p.add_argument("--per-level", action="store_true", help="also fuse each level alone (paper's L1..L5)")
    p.add_argument(
        "--passes",
        choices=("wide", "fovea", "both"),
        help="wide pass only, fovea pass (placed by the wide pose) alone, or both with the agreement "
        "check (default: what the artifact serves: both when it was trained for the fovea pass)",
    )
    p.add_argument(
        "--fovea-fill",
        type=float,
        metavar="F",
        help="fraction of the fovea width the target's diameter spans (default: the artifact's)",
    )
    p.add_argument(
        "--fovea-passes",
        type=int,
        metavar="N",
        help="fovea passes per frame, each re-zoomed on the last (default: the artifact's)",
    )
    p.add_argument(
        "--fovea-rotations",
        type=int,
        choices=ROTATION_VIEWS,
        help="quarter-turn views of the final fovea pass fused in one PnP (default: the artifact's)",
    )
    p.add_argument(
        "--fovea-perspective-depth",
        type=float,
        metavar="D",
        help="nearer than D diameters the fovea fill shrinks so the box's nearest corners keep their size "
        "there; 0: a constant fill (default: the artifact's, flightpose.fovea.perspective_depth_d)",
    )
    p.add_argument(
        "--no-cell-fallback",
        action="store_true",
        help="when the wide pass's levels give no pose, skip the fovea pass instead of placing it by the "
        "wide pass's most confident cell (the default places it)",
    )
    p.add_argument(
        "--mono",
        action="store_true",
        help="read every frame as one grey channel, as a monochrome camera sends it",
    )
    p.add_argument(
        "--refine",
        choices=("on", "off"),
        help="model-based refinement against the full frame: on, off (default: what the artifact says)",
    )
    p.add_argument(
        "--threads", type=int, default=2, help="onnxruntime intra-op threads (default: %(default)s)"
    )
    p.add_argument(
        "--limit", type=int, metavar="N", help="N frames spread evenly over the split (default: all)"
    )
    p.add_argument(
        "--bins",
        choices=("thirds", "fixed"),
        default="thirds",
        help="near/medium/far: equal thirds of the depth range (published) or 1-4-7-10 d (default: %(default)s)",
    )
    p.add_argument("--obj-id", type=int, default=1, help="BOP obj_id of the target (default: %(default)s)")
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the 1,000 ADD vertices (default: %(default)s)"
    )
    p.add_argument("--no-frames", action="store_true", help="leave the per-frame errors out of the JSON")
    p.add_argument(
        "--track",
        action="store_true",
        help="run serve --track's loop: each sequence in time order through the pose filter "
        "(flightpose.track), the track placing the fovea pass (no wide pass); a 'tracked' table, "
        "jitter, lag, NEES, gated-out poses (use without --limit: a subset is not a sequence)",
    )
    p.add_argument(
        "--track-rate-hz",
        type=float,
        default=5.0,
        help="frame rate that turns image ids into stamps when the dataset has none (default: %(default)s)",
    )
    from flightpose import overlay

    overlay.add_arguments(p)
    return p


def write_overlays(
    result: dict[str, Any], dataset_root, split, obj_id, limit, directory, count
) -> list[Path]:
    """`flightpose eval --overlay`: ``count`` of the evaluated frames (spread over the ranges) pictured
    with their estimated and true boxes (``flightpose.overlay``); the paths written."""
    from flightpose import overlay

    dataset = BopDataset(dataset_root)
    records = _split_records(dataset, split, obj_id, limit)
    frames = result["frames"]
    if len(frames) != len(records):
        raise ValueError(f"--overlay: expected {len(records)} per-frame rows, found {len(frames)}")
    diameter = dataset.diameter(obj_id)
    corners = overlay.box_corners(dataset.load_mesh(obj_id).vertices)
    mono = bool(result.get("mono"))
    shots = []
    for i in overlay.pick([rec.depth_mm for rec in records], count):
        rec, row = records[i], frames[i]
        image = cv2.imread(str(rec.image_path), cv2.IMREAD_GRAYSCALE if mono else cv2.IMREAD_COLOR)
        R = np.asarray(row["R"], np.float64).reshape(3, 3) if row.get("R") is not None else None
        t = np.asarray(row["t_mm"], np.float64) if row.get("t_mm") is not None else None
        errors = {**row, "range_err": overlay.range_error(t, rec.t_mm)}
        shots.append(
            overlay.Shot(
                image=image,
                K=rec.K,
                estimate=(R, t) if R is not None else None,
                truth=(rec.R, rec.t_mm),
                lines=overlay.error_lines(row["status"], row.get("pose_from", ""), errors, diameter),
                depth_mm=float(rec.depth_mm),
                name=row["image"],
                good=None if row.get("add_mm") is None else row["add_mm"] < 0.1 * diameter,
            )
        )
    return overlay.write(directory, shots, corners, diameter)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from flightpose.artifact import MetadataError
    from flightpose.model import ModelError
    from flightpose.pipeline import FoveaConfig

    try:
        result = evaluate(
            args.model,
            args.data,
            args.split,
            per_level=args.per_level,
            limit=args.limit,
            threads=args.threads,
            obj_id=args.obj_id,
            seed=args.seed,
            depth_bins=args.bins,
            progress=sys.stderr.isatty(),
            passes=args.passes,
            fovea_config=FoveaConfig(
                fill=args.fovea_fill,
                iterations=args.fovea_passes,
                rotations=args.fovea_rotations,
                cell_fallback=not args.no_cell_fallback,
                perspective_depth_d=args.fovea_perspective_depth,
            ),
            track=args.track,
            track_rate_hz=args.track_rate_hz,
            mono=args.mono,
            refine={"on": True, "off": False}.get(args.refine),
        )
    except (BopFormatError, MetadataError, ModelError, FileNotFoundError, ValueError) as exc:
        print(f"flightpose eval: error: {exc}", file=sys.stderr)
        return 2
    print(format_table(result))
    print(format_paths(result["paths"]))
    if result.get("cell_placed_frames"):
        print(
            f"fovea placed by the wide pass's most confident cell (its levels gave no pose) in "
            f"{result['cell_placed_frames']} of {result['n_frames']} frames"
        )
    if "tracked" in result:
        print(f"\ntracked (pose filter, {result['tracked']['rate_hz']:g} Hz nominal):")
        print(format_table(result["tracked"]))
        print(format_temporal(result))
    if args.plot:
        try:
            print(f"plot: {plot_accuracy_vs_depth(result, args.plot)}")
        except ImportError:
            print("flightpose eval: --plot needs matplotlib (pip install matplotlib)", file=sys.stderr)
            return 2
    if args.overlay:
        written = write_overlays(
            result, args.data, args.split, args.obj_id, args.limit, args.overlay, args.overlay_count
        )
        print(f"overlay: {len(written) - 1} frames and {written[-1]}" if written else "overlay: no frames")
    if args.json:
        per_frame = ("frames", "level_frames", "tracked_frames")
        out = {k: v for k, v in result.items() if not (args.no_frames and k in per_frame)}
        Path(args.json).write_text(json.dumps(out, indent=1))
        print(f"json: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
