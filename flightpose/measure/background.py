"""The sky behind the target in a frame: black space, the Earth, or the Earth's limb across it.

A frame is classed by a ring of pixels around its true visible mask: the pixels whose distance to the
mask is in (gap, gap + width], both a fraction of the target's size s (the diagonal of the mask's box,
in pixels) with a floor in pixels, so the target's own light that the optics blur spreads past its
edge stays out of the ring. A ring pixel is lit where the frame's grey level exceeds ``lit_level``;
the frame's class is that of the ring's lit fraction f:

    black   f < black_below                        the space behind the target (or the Earth's night side)
    limb    black_below <= f < earth_from          the ring part lit, part dark: an edge of the Earth behind
    earth   f >= earth_from                        the ring mostly lit: the Earth's day side behind

The defaults (``RingConfig``): gap max(2 px, 0.03 s), width max(4 px, 0.08 s), lit above grey 20 of
255, black below 10 % lit, earth from 90 % lit. The grey level is chosen from the synthetic frames
(``flightpose synth``, 1024², the default sensor): around targets against space nine of ten ring
pixels (sensor noise, faint stars) are at most grey 10 and at most 0.3 % of a ring is above 20, while
nine of ten ring pixels of the Earth's day side are above grey 30. A ring lit by the Sun's glare
rather than the Earth counts as earth too: the class says what the ring shows, not why. The class is
a property of the frame and its truth, not of the estimate, so it splits every pose stream of a set
(raw, tracked) alike. ``background_table`` is the ADD accuracy per class and depth bin, the depth bins
those of the whole set (``flightpose.measure.scoring.depth_labels``), so near / medium / far mean the
same depths in every class.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import cv2
import numpy as np

from flightpose.bop.layout import BopFormatError
from flightpose.bop.reader import read_image
from flightpose.measure import metrics
from flightpose.measure.scoring import column, depth_labels

BACKGROUNDS = ("black", "limb", "earth")
#: The class of a frame whose ring could not be read: no mask file, an empty mask, no ring in the image.
UNKNOWN = "unknown"


@dataclass(frozen=True)
class RingConfig:
    """The ring around the mask and the thresholds of the classes (module docstring)."""

    gap: float = 0.03  # of the target's size s, between the mask and the ring
    width: float = 0.08  # of s, the ring's width
    min_gap_px: float = 2.0
    min_width_px: float = 4.0
    lit_level: int = 20  # 8-bit grey level above which a ring pixel is lit
    black_below: float = 0.1  # lit fraction below which the space is behind the target
    earth_from: float = 0.9  # lit fraction from which the Earth is behind the target


class Background(NamedTuple):
    """A frame's class (``BACKGROUNDS`` or ``UNKNOWN``), its ring's lit fraction and pixel count."""

    label: str
    lit_fraction: float | None
    ring_px: int


def target_size_px(mask: np.ndarray) -> float:
    """The diagonal of the visible mask's box, pixels (0 for an empty mask)."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return 0.0
    return float(np.hypot(np.ptp(xs) + 1, np.ptp(ys) + 1))


def background_ring(mask: np.ndarray, config: RingConfig = RingConfig()) -> np.ndarray:
    """The ring (bool, the mask's shape) of the pixels at a distance in (gap, gap + width] from ``mask``."""
    mask = np.asarray(mask, bool)
    s = target_size_px(mask)
    if s == 0.0:
        return np.zeros(mask.shape, bool)
    gap = max(config.min_gap_px, config.gap * s)
    width = max(config.min_width_px, config.width * s)
    distance = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return (distance > gap) & (distance <= gap + width)


def classify_background(image: np.ndarray, mask: np.ndarray, config: RingConfig = RingConfig()) -> Background:
    """The sky behind the target in ``image`` (8-bit grey (H, W) or BGR (H, W, 3)) around its true
    visible ``mask`` (bool (H, W)): black, limb or earth by the ring's lit fraction."""
    image = np.asarray(image)
    if image.shape[:2] != np.shape(mask):
        raise ValueError(
            f"classify_background: image {image.shape[:2]} and mask {np.shape(mask)} differ in size"
        )
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    ring = background_ring(mask, config)
    n = int(ring.sum())
    if n == 0:
        return Background(UNKNOWN, None, 0)
    lit = float((grey[ring] > config.lit_level).mean())
    label = "black" if lit < config.black_below else ("earth" if lit >= config.earth_from else "limb")
    return Background(label, lit, n)


def classify_record(rec, config: RingConfig = RingConfig()) -> Background:
    """``classify_background`` of a BOP record: its image file (read grey, as stored: a lens's frame
    and its mask are both the lens's) and its mask_visib; UNKNOWN where either cannot be read."""
    image = read_image(rec.image_path, getattr(rec, "bit_depth", 8), grey=True)
    try:
        mask = rec.load_mask()
    except BopFormatError:  # BopMissingFileError included: a set without masks
        return Background(UNKNOWN, None, 0)
    if image is None or image.shape != mask.shape:
        return Background(UNKNOWN, None, 0)
    return classify_background(image, mask, config)


def label_frames(frames: list[dict], backgrounds: Sequence[Background]) -> None:
    """Add each frame's "background" and "ring_lit_fraction" to its per-frame record (in place)."""
    for f, b in zip(frames, backgrounds, strict=True):
        f["background"] = b.label
        f["ring_lit_fraction"] = b.lit_fraction


def background_table(
    frames: list[dict], diameter: float, depth_bins: str = "thirds", config: RingConfig = RingConfig()
) -> dict[str, Any]:
    """ADD accuracy per background class (``frames`` labelled by ``label_frames``): {class: {"n",
    "n_per_bin", "add_0.05d" ... "add_0.5d": {near, medium, far, all}}} for every class of
    ``BACKGROUNDS``, "unknown": the frames no class was given, and "ring": ``config``, the settings that
    classed them. The depth bins are those of all ``frames`` (``depth_labels``), whichever class a frame
    is in."""
    labels, _ = depth_labels(frames, diameter, depth_bins)
    add_d = column(frames, "add_mm", diameter)
    classes = np.array([f.get("background", UNKNOWN) for f in frames], dtype=object)
    table: dict[str, Any] = {}
    for name in BACKGROUNDS:
        sel = classes == name
        row = metrics.binned_accuracy(add_d[sel], labels[sel], metrics.ADD_THRESHOLDS_D, "add_{:g}d")
        n_bins = {b: int((labels[sel] == i).sum()) for i, b in enumerate(metrics.DEPTH_BIN_NAMES)}
        table[name] = {"n": int(sel.sum()), "n_per_bin": n_bins, **row}
    table[UNKNOWN] = int((classes == UNKNOWN).sum())
    table["ring"] = asdict(config)
    return table
