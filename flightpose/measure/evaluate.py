"""`evaluate()`: the flight pipeline (ONNX artifact + runtime fusion) over a BOP split, scored.

The numbers of the docs/method.md table (ADD at 0.05/0.1/0.2/0.5 d and REP at 2/5/10/20 px per near /
medium / far / all), the true ADI and the SPEED score, ADD by the sky behind the target (black, limb,
earth: `flightpose.measure.background`); with `per_level` the paper's single-level table
(L1..L5: each level fused alone) next to the fusion; with `track` the loop of `serve --track` and its
filtered poses. The reusable entry point (training validation, CI floors, `flightpose eval`, whose
options, printed tables, plot and overlays are `flightpose.measure.eval_cli`'s); the scores are
`flightpose.measure.scoring`'s, the tables and the plot `flightpose.measure.eval_report`'s.

Protocol (metrics.wdr_accuracy): ADD over 1,000 mesh vertices drawn with replacement (seed fixed),
divided by the diameter from models_info.json; near / medium / far are equal thirds of the
ground-truth depth range of the evaluated frames; a frame without a pose fails every threshold.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flightpose.bop.layout import BopFormatError, recorded_frame_rate_hz
from flightpose.bop.reader import BopDataset, read_image
from flightpose.core.undistort import undistort_image
from flightpose.estimate.fusion import FusionConfig
from flightpose.measure import metrics
from flightpose.measure.background import background_table, classify_record, label_frames
from flightpose.measure.scoring import (
    PER_LEVEL_KEY,
    frame_stamp,
    path_report,
    record_errors,
    score_tracked,
    split_sequences,
    summarize,
)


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
    track_rate_hz: float | None = None,
    track_config=None,
    fovea_config=None,
    mono: bool = False,
    refine: bool | None = None,
    refine_config=None,
) -> dict[str, Any]:
    """Run the flight pipeline over a BOP split and score it with flightpose.measure.metrics.

    `model`: an artifact path or a loaded `flightpose.estimate.model.FlightModel`. Each listed image is read
    with cv2.imread through `pipeline.Estimator(model, fusion_config).estimate(image, K)`; the pose is
    compared with scene_gt.json on `n_points` vertices of models/obj_{obj_id:06d}.ply (with replacement,
    `seed`), ADD divided by the diameter of models_info.json. Returns {"add_0.1d": {"near", "medium",
    "far", "all"}, ..., "rep_5px", ..., "adi_0.1d" (true ADI), "speed" (mean e_q + e_t where a pose),
    "detected" (% frames with a pose), "background" (by the sky behind: `background.background_table`),
    "per_level" ({level: {"add_0.1d": ...}}: fusion restricted to that level), "frames" (per-frame), ...}.
    Accuracies are percentages; an empty bin is None. `passes`: "wide", "fovea" or "both" (default:
    what the artifact serves). `track`: the loop of ``serve --track`` (flightpose.loop.flight_loop)
    over each sequence in time order (stamps at `track_rate_hz`, None: the set's recorded rate or 5 Hz;
    `track_config` a TrackConfig; "track_placed_frames" counts the frames whose fovea the track placed);
    the raw table gains the temporal scores, "tracked" holds the filtered poses' table
    (`score_tracked`) and "tracked_frames" their per-frame errors. `mono`: each frame is read as
    one grey channel (cv2.IMREAD_GRAYSCALE), as a monochrome camera delivers it, so the same frames
    score colour and mono. `refine`: model-based refinement against the full frame on (True) or off
    (False); None: what the artifact says (`refine_config`: a flightpose.refine.config.RefineConfig). The
    result's "paths" section (``path_report``) counts the frames each path answered, the refinement's
    score distribution, the frames it made worse or better than the network's pose, each path's NEES.
    """
    options = dict(fusion_config=fusion_config, class_index=class_index, passes=passes)
    options.update(fovea_config=fovea_config, refine=refine, refine_config=refine_config)
    model, model_path, estimator = _estimator(model, threads, options)
    dataset = BopDataset(dataset_root)
    records, diameter = split_records(dataset, split, obj_id, limit), dataset.diameter(obj_id)
    pts = metrics.sample_vertices(dataset.load_mesh(obj_id).vertices, n_points, seed)
    rate_hz = recorded_frame_rate_hz(dataset_root) if track_rate_hz is None else track_rate_hz
    tracking = dict(rate_hz=rate_hz, config=track_config) if track else None
    result, frames, seconds = _scored_run(
        estimator, dataset, records, pts, per_level, mono, progress, tracking, diameter, split, depth_bins
    )
    result.update(split=split, dataset=str(Path(dataset_root)), model=model_path)
    run = dict(mono=mono, diameter_mm=diameter, n_points=n_points, seed=seed)
    result.update(_provenance(model, estimator, records, run, seconds), frames=frames)
    return result


def _scored_run(
    estimator, dataset, records, pts, per_level, mono, progress, tracking, diameter, split, depth_bins
) -> tuple[dict[str, Any], list[dict], float]:
    """The pipeline over `records` (with `tracking` = {"rate_hz", "config"}: the loop of `serve --track`,
    flightpose.loop.flight_loop, over each sequence) and its tables: (the result: `_tables` and the
    tracked sections, the per-frame records, the seconds per image run)."""
    levels, started = estimator.model.metadata.levels, time.perf_counter()
    loop = (tracking["rate_hz"], tracking["config"]) if tracking else None
    runs, n_images = _run_pipeline(estimator, records, len(levels) if per_level else 0, mono, progress, loop)
    images = [_image_name(rec, dataset.root) for rec in records]
    frames = [
        _frame(rec, image, estimate, frame_record, pts)
        for rec, image, (estimate, _, frame_record) in zip(records, images, runs, strict=True)
    ]
    level_frames = _level_frames(records, images, runs, levels, pts) if per_level else {}
    elapsed = time.perf_counter() - started
    backgrounds = [classify_record(rec) for rec in records]  # the sky behind the target, from the truth
    label_frames(frames, backgrounds)
    result = _tables(frames, level_frames, runs, diameter, depth_bins)
    result["background"] = background_table(frames, diameter, depth_bins)
    if tracking:
        sections = _tracked_sections(
            records, runs, pts, diameter, split, depth_bins=depth_bins, images=images, **tracking
        )
        label_frames(sections["tracked_frames"], backgrounds)
        sections["tracked"]["background"] = background_table(sections["tracked_frames"], diameter, depth_bins)
        result.update(sections)
    return result, frames, elapsed / max(1, n_images)


def _tables(frames: list[dict], level_frames: dict, runs, diameter: float, depth_bins: str) -> dict[str, Any]:
    """The raw frames' tables: `summarize`'s, "paths", "cell_placed_frames", and where `level_frames`
    holds them (per_level) the per-level table with those frames."""
    result = summarize(frames, diameter, depth_bins)
    result["paths"] = path_report(frames, diameter)
    result["cell_placed_frames"] = _cell_placed_frames(runs)
    if level_frames:
        result["per_level"] = _per_level_table(level_frames, result, diameter, depth_bins)
        result["level_frames"] = level_frames
    return result


def _estimator(model, threads: int, options: dict[str, Any]) -> tuple[Any, str | None, Any]:
    """(the loaded model, the path it was loaded from, its pipeline.Estimator with ``options``):
    `model` is an artifact path or a loaded FlightModel."""
    from flightpose.estimate.model import load_model
    from flightpose.estimate.pipeline import Estimator

    if isinstance(model, (str, Path)):
        model_path, model = str(model), load_model(model, threads=threads)
    else:
        model_path = getattr(model, "path", None)
    return model, model_path, Estimator(model, **options)


def _cell_placed_frames(runs) -> int:
    """The frames whose fovea the wide pass's most confident cell placed (its levels gave no pose)."""
    return sum(
        frame_record.pose_from == "fovea"
        and frame_record.placed_by == "wide"
        and frame_record.wide_status not in ("", "ok")
        for _, _, frame_record in runs
    )


def _provenance(model, estimator, records, run: dict[str, Any], seconds_per_frame: float) -> dict[str, Any]:
    """What a result needs to be reproduced and compared: the artifact, the path it served, the run's
    settings (``run``: mono, diameter, ADD points and seed), the fusion's, the speed, the data's
    fingerprint, the library versions."""
    from flightpose.measure.system import library_versions

    config = estimator.config  # the artifact's fusion defaults unless overridden
    return dict(
        model_sha256=getattr(model, "sha256", None),
        passes=estimator.passes,
        refined=estimator.refiner is not None,
        **run,
        fusion={k: getattr(config, k) for k in ("objectness_threshold", "alpha", "lam")},
        seconds_per_frame=seconds_per_frame,
        data_sha256=data_fingerprint(records),
        versions=library_versions(),
    )


def _tracked_sections(records, runs, pts, diameter, split, **tracking) -> dict[str, Any]:
    """`evaluate(track=True)`'s additions: the raw temporal scores, "tracked" (`score_tracked`'s table
    and the split), "tracked_frames" and "track_placed_frames" (the frames whose fovea the track
    placed); `tracking` are score_tracked's keyword arguments but the filter's steps and measurements,
    which are the loop's own (``FrameRecord.track_result``, each with the measurement it was given)."""
    estimates = [estimate for estimate, _, _ in runs]
    results = [frame_record.track_result for _, _, frame_record in runs]
    if all(r is not None for r in results):  # the loop's filter (flightpose.loop.flight_loop)
        given = [r.measurement for r in results]
    else:  # a filter error reset the loop's track on some frame: score_tracked filters the poses anew
        given, results = None, None
    raw_temporal, tracked, tracked_frames = score_tracked(
        records, estimates, pts, diameter, measurements=given, results=results, **tracking
    )
    return {
        **raw_temporal,
        "tracked": {**tracked, "split": split},
        "tracked_frames": tracked_frames,
        "track_placed_frames": sum(frame_record.placed_by == "track" for _, _, frame_record in runs),
    }


def data_fingerprint(records: Sequence) -> str:
    """SHA-256 over what an evaluation read: each record's image bytes, in order, with its ground truth
    (R, t) and camera K (and lens, where it has distortion). Two runs with the same fingerprint scored
    the same frames against the same truth (a re-render that moved a pixel or a pose changes it)."""
    import hashlib

    h = hashlib.sha256()
    seen: set[Path] = set()
    for rec in records:
        if rec.image_path not in seen:
            seen.add(rec.image_path)
            h.update(Path(rec.image_path).read_bytes())
        for a in (rec.R, rec.t_mm, rec.K):
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
        lens = rec.distortion
        if not lens.is_pinhole:  # a pinhole record hashes as before the lens existed
            h.update(str(lens.as_dict()).encode())
    return h.hexdigest()


def split_records(dataset: BopDataset, split: str, obj_id: int, limit: int | None) -> list:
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
    """(estimate, single-level estimates, the frame's FrameRecord) per record, and the number of images
    run: one pipeline run per image, whatever its number of instances. With `n_levels`, each level also
    alone (all α cells of the quota go to it, one reference size: the paper's single-level rows).

    `loop` = (rate_hz, TrackConfig or None): the loop of ``serve --track``
    (``flightpose.loop.flight_loop.FlightLoop``), a new one for each sequence, which runs in time order.
    With the artifact's refinement: acquisition, then tracking (each frame refined from the filter's
    prediction) with the network beside it as an ``InlineDetector`` (its pose of a frame is fused at
    the next frame: the lag of a detector that finishes within a frame period, deterministic); without
    one, every frame through the single-frame path, the track placing its fovea pass (no wide pass;
    ``placed_by`` "track"). The filter's steps are the loop's (``FrameRecord.track_result``)."""
    cache: dict[Path, tuple] = {}
    order = [i for seq in split_sequences(records, loop[0]) for i in seq] if loop else range(len(records))
    flight, sequence = None, None
    for i in _progress(order, len(records), progress):
        rec = records[i]
        if loop and (rec.scene_id, rec.gt_index) != sequence:
            flight, sequence = _flight_loop(estimator, loop[1]), (rec.scene_id, rec.gt_index)
        if rec.image_path in cache:
            continue
        # as the service decodes: a colour frame the loop will track straight to grey, its file's bytes
        # to the detector
        grey = flight is not None and not mono and flight.wants_grey(lens=rec.distortion)
        image, encoded = _read_frame(rec, mono, grey=grey)
        if flight is not None:
            estimate, frame_record = flight.step(image, rec.K, frame_stamp(rec, loop[0]), encoded=encoded)
        else:
            estimate, frame_record = estimator.estimate(image, rec.K)
        singles = [estimator.estimate(image, rec.K, levels=[k])[0] for k in range(n_levels)]
        cache[rec.image_path] = (estimate, singles, frame_record)
    return [cache[rec.image_path] for rec in records], len(cache)


def _read_frame(rec, mono: bool, grey: bool) -> tuple[np.ndarray, bytes | None]:
    """A record's image (``mono``: one grey channel, as a monochrome camera delivers it; ``grey``: a
    colour file decoded straight to grey) and, with ``grey``, its file's bytes (what the detector
    decodes in colour). An image through a lens with distortion is remapped to the pinhole camera with
    its K, as the service does (read in colour, not grey: its file's bytes would reach the detector
    unremapped)."""
    lens = rec.distortion
    grey = grey and lens.is_pinhole and rec.bit_depth <= 8  # a raw sensor's frame is mono already
    encoded = Path(rec.image_path).read_bytes() if grey else None
    if grey:
        image = cv2.imdecode(np.frombuffer(encoded, np.uint8), cv2.IMREAD_GRAYSCALE)
    else:
        image = read_image(rec.image_path, rec.bit_depth, grey=mono or rec.bit_depth > 8)
    if image is None:
        raise BopFormatError(rec.image_path, "image", "an image OpenCV can decode", "undecodable data")
    return undistort_image(image, rec.K, lens), encoded


def _flight_loop(estimator, config):
    """The loop of one sequence, its filter a new ``Tracker(config)`` (None: the defaults); with the
    artifact's refinement, the network beside it as an ``InlineDetector``."""
    from flightpose.loop.detector import InlineDetector
    from flightpose.loop.flight_loop import FlightLoop
    from flightpose.track.config import TrackConfig
    from flightpose.track.filter import Tracker

    detector = InlineDetector(estimator) if estimator.refiner is not None else None
    return FlightLoop(estimator, Tracker(config or TrackConfig()), detector=detector)


def _image_name(rec, root: Path) -> str:
    """The record's image as the per-frame errors name it: relative to the dataset root where it can be."""
    path = rec.image_path
    return path.relative_to(root).as_posix() if path.is_relative_to(root) else str(path)


def _frame(rec, image: str, estimate, frame_record, pts: np.ndarray) -> dict[str, Any]:
    """The per-frame record of the pipeline's pose: status, score, pass, translations, errors."""
    ok = estimate.ok
    return {
        "image": image,
        "gt_index": rec.gt_index,
        "depth_mm": rec.depth_mm,
        "status": estimate.status,
        "score": float(estimate.score),
        "pose_from": frame_record.pose_from,
        "placed_by": frame_record.placed_by,
        "refine_start": frame_record.refine_start,
        "refine_skipped": frame_record.refine_skipped,
        "refine_score": float(frame_record.refine_score) if np.isfinite(frame_record.refine_score) else None,
        "refine_ms": frame_record.times["refine"] * 1e3,
        "wide_status": frame_record.wide_status,
        "faint_cell": bool(frame_record.faint_cell),
        "refine_alternative": bool(frame_record.refine_alternative),
        "refine_turned": bool(frame_record.refine_turned),
        "refine_starts": int(frame_record.refine_starts),
        "t_mm": [float(v) for v in estimate.t] if ok else None,
        "R": [float(v) for v in np.asarray(estimate.R).reshape(9)] if ok else None,
        "t_true_mm": [float(v) for v in rec.t_mm],
        # the pose's error against its covariance (6-DoF NEES: χ²(6) for a consistent covariance)
        "nees": _nees(rec, estimate) if ok else None,
        # the network's pose the refinement started from, scored the same way (None: not refined)
        "network_add_mm": (
            metrics.add(*frame_record.refine_from, rec.R, rec.t_mm, pts)
            if frame_record.refine_from is not None
            else None
        ),
        **record_errors(estimate.R if ok else None, estimate.t if ok else None, rec, pts),
    }


def _nees(rec, estimate) -> float | None:
    from flightpose.track.consistency import nees, pose_error

    cov = np.asarray(estimate.covariance, np.float64)
    if not np.all(np.isfinite(cov)):
        return None
    v = nees(pose_error(rec.R, rec.t_mm, estimate.R, estimate.t), cov)
    return float(v) if np.isfinite(v) else None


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
                    **record_errors(est.R if est.ok else None, est.t if est.ok else None, rec, pts),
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
