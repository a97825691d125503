"""INT8 artifact: onnxruntime static quantization (QDQ), calibrated on dataset images.

Convolutions are quantized (weights per channel, int8; activations uint8, MinMax or percentile
calibration on internal-camera images of a BOP split). The uint8 input, the normalisation, the sigmoid and the
affine corner decoding stay in float; so do the two output convolutions of the head, whose offsets
are multiplied by the reference size (up to 512 px) on the way out.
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


def output_convs(model: onnx.ModelProto) -> list[str]:
    """Names of the Conv nodes whose results reach an output without passing another Conv."""
    producers = {o: n for n in model.graph.node for o in n.output}
    found, stack, seen = set(), [o.name for o in model.graph.output], set()
    while stack:
        name = stack.pop()
        node = producers.get(name)
        if node is None or node.name in seen:
            continue
        seen.add(node.name)
        if node.op_type == "Conv":
            found.add(node.name)
        else:
            stack.extend(node.input)
    return sorted(found)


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
) -> Path:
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
        model = onnx.load(str(pre))
        for n, node in enumerate(model.graph.node):  # quantize_static needs node names
            node.name = node.name or f"node_{n}"
        onnx.save(model, str(pre))
        quantize_static(
            str(pre),
            str(dst),
            ImageReader(images),
            quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
            op_types_to_quantize=list(op_types),
            nodes_to_exclude=output_convs(model),
            **calibration,
        )
    # carry the artifact metadata over (quantize_static keeps the graph, not always the props)
    meta = {p.key: p.value for p in onnx.load(str(src)).metadata_props}
    q = onnx.load(str(dst))
    del q.metadata_props[:]
    for key, value in meta.items():
        entry = q.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(q)
    onnx.save(q, str(dst))
    return dst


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
    from export.data import CachedSplit, build_cache

    # a two-pass model is calibrated on both kinds of input it sees: wide views and fovea views
    cached = CachedSplit(
        build_cache(calib_root, split, cfg.input_size, cfg.K_int(), cfg.cache_dir, fovea=cfg.fovea())
    )
    idx = np.sort(np.random.default_rng(seed).choice(len(cached), min(count, len(cached)), replace=False))
    return quantize_images(src, dst, np.array(cached.images[idx]), method, op_types)
