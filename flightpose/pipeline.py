"""One frame through the flight pipeline: warp → network → fusion → sensor camera."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from flightpose.camera import internal_warp, validate_intrinsics, warp_image
from flightpose.fusion import FusionConfig, PoseEstimate, fuse, to_sensor
from flightpose.model import FlightModel


@dataclass
class StageTimes:
    """Seconds spent in each stage of one frame."""

    warp: float = 0.0
    session: float = 0.0
    fusion: float = 0.0

    @property
    def total(self) -> float:
        return self.warp + self.session + self.fusion

    def as_ms(self) -> dict[str, float]:
        return {"warp": self.warp * 1e3, "session": self.session * 1e3, "fusion": self.fusion * 1e3}


class Estimator:
    """The per-frame path shared by `serve`, `eval`, `bench` and `replay`."""

    def __init__(self, model: FlightModel, fusion_config: FusionConfig | None = None, class_index: int = 0):
        self.model = model
        m = model.metadata
        self.config = fusion_config or FusionConfig(
            objectness_threshold=m.fusion.objectness_threshold, alpha=m.fusion.alpha, lam=m.fusion.lam
        )
        self.K_int = m.K_int
        self.keypoints = m.keypoints
        self.reference_sizes = tuple(m.reference_sizes)
        self.class_index = class_index
        self._warp_cache: tuple[bytes, np.ndarray] | None = None

    def warp(self, image: np.ndarray, K_sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = np.asarray(K_sensor, dtype=np.float64).tobytes()
        if self._warp_cache is None or self._warp_cache[0] != key:  # one camera: check and compute M once
            self._warp_cache = (key, internal_warp(validate_intrinsics(K_sensor), self.K_int))
        M = self._warp_cache[1]
        if image.ndim == 2:
            import cv2

            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        return warp_image(image, M, self.model.input_size), M

    def estimate(
        self, image: np.ndarray, K_sensor: np.ndarray, levels: list[int] | None = None
    ) -> tuple[PoseEstimate, StageTimes]:
        """Pose of the target in the sensor camera for one BGR (or mono) image and its intrinsics.

        ``levels`` restricts fusion to those pyramid levels (the paper's per-level ablation): the
        quotas are then shared among those levels alone, so one level gets all α cells.
        """
        times = StageTimes()
        t0 = time.perf_counter()
        internal, M = self.warp(image, K_sensor)
        t1 = time.perf_counter()
        outputs = self.model.run(internal)
        t2 = time.perf_counter()
        preds = self.model.levels_for_class(outputs, self.class_index)
        refs = self.reference_sizes
        if levels is not None:
            preds, refs = [preds[k] for k in levels], [refs[k] for k in levels]
        est = fuse(preds, self.keypoints, self.K_int, refs, self.config)
        est = to_sensor(
            est, M, self.K_int, np.asarray(K_sensor, dtype=np.float64).reshape(3, 3), self.keypoints
        )
        t3 = time.perf_counter()
        times.warp, times.session, times.fusion = t1 - t0, t2 - t1, t3 - t2
        return est, times

    def estimate_outputs(self, image: np.ndarray, K_sensor: np.ndarray):
        """The raw network outputs and the warp, for callers that fuse several ways (per-level eval)."""
        internal, M = self.warp(image, K_sensor)
        return self.model.run(internal), M
