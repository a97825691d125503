"""The region term of the refinement: which side of each search line looks like the target.

The edge search (``flightpose.refine.edge_search``) finds steps of brightness; in front of the Earth a
step is not always the silhouette. The target's aluminium rails frame every face, and where the Earth
behind them is about as bright as the rail, the strongest step along a line is the rail's inner edge
(rail → dark panel), a band's width inside the silhouette; where the Earth's limb runs just outside
the target, it is the limb. Both pull the fit off by pixels — in range, at far, by several percent.

The appearance of the frame tells them apart, as the region-based trackers do (PWP3D, RBOT, SRT3D's
correspondence lines): per frame and pyramid level, a colour histogram of the target (the filled
projection of the mesh at the current pose, eroded) and one of its local background (a ring around
it) give each pixel's log-odds of being target, ``log p(c | target) − log p(c | background)``.
Along a search line (inward to outward), the silhouette at offset ``s`` means target before ``s`` and
background after it; its log-likelihood, up to a constant, is the cumulative log-odds of the samples
before ``s``. A candidate edge's weight is that likelihood against the line's best, tempered for the
correlation of neighbouring samples (``RefineConfig.region_temperature``): an edge with the rail
still outside it, or the black space between the target and the limb inside it, weighs less than
the silhouette, whatever their contrast. Where the histograms do not tell the target from its
background (a grey rail on grey clouds), the log-odds are near zero and the weights flat: the edges
decide alone, as before.

The histograms use the level's colour image (8 levels a channel, 512 bins; a mono frame: 32 grey
levels), are built once per level from the pose the level starts at, and are smoothed by one count a
bin. The log-odds are clipped (``RefineConfig.region_clip``) so that no single odd pixel decides a
line.

The same statistics judge between two fits of one frame (``silhouette_vote``): where two poses score
alike on their edges — a box near face-on with a side as dark as the Earth behind it fits its edges as
well turned a few degrees at a longer range, that side left out — the pixels the two silhouettes dispute
tell which one the frame shows, the target's and the background's statistics taken where both poses
agree. The stream loop asks it when a detection and the track's own fit of a frame disagree
(``flightpose.loop.flight_loop``).
"""

from __future__ import annotations

import cv2
import numpy as np

from flightpose.refine.edge_kernels import line_weights, region_histograms

__all__ = ["RegionModel", "silhouette_vote"]

#: bins a channel: colour frames 8 (512 bins), grey frames 32
COLOUR_SHIFT = 5
GREY_SHIFT = 3


def _bin_index(image: np.ndarray) -> np.ndarray:
    """Each pixel's histogram bin (same shape as the image's first two axes), int64."""
    if image.ndim == 2:
        return (image >> GREY_SHIFT).astype(np.int64)
    q = (image >> COLOUR_SHIFT).astype(np.int64)
    bits = 8 - COLOUR_SHIFT
    return (q[..., 0] << (2 * bits)) | (q[..., 1] << bits) | q[..., 2]


def _kernel_frame(colour: np.ndarray) -> tuple[np.ndarray, bool, int]:
    """``colour`` as the region kernels read it (``edge_kernels``): (H, W, channels), whether grey, and
    the bits a channel's bin drops."""
    if colour.ndim == 2:
        return colour[..., None], True, GREY_SHIFT
    return colour, False, COLOUR_SHIFT


def _n_bins(image: np.ndarray) -> int:
    return (256 >> GREY_SHIFT) if image.ndim == 2 else (256 >> COLOUR_SHIFT) ** 3


class RegionModel:
    """The target's and its local background's colour statistics on one pyramid level: per bin, the
    log-odds of a pixel being target."""

    def __init__(self, log_odds: np.ndarray, fg_px: int, bg_px: int):
        self.log_odds = log_odds.astype(np.float32)
        self.fg_px, self.bg_px = fg_px, bg_px

    @classmethod
    def build(
        cls,
        colour: np.ndarray,
        mask: np.ndarray,
        ring_px: int,
        clip: float,
        min_px: int = 32,
        around: np.ndarray | None = None,
    ) -> RegionModel | None:
        """From the level's ``colour`` image (uint8, BGR or grey) and the mesh's filled projection
        ``mask`` at the level's start pose: the target's pixels (the mask eroded by 2 px, away from the
        blurred silhouette) against the ring from 3 to ``ring_px`` px outside it (outside ``around``
        where given: a mask holding ``mask``); None when either holds fewer than ``min_px`` pixels."""
        k3 = np.ones((3, 3), np.uint8)
        inner = cv2.erode(mask, k3, iterations=2)
        outer = mask if around is None else around
        near = cv2.dilate(outer, k3, iterations=3)
        size = 2 * int(ring_px) + 1
        far = cv2.dilate(outer, cv2.getStructuringElement(cv2.MORPH_RECT, (size, size)))
        ring = far.astype(bool) & ~near.astype(bool)
        fg = inner.astype(bool)
        n_fg, n_bg = int(fg.sum()), int(ring.sum())
        if n_fg < min_px or n_bg < min_px:
            return None
        n = _n_bins(colour)
        # the bins' counts in one pass (edge_kernels; np.bincount's counts)
        frame, grey, shift = _kernel_frame(colour)
        hf, hb = region_histograms(frame, grey, fg, ring, shift, n)
        pf = (hf + 1.0) / (n_fg + n)
        pb = (hb + 1.0) / (n_bg + n)
        return cls(np.clip(np.log(pf) - np.log(pb), -clip, clip), n_fg, n_bg)

    def profiles(self, colour: np.ndarray, p: np.ndarray, n: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """(N, M) the log-odds of the colour sampled (nearest pixel) at ``p + s·n`` for s in ``offsets``
        (pixel-edge coordinates, as ``edge_search.profiles``)."""
        pos = p[:, None, :] + offsets[None, :, None] * n[:, None, :]
        h, w = colour.shape[:2]
        x = np.clip(np.floor(pos[..., 0]).astype(np.int64), 0, w - 1)
        y = np.clip(np.floor(pos[..., 1]).astype(np.int64), 0, h - 1)
        return self.log_odds[_bin_index(colour[y, x])]

    def line_weights(
        self, colour: np.ndarray, p: np.ndarray, n: np.ndarray, offsets: np.ndarray, temperature
    ):
        """``contour_weights(self.profiles(colour, p, n, offsets), temperature)``, compiled
        (``flightpose.refine.edge_kernels.line_weights``): what the refinement reads every iteration."""
        if colour.dtype != np.uint8 or not (colour.ndim == 2 or (colour.ndim == 3 and colour.shape[2] == 3)):
            raise ValueError(
                f"colour: expected uint8 (H, W) or (H, W, 3), found {colour.dtype} {colour.shape}"
            )
        if len(self.log_odds) != _n_bins(colour):  # the kernel indexes the table unchecked
            raise ValueError(
                f"colour: expected the {len(self.log_odds)}-bin model's kind of frame, found {colour.shape}"
            )
        frame, grey, shift = _kernel_frame(colour)
        f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
        return line_weights(frame, grey, f64(p), f64(n), offsets, self.log_odds, shift, float(temperature))


def contour_weights(log_odds: np.ndarray, temperature: float) -> np.ndarray:
    """(N, M − 2) per line and derivative sample (the edge search's offsets ``s[1:-1]``), the weight of
    the silhouette lying there: ``exp((ℓ(s) − max ℓ) / temperature)``, ``ℓ(s)`` the cumulative
    log-odds of the line's samples before ``s`` (target inside, background outside)."""
    cum = np.cumsum(log_odds, axis=1, dtype=np.float64)[:, :-2]
    return np.exp((cum - cum.max(axis=1, keepdims=True)) / float(temperature))


def silhouette_vote(
    features,
    image: np.ndarray,
    K: np.ndarray,
    pose_a,
    pose_b,
    ring_px: int = 12,
    clip: float = 3.0,
    min_px: int = 32,
) -> tuple[float, int] | None:
    """Which of two poses of the target the frame's appearance supports, as the region-based trackers'
    energy judges a silhouette: (the mean log-odds advantage of ``pose_b`` over ``pose_a`` per pixel the two
    silhouettes dispute, those pixels), positive where ``pose_b``'s silhouette explains the frame better.

    The appearance is shared, so neither pose votes with statistics of its own making: the target's from the
    pixels both silhouettes cover (eroded by 2 px), the background's from a ring 3 to ``ring_px`` px outside
    both; each disputed pixel (inside one silhouette only) adds its log-odds of being target (clipped at
    ``clip``) to the pose that covers it. A box seen nearly face-on fits its edges as well turned a few
    degrees at a longer range, the side that shows it dark against the Earth left out: its edges score
    alike, but that side's pixels look like the target, not the Earth. ``features``: the refinement's
    ``SilhouetteFeatures``; poses (R, t) model → camera, mm; ``image`` the frame (BGR or grey uint8) of
    camera ``K``. None where either pose puts a vertex behind the camera (or is not finite), the two
    silhouettes fall outside the frame or dispute no pixel, or either statistic holds fewer than ``min_px``
    pixels (nothing to judge)."""
    K = np.asarray(K, np.float64).reshape(3, 3)
    h, w = image.shape[:2]
    uvs = []
    for R, t in (pose_a, pose_b):
        Xc = features.model.vertices @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(3)
        if not np.all(Xc[:, 2] > 1e-6):  # a pose behind the camera (or NaN) projects no silhouette
            return None
        uvs.append(Xc[:, :2] / Xc[:, 2:3] * np.diag(K)[:2] + K[:2, 2])
    pad = int(ring_px) + 4
    lo = np.floor(np.minimum(uvs[0].min(0), uvs[1].min(0))).astype(int) - pad
    hi = np.ceil(np.maximum(uvs[0].max(0), uvs[1].max(0))).astype(int) + pad
    x0, y0 = np.clip(lo, 0, [w, h])
    x1, y1 = np.clip(hi, 0, [w, h])
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    shape = (int(y1 - y0), int(x1 - x0))
    a, b = (features.mask(uv - [x0, y0], shape).astype(bool) for uv in uvs)
    disputed_a, disputed_b = a & ~b, b & ~a
    n_disputed = int(disputed_a.sum() + disputed_b.sum())
    if n_disputed == 0:
        return None
    crop = np.ascontiguousarray(image[y0:y1, x0:x1])
    both, union = (a & b).astype(np.uint8), (a | b).astype(np.uint8)
    model = RegionModel.build(crop, both, ring_px, clip, min_px, around=union)
    if model is None:
        return None
    lo_px = model.log_odds[_bin_index(crop)].astype(np.float64)
    advantage = float(lo_px[disputed_b].sum() - lo_px[disputed_a].sum())
    return advantage / n_disputed, n_disputed
