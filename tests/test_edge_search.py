"""The edge search and the edge's profile model (``flightpose.refine.edge_search``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from export.refine_spec import choose_band, table_spread
from flightpose.refine.edge_kernels import peak_search
from flightpose.refine.edge_search import (
    _labels,
    band_widths_px,
    median,
    normal_cdf,
    peaks_numpy,
    search_edges,
    step_positions,
    step_positions_numpy,
)

OFFSETS = np.arange(-6, 7, dtype=np.float32)


def _banded_edge(x0: float, band_px: float, levels, sigma: float, size: int = 64) -> np.ndarray:
    """A vertical silhouette at x = ``x0`` (pixel-edge coordinates; the target on the left): background
    → band ``band_px`` wide → panel, the given (background, band, panel) levels, under a Gaussian blur
    of ``sigma``, integrated over each pixel (a fine grid averaged)."""
    background, band, panel = levels
    sub = 16
    x = (np.arange(size * sub) + 0.5) / sub
    prof = background + (band - background) * normal_cdf((x0 - x) / sigma)
    prof += (panel - band) * normal_cdf((x0 - band_px - x) / sigma)
    row = prof.reshape(size, sub).mean(1).astype(np.float32)
    return np.repeat(row[None, :], size, axis=0)


def _search(image, x0: float, band):
    ys = np.arange(12, 52, 2.0) + 0.5
    p = np.stack([np.full_like(ys, x0 + 0.3), ys], 1)  # started 0.3 px off the edge
    n = np.tile([1.0, 0.0], (len(ys), 1))
    band_px = None if band is None else np.full(len(ys), band)
    d, found, _, _ = search_edges(image, p, n, np.zeros(len(ys), np.int64), OFFSETS, 6.0, 3.0, band_px)
    assert found.all()
    return float(np.median(d)) + 0.3  # the edge's offset from x0


def test_normal_cdf_matches_the_error_function():
    x = np.linspace(-5, 5, 201)
    exact = np.array([0.5 * (1.0 + math.erf(v / math.sqrt(2.0))) for v in x])
    assert np.max(np.abs(normal_cdf(x) - exact)) < 2e-7


PHASES = np.arange(30.0, 31.0, 0.1)  # the silhouette at every tenth of a pixel


def _errors(levels, sigma, band_px, modelled_band):
    return np.array([_search(_banded_edge(x0, band_px, levels, sigma), x0, modelled_band) for x0 in PHASES])


def test_the_median_is_numpys_bit_for_bit():
    """The search's median takes np.median's value exactly (odd and even counts, both dtypes the
    refinement reads, a strided view), NaN where the values hold one; the edges' labels are
    np.unique's, sorted or not."""
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 8, 301, 1000):
        for dtype in (np.float32, np.float64):
            a = rng.normal(size=(n, 3)).astype(dtype)[:, 1:]
            assert np.float64(median(a)).tobytes() == np.float64(np.median(a)).tobytes(), (n, dtype)
    assert math.isnan(median(np.array([1.0, np.nan, 2.0, 3.0])))
    for ids in (np.repeat([3, 5, 9], [4, 1, 7]), np.array([5, 3, 3, 9, 5]), np.array([7])):
        np.testing.assert_array_equal(_labels(ids), np.unique(ids, return_inverse=True)[1])


def test_the_profile_model_removes_the_bias_of_a_dark_panel_behind_a_bright_band():
    bare = _errors((0.0, 0.8, 0.15), 0.8, 2.4, None)
    modelled = _errors((0.0, 0.8, 0.15), 0.8, 2.4, 2.4)
    assert bare.mean() > 0.15  # the band's inner step pulls the bare peak outward
    assert abs(modelled.mean()) < 0.03 and np.abs(modelled).max() < 0.06


def test_the_profile_model_finds_the_silhouette_outside_a_brighter_panel():
    bare = _errors((0.0, 0.3, 0.7), 0.4, 2.4, None)
    modelled = _errors((0.0, 0.3, 0.7), 0.4, 2.4, 2.4)
    assert bare.mean() < -1.5  # the bare peak is the panel's stronger step, a band inside
    assert abs(modelled.mean()) < 0.06 and np.abs(modelled).max() < 0.15


@pytest.mark.parametrize(
    "levels, band_px",
    [((0.6, 0.15, 0.05), 2.4), ((0.0, 0.7, 0.7), 30.0)],
    ids=["bright background", "no band contrast"],
)
def test_the_profile_model_leaves_a_step_where_it_is(levels, band_px):
    bare = _errors(levels, 0.8, band_px, None)
    modelled = _errors(levels, 0.8, band_px, 2.4)
    assert abs(bare.mean()) < 0.07
    assert abs(modelled.mean()) < 0.04 and np.abs(modelled).max() < 0.08


def test_the_band_width_is_its_projection_across_the_edge():
    # a face of the plane z = 1000 mm facing the camera: its edge along y at x = 0, the face at x < 0
    f = 800.0
    K = np.array([[f, 0, 512.0], [0, f, 512.0], [0, 0, 1.0]])
    R, t = np.eye(3), np.array([0.0, 0.0, 1000.0])
    X = np.array([[0.0, 0.0, 0.0]])
    A, B, O = np.array([[0.0, -50.0, 0.0]]), np.array([[0.0, 50.0, 0.0]]), np.array([[-100.0, 0.0, 0.0]])
    n = np.array([[1.0, 0.0]])  # outward: +x
    w = band_widths_px((X, A, B, O), R, t, K, n, 5.5)
    assert w[0] == pytest.approx(5.5 * f / 1000.0, rel=1e-3)
    # the face turned 60° about the edge: foreshortened by cos 60°
    c, s = math.cos(math.radians(60)), math.sin(math.radians(60))
    Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    w60 = band_widths_px((X, A, B, O), Ry, t, K, n, 5.5)
    assert w60[0] == pytest.approx(5.5 * f / 1000.0 * c, rel=0.02)


def test_the_band_is_chosen_by_the_spread_it_leaves():
    rng = np.random.default_rng(3)
    size = rng.uniform(100, 400, 400)
    lighting = rng.normal(0, 0.15, 400)  # a per-frame bias the bare peak follows
    by_band = {
        0.0: np.stack([size, 0.1 + lighting], 1),
        5.5: np.stack([size, 0.02 * lighting + rng.normal(0, 0.02, 400)], 1),
    }
    band, spread = choose_band(by_band)
    assert band == 5.5
    assert spread[0.0] == pytest.approx(table_spread(by_band[0.0]))
    assert spread[5.5] < 0.3 * spread[0.0]


@pytest.mark.parametrize("n", [1, 2, 63, 64, 65, 320])
def test_the_compiled_profile_model_is_the_array_one(n):
    """The kernel (``flightpose.refine.edge_kernels``) against the numpy fit it replaces, on profiles
    of two blurred steps with noise, bands from none to wider than the line, peaks across it."""
    rng = np.random.default_rng(n)
    s = OFFSETS.astype(np.float64)
    d = rng.uniform(-5.0, 5.0, n)
    w = rng.choice([0.0, 0.7, 2.5, 4.0, 9.0], n)
    levels = rng.uniform(0.0, 1.0, (n, 3))
    x = (d[:, None] - s[None, :]) / 0.8
    prof = levels[:, :1] + levels[:, 1:2] * normal_cdf(x) + levels[:, 2:] * normal_cdf(x - w[:, None] / 0.8)
    prof += rng.normal(0.0, 0.02, prof.shape)
    got = step_positions(prof, s, d, w)
    want = step_positions_numpy(prof, s, d, w)
    assert got.shape == (n,)
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_the_compiled_profile_model_keeps_a_peak_it_cannot_fit():
    """A profile holding NaN or ±∞ leaves its bare peak where it was (no table read outside the table),
    the other points fitted as ever; no points, no offsets."""
    s = OFFSETS.astype(np.float64)
    prof = np.tile(np.where(s < 0.5, 1.0, 0.0), (3, 1))
    prof[0, 4], prof[1, 7] = np.nan, np.inf
    d = np.array([0.2, 0.4, 0.3])
    got = step_positions(prof, s, d, np.full(3, 2.0))
    assert got[0] == d[0] and got[1] == d[1]
    assert abs(got[2] - 0.5) < 0.2
    assert step_positions(np.zeros((0, 13)), s, np.zeros(0), np.zeros(0)).shape == (0,)
    # a NaN peak or band (the tables read at NaN: their first entry, never outside them; the array
    # version raises there) keeps its bare peak; the point beside them is fitted as ever
    d, w = np.array([np.nan, 0.3, 0.3]), np.array([2.0, np.nan, 2.0])
    got = step_positions(np.tile(prof[2], (3, 1)), s, d, w)
    want = step_positions_numpy(prof[2:3], s, d[2:], w[2:])
    assert math.isnan(got[0]) and got[1] == 0.3 and abs(got[2] - want[0]) < 1e-9


@pytest.mark.parametrize("weighted", [False, True])
def test_the_compiled_peak_search_is_the_array_one(weighted):
    """The kernel (``edge_kernels.peak_search``) against its numpy version, on noisy profiles of steps of
    either sign on four model edges, flat lines without a peak among them, with and without region
    weights: the same peaks, found flags and strengths."""
    rng = np.random.default_rng(7 + weighted)
    n, s = 200, OFFSETS
    edge_of = np.repeat(np.arange(4), n // 4)
    x0 = rng.uniform(-4.0, 4.0, n)
    sign = np.where(rng.random(n) < 0.7, 1.0, -1.0) * np.where(edge_of % 2, 1.0, -1.0)
    prof = (sign[:, None] * normal_cdf((x0[:, None] - s[None, :]) / 0.9)).astype(np.float32)
    prof += rng.normal(0.0, 0.05, prof.shape).astype(np.float32)
    prof[::17] = 0.25  # no peak at all
    prior = np.exp(-0.5 * (s[1:-1] / 6.0) ** 2).astype(np.float64)
    region = rng.uniform(0.0, 1.0, (n, len(s) - 2)) if weighted else None
    kernel_region = np.ones((0, 0)) if region is None else region
    got = peak_search(prof, s, prior, kernel_region, edge_of, 4, 0.1)
    want = peaks_numpy(prof, s, prior, region, edge_of, 0.1)
    np.testing.assert_allclose(got[0], want[0], atol=1e-5)
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[2], want[2], rtol=1e-6)
    assert 0 < got[1].sum() < n


def test_an_edge_whose_vote_is_even_takes_the_brighter_outward_polarity():
    """Two points of one edge, a step up and the same step down: the vote is exactly 0, and both the
    kernel and the array version read it as brighter outward (each point's peak of that sign only)."""
    s = OFFSETS
    up = (normal_cdf((0.3 - s) / 0.9) * -1.0 + 1.0).astype(np.float32)  # brighter outward
    prof = np.stack([up, 1.0 - up]).astype(np.float32)
    prior = np.exp(-0.5 * (s[1:-1] / 6.0) ** 2).astype(np.float64)
    edge_of = np.zeros(2, np.int64)
    got = peak_search(prof, s, prior, np.ones((0, 0)), edge_of, 1, 0.01)
    want = peaks_numpy(prof, s, prior, None, edge_of, 0.01)
    np.testing.assert_array_equal(got[1], want[1])
    assert got[1].tolist() == [True, False]  # the step down has no peak of the edge's sign
    np.testing.assert_allclose(got[0], want[0], atol=1e-6)
