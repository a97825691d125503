"""Rigid-body geometry: bounding-box keypoints, rotation parameterisations, pose algebra.

Conventions: ``R`` maps model to camera (``X_cam = R X_model + t``, BOP's cam_R_m2c); quaternions
are (w, x, y, z), Hamilton, scalar first, with w ≥ 0 (one representative of ±q).
"""

from __future__ import annotations

import numpy as np

#: The keypoints are the corners of the object's 3D bounding box (the paper's), or those corners moved towards the
#: box centre (training's keypoint_scale); an artifact carries its own in its metadata.
NUM_KEYPOINTS = 8


def bbox_corners(vertices: np.ndarray) -> np.ndarray:
    """The 8 corners of the axis-aligned 3D bounding box of ``vertices`` (N, 3).

    Corner ``i = 4·bx + 2·by + bz`` takes the minimum (b = 0) or maximum (b = 1) along each axis.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    lo, hi = v.min(axis=0), v.max(axis=0)
    corners = np.empty((NUM_KEYPOINTS, 3))
    for i in range(NUM_KEYPOINTS):
        bx, by, bz = (i >> 2) & 1, (i >> 1) & 1, i & 1
        corners[i] = [(lo, hi)[bx][0], (lo, hi)[by][1], (lo, hi)[bz][2]]
    return corners


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → unit quaternion (w, x, y, z), w ≥ 0 (Shepperd's method, stable near π)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z), normalised here, → rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rodrigues_to_matrix(rvec: np.ndarray) -> np.ndarray:
    """Axis-angle vector (radians) → rotation matrix."""
    import cv2  # on first use: the wire's pose fields import this module, and a wire client loads no OpenCV

    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]


def matrix_to_rodrigues(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → axis-angle vector (3,), radians."""
    import cv2

    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].ravel()


def compose(
    R_a: np.ndarray, t_a: np.ndarray, R_b: np.ndarray, t_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The pose a∘b: first b, then a (``X ↦ R_a (R_b X + t_b) + t_a``)."""
    R_a, R_b = np.asarray(R_a, dtype=np.float64), np.asarray(R_b, dtype=np.float64)
    return R_a @ R_b, R_a @ np.asarray(t_b, dtype=np.float64).ravel() + np.asarray(
        t_a, dtype=np.float64
    ).ravel()


def invert(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse pose: ``(Rᵀ, −Rᵀ t)``."""
    R = np.asarray(R, dtype=np.float64)
    return R.T, -R.T @ np.asarray(t, dtype=np.float64).ravel()


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly on SO(3) (normalised 4-D Gaussian quaternion)."""
    q = rng.normal(size=4)
    return quaternion_to_matrix(q / np.linalg.norm(q))


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations, degrees: ``arccos((tr(R_aᵀ R_b) − 1) / 2)``."""
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
