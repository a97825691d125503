"""Pinhole cameras and the warp to the network's internal camera.

Every image is warped from its own intrinsics ``K`` to one fixed internal camera ``K_int`` with the
affine ``M = K_int · K⁻¹`` (docs/method.md, "Network"). The warp is a pure scale-and-shift, so lines stay
lines and the pose of the object is unchanged: only the camera model changes. The intrinsics themselves
(a sensor's K, the SwissCube sensor, K_int) are :mod:`flightpose.core.intrinsics`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

#: Gray used for pixels the warp brings in from outside the sensor image.
BORDER_GRAY = 128


def internal_warp(K: np.ndarray, K_int: np.ndarray) -> np.ndarray:
    """The 2×3 affine that maps sensor pixels to internal-camera pixels, ``(K_int · K⁻¹)[:2]``."""
    return (np.asarray(K_int, dtype=np.float64) @ np.linalg.inv(np.asarray(K, dtype=np.float64)))[:2]


def invert_affine(M: np.ndarray) -> np.ndarray:
    """Inverse of a 2×3 affine."""
    return cv2.invertAffineTransform(np.asarray(M, dtype=np.float64))


def pixel_centre_matrix(H: np.ndarray) -> np.ndarray:
    """A 3×3 map between pixel-edge coordinates (this project's K: pixel k covers [k, k+1)) rewritten
    for OpenCV's warp functions, whose integer coordinates are pixel centres: ``T⁻¹·H·T``, T = +0.5."""
    T = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    Ti = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
    return Ti @ np.asarray(H, dtype=np.float64) @ T


def _local_scale(H: np.ndarray, out_xy) -> float:
    """Linear scale of the map ``H`` (source → output) where the output pixel ``out_xy`` comes from:
    √|det J|, J = (H[:2,:2] − x'·H[2,:2]) / w (for an affine, √|det H[:2,:2]|)."""
    src = np.linalg.inv(H) @ np.array([out_xy[0], out_xy[1], 1.0])
    if abs(src[2]) < 1e-12:
        return float("inf")
    q = H @ (src / src[2])
    J = (H[:2, :2] - np.outer(q[:2] / q[2], H[2, :2])) / q[2]
    return math.sqrt(abs(np.linalg.det(J)))


def _shrink_first(image: np.ndarray, H: np.ndarray, size_wh, interpolation: int):
    """Where ``H`` shrinks the image by more than 1.5× (at the output's centre), area-filter the part
    of the source the output sees down to about the output's scale first (bilinear sampling alone
    aliases small, far targets). Returns (source, H from the source's pixel-edge coordinates)."""
    w, h = (int(v) for v in size_wh)
    scale = _local_scale(H, (w / 2, h / 2))
    if interpolation != cv2.INTER_LINEAR or scale > 1 / 1.5:
        return image, H
    h_src, w_src = image.shape[:2]
    outline = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64) @ np.linalg.inv(H).T
    if np.any(outline[:, 2] <= 1e-9):
        x0, y0, x1, y1 = 0, 0, w_src, h_src
    else:
        xy = outline[:, :2] / outline[:, 2:3]
        x0, y0 = (max(0, int(math.floor(v)) - 2) for v in xy.min(0))
        x1, y1 = (
            min(w_src, int(math.ceil(xy[:, 0].max())) + 2),
            min(h_src, int(math.ceil(xy[:, 1].max())) + 2),
        )
    if x1 - x0 < 2 or y1 - y0 < 2:
        return image, H
    nw, nh = max(1, round((x1 - x0) * scale)), max(1, round((y1 - y0) * scale))
    small = cv2.resize(image[y0:y1, x0:x1], (nw, nh), interpolation=cv2.INTER_AREA)
    sx, sy = nw / (x1 - x0), nh / (y1 - y0)
    A = np.array([[sx, 0.0, -x0 * sx], [0.0, sy, -y0 * sy], [0.0, 0.0, 1.0]])  # source → small (edges)
    return small, H @ np.linalg.inv(A)


def warp_image(
    image: np.ndarray,
    M: np.ndarray,
    size_wh: tuple[int, int],
    border_value: int = BORDER_GRAY,
    interpolation: int = cv2.INTER_LINEAR,
) -> np.ndarray:
    """Warp ``image`` by the 2×3 affine or 3×3 homography ``M`` (pixel-edge coordinates, as K) into an
    image of ``size_wh``: bilinear (area-filtered first where it shrinks more than 1.5×), gray border."""
    channels = 1 if image.ndim == 2 else image.shape[2]
    border = (border_value,) * channels if channels > 1 else border_value
    H = np.asarray(M, dtype=np.float64)
    if H.shape == (2, 3):
        H = np.vstack([H, [0.0, 0.0, 1.0]])
    src, H = _shrink_first(image, H, size_wh, interpolation)
    H = pixel_centre_matrix(H)
    size = tuple(int(v) for v in size_wh)
    if abs(H[2, 0]) + abs(H[2, 1]) < 1e-12 and abs(H[2, 2] - 1.0) < 1e-12:
        return cv2.warpAffine(
            src, H[:2], size, flags=interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=border
        )
    return cv2.warpPerspective(
        src, H, size, flags=interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=border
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


def project_camera_points(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points ``X`` (..., 3): ``u = fx·x/z + cx``, ``v = fy·y/z + cy``;
    returns (..., 2) pixels. Skew is ignored. Not folded into :func:`project`: the two round differently
    in the last bit, and each keeps the numbers its callers (datasets, caches, tests) were made with."""
    u = K[0, 0] * X[..., 0] / X[..., 2] + K[0, 2]
    v = K[1, 1] * X[..., 1] / X[..., 2] + K[1, 2]
    return np.stack([u, v], axis=-1)


# ---- the virtual camera of the fovea pass (docs/design.md, "Detect wide, estimate close") --------


@dataclass(frozen=True)
class VirtualCamera:
    """A camera at the sensor's centre of projection, turned by ``R_v`` (sensor frame → virtual
    frame) so its optical axis points at the target, with intrinsics ``K_v`` and image ``size``.

    A sensor pixel x maps to the virtual image by ``H = K_v·R_v·K⁻¹`` (rays are kept: only the camera
    turns and zooms), so a pose found in the virtual camera returns to the sensor exactly:
    ``R = R_vᵀ·R_c``, ``t = R_vᵀ·t_c``.
    """

    R_v: np.ndarray
    K_v: np.ndarray
    size: tuple[int, int]  # (width, height)

    def homography(self, K_sensor: np.ndarray) -> np.ndarray:
        return self.K_v @ self.R_v @ np.linalg.inv(np.asarray(K_sensor, dtype=np.float64))

    def view(self, image: np.ndarray, K_sensor: np.ndarray, **kwargs) -> np.ndarray:
        """The fovea image resampled from the sensor image (area-filtered where it shrinks)."""
        return warp_image(image, self.homography(K_sensor), self.size, **kwargs)

    def pose_to_virtual(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.R_v @ R, self.R_v @ np.asarray(t, dtype=np.float64).reshape(3)

    def pose_to_sensor(self, R_c: np.ndarray, t_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.R_v.T @ R_c, self.R_v.T @ np.asarray(t_c, dtype=np.float64).reshape(3)

    def covariance_to_sensor(self, cov: np.ndarray) -> np.ndarray:
        """A 6×6 covariance of (left rotation perturbation, t) in the virtual frame, in the sensor
        frame: both blocks turn by R_vᵀ (``exp(δθ)`` on the left commutes as ``R_vᵀ·δθ``)."""
        cov = np.asarray(cov, dtype=np.float64)
        if not np.all(np.isfinite(cov)):  # an unknown covariance stays unknown (0 · inf would be NaN)
            return np.full((6, 6), np.inf)
        B = np.zeros((6, 6))
        B[:3, :3] = B[3:, 3:] = self.R_v.T
        return B @ cov @ B.T


def look_at_rotation(direction: np.ndarray) -> np.ndarray:
    """The smallest rotation R with ``R·d/‖d‖ = (0, 0, 1)`` (no roll about the new axis)."""
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    n = np.linalg.norm(d)
    if not np.isfinite(n) or n <= 0:
        raise ValueError(f"direction: expected a finite non-zero vector, found {d.tolist()}")
    a = d / n
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(a, z)
    s, c = np.linalg.norm(axis), float(a @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)


def perspective_fill(fill: float, distance_d: float, reference_d: float | None, min_d: float = 1.0) -> float:
    """The fovea fill for a target ``distance_d`` diameters away, shrunk for perspective nearer than
    ``reference_d``: a near target's nearest corners lie closer than its centre, so its box spans more
    than ``fill`` of the view (by Z / (Z − d/2)); the returned fill keeps the nearest-corner size
    f·(d/2)/(Z − d/2) what it is at ``reference_d``: fill·(1 − d/2Z) / (1 − d/2Z_ref), Z at least
    ``min_d``. ``reference_d`` None: ``fill`` unchanged. Shared by the runtime's fovea and training's."""
    if reference_d is None:
        return float(fill)
    z = max(float(distance_d), float(min_d))
    return float(fill) * min(1.0, (1.0 - 0.5 / z) / (1.0 - 0.5 / float(reference_d)))


def virtual_camera(
    target_t: np.ndarray, diameter: float, size_wh: tuple[int, int], fill: float
) -> VirtualCamera:
    """The fovea camera for a target estimated at ``target_t`` (sensor frame, the units of
    ``diameter``): its axis through the target's origin and a focal length that makes the target's
    diameter span ``fill`` of the image width at that distance, ``f_v = fill·w·‖t‖/d``."""
    if not 0.0 < fill <= 4.0:
        raise ValueError(f"fill: expected a fraction of the image in (0, 4], found {fill}")
    t = np.asarray(target_t, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(t)) or t[2] <= 0:
        raise ValueError(f"target_t: expected a finite point in front of the camera, found {t.tolist()}")
    w, h = (int(v) for v in size_wh)
    f = fill * w * float(np.linalg.norm(t)) / float(diameter)
    K_v = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
    return VirtualCamera(look_at_rotation(t), K_v, (w, h))
