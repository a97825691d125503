"""The model card (OUT/NAME.md) as markdown, from the numbers of OUT/NAME_eval.json and the artifact's
metadata: a pure function of those dicts, so that a card regenerates byte-identical from its JSON
(``python -m export.ship --recard``) and a test can hold the committed card to its JSON.

Nothing here measures; ``export.ship`` measures, writes the JSON and calls :func:`render_card`.
"""

from __future__ import annotations

import json
from pathlib import Path

from export.ab import format_ab
from export.card_background import background_section
from export.card_integrity import integrity_section
from export.card_lenses import camera_models_section
from export.card_renderers import _renderers_section
from export.card_sizes import size_limit_section
from export.floor import FLOOR_SET, FLOOR_TOLERANCE_POINTS
from flightpose.core.tables import markdown_table
from flightpose.measure.bench_report import BUDGET_FPS, BUDGET_P99_MS, BUDGET_P99_SESSIONS, budget_verdict

#: the depth bins of every per-bin row, in the card's column order
BINS = ("near", "medium", "far", "all")

#: the eval JSON's bench documents, in the card's order: serve's single-frame path (acquisition), FP32 and
#: INT8 side by side; serve --track's loop, the loop on raw frames, the same with the INT8 artifact; serve's
#: default on the flight scene, FP32 and INT8 side by side; that on one core
BENCH_KEYS = (
    "bench",
    "bench_int8",
    "bench_track",
    "bench_track_raw",
    "bench_track_raw_int8",
    "bench_flight",
    "bench_flight_int8",
    "bench_one_core",
)

#: the refinement's accuracy goal (ADD-0.1d near / medium / far / all) and the authors' released weights
#: on the real SwissCube test split, for the card's "against the goal" table
GOAL_ADD_01D = {"near": 92.0, "medium": 86.0, "far": 75.0, "all": 84.0}
AUTHORS_ADD_01D = {"near": 92.4, "medium": 84.2, "far": 61.3, "all": 78.8}
PAPER_ADD_01D = {"near": 65.2, "medium": 48.7, "far": 31.9, "all": 47.9}


def data_names(data: str | list[str]) -> str:
    """The selection roots as the card names them (one string in cards before 2026-12-15)."""
    data = [data] if isinstance(data, (str, Path)) else list(data)
    names = " + ".join(f"`{d}`" for d in data)
    return names if len(data) == 1 else f"each of {names}"


def _row(result: dict, key: str) -> dict:
    return result.get(key) or {}


def _bins(d: dict) -> list[str]:
    """One cell per depth bin (BINS), "–" where the bin has no figure."""
    return ["–" if d.get(b) is None else f"{d[b]:.1f}" for b in BINS]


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


def _head_section(meta: dict, fp32: dict, training: dict) -> list[str]:
    """The card's title, the data it was trained and evaluated on, the model and its training."""
    return [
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
        *_chain_lines(training),
        "",
    ]


def _chain_lines(training: dict) -> list[str]:
    """The recipe of the whole chain, where the training facts name one: the command above is the last
    stage alone (fine-tuned from the weights before), which cannot reproduce the weights from a clone."""
    chain = training.get("chain_recipe")
    if not chain:
        return []
    return [
        f"- The whole chain, from the ImageNet weights to these (each stage's config, overrides, data, iterations "
        f"and seed, and where each value was recovered from): `{chain}`; `flightpose train --recipe {chain}` runs it "
        "(`--dry-run` prints each stage's command line)."
    ]


def _accuracy_section(fp32: dict) -> list[str]:
    keys = [k for k in fp32 if k.startswith("add_") or k.startswith("rep_")]
    path = "the served path: network → refinement" if fp32.get("refined") else "the network"
    rows = [
        *[[k, *_bins(fp32[k])] for k in keys],
        ["adi_0.1d (true ADI)", *_bins(_row(fp32, "adi_0.1d"))],
        ["detected (%)", *_bins(_row(fp32, "detected"))],
        *_error_rows(fp32),
    ]
    return [
        f"## Accuracy, FP32, held-out test split ({path}; ADD in % of frames below k·d; REP in % below k px)",
        markdown_table(("metric", *BINS), rows),
        "",
    ]


def _error_rows(res: dict, lead: tuple[str, ...] = ()) -> list[list[str]]:
    """The median range and rotation errors per bin (results that have them); ``lead``: the row's first cells."""
    rows = []
    if res.get("range_error_pct"):
        rows += [
            [*lead, "range bias (median, % of range)", *_bins(res["range_error_pct"]["median"])],
            [*lead, "range error (median abs., %)", *_bins(res["range_error_pct"]["median_abs"])],
        ]
    if res.get("rotation_error_deg_median"):
        rows.append([*lead, "rotation error (median, °)", *_bins(res["rotation_error_deg_median"])])
    return rows


def _heldout_section(heldout: dict | None) -> list[str]:
    """Both artifacts on a second held-out test set: another seed and more sequences, so that no card
    figure rests on the 10 sequences of one split alone."""
    if not heldout:
        return []
    fp32, int8 = heldout["fp32"], heldout["int8"]
    command = f" (`{heldout['command']}`)" if heldout.get("command") else ""
    rows = [
        *[
            [name, k, *_bins(res[k])]
            for name, res in (("FP32", fp32), ("INT8", int8))
            for k in ("add_0.1d", "add_0.5d")
        ],
        ["FP32", "detected (%)", *_bins(_row(fp32, "detected"))],
        *_error_rows(fp32, ("FP32",)),
    ]
    return [
        f"## Accuracy on a second held-out test set: `{heldout['name']}`{command}",
        f"{fp32['n_frames']} frames in {heldout['n_sequences']} sequences, depths 1–10 d, rendered with another "
        "seed than the training and test sets (never trained on, never used to choose anything).",
        "",
        markdown_table(("artifact", "metric", *BINS), rows),
        "",
    ]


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
    rows = [
        [
            name,
            label,
            *_bins(res["add_0.1d"]),
            _num(res["add_0.05d"], "all", ".1f"),
            _num(res["add_0.5d"], "all", ".1f"),
        ]
        for name, served, net in sets
        for label, res in (("network alone", net), ("served: refined", served))
    ]
    header = ("set", "pipeline", "ADD-0.1d near", "medium", "far", "all", "ADD-0.05d all", "ADD-0.5d all")
    return [
        "## What the refinement adds (FP32; the network alone: `flightpose eval --refine off`)",
        "The served path aligns the target's mesh to the full-resolution frame after the network "
        "(`flightpose/refine/refiner.py`); where its score says it did not converge, the network's pose is answered.",
        "",
        markdown_table(header, rows),
        "",
        *[f"- {name}: {_paths_line(served)}" for name, served, _ in sets if _paths_line(served)],
        "",
    ]


def _goal_verdict(res: dict) -> str:
    """ "met", or the bins whose ADD-0.1d falls short of GOAL_ADD_01D."""
    add = res["add_0.1d"]
    missed = [b for b in GOAL_ADD_01D if add.get(b) is None or add[b] < GOAL_ADD_01D[b]]
    return "met" if not missed else "missed in " + ", ".join(missed)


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
    sets = [(f"`{test_name}` FP32", fp32)] + (
        [(f"`{heldout['name']}` FP32", heldout["fp32"])] if heldout else []
    )
    # serve --track's loop (acquisition, then tracking), the default on a camera stream: its published poses
    loops = [(test_name, fp32.get("closed_loop"))] + (
        [(heldout["name"], heldout.get("fp32_loop"))] if heldout else []
    )
    for name, res in loops:
        if res:
            rows.append((f"serve --track FP32, `{name}`", res["add_0.1d"]))
            sets.append((f"`{name}` serve --track", res))
    return [
        "## Against the accuracy goal (ADD-0.1d %)",
        markdown_table(("", *BINS), [[label, *_bins(res)] for label, res in rows]),
        "",
        "Goal " + "; ".join(f"{label}: {_goal_verdict(res)}" for label, res in sets) + ".",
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
        "(the images, their ground truth and cameras, in order: `flightpose.measure.evaluate.data_fingerprint`).",
    ]
    if heldout and heldout["fp32"].get("data_sha256"):
        lines.append(f"- `{heldout['name']}` testing split: sha256 `{heldout['fp32']['data_sha256']}`.")
    return [*lines, ""]


def _passes_section(fp32: dict, wide: dict | None, training: dict, meta: dict) -> list[str]:
    """The same network, one pass (wide) against both (wide → fovea), and where the fovea goes."""
    if wide is None:
        return []
    then = " → refine" if fp32.get("refined") else ""  # both rows refined where the artifact refines
    rows = [
        row
        for key in ("add_0.1d", "add_0.2d", "add_0.5d", "rep_5px", "detected")
        for row in (
            [f"wide{then if wide.get('refined') else ''}", key, *_bins(_row(wide, key))],
            [f"wide → fovea{then}", key, *_bins(_row(fp32, key))],
        )
    ]
    return [
        "## Wide pass alone vs both passes (FP32)",
        markdown_table(("pipeline", "metric", *BINS), rows),
        *_fovea_choice_lines(training.get("fovea_iterations"), meta),
        *_fovea_placement_lines(wide.get("fovea_placement") or {}, meta),
        "",
    ]


def _fovea_choice_lines(fc: dict | None, meta: dict) -> list[str]:
    """How the fovea settings were chosen on validation frames: the grid fill × passes × views of the
    final pass, or (cards written before the views) the passes tried."""
    if not fc:
        return []
    where = f"{fc.get('frames', 200)} validation frames" + (
        f" of {data_names(fc['data'])}" if fc.get("data") else ""
    )
    if "rotations" not in fc:  # cards written before the views
        tried = "; ".join(
            f"{v.get('passes', k)} pass(es) at fill {v.get('fill', '?')}: {v['add_0.1d']:.1f} / {v['add_0.5d']:.1f}"
            for k, v in fc["scores"].items()
        )
        return [
            "",
            f"Fovea: {fc['chosen']} pass(es) per frame at fill {fc.get('fill', meta.get('fovea', {}).get('fill'))} "
            f"(chosen on {where}; ADD-0.1d / ADD-0.5d all: {tried}; the fewest passes within "
            "a point of the best setting, then its best fill).",
        ]
    grid = [
        [f"{v['fill']:g}", v["passes"], v["rotations"], f"{v['add_0.1d']:.1f}", f"{v['add_0.5d']:.1f}"]
        for v in fc["scores"].values()
    ]
    return [
        "",
        f"Fovea settings, chosen on {where} (ADD-0.1d / ADD-0.5d, all): every view of the final pass is "
        "its image turned by a quarter turn, all views' cells fused in one PnP.",
        "",
        markdown_table(("fill", "passes", "views of the final pass", "ADD-0.1d", "ADD-0.5d"), grid),
        "",
        f"Chosen: **fill {fc['fill']:g}, {fc['chosen']} pass(es), the final one in {fc['rotations']} view(s)** — "
        "the fewest session runs per frame within a point of the best ADD-0.1d + ADD-0.5d. Each view is "
        "one more session: the latency tables below are at this setting.",
    ]


def _fovea_placement_lines(fp: dict, meta: dict) -> list[str]:
    """Where the wide pass puts the fovea against the truth, beside the training views' jitter."""
    if not fp.get("n"):
        return []
    tc = meta["train_config"]
    return [
        "",
        f"Where the wide pass puts the fovea ({fp['n']} frames with a wide pose): centre off by "
        f"{fp['centre_rms']:.3f} of the fovea width RMS per axis (p95 {fp['centre_p95']:.3f}), zoom "
        f"off by a log-factor of std {fp['zoom_log_std']:.3f} (mean {fp['zoom_log_mean']:+.3f}, p95 "
        f"|·| {fp['zoom_log_p95_abs']:.3f}); the training views were jittered by "
        f"{tc.get('fovea_centre_jitter')} and {tc.get('fovea_zoom_jitter')}.",
    ]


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


def _tracking_row(label, table: dict, jitter_of: dict, nees="–", gated="–") -> list:
    return [
        label,
        *_bins(_row(table, "add_0.1d")),
        _num(_row(table, "add_0.5d"), "all", ".1f"),
        _num(jitter_of, "jitter_deg", ".2f"),
        _num(jitter_of, "jitter_mm", ".1f"),
        nees,
        gated,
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
    band = ", ".join(f"{v:.2f}" for v in tr.get("nees_band") or [])
    placed = loop.get("track_placed_frames")
    served = "serve (wide → fovea" + (" → refine)" if fp32.get("refined") else ")")
    rows = [
        *([_tracking_row(served, fp32, {})] if loop else []),
        _tracking_row("serve --track: measurements" if loop else "raw", raw, raw),
        _tracking_row(
            "serve --track: tracked" if loop else "tracked",
            tr,
            tr,
            f"{_num(tr, 'nees_mean', '.1f')} (95 % band {band})",
            tr.get("gated_out"),
        ),
    ]
    header = ("poses", "ADD-0.1d near", "medium", "far", "all", "ADD-0.5d all", "jitter °", "jitter mm")
    return [
        f"## Raw vs tracked poses (flightpose.track.filter over each test sequence at {tr.get('rate_hz', 5):g} Hz)",
        markdown_table((*header, "NEES mean", "gated out"), rows),
        "",
        *(
            [
                f"Started from the track's prediction (no wide pass) in {placed} of {tr.get('n_frames')} frames.",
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
    rows = [
        row
        for key in ("add_0.1d", "add_0.5d", "detected")
        for row in (["colour", key, *_bins(_row(fp32, key))], ["mono", key, *_bins(_row(mono, key))])
    ]
    return [
        "## Colour vs mono (the same test frames, FP32; mono: read as one grey channel, `eval --mono`)",
        markdown_table(("frames", "metric", *BINS), rows),
        "",
    ]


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
    levels = [[name, *_bins(res["add_0.1d"])] for name, res in (fp32.get("per_level") or {}).items()]
    artifacts = [
        ["FP32 cube.onnx", *_bins(fp32["add_0.1d"])],
        ["INT8 cube_int8.onnx", *_bins(int8["add_0.1d"])],
    ]
    return [
        "## Each level alone vs the fusion (ADD-0.1d; the whole pipeline with fusion restricted to the level)",
        markdown_table(("fused from", *BINS), levels),
        "",
        "## FP32 vs INT8 (static QDQ, calibrated on training images)",
        markdown_table(("ADD-0.1d", *BINS), artifacts),
        "",
        *_int8_choice_line(int8_choice),
    ]


def _latency_section(lat: dict, bench_docs: list[dict]) -> list[str]:
    first = next(iter(lat.values()))
    rows = [[n, f"{v['p50']:.2f}", f"{v['p90']:.2f}", f"{v['min']:.2f}"] for n, v in lat.items()]
    lines = [
        f"## Network latency, onnxruntime, {first['threads']} threads, {first['runs']} interleaved runs",
        markdown_table(("model", "p50 ms", "p90 ms", "min ms"), rows),
        "",
        *_machine_line(bench_docs),
    ]
    for doc in bench_docs:  # serve's path, then serve --track's loop (bench --track), then raw frames
        lines += _bench_lines(doc)
    return lines + _side_by_side_lines(bench_docs)


def _machine_line(bench_docs: list[dict]) -> list[str]:
    """The machine the benches ran on (the first bench document's ``system``): every latency below is a
    ratio to the session measured in the same run on it."""
    system = next((d.get("system") for d in bench_docs if d.get("system")), None)
    if not system:
        return []
    v = system.get("versions") or {}
    libs = ", ".join(f"{k} {v[k]}" for k in ("onnxruntime", "opencv", "numpy", "python") if k in v)
    return [
        f"The benches below ran on one machine: {system.get('cpu', '?')} ({system.get('machine', '?')}), "
        f"{system.get('cores_usable', '?')} of {system.get('cpu_count', '?')} cores usable; {libs}. Each figure's "
        "budget ratio is to the network session measured in the same run.",
        "",
    ]


def _side_by_side_lines(bench_docs: list[dict]) -> list[str]:
    """FP32 against INT8 end to end: each pair of bench documents one ``bench --vs`` run measured (the
    frames interleaved, or a paced stream played by each in turn; the FP32 document just before its INT8
    one), the INT8 speed-up (FP32 time ÷ INT8 time) and both artifacts' ADD-0.1d."""

    def add(doc: dict) -> str:
        pct = (doc["results"][0].get("accuracy") or {}).get("add_0.1d_pct")
        return "–" if pct is None else f"{pct:.1f}"

    rows = []
    for before, doc in zip(bench_docs, bench_docs[1:], strict=False):
        q = (doc.get("side_by_side") or {}).get("vs_over_model")
        r = doc["results"][0]
        partner = (before.get("side_by_side") or {}).get("with")
        if not q or partner != Path(str(r["model"]["path"])).name:
            continue
        path = "single frames (acquisition)" if not r.get("loop") else "serve's default, the flight scene"
        times = [f"{1 / q[k]:.2f}×" for k in ("total_mean", "total_p50", "total_p99", "session_p50")]
        rows.append([path, *times, f"{add(before)} / {add(doc)}"])
    if not rows:
        return []
    header = ("path", "mean", "p50", "p99", "session p50", "ADD-0.1d % FP32 / INT8")
    return [
        "## FP32 vs INT8 end to end (`flightpose bench ... --vs cube_int8.onnx`: one run, FP32 time ÷ INT8 time)",
        markdown_table(header, rows),
        "",
    ]


def _bench_lines(doc: dict) -> list[str]:
    """One bench document: its stages' latency in the pipeline's order, FPS and the flight budget."""
    from flightpose.measure.bench_report import STAGES

    r = doc["results"][0]
    # serve's default (the stream loop, paced at the camera's rate) needs no flag; single frames do
    paced = (r.get("pacing") or {}).get("paced")
    flags = (" --closed-loop" if not paced else "") if r.get("loop") else " --no-track"
    flags += f" --encoding {doc['encoding']}" if doc.get("encoding", "jpeg") != "jpeg" else ""
    model = Path(str(r.get("model", {}).get("path", "?"))).name
    order = {name: i for i, name in enumerate(STAGES)}  # the pipeline's order (the JSON sorts keys)
    rows = [
        [name, f"{v['p50']:.2f}", f"{v['p90']:.2f}", f"{v['p99']:.2f}", v.get("n", "")]
        for name, v in sorted(r["latency_ms"].items(), key=lambda kv: order.get(kv[0], len(order)))
        if v["p50"] is not None
    ]
    pose_from = ", ".join(f"{k} {v}" for k, v in sorted(r.get("pose_from", {}).items()))
    pinned = doc.get("pinned_cpus")
    pin = f"taskset -c {','.join(map(str, pinned))} " if pinned else ""
    cores = (
        f", one core (CPU {', '.join(map(str, pinned))}, the detector process on it too)" if pinned else ""
    )
    side = (doc.get("side_by_side") or {}).get("with")
    cores += f"; one run with {side}: `--vs`" if side else ""
    return [
        f"## End-to-end latency per stage (`{pin}flightpose bench --model {model}{flags}`, "
        f"{doc['timed_frames']} frames of {doc['frames_source']}, "
        f"{doc['system']['threads']['onnxruntime_intra_op']} threads{cores})",
        markdown_table(("stage", "p50 ms", "p90 ms", "p99 ms", "frames"), rows),
        "",
        f"FPS {r['fps']:.1f}; pose from: {pose_from}",
        *_budget_line(r),
        *_lockstep_line(doc.get("lockstep_paths")),
        "",
    ]


def _lockstep_line(agree: dict | None) -> list[str]:
    """A paced bench against the same frames in lock-step (``export.ship.path_agreement``)."""
    if not agree:
        return []
    ok, add = agree["ok"], agree["add_0.1d_pct"]
    return [
        f"Against the same frames in lock-step (simulated time, no wall-clock budget: the paths `eval --track` "
        f"takes): {agree['same']} of {agree['frames']} frames answered alike (status and pose source); `ok` "
        f"{ok['paced']} paced, {ok['lockstep']} lock-step; ADD-0.1d {add['paced']:.1f} / {add['lockstep']:.1f} %."
    ]


def _budget_line(r: dict) -> list[str]:
    """One bench result against the flight budget (``flightpose.measure.bench_report.budget_verdict``)."""
    v = budget_verdict(r)
    if v is None:
        return []
    session = f"{v['session_p50_ms']:.2f} ms"
    if v["session_source"] != "the frames' session stage":
        session += f" ({v['session_source']})"
    return [
        f"Flight budget (≥ {BUDGET_FPS:g} FPS and p99 ≤ {BUDGET_P99_MS:g} ms, or p99 ≤ {BUDGET_P99_SESSIONS:g}× "
        f"the session's p50): {v['fps']:.1f} FPS, p99 {v['p99_ms']:.1f} ms = {v['ratio']:.1f}× the session's p50 "
        f"{session}"
        + (f", {v['superseded_frames']} frames superseded (no answer)" if v.get("superseded_frames") else "")
        + " — "
        + ("**met**" if v["met"] else "**not met**")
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
        lines += ["## A/B (`python -m export.ab`: one recipe, one budget, one seed)"]
        for doc in ab if isinstance(ab, list) else [ab]:  # one table per A/B (cards before 2026-12-15: one)
            lines += [format_ab(doc), ""]
    return lines


def render_card(doc: dict, meta: dict, name: str = "cube") -> str:
    """The card of OUT/NAME.onnx from OUT/NAME_eval.json (``doc``) and the artifact's metadata
    (``meta``, ``ArtifactMetadata.model_dump(mode="json")``): the artifact's eval entries, its
    no-target rule and covariance calibration, the benches in BENCH_KEYS order."""
    ev = doc["eval"]
    fp32, int8, heldout = ev[f"{name}.onnx"], ev[f"{name}_int8.onnx"], doc.get("heldout")
    training = doc["training"]
    test_name = Path(str(fp32.get("dataset", "?"))).name
    bench_docs = [d for d in (doc.get(k) for k in BENCH_KEYS) if d]
    return "\n".join(
        [
            *_head_section(meta, fp32, training),
            *_accuracy_section(fp32),
            *_heldout_section(heldout),
            *background_section(fp32, heldout, test_name),
            *_refine_section(fp32, ev.get("network"), heldout, test_name),
            *_renderers_section(doc.get("renderers")),
            *camera_models_section(doc.get("camera_models")),
            *size_limit_section(doc.get("size_limit")),
            *_passes_section(fp32, ev.get("wide_pass"), training, meta),
            *_mono_section(fp32, ev.get("mono")),
            *_tracking_section(fp32, (doc.get("covariance") or {}).get(f"{name}.onnx")),
            *integrity_section(doc.get("integrity")),
            *_levels_and_int8_section(fp32, int8, training.get("int8_calibration")),
            *_latency_section(doc["latency_ms"], bench_docs),
            *_no_target_section((doc.get("no_target") or {}).get(f"{name}.onnx")),
            *_floor_section(doc["floor"]),
            *_curve_section(doc.get("curve", ""), doc.get("ab")),
            *_goal_section(fp32, int8, heldout, test_name),
            *_reproducibility_section(fp32, heldout),
        ]
    )
