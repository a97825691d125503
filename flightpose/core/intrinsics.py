"""Pinhole intrinsics K: a sensor's from its field of view, resized, checked; the SwissCube sensor and
its internal camera K_int (docs/method.md, "The SwissCube camera").

numpy only: the wire's known-camera table reads these, and a wire client loads no OpenCV. The warps and
projections that use them are :mod:`flightpose.core.camera`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def intrinsics_from_fov(width: int, height: int, diagonal_fov_deg: float) -> np.ndarray:
    """K of a square-pixel camera with the principal point at the image centre.

    ``f = (diagonal / 2) / tan(fov / 2)``; 1024², 100° gives f ≈ 607.6 (SwissCube).
    """
    if not 0.0 < diagonal_fov_deg < 180.0:
        raise ValueError(f"diagonal_fov_deg: expected a value in (0, 180), found {diagonal_fov_deg}")
    f = 0.5 * math.hypot(width, height) / math.tan(math.radians(diagonal_fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, s: float) -> np.ndarray:
    """K of the same camera after the image is resized by factor ``s`` (pixel-edge convention)."""
    S = np.diag([s, s, 1.0])
    return S @ np.asarray(K, dtype=np.float64)


@dataclass(frozen=True)
class SensorModel:
    """A square-pixel pinhole sensor of ``width`` × ``height`` pixels, its principal point at the image
    centre and its focal length from the diagonal field of view (:func:`intrinsics_from_fov`). Pixel-edge
    convention, as every K of this project: pixel k covers [k, k+1), so the centre is (W/2, H/2).

    Where the camera is written down (docs/method.md, "The SwissCube camera"; the wire's known-camera table;
    the internal camera K_int derived from it), its focal length is the lens's rounded to
    ``published_focal_decimals`` decimals: :attr:`published_K`. The simulator renders with the unrounded
    :attr:`K`; the two differ by at most half a unit of the last decimal (3.2e-5 px for SwissCube).
    """

    name: str
    width: int
    height: int
    diagonal_fov_deg: float
    published_focal_decimals: int

    @property
    def size(self) -> tuple[int, int]:
        return (self.width, self.height)

    @property
    def K(self) -> np.ndarray:
        """The lens's intrinsics, unrounded (what the simulator renders with)."""
        return intrinsics_from_fov(self.width, self.height, self.diagonal_fov_deg)

    @property
    def published_K(self) -> np.ndarray:
        """The intrinsics as published: the focal length rounded to ``published_focal_decimals``."""
        K = self.K
        K[0, 0] = K[1, 1] = round(float(K[0, 0]), self.published_focal_decimals)
        return K

    def internal_camera(self, size_wh: tuple[int, int]) -> np.ndarray:
        """K_int: the published camera resized to an internal image of ``size_wh`` (same field of view)."""
        s = size_wh[0] / self.width
        if size_wh[1] / self.height != s:
            raise ValueError(
                f"size_wh: expected the sensor's aspect ({self.width}x{self.height}), found {size_wh}"
            )
        return scale_intrinsics(self.published_K, s)


#: The SwissCube sensor (docs/method.md, "The SwissCube camera"): 1024², 100° diagonal field of view;
#: published fx = fy = 607.573 px.
SWISSCUBE_SENSOR = SensorModel("swisscube", 1024, 1024, 100.0, published_focal_decimals=3)
SWISSCUBE_INTERNAL_SIZE = (512, 512)  # (width, height)
#: The SwissCube internal camera: 512 × 512, half the published focal length of the 1024² sensor.
SWISSCUBE_K_INT = SWISSCUBE_SENSOR.internal_camera(SWISSCUBE_INTERNAL_SIZE)


def validate_intrinsics(K: np.ndarray) -> np.ndarray:
    """Return K as a float64 3×3 array, or raise ValueError saying what is wrong with it."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (9,):
        K = K.reshape(3, 3)
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics: expected a 3x3 matrix, found shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("intrinsics: expected finite values, found NaN or infinity")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"intrinsics: expected positive focal lengths, found fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"intrinsics: expected last row [0, 0, 1], found {K[2].tolist()}")
    return K
