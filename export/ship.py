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

from export import integrity_section, lens_twins, size_limit, validation
from export.card import BENCH_KEYS, render_card
from export.curve import curve_rows, format_rows, plot_learning_curve, read_log
from export.floor import measure_floor
from flightpose.estimate.fovea import ROTATION_VIEWS
from flightpose.estimate.model import load_model
from flightpose.measure.eval_report import format_table, format_temporal, plot_accuracy_vs_depth
from flightpose.measure.evaluate import evaluate

#: Training images the INT8 artifact is calibrated on (both calibration methods see the same ones).
INT8_CALIB_IMAGES = 128
#: The sections of NAME_eval.json ``--reevaluate`` keeps: what the shipping fitted or recorded, and what
#: other commands measure into it (``renderers``: ``python -m export.validation``).
KEPT_SECTIONS = (
    "no_target",
    "ab",
    "training",
    "curve",
    "covariance",
    validation.SECTION,
    lens_twins.SECTION,
    integrity_section.SECTION,
    size_limit.SECTION,
)
#: evaluate()'s per-frame lists: the card's JSON keeps the tables, not these.
PER_FRAME_KEYS = ("frames", "level_frames", "tracked_frames")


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
#: (fovea.ROTATION_VIEWS): the fill of the view (the network was trained around the config's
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
    from flightpose.estimate.fovea import FoveaConfig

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


def _add_mode_args(ap: argparse.ArgumentParser) -> None:
    """The options of the run itself: threads, a dry run's frame limit, and the modes that rewrite the
    card or measure the shipped artifacts again without a new export."""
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


def _add_input_args(ap: argparse.ArgumentParser) -> None:
    """What is shipped and where: the checkpoint, its data, the output names, the training's record."""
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
        help="the run's log.jsonl files, oldest first: adds the learning curve (table and PNG) to the card "
        "(with --recard: rewrites it)",
    )
    ap.add_argument(
        "--training-log-start",
        type=int,
        default=0,
        help="the iteration of the whole chain of runs at the log's iteration 0, where the log begins part way "
        "through it (models/candidates/cube_chain_log.jsonl: 44000); the curve counts the chain's iterations "
        "(default: %(default)s)",
    )
    ap.add_argument(
        "--calib",
        help="BOP root whose training split calibrates INT8 (default: --data; the training set's root)",
    )


def _add_set_args(ap: argparse.ArgumentParser) -> None:
    """The further sets the artifacts are fitted, chosen and measured on, and the A/B tables."""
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
    ap.add_argument(
        "--stream",
        help="the stream loop's benches play this set's testing split in time order: a camera at the flight "
        "rate, e.g. `flightpose synth --out data/stream60 --test-scenes 3 --frames 300 --frame-rate 60 "
        "--seed 61` (default: --data, a 5 Hz set played at full rate: a time-lapse)",
    )


def _check_args(ap: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse the combinations the modes do not take; default --select-data to the calibration root."""
    if args.bench_only and not args.reevaluate:
        ap.error("--bench-only goes with --reevaluate")
    if args.reevaluate and not args.data:
        ap.error("--reevaluate needs --data (the BOP tree whose testing split the card reports)")
    if not (args.recard or args.reevaluate):
        if not (args.checkpoint and args.data):
            ap.error("--checkpoint and --data are required (unless --recard or --reevaluate)")
        args.select_data = args.select_data or [args.calib or args.data]  # the fovea grid's and INT8's roots


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m export.ship", description=__doc__.splitlines()[0])
    _add_input_args(ap)
    _add_set_args(ap)
    _add_mode_args(ap)
    args = ap.parse_args(argv)
    _check_args(ap, args)
    return args


def read_curve(logs: list[str], start: int = 0) -> tuple[list[dict], list, str]:
    """The learning curve's rows (the pass the artifact serves: the fovea table when it was logged),
    the learning rates and the card's table (wide and fovea); read before minutes of export. ``start``:
    the chain's iteration at the log's iteration 0 (``read_log``), said above the table when not 0."""
    evals, lrs = read_log(logs, start=start) if logs else ([], [])
    rows = curve_rows(evals)
    if logs and not rows:
        raise ValueError(f"{', '.join(logs)}: no validation events ('eval') to plot")
    if not rows:
        return [], [], ""
    fovea_obj = f"{rows[0]['object']}/fovea"
    table = f"Wide pass (`{rows[0]['object']}`):\n\n{format_rows(rows)}"
    if start:  # the card's training line counts the whole chain: so does the curve
        table = (
            f"Iterations of the whole chain of training runs; the log begins at its iteration {start:,}."
            f"\n\n{table}"
        )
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
    from export.calibrate import fit_no_target_rule, render_empty_set, set_no_target_rule
    from export.no_target_report import format_report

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
        # serve's stream loop (acquisition, then tracking with the detector beside): its poses, filtered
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
    from flightpose.measure.evaluate import fovea_placement_errors

    wide["fovea_placement"] = fovea_placement_errors(wide["frames"], fovea_meta.fill, wide["diameter_mm"])
    print("fovea placement errors of the wide pass:", wide["fovea_placement"])
    return results, wide, mono


def evaluate_heldout(args, fp32_path: Path, int8_path: Path) -> dict | None:
    """Both artifacts on ``--heldout``'s testing split (the tables, not the per-frame lists)."""
    if not args.heldout:
        return None
    from flightpose.bop.reader import BopDataset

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
        if args.limit is None:  # serve's default on a stream: the acquisition/tracking loop
            res = evaluate(fp32_path, root, "testing", threads=args.threads, progress=True, track=True)
            print(f"{fp32_path.name} on {root.name}, the stream loop\n" + format_table(res))
            doc["fp32_loop"] = {k: v for k, v in res.items() if k not in PER_FRAME_KEYS}
    return doc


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


def measure(args, fp32_path: Path, int8_path: Path, two_pass: bool) -> dict:
    """Everything the card measures of two finished artifacts: both on the test split (and on
    ``--heldout``), the benches (serve's path; with a fovea pass also serve --track's loop on JPEG and
    raw frames, FP32 and INT8), the accuracy plot, the CI floor, the network latency; each artifact's
    metadata gets the eval summary. Returns the eval JSON's measured entries."""
    results, wide, mono = evaluate_artifacts(args, fp32_path, int8_path)
    heldout = evaluate_heldout(args, fp32_path, int8_path)
    benches = measure_benches(args, fp32_path, int8_path, two_pass)
    plot_accuracy_vs_depth(results[fp32_path.name], fp32_path.parent / f"{args.name}_accuracy.png")
    floor = measure_floor(fp32_path, int8_path, args.threads)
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
    """The card's benches, keyed as BENCH_KEYS: serve's path on --data's JPEG frames, FP32 and INT8
    interleaved frame by frame (acquisition); with a fovea pass also serve --track's loop on them, on
    their raw pixels, and that with the INT8 artifact; serve's default on the bundled flight scene, FP32
    then INT8 in one run; and that on one core."""
    from flightpose.measure.bench import bench
    from flightpose.measure.bench_report import format_bench

    pair = bench(
        str(fp32_path), threads=args.threads, frames=200, data=args.data, n_images=16, vs=str(int8_path)
    )
    print(format_bench(pair))
    out = dict(zip(("bench", "bench_int8"), split_vs(pair), strict=True))
    # serve's stream loop on --stream's testing split in time order (a 60 Hz set: three 300-frame
    # streams in a row, one acquisition each), or on --data's first 300 frames; then on raw frames, as a
    # camera link delivers them (decode: the service's zero-copy view); then that with the INT8
    # artifact, the flight budget's other option (its accuracy: the card's INT8 rows)
    stream = getattr(args, "stream", None) or args.data
    n = 900 if getattr(args, "stream", None) else 300
    if two_pass:
        for key, path, encoding in zip(
            ("bench_track", "bench_track_raw", "bench_track_raw_int8"),
            (fp32_path, fp32_path, int8_path),
            ("jpeg", "bgr8", "bgr8"),
            strict=True,
        ):
            out[key] = bench(
                str(path), threads=args.threads, frames=n, data=stream, n_images=n, track=True,
                encoding=encoding,
            )  # fmt: skip
            print(format_bench(out[key]))
        # serve's default on the flight scene the package ships (10 Hz), each artifact playing it in turn;
        # then in lock-step (simulated time: the paths eval --track takes) to say where real time departs
        scene = {"threads": args.threads, "frames": 200, "n_images": 100, "track": None, "per_frame": True}
        flight = bench(str(fp32_path), vs=str(int8_path), **scene)
        print(format_bench(flight))
        lock = bench(str(fp32_path), lockstep=True, **scene)
        out |= dict(zip(("bench_flight", "bench_flight_int8"), split_vs(flight), strict=True))
        out["bench_flight"]["lockstep_paths"] = path_agreement(out["bench_flight"], lock)
        for key in ("bench_flight", "bench_flight_int8"):
            out[key]["results"][0].pop("frames_log", None)
        out["bench_one_core"] = one_core_bench(fp32_path)
        if out["bench_one_core"] is not None:
            print(format_bench(out["bench_one_core"]))
    return {key: out.get(key) for key in BENCH_KEYS}


def path_agreement(paced: dict, lockstep: dict) -> dict:
    """How a paced bench's answers (``per_frame``) compare with the same frames in lock-step (simulated
    time, no wall-clock budget: the paths ``eval --track`` takes), frame by frame by capture stamp: the
    frames both answered, those with the same (status, pose_from), each run's ``ok`` count and ADD-0.1d."""

    def answers(doc: dict) -> dict:
        return {round(f["stamp"], 6): (f["status"], f["pose_from"]) for f in doc["results"][0]["frames_log"]}

    a, b = answers(paced), answers(lockstep)
    both = sorted(set(a) & set(b))
    return {
        "frames": len(both),
        "same": sum(a[k] == b[k] for k in both),
        "ok": {"paced": sum(a[k][0] == "ok" for k in both), "lockstep": sum(b[k][0] == "ok" for k in both)},
        "add_0.1d_pct": {
            "paced": paced["results"][0]["accuracy"]["add_0.1d_pct"],
            "lockstep": lockstep["results"][0]["accuracy"]["add_0.1d_pct"],
        },
    }


def split_vs(doc: dict) -> tuple[dict, dict]:
    """A ``bench --vs`` document as two one-model documents (the run's frames, system and source shared),
    each carrying the pair's ratios (``vs_over_model``: the second model's figures over the first's) and
    the other model's file name, so that the card can say they ran side by side."""
    base = {k: v for k, v in doc.items() if k not in ("results", "ratios")}
    a, b = doc["results"]
    ratios = (doc.get("ratios") or {}).get("vs_over_model")
    names = [Path(str(r["model"]["path"])).name for r in (a, b)]
    return (
        base | {"results": [a], "side_by_side": {"with": names[1], "vs_over_model": ratios}},
        base | {"results": [b], "side_by_side": {"with": names[0], "vs_over_model": ratios}},
    )


def one_core_bench(path: Path) -> dict | None:
    """A flight computer's figure: serve's default path on the bundled 10 Hz flight scene with one
    thread, this process and the detector process it starts pinned to one core (``sched_setaffinity``;
    None where the platform has none). The document records the core (``pinned_cpus``)."""
    import os

    from flightpose.measure.bench import bench

    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = os.sched_getaffinity(0)
    cpu = min(cpus)
    os.sched_setaffinity(0, {cpu})
    try:
        doc = bench(str(path), threads=1, frames=200, n_images=100, track=None)
    finally:
        os.sched_setaffinity(0, cpus)
    return doc | {"pinned_cpus": [cpu]}


def write_card(out: Path, name: str, doc: dict) -> Path:
    """OUT/NAME.md from the numbers in OUT/NAME_eval.json (``doc``) and the artifact's metadata."""
    meta = load_model(out / f"{name}.onnx", threads=1, warmup=0).metadata.model_dump(mode="json")
    path = out / f"{name}.md"
    path.write_text(render_card(doc, meta, name))
    return path


def read_ab(paths: list[str]) -> list[dict]:
    """The A/B documents of ``--ab`` (each python -m export.ab's ab.json)."""
    return [json.loads(Path(p).read_text()) for p in paths]


def read_no_target(paths: list[str], name: str) -> dict:
    """The card's no-target entries from ``python -m export.calibrate --json`` reports of the FP32 and
    the INT8 artifact (in that order), e.g. after a refit with ``--edges-only --embed``."""
    from export.no_target_report import format_report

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
    if args.training_log:  # the learning curve again, from the logs alone
        rows, lrs, doc["curve"] = read_curve(args.training_log, args.training_log_start)
        plot_learning_curve(rows, lrs, out / f"{args.name}_learning.png")
    path.write_text(json.dumps(doc, indent=1, sort_keys=True, default=str))
    print(f"wrote {write_card(out, args.name, doc)} from {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.recard:
        return recard(args)
    if args.reevaluate:
        return reevaluate(args)
    rows, lrs, curve = read_curve(args.training_log, args.training_log_start)  # a bad log fails here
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
    # the card from the JSON as written (sorted keys), so that --recard regenerates it byte for byte
    write_card(out, name, json.loads((out / f"{name}_eval.json").read_text()))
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
    keep = {k: doc[k] for k in KEPT_SECTIONS if k in doc}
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
