"""`flightpose eval`: the flight pipeline (ONNX artifact + runtime fusion) over a BOP split.

The command: its options, the tables it prints (`flightpose.measure.eval_report`'s), the accuracy plot, the
`--overlay` pictures and the `--json` file. The run and its scores are `flightpose.measure.evaluate.evaluate`'s.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flightpose.bop.layout import BopFormatError
from flightpose.bop.reader import BopDataset, read_image
from flightpose.core.undistort import undistort_image
from flightpose.measure.eval_report import (
    format_background,
    format_paths,
    format_table,
    format_temporal,
    plot_accuracy_vs_depth,
)
from flightpose.measure.evaluate import evaluate, split_records


def build_parser() -> argparse.ArgumentParser:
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
    _add_pass_arguments(p)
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
        help="run serve --track's loop (flightpose.loop.flight_loop): each sequence in time order through "
        "the pose filter, tracked by refinement (an artifact with a mesh) or the track placing the fovea "
        "pass (without one); a 'tracked' table, "
        "jitter, lag, NEES, gated-out poses (use without --limit: a subset is not a sequence)",
    )
    p.add_argument(
        "--track-rate-hz",
        type=float,
        help="frame rate that turns image ids into stamps when the dataset has none (default: the rate "
        "the set records in .synth/config.json, 5 Hz where it records none)",
    )
    from flightpose.measure import overlay

    overlay.add_arguments(p)
    return p


def _add_pass_arguments(p: argparse.ArgumentParser) -> None:
    """The options of the pipeline's passes (which ones; the fovea's fill, passes, rotations,
    perspective rule and cell fallback), each defaulting to what the artifact says."""
    from flightpose.estimate.fovea import ROTATION_VIEWS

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


def write_overlays(
    result: dict[str, Any], dataset_root, split, obj_id, limit, directory, count
) -> list[Path]:
    """`flightpose eval --overlay`: ``count`` of the evaluated frames (spread over the ranges) pictured
    with their estimated and true boxes (``flightpose.measure.overlay``); the paths written."""
    from flightpose.measure import overlay

    dataset = BopDataset(dataset_root)
    records = split_records(dataset, split, obj_id, limit)
    frames = result["frames"]
    if len(frames) != len(records):
        raise ValueError(f"--overlay: expected {len(records)} per-frame rows, found {len(frames)}")
    diameter = dataset.diameter(obj_id)
    corners = overlay.box_corners(dataset.load_mesh(obj_id).vertices)
    mono = bool(result.get("mono"))
    shots = []
    for i in overlay.pick([rec.depth_mm for rec in records], count):
        rec, row = records[i], frames[i]
        image = read_image(rec.image_path, rec.bit_depth, grey=mono)
        image = undistort_image(image, rec.K, rec.distortion)  # the boxes are the pinhole camera's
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


def _print_result(result: dict[str, Any]) -> None:
    """The tables `flightpose eval` prints: the raw one, the paths, and the tracked one with --track."""
    print(format_table(result))
    print(format_background(result["background"]))
    print(format_paths(result["paths"]))
    if result.get("cell_placed_frames"):
        print(
            f"fovea placed by the wide pass's most confident cell (its levels gave no pose) in "
            f"{result['cell_placed_frames']} of {result['n_frames']} frames"
        )
    if "tracked" in result:
        print(f"\ntracked (pose filter, {result['tracked']['rate_hz']:g} Hz nominal):")
        print(format_table(result["tracked"]))
        print(format_background(result["tracked"]["background"]))
        print(format_temporal(result))


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from flightpose.estimate.artifact import MetadataError
    from flightpose.estimate.fovea import FoveaConfig
    from flightpose.estimate.model import ModelError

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
    _print_result(result)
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
