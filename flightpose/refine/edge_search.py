"""The 1-D edge search of model-based refinement (``flightpose.refine.refiner``) and the edge's profile model.

**Search** (moving edges, RAPiD): along each silhouette point's outward normal ``n``, a profile of the
linearised grey image sampled every ``sample_px`` over ±``search_px``; its central derivative ``g(s)``;
the local maxima of ``|g|`` weighted by a prior ``exp(−s²/2r²)`` (r = ``search_px``); a parabola
through the peak for the sub-pixel offset. Each model edge's *polarity* (the sign of ``g``: brighter
or darker outward) is the strength-weighted vote of its points' peaks, and the search is repeated
keeping only peaks of that sign, so a bright Earth behind one edge and black space behind the next
each get their own sign, and an edge of the other sign (a cloud, the rail's inner edge) cannot
capture the point.

**Profile model** (the bias of a bare gradient peak, removed where it starts): the target's faces are
framed by a band of another material along their edges (the frame's rails, ``RefineSpec.edge_band_mm``
wide). Seen across the silhouette, the profile is then two steps — background → band at the
silhouette ``s₀``, band → panel at ``s₀ − w`` (``w`` the band's projected width, from the pose) —
under the optics blur, a Gaussian of σ:

    I(s) = c + a·Φ((s₀ − s)/σ) + b·Φ((s₀ − w − s)/σ)

When ``w`` is a few pixels (a far target: 2–3 px) the second step's lobe pulls the derivative's peak
off ``s₀`` — outward when the panel is darker than the band, inward when brighter — by an amount that
depends on the lighting of each frame, which a size-only bias table cannot follow. Per point, from the
bare peak ``d``, the model is fitted over ``[s₀ − w − 2, s₀ + 2.5]`` (and ``w`` further out where the
peak may be the band's inner step): the levels (c, a, b) by linear least squares at each ``s₀`` (their
3×3 normal equations in closed form), ``s₀`` by Gauss-Newton on the residual with the levels re-solved
(variable projection), σ the one of ``SIGMAS_PX`` that fits best (the blur is the camera's: one per
call, judged on ``SIGMA_POINTS`` of the points) after two steps, then two more. Where the peak may be
the inner step (a panel brighter than the band, of the same sign), that reading is taken when it fits
with under half the residual and shows an outer step of its own. Measured on validation frames at their
true poses (1,600 frames, ``export.refine_spec``): the per-frame median edge offset spreads 0.040 px
about its size table with the model (the table within ±0.025 px), 0.063 px with the bare peak (whose
table runs to +0.21 px at 110 px across). The refinement fits the model once per sampling of the
silhouette and re-uses each point's offset from its bare peak while the pose moves less than a pixel.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from flightpose.refine.edge_kernels import (
    edge_points,
    line_weights,
    peak_search,
    project_lines,
    region_histograms,
    step_positions_kernel,
)

#: the optics blur (Gaussian σ, pixels of the level, the profile's linear interpolation included) the
#: profile model chooses from per call, judging it on at most SIGMA_POINTS evenly spread points
SIGMAS_PX = (0.45, 0.55, 0.65, 0.75, 0.85, 0.95, 1.05, 1.2, 1.35, 1.5)
SIGMA_POINTS = 64
_SIGMAS = np.asarray(SIGMAS_PX, np.float64)
_NO_REGION = np.ones((0, 0))  # peak_search's region weights where there are none


def normal_cdf(x: np.ndarray) -> np.ndarray:
    """Φ(x), the standard normal's cumulative distribution (Abramowitz & Stegun 7.1.26: |error| < 1.5e−7)."""
    z = np.abs(x) * (1.0 / math.sqrt(2.0))
    k = 1.0 / (1.0 + 0.3275911 * z)
    poly = ((((1.061405429 * k - 1.453152027) * k + 1.421413741) * k - 0.284496736) * k + 0.254829592) * k
    return 0.5 * (1.0 + np.sign(x) * (1.0 - poly * np.exp(-z * z)))


#: Φ and φ tabulated every 1/256 over ±8, read by linear interpolation (|error| < 1e−6): the fits
#: evaluate them on every profile sample several times per call
_TABLE_STEP = 1.0 / 256.0
_TABLE_X = np.arange(-8.0, 8.0 + 0.5 * _TABLE_STEP, _TABLE_STEP)
_CDF_TABLE = normal_cdf(_TABLE_X)
_PDF_TABLE = np.exp(-0.5 * _TABLE_X**2) / math.sqrt(2.0 * math.pi)
_CDF_SLOPE = np.append(np.diff(_CDF_TABLE), 0.0)
_PDF_SLOPE = np.append(np.diff(_PDF_TABLE), 0.0)


def _table_at(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tables' index and fraction at ``x``: what ``_cdf`` and ``_pdf`` interpolate between, computed
    once where both are read at the same points (a Gauss-Newton step)."""
    t = (x + 8.0) * (1.0 / _TABLE_STEP)
    np.clip(t, 0.0, len(_CDF_TABLE) - 1.0, out=t)
    i = t.astype(np.intp)
    t -= i
    return i, t


def _read(table: np.ndarray, slope: np.ndarray, at: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    i, frac = at
    return table.take(i) + frac * slope.take(i)


def _cdf(x: np.ndarray) -> np.ndarray:
    return _read(_CDF_TABLE, _CDF_SLOPE, _table_at(x))


def _pdf(x: np.ndarray) -> np.ndarray:
    return _read(_PDF_TABLE, _PDF_SLOPE, _table_at(x))


def median(a: np.ndarray) -> float:
    """``np.median`` of all of ``a``, the same value bit for bit (a partition at the middle, the mean of
    the two middle values in ``a``'s dtype, NaN where ``a`` holds one), without its per-call overhead:
    the refinement takes a few medians per iteration."""
    a = np.ravel(a)
    n = a.size
    if n == 0:
        return float(np.median(a))
    k = n // 2
    if n % 2:
        part = np.partition(a, [k, n - 1])
        mid = part[k]
    else:
        part = np.partition(a, [k - 1, k, n - 1])
        mid = (part[k - 1] + part[k]) / 2
    return float(part[-1]) if np.isnan(part[-1]) else float(mid)


def profiles(image: np.ndarray, p: np.ndarray, n: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(N, M) the image sampled (bilinear) at ``p + s·n`` for s in ``offsets`` (pixel-edge coordinates)."""
    pos = p[:, None, :] + offsets[None, :, None] * n[:, None, :] - 0.5
    return cv2.remap(
        image,
        np.ascontiguousarray(pos[..., 0], np.float32),
        np.ascontiguousarray(pos[..., 1], np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )


def _subpixel(mag: np.ndarray, j: np.ndarray) -> np.ndarray:
    """The parabola's vertex offset (samples, within ±½) through ``mag`` at j − 1, j, j + 1 per row."""
    rows = np.arange(len(j))
    jj = np.clip(j, 1, mag.shape[1] - 2)
    a, b, c = mag[rows, jj - 1], mag[rows, jj], mag[rows, jj + 1]
    den = a - 2.0 * b + c
    frac = np.where(np.abs(den) > 1e-12, 0.5 * (a - c) / np.where(den == 0, 1, den), 0.0)
    return np.where(j == jj, np.clip(frac, -0.5, 0.5), 0.0)


def _labels(ids: np.ndarray) -> np.ndarray:
    """``np.unique(ids, return_inverse=True)``'s labels 0..k−1: by runs where ``ids`` is sorted (the
    silhouette's samples come edge by edge), else by ``np.unique``."""
    ids = np.asarray(ids).reshape(-1)
    if len(ids) > 1 and np.all(ids[1:] >= ids[:-1]):
        return np.concatenate([[0], np.cumsum(ids[1:] != ids[:-1])])
    return np.unique(ids, return_inverse=True)[1].reshape(-1)


def search_edges(
    image: np.ndarray,
    p: np.ndarray,
    n: np.ndarray,
    edge_ids: np.ndarray,
    offsets: np.ndarray,
    search_px: float,
    noise_k: float,
    band_px: np.ndarray | None = None,
    bias: np.ndarray | None = None,
    region: np.ndarray | None = None,
):
    """Per point, the signed offset along ``n`` of the image edge of its model edge's polarity and
    whether one stands above the noise: (d (N,), found (N,) bool, strength (N,), bias (N,)).
    ``offsets``: the profile's sample offsets (evenly spaced, symmetric). ``band_px``: per point the
    band's projected width (pixels of ``image``): the profile model places the silhouette step, and
    ``bias`` is the bare peak's offset from it (0 where not modelled: a band wider than the line),
    taken off ``d``; a ``bias`` passed in (an earlier call's, on the same samples a pixel or two
    away: the levels and the band do not change) is taken off instead of fitted again. Neither: the
    bare peak, bias 0. ``region``: (N, M − 2) per derivative sample the weight of the silhouette lying
    there by the frame's appearance (``flightpose.refine.region.contour_weights``), which scales each
    peak's response before the polarity vote and the choice."""
    s = offsets
    prof = profiles(image, p, n, s)
    prior = np.exp(-0.5 * (s[1:-1] / float(search_px)) ** 2)
    edge_of = _labels(edge_ids)
    # the noise of the derivative, from the lines' outer ends (mostly what lies behind the target:
    # black space, or the Earth, whose texture then raises the bar as it should)
    noise = 1.4826 * median(np.abs(0.5 * (prof[:, -3:] - prof[:, -5:-2]))) + 1e-6
    weights = _NO_REGION if region is None else np.ascontiguousarray(region, np.float64)
    if region is not None and weights.shape != (len(p), len(s) - 2):  # the kernel reads it unchecked
        raise ValueError(f"region: expected shape {(len(p), len(s) - 2)}, found {weights.shape}")
    d, found, strength = peak_search(
        prof, s, prior.astype(np.float64), weights, edge_of, int(edge_of.max(initial=0)) + 1, noise_k * noise
    )
    if bias is None:
        bias = np.zeros(len(p))
        if band_px is not None:
            k = np.flatnonzero(found & (band_px <= float(s[-1])))
            if len(k):
                prof_k = prof[k].astype(np.float64)
                bias[k] = d[k] - step_positions(prof_k, s.astype(np.float64), d[k], band_px[k])
    return d - np.where(found, bias, 0.0), found, strength, bias


def peaks_numpy(prof, s, prior, region, edge_of, floor):
    """``edge_kernels.peak_search`` written in numpy: the array version the kernel is tested against."""
    g = 0.5 * (prof[:, 2:] - prof[:, :-2])  # at offsets s[1:-1], positive: brighter outward
    prior = prior[None, :] if region is None else prior[None, :] * region
    rows = np.arange(len(prof))
    mag = np.abs(g)
    peak = np.zeros_like(mag, bool)
    peak[:, 1:-1] = (mag[:, 1:-1] >= mag[:, :-2]) & (mag[:, 1:-1] >= mag[:, 2:])
    resp = np.where(peak, mag, 0.0) * prior
    j = np.argmax(resp, axis=1)
    vote = np.bincount(edge_of, weights=np.sign(g[rows, j]) * mag[rows, j])
    polarity = np.where(vote >= 0, 1.0, -1.0)[edge_of]
    resp = np.where(peak & (np.sign(g) == polarity[:, None]), mag, 0.0) * prior
    j = np.argmax(resp, axis=1)
    d = (s[1:-1][j] + _subpixel(mag, j) * float(s[1] - s[0])).astype(np.float64)
    strength = mag[rows, j]
    return d, (resp[rows, j] > 0) & (strength > floor), strength


def _steps_at(s: np.ndarray, s0: np.ndarray, w: np.ndarray, sigma) -> tuple[np.ndarray, np.ndarray]:
    """Where the two steps' arguments ``(s₀ − s)/σ`` and ``(s₀ − w − s)/σ`` (stacked: (2, …, N, M)) fall in
    the tables (``_table_at``): what the levels' fit reads Φ at, and a Gauss-Newton step φ."""
    u = (s0[..., None] - s) / sigma
    return _table_at(np.stack([u, u - w[:, None] / sigma]))


def _fit_levels(prof, at, window, residual: bool = True):
    """The two-step model's least-squares levels with the steps where ``at`` (``_steps_at``) puts them, the
    silhouette step at ``s₀`` (…, N) under a blur ``σ`` (a number, or (…, 1, 1) to fit several at once):
    (coefficients (…, N, 3), the model's profile (…, N, M), the weighted squared residual per point
    (…, N); None without ``residual``). The 3×3 normal equations are solved in closed form (the
    adjugate), all points and variants at once."""
    c1, c2 = _read(_CDF_TABLE, _CDF_SLOPE, at)
    # the normal equations' nine sums, their terms written in place (a matrix product sums a short
    # last axis fastest)
    terms = np.empty((9, *c1.shape))
    terms[0] = window
    wc1, wc2 = np.multiply(window, c1, out=terms[1]), np.multiply(window, c2, out=terms[2])
    products = ((wc1, c1), (wc1, c2), (wc2, c2), (window, prof), (wc1, prof), (wc2, prof))
    for k, (a, b) in enumerate(products, 3):
        np.multiply(a, b, out=terms[k])
    a00, a01, a02, a11, a12, a22, b0, b1, b2 = terms @ np.ones(prof.shape[-1])
    a00, a11, a22 = a00 + 1e-6, a11 + 1e-6, a22 + 1e-6
    # the adjugate of the symmetric [[a00 a01 a02] [a01 a11 a12] [a02 a12 a22]]
    m00, m01, m02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    m11, m12, m22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    det = a00 * m00 + a01 * m01 + a02 * m02
    inv = 1.0 / np.where(np.abs(det) > 1e-12, det, 1e-12)
    k0 = (m00 * b0 + m01 * b1 + m02 * b2) * inv
    k1 = (m01 * b0 + m11 * b1 + m12 * b2) * inv
    k2 = (m02 * b0 + m12 * b1 + m22 * b2) * inv
    model = k0[..., None] + k1[..., None] * c1 + k2[..., None] * c2
    if not residual:
        return np.stack([k0, k1, k2], -1), model, None
    r = prof - model
    return np.stack([k0, k1, k2], -1), model, (window * r * r) @ np.ones(prof.shape[-1])


def _gauss_newton(prof, s, s0, w, window, sigma, iterations: int):
    """``iterations`` Gauss-Newton steps on the steps' position ``s₀`` (N,), the levels re-solved at each
    (variable projection): ∂I/∂s₀ = (a·φ((s₀ − s)/σ) + b·φ((s₀ − w − s)/σ))/σ."""
    for _ in range(iterations):
        at = _steps_at(s, s0, w, sigma)
        coef, model, _ = _fit_levels(prof, at, window, residual=False)
        p1, p2 = _read(_PDF_TABLE, _PDF_SLOPE, at)
        J = (coef[:, 1:2] * p1 + coef[:, 2:3] * p2) / sigma
        wJ = window * J
        num, den = np.stack([wJ * (prof - model), wJ * J]) @ np.ones(prof.shape[-1])
        s0 = s0 + np.clip(np.where(den > 1e-12, num / np.where(den > 1e-12, den, 1.0), 0.0), -0.5, 0.5)
    return s0


def step_positions(prof: np.ndarray, s: np.ndarray, d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The silhouette step's offsets ``s₀`` (N,) under the two-step profile model
    (``step_positions_numpy``), compiled: ``flightpose.refine.edge_kernels``."""
    f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
    if len(d) == 0:
        return np.zeros(0)
    return step_positions_kernel(
        f64(prof),
        f64(s),
        f64(d),
        f64(w),
        _SIGMAS,
        SIGMA_POINTS,
        _CDF_TABLE,
        _CDF_SLOPE,
        _PDF_TABLE,
        _PDF_SLOPE,
    )


def warm() -> None:
    """Compile (or load from numba's cache) the search's kernels now, not at the first frame, for every
    kind of array the refinement hands them: float32 profiles with and without region weights, the profile
    model's fit, the region term's kernels on colour and grey levels (a level's own image, a view of the
    frame, and both of a read-only frame: a raw frame is a view of the message that carried it), the
    samples' projection and their drawing along the edges (``tests/test_refine.py`` checks that a
    refinement then compiles nothing)."""
    prof, s = np.zeros((2, 13), np.float32), np.arange(-6.0, 7.0, dtype=np.float32)
    for region in (_NO_REGION, np.ones((2, 11))):
        peak_search(prof, s, np.ones(11), region, np.zeros(2, np.int64), 1, 0.0)
    step_positions(np.zeros((2, 13)), np.arange(-6.0, 7.0), np.zeros(2), np.ones(2))
    p, odds, fg = np.full((2, 2), 1.5), np.zeros(512, np.float32), np.ones((4, 4), bool)
    for grey in (False, True):
        frame = np.zeros((6, 6, 1 if grey else 3), np.uint8)
        fixed = frame.copy()
        fixed.setflags(write=False)
        for colour in (frame[1:5, 1:5].copy(), frame[1:5, 1:5], fixed, fixed[1:5, 1:5]):
            line_weights(colour, grey, p, p, s, odds, 5, 1.0)
            region_histograms(colour, grey, fg, ~fg, 5, 512)
    X, one = np.ones((2, 3)), np.zeros(1, np.int64)
    project_lines(X, X, X, X, np.eye(3), np.ones(3), 1.0, 1.0, 0.0, 0.0)
    flags = (np.zeros(1, bool), np.ones(1), 1.0, np.eye(3), np.ones(3), 1.0, 1.0, 0.0, 0.0, 1.5)
    edge_points(X, np.ones((2, 2)), np.zeros((4, 4), np.uint8), one, one, one, *flags)


def step_positions_numpy(prof: np.ndarray, s: np.ndarray, d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The silhouette step's offsets ``s₀`` (N,) under the two-step profile model, from the profiles
    ``prof`` (N, M) sampled at ``s`` (M,), their bare peaks ``d`` (N,) and the band widths ``w`` (N,)
    (module docstring): the least-squares ``s₀`` from the bare peak (Gauss-Newton, the blur chosen
    from ``SIGMAS_PX`` after two steps). A bare peak may also be the band's inner step (a panel brighter than
    the band, of the same sign): where that reading fits with less than half the residual and shows
    an outer step of its own, the fit starts a band further out."""
    inner = w < float(s[-1]) - 1.0  # the peak may be the inner step only where the band fits the line
    hi = d + np.where(inner, w, 0.0) + 2.5
    window = ((s[None, :] >= (d - w - 2.0)[:, None]) & (s[None, :] <= hi[:, None])).astype(np.float64)
    sigma = SIGMAS_PX[len(SIGMAS_PX) // 2]
    # the two readings
    coef, _, cost = _fit_levels(prof, _steps_at(s, np.stack([d, d + w]), w, sigma), window)
    other = inner & (cost[1] < 0.5 * cost[0]) & (np.abs(coef[1, :, 1]) > 0.25 * np.abs(coef[1, :, 2]))
    s0 = _gauss_newton(prof, s, np.where(other, d + w, d), w, window, sigma, 2)
    # the blur: the camera's, shared by the points; judged on at most SIGMA_POINTS of them
    k = np.unique(np.linspace(0, len(d) - 1, min(len(d), SIGMA_POINTS)).astype(np.int64))
    sigmas = np.asarray(SIGMAS_PX)[:, None, None]
    s0k = np.broadcast_to(s0[k], (len(SIGMAS_PX), len(k)))
    cost = _fit_levels(prof[k], _steps_at(s, s0k, w[k], sigmas), window[k])[2]
    s0 = _gauss_newton(prof, s, s0, w, window, SIGMAS_PX[int(np.argmin(cost.sum(1)))], 2)
    # a step the fit could not place stays at its bare peak
    return np.where(np.isfinite(s0) & (np.abs(s0 - d) <= w + 1.5), s0, d)


def band_widths_px(samples, R: np.ndarray, t: np.ndarray, K: np.ndarray, n: np.ndarray, band_mm: float):
    """Per silhouette sample (``Refiner.samples``: model-frame points, their edges' end points, the
    seen face's vertex off the edge), the projected width along the inward normal ``−n`` of the band
    ``band_mm`` wide on the seen face along the edge (pixels of the camera ``K``; 0 where edge-on)."""
    Xm, Am, Bm, Om = samples[:4]
    e = Bm - Am
    e = e / np.maximum(np.linalg.norm(e, axis=1), 1e-12)[:, None]
    u = Om - Am
    u = u - np.einsum("ij,ij->i", u, e)[:, None] * e  # in the face, perpendicular to the edge, inward
    u = u / np.maximum(np.linalg.norm(u, axis=1), 1e-12)[:, None]
    f, c = np.diag(K)[:2], K[:2, 2]

    def project(Y):
        X = Y @ R.T + t
        return X[:, :2] / X[:, 2:3] * f + c

    return np.maximum(-np.einsum("ij,ij->i", project(Xm + band_mm * u) - project(Xm), n), 0.0)
