"""The refinement's region term (flightpose.refine.region): the frame's colours tell the target's side."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from flightpose.measure.metrics import add
from flightpose.refine.config import RefineConfig
from flightpose.refine.edge_model import EdgeModel
from flightpose.refine.edge_search import search_edges
from flightpose.refine.refiner import Refiner
from flightpose.refine.region import RegionModel, contour_weights, silhouette_vote
from flightpose.refine.roi_pyramid import roi_pyramid
from sim_link.scene import SceneSampler, render_frame
from sim_link.target import PLY_SUBDIVISIONS, build_swisscube
from tests.test_refine import _perturbed

D = build_swisscube().diameter
BAND_MM = 5.5
TARGET, SPACE, EARTH = (120, 120, 120), (8, 8, 8), (250, 220, 180)  # BGR: grey, black, bright cloud


@pytest.fixture(scope="module")
def refiner() -> Refiner:
    mesh = build_swisscube(PLY_SUBDIVISIONS)
    return Refiner(EdgeModel.from_mesh(mesh.vertices, mesh.faces), band_mm=BAND_MM)


def _limb_image(gap_px: int = 4):
    """A 48 × 48 colour frame: the target (grey) left of column 20, black space for ``gap_px`` columns,
    then the bright Earth; the target's mask."""
    image = np.empty((48, 48, 3), np.uint8)
    image[:, :20], image[:, 20 : 20 + gap_px], image[:, 20 + gap_px :] = TARGET, SPACE, EARTH
    mask = np.zeros((48, 48), np.uint8)
    mask[:, :20] = 1
    return image, mask


def test_the_log_odds_say_target_inside_and_background_outside():
    image, mask = _limb_image()
    model = RegionModel.build(image, mask, ring_px=10, clip=3.0)
    p = np.array([[20.0, 24.0]])
    lo = model.profiles(image, p, np.array([[1.0, 0.0]]), np.arange(-6.0, 7.0))[0]
    assert np.all(lo[:6] > 2.0)  # the target's grey
    assert np.all(lo[6:] < -2.0)  # black space and the Earth, both in the ring
    assert RegionModel.build(image, np.zeros_like(mask), 10, 3.0) is None  # nothing to learn from


def test_the_contour_weight_peaks_where_the_target_ends():
    lo = np.array([[3.0] * 6 + [-3.0] * 7])  # samples at -6 .. 6: target up to -1, background from 0
    w = contour_weights(lo, temperature=3.0)
    assert w.shape == (1, 11)  # the derivative's samples, offsets -5 .. 5
    assert int(np.argmax(w[0])) == 5  # offset 0: target before it, background after
    # three samples either way: three log-odds of 3 on the wrong side, tempered by 3
    assert math.isclose(w[0, 8], math.exp(-3.0)) and math.isclose(w[0, 2], math.exp(-3.0))
    assert np.allclose(contour_weights(np.zeros((1, 13)), 3.0), 1.0)  # no evidence: flat


def test_an_earth_limb_just_outside_the_target_no_longer_captures_its_edge():
    """The black gap between the target and the bright Earth makes the limb the stronger step; the
    region's weights keep the search on the silhouette."""
    image, mask = _limb_image()
    grey = image.mean(axis=2).astype(np.float32) / 255.0
    rows = np.arange(8.0, 40.0, 2.0)
    p = np.stack([np.full_like(rows, 20.0), rows], 1)
    n = np.tile([1.0, 0.0], (len(rows), 1))
    ids = np.zeros(len(rows), np.int64)
    offsets = np.arange(-9.0, 10.0, dtype=np.float32)  # the lines' outer ends on the Earth: its noise
    alone, found, _, _ = search_edges(grey, p, n, ids, offsets, 6.0, 3.0)
    assert np.all(found) and np.allclose(alone, 4.0, atol=0.5)  # the limb
    model = RegionModel.build(image, mask, ring_px=10, clip=3.0)
    weights = contour_weights(model.profiles(image, p, n, offsets), 3.0)
    d, found, _, _ = search_edges(grey, p, n, ids, offsets, 6.0, 3.0, region=weights)
    assert np.all(found) and np.allclose(d, 0.0, atol=0.5)  # the silhouette


def _limb_state(depth_d: float = 3.0, inside_deg: float = 2.0):
    """A sunlit frame of the simulator's world with the Earth behind the target, the Earth turned so its
    limb crosses the target ``inside_deg`` inside the limb's angle."""
    sampler = SceneSampler(seed=5)
    for index in range(200):
        for s in sampler.sequence(4, 2, index):
            t = np.asarray(s.t_mm, float)
            e = np.asarray(s.earth_center_cam_km, float)
            lit = float(np.asarray(s.sun_dir_cam) @ -t) > 0.0
            if not (lit and abs(t[0]) < 0.3 * t[2] and abs(t[1]) < 0.3 * t[2]):
                continue
            u = t / np.linalg.norm(t)
            axis = np.cross(u, e)
            if np.linalg.norm(axis) < 1e-9:
                continue
            limb = math.asin(6371.0 / np.linalg.norm(e)) - math.radians(inside_deg)
            side = np.cross(axis / np.linalg.norm(axis), u)  # in the plane of u and e, across u
            e_new = (math.cos(limb) * u + math.sin(limb) * side) * np.linalg.norm(e)
            return s._replace(t_mm=u * depth_d * D, blur_sigma_px=0.5, earth_center_cam_km=e_new)
    raise AssertionError("no such frame in 200 sequences")


def test_converges_with_the_earth_limb_crossing_the_target(refiner):
    """From the true pose turned by 3°, 1 % further and 0.5 % to the side, to < 0.02 d (ADD), the
    limb of the Earth across the target."""
    frame = render_frame(_limb_state())
    bright = frame.image.reshape(-1, 3).mean(1) > 60
    assert 0.05 < bright.mean() < 0.95  # the limb is in the frame: part Earth, part space
    pts = build_swisscube(PLY_SUBDIVISIONS).vertices
    R0, t0 = _perturbed(frame.R, frame.t_mm)
    res = refiner.refine(frame.image, frame.K, R0, t0)
    assert res.converged, res
    assert add(res.R, res.t, frame.R, frame.t_mm, pts) / D < 0.02


def test_the_region_term_reads_colour_only_when_on(refiner):
    """``region_temperature`` None: the edges alone, no colour pyramid built, no region model."""
    frame = render_frame(_limb_state())
    R, t, K = frame.R, frame.t_mm, frame.K
    levels = refiner._levels(K, t)
    box = refiner._roi(R, t, K, frame.image.shape, levels)
    on = roi_pyramid(frame.image, K, box, levels, refiner.lut, colour=True)[levels[-1]]
    assert on.colour is not None and on.colour.shape[:2] == on.image.shape
    assert isinstance(refiner.features.region_model(on, R, t), RegionModel)
    off = Refiner(refiner.model, replace(refiner.config, region_temperature=None), band_mm=BAND_MM)
    plain = roi_pyramid(frame.image, K, box, levels, off.lut, colour=False)[levels[-1]]
    assert plain.colour is None
    assert off.features.region_model(on, R, t) is None


@pytest.mark.parametrize("grey", [False, True])
def test_the_compiled_line_weights_are_the_array_ones(grey):
    """``RegionModel.line_weights`` (the kernel the refinement reads) against ``contour_weights`` of
    ``profiles``, on the limb scene's colour frame and its grey twin, lines at random points and
    directions, some reaching past the frame (the nearest pixel clamped to it)."""
    image, mask = _limb_image()
    rng = np.random.default_rng(3)
    image = np.clip(image + rng.normal(0.0, 20.0, image.shape), 0, 255).astype(np.uint8)
    if grey:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    model = RegionModel.build(image, mask, ring_px=10, clip=3.0)
    p = rng.uniform(-2.0, 50.0, (90, 2))
    a = rng.uniform(0.0, 2.0 * np.pi, 90)
    n = np.stack([np.cos(a), np.sin(a)], 1)
    offsets = np.arange(-6.0, 7.0, dtype=np.float32)
    got = model.line_weights(image, p, n, offsets, 2.5)
    want = contour_weights(model.profiles(image, p, n, offsets), 2.5)
    assert got.shape == (90, 11)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("grey", [False, True])
def test_the_compiled_histograms_are_the_bincounts(grey):
    """``edge_kernels.region_histograms`` (what ``RegionModel.build`` counts with) against np.bincount of
    the bins under each mask, colour and grey, on a frame and on a view into one."""
    from flightpose.refine.edge_kernels import region_histograms
    from flightpose.refine.region import COLOUR_SHIFT, GREY_SHIFT, _bin_index, _n_bins

    rng = np.random.default_rng(11)
    frame = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    if grey:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    for image in (frame, frame[3:37, 5:45]):
        fg = rng.random(image.shape[:2]) < 0.3
        ring = ~fg & (rng.random(image.shape[:2]) < 0.5)
        n = _n_bins(image)
        hf, hb = region_histograms(
            image[..., None] if grey else image, grey, fg, ring, GREY_SHIFT if grey else COLOUR_SHIFT, n
        )
        bins = _bin_index(image)
        np.testing.assert_array_equal(hf, np.bincount(bins[fg], minlength=n))
        np.testing.assert_array_equal(hb, np.bincount(bins[ring], minlength=n))


@pytest.mark.parametrize("earth_behind", [False, True], ids=["black", "earth"])
@pytest.mark.parametrize("range_factor", [1.08, 0.93], ids=["further", "nearer"])
def test_the_silhouette_vote_favours_the_true_pose(refiner, earth_behind, range_factor):
    """Between the true pose and the same box further (its silhouette inside the target) or nearer (over
    the background), the frame's appearance favours the truth, by the same margin either way round; two
    poses that dispute no pixel are not judged."""
    from tests.test_refine import _state

    frame = render_frame(_state(earth_behind, 5.0))
    truth = (frame.R, frame.t_mm)
    wrong = (frame.R, frame.t_mm * range_factor)
    for image in (frame.image, cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)):
        towards_wrong, disputed = silhouette_vote(refiner.features, image, frame.K, truth, wrong)
        towards_truth, _ = silhouette_vote(refiner.features, image, frame.K, wrong, truth)
        assert disputed > 100
        assert towards_truth > 0.5 and math.isclose(towards_truth, -towards_wrong)
        assert silhouette_vote(refiner.features, image, frame.K, truth, truth) is None


def test_the_silhouette_vote_tells_the_true_basin_of_a_face_on_box(refiner):
    """A box seen nearly face-on with dark sides fits its edges as well turned the other way at a longer
    range: the vote between that fit and the truth favours the truth."""
    from tests.test_refine import _face_on_with_dark_sides

    frame, R0, t0 = _face_on_with_dark_sides()
    full = RefineConfig(prior_rotation_scale=1.0, region_temperature=None, alternative_starts=())
    wrong = Refiner(refiner.model, full, band_mm=BAND_MM).refine(frame.image, frame.K, R0, t0)
    assert np.linalg.norm(wrong.t) / np.linalg.norm(frame.t_mm) - 1.0 > 0.04  # the other basin
    vote, disputed = silhouette_vote(
        refiner.features, frame.image, frame.K, (wrong.R, wrong.t), (frame.R, frame.t_mm)
    )
    assert disputed > 50 and vote > 0.5
