"""Pinhole cameras and the warp to the network's internal camera.

Every image is warped from its own intrinsics ``K`` to one fixed internal camera ``K_int`` with the
affine ``M = K_int · K⁻¹`` (METHOD.md, "Network"). The warp is a pure scale-and-shift, so lines stay
lines and the pose of the object is unchanged: only the camera model changes.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

#: The SwissCube internal camera: 512 × 512, half the focal length of the 1024² sensor.
SWISSCUBE_K_INT = np.array([[303.7865, 0.0, 256.0], [0.0, 303.7865, 256.0], [0.0, 0.0, 1.0]])
SWISSCUBE_INTERNAL_SIZE = (512, 512)  # (width, height)

#: Gray used for pixels the warp brings in from outside the sensor image.
BORDER_GRAY = 128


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


def internal_warp(K: np.ndarray, K_int: np.ndarray) -> np.ndarray:
    """The 2×3 affine that maps sensor pixels to internal-camera pixels, ``(K_int · K⁻¹)[:2]``."""
    return (np.asarray(K_int, dtype=np.float64) @ np.linalg.inv(np.asarray(K, dtype=np.float64)))[:2]


def invert_affine(M: np.ndarray) -> np.ndarray:
    """Inverse of a 2×3 affine."""
    return cv2.invertAffineTransform(np.asarray(M, dtype=np.float64))


def warp_image(
    image: np.ndarray,
    M: np.ndarray,
    size_wh: tuple[int, int],
    border_value: int = BORDER_GRAY,
    interpolation: int = cv2.INTER_LINEAR,
) -> np.ndarray:
    """Warp ``image`` by the 2×3 affine ``M`` into an image of ``size_wh`` (bilinear, gray border)."""
    channels = 1 if image.ndim == 2 else image.shape[2]
    border = (border_value,) * channels if channels > 1 else border_value
    return cv2.warpAffine(
        image,
        np.asarray(M, dtype=np.float64),
        tuple(int(v) for v in size_wh),
        flags=interpolation,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=border,
    )


def warp_to_internal(
    image: np.ndarray, K: np.ndarray, K_int: np.ndarray, size_wh: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Warp a sensor image to the internal camera; returns the warped image and its affine M."""
    M = internal_warp(K, K_int)
    return warp_image(image, M, size_wh), M


def warp_points(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Apply the 2×3 affine M to (N, 2) pixel points."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return p @ M[:, :2].T + M[:, 2]


def project(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of model points: ``x ~ K (R X + t)``; returns (N, 2) pixels."""
    X = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ np.asarray(R, dtype=np.float64).T
    X = X + np.asarray(t, dtype=np.float64).reshape(1, 3)
    x = X @ np.asarray(K, dtype=np.float64).T
    return x[:, :2] / x[:, 2:3]
