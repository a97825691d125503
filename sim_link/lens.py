"""Frames through a lens with distortion, with exact ground truth (``flightpose synth --distortion``).

The scene is rendered by the pinhole rasterizer on a *canvas*: the sensor's focal length, a size that
covers the whole field of view the lens brings onto the sensor, the principal point shifted by the
canvas's margin. Each sensor pixel then takes the canvas's radiance where the lens's ray through it comes
from: its undistorted position (``flightpose.core.undistort.undistort_pixels``: cv2.undistortPoints /
cv2.fisheye.undistortPoints on the pixel grid, polished by Newton steps; once per camera), sampled
bilinearly (cv2.remap); the visible mask is sampled nearest. The sensor model (exposure, blur, noise,
tone) then runs on the sensor's own pixels, as a real sensor's behind the lens. The poses and K are the
pinhole scene's, unchanged: the same seed gives the same poses with and without a lens.

A sensor pixel no ray reaches (past the model's fold, or a fisheye's beyond 90°) stays black, as one
outside a lens's image circle; the canvas is capped at :data:`CANVAS_LIMIT` times the sensor's side (a
fisheye's edge may come from rays far off axis), and pixels whose rays fall beyond it are black too.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from flightpose.core.distortion import Distortion
from flightpose.core.undistort import distort_pixels, undistort_pixels

#: The canvas's largest side, in sensor sides (the SwissCube camera's k = (−0.05, 0.01, 0, 0) fisheye needs
#: 2.6; a larger one is clipped there).
CANVAS_LIMIT = 3.0
#: Pixels of canvas around the rays the sensor sees (the bilinear sample's neighbours stay inside).
CANVAS_MARGIN = 2
#: A sensor pixel whose undistorted position does not distort back to it within this (px) sees no ray.
ROUND_TRIP_PX = 1e-3


@dataclass(frozen=True)
class LensCanvas:
    """The pinhole canvas a distorted sensor is sampled from, and where each sensor pixel samples it."""

    K: np.ndarray  # the canvas's intrinsics (pixel-edge): the sensor's focal length, the centre shifted
    size: tuple[int, int]  # (width, height) of the canvas
    map_x: np.ndarray  # float32 (H, W) of the sensor: the canvas column of each sensor pixel (cv2.remap's)
    map_y: np.ndarray  # … and its row; −1 where no ray reaches the pixel

    def sample(self, radiance: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple]:
        """The sensor's radiance (bilinear), its visible mask (nearest) and the target's box (x0, y0, x1,
        y1: the mask's, grown by 2 px; empty without one) from the canvas's."""
        image = cv2.remap(radiance, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        visible = cv2.remap(
            mask.astype(np.uint8), self.map_x, self.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT
        )
        ys, xs = np.nonzero(visible)
        h, w = visible.shape
        if not len(xs):
            return image, visible > 0, (0, 0, 0, 0)
        box = (max(0, xs.min() - 2), max(0, ys.min() - 2), min(w, xs.max() + 3), min(h, ys.max() + 3))
        return image, visible > 0, tuple(int(v) for v in box)


def lens_canvas(K: np.ndarray, size_wh: tuple[int, int], distortion: Distortion) -> LensCanvas:
    """The canvas of a sensor with intrinsics ``K`` (pixel-edge) and ``size_wh`` behind the lens
    ``distortion``; built once per camera (cached)."""
    K = np.asarray(K, np.float64)
    return _canvas(tuple(K.ravel().tolist()), (int(size_wh[0]), int(size_wh[1])), distortion)


@lru_cache(maxsize=4)
def _canvas(K_key: tuple, size_wh: tuple[int, int], distortion: Distortion) -> LensCanvas:
    K = np.asarray(K_key).reshape(3, 3)
    w, h = size_wh
    v, u = np.mgrid[0:h, 0:w]
    sensor = np.c_[u.ravel(), v.ravel()] + 0.5  # pixel centres, pixel-edge coordinates
    rays = undistort_pixels(sensor, K, distortion)
    seen = np.all(np.isfinite(rays), axis=1)
    seen[seen] = (
        np.linalg.norm(distort_pixels(rays[seen], K, distortion) - sensor[seen], axis=1) < ROUND_TRIP_PX
    )
    centre = np.array([w / 2.0, h / 2.0])
    half = CANVAS_LIMIT * np.array([w, h]) / 2.0
    lo = np.maximum(np.floor(rays[seen].min(0)) - CANVAS_MARGIN, centre - half) if seen.any() else centre
    hi = np.minimum(np.ceil(rays[seen].max(0)) + CANVAS_MARGIN, centre + half) if seen.any() else centre + 1
    x0, y0 = (int(np.floor(c)) for c in lo)
    x1, y1 = (int(np.ceil(c)) for c in hi)
    K_canvas = K.copy()
    K_canvas[0, 2] -= x0
    K_canvas[1, 2] -= y0
    at = (rays - (x0, y0) - 0.5).astype(np.float32)  # pixel-centre coordinates on the canvas
    at[~seen] = -1.0
    map_x = np.ascontiguousarray(at[:, 0].reshape(h, w))
    map_y = np.ascontiguousarray(at[:, 1].reshape(h, w))
    return LensCanvas(K_canvas, (x1 - x0, y1 - y0), map_x, map_y)
