"""The region of interest's image pyramid: what model-based refinement (``flightpose.refine.refiner``) reads.

Per frame the refinement crops the target's region of interest from the full-resolution frame and
builds its levels once: 2×2 area averages (exact in pixel-edge coordinates: level ``l``'s pixel k
covers full-resolution pixels [k·2^l, (k+1)·2^l)), grey, linearised by the camera's response (so
the optics blur is a symmetric kernel and a blurred step peaks at the edge), each with the camera
matrix of its pixels. Against a background as bright as the Earth's a colour frame's levels are its
linear colour projected on the direction from the background's colour to the target's band's
(``band_contrast``) instead of its luminance.
"""

from __future__ import annotations

import cv2
import numpy as np


class Level:
    """One pyramid level of the region of interest: linearised grey (or band contrast); its K."""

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
CLEAR_PX = 3  # ... less its pixels this near the silhouette (a target cut by the frame's edge)
BORDER_MIN_PX = 16  # fewer background pixels than this: the background is not judged (luminance is read)
BAND_MIN_PX = 12  # fewer band pixels than this: the band's colour is not judged (luminance is read)
#: the band differs from the background by at least this × the background's luminance, or there is no
#: direction to read along (the band the background's colour, a start far enough off that the inner ring
#: lies on the background: luminance then). The demo's grey rail on the ocean reads 0.15-0.23 from the
#: true pose, 0.08 from a start 2 % too near; validation (`trackval`, the loop) 95.2 at 0.001 and 0.01,
#: 94.5 at 0.05
BAND_CONTRAST_MIN = 0.01
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))  # the inner ring's erosion
_CLEAR = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * CLEAR_PX + 1,) * 2)  # the border's clearance


def roi_pyramid(
    image: np.ndarray,
    K: np.ndarray,
    box,
    levels: list[int],
    lut: np.ndarray,
    colour: bool = False,
    background_min: float | None = None,
    silhouette=None,
) -> dict[int, Level]:
    """The ROI ``box`` (x0, y0, x1, y1, full-resolution pixels, multiples of the coarsest scale) at each
    level: area-averaged (exact 2^l × 2^l blocks), grey, linearised (against the Earth: ``background_min``).
    (The three channels searched apart,
    each profile's derivative projected on its edge's contrast direction, measured worse on validation
    and against the Earth: a blue ocean moved the grey rail's edge more than it separated it.) With
    ``colour``, each level also keeps the crop as delivered, area-averaged: the region term's input.
    ``background_min``: a colour frame whose background (``background_colour``: at least this bright in
    linear luminance) is read along the colour direction from the background to the
    target's band instead (``band_contrast``); ``silhouette(K_finest, shape_hw)`` gives the target's
    filled projection at the start pose on the finest level (uint8), whose inner ring is the band."""
    x0, y0, x1, y1 = box
    crop = image[y0:y1, x0:x1]
    out: dict[int, Level] = {}
    finest = min(levels)
    s = 1 << finest
    if s > 1:
        crop = cv2.resize(crop, ((x1 - x0) // s, (y1 - y0) // s), interpolation=cv2.INTER_AREA)
    lin = None
    if background_min is not None and silhouette is not None and crop.ndim == 3:
        lin = _read_in_colour(crop, lut, background_min, silhouette(_level_K(K, x0, y0, s), crop.shape[:2]))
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


def _read_in_colour(crop: np.ndarray, lut: np.ndarray, background_min: float, mask) -> np.ndarray | None:
    """The finest level's colour ``crop`` read along the background-to-band direction, or None (read it in
    luminance): the background not at least ``background_min`` bright, or too few band pixels,
    or a band the background's colour."""
    if mask is None:
        return None
    mu = background_colour(crop, mask, lut, background_min)
    if mu is None:
        return None
    ring = (mask > 0) & (cv2.erode(mask, _CROSS) == 0)  # the silhouette's inner ring: the band
    if np.count_nonzero(ring) < BAND_MIN_PX:
        return None
    linear = cv2.LUT(crop, lut)
    band = np.median(linear[ring], axis=0).astype(np.float32)
    if _distance(band, mu) < BAND_CONTRAST_MIN * float(mu @ LUMA_BGR):
        return None
    return band_contrast(linear, mu, band)


def background_colour(crop: np.ndarray, mask: np.ndarray, lut: np.ndarray, background_min: float):
    """The background's linear colour around the target (B, G, R; a grey crop: one channel), or None
    where it is not judged bright: the median of the crop's ``BORDER_PX`` border ring, less the pixels
    within ``CLEAR_PX`` of the target's filled projection ``mask`` (the crop's shape, uint8; a target cut
    by the frame's edge reaches the border; None: the target lies clear of the border), through the camera's response ``lut``; None where fewer than
    ``BORDER_MIN_PX`` remain or the median is darker than ``background_min`` (linear luminance). (Asking
    the border to be one colour as well — 3/4 of it within half the median's luminance, against the
    Earth's limb across the crop — turned clouded ocean frames back to luminance: `trackval`'s Earth
    sequence 95.3 → 94.0 all.)"""
    h, w = crop.shape[:2]
    if min(h, w) <= 2 * BORDER_PX:
        return None
    border = np.ones((h, w), bool)
    border[BORDER_PX:-BORDER_PX, BORDER_PX:-BORDER_PX] = False
    if mask is not None:
        border &= cv2.dilate(mask, _CLEAR) == 0
    pixels = crop[border]
    if len(pixels) < BORDER_MIN_PX:
        return None
    linear = lut[pixels].astype(np.float32).reshape(len(pixels), -1)
    weights = LUMA_BGR if linear.shape[1] == 3 else np.ones(1, np.float32)
    mu = np.median(linear, axis=0).astype(np.float32)
    return mu if float(mu @ weights) >= background_min else None


def band_contrast(linear: np.ndarray, mu: np.ndarray, band: np.ndarray) -> np.ndarray:
    """Each pixel's linear colour (B, G, R) projected on the direction from the background's colour
    ``mu`` to the band's ``band``, in the luminance-weighted metric (``<x, y> = Σ_k w_k x_k y_k``): the
    background reads 0, the band its distance from it. Where the two differ in luminance only this is
    ± the luminance step; against the Earth a grey rail on a blue ocean, with no luminance step, keeps one
    as large as their colours differ (in luminance the rail's inner edge, a band width inward, takes the
    silhouette's place and the range comes out long), and the edge the band makes with a panel keeps
    its own sign (a distance from ``mu`` would make every edge a step up: the panel's inner edge then
    captures the silhouette's search)."""
    d = np.asarray(band, np.float32) - np.asarray(mu, np.float32)
    norm = _distance(band, mu)
    if not norm > 0.0:
        raise ValueError(f"band_contrast: expected a band colour other than the background's, found {band}")
    return ((linear - mu) @ (d * LUMA_BGR / norm)).astype(np.float32)


def _distance(a: np.ndarray, b: np.ndarray) -> float:
    """The distance between two linear colours (B, G, R) in the luminance-weighted metric."""
    d = np.asarray(a, np.float32) - np.asarray(b, np.float32)
    return float(np.sqrt(np.dot(d * LUMA_BGR, d)))
