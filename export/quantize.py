"""INT8 artifact: onnxruntime static quantization (QDQ), calibrated on dataset images.

Convolutions are quantized (weights per channel, int8; activations uint8, MinMax or percentile
calibration on internal-camera images of a BOP split). The uint8 input, the normalisation and everything
from the head's two output convolutions to the outputs stay in float (``float_tail``): the offsets are
multiplied by the reference size (up to 512 px) and the cell centre added, so one 8-bit step of a
decoded corner tensor is ~1 px at 128².

Mixed precision: ``sensitivity`` quantizes one module at a time (an EfficientNet block, an FPN conv, a
head tower) and measures how far that alone moves the decoded corners of the FP32-confident cells;
``quantize_images(float_modules=...)`` keeps the most sensitive ones in float. Measured on an earlier
shipped model (48 fovea and wide validation views, median corner shift, px at 128²): everything quantized
1.52; the decoding tail in float 1.42; block 0 of Lite0 alone 1.27, the stem alone 0.54, the pose tower
alone 0.63, any other block or FPN conv <= 0.2 (models/candidates/README.md, "INT8 — why it fell to
−16.5"). ``export.ship`` chooses between the convolutions alone, every operator (``OP_TYPES_ALL``) and
the mixed artifact on validation frames; a later ship run chose mixed: test ADD-0.1d 1.5 points under
FP32, 1.50x faster.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import onnx


class ImageReader:
    """onnxruntime CalibrationDataReader over (N, H, W, 3) uint8 images."""

    def __init__(self, images: np.ndarray, input_name: str = "image"):
        self.images, self.input_name, self.i = images, input_name, 0

    def get_next(self):
        if self.i >= len(self.images):
            return None
        self.i += 1
        return {self.input_name: np.ascontiguousarray(self.images[self.i - 1][None])}

    def rewind(self):
        self.i = 0


def float_tail(model: onnx.ModelProto) -> list[str]:
    """Names of the nodes from the last convolutions to the outputs, those convolutions included: the
    head's output convolutions and the decoding after them (sigmoid, offsets × reference size + cell
    centre, reshapes), which stay in float."""
    producers = {o: n for n in model.graph.node for o in n.output}
    found, stack = set(), [o.name for o in model.graph.output]
    while stack:
        node = producers.get(stack.pop())
        if node is None or node.name in found:
            continue
        if node.op_type == "Shape":  # a shape computation reaches back to the features: not data
            continue
        found.add(node.name)
        if node.op_type != "Conv":
            stack.extend(node.input)
    return sorted(found)


def module_of(node_name: str) -> str:
    """The module a node was exported from, to the depth that names one block, FPN conv or head tower:
    ``/net/backbone/blocks.3/_project_conv/Conv`` → ``net/backbone/blocks.3``; "" for a graph-level node."""
    return "/".join(node_name.strip("/").split("/")[:-1][:3])


def module_groups(model: onnx.ModelProto) -> dict[str, list[str]]:
    """Module → names of its nodes, for the modules that hold a convolution outside the float tail."""
    tail = set(float_tail(model))
    groups: dict[str, list[str]] = {}
    for node in model.graph.node:
        if node.name not in tail and module_of(node.name):
            groups.setdefault(module_of(node.name), []).append(node.name)
    convs = {module_of(n.name) for n in model.graph.node if n.op_type == "Conv" and n.name not in tail}
    return {m: names for m, names in groups.items() if m in convs}


def _named(model: onnx.ModelProto) -> onnx.ModelProto:
    for n, node in enumerate(model.graph.node):  # quantize_static needs node names
        node.name = node.name or f"node_{n}"
    return model


#: Activation-range calibrations ship chooses between on validation: MinMax (the full observed
#: range) and the 99.99th percentile of |activation| (clips the rare extremes, finer steps elsewhere).
CALIBRATIONS = ("minmax", "percentile")


#: The operators quantized by default: the convolutions alone (each between its own Q/DQ pair), and
#: "all" (``OP_TYPES_ALL``): the convolutions and the element-wise, padding and resampling operators
#: between them, so activations stay 8-bit from one convolution to the next.
OP_TYPES_CONV = ("Conv",)
OP_TYPES_ALL = ("Conv", "Add", "Clip", "Relu", "Pad", "Mul", "Resize", "Concat", "MaxPool", "AveragePool")


def quantize_images(
    src: str | Path,
    dst: str | Path,
    images: np.ndarray,
    method: str = "minmax",
    op_types: tuple[str, ...] = OP_TYPES_CONV,
    float_modules: tuple[str, ...] = (),
    only_modules: tuple[str, ...] | None = None,
) -> Path:
    """Static QDQ quantization of ``src`` calibrated on ``images``. ``float_modules`` (``module_of``
    names) stay in float; ``only_modules`` quantizes those modules alone (the sensitivity probe)."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if method not in CALIBRATIONS:
        raise ValueError(f"method: expected one of {CALIBRATIONS}, found {method!r}")
    src, dst = Path(src), Path(dst)
    calibration = dict(calibrate_method=CalibrationMethod.MinMax)
    if method == "percentile":
        calibration = dict(
            calibrate_method=CalibrationMethod.Percentile, extra_options={"CalibPercentile": 99.99}
        )
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        model = _named(onnx.load(str(pre)))
        onnx.save(model, str(pre))
        groups = module_groups(model)
        unknown = sorted((set(float_modules) | set(only_modules or ())) - set(groups))
        if unknown:
            raise ValueError(
                f"float_modules/only_modules: {unknown} are not modules of {src}; found {sorted(groups)}"
            )
        exclude = set(float_tail(model)) | {n for m in float_modules for n in groups[m]}
        if only_modules is not None:
            keep = {n for m in only_modules for n in groups[m]}
            exclude |= {node.name for node in model.graph.node if node.name not in keep}
        quantize_static(
            str(pre),
            str(dst),
            ImageReader(images),
            quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
            op_types_to_quantize=list(op_types),
            nodes_to_exclude=sorted(exclude),
            **calibration,
        )
    # carry the artifact metadata over (quantize_static keeps the graph, not always the props)
    from export.metadata import copy_metadata

    onnx.checker.check_model(onnx.load(str(dst)))
    copy_metadata(src, dst)
    return dst


def cached_images(root: str | Path, split: str, cfg, count: int, seed: int = 0) -> np.ndarray:
    """``count`` images of ``root/split`` as the model sees them, drawn evenly at random from its cache:
    a two-pass model's cache holds both kinds of input, wide views and fovea views."""
    from export.data import CachedSplit, build_cache

    cached = CachedSplit(
        build_cache(root, split, cfg.input_size, cfg.K_int(), cfg.cache_dir, fovea=cfg.fovea())
    )
    idx = np.sort(np.random.default_rng(seed).choice(len(cached), min(count, len(cached)), replace=False))
    return np.array(cached.images[idx])


def quantize_artifact(
    src: str | Path,
    dst: str | Path,
    calib_root: str | Path,
    split: str,
    cfg,
    count: int = 64,
    seed: int = 0,
    method: str = "minmax",
    op_types: tuple[str, ...] = OP_TYPES_CONV,
) -> Path:
    """Quantize ``src`` with ``count`` images of ``calib_root/split`` warped to the model's camera."""
    return quantize_images(src, dst, cached_images(calib_root, split, cfg, count, seed), method, op_types)


def corner_shift(fp32: str | Path, other: str | Path, images: np.ndarray, score: float = 0.5) -> dict:
    """How far ``other`` moves the decoded corners against ``fp32`` on the cells FP32 finds confident
    (objectness > ``score``; a level with none contributes its most confident cell): per level and over
    all, the median and the 90th percentile of the mean corner shift (px of the network input), and the
    cell counts."""
    from flightpose.estimate.model import load_model

    a, b = load_model(fp32, threads=1), load_model(other, threads=1)
    shifts: dict[str, list[float]] = {}
    for image in images:
        for la, lb in zip(a.run(image), b.run(image), strict=True):
            pos = la.scores > score  # (N, C)
            if not pos.any():
                pos = la.scores == la.scores.max()
            d = np.linalg.norm(la.corners[pos] - lb.corners[pos], axis=-1).mean(axis=-1)
            shifts.setdefault(la.name, []).extend(d.tolist())
            shifts.setdefault("all", []).extend(d.tolist())
    return {
        k: {"median_px": float(np.median(v)), "p90_px": float(np.percentile(v, 90)), "cells": len(v)}
        for k, v in shifts.items()
    }


#: A module whose quantization alone moves the confident corners by this much (median, px of the
#: network input) stays in float in the mixed-precision artifact.
SENSITIVE_PX = 0.3


def sensitivity(
    src: str | Path,
    calib: np.ndarray,
    probe: np.ndarray,
    method: str = "minmax",
    op_types: tuple[str, ...] = OP_TYPES_ALL,
    progress: bool = True,
) -> dict[str, float]:
    """Module → median corner shift (px) when that module alone is quantized (its input's Q/DQ
    included), calibrated on ``calib`` and measured on ``probe`` images. One calibration per module."""
    from tqdm import tqdm

    groups = module_groups(_named(onnx.load(str(src))))
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for module in tqdm(sorted(groups), desc="int8 sensitivity", disable=not progress):
            dst = Path(tmp) / "one.onnx"
            quantize_images(src, dst, calib, method, op_types, only_modules=(module,))
            out[module] = corner_shift(src, dst, probe)["all"]["median_px"]
    return out
