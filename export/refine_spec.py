"""The artifact's refinement key: the target's mesh for ``flightpose.refine.refiner``, with what validation
measured of it (the edge-profile bias per apparent size, the covariance scales).

    python -m export.refine_spec --model models/cube.onnx --data data/valwide [data/trackval] [--calibrate]

reads the mesh from the first root's ``models/obj_000001.ply``, measures the image edge's offset from
the true silhouette on the roots' validation frames at their true poses (``fit_edge_bias``), and
writes ``flightpose.refine`` into the artifact. With ``--calibrate`` it then runs the artifact as it
serves (network, its calibrated covariance, refinement) on the same frames and fits the refined poses'
covariance scales (rotation block, translation block) so that their NEES is consistent
(``export.covariance.fit_covariance_scales``), and writes them too. Only validation splits: the test
splits judge it.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from flightpose.bop.reader import BopDataset, read_image
from flightpose.core.undistort import undistort_image
from flightpose.measure.evaluate import evenly_spaced
from flightpose.refine.edge_model import EdgeModel
from flightpose.refine.refiner import Refiner

#: apparent-extent bin edges (pixels of the finest level; ``Refiner.diameter``, the mesh's box diagonal)
#: of the edge-bias table: steps of 7 %
BIAS_BINS_PX = tuple(round(40.0 * 1.07**k, 1) for k in range(45))
#: the profile model's band widths (mm) ``main`` chooses from (0: the bare gradient peak)
BAND_CANDIDATES_MM = (0.0, 3.0, 4.5, 5.5, 7.0)


def edge_model_from_dataset(root: str | Path, obj_id: int = 1) -> EdgeModel:
    mesh = BopDataset(root).load_mesh(obj_id)
    return EdgeModel.from_mesh(mesh.vertices, mesh.faces)


def edge_offsets_at_truth(model: EdgeModel, records, bands_mm: Sequence[float]) -> dict[float, np.ndarray]:
    """Per band of the profile model (mm; 0: the bare peak), per frame: (apparent diameter in pixels of the
    finest level, median outward offset of the found edges at the true pose, pixels of that level), rows
    of frames with at least ``min_points`` samples; each image read once."""
    refiners = {float(b): Refiner(model, band_mm=float(b)) for b in bands_mm}
    rows: dict[float, list] = {b: [] for b in refiners}
    for rec in records:
        image = read_image(rec.image_path, rec.bit_depth)
        if image is None:
            continue
        image = undistort_image(image, rec.K, rec.distortion)  # to the pinhole camera of rec.K
        for b, refiner in refiners.items():
            seen = refiner.offsets_at(image, rec.K, rec.R, rec.t_mm)
            if seen is not None and len(seen[1]) >= refiner.config.min_points:
                rows[b].append((seen[0], float(np.median(seen[1]))))
    return {b: np.asarray(r, np.float64).reshape(-1, 2) for b, r in rows.items()}


def table_spread(offsets: np.ndarray, bins: Sequence[float] | None = None) -> float:
    """The per-frame offsets' spread about their size bin's median (1.4826·MAD, pixels): what a bias
    table cannot remove."""
    bins = BIAS_BINS_PX if bins is None else bins
    which = np.digitize(offsets[:, 0], bins)
    left = np.concatenate(
        [offsets[which == k, 1] - np.median(offsets[which == k, 1]) for k in np.unique(which)]
    )
    return float(1.4826 * np.median(np.abs(left)))


def choose_band(offsets_by_band: dict) -> tuple[float, dict]:
    """The profile model's band (mm) whose per-frame offsets spread least about the table, and each
    candidate's spread (pixels)."""
    spread = {b: table_spread(o) for b, o in offsets_by_band.items() if len(o)}
    return min(spread, key=spread.get), spread


def fit_edge_bias(offsets: np.ndarray, bins: Sequence[float] = BIAS_BINS_PX, min_frames: int = 8) -> list:
    """The table (median size, median offset) per size bin with at least ``min_frames`` frames."""
    table = []
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        m = (offsets[:, 0] >= lo) & (offsets[:, 0] < hi)
        if m.sum() >= min_frames:
            table.append(
                (round(float(np.median(offsets[m, 0])), 2), round(float(np.median(offsets[m, 1])), 4))
            )
    return table


def calibrate_covariance(
    model_path: str | Path, roots: Sequence[str | Path], split: str, limit: int | None, threads: int = 2
) -> tuple[tuple[float, float], dict]:
    """The refined poses' covariance scales: the artifact run as it serves (its refinement key's
    scales must be 1, as ``main`` writes them first) over ``split`` of each root, the scales fitted on
    every pose the refinement answered. Returns ((rotation, translation) scales, the fit's record)."""
    from export.covariance import covariance_rows, fit_covariance_scales
    from flightpose.estimate.model import load_model
    from flightpose.estimate.pipeline import Estimator

    estimator = Estimator(load_model(model_path, threads=threads), refine=True)
    rows = [row for root in roots for row in covariance_rows(estimator, root, split, limit)]
    refined = [r for r in rows if r["status"] == "ok" and r["pose_from"] == "refined"]
    if len(refined) < 10:
        raise ValueError(
            f"{split} of {list(roots)}: expected at least 10 refined poses to fit on, found {len(refined)}"
        )
    scales, chosen, info = fit_covariance_scales(
        np.stack([r["error"] for r in refined]), np.stack([r["covariance"] for r in refined]), "auto"
    )
    fit = {
        "data": [Path(r).as_posix() for r in roots],
        "split": split,
        "frames": len(rows),
        "n": len(refined),
        "model": chosen,
        "nees": {k: info[k] for k in ("before", "after")},
    }
    return (float(scales[0]), float(scales[1])), fit


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m export.refine_spec", description=__doc__.splitlines()[0])
    p.add_argument(
        "--model", required=True, help="the ONNX artifact to write flightpose.refine into (required)"
    )
    p.add_argument(
        "--data", nargs="+", required=True, help="BOP roots whose --split frames measure it (required)"
    )
    p.add_argument("--split", default="validation", help="the roots' split to use (default: %(default)s)")
    p.add_argument(
        "--limit", type=int, default=1000, help="frames per root, spread evenly (default: %(default)s)"
    )
    p.add_argument(
        "--calibrate",
        action="store_true",
        help="also fit the refined poses' covariance scales on the frames (runs the network; ~0.1 s a frame)",
    )
    p.add_argument(
        "--threads", type=int, default=2, help="onnxruntime threads for --calibrate (default: %(default)s)"
    )
    p.add_argument(
        "--band-mm",
        type=float,
        nargs="+",
        default=list(BAND_CANDIDATES_MM),
        help="the edge profile model's band widths to choose from on the frames, mm (0: the bare peak; "
        "default: %(default)s)",
    )
    p.add_argument("--disabled", action="store_true", help="carry the key but do not refine by default")
    p.add_argument("--json", metavar="OUT", help="also write the measured offsets and the table as JSON")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from export.metadata import set_metadata

    model = edge_model_from_dataset(args.data[0])
    by_band: dict[float, list] = {float(b): [] for b in args.band_mm}
    for root in args.data:
        records = BopDataset(root).split(args.split, obj_id=1)
        records = [records[i] for i in evenly_spaced(len(records), args.limit)]
        for b, rows in edge_offsets_at_truth(model, records, args.band_mm).items():
            by_band[b].append(rows)
    by_band = {b: np.concatenate(r) for b, r in by_band.items()}
    band, spread = choose_band(by_band)
    offsets = by_band[band]
    table = fit_edge_bias(offsets)
    roots = [Path(r).as_posix() for r in args.data]
    spec = model.to_spec(
        edge_bias=table,
        edge_band_mm=band,
        enabled=not args.disabled,
        fitted_on={
            "data": roots,
            "split": args.split,
            "frames": int(len(offsets)),
            "band_spread_px": {f"{b:g}": round(v, 4) for b, v in spread.items()},
        },
    )
    set_metadata(args.model, "refine", spec.model_dump(mode="json"))
    print(
        f"{args.model}: flightpose.refine written ({len(spec.vertices_mm)} vertices, {len(spec.faces)} faces)"
    )
    print(
        f"edge profile band: {band:g} mm (per-frame offset spread about the table, px: "
        + ", ".join(f"{b:g} mm {v:.4f}" for b, v in spread.items())
        + ")"
    )
    print(
        "edge bias (apparent diameter px -> outward offset px): "
        + ", ".join(f"{s:g}: {b:+.3f}" for s, b in table)
    )
    if args.calibrate:
        scales, fit = calibrate_covariance(args.model, args.data, args.split, args.limit, args.threads)
        spec = spec.model_copy(update={"covariance_scales": scales, "covariance_fit": fit})
        set_metadata(args.model, "refine", spec.model_dump(mode="json"))
        b, a = fit["nees"]["before"], fit["nees"]["after"]
        print(
            f"covariance scales (rotation, translation): {scales[0]:.4g}, {scales[1]:.4g} ({fit['model']}) "
            f"on {fit['n']} refined poses; 6-DoF NEES median {b['median']:.3g} -> {a['median']:.3g} "
            f"(chi2(6) median 5.35), inside 95 %: {b['inside_95_pct']:.1f} -> {a['inside_95_pct']:.1f} %"
        )
    if args.json:
        out = {"offsets": offsets.tolist(), "edge_bias": table, "edge_band_mm": band}
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
