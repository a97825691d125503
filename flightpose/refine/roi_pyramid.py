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


#: the luminance weights of B, G, R (ITU-R BT.601, OpenCV's grey conversion)
LUMA_BGR = np.array([0.114, 0.587, 0.299], np.float32)
BORDER_PX = 2  # the crop's border ring whose median colour is the background's
BAND_MIN_PX = 12  # fewer band pixels than this: the band's colour is not judged (luminance is read)


def roi_pyramid(
    image: np.ndarray,
    K: np.ndarray,
    box,
    levels: list[int],
    lut: np.ndarray,
    colour: bool = False,
    background_min: float | None = None,
    band=None,
) -> dict[int, Level]:
    """The ROI ``box`` (x0, y0, x1, y1, full-resolution pixels, multiples of the coarsest scale) at each
    level: area-averaged (exact 2^l × 2^l blocks), grey, linearised. (The three channels searched apart,
    each profile's derivative projected on its edge's contrast direction, measured worse on validation
    and against the Earth: a blue ocean moved the grey rail's edge more than it separated it.) With
    ``colour``, each level also keeps the crop as delivered, area-averaged: the region term's input.
    ``background_min``: a colour frame whose background (``background_colour``) is at least this bright
    (linear luminance) is read along the colour direction from the background to the target's band
    instead (``band_contrast``); ``band(K_finest, shape_hw)`` gives the band's pixels at the finest level
    (a boolean mask: the silhouette's inner ring at the start pose)."""
    x0, y0, x1, y1 = box
    crop = image[y0:y1, x0:x1]
    out: dict[int, Level] = {}
    finest = min(levels)
    s = 1 << finest
    if s > 1:
        crop = cv2.resize(crop, ((x1 - x0) // s, (y1 - y0) // s), interpolation=cv2.INTER_AREA)
    lin = None
    if (
        background_min is not None
        and band is not None
        and crop.ndim == 3
        and min(crop.shape[:2]) > 2 * BORDER_PX
    ):
        mu = lut[background_colour(crop)]  # the median commutes with the response, channel by channel
        if float(mu @ LUMA_BGR) >= background_min:
            Kf = _level_K(K, x0, y0, s)
            inside = band(Kf, crop.shape[:2])
            if inside is not None and np.count_nonzero(inside) >= BAND_MIN_PX:
                linear = cv2.LUT(crop, lut)
                lin = band_contrast(linear, mu.astype(np.float32), np.median(linear[inside], axis=0))
    if lin is None:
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
        out[lv] = Level(current, _level_K(K, x0, y0, sc), sc, shown)
    return out


def _level_K(K: np.ndarray, x0: int, y0: int, sc: int) -> np.ndarray:
    """The camera matrix of a level's pixels: ``sc`` full-resolution pixels each, the crop at (x0, y0)."""
    return np.array(
        [[K[0, 0] / sc, 0.0, (K[0, 2] - x0) / sc], [0.0, K[1, 1] / sc, (K[1, 2] - y0) / sc], [0, 0, 1.0]]
    )


def background_colour(crop: np.ndarray) -> np.ndarray:
    """The background's colour (per channel, the crop's values) around a crop centred on the target: the
    median of its ``BORDER_PX`` border ring."""
    b = BORDER_PX
    ring = np.concatenate(
        [crop[:b].reshape(-1, 3), crop[-b:].reshape(-1, 3), crop[b:-b, :b].reshape(-1, 3)]
        + [crop[b:-b, -b:].reshape(-1, 3)]
    )
    return np.median(ring, axis=0).astype(np.intp)


def band_contrast(linear: np.ndarray, mu: np.ndarray, band: np.ndarray) -> np.ndarray:
    """Each pixel's linear colour (B, G, R) projected on the direction from the background's colour
    ``mu`` to the band's ``band``, in the luminance-weighted metric (``<x, y> = Σ_k w_k x_k y_k``): the
    background reads 0, the band its distance from it. Where the two differ in luminance only this is
    the luminance step; against the Earth a grey rail on a blue ocean, with no luminance step, keeps one
    as large as their colours differ (in luminance the rail's inner edge, a band width inward, takes the
    silhouette's place and the range comes out long), and the edge the band makes with a panel keeps
    its own sign (a distance from ``mu`` would make every edge a step up: the panel's inner edge then
    captures the silhouette's search)."""
    delta = (np.asarray(band, np.float32) - mu) * LUMA_BGR
    norm = float(np.sqrt(np.dot(delta, np.asarray(band, np.float32) - mu)))
    if not norm > 1e-6:
        return cv2.cvtColor(linear, cv2.COLOR_BGR2GRAY)
    return ((linear - mu) @ (delta / norm)).astype(np.float32)
