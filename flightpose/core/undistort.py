"""From a distorted camera to the pinhole camera with the same K, and back: images and points (OpenCV).

A frame from a lens with distortion (:class:`flightpose.core.distortion.Distortion`) is remapped once,
right after it is decoded, to the pinhole camera with the same K and size: for every pinhole pixel its
position in the distorted frame (``cv2.initUndistortRectifyMap``, ``cv2.fisheye.initUndistortRectifyMap``),
sampled bilinearly (``cv2.remap``). The tables are built once per camera, cached by (K, distortion, size).
Everything downstream (the warps, the network, PnP, the refinement, the filter) then sees a pinhole frame
with K, so a pose and its covariance mean what they mean for a pinhole camera.

Pixel coordinates here are pixel-edge, as every K of this project (pixel k covers [k, k+1)); OpenCV's
camera functions put pixel centres at integers, so K goes to them with cx, cy − 0.5 and points ± 0.5.

Where a model folds back (its radial map stops growing: k1 = −0.25 alone does at r = 1.15, 700 px from
the centre of the 100° SwissCube camera), the pinhole pixels from the fold outwards see no ray the model
maps one to one; they are filled with :data:`~flightpose.core.camera.BORDER_GRAY`, as pixels from outside
the sensor are.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from flightpose.core.camera import BORDER_GRAY
from flightpose.core.distortion import Distortion

#: OpenCV's iterative point undistortion: at most 100 steps, to 1e-12 in normalised units (near a fold it
#: stops short; :func:`undistort_pixels` finishes with Newton steps).
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def opencv_K(K: np.ndarray) -> np.ndarray:
    """K in OpenCV's pixel-centre convention (cx, cy − 0.5) from this project's pixel-edge K."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def _coefficients(distortion: Distortion) -> np.ndarray:
    return np.asarray(distortion.coefficients, np.float64).reshape(-1, 1)


def remap_tables(
    K: np.ndarray, distortion: Distortion, size_wh: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """(map_x, map_y), float32 (H, W): for each pixel of the pinhole image with ``K`` of ``size_wh``, its
    position in the distorted image (pixel centres at integers, cv2.remap's); −1 where no ray reaches it
    one to one (past a fold). Built once per camera (cached, read-only)."""
    K = np.asarray(K, np.float64)
    return _tables(tuple(K.ravel().tolist()), distortion, (int(size_wh[0]), int(size_wh[1])))


@lru_cache(maxsize=8)
def _tables(K_key: tuple, distortion: Distortion, size_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    K_cv = opencv_K(np.asarray(K_key).reshape(3, 3))
    D = _coefficients(distortion)
    if distortion.model == "fisheye":
        map_x, map_y = cv2.fisheye.initUndistortRectifyMap(K_cv, D, np.eye(3), K_cv, size_wh, cv2.CV_32FC1)
    else:
        map_x, map_y = cv2.initUndistortRectifyMap(K_cv, D, None, K_cv, size_wh, cv2.CV_32FC1)
    past = _past_the_fold(map_x, map_y, K_cv)
    map_x[past] = map_y[past] = -1.0
    for m in (map_x, map_y):
        m.setflags(write=False)
    return map_x, map_y


def _past_the_fold(map_x: np.ndarray, map_y: np.ndarray, K_cv: np.ndarray) -> np.ndarray:
    """The pinhole pixels at or beyond the innermost fold of the map (its Jacobian's determinant ≤ 0):
    every pixel whose normalised radius reaches the smallest radius of a folded pixel. A map that never
    folds (every calibrated lens over its image) marks none."""
    dx_dv, dx_du = np.gradient(map_x)
    dy_dv, dy_du = np.gradient(map_y)
    folded = dx_du * dy_dv - dx_dv * dy_du <= 0.0
    if not folded.any():
        return folded
    h, w = map_x.shape
    v, u = np.mgrid[0:h, 0:w]
    x = (u - K_cv[0, 2]) / K_cv[0, 0]
    y = (v - K_cv[1, 2]) / K_cv[1, 1]
    r2 = x * x + y * y
    return r2 >= r2[folded].min()


def undistort_image(
    image: np.ndarray, K: np.ndarray, distortion: Distortion, border: int = BORDER_GRAY
) -> np.ndarray:
    """``image`` from the lens ``distortion`` remapped to the pinhole camera with the same ``K`` and size
    (bilinear; ``border`` where no pixel of the frame reaches); a pinhole frame is returned as it is."""
    if distortion.is_pinhole:
        return image
    h, w = image.shape[:2]
    map_x, map_y = remap_tables(K, distortion, (w, h))
    value = (border,) * (image.shape[2] if image.ndim == 3 else 1)
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=value)


def undistort_mask(mask: np.ndarray, K: np.ndarray, distortion: Distortion) -> np.ndarray:
    """A mask of the lens ``distortion`` (uint8 or bool) remapped to the pinhole camera with the same ``K``
    (nearest: labels stay labels; 0 where no pixel of the frame reaches); a pinhole mask as it is."""
    if distortion.is_pinhole:
        return mask
    h, w = mask.shape[:2]
    map_x, map_y = remap_tables(K, distortion, (w, h))
    out = cv2.remap(mask.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    return out.astype(bool) if mask.dtype == bool else out


def distort_pixels(uv: np.ndarray, K: np.ndarray, distortion: Distortion) -> np.ndarray:
    """Pinhole pixels (N, 2) of the camera ``K`` → where the lens puts them in the distorted image (both
    pixel-edge). Fisheye: ``cv2.fisheye.distortPoints``; plumb_bob: OpenCV's formula (``cv2.projectPoints``'
    without its thin-prism and tilt terms, which no model here carries) in numpy, as ``cv2.projectPoints``
    computes its 2N × 15 Jacobian on every call from Python (1.4 s a million points against 0.05 s)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if distortion.is_pinhole or len(uv) == 0:
        return uv.copy()
    K = np.asarray(K, np.float64)
    rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T
    xy = rays[:, :2] / rays[:, 2:3]
    if distortion.model == "fisheye":
        out = cv2.fisheye.distortPoints(xy.reshape(-1, 1, 2), opencv_K(K), _coefficients(distortion))
        return out.reshape(-1, 2) + 0.5
    xy_d = plumb_bob_points(xy, distortion.coefficients)
    return np.c_[xy_d, np.ones(len(xy_d))] @ K[:2].T


def plumb_bob_points(xy: np.ndarray, coefficients) -> np.ndarray:
    """Normalised points (N, 2) through the plumb_bob model (k1 k2 p1 p2 k3 [k4 k5 k6]): OpenCV's
    ``x_d = x·(1 + k1 r² + k2 r⁴ + k3 r⁶)/(1 + k4 r² + k5 r⁴ + k6 r⁶) + 2 p1 x y + p2 (r² + 2 x²)``, and y alike."""
    k1, k2, p1, p2, k3, k4, k5, k6 = (*coefficients, 0.0, 0.0, 0.0)[:8]
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    x_d = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    y_d = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.c_[x_d, y_d]


def undistort_pixels(uv: np.ndarray, K: np.ndarray, distortion: Distortion) -> np.ndarray:
    """Distorted pixels (N, 2) → the pinhole pixels of the camera ``K`` that the lens put there (both
    pixel-edge): ``cv2.undistortPoints`` / ``cv2.fisheye.undistortPoints`` to :data:`UNDISTORT_CRITERIA`,
    then Newton steps on :func:`distort_pixels` (OpenCV's fixed-point iteration slows to a crawl near a
    fold: 4.6 px off after 100 iterations at r = 1.15 for k1 = −0.25; the steps bring it within 0.0015 px
    up to r = 1.153). A pixel no ray reaches (past a fold) comes back wherever the search stopped: check
    it with :func:`distort_pixels`."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if distortion.is_pinhole or len(uv) == 0:
        return uv.copy()
    K_cv, D = opencv_K(K), _coefficients(distortion)
    points = (uv - 0.5).reshape(-1, 1, 2)
    if distortion.model == "fisheye":
        out = cv2.fisheye.undistortPoints(points, K_cv, D, R=np.eye(3), P=K_cv, criteria=UNDISTORT_CRITERIA)
    else:
        out = cv2.undistortPoints(points, K_cv, D, R=None, P=K_cv, criteria=UNDISTORT_CRITERIA)
    return _newton(out.reshape(-1, 2) + 0.5, uv, K, distortion)


def _newton(
    p: np.ndarray, q: np.ndarray, K: np.ndarray, distortion: Distortion, steps: int = 4
) -> np.ndarray:
    """``p`` moved towards distort(p) = q by Newton steps (a finite-difference Jacobian) where it is more
    than 1e-5 px off, each step kept only where it lowers the residual."""
    h = 1e-3  # px
    f = distort_pixels(p, K, distortion) - q
    for _ in range(steps):
        off = np.flatnonzero(np.einsum("ij,ij->i", f, f) > 1e-10)
        if not len(off):
            break
        pi, fi, qi = p[off], f[off], q[off]
        fx = (distort_pixels(pi + (h, 0.0), K, distortion) - qi - fi) / h
        fy = (distort_pixels(pi + (0.0, h), K, distortion) - qi - fi) / h
        det = fx[:, 0] * fy[:, 1] - fy[:, 0] * fx[:, 1]
        det = np.where(np.abs(det) > 1e-12, det, np.inf)
        step = np.c_[fy[:, 1] * fi[:, 0] - fy[:, 0] * fi[:, 1], fx[:, 0] * fi[:, 1] - fx[:, 1] * fi[:, 0]]
        trial = pi - step / det[:, None]
        f_trial = distort_pixels(trial, K, distortion) - qi
        better = np.einsum("ij,ij->i", f_trial, f_trial) < np.einsum("ij,ij->i", fi, fi)
        p[off[better]], f[off[better]] = trial[better], f_trial[better]
    return p
