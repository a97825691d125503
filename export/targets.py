"""Training targets by ensemble-aware sampling (docs/method.md, "Training"; paper eq. 1–2).

For each object instance: S = object_size(projected corners); N_k = level_quotas(S) over the
network's levels (the runtime's implementation, shared with fusion). Candidates at level k are the
cells whose centre pixel lies in the instance's visible mask; N_k of them are drawn at random as
positives, the other in-mask cells are ignored, and every cell outside all masks is background.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from flightpose.core.geometry import NUM_KEYPOINTS
from flightpose.core.grid import level_grid
from flightpose.estimate.fusion import FusionConfig
from flightpose.estimate.quotas import level_quotas, object_size

IGNORE = -1
BACKGROUND = 0


@dataclass(frozen=True)
class Instance:
    """One object in an internal-camera image."""

    class_index: int  # 0..C-1
    mask: np.ndarray  # (H, W) bool, visible pixels
    corners_px: np.ndarray  # (8, 2) projected corners, internal pixels
    corners_cam: np.ndarray  # (8, 3) camera-frame corners R·p + t, mm


def centre_pixels(input_size: tuple[int, int], stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row and column of each cell centre's pixel, and whether it falls inside the image."""
    w, h = input_size
    rows, cols = level_grid(input_size, stride)
    y = np.repeat(np.arange(rows) * stride + stride // 2, cols)
    x = np.tile(np.arange(cols) * stride + stride // 2, rows)
    inside = (x < w) & (y < h)
    return np.minimum(y, h - 1), np.minimum(x, w - 1), inside


def assign_targets(
    instances: Sequence[Instance],
    input_size: tuple[int, int],
    strides: Sequence[int],
    reference_sizes: Sequence[float],
    rng: np.random.Generator,
    alpha: float = FusionConfig().alpha,
    lam: float = FusionConfig().lam,
) -> dict[str, np.ndarray]:
    """Dense per-cell targets over all levels concatenated (level order, then row-major cells).

    Returns ``labels`` (N,) int64 (−1 ignore, 0 background, c+1 positive of class c),
    ``corners_cam`` (N, 8, 3) float32 and ``corners_px`` (N, 8, 2) float32 (zero off positives).
    """
    grids = [centre_pixels(input_size, s) for s in strides]
    counts = [len(g[0]) for g in grids]
    offsets = np.concatenate([[0], np.cumsum(counts)])
    n = int(offsets[-1])
    labels = np.zeros(n, np.int64)
    corners_cam = np.zeros((n, NUM_KEYPOINTS, 3), np.float32)
    corners_px = np.zeros((n, NUM_KEYPOINTS, 2), np.float32)
    positives = []
    for inst in instances:
        quotas = level_quotas(object_size(inst.corners_px), reference_sizes, alpha, lam)
        chosen = []
        for k, (yy, xx, inside) in enumerate(grids):
            in_mask = np.flatnonzero(inside & inst.mask[yy, xx]) + offsets[k]
            labels[in_mask] = IGNORE
            if quotas[k] > 0 and len(in_mask):
                chosen.append(rng.choice(in_mask, size=min(int(quotas[k]), len(in_mask)), replace=False))
        if chosen:
            positives.append((inst, np.concatenate(chosen)))
    for inst, idx in positives:  # after every mask is marked, so no positive is overwritten
        labels[idx] = inst.class_index + 1
        corners_cam[idx] = inst.corners_cam
        corners_px[idx] = inst.corners_px
    return {"labels": labels, "corners_cam": corners_cam, "corners_px": corners_px}


def positives_per_level(labels: np.ndarray, input_size: tuple[int, int], strides: Sequence[int]) -> list[int]:
    """How many positive cells each level got (for tests and logs)."""
    counts = [len(centre_pixels(input_size, s)[0]) for s in strides]
    splits = np.split(np.asarray(labels), np.cumsum(counts)[:-1])
    return [int((part > 0).sum()) for part in splits]
