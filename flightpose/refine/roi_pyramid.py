"""The region of interest's image pyramid: what model-based refinement (``flightpose.refine.refiner``) reads.

Per frame the refinement crops the target's region of interest from the full-resolution frame and
builds its levels once: 2×2 area averages (exact in pixel-edge coordinates: level ``l``'s pixel k
covers full-resolution pixels [k·2^l, (k+1)·2^l)), grey, linearised by the camera's response (so
the optics blur is a symmetric kernel and a blurred step peaks at the edge), each with the camera
matrix of its pixels.
"""

from __future__ import annotations

import cv2
import numpy as np


class Level:
    """One pyramid level of the region of interest: linearised grey; its K."""

    def __init__(self, image: np.ndarray, K: np.ndarray, scale: int, colour: np.ndarray | None = None):
        self.image = image
        self.K = K
        self.scale = scale  # full-resolution pixels per level pixel
        # the frame as delivered (BGR or grey uint8, area-averaged, not linearised): what the region
        # term's histograms read (flightpose.refine.region); None when not asked for
        self.colour = colour


def roi_pyramid(
    image: np.ndarray, K: np.ndarray, box, levels: list[int], lut: np.ndarray, colour: bool = False
) -> dict[int, Level]:
    """The ROI ``box`` (x0, y0, x1, y1, full-resolution pixels, multiples of the coarsest scale) at each
    level: area-averaged (exact 2^l × 2^l blocks), grey, linearised. (The three channels searched apart,
    each profile's derivative projected on its edge's contrast direction, measured worse on validation
    and against the Earth: a blue ocean moved the grey rail's edge more than it separated it.) With
    ``colour``, each level also keeps the crop as delivered, area-averaged: the region term's input."""
    x0, y0, x1, y1 = box
    crop = image[y0:y1, x0:x1]
    out: dict[int, Level] = {}
    finest = min(levels)
    s = 1 << finest
    if s > 1:
        crop = cv2.resize(crop, ((x1 - x0) // s, (y1 - y0) // s), interpolation=cv2.INTER_AREA)
    grey = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY) if crop.ndim == 3 else crop
    lin = cv2.LUT(grey, lut)
    current, level, shown = lin, finest, (crop if colour else None)
    for lv in sorted(levels):
        while level < lv:
            half = (current.shape[1] // 2, current.shape[0] // 2)
            current = cv2.resize(current, half, interpolation=cv2.INTER_AREA)
            if shown is not None:
                shown = cv2.resize(shown, half, interpolation=cv2.INTER_AREA)
            level += 1
        sc = 1 << lv
        Kl = np.array(
            [[K[0, 0] / sc, 0.0, (K[0, 2] - x0) / sc], [0.0, K[1, 1] / sc, (K[1, 2] - y0) / sc], [0, 0, 1.0]]
        )
        out[lv] = Level(current, Kl, sc, shown)
    return out
