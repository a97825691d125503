"""Ship a trained model: export FP32 and INT8, evaluate both through the flight pipeline, measure
their latency, fix the CI accuracy floor, and write the model card.

    python -m export.ship --checkpoint runs/flight/ckpt.pt --data data/cube512 --out models

Writes OUT/cube.onnx, OUT/cube_int8.onnx, OUT/cube.md (the card), OUT/cube_accuracy.png,
OUT/cube_learning.png (with --training-log), OUT/cube_eval.json (every number of the card) and
OUT/cube_floor.json (the CI set and its figures, read by tests/test_model_floor.py).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from export.curve import curve_rows, format_rows, plot_learning_curve, read_log
from flightpose.evaluate import evaluate, format_table, format_temporal, plot_accuracy_vs_depth
from flightpose.model import load_model
from flightpose.pipeline import ROTATION_VIEWS

#: The CI accuracy-floor set: seeded, never trained on (the training set uses another seed).
FLOOR_SET = {"train_scenes": 0, "test_scenes": 10, "frames": 10, "size": 1024, "seed": 2026}
FLOOR_TOLERANCE_POINTS = 5.0


#: Training images the INT8 artifact is calibrated on (both calibration methods see the same ones).
INT8_CALIB_IMAGES = 128
#: evaluate()'s per-frame lists: the card's JSON keeps the tables, not these.
PER_FRAME_KEYS = ("frames", "level_frames", "tracked_frames")


def floor_tolerance(card_pct: float) -> float:
    """How far below the card a floor figure may fall: a quarter of it, at least 3 points, at most
    FLOOR_TOLERANCE_POINTS (on 100 frames one frame is one point). Relative, so a card figure of a
    few points still leaves a check that can fail (the ADD-0.5d figure carries it while ADD-0.1d is
    low)."""
    return float(min(FLOOR_TOLERANCE_POINTS, max(3.0, 0.25 * card_pct)))


def render_floor_set(root: str | Path) -> Path:
    from sim_link.synth import generate

    generate(
        root,
        FLOOR_SET["train_scenes"],
        FLOOR_SET["test_scenes"],
        frames=FLOOR_SET["frames"],
        size=FLOOR_SET["size"],
        seed=FLOOR_SET["seed"],
        workers=1,
        progress=False,
    )
    return Path(root)


def floor_errors(result: dict) -> dict[str, float]:
    """Median errors over the floor set (a missed frame counts as infinitely wrong): they keep the
    floor test able to fail even where ADD-0.1d is low."""
    rot = [np.inf if f["rot_deg"] is None else f["rot_deg"] for f in result["frames"]]
    te = [np.inf if f["e_t"] is None else f["e_t"] for f in result["frames"]]
    return {
        "rot_deg_median": float(np.median(rot)),
        "e_t_median": float(np.median(te)),
        "detected": float(result["detected"]["all"]),
    }


def network_latency_ms(
    paths: list[Path], threads: int = 2, runs: int = 200, warmup: int = 20
) -> dict[str, dict]:
    """Session latency of each model, interleaved run by run so that load on the machine hits all alike."""
    models = [load_model(p, threads=threads) for p in paths]
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (m.input_size[1], m.input_size[0], 3), dtype=np.uint8) for m in models]
    for _ in range(warmup):
        for m, im in zip(models, images, strict=True):
            m.run(im)
    times: list[list[float]] = [[] for _ in models]
    for _ in range(runs):
        for k, (m, im) in enumerate(zip(models, images, strict=True)):
            t0 = time.perf_counter()
            m.run(im)
            times[k].append((time.perf_counter() - t0) * 1e3)
    return {
        p.name: {
            "p50": statistics.median(t),
            "p90": float(np.percentile(t, 90)),
            "min": min(t),
            "runs": runs,
            "threads": threads,
        }
        for p, t in zip(paths, times, strict=True)
    }


#: The fovea settings ship tries on validation, as one grid with the final pass's quarter-turn views
#: (pipeline.ROTATION_VIEWS): the fill of the view (the network was trained around the config's
#: fovea_fill, zoom-jittered) and the passes per frame.
FOVEA_FILLS = (0.5, 0.6, 0.7)
FOVEA_PASSES = (1, 2)


def as_roots(roots) -> list:
    """One BOP root or several, as a list."""
    return [roots] if isinstance(roots, (str, Path)) else list(roots)


def pooled_validation(model, roots, threads: int, limit: int | None, **kwargs) -> dict:
    """ADD-0.1d, ADD-0.5d and detection (all) over the validation splits of several roots, frame-weighted:
    one set of a few sequences chose a setting the others disagreed with (measured: trackval's 6 sequences
    tied fill 0.5 and 0.6 at 69.0 ADD-0.1d, a 40-sequence 1–10 d set gave 57.0 and 60.8)."""
    sums, frames = {"add_0.1d": 0.0, "add_0.5d": 0.0, "detected": 0.0}, 0
    for root in as_roots(roots):
        res = evaluate(model, root, "validation", threads=threads, limit=limit, **kwargs)
        frames += res["n_frames"]
        for k in sums:
            sums[k] += res[k]["all"] * res["n_frames"]
    return {k: v / frames for k, v in sums.items()}


def choose_fovea_settings(model_path: Path, roots, threads: int = 2, limit: int = 200) -> dict:
    """The fovea settings, on validation frames (ADD-0.1d + ADD-0.5d, all), over the whole grid of
    fill × passes × quarter-turn views of the final pass — they interact: the views change what a
    second pass and each zoom are worth (an earlier model on 600 validation frames: 2 × 4 views 39.7
    ADD-0.1d at fill 0.6, 36.5 at 0.5, while one view preferred 0.5) — and the setting with the fewest session
    runs per frame within one point of the best, then the best total; over the validation splits of
    ``roots`` (each at most ``limit`` frames), pooled frame-weighted."""
    from flightpose.pipeline import FoveaConfig

    model = load_model(model_path, threads=threads)  # one session for the whole grid

    def score(n: int, fill: float, rotations: int) -> dict:
        res = pooled_validation(
            model,
            roots,
            threads,
            limit,
            fovea_config=FoveaConfig(iterations=n, fill=fill, rotations=rotations),
        )
        return {"passes": n, "fill": fill, "rotations": rotations} | res

    def total(v: dict) -> float:
        return v["add_0.1d"] + v["add_0.5d"]

    def sessions(v: dict) -> int:  # wide + the passes before the final one + the final one's views
        return v["passes"] + v["rotations"]

    grid = {
        f"{n}x{r}@{fill:g}": score(n, fill, r)
        for fill in FOVEA_FILLS
        for n in FOVEA_PASSES
        for r in ROTATION_VIEWS
    }
    best = max(total(v) for v in grid.values())
    key = min(
        (k for k, v in grid.items() if total(v) >= best - 1.0),
        key=lambda k: (sessions(grid[k]), -total(grid[k])),
    )
    chosen = grid[key]
    return {
        "scores": grid,
        "chosen": chosen["passes"],
        "fill": chosen["fill"],
        "rotations": chosen["rotations"],
        "frames": limit,
        "data": [str(r) for r in as_roots(roots)],
    }


def choose_int8_calibration(args, fp32_path: Path, int8_path: Path) -> dict:
    """The INT8 quantization, chosen on validation frames like the fovea settings: the activation
    calibration (MinMax, or the 99.99th percentile) × the operators quantized (the convolutions alone,
    as exported, or ``OP_TYPES_ALL``: activations stay 8-bit between convolutions, fewer Q/DQ pairs),
    and a mixed-precision artifact (MinMax, ``OP_TYPES_ALL``) whose modules that move the confident
    corners by ``SENSITIVE_PX`` or more when quantized alone stay in float (``export.quantize.sensitivity``,
    probed on 48 validation views), all from the same INT8_CALIB_IMAGES calibration images;
    ADD-0.1d + ADD-0.5d (all) on ``--select-frames`` validation frames of ``--select-data`` (as the fovea
    settings), the exported MinMax-convolutions artifact kept on a tie, then the order below. The winner
    is left at ``int8_path``."""
    from export.onnx_export import load_checkpoint
    from export.quantize import (
        OP_TYPES_ALL,
        OP_TYPES_CONV,
        SENSITIVE_PX,
        cached_images,
        quantize_images,
        sensitivity,
    )

    _, cfg, _ = load_checkpoint(args.checkpoint)
    calib = args.calib or args.data
    images = cached_images(calib, "training", cfg, INT8_CALIB_IMAGES)
    shifts = sensitivity(fp32_path, images, cached_images(calib, "validation", cfg, 48, seed=1))
    float_modules = tuple(m for m, px in shifts.items() if px >= SENSITIVE_PX)
    paths = {"minmax": int8_path}
    for method, ops, name, keep in (
        ("percentile", OP_TYPES_CONV, "percentile", ()),
        ("minmax", OP_TYPES_ALL, "minmax+all", ()),
        ("percentile", OP_TYPES_ALL, "percentile+all", ()),
        ("minmax", OP_TYPES_ALL, "minmax+all+mixed", float_modules),
    ):
        paths[name] = int8_path.with_name(f"{int8_path.stem}_{name.replace('+', '_')}.onnx")
        quantize_images(fp32_path, paths[name], images, method, ops, keep)
    # judged on the frames the fovea settings are chosen on: 200 frames of a few sequences told the
    # variants apart by less than their noise (one ship run: 48.5 all-INT8 vs 46.0 mixed on 200 frames;
    # 51.5 vs 59.5 on trackval's 600, FP32 61.0)
    select, limit = args.select_data, args.select_frames
    scores = {}
    for name, path in paths.items():
        res = pooled_validation(path, select, args.threads, limit)
        scores[name] = {k: res[k] for k in ("add_0.1d", "add_0.5d")}
    total = {m: sum(v.values()) for m, v in scores.items()}
    chosen = max(paths, key=lambda m: (total[m], -list(paths).index(m)))  # first of the best
    for name, path in paths.items():
        if name == chosen and name != "minmax":
            path.replace(int8_path)
        elif name != "minmax":
            path.unlink()
    return {
        "scores": scores,
        "chosen": chosen,
        "frames": limit,
        "data": [str(r) for r in as_roots(select)],
        "sensitivity_px": shifts,
        "sensitive_px": SENSITIVE_PX,
        "float_modules": list(float_modules) if chosen.endswith("mixed") else [],
    }


def set_fovea_settings(
    path: Path, iterations: int, fill: float | None = None, rotations: int | None = None
) -> None:
    """The fovea settings the runtime reads (flightpose.fovea: iterations, and fill and the final
    pass's quarter-turn views when given); an artifact without a fovea pass is an error."""
    from export.metadata import get_metadata, set_metadata

    value = get_metadata(path, "fovea")
    if value is None:
        raise ValueError(f"{path}: flightpose.fovea: expected the fovea pass's settings, found none")
    value = {**value, "iterations": int(iterations)}
    if fill is not None:
        value["fill"] = float(fill)
    if rotations is not None:
        value["rotations"] = int(rotations)
    set_metadata(path, "fovea", value)


def set_eval_summary(path: Path, summary: dict) -> None:
    """The headline accuracy the artifact carries (flightpose.eval_summary, ``flightpose info``)."""
    from export.metadata import set_metadata

    set_metadata(path, "eval_summary", summary)


def data_names(data: str | list[str]) -> str:
    """The selection roots as the card names them (one string in cards before 2026-12-15)."""
    data = as_roots(data)
    names = " + ".join(f"`{d}`" for d in data)
    return names if len(data) == 1 else f"each of {names}"


def _row(result: dict, key: str) -> dict:
    return result.get(key) or {}


def cells(d: dict) -> str:
    return " | ".join("–" if d.get(b) is None else f"{d[b]:.1f}" for b in ("near", "medium", "far", "all"))


def _num(d: dict, k: str, fmt: str) -> str:
    v = d.get(k)
    return "–" if v is None else format(v, fmt)


def _keypoints_line(meta: dict) -> str:
    scale = float(meta["train_config"].get("keypoint_scale", 1.0))
    if scale == 1.0:
        return "- Keypoints: the 8 corners of the mesh's 3D bounding box (the paper's)."
    return (
        f"- Keypoints: the 8 corners of the mesh's 3D bounding box moved to {scale:g}× their distance from its "
        f"centre (`keypoint_scale`; reference sizes {scale:g}× with them): nearer the body, so less magnified at 1–2 d."
    )


def _accuracy_section(fp32: dict) -> list[str]:
    keys = [k for k in fp32 if k.startswith("add_") or k.startswith("rep_")]
    path = "the served path: network → refinement" if fp32.get("refined") else "the network"
    return [
        f"## Accuracy, FP32, held-out test split ({path}; ADD in % of frames below k·d; REP in % below k px)",
        "| metric | near | medium | far | all |",
        "|---|---|---|---|---|",
        *[f"| {k} | {cells(fp32[k])} |" for k in keys],
        f"| adi_0.1d (true ADI) | {cells(_row(fp32, 'adi_0.1d'))} |",
        f"| detected (%) | {cells(_row(fp32, 'detected'))} |",
        *_error_rows(fp32),
        "",
    ]


def _error_rows(res: dict, lead: str = "") -> list[str]:
    """The median range and rotation errors per bin (results that have them); ``lead``: the row's first cells."""
    rows = []
    if res.get("range_error_pct"):
        rows += [
            f"|{lead} range bias (median, % of range) | {cells(res['range_error_pct']['median'])} |",
            f"|{lead} range error (median abs., %) | {cells(res['range_error_pct']['median_abs'])} |",
        ]
    if res.get("rotation_error_deg_median"):
        rows.append(f"|{lead} rotation error (median, °) | {cells(res['rotation_error_deg_median'])} |")
    return rows


def _heldout_section(heldout: dict | None) -> list[str]:
    """Both artifacts on a second held-out test set: another seed and more sequences, so that no card
    figure rests on the 10 sequences of one split alone."""
    if not heldout:
        return []
    fp32, int8 = heldout["fp32"], heldout["int8"]
    command = f" (`{heldout['command']}`)" if heldout.get("command") else ""
    return [
        f"## Accuracy on a second held-out test set: `{heldout['name']}`{command}",
        f"{fp32['n_frames']} frames in {heldout['n_sequences']} sequences, depths 1–10 d, rendered with another "
        "seed than the training and test sets (never trained on, never used to choose anything).",
        "",
        "| artifact | metric | near | medium | far | all |",
        "|---|---|---|---|---|---|",
        *[
            f"| {name} | {k} | {cells(res[k])} |"
            for name, res in (("FP32", fp32), ("INT8", int8))
            for k in ("add_0.1d", "add_0.5d")
        ],
        f"| FP32 | detected (%) | {cells(_row(fp32, 'detected'))} |",
        *_error_rows(fp32, " FP32 |"),
        "",
    ]


#: the refinement's accuracy goal (ADD-0.1d near / medium / far / all) and the authors' released weights
#: on the real SwissCube test split, for the card's "against the goal" table
GOAL_ADD_01D = {"near": 92.0, "medium": 86.0, "far": 75.0, "all": 84.0}
AUTHORS_ADD_01D = {"near": 92.4, "medium": 84.2, "far": 61.3, "all": 78.8}
PAPER_ADD_01D = {"near": 65.2, "medium": 48.7, "far": 31.9, "all": 47.9}


def _paths_line(res: dict) -> str:
    """Which path answered the frames of one evaluation and what the refinement did (its ``paths``)."""
    rep = res.get("paths") or {}
    if not rep:
        return ""
    parts = ["pose from " + ", ".join(f"{k} {v}" for k, v in rep["pose_from"].items())]
    if rep.get("refine_skipped"):
        parts.append(
            "refinement not taken: " + ", ".join(f"{k} {v}" for k, v in rep["refine_skipped"].items())
        )
    if rep.get("refine_score"):
        q = rep["refine_score"]
        parts.append(f"refine score p10 / p50 / p90 {q['p10']:.2f} / {q['p50']:.2f} / {q['p90']:.2f}")
        parts.append(
            f"across ADD-0.1d the refinement made {rep['made_better']['pct']:.1f} % of the frames it answered "
            f"better and {rep['made_worse']['pct']:.1f} % worse than the network's pose"
        )
    nees = rep.get("nees", {}).get("refined")
    if nees:
        parts.append(
            f"refined poses' NEES median {nees['median']:.2f} (χ²(6): 5.35), {nees['inside_95_pct']:.1f} % "
            "inside the 95 % bound"
        )
    return "; ".join(parts) + "."


def _refine_section(fp32: dict, network: dict | None, heldout: dict | None, test_name: str) -> list[str]:
    """The served path (network → refinement against the full frame) vs the network alone, per set."""
    if not network:
        return []
    sets = [(f"`{test_name}` (test split)", fp32, network)]
    if heldout and heldout.get("fp32_network"):
        sets.append((f"`{heldout['name']}`", heldout["fp32"], heldout["fp32_network"]))
    rows = []
    for name, served, net in sets:
        for label, res in (("network alone", net), ("served: refined", served)):
            rows.append(
                f"| {name} | {label} | {cells(res['add_0.1d'])} | {_num(res['add_0.05d'], 'all', '.1f')} | "
                f"{_num(res['add_0.5d'], 'all', '.1f')} |"
            )
    return [
        "## What the refinement adds (FP32; the network alone: `flightpose eval --refine off`)",
        "The served path aligns the target's mesh to the full-resolution frame after the network "
        "(`flightpose/refine.py`); where its score says it did not converge, the network's pose is answered.",
        "",
        "| set | pipeline | ADD-0.1d near | medium | far | all | ADD-0.05d all | ADD-0.5d all |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        *[f"- {name}: {_paths_line(served)}" for name, served, _ in sets if _paths_line(served)],
        "",
    ]


def _goal_section(fp32: dict, int8: dict, heldout: dict | None, test_name: str) -> list[str]:
    """The served path's ADD-0.1d against the goal and the published figures, with the verdict per set."""
    rows = [
        ("goal (the refinement's)", GOAL_ADD_01D),
        ("the authors' released weights, real SwissCube", AUTHORS_ADD_01D),
        ("the paper's table", PAPER_ADD_01D),
        (f"served FP32, `{test_name}`", fp32["add_0.1d"]),
        (f"served INT8, `{test_name}`", int8["add_0.1d"]),
    ]
    if heldout:
        rows += [
            (f"served FP32, `{heldout['name']}`", heldout["fp32"]["add_0.1d"]),
            (f"served INT8, `{heldout['name']}`", heldout["int8"]["add_0.1d"]),
        ]

    def verdict(res: dict) -> str:
        add = res["add_0.1d"]
        missed = [b for b in GOAL_ADD_01D if add.get(b) is None or add[b] < GOAL_ADD_01D[b]]
        return "met" if not missed else "missed in " + ", ".join(missed)

    sets = [(test_name, fp32)] + ([(heldout["name"], heldout["fp32"])] if heldout else [])
    return [
        "## Against the accuracy goal (ADD-0.1d %)",
        "| | near | medium | far | all |",
        "|---|---|---|---|---|",
        *[f"| {label} | {cells(res)} |" for label, res in rows],
        "",
        "Goal " + "; ".join(f"`{name}` FP32: {verdict(res)}" for name, res in sets) + ".",
        "",
    ]


def _reproducibility_section(fp32: dict, heldout: dict | None) -> list[str]:
    """What the numbers were computed with: library versions and a hash of each evaluated set."""
    versions = fp32.get("versions")
    if not versions:
        return []
    lines = [
        "## Reproducibility",
        "- Libraries: "
        + ", ".join(f"{k} {v}" for k, v in versions.items())
        + " (`constraints.txt` pins them).",
        f"- `{Path(str(fp32.get('dataset', '?'))).name}` testing split: sha256 `{fp32.get('data_sha256')}` "
        "(the images, their ground truth and cameras, in order: `flightpose.evaluate.data_fingerprint`).",
    ]
    if heldout and heldout["fp32"].get("data_sha256"):
        lines.append(f"- `{heldout['name']}` testing split: sha256 `{heldout['fp32']['data_sha256']}`.")
    return [*lines, ""]


def _passes_section(fp32: dict, wide: dict | None, training: dict, meta: dict) -> list[str]:
    """The same network, one pass (wide) against both (wide → fovea), and where the fovea goes."""
    if wide is None:
        return []
    lines = [
        "## Wide pass alone vs both passes (FP32)",
        "| pipeline | metric | near | medium | far | all |",
        "|---|---|---|---|---|---|",
    ]
    then = " → refine" if fp32.get("refined") else ""  # both rows refined where the artifact refines
    for key in ("add_0.1d", "add_0.2d", "add_0.5d", "rep_5px", "detected"):
        lines.append(f"| wide{then if wide.get('refined') else ''} | {key} | {cells(_row(wide, key))} |")
        lines.append(f"| wide → fovea{then} | {key} | {cells(_row(fp32, key))} |")
    fc = training.get("fovea_iterations")
    if fc:
        where = f"{fc.get('frames', 200)} validation frames" + (
            f" of {data_names(fc['data'])}" if fc.get("data") else ""
        )
        if "rotations" in fc:  # the grid fill × passes × views of the final pass
            grid = [
                f"| {v['fill']:g} | {v['passes']} | {v['rotations']} | {v['add_0.1d']:.1f} | {v['add_0.5d']:.1f} |"
                for v in fc["scores"].values()
            ]
            lines += [
                "",
                f"Fovea settings, chosen on {where} (ADD-0.1d / ADD-0.5d, all): every view of the final pass is "
                "its image turned by a quarter turn, all views' cells fused in one PnP.",
                "",
                "| fill | passes | views of the final pass | ADD-0.1d | ADD-0.5d |",
                "|---|---|---|---|---|",
                *grid,
                "",
                f"Chosen: **fill {fc['fill']:g}, {fc['chosen']} pass(es), the final one in {fc['rotations']} view(s)** — "
                "the fewest session runs per frame within a point of the best ADD-0.1d + ADD-0.5d. Each view is "
                "one more session: the latency tables below are at this setting.",
            ]
        else:  # cards written before the views
            tried = "; ".join(
                f"{v.get('passes', k)} pass(es) at fill {v.get('fill', '?')}: {v['add_0.1d']:.1f} / {v['add_0.5d']:.1f}"
                for k, v in fc["scores"].items()
            )
            lines += [
                "",
                f"Fovea: {fc['chosen']} pass(es) per frame at fill {fc.get('fill', meta.get('fovea', {}).get('fill'))} "
                f"(chosen on {where}; ADD-0.1d / ADD-0.5d all: {tried}; the fewest passes within "
                "a point of the best setting, then its best fill).",
            ]
    fp = wide.get("fovea_placement") or {}
    if fp.get("n"):
        tc = meta["train_config"]
        lines += [
            "",
            f"Where the wide pass puts the fovea ({fp['n']} frames with a wide pose): centre off by "
            f"{fp['centre_rms']:.3f} of the fovea width RMS per axis (p95 {fp['centre_p95']:.3f}), zoom "
            f"off by a log-factor of std {fp['zoom_log_std']:.3f} (mean {fp['zoom_log_mean']:+.3f}, p95 "
            f"|·| {fp['zoom_log_p95_abs']:.3f}); the training views were jittered by "
            f"{tc.get('fovea_centre_jitter')} and {tc.get('fovea_zoom_jitter')}.",
        ]
    return [*lines, ""]


def _covariance_line(covariance: dict | None) -> list[str]:
    """One line on the artifact's covariance calibration, from its fit report."""
    if not covariance:
        return []
    rep, cal = covariance["report"], covariance["calibration"]
    b, a = rep["before"], rep["after"]
    scale = (
        f"x{cal['scale_rotation']:.3g}"
        if cal["model"] == "one_scale"
        else f"x{cal['scale_rotation']:.3g} (rotation) / x{cal['scale_translation']:.3g} (translation)"
    )
    return [
        f"The covariance is fusion's scaled {scale} (`flightpose.covariance`, fitted on {rep['ok']} validation "
        f"poses): 6-DoF NEES median {b['median']:.1f} → {a['median']:.2f}, mean {b['mean']:.1f} → "
        f"{a['mean']:.1f}, inside the χ²(6) 95 % bound {b['inside_95_pct']:.1f} → {a['inside_95_pct']:.1f} %.",
        "",
    ]


def _tracking_section(fp32: dict, covariance: dict | None = None) -> list[str]:
    """The pose filter over each test sequence in time order, on the calibrated covariance:
    ``serve``'s poses, and ``serve --track``'s loop (the track places the fovea pass): the
    measurements it feeds the filter and the filtered poses. (Cards before 2026-12-14 filtered the
    open-loop poses: ``tracked`` at the top level.)"""
    loop = fp32.get("closed_loop") or {}
    tr = loop.get("tracked") or fp32.get("tracked")
    if not tr:
        return []
    raw = loop or fp32

    def row(label, table, jitter_of, nees="–", gated="–"):
        return (
            f"| {label} | {cells(_row(table, 'add_0.1d'))} | {_num(_row(table, 'add_0.5d'), 'all', '.1f')} | "
            f"{_num(jitter_of, 'jitter_deg', '.2f')} | {_num(jitter_of, 'jitter_mm', '.1f')} | {nees} | {gated} |"
        )

    band = ", ".join(f"{v:.2f}" for v in tr.get("nees_band") or [])
    placed = loop.get("track_placed_frames")
    return [
        f"## Raw vs tracked poses (flightpose.track over each test sequence at {tr.get('rate_hz', 5):g} Hz)",
        "| poses | ADD-0.1d near | medium | far | all | ADD-0.5d all | jitter ° | jitter mm | NEES mean | gated out |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *(
            [row("serve (wide → fovea" + (" → refine)" if fp32.get("refined") else ")"), fp32, {})]
            if loop
            else []
        ),
        row("serve --track: measurements" if loop else "raw", raw, raw),
        row(
            "serve --track: tracked" if loop else "tracked",
            tr,
            tr,
            f"{_num(tr, 'nees_mean', '.1f')} (95 % band {band})",
            tr.get("gated_out"),
        ),
        "",
        *(
            [
                f"serve --track placed the fovea by the track (no wide pass) in {placed} of {tr.get('n_frames')} frames.",
                "",
            ]
            if placed is not None
            else []
        ),
        *_covariance_line(covariance),
    ]


def _mono_section(fp32: dict, mono: dict | None) -> list[str]:
    """One artifact for colour and monochrome sensors: the same test frames read both ways."""
    if mono is None:
        return []
    lines = [
        "## Colour vs mono (the same test frames, FP32; mono: read as one grey channel, `eval --mono`)",
        "| frames | metric | near | medium | far | all |",
        "|---|---|---|---|---|---|",
    ]
    for key in ("add_0.1d", "add_0.5d", "detected"):
        lines.append(f"| colour | {key} | {cells(_row(fp32, key))} |")
        lines.append(f"| mono | {key} | {cells(_row(mono, key))} |")
    return [*lines, ""]


def _int8_choice_line(choice: dict | None) -> list[str]:
    if not choice:
        return []
    rows = "; ".join(f"{m} {v['add_0.1d']:.1f} / {v['add_0.5d']:.1f}" for m, v in choice["scores"].items())
    lines = [
        f"Activation calibration chosen on {choice['frames']} validation frames"
        + (f" of {data_names(choice['data'])}" if choice.get("data") else "")
        + f" (ADD-0.1d / ADD-0.5d, all): "
        f"{rows} → **{choice['chosen']}**.",
        "",
    ]
    shifts = choice.get("sensitivity_px")
    if shifts:
        worst = sorted(shifts.items(), key=lambda kv: -kv[1])
        lines += [
            "Sensitivity (each module quantized alone, median shift of the FP32-confident corners, px of the "
            f"network input; ≥ {choice['sensitive_px']} px stays float in the mixed artifact): "
            + ", ".join(f"{m} {px:.2f}" for m, px in worst[:8])
            + (f"; the other {len(worst) - 8} ≤ {worst[8][1]:.2f}" if len(worst) > 8 else "")
            + "."
            + (
                f" Float in the shipped INT8: {', '.join(choice['float_modules'])}."
                if choice.get("float_modules")
                else ""
            ),
            "",
        ]
    return lines


def _levels_and_int8_section(fp32: dict, int8: dict, int8_choice: dict | None = None) -> list[str]:
    levels = [f"| {name} | {cells(res['add_0.1d'])} |" for name, res in (fp32.get("per_level") or {}).items()]
    return [
        "## Each level alone vs the fusion (ADD-0.1d; the whole pipeline with fusion restricted to the level)",
        "| fused from | near | medium | far | all |",
        "|---|---|---|---|---|",
        *levels,
        "",
        "## FP32 vs INT8 (static QDQ, calibrated on training images)",
        "| ADD-0.1d | near | medium | far | all |",
        "|---|---|---|---|---|",
        f"| FP32 cube.onnx | {cells(fp32['add_0.1d'])} |",
        f"| INT8 cube_int8.onnx | {cells(int8['add_0.1d'])} |",
        "",
        *_int8_choice_line(int8_choice),
    ]


def _latency_section(lat: dict, bench_docs: list[dict]) -> list[str]:
    first = next(iter(lat.values()))
    lines = [
        f"## Network latency, onnxruntime, {first['threads']} threads, {first['runs']} interleaved runs",
        "| model | p50 ms | p90 ms | min ms |",
        "|---|---|---|---|",
        *[f"| {n} | {v['p50']:.2f} | {v['p90']:.2f} | {v['min']:.2f} |" for n, v in lat.items()],
        "",
    ]
    for doc in bench_docs:  # serve's path, then serve --track's loop (bench --track), then raw frames
        r = doc["results"][0]
        flags = " --track" if "closed loop" in doc["frames_source"] else ""
        flags += f" --encoding {doc['encoding']}" if doc.get("encoding", "jpeg") != "jpeg" else ""
        model = Path(str(r.get("model", {}).get("path", "?"))).name
        lines += [
            f"## End-to-end latency per stage (`flightpose bench --model {model}{flags}`, "
            f"{doc['timed_frames']} frames of {doc['frames_source']}, "
            f"{doc['system']['threads']['onnxruntime_intra_op']} threads)",
            "| stage | p50 ms | p90 ms | p99 ms | frames |",
            "|---|---|---|---|---|",
        ]
        from flightpose.bench import STAGES

        order = {name: i for i, name in enumerate(STAGES)}  # the pipeline's order (the JSON sorts keys)
        for name, v in sorted(r["latency_ms"].items(), key=lambda kv: order.get(kv[0], len(order))):
            if v["p50"] is not None:
                n = v.get("n", "")
                lines.append(f"| {name} | {v['p50']:.2f} | {v['p90']:.2f} | {v['p99']:.2f} | {n} |")
        pose_from = ", ".join(f"{k} {v}" for k, v in sorted(r.get("pose_from", {}).items()))
        lines += ["", f"FPS {r['fps']:.1f}; pose from: {pose_from}", *_budget_line(r), ""]
    return lines


#: the flight budget of the default path: frames per second, p99 end to end (ms), and p99 as a multiple
#: of the network session's own p50 (machines differ ~3× in network speed; the ratio does not)
BUDGET_FPS, BUDGET_P99_MS, BUDGET_P99_SESSIONS = 60.0, 30.0, 5.0


def _budget_line(r: dict) -> list[str]:
    """One bench result against the flight budget (``BUDGET_*``)."""
    total, session = r["latency_ms"].get("total") or {}, r["latency_ms"].get("session") or {}
    if total.get("p99") is None or not session.get("p50"):
        return []
    ratio = total["p99"] / session["p50"]
    met = r["fps"] >= BUDGET_FPS and total["p99"] <= BUDGET_P99_MS
    return [
        f"Flight budget (≥ {BUDGET_FPS:g} FPS and p99 ≤ {BUDGET_P99_MS:g} ms, or p99 ≤ {BUDGET_P99_SESSIONS:g}× "
        f"the session's p50): {r['fps']:.1f} FPS, p99 {total['p99']:.1f} ms = {ratio:.1f}× the session's p50 "
        f"{session['p50']:.2f} ms — "
        + ("**met**" if met or ratio <= BUDGET_P99_SESSIONS else "**not met**")
        + "."
    ]


def _no_target_section(no_target: dict | None) -> list[str]:
    if not no_target:
        return []
    return [
        "## No-target decision (fitted on validation frames and target-free frames; held out: "
        "the target-free testing split)",
        'The rule is in the artifact (`flightpose.no_target`); a filter gates on `status == "ok"`. '
        "`score` is one cell's objectness, not a confidence in the pose.",
        "```",
        no_target["text"],
        "```",
        "",
    ]


def _floor_section(floor: dict) -> list[str]:
    return [
        "## CI accuracy floor",
        f"`tests/test_model_floor.py` renders the seeded set {json.dumps(FLOOR_SET)} ({floor['n_frames']} frames) "
        f"and fails if ADD-0.1d or ADD-0.5d (all) drops below the figures here by more than a quarter of "
        f"them (3 to {FLOOR_TOLERANCE_POINTS:g} points): "
        f"FP32 {floor['fp32']:.1f}, INT8 {floor['int8']:.1f} (ADD-0.1d); FP32 "
        f"{floor.get('fp32_add_0.5d', float('nan')):.1f}, INT8 {floor.get('int8_add_0.5d', float('nan')):.1f} "
        "(ADD-0.5d); median rotation and translation errors may not grow by half.",
        "",
        "![accuracy vs depth](cube_accuracy.png)",
        "",
    ]


def _curve_section(curve: str, ab: dict | list[dict] | None) -> list[str]:
    lines = []
    if curve:
        lines += [
            "## Learning curve (validation split, from the training log: `python -m export.curve`)",
            curve,
            "",
            "![learning curve](cube_learning.png)",
            "",
        ]
    if ab:
        from export.ab import format_ab

        lines += ["## A/B (`python -m export.ab`: one recipe, one budget, one seed)"]
        for doc in ab if isinstance(ab, list) else [ab]:  # one table per A/B (cards before 2026-12-15: one)
            lines += [format_ab(doc), ""]
    return lines


def card(
    meta: dict,
    fp32: dict,
    int8: dict,
    lat: dict,
    floor: dict,
    training: dict,
    curve: str = "",
    wide: dict | None = None,
    bench_docs: list[dict] = (),
    no_target: dict | None = None,
    mono: dict | None = None,
    ab: dict | list[dict] | None = None,
    covariance: dict | None = None,
    heldout: dict | None = None,
    network: dict | None = None,
) -> str:
    test_name = Path(str(fp32.get("dataset", "?"))).name
    return "\n".join(
        [
            "# cube.onnx — the flight model for a SwissCube-like 1U CubeSat",
            "",
            "Written by `python -m export.ship`; every number below is in `cube_eval.json`.",
            "",
            "## Data",
            f"- Training set: `{training['synth_command']}` — {training['train_frames']} training frames "
            f"({training['train_sequences']} sequences), validation and test sequences held out (never trained on).",
            f"- Evaluated on the held-out `testing` split of `{Path(str(fp32.get('dataset', '?'))).name}`: "
            f"{fp32['n_frames']} frames, depths 1–10 d, bins = equal thirds "
            "of the observed depth range (the published protocol).",
            "",
            "## Model and training",
            f"- Backbone `{meta['backbone']}`, input {meta['input_size'][0]}×{meta['input_size'][1]} (internal camera "
            f"fx = {meta['internal_K'][0][0]:.4f}), levels {', '.join(meta['levels'])}, strides {meta['strides']}.",
            _keypoints_line(meta),
            f"- Recipe `{training.get('recipe', 'configs/flight.toml')}`: {training['overrides']}. {training['iterations']} "
            f"iterations at batch {meta['train_config'].get('batch_size')}, {training['wall_time']} on the 2 CPU cores of "
            "the development machine.",
            f"- Command: `{training['train_command']}`",
            "",
            *_accuracy_section(fp32),
            *_heldout_section(heldout),
            *_refine_section(fp32, network, heldout, test_name),
            *_passes_section(fp32, wide, training, meta),
            *_mono_section(fp32, mono),
            *_tracking_section(fp32, covariance),
            *_levels_and_int8_section(fp32, int8, training.get("int8_calibration")),
            *_latency_section(lat, list(bench_docs)),
            *_no_target_section(no_target),
            *_floor_section(floor),
            *_curve_section(curve, ab),
            *_goal_section(fp32, int8, heldout, test_name),
            *_reproducibility_section(fp32, heldout),
        ]
    )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m export.ship", description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", help="the trained checkpoint (required unless --recard)")
    ap.add_argument(
        "--data", help="the BOP tree trained on (its testing split is held out; required unless --recard)"
    )
    ap.add_argument(
        "--out", default="models", help="folder for the artifacts and the card (default: %(default)s)"
    )
    ap.add_argument(
        "--name",
        default="cube",
        help="file stem: OUT/NAME.onnx, OUT/NAME_int8.onnx, OUT/NAME.md (default: %(default)s)",
    )
    ap.add_argument("--training-json", help="JSON with synth_command, train_command, overrides, wall_time")
    ap.add_argument(
        "--training-log",
        nargs="+",
        default=[],
        help="the run's log.jsonl files, oldest first: adds the learning curve (table and PNG) to the card",
    )
    ap.add_argument(
        "--calib",
        help="BOP root whose training split calibrates INT8 (default: --data; the training set's root)",
    )
    ap.add_argument(
        "--empty",
        help="target-free BOP set (python -m sim_link.empty) whose validation split fits the no-target "
        "rule and whose testing split checks it (default: rendered into a temporary folder, 1,000 a split)",
    )
    ap.add_argument(
        "--heldout-empty",
        help="a target-free set of kinds the no-target rule is not fitted on (python -m sim_link.empty "
        "--family novel): its false poses per kind in the card",
    )
    ap.add_argument(
        "--select-data",
        nargs="+",
        help="BOP roots whose validation splits, pooled, choose the fovea settings and the INT8 variant "
        "(default: --calib); more sequences than the calibration root's make the choice less noisy",
    )
    ap.add_argument(
        "--select-frames",
        type=int,
        default=200,
        help="validation frames of each --select-data root the fovea settings and the INT8 variant are chosen on "
        "(default: %(default)s)",
    )
    ap.add_argument(
        "--ab", nargs="+", help="A/B results (python -m export.ab's ab.json), one card table each"
    )
    ap.add_argument(
        "--heldout",
        help="a second held-out BOP set (another seed, 1–10 d): both artifacts are evaluated on its testing split "
        "and the card gets their table",
    )
    ap.add_argument(
        "--heldout-command", help="the flightpose synth command that rendered --heldout (printed in the card)"
    )
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default: %(default)s)")
    ap.add_argument(
        "--limit", type=int, help="evaluate N test frames only, a dry run of the shipping (default: all)"
    )
    ap.add_argument(
        "--recard",
        action="store_true",
        help="only rewrite OUT/NAME.md from OUT/NAME_eval.json (with --training-json / --ab)",
    )
    ap.add_argument(
        "--no-target-json",
        nargs=2,
        metavar=("FP32_JSON", "INT8_JSON"),
        help="with --recard: the no-target section from export.calibrate --json reports of the two artifacts",
    )
    ap.add_argument(
        "--reevaluate",
        action="store_true",
        help="measure the shipped artifacts in OUT again (test split of --data, --heldout, benches, floor) "
        "and rewrite OUT/NAME_eval.json and the card; the export and what it fitted stay as they are",
    )
    ap.add_argument(
        "--bench-only",
        action="store_true",
        help="with --reevaluate: measure the benches and the network latency only (on an idle machine), "
        "keeping the stored accuracy",
    )
    args = ap.parse_args(argv)
    if args.bench_only and not args.reevaluate:
        ap.error("--bench-only goes with --reevaluate")
    if args.reevaluate and not args.data:
        ap.error("--reevaluate needs --data (the BOP tree whose testing split the card reports)")
    if not (args.recard or args.reevaluate):
        if not (args.checkpoint and args.data):
            ap.error("--checkpoint and --data are required (unless --recard or --reevaluate)")
        args.select_data = args.select_data or [args.calib or args.data]  # the fovea grid's and INT8's roots
    return args


def read_curve(logs: list[str]) -> tuple[list[dict], list, str]:
    """The learning curve's rows (the pass the artifact serves: the fovea table when it was logged),
    the learning rates and the card's table (wide and fovea); read before minutes of export."""
    evals, lrs = read_log(logs) if logs else ([], [])
    rows = curve_rows(evals)
    if logs and not rows:
        raise ValueError(f"{', '.join(logs)}: no validation events ('eval') to plot")
    if not rows:
        return [], [], ""
    fovea_obj = f"{rows[0]['object']}/fovea"
    table = f"Wide pass (`{rows[0]['object']}`):\n\n{format_rows(rows)}"
    if all(fovea_obj in tables for _, tables in evals):
        rows = curve_rows(evals, fovea_obj)
        table += f"\n\nFovea pass, what the artifact serves (`{fovea_obj}`):\n\n{format_rows(rows)}"
    return rows, lrs, table


def export_artifacts(args, fp32_path: Path, int8_path: Path) -> None:
    subprocess.run(
        [sys.executable, "-m", "export.onnx_export", args.checkpoint, "--out", str(fp32_path)]
        + ["--data", args.calib or args.data, "--int8", "--calib", args.calib or args.data]
        + ["--calib-images", str(INT8_CALIB_IMAGES)],
        check=True,
    )


def fit_no_target(args, paths: tuple[Path, Path]) -> dict:
    """The calibrated no-target decision, fitted per artifact on validation data."""
    from export.calibrate import fit_no_target_rule, format_report, render_empty_set, set_no_target_rule

    with tempfile.TemporaryDirectory() as tmp:
        empty_root = Path(args.empty) if args.empty else render_empty_set(Path(tmp) / "empty", 1000)
        no_target = {}
        for path in paths:
            refines = load_model(path, threads=1, warmup=0).metadata.refine is not None
            rule, rep = fit_no_target_rule(
                path,
                args.calib or args.data,
                "validation",
                empty_root,
                threads=args.threads,
                edges=refines,
                heldout_empty=args.heldout_empty,
            )
            set_no_target_rule(path, rule)
            no_target[path.name] = {
                "rule": rule,
                "report": rep,
                "text": format_report(rep, "validation frames"),
            }
            print(path.name, "no-target rule\n" + no_target[path.name]["text"])
    return no_target


def fit_covariance(args, paths: tuple[Path, Path]) -> dict:
    """The calibrated pose covariance, fitted per artifact on validation poses: before the
    no-target rule, whose sigma features then see the covariance the runtime gives them."""
    from export.covariance import (
        fit_covariance_calibration,
        format_covariance_report,
        set_covariance_calibration,
    )

    covariance = {}
    for path in paths:
        cal, rep = fit_covariance_calibration(path, args.calib or args.data, "validation", args.threads)
        set_covariance_calibration(path, cal)
        text = format_covariance_report(rep)
        covariance[path.name] = {"calibration": cal, "report": rep, "text": text}
        print(path.name, text)
    return covariance


def evaluate_artifacts(args, fp32_path: Path, int8_path: Path) -> tuple[dict, dict | None, dict | None]:
    """Both artifacts on the test split (per level; FP32 also tracked); FP32's wide pass alone and
    mono frames (for a two-pass artifact / always)."""
    results = {}
    for path in (fp32_path, int8_path):
        res = evaluate(
            path,
            args.data,
            "testing",
            per_level=True,
            threads=args.threads,
            progress=True,
            limit=args.limit,
        )
        results[path.name] = res
        print(path.name, "\n" + format_table(res))
    common = dict(threads=args.threads, progress=True, limit=args.limit)
    if args.limit is None:  # --limit breaks the sequences apart
        # serve --track's loop (the track places the fovea pass): its measurements and poses
        loop = evaluate(fp32_path, args.data, "testing", track=True, **common)
        print("closed loop (serve --track)\n" + format_table(loop) + "\n" + format_temporal(loop))
        results[fp32_path.name]["closed_loop"] = {k: v for k, v in loop.items() if k not in PER_FRAME_KEYS}
    if load_model(fp32_path, threads=1, warmup=0).metadata.refine is not None:
        # the network alone (no refinement against the image): what the refinement adds
        net = evaluate(fp32_path, args.data, "testing", refine=False, **common)
        print("network alone (refinement off)\n" + format_table(net))
        results["network"] = net
    mono = evaluate(fp32_path, args.data, "testing", mono=True, **common)
    print("mono frames\n" + format_table(mono))
    fovea_meta = load_model(fp32_path, threads=1, warmup=0).metadata.fovea
    if fovea_meta is None:
        return results, None, mono
    wide = evaluate(fp32_path, args.data, "testing", passes="wide", **common)
    print("wide pass alone\n" + format_table(wide))
    from flightpose.evaluate import fovea_placement_errors

    wide["fovea_placement"] = fovea_placement_errors(wide["frames"], fovea_meta.fill, wide["diameter_mm"])
    print("fovea placement errors of the wide pass:", wide["fovea_placement"])
    return results, wide, mono


def evaluate_heldout(args, fp32_path: Path, int8_path: Path) -> dict | None:
    """Both artifacts on ``--heldout``'s testing split (the tables, not the per-frame lists)."""
    if not args.heldout:
        return None
    from flightpose.bop import BopDataset

    root = Path(args.heldout)
    records = BopDataset(root).split("testing")  # a missing or malformed split raises, naming the file
    doc = {
        "name": root.name,
        "command": args.heldout_command,
        "n_sequences": len({r.scene_id for r in records}),
    }
    for key, path in (("fp32", fp32_path), ("int8", int8_path)):
        res = evaluate(path, root, "testing", threads=args.threads, progress=True, limit=args.limit)
        print(f"{path.name} on {root.name}\n" + format_table(res))
        doc[key] = {k: v for k, v in res.items() if k not in PER_FRAME_KEYS}
    if load_model(fp32_path, threads=1, warmup=0).metadata.refine is not None:
        res = evaluate(
            fp32_path, root, "testing", threads=args.threads, progress=True, limit=args.limit, refine=False
        )
        print(f"{fp32_path.name} on {root.name}, network alone\n" + format_table(res))
        doc["fp32_network"] = {k: v for k, v in res.items() if k not in PER_FRAME_KEYS}
    return doc


def measure_floor(args, fp32_path: Path, int8_path: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        floor_root = render_floor_set(tmp)
        floor = {"set": FLOOR_SET, "tolerance_points": FLOOR_TOLERANCE_POINTS}
        for key, path in (("fp32", fp32_path), ("int8", int8_path)):
            res = evaluate(path, floor_root, "testing", threads=args.threads)
            floor[key], floor["n_frames"] = res["add_0.1d"]["all"], res["n_frames"]
            floor[f"{key}_add_0.5d"] = res["add_0.5d"]["all"]
            floor[f"{key}_errors"] = floor_errors(res)
    return floor


def training_facts(args, fp32_path: Path, fovea_choice: dict | None) -> tuple[dict, dict]:
    training = json.loads(Path(args.training_json).read_text()) if args.training_json else {}
    if fovea_choice is not None:
        training["fovea_iterations"] = fovea_choice
    meta = load_model(fp32_path, threads=1, warmup=0).metadata.model_dump(mode="json")
    training.setdefault("iterations", meta["dataset"].get("iterations"))
    for key in (
        "synth_command",
        "train_command",
        "overrides",
        "wall_time",
        "train_frames",
        "train_sequences",
    ):
        training.setdefault(key, "?")
    return training, meta


#: the eval JSON's bench documents, in the card's order: serve's path, serve --track's loop, the loop on
#: raw frames, the same with the INT8 artifact
BENCH_KEYS = ("bench", "bench_track", "bench_track_raw", "bench_track_raw_int8")


def measure(args, fp32_path: Path, int8_path: Path, two_pass: bool) -> dict:
    """Everything the card measures of two finished artifacts: both on the test split (and on
    ``--heldout``), the benches (serve's path; with a fovea pass also serve --track's loop on JPEG and
    raw frames, FP32 and INT8), the accuracy plot, the CI floor, the network latency; each artifact's
    metadata gets the eval summary. Returns the eval JSON's measured entries."""
    results, wide, mono = evaluate_artifacts(args, fp32_path, int8_path)
    heldout = evaluate_heldout(args, fp32_path, int8_path)
    benches = measure_benches(args, fp32_path, int8_path, two_pass)
    plot_accuracy_vs_depth(results[fp32_path.name], fp32_path.parent / f"{args.name}_accuracy.png")
    floor = measure_floor(args, fp32_path, int8_path)
    lat = network_latency_ms([fp32_path, int8_path], threads=args.threads)
    extra = {"wide_pass": wide} if wide else {}
    slim = {
        name: {k: v for k, v in r.items() if k not in PER_FRAME_KEYS}
        for name, r in (results | extra | {"mono": mono}).items()
    }
    summary = {
        "split": "testing",
        "n_frames": results[fp32_path.name]["n_frames"],
        "add_0.1d": results[fp32_path.name]["add_0.1d"],
        "int8_add_0.1d": results[int8_path.name]["add_0.1d"],
        "mono_add_0.1d": mono["add_0.1d"],
    }
    for path in (fp32_path, int8_path):
        set_eval_summary(path, summary)
    return {"eval": slim, "latency_ms": lat, "floor": floor, "heldout": heldout} | benches


def measure_benches(args, fp32_path: Path, int8_path: Path, two_pass: bool) -> dict:
    """The card's benches, keyed as BENCH_KEYS: serve's path on --data's JPEG frames; with a fovea pass
    also serve --track's loop on them, on their raw pixels, and that with the INT8 artifact."""
    from flightpose.bench import bench, format_bench

    bench_doc = bench(str(fp32_path), threads=args.threads, frames=200, data=args.data, n_images=16)
    print(format_bench(bench_doc))
    # serve --track's loop (the track places the fovea pass); then on raw frames, as a camera link delivers
    # them (decode: the service's zero-copy view); then that with the INT8 artifact, the flight budget's
    # other option (its accuracy: the card's INT8 rows)
    tracked = {}
    if two_pass:
        for key, path, encoding in zip(
            BENCH_KEYS[1:], (fp32_path, fp32_path, int8_path), ("jpeg", "bgr8", "bgr8"), strict=True
        ):
            tracked[key] = bench(
                str(path), threads=args.threads, frames=300, data=args.data, n_images=100, track=True,
                encoding=encoding,
            )  # fmt: skip
            print(format_bench(tracked[key]))
    return {"bench": bench_doc} | {key: tracked.get(key) for key in BENCH_KEYS[1:]}


def write_card(out: Path, name: str, doc: dict) -> Path:
    """OUT/NAME.md from the numbers in OUT/NAME_eval.json (``doc``) and the artifact's metadata."""
    meta = load_model(out / f"{name}.onnx", threads=1, warmup=0).metadata.model_dump(mode="json")
    ev = doc["eval"]
    text = card(
        meta, ev[f"{name}.onnx"], ev[f"{name}_int8.onnx"], doc["latency_ms"], doc["floor"], doc["training"],
        doc.get("curve", ""), ev.get("wide_pass"), [d for d in (doc.get(k) for k in BENCH_KEYS) if d],
        (doc.get("no_target") or {}).get(f"{name}.onnx"),
        ev.get("mono"), doc.get("ab"), (doc.get("covariance") or {}).get(f"{name}.onnx"), doc.get("heldout"),
        ev.get("network"),
    )  # fmt: skip
    path = out / f"{name}.md"
    path.write_text(text)
    return path


def read_ab(paths: list[str]) -> list[dict]:
    """The A/B documents of ``--ab`` (each python -m export.ab's ab.json)."""
    return [json.loads(Path(p).read_text()) for p in paths]


def read_no_target(paths: list[str], name: str) -> dict:
    """The card's no-target entries from ``python -m export.calibrate --json`` reports of the FP32 and
    the INT8 artifact (in that order), e.g. after a refit with ``--edges-only --embed``."""
    from export.calibrate import format_report

    if len(paths) != 2:
        raise ValueError(f"--no-target-json: expected two reports (FP32, INT8), found {len(paths)}")
    out = {}
    for artifact, path in zip((f"{name}.onnx", f"{name}_int8.onnx"), paths, strict=True):
        rep = json.loads(Path(path).read_text())
        if "rule_document" not in rep:
            raise ValueError(f"{path}: rule_document: expected an export.calibrate fit report, found none")
        out[artifact] = {
            "rule": rep["rule_document"],
            "report": rep,
            "text": format_report(rep, "validation frames"),
        }
    return out


def recard(args) -> int:
    """Rewrite the card from OUT/NAME_eval.json, with a new --training-json (its keys replace the
    stored ones) and/or --ab; evaluates nothing but --heldout (both shipped artifacts on it)."""
    out = Path(args.out)
    path = out / f"{args.name}_eval.json"
    doc = json.loads(path.read_text())
    if "training" not in doc:
        raise ValueError(f"{path}: no 'training' entry (written by an older export.ship): run a full ship")
    if args.training_json:
        doc["training"].update(json.loads(Path(args.training_json).read_text()))
    if args.ab:
        doc["ab"] = read_ab(args.ab)
    if args.no_target_json:
        doc["no_target"] = read_no_target(args.no_target_json, args.name)
    if args.heldout:
        doc["heldout"] = evaluate_heldout(args, out / f"{args.name}.onnx", out / f"{args.name}_int8.onnx")
    path.write_text(json.dumps(doc, indent=1, sort_keys=True, default=str))
    print(f"wrote {write_card(out, args.name, doc)} from {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.recard:
        return recard(args)
    if args.reevaluate:
        return reevaluate(args)
    rows, lrs, curve = read_curve(args.training_log)  # a bad log fails here, not after the export
    ab = read_ab(args.ab) if args.ab else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fp32_path, int8_path = out / f"{args.name}.onnx", out / f"{args.name}_int8.onnx"
    export_artifacts(args, fp32_path, int8_path)
    # how many fovea passes a frame gets: measured on validation frames (never the test split)
    fovea_choice = None
    if load_model(fp32_path, threads=1, warmup=0).metadata.fovea is not None:
        fovea_choice = choose_fovea_settings(fp32_path, args.select_data, args.threads, args.select_frames)
        print("fovea passes per frame (validation):", fovea_choice)
        for path in (fp32_path, int8_path):
            set_fovea_settings(path, fovea_choice["chosen"], fovea_choice["fill"], fovea_choice["rotations"])
    int8_choice = choose_int8_calibration(
        args, fp32_path, int8_path
    )  # after the fovea settings: it copies them
    print("INT8 calibration (validation):", int8_choice)
    covariance = fit_covariance(args, (fp32_path, int8_path))  # validation poses only
    no_target = fit_no_target(args, (fp32_path, int8_path))
    # the weights the next training day starts from (flightpose train --init models/cube.pt): the
    # checkpoint without its optimiser state (which would triple the file)
    from export import checkpoint
    from export.onnx_export import portable

    shipped = checkpoint.without_optimizer(checkpoint.load(args.checkpoint))
    for key in ("config", "dataset"):  # the paths it names, without the machine's (as the artifact's)
        if key in shipped:
            shipped[key] = portable(shipped[key])
    checkpoint.save(out / f"{args.name}.pt", shipped)
    doc = measure(args, fp32_path, int8_path, two_pass=fovea_choice is not None)
    training, _ = training_facts(args, fp32_path, fovea_choice)
    training["int8_calibration"] = int8_choice
    doc |= {"no_target": no_target, "ab": ab, "training": training, "curve": curve, "covariance": covariance}
    if rows:
        plot_learning_curve(rows, lrs, out / f"{args.name}_learning.png")
    return write_measured(out, args.name, doc)


def write_measured(out: Path, name: str, doc: dict) -> int:
    """OUT/NAME_eval.json, OUT/NAME_floor.json and the card from ``doc``."""
    (out / f"{name}_eval.json").write_text(json.dumps(doc, indent=1, sort_keys=True, default=str))
    (out / f"{name}_floor.json").write_text(json.dumps(doc["floor"], indent=1, sort_keys=True))
    write_card(out, name, doc)
    from export import readme

    if (out / f"{name}_eval.json").resolve() == readme.EVAL_JSON:  # the shipped card: the README follows
        readme.main([])
    floor, lat = doc["floor"], doc["latency_ms"]
    print(
        f"wrote {out}/{name}.md; floor FP32 {floor['fp32']:.1f} INT8 {floor['int8']:.1f}; latency "
        + ", ".join(f"{n} {v['p50']:.2f} ms" for n, v in lat.items())
    )
    return 0


def reevaluate(args) -> int:
    """Measure the shipped artifacts in OUT again, as a full ship measures them after its export
    (``measure``: the served path on the test split and ``--heldout``, the network alone, mono, tracked,
    benches, floor, latency), keeping what the shipping fitted and recorded (training, learning curve,
    A/B, no-target rule, covariance calibration) from OUT/NAME_eval.json; rewrites it and the card."""
    out = Path(args.out)
    path = out / f"{args.name}_eval.json"
    doc = json.loads(path.read_text())
    if "training" not in doc:
        raise ValueError(f"{path}: no 'training' entry (written by an older export.ship): run a full ship")
    fp32_path, int8_path = out / f"{args.name}.onnx", out / f"{args.name}_int8.onnx"
    two_pass = load_model(fp32_path, threads=1, warmup=0).metadata.fovea is not None
    keep = {k: doc.get(k) for k in ("no_target", "ab", "training", "curve", "covariance")}
    stored = doc.get("heldout") or {}
    if args.heldout and not args.heldout_command and stored.get("name") == Path(args.heldout).name:
        args.heldout_command = stored.get("command")  # the same set: the command that rendered it
    if args.training_json:
        keep["training"].update(json.loads(Path(args.training_json).read_text()))
    if args.ab:
        keep["ab"] = read_ab(args.ab)
    if args.bench_only:  # the accuracy as stored; the benches (and the network latency) measured again
        measured = {k: doc[k] for k in ("eval", "floor", "heldout") if k in doc}
        measured |= measure_benches(args, fp32_path, int8_path, two_pass)
        measured["latency_ms"] = network_latency_ms([fp32_path, int8_path], threads=args.threads)
        return write_measured(out, args.name, measured | keep)
    return write_measured(out, args.name, measure(args, fp32_path, int8_path, two_pass) | keep)


if __name__ == "__main__":
    sys.exit(main())
