"""Loading the frozen artifact under bounded resources (docs/design.md, "The artifact contract")."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightpose.estimate.artifact import (
    INPUT_NAME,
    ArtifactMetadata,
    MetadataError,
    corner_output,
    score_output,
)
from flightpose.estimate.fusion import LevelPrediction


class ModelError(RuntimeError):
    """A model file that cannot be used: missing, unreadable, or not of the artifact contract."""


@dataclass(frozen=True)
class LevelOutput:
    name: str
    scores: np.ndarray  # (N, C)
    corners: np.ndarray  # (N, C, 8, 2)


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def available_cores() -> int:
    """CPUs this process may run on (cgroup/affinity aware, unlike os.cpu_count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def session_options(threads: int):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, int(threads))  # includes the calling thread; no pinning when set
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Spinning pool threads would compete with the receiver thread and OpenCV on a 2-core computer.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


class FlightModel:
    """An ONNX pose network with its validated metadata and one bounded onnxruntime session."""

    def __init__(self, path: str | os.PathLike, threads: int = 2, warmup: int = 2):
        self.path = Path(path)
        if not self.path.is_file():
            raise ModelError(f"{self.path}: model file not found")
        self.sha256 = file_sha256(self.path)
        try:
            self.session = self._new_session(threads)
        except Exception as exc:  # onnxruntime raises several unrelated types
            raise ModelError(
                f"{self.path}: not a loadable ONNX model ({str(exc).splitlines()[0][:200]})"
            ) from None
        props = self.session.get_modelmeta().custom_metadata_map
        self.metadata = ArtifactMetadata.from_props(props, source=str(self.path))
        self.threads = threads
        self._check_io()
        self._outputs = [
            name for lv in self.metadata.levels for name in (score_output(lv), corner_output(lv))
        ]
        self._warmup = warmup
        self._warm(self.session)
        self._lanes: list | None = None  # single-thread sessions for run_many (prepare_lanes)
        self._pool = None

    def _new_session(self, threads: int):
        import onnxruntime as ort

        return ort.InferenceSession(
            str(self.path), sess_options=session_options(threads), providers=["CPUExecutionProvider"]
        )

    def _warm(self, session) -> None:
        """The first runs allocate the arena and pick kernels: ``warmup`` blank ones."""
        w, h = self.metadata.input_size
        blank = np.full((1, h, w, 3), 128, dtype=np.uint8)
        for _ in range(self._warmup):
            session.run(self._outputs, {INPUT_NAME: blank})

    def prepare_lanes(self) -> None:
        """Make ``threads`` single-thread sessions of the same file for `run_many` (once; nothing
        with one thread). A small network gains little from a second intra-op thread: four 128² images
        run 1.8× faster as two single-thread runs side by side than one after another on two threads
        (measured, 13.3 vs 24.4 ms). The process still computes on at most ``threads`` threads."""
        if self._lanes is not None or self.threads < 2:
            return
        from concurrent.futures import ThreadPoolExecutor

        lanes = [self._new_session(1) for _ in range(self.threads)]
        for lane in lanes:
            self._warm(lane)
        self._lanes = lanes
        self._pool = ThreadPoolExecutor(max_workers=self.threads, thread_name_prefix="flightpose-lane")

    def _check_io(self) -> None:
        inputs = self.session.get_inputs()
        w, h = self.metadata.input_size
        if len(inputs) != 1 or inputs[0].name != INPUT_NAME:
            raise ModelError(
                f"{self.path}: expected one input named '{INPUT_NAME}', found {[i.name for i in inputs]}"
            )
        if inputs[0].type != "tensor(uint8)" or list(inputs[0].shape) != [1, h, w, 3]:
            raise ModelError(
                f"{self.path}: input '{INPUT_NAME}': expected uint8 [1, {h}, {w}, 3], found "
                f"{inputs[0].type} {inputs[0].shape}"
            )
        names = {o.name for o in self.session.get_outputs()}
        for lv in self.metadata.levels:
            for name in (score_output(lv), corner_output(lv)):
                if name not in names:
                    raise ModelError(f"{self.path}: output '{name}' of level {lv} is missing")

    @property
    def input_size(self) -> tuple[int, int]:
        return tuple(self.metadata.input_size)

    def run(self, image_internal: np.ndarray) -> list[LevelOutput]:
        """Run the network on one internal-camera BGR image (H, W, 3) uint8."""
        self._check_image(image_internal)
        return self._level_outputs(self.session.run(self._outputs, {INPUT_NAME: image_internal[None]}))

    def run_many(self, images: list[np.ndarray]) -> list[list[LevelOutput]]:
        """`run` on several images: split over the single-thread sessions side by side once
        `prepare_lanes` made them, else one after another on the main session. Same outputs."""
        if self._lanes is None or len(images) < 2:
            return [self.run(image) for image in images]
        for image in images:
            self._check_image(image)
        n = len(self._lanes)

        def lane(j: int) -> list[tuple[int, list]]:
            return [
                (i, self._lanes[j].run(self._outputs, {INPUT_NAME: images[i][None]}))
                for i in range(j, len(images), n)
            ]

        done = dict(pair for part in self._pool.map(lane, range(n)) for pair in part)
        return [self._level_outputs(done[i]) for i in range(len(images))]

    def _check_image(self, image_internal: np.ndarray) -> None:
        w, h = self.metadata.input_size
        if image_internal.shape != (h, w, 3) or image_internal.dtype != np.uint8:
            raise ValueError(
                f"image: expected uint8 ({h}, {w}, 3), found {image_internal.dtype} {image_internal.shape}"
            )

    def _level_outputs(self, out: list) -> list[LevelOutput]:
        return [
            LevelOutput(lv, out[2 * k][0], out[2 * k + 1][0]) for k, lv in enumerate(self.metadata.levels)
        ]

    @staticmethod
    def levels_for_class(outputs: list[LevelOutput], c: int = 0) -> list[LevelPrediction]:
        return [LevelPrediction(o.scores[:, c], o.corners[:, c]) for o in outputs]


def load_model(path: str | os.PathLike, threads: int | None = None, warmup: int = 2) -> FlightModel:
    """Load and validate an artifact; ``threads`` defaults to the cores this process may use."""
    return FlightModel(path, threads=threads or available_cores(), warmup=warmup)


def model_card(model: FlightModel) -> str:
    m = model.metadata
    lines = [
        f"model        {model.path}",
        f"sha256       {model.sha256}",
        f"object       {m.object_name} (classes {', '.join(m.class_names)}), diameter {m.diameter_mm:.2f} mm",
        f"backbone     {m.backbone}",
        f"input        uint8 BGR {m.input_size[0]}x{m.input_size[1]}, internal fx={m.K_int[0, 0]:.4f} "
        f"fy={m.K_int[1, 1]:.4f} cx={m.K_int[0, 2]:.1f} cy={m.K_int[1, 2]:.1f}",
        f"keypoints    8, a box of {' x '.join(f'{v:.1f}' for v in np.ptp(m.keypoints, axis=0))} mm centred at "
        f"({', '.join(f'{v:.1f}' for v in m.keypoints.mean(axis=0))}) mm",
        f"levels       {', '.join(f'{n} (stride {s}, ref {r:g})' for n, s, r in zip(m.levels, m.strides, m.reference_sizes, strict=True))}",
        f"fusion       tau={m.fusion.objectness_threshold} alpha={m.fusion.alpha} lambda={m.fusion.lam}",
        f"normalize    mean={list(m.normalization.mean)} std={list(m.normalization.std)} ({m.normalization.order})",
        f"modes        {', '.join(m.input_modes)} (camera modes `serve` accepts; others are rejected)",
        f"dataset      {json.dumps(m.dataset, sort_keys=True)}",
        f"train        {json.dumps(m.train_config, sort_keys=True)[:400]}",
        f"eval         {json.dumps(m.eval_summary, sort_keys=True)[:800]}",
    ]
    return "\n".join(lines)


def info_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="flightpose info", description="Print the model card of an artifact."
    )
    parser.add_argument(
        "model", nargs="?", default="models/cube.onnx", help="ONNX artifact (default: %(default)s)"
    )
    parser.add_argument("--json", action="store_true", help="print the metadata as JSON")
    args = parser.parse_args(argv)
    try:
        model = load_model(args.model, threads=1, warmup=0)
    except (ModelError, MetadataError) as exc:
        print(f"flightpose info: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"sha256": model.sha256, **model.metadata.model_dump(mode="json")}, indent=2))
    else:
        print(model_card(model))
    return 0
