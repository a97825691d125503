"""Training augmentation (docs/method.md, "Training").

Geometric (the paper's): shift ±10 %, scale ±10 % and in-plane rotation ±180° about the principal
point of the internal camera, composed into ONE affine warp of the image and its mask; the pose label
is re-fitted from the warped corners with EPnP (then refined by Levenberg-Marquardt).
Photometric (space imagery needs it; the authors had none): exposure, gamma, sensor noise, blur,
each switchable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from flightpose.core.camera import project, warp_image, warp_points


@dataclass(frozen=True)
class AugmentConfig:
    geometric: bool = True
    shift: float = 0.10  # fraction of the image size
    scale: float = 0.10  # relative
    rotation_deg: float = 180.0
    exposure: bool = True
    exposure_range: tuple[float, float] = (0.6, 1.6)  # gain
    gamma: bool = True
    gamma_range: tuple[float, float] = (0.7, 1.5)
    noise: bool = True
    noise_sigma_max: float = 6.0  # grey levels
    blur: bool = True
    blur_probability: float = 0.3
    blur_sigma_max: float = 1.5  # pixels
    # A monochrome camera's frame as the runtime feeds it (the grey level in all three channels), so
    # one artifact serves colour and mono sensors (the card's colour vs mono table measures both on the
    # same frames).
    grayscale_probability: float = 0.0


def random_affine(
    rng: np.random.Generator,
    size_wh: tuple[int, int],
    principal_point: tuple[float, float],
    cfg: AugmentConfig,
) -> np.ndarray:
    """M (2, 3) = shift ∘ (scale · rotation about the principal point)."""
    angle = math.radians(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg))
    s = rng.uniform(1.0 - cfg.scale, 1.0 + cfg.scale)
    shift = rng.uniform(-cfg.shift, cfg.shift, size=2) * np.asarray(size_wh, np.float64)
    c = np.asarray(principal_point, np.float64)
    A = s * np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    return np.hstack([A, (c - A @ c + shift)[:, None]])


def refit_pose(
    keypoints: np.ndarray, image_points: np.ndarray, K: np.ndarray, R0: np.ndarray, t0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The pose whose projection of ``keypoints`` best matches ``image_points``: EPnP, then LM."""
    obj = np.asarray(keypoints, np.float64).reshape(-1, 1, 3)
    img = np.asarray(image_points, np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_EPNP)
    if not ok or not np.isfinite(tvec).all() or tvec[2, 0] <= 0:
        rvec, tvec = cv2.Rodrigues(np.asarray(R0, np.float64))[0], np.asarray(t0, np.float64).reshape(3, 1)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def geometric(
    rng: np.random.Generator,
    image: np.ndarray,
    masks: np.ndarray,
    poses: list,
    keypoints: list,
    K_int: np.ndarray,
    cfg: AugmentConfig,
):
    """Warp image (H, W, 3) and label map ``masks`` (H, W) by one random affine; re-fit every pose.

    poses: list of (R, t); keypoints: per pose (8, 3). Returns (image, masks, poses).
    """
    h, w = image.shape[:2]
    M = random_affine(rng, (w, h), (K_int[0, 2], K_int[1, 2]), cfg)
    image = warp_image(image, M, (w, h))
    masks = warp_image(masks, M, (w, h), border_value=0, interpolation=cv2.INTER_NEAREST)
    new_poses = []
    for (R, t), kp in zip(poses, keypoints, strict=True):
        warped = warp_points(project(kp, R, t, K_int), M)
        new_poses.append(refit_pose(kp, warped, K_int, R, t))
    return image, masks, new_poses


def photometric(rng: np.random.Generator, image: np.ndarray, cfg: AugmentConfig) -> np.ndarray:
    """Grey conversion, exposure gain and gamma (one lookup table), Gaussian blur, additive noise."""
    if cfg.grayscale_probability > 0 and rng.random() < cfg.grayscale_probability:
        image = to_grayscale(image)
    if cfg.exposure or cfg.gamma:
        gain = rng.uniform(*cfg.exposure_range) if cfg.exposure else 1.0
        gamma = rng.uniform(*cfg.gamma_range) if cfg.gamma else 1.0
        lut = np.clip(255.0 * gain * (np.arange(256) / 255.0) ** gamma + 0.5, 0, 255).astype(np.uint8)
        image = cv2.LUT(image, lut)
    if cfg.blur and rng.random() < cfg.blur_probability:
        image = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.3, cfg.blur_sigma_max))
    if cfg.noise and cfg.noise_sigma_max > 0:
        sigma = rng.uniform(0.0, cfg.noise_sigma_max)
        noise = rng.standard_normal(image.shape, dtype=np.float32) * sigma
        image = np.clip(image.astype(np.float32) + noise, 0, 255).astype(np.uint8)
    return image


def to_grayscale(image: np.ndarray) -> np.ndarray:
    """The BT.601 luma of an RGB image, repeated in three channels (what a mono sensor's frame becomes)."""
    if image.ndim == 2 or image.shape[2] == 1:
        grey = image.reshape(image.shape[:2])
    else:
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return cv2.merge([grey, grey, grey])
