"""The silhouette read in colour against a bright background (flightpose.refine.roi_pyramid.band_contrast):
a grey rail on a blue ocean has no luminance step, the colour direction from the background to the band
has one, and the band's edge with a panel keeps its own sign."""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from flightpose.estimate.model import load_model
from flightpose.estimate.pipeline import Estimator
from flightpose.refine.config import RefineConfig
from flightpose.refine.refiner import Refiner
from flightpose.refine.roi_pyramid import background_colour, band_contrast, roi_pyramid
from sim_link.scene import SceneConfig, approach_sequence, render_frame
from sim_link.target import build_swisscube

OCEAN, RAIL, PANEL = (70, 47, 28), (50, 49, 51), (25, 18, 12)  # BGR as the demo's frames show them
ROOT = Path(__file__).resolve().parents[1]
LUT = ((np.arange(256) / 255.0) ** 2.2).astype(np.float32)  # a camera response: sRGB-like


@pytest.fixture(scope="module")
def refiner() -> Refiner:
    """The shipped artifact's refiner (its edge model, bias tables and settings)."""
    return Estimator(load_model(str(ROOT / "models" / "cube.onnx"), threads=1)).refiner


def _square(background=OCEAN, size: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A ``size``² frame: ``background`` around a square target over rows and columns 10-29, its rail four
    pixels wide around a panel; and the target's filled projection (uint8)."""
    image = np.empty((size, size, 3), np.uint8)
    image[:], image[10:30, 10:30], image[14:26, 14:26] = background, RAIL, PANEL
    mask = np.zeros((size, size), np.uint8)
    mask[10:30, 10:30] = 1
    return image, mask


def test_a_grey_rail_on_a_blue_ocean_steps_in_colour_and_not_in_luminance():
    image, mask = _square()
    linear = cv2.LUT(image, LUT)
    grey = cv2.LUT(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), LUT)[20]
    mu = background_colour(image, mask, LUT, 0.01)
    np.testing.assert_allclose(mu, LUT[list(OCEAN)], rtol=1e-6)  # the border's median: the ocean
    ring = (mask > 0) & (cv2.erode(mask, np.ones((3, 3), np.uint8)) == 0)
    band = band_contrast(linear, mu, np.median(linear[ring], axis=0))[20]
    outer, inner = band[10] - band[9], band[14] - band[13]
    assert outer > 2 * abs(grey[10] - grey[9])  # luminance barely steps at the silhouette ...
    assert abs(grey[14] - grey[13]) > 3 * abs(grey[10] - grey[9])  # ... its inner edge does
    assert np.allclose(band[:10], 0.0, atol=1e-6) and outer > 0  # the background reads 0, the band above
    assert inner < 0  # the band's edge with the panel keeps the other sign: it cannot take the outer's place
    with pytest.raises(ValueError, match="band colour"):
        band_contrast(linear, linear[20, 11], linear[20, 11])


def test_the_background_is_judged_one_bright_colour_away_from_the_target():
    image, mask = _square()
    assert background_colour(image, mask, LUT, 0.5) is None  # darker than asked
    space, _ = _square(background=(2, 2, 2))
    assert background_colour(space, mask, LUT, 0.01) is None  # black space
    cut = space.copy()
    cut[:, :12] = RAIL  # the target cut by the frame's edge: its pixels in the border are not the background
    big = mask.copy()
    big[:, :30] = 1
    assert background_colour(cut, big, LUT, 0.01) is None
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)  # a grey frame: one channel judged alike
    np.testing.assert_allclose(background_colour(grey, mask, LUT, 0.01), LUT[[int(grey[0, 0])]], rtol=1e-6)
    few = np.ones_like(mask)  # nothing of the border left clear of the target
    assert background_colour(image, few, LUT, 0.01) is None


def test_the_pyramid_reads_colour_only_against_a_bright_background():
    size = 44
    K = np.array([[100.0, 0, 24], [0, 100.0, 24], [0, 0, 1]])
    box = (4, 0, 44, 40)  # the crop 4 pixels in: the silhouette drawn in the crop's own pixels
    space, mask = _square(background=(2, 2, 2), size=size)
    seen = []

    def silhouette(Kf, shape):
        seen.append((Kf.copy(), shape))
        return mask[0:40, 4:44]

    plain = roi_pyramid(space, K, box, [0], LUT)[0].image
    got = roi_pyramid(space, K, box, [0], LUT, background_min=0.01, silhouette=silhouette)[0].image
    np.testing.assert_array_equal(got, plain)  # black space: luminance, as before
    np.testing.assert_allclose(seen[0][0][:2, 2], [20.0, 24.0])
    assert seen[0][1] == (40, 40)
    ocean, _ = _square(size=size)
    grey = roi_pyramid(ocean, K, box, [0], LUT)[0].image
    read = roi_pyramid(ocean, K, box, [0], LUT, background_min=0.01, silhouette=silhouette)[0].image
    assert read[20, 6] - read[20, 5] > 2 * abs(grey[20, 6] - grey[20, 5])  # the silhouette at column 10
    got = roi_pyramid(ocean, K, box, [0], LUT, background_min=0.01)[0].image
    np.testing.assert_array_equal(got, grey)  # no silhouette to judge the band by
    got = roi_pyramid(ocean, K, box, [0], LUT, background_min=0.5, silhouette=silhouette)[0].image
    np.testing.assert_array_equal(got, grey)  # a threshold above the ocean's brightness
    tiny = np.zeros((40, 40), np.uint8)
    tiny[20, 10:12] = 1  # too few band pixels to judge its colour
    got = roi_pyramid(ocean, K, box, [0], LUT, background_min=0.01, silhouette=lambda *_: tiny)[0].image
    np.testing.assert_array_equal(got, grey)
    cloud, _ = _square(background=RAIL, size=size)  # a cloud the rail's colour: no direction, luminance
    got = roi_pyramid(cloud, K, box, [0], LUT, background_min=0.01, silhouette=silhouette)[0].image
    np.testing.assert_array_equal(got, roi_pyramid(cloud, K, box, [0], LUT)[0].image)
    pyramid = roi_pyramid(ocean, K, box, [0, 1], LUT, background_min=0.01, silhouette=silhouette)
    assert pyramid[1].image.shape == (20, 20)  # the coarser level averages the colour reading
    np.testing.assert_allclose(pyramid[1].image[10, 2], read[20:22, 4:6].mean(), rtol=1e-5)


def _demo_frame(index: int):
    config = SceneConfig().with_size(1024)
    for i, state in enumerate(approach_sequence(60, seed=0, config=config)):  # the demo's 60 frames
        if i == index:
            return render_frame(state, config, build_swisscube())
    raise AssertionError(index)


def test_the_demo_frame_with_the_ocean_behind_the_rails_fits_its_range(refiner):
    """The demo's approach at 6.9 d, the Earth behind the target: from the true pose 2 % too far, read in
    luminance the fit ends ~4.5 % too far (the rails' inner edges taken for the silhouette), in colour
    within 1 %."""
    f = _demo_frame(21)
    R, t = np.asarray(f.R, np.float64), np.asarray(f.t_mm, np.float64)
    assert refiner.wants_colour(f.image, f.K, R, t)
    assert refiner.wants_colour(cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY), f.K, R, t)  # a grey decode too

    def range_error(r: Refiner, start: float = 1.02) -> float:
        got = r.refine(f.image, f.K, R, t * start, None, restarts=False)
        return float(np.linalg.norm(got.t) / np.linalg.norm(t) - 1.0)

    assert abs(range_error(refiner)) < 0.01
    assert abs(range_error(refiner, 0.98)) < 0.01  # started too near: the band judged partly outside
    luminance = copy.copy(refiner)
    luminance.config = replace(refiner.config, colour_background_min=None)
    assert not luminance.wants_colour(f.image, f.K, R, t)
    assert range_error(luminance) > 0.02


def test_black_space_is_read_in_luminance(refiner):
    f = _demo_frame(21)
    R, t = np.asarray(f.R, np.float64), np.asarray(f.t_mm, np.float64)
    assert not refiner.wants_colour(np.zeros_like(f.image), f.K, R, t)
    assert not refiner.wants_colour(np.full_like(f.image, 3), f.K, R, t)
    assert RefineConfig().colour_background_min == 0.01
