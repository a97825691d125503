"""Fit a model's no-target decision (flightpose.estimate.detection.NoTargetRule) on its own outputs.

    python -m export.calibrate --model M.onnx --targets DIR [--split validation] [--limit N] \
        --empty DIR [--empty-split validation] [--holdout-split testing] --out rule.json \
        [--json report.json] [--embed]
    python -m export.calibrate --model M.onnx --targets DIR --split testing --empty DIR \
        --empty-split testing --rule rule.json                  # measure a fitted rule, no fit

The model runs through ``flightpose.estimate.pipeline.Estimator(model).estimate(image, K)`` (every pass the
artifact serves, no rule applied) on frames with the target (a BOP split) and without it (a
``sim_link.empty`` set); the rule's features come from the public estimate alone. This module holds
those runs (the rows: ``target_rows``, ``empty_rows``), the entry points and the CLI; the search is
:mod:`export.no_target_fit` (``fit_rule``, ``fit_edge_confirmation``), the report
:mod:`export.no_target_report` (false poses per target-free kind, detection per depth bin).

``fit_no_target_rule`` is what the shipping step calls; ``set_no_target_rule`` writes the rule into
an artifact's metadata (``flightpose.no_target``).

The pose covariance's calibration is ``export.covariance``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from export.no_target_fit import FitConfig, fit_edge_confirmation, fit_rule
from export.no_target_report import format_report, report
from flightpose.bop.layout import BopFormatError
from flightpose.bop.reader import BopDataset, read_image
from flightpose.core.undistort import undistort_image
from flightpose.estimate.detection import NoTargetRule, features

KINDS_FILE = "empty_kinds.json"  # sim_link.empty.KINDS_FILE (export does not import sim_link here)


# ----------------------------------------------------------------------------------------- the data


def _raw_estimator(model):
    """The flight Estimator with no no-target rule of its own: the fit must see fusion's answers."""
    import inspect

    from flightpose.estimate.pipeline import Estimator

    if "no_target_rule" in inspect.signature(Estimator).parameters:
        est = Estimator(model, no_target_rule=None)
    else:
        est = Estimator(model)
    if getattr(est, "no_target_rule", None) is not None:
        est.no_target_rule = None
    return est


def _subset(n: int, limit: int | None) -> np.ndarray:
    if limit is None or limit >= n:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, max(limit, 1))).astype(np.int64))


def _progress(items, enabled: bool, desc: str):
    if not enabled:
        return items
    try:
        from tqdm import tqdm
    except ImportError:
        return items
    return tqdm(items, desc=desc, file=sys.stderr, leave=False)


def _read(rec) -> np.ndarray:
    """A record's image (colour), remapped to the pinhole camera with its K where its lens has
    distortion, as the service does before the pipeline sees it."""
    image = read_image(rec.image_path, rec.bit_depth)
    if image is None:
        raise BopFormatError(rec.image_path, "image", "an image OpenCV can decode", "undecodable data")
    return undistort_image(image, rec.K, rec.distortion)


def load_kinds(root: str | Path) -> dict[str, str]:
    """{scene id: kind} of a sim_link.empty set (``empty_kinds.json``); {} when the file is absent."""
    path = Path(root) / KINDS_FILE
    if not path.is_file():
        return {}
    try:
        scenes = json.loads(path.read_text()).get("scenes")
    except (json.JSONDecodeError, AttributeError):
        scenes = None
    if not isinstance(scenes, dict):
        raise BopFormatError(path, "scenes", "an object of scene id -> kind", "something else")
    return {str(k): str(v) for k, v in scenes.items()}


def target_rows(estimator, root: str | Path, split: str, limit: int | None = None, progress: bool = False):
    """One row per image of a BOP split with targets: {"image", "gt_depth_mm", "status", **features}."""
    ds = BopDataset(root)
    records, seen = [], set()
    for rec in ds.split(split):
        if rec.image_path not in seen:  # one pipeline answer per image
            seen.add(rec.image_path)
            records.append(rec)
    if not records:
        raise BopFormatError(ds.list_file(split), "images", "at least one image with a target", "none")
    records = [records[i] for i in _subset(len(records), limit)]
    rows = []
    for rec in _progress(records, progress, f"targets {split}"):
        est, frame_record = estimator.estimate(_read(rec), rec.K)
        rows.append(
            {
                "image": rec.image_path.as_posix(),
                "gt_depth_mm": rec.depth_mm,
                "status": est.status,
                "edge_score": frame_record.edge_score,
                **features(est),
            }
        )
    return rows, ds.diameter(1)


def _has_images(root: str | Path, split: str) -> bool:
    ds = BopDataset(root)
    return ds.list_file(split).is_file() and bool(ds.image_paths(split))


def empty_rows(estimator, root: str | Path, split: str, limit: int | None = None, progress: bool = False):
    """One row per image of a target-free split: {"image", "kind", "status", **features}."""
    ds = BopDataset(root)
    images = ds.images(split)
    if not images:
        raise BopFormatError(ds.list_file(split), "images", "at least one target-free image", "none")
    for im in images:
        if im.objects:
            raise BopFormatError(
                im.image_path.parent.parent / "scene_gt.json",
                f"image {im.image_id}",
                "no objects (a target-free set)",
                f"{len(im.objects)} objects",
            )
    kinds = load_kinds(root)
    images = [images[i] for i in _subset(len(images), limit)]
    rows = []
    for im in _progress(images, progress, f"empty {split}"):
        est, frame_record = estimator.estimate(_read(im), im.K)
        rows.append(
            {
                "image": im.image_path.as_posix(),
                "kind": kinds.get(im.scene_id, im.scene_id),
                "status": est.status,
                "edge_score": frame_record.edge_score,
                **features(est),
            }
        )
    return rows


# ------------------------------------------------------------------------------------ the entry points


def measure_rule(
    model_path: str | Path,
    rule: NoTargetRule | dict | None,
    target_root: str | Path,
    target_split: str,
    empty_root: str | Path,
    empty_splits: tuple[str, ...] = ("testing",),
    *,
    limit: int | None = None,
    threads: int = 2,
    progress: bool = False,
    heldout_empty: str | Path | None = None,
) -> dict:
    """The report of a given rule (None: fusion alone) on a target split and target-free splits (and
    the testing split of ``heldout_empty``, a set of other kinds)."""
    from flightpose.estimate.model import load_model

    rule = NoTargetRule() if rule is None else NoTargetRule.from_dict(rule)
    est = _raw_estimator(load_model(model_path, threads=threads))
    targets, diameter = target_rows(est, target_root, target_split, limit, progress)
    empties = {s: empty_rows(est, empty_root, s, progress=progress) for s in empty_splits}
    if heldout_empty is not None:
        empties[f"held-out kinds ({Path(heldout_empty).name} testing)"] = empty_rows(
            est, heldout_empty, "testing", progress=progress
        )
    return report(rule, targets, diameter, empties)


def fit_no_target_rule(
    model_path: str | Path,
    target_root: str | Path,
    target_split: str = "validation",
    empty_root: str | Path = "data/empty",
    *,
    empty_split: str = "validation",
    holdout_split: str | None = "testing",
    limit: int | None = None,
    config: FitConfig = FitConfig(),  # noqa: B008 (a frozen dataclass: safe to share)
    threads: int = 2,
    progress: bool = False,
    edges: bool = False,
    heldout_empty: str | Path | None = None,
    base_rule: NoTargetRule | None = None,
) -> tuple[dict, dict]:
    """Fit the no-target rule of an artifact: (rule_dict for ArtifactMetadata.no_target, report).

    Runs the artifact on ``target_split`` of ``target_root`` (``limit`` images, spread evenly) and on
    ``empty_split`` of the target-free set ``empty_root`` (sim_link.empty), fits (``fit_rule``), and
    reports the fit split and, where the set has it, the held-out ``holdout_split`` of target-free
    frames. The rule's ``fit`` field records the data and the rates it was fitted with. ``edges``: the
    rule also judges poses by the refinement's edge score (``fit_edge_confirmation``, on the target
    frames). ``heldout_empty``: a target-free set of other kinds (``sim_link.empty --family novel``),
    never fitted on: its testing split is reported beside the others. ``base_rule``: keep its
    thresholds (an artifact's shipped rule) and fit the edge evidence alone (with ``edges``).
    """
    from flightpose.estimate.model import load_model

    est = _raw_estimator(load_model(model_path, threads=threads))
    targets, diameter = target_rows(est, target_root, target_split, limit, progress)
    empties = {empty_split: empty_rows(est, empty_root, empty_split, progress=progress)}
    rule, fit = _thresholds(targets, empties[empty_split], config, base_rule)
    edge_fit = None
    if edges:
        rule, edge_fit = fit_edge_confirmation(rule, targets)
    if holdout_split and holdout_split != empty_split and _has_images(empty_root, holdout_split):
        empties[holdout_split] = empty_rows(est, empty_root, holdout_split, progress=progress)
    if heldout_empty is not None:
        empties[f"held-out kinds ({Path(heldout_empty).name} testing)"] = empty_rows(
            est, heldout_empty, "testing", progress=progress
        )
    rep = report(rule, targets, diameter, empties)
    rep["fit"] = {k: v for k, v in fit.items()}
    if edge_fit is not None:
        rep["edge_fit"] = edge_fit
    rep["config"] = asdict(config)
    fitted_on = {
        "targets": {"root": Path(target_root).name, "split": target_split, "frames": len(targets)},
        "empty": {"root": Path(empty_root).name, "split": empty_split, "frames": len(empties[empty_split])},
    }
    rule = rule.model_copy(update={"fit": _provenance(rep, config, base_rule, edge_fit, fitted_on)})
    rep["rule_document"] = rule.to_dict()
    return rule.to_dict(), rep


def _thresholds(
    targets: list[dict], empties: list[dict], config: FitConfig, base_rule: NoTargetRule | None
) -> tuple[NoTargetRule, dict]:
    """The rule's thresholds and how they were set: fitted on the target and target-free rows
    (``fit_rule``), or kept from ``base_rule`` (its edge evidence dropped, to be fitted anew)."""
    if base_rule is None:
        return fit_rule(targets, empties, config)
    rule = base_rule.model_copy(
        update={"min_edge_score": None, "unconfirmed_min_score": None, "edge_floor": None}
    )
    return rule, {"kept_thresholds": rule.thresholds, "thresholds_fit": base_rule.fit}


def _provenance(
    rep: dict, config: FitConfig, base_rule: NoTargetRule | None, edge_fit: dict | None, fitted_on: dict
) -> dict:
    """The rule's ``fit`` field: the data it was fitted on (``fitted_on``: its targets and empty entries)
    and the rates the report measured with it."""
    return {
        **({"thresholds_fit": base_rule.fit} if base_rule is not None else {}),
        "max_false_rate": config.max_false_rate,
        **fitted_on,
        "false_pct": {s: t["all"]["after_pct"] for s, t in rep["empty"].items()},
        **({"edges": edge_fit} if edge_fit is not None else {}),
        "detected_pct": {
            "before": rep["targets"]["all"]["before_pct"],
            "after": rep["targets"]["all"]["after_pct"],
        },
    }


def render_empty_set(
    root: str | Path, frames: int = 3000, size: int = 1024, seed: int = 0, workers: int = 2
) -> Path:
    """Render (or complete) a target-free set with ``frames`` per split (validation, testing) under
    ``root``. 3,000 fit frames without a false pose bound the rate at 0.1 % (95 %, rule of three)."""
    from sim_link.empty import generate_empty

    generate_empty(root, frames=frames, size=size, seed=seed, workers=workers, progress=False)
    return Path(root)


def set_no_target_rule(model_path: str | Path, rule: NoTargetRule | dict) -> None:
    """Write (or replace) ``flightpose.no_target`` in an ONNX artifact's metadata_props."""
    _set_metadata(model_path, "no_target", NoTargetRule.from_dict(rule).to_dict())


def _set_metadata(model_path: str | Path, field: str, doc: dict) -> None:
    """``export.metadata.set_metadata`` (the one writer of an artifact's metadata)."""
    from export.metadata import set_metadata

    set_metadata(model_path, field, doc)


def _shipped_rule(model_path) -> NoTargetRule:
    """The rule an artifact carries (``--edges-only``); an artifact without one is an error."""
    from flightpose.estimate.model import load_model

    rule = NoTargetRule.from_metadata(load_model(model_path, threads=1, warmup=0).metadata)
    if rule is None:
        raise SystemExit(f"python -m export.calibrate: {model_path} carries no no-target rule to keep")
    return rule


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m export.calibrate", description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, help="the ONNX artifact, e.g. models/cube.onnx (required)")
    p.add_argument("--targets", required=True, help="BOP root with target frames (required)")
    p.add_argument("--split", default="validation", help="its split to use (default: %(default)s)")
    p.add_argument(
        "--limit", type=int, help="use N target images, spread evenly over the split (default: all)"
    )
    p.add_argument("--empty", required=True, help="target-free set, from python -m sim_link.empty (required)")
    p.add_argument(
        "--empty-split", default="validation", help="target-free split to fit on (default: %(default)s)"
    )
    p.add_argument(
        "--holdout-split",
        default="testing",
        help="target-free split to report held out, '' for none (default: %(default)s)",
    )
    p.add_argument(
        "--max-false-rate",
        type=float,
        default=0.0,
        help="false poses allowed on the fit frames (default: %(default)s)",
    )
    p.add_argument(
        "--single", action="store_true", help="one threshold on one feature only (no pairs, no lines)"
    )
    p.add_argument(
        "--rule", help="measure this rule JSON instead of fitting one (on --split / --empty-split)"
    )
    p.add_argument(
        "--edges",
        action="store_true",
        help="also judge poses by the refinement's edge score: a pose the target's edges do not confirm "
        "needs a higher network score, the bar set on the target frames to keep 99.5 %% of the good "
        "detections (an artifact that refines)",
    )
    p.add_argument(
        "--edges-only",
        action="store_true",
        help="keep --model's shipped thresholds and fit the edge evidence alone (implies --edges)",
    )
    p.add_argument(
        "--heldout-empty",
        metavar="DIR",
        help="a target-free set of kinds never fitted on (python -m sim_link.empty --family novel): "
        "its testing split's false poses are reported per kind",
    )
    p.add_argument("--out", help="write the fitted rule JSON here")
    p.add_argument("--json", help="write the report JSON here")
    p.add_argument("--embed", action="store_true", help="also write the rule into --model's metadata")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    progress = not args.no_progress
    label = f"target frames, {Path(args.targets).name} {args.split}"
    if args.rule:
        rule = NoTargetRule.from_dict(json.loads(Path(args.rule).read_text()), source=args.rule)
        splits = tuple(s for s in dict.fromkeys([args.empty_split, args.holdout_split]) if s)
        splits = tuple(s for s in splits if _has_images(args.empty, s))
        rep = measure_rule(
            args.model,
            rule,
            args.targets,
            args.split,
            args.empty,
            splits,
            limit=args.limit,
            threads=args.threads,
            progress=progress,
            heldout_empty=args.heldout_empty,
        )
        rule_doc = rule.to_dict()
    else:
        config = FitConfig(max_false_rate=args.max_false_rate)
        if args.single:
            config = FitConfig(max_false_rate=args.max_false_rate, max_fields=1, linear_features=())
        rule_doc, rep = fit_no_target_rule(
            args.model,
            args.targets,
            args.split,
            args.empty,
            empty_split=args.empty_split,
            holdout_split=args.holdout_split or None,
            limit=args.limit,
            config=config,
            threads=args.threads,
            progress=progress,
            edges=args.edges or args.edges_only,
            heldout_empty=args.heldout_empty,
            base_rule=_shipped_rule(args.model) if args.edges_only else None,
        )
    print(format_report(rep, label))
    if args.out:
        Path(args.out).write_text(json.dumps(rule_doc, indent=1, sort_keys=True) + "\n")
        print(f"rule: {args.out}")
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=1, sort_keys=True, default=float) + "\n")
        print(f"report: {args.json}")
    if args.embed:
        set_no_target_rule(args.model, rule_doc)
        print(f"rule written into {args.model} (flightpose.no_target)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
