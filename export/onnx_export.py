"""Freeze a trained WDR model into the flight artifact (docs/design.md, "The artifact contract"):
``flightpose export CHECKPOINT --out M.onnx [--int8 --calib DIR]``.

The graph takes the internal-camera image as uint8 [1, H, W, 3] BGR (static shape) and does the
normalisation, the network, the sigmoid and the affine corner decoding itself; it outputs
``scores_L`` / ``corners_L`` per level. The metadata (flightpose.estimate.artifact.ArtifactMetadata) goes into
metadata_props. Before the file is kept, onnx.checker must pass and onnxruntime must agree with torch
on real images (corners within 0.01 px, probabilities within 1e-4); otherwise the export fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

from export.network import IMAGENET_MEAN, IMAGENET_STD, DeployModel, WDRNet
from flightpose.estimate.artifact import (
    FORMAT_VERSION,
    INPUT_NAME,
    ArtifactMetadata,
    corner_output,
    score_output,
)
from flightpose.estimate.fusion import FusionConfig

CORNER_TOLERANCE_PX = 0.01
SCORE_TOLERANCE = 1e-4
OPSET = 17


class ExportError(RuntimeError):
    """The artifact could not be produced or failed its checks (what failed, measured vs allowed)."""


def output_names(levels) -> list[str]:
    names = []
    for level in levels:
        names += [score_output(level), corner_output(level)]
    return names


def export_graph(
    net: WDRNet, input_size: tuple[int, int], metadata: ArtifactMetadata, path: str | Path
) -> Path:
    """Trace the deploy graph to ONNX (static shape), attach metadata, run onnx.checker."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    deploy = DeployModel(net, input_size).eval()
    w, h = input_size
    dummy = torch.zeros(1, h, w, 3, dtype=torch.uint8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            deploy,
            (dummy,),
            str(path),
            input_names=[INPUT_NAME],
            output_names=output_names(net.levels),
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )
    model = onnx.load(str(path))
    del model.metadata_props[:]
    for key, value in metadata.to_props().items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.producer_name = "flightpose.export"
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    return path


def parity_check(
    path: str | Path,
    net: WDRNet,
    input_size: tuple[int, int],
    images: np.ndarray,
    corner_tol: float = CORNER_TOLERANCE_PX,
    score_tol: float = SCORE_TOLERANCE,
) -> dict:
    """Run onnxruntime and torch (the same DeployModel, float32) on ``images`` (N, H, W, 3)
    uint8; raise ExportError if corners differ by more than ``corner_tol`` px or probabilities by more
    than ``score_tol``. Returns the worst differences."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    deploy = DeployModel(net, input_size).eval()
    worst = {"corners_px": 0.0, "scores": 0.0, "images": int(len(images))}
    names = output_names(net.levels)
    with torch.no_grad():
        for image in images:
            ref = [r.numpy() for r in deploy(torch.from_numpy(np.ascontiguousarray(image[None])))]
            got = sess.run(names, {INPUT_NAME: np.ascontiguousarray(image[None])})
            for name, r, g in zip(names, ref, got, strict=True):
                if r.shape != g.shape:
                    raise ExportError(
                        f"parity: output {name} has shape {g.shape} in onnxruntime, {r.shape} in torch"
                    )
                key = "scores" if name.startswith("scores_") else "corners_px"
                worst[key] = max(worst[key], float(np.abs(r - g).max()))
    if worst["corners_px"] > corner_tol or worst["scores"] > score_tol:
        raise ExportError(
            f"parity check failed on {len(images)} images: corners differ by up to "
            f"{worst['corners_px']:.3g} px (allowed {corner_tol}), probabilities by up to "
            f"{worst['scores']:.3g} (allowed {score_tol}); the artifact {path} is not usable"
        )
    return worst


def portable(value):
    """``value`` (a metadata document) with every absolute path made portable: relative to the working
    directory where it lies inside it, else its last two parts (``/x/y/data/cube`` → ``data/cube``). An
    artifact names the data and runs it came from, never the machine they were on."""
    if isinstance(value, dict):
        return {k: portable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(portable(v) for v in value)
    if isinstance(value, str) and value.startswith("/") and len(value) > 1:
        path = Path(value)
        try:
            return path.relative_to(Path.cwd()).as_posix()
        except ValueError:
            return Path(*path.parts[-2:]).as_posix() if len(path.parts) > 2 else path.name
    return value


def make_metadata(
    net: WDRNet,
    input_size,
    K_int,
    keypoints,
    diameter,
    object_name: str,
    class_names,
    backbone: str,
    train_config: dict,
    dataset: dict,
    eval_summary: dict | None = None,
    quota_alpha: float = FusionConfig().alpha,
    quota_lam: float = FusionConfig().lam,
    fovea: dict | None = None,
) -> ArtifactMetadata:
    return ArtifactMetadata(
        format_version=FORMAT_VERSION,
        object_name=object_name,
        class_names=list(class_names),
        keypoints_mm=np.asarray(keypoints, np.float64).tolist(),
        diameter_mm=float(diameter),
        internal_K=np.asarray(K_int, np.float64).tolist(),
        input_size=tuple(int(v) for v in input_size),
        levels=list(net.levels),
        strides=list(net.strides),
        reference_sizes=list(net.reference_sizes),
        fusion={
            "objectness_threshold": FusionConfig().objectness_threshold,
            "alpha": quota_alpha,
            "lam": quota_lam,
        },
        normalization={"mean": IMAGENET_MEAN, "std": IMAGENET_STD, "order": "RGB"},
        backbone=backbone,
        train_config=portable(train_config),
        dataset=portable(dataset),
        eval_summary=eval_summary or {},
        fovea=fovea,
    )


def fovea_spec(cfg) -> dict | None:
    """The artifact's ``fovea`` key for a run trained with fovea views (None: the wide pass only)."""
    if getattr(cfg, "fovea_views", 0) <= 0:
        return None
    return {
        "fill": cfg.fovea_fill,
        "centre_jitter": cfg.fovea_centre_jitter,
        "zoom_jitter": cfg.fovea_zoom_jitter,
        # the training views' perspective rule, which the runtime's fovea must follow (0: constant fill)
        "perspective_depth_d": float(getattr(cfg, "fovea_perspective_depth_d", None) or 0.0),
    }


def load_checkpoint(path: str | Path):
    """(net in eval mode, TrainConfig, export.checkpoint.Checkpoint) from a training checkpoint."""
    from export.checkpoint import Checkpoint
    from export.train import build_model
    from export.train_config import TrainConfig, load_config

    ckpt = Checkpoint.load(path)
    raw = dict(ckpt.config)
    cfg = load_config(None, [])
    cfg = dataclasses.replace(
        cfg,
        **{
            k: tuple(v) if isinstance(v, list) else v
            for k, v in raw.items()
            if k in {f.name for f in dataclasses.fields(TrainConfig)}
        },
    )
    # the checkpoint holds every weight: no ImageNet initialisation to load first
    net = build_model(dataclasses.replace(cfg, pretrained=False), ckpt.num_classes)
    net.load_state_dict(ckpt.model)
    return net.eval(), cfg, ckpt


def build_test_model(
    path: str | Path,
    input_size: tuple[int, int] = (128, 128),
    seed: int = 0,
    backbone: str = "darknet_lite",
    levels=("P3", "P4", "P5", "P6", "P7"),
    keypoints=None,
    diameter: float | None = None,
    object_name: str = "test_cube",
) -> Path:
    """A small randomly initialised model exported in a few seconds, for other components' tests.

    Keypoints default to a 100 mm cube's corners (diameter 173.2 mm); K_int is SwissCube's scaled
    to ``input_size``. The weights are random: the outputs are valid in form, not in content.
    """
    from flightpose.core.geometry import bbox_corners
    from flightpose.core.intrinsics import SWISSCUBE_INTERNAL_SIZE, SWISSCUBE_K_INT, scale_intrinsics

    torch.manual_seed(seed)
    net = WDRNet(
        backbone, 1, levels, backbone_width=0.5, fpn_channels=16, head_channels=16, head_depth=1, gn_groups=8
    ).eval()
    if keypoints is None:
        keypoints = bbox_corners(np.array([[-50.0, -50.0, -50.0], [50.0, 50.0, 50.0]]))
    diameter = float(diameter or np.linalg.norm(np.ptp(np.asarray(keypoints), axis=0)))
    K_int = scale_intrinsics(SWISSCUBE_K_INT, input_size[0] / SWISSCUBE_INTERNAL_SIZE[0])
    meta = make_metadata(
        net,
        input_size,
        K_int,
        keypoints,
        diameter,
        object_name,
        [object_name],
        backbone,
        {"random_init": True, "seed": seed},
        {"name": "none"},
        {},
    )
    export_graph(net, input_size, meta, path)
    rng = np.random.default_rng(seed)
    parity_check(
        path, net, input_size, rng.integers(0, 256, (2, input_size[1], input_size[0], 3), dtype=np.uint8)
    )
    return Path(path)


def parity_images(cfg, data: str | None, count: int, seed: int = 0) -> tuple[np.ndarray, str]:
    """Real internal-camera images of the validation (else training) split, from the data cache."""
    from export.data import CachedSplit, build_cache

    root = Path(data or cfg.data)
    for split in (cfg.val_split, cfg.train_split):
        if (root / f"{split}.txt").is_file():
            cached = CachedSplit(build_cache(root, split, cfg.input_size, cfg.K_int(), cfg.cache_dir))
            idx = np.random.default_rng(seed).choice(len(cached), min(count, len(cached)), replace=False)
            return np.array(cached.images[np.sort(idx)]), f"{root}/{split}.txt"
    raise ExportError(
        f"{root}: the parity check needs real images; found no {cfg.val_split}.txt or "
        f"{cfg.train_split}.txt (pass --data DIR, a BOP root)"
    )


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="flightpose export",
        description="Freeze a training checkpoint into the flight ONNX artifact: the graph (uint8 BGR "
        "input, normalisation, network, decoding) and the metadata the runtime needs "
        "(flightpose/estimate/artifact.py; see it with `flightpose info`). onnxruntime must agree with torch on "
        "real images, or nothing is written.",
    )
    ap.add_argument("checkpoint", help="training checkpoint (OUT/ckpt.pt)")
    ap.add_argument("--out", required=True, help="ONNX file to write, e.g. models/cube.onnx (required)")
    ap.add_argument("--data", help="BOP root for the parity images (default: the training config's)")
    ap.add_argument(
        "--parity-images",
        type=int,
        default=8,
        help="images onnxruntime and torch must agree on (default: %(default)s)",
    )
    ap.add_argument(
        "--object-name", help="the target's name in the metadata (default: obj_NNNNNN of the first class)"
    )
    ap.add_argument("--eval-summary", help="JSON file whose content goes into eval_summary")
    ap.add_argument("--int8", action="store_true", help="also write OUT with _int8 (static QDQ quantization)")
    ap.add_argument("--calib", help="BOP root whose images calibrate the INT8 model (default: --data)")
    ap.add_argument("--calib-split", default="training", help="split of --calib (default: %(default)s)")
    ap.add_argument(
        "--calib-images", type=int, default=64, help="INT8 calibration images (default: %(default)s)"
    )
    return ap


def checkpoint_metadata(net, cfg, ckpt, object_name: str | None, eval_summary: str | None):
    """The artifact's metadata from a training checkpoint: its config, data, classes (the first one's
    keypoints and diameter), and the eval summary file's content."""
    objects = ckpt.objects
    class_names = [f"obj_{o.obj_id:06d}" for o in objects]
    summary = json.loads(Path(eval_summary).read_text()) if eval_summary else {}
    dataset = {**ckpt.dataset, "iterations": ckpt.iteration}
    return make_metadata(
        net,
        cfg.input_size,
        cfg.K_int(),
        objects[0].keypoints_mm,
        objects[0].diameter_mm,
        object_name or class_names[0],
        class_names,
        cfg.backbone,
        dataclasses.asdict(cfg),
        dataset,
        summary,
        cfg.quota_alpha,
        cfg.quota_lam,
        fovea_spec(cfg),
    )


def _write_int8(args: argparse.Namespace, cfg, out: Path) -> None:
    """``--int8``: OUT_int8.onnx, static QDQ calibrated on --calib (else --data, else the config's)."""
    from export.quantize import quantize_artifact

    calib = args.calib or args.data or cfg.data
    q = quantize_artifact(
        out, out.with_name(out.stem + "_int8.onnx"), calib, args.calib_split, cfg, args.calib_images
    )
    print(
        f"wrote {q} ({q.stat().st_size / 1e6:.2f} MB), INT8 QDQ calibrated on "
        f"{args.calib_images} images of {calib}/{args.calib_split}.txt"
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    net, cfg, ckpt = load_checkpoint(args.checkpoint)
    meta = checkpoint_metadata(net, cfg, ckpt, args.object_name, args.eval_summary)
    out = export_graph(net, cfg.input_size, meta, args.out)
    images, source = parity_images(cfg, args.data, args.parity_images)
    try:
        worst = parity_check(out, net, cfg.input_size, images)
    except ExportError:
        out.unlink(missing_ok=True)
        raise
    print(
        f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB); parity on {worst['images']} images of {source}: "
        f"corners {worst['corners_px']:.2e} px, probabilities {worst['scores']:.2e}"
    )
    if args.int8:
        _write_int8(args, cfg, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
