"""The refinement's per-iteration inner loops compiled (numba), each one pass over its points.

- ``step_positions_kernel``: the edge's profile model (``flightpose.refine.edge_search``'s module docstring):
  per point the two steps' levels by linear least squares (their 3×3 normal equations in closed form), the
  silhouette step ``s₀`` by Gauss-Newton with the levels re-solved, the blur chosen from ``SIGMAS_PX`` on at
  most ``SIGMA_POINTS`` evenly spread points;
- ``peak_search``: the edge search's peaks, each model edge's polarity vote and the sub-pixel vertex;
- ``line_weights``, ``region_histograms``: the region term's weights along the search lines and the colour
  histograms they come from (``flightpose.refine.region``);
- ``project_lines``: the silhouette samples' camera points, pixels and outward normals at a pose;
- ``edge_points``: the silhouette samples themselves, spaced along the edges and kept where the mesh's filled
  projection says they lie on the outer silhouette.

Written in numpy each is tens to hundreds of array operations on arrays of a few thousand numbers, run at
every iteration (the profile model at every sampling) of every start: their call overhead, not their
arithmetic, was most of a refinement's time. Each kernel keeps the numpy version's order of operations and
is tested against it (``edge_search.step_positions_numpy``, ``edge_search.peaks_numpy``,
``region.contour_weights`` of ``RegionModel.profiles``, ``features.project_samples_numpy``). Arithmetic
follows numpy's error model (a division by zero is ±∞ or NaN, not an exception). The kernels compile at their
first call (~2–4 s) into numba's cache (beside this file, or ``NUMBA_CACHE_DIR``), keyed on the machine's CPU,
which later processes load (~0.1–0.4 s; ``edge_search.warm`` does it before the first frame); where no cache
location is writable they compile in every process.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = [
    "edge_points",
    "line_weights",
    "peak_search",
    "project_lines",
    "region_histograms",
    "step_positions_kernel",
]


def njit(**options):
    """``numba.njit`` with numpy's error model and its on-disk cache where one can be written (numba
    refuses a cached function whose file has no writable cache location: a read-only install without
    ``NUMBA_CACHE_DIR``)."""
    options.setdefault("error_model", "numpy")

    def compiled(function):
        try:
            return numba.njit(cache=True, **options)(function)
        except RuntimeError:
            return numba.njit(**options)(function)

    return compiled


@njit(inline="always")
def _read(table, slope, x):
    """The tabulated function at ``x`` (index and fraction as ``edge_search._table_at``)."""
    t = (x + 8.0) * 256.0
    top = table.shape[0] - 1.0
    if t > top:
        t = top
    elif not t >= 0.0:  # below the table, or NaN: its first entry (never an index outside it)
        t = 0.0
    i = int(t)
    return table[i] + (t - i) * slope[i]


@njit()
def _levels(prof, s, lo, hi, s0, w, sigma, cdf, cdf_slope, c1, c2, with_cost):
    """The two-step model's levels (k0, k1, k2) at ``s₀`` under ``σ`` over the window [lo, hi] of one
    profile, and its squared residual there (0 without ``with_cost``); ``c1``, ``c2`` (M,) receive the
    steps' Φ at each sample of the window."""
    a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
    for j in range(s.shape[0]):
        if not (s[j] >= lo and s[j] <= hi):  # outside the window (a NaN bound: no window, as numpy's)
            continue
        u = (s0 - s[j]) / sigma
        p = _read(cdf, cdf_slope, u)
        q = _read(cdf, cdf_slope, u - w / sigma)
        c1[j] = p
        c2[j] = q
        y = prof[j]
        a00 += 1.0
        a01 += p
        a02 += q
        a11 += p * p
        a12 += p * q
        a22 += q * q
        b0 += y
        b1 += p * y
        b2 += q * y
    a00 += 1e-6
    a11 += 1e-6
    a22 += 1e-6
    m00, m01, m02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    m11, m12, m22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    det = a00 * m00 + a01 * m01 + a02 * m02
    inv = 1.0 / (det if abs(det) > 1e-12 else 1e-12)
    k0 = (m00 * b0 + m01 * b1 + m02 * b2) * inv
    k1 = (m01 * b0 + m11 * b1 + m12 * b2) * inv
    k2 = (m02 * b0 + m12 * b1 + m22 * b2) * inv
    cost = 0.0
    if with_cost:
        for j in range(s.shape[0]):
            if not (s[j] >= lo and s[j] <= hi):
                continue
            r = prof[j] - (k0 + k1 * c1[j] + k2 * c2[j])
            cost += r * r
    return k0, k1, k2, cost


@njit()
def _gauss_newton(prof, s, lo, hi, s0, w, sigma, iterations, cdf, cdf_slope, pdf, pdf_slope, c1, c2):
    """``iterations`` Gauss-Newton steps on one profile's ``s₀``, the levels re-solved at each."""
    for _ in range(iterations):
        k0, k1, k2, _cost = _levels(prof, s, lo, hi, s0, w, sigma, cdf, cdf_slope, c1, c2, False)
        num = den = 0.0
        for j in range(s.shape[0]):
            if not (s[j] >= lo and s[j] <= hi):
                continue
            u = (s0 - s[j]) / sigma
            J = (k1 * _read(pdf, pdf_slope, u) + k2 * _read(pdf, pdf_slope, u - w / sigma)) / sigma
            num += J * (prof[j] - (k0 + k1 * c1[j] + k2 * c2[j]))
            den += J * J
        step = num / den if den > 1e-12 else 0.0
        if step > 0.5:  # clipped to half a sample; a NaN passes, as numpy's clip lets it
            step = 0.5
        elif step < -0.5:
            step = -0.5
        s0 += step
    return s0


@njit()
def step_positions_kernel(prof, s, d, w, sigmas, sigma_points, cdf, cdf_slope, pdf, pdf_slope):
    """``edge_search.step_positions`` (its docstring): ``prof`` (N, M) float64 profiles sampled at ``s``
    (M,), their bare peaks ``d`` (N,) and band widths ``w`` (N,); ``sigmas`` the blurs to choose from,
    judged on at most ``sigma_points`` points; the Φ and φ tables with their slopes."""
    n = d.shape[0]
    out = np.empty(n)
    lo = np.empty(n)
    hi = np.empty(n)
    sigma = sigmas[sigmas.shape[0] // 2]
    top = s[s.shape[0] - 1]
    c1 = np.empty(s.shape[0])  # the steps' Φ along the profile being fitted
    c2 = np.empty(s.shape[0])
    for i in range(n):
        inner = w[i] < top - 1.0
        lo[i] = d[i] - w[i] - 2.0
        hi[i] = d[i] + (w[i] if inner else 0.0) + 2.5
        start = d[i]
        if inner:  # the peak may be the band's inner step: that reading where it fits far better
            cost0 = _levels(prof[i], s, lo[i], hi[i], d[i], w[i], sigma, cdf, cdf_slope, c1, c2, True)[3]
            _, k1, k2, cost1 = _levels(
                prof[i], s, lo[i], hi[i], d[i] + w[i], w[i], sigma, cdf, cdf_slope, c1, c2, True
            )
            if cost1 < 0.5 * cost0 and abs(k1) > 0.25 * abs(k2):
                start = d[i] + w[i]
        out[i] = _gauss_newton(
            prof[i], s, lo[i], hi[i], start, w[i], sigma, 2, cdf, cdf_slope, pdf, pdf_slope, c1, c2
        )
    # the blur: the camera's, shared by the points; judged on at most sigma_points of them
    m = min(n, sigma_points)
    spacing = (n - 1) / (m - 1) if m > 1 else 0.0  # np.linspace(0, n − 1, m)'s, truncated, distinct
    best, best_cost = 0, math.inf
    for q in range(sigmas.shape[0]):
        total = 0.0
        last = -1
        for r in range(m):
            i = n - 1 if r == m - 1 else int(r * spacing)
            if i == last:
                continue
            last = i
            total += _levels(prof[i], s, lo[i], hi[i], out[i], w[i], sigmas[q], cdf, cdf_slope, c1, c2, True)[
                3
            ]
        if total < best_cost:
            best, best_cost = q, total
    for i in range(n):
        s0 = _gauss_newton(
            prof[i], s, lo[i], hi[i], out[i], w[i], sigmas[best], 2, cdf, cdf_slope, pdf, pdf_slope, c1, c2
        )
        # a step the fit could not place stays at its bare peak
        out[i] = s0 if (math.isfinite(s0) and abs(s0 - d[i]) <= w[i] + 1.5) else d[i]
    return out


@njit()
def peak_search(prof, s, prior, region, edge_of, n_edges, floor):
    """``edge_search.search_edges``'s peaks (its docstring): per point of ``prof`` (N, M), sampled at
    ``s`` (M,), its central derivative's local maxima of |g| weighted by ``prior`` (M − 2,) and, where
    ``region`` is (N, M − 2), by it; each model edge's polarity (``edge_of`` (N,) labels 0..``n_edges`` − 1)
    the strength-weighted vote of its points' strongest peaks; then the strongest peak of that sign, its
    parabola's sub-pixel offset. Returns (d (N,), found (N,): a peak of the sign above ``floor`` (the
    noise bar), strength (N,): |g| there)."""
    n, m = prof.shape
    k = m - 2
    weighted = region.shape[0] == n
    mag = np.empty((n, k))
    g = np.empty((n, k))
    resp = np.empty((n, k))
    vote = np.zeros(n_edges)
    for i in range(n):
        best, jb = -1.0, 0
        for j in range(k):
            gj = 0.5 * (prof[i, j + 2] - prof[i, j])
            g[i, j] = gj
            mag[i, j] = abs(gj)
        for j in range(k):
            r = 0.0
            if 0 < j < k - 1 and mag[i, j] >= mag[i, j - 1] and mag[i, j] >= mag[i, j + 1]:
                r = mag[i, j] * (prior[j] * region[i, j] if weighted else prior[j])
            resp[i, j] = r
            if r > best:
                best, jb = r, j
        if g[i, jb] > 0.0:
            vote[edge_of[i]] += mag[i, jb]
        elif g[i, jb] < 0.0:
            vote[edge_of[i]] -= mag[i, jb]
    d = np.empty(n)
    found = np.empty(n, np.bool_)
    strength = np.empty(n)
    step = s[1] - s[0]
    for i in range(n):
        sign = 1.0 if vote[edge_of[i]] >= 0.0 else -1.0
        best, jb = -1.0, 0
        for j in range(k):
            r = resp[i, j] if (g[i, j] > 0.0 if sign > 0.0 else g[i, j] < 0.0) else 0.0
            if r > best:
                best, jb = r, j
        frac = 0.0
        if 0 < jb < k - 1:
            a, b, c = mag[i, jb - 1], mag[i, jb], mag[i, jb + 1]
            den = a - 2.0 * b + c
            if abs(den) > 1e-12:
                frac = min(max(0.5 * (a - c) / den, -0.5), 0.5)
        d[i] = s[jb + 1] + frac * step
        strength[i] = mag[i, jb]
        found[i] = best > 0.0 and mag[i, jb] > floor
    return d, found, strength


@njit(inline="always")
def _bin(colour, y, x, grey, shift):
    """The histogram bin of pixel (y, x) of ``colour`` (``region._bin_index``'s: each channel less its
    ``shift`` low bits, B G R packed high to low; a ``grey`` frame's one channel)."""
    if grey:
        return colour[y, x, 0] >> shift
    bits = 8 - shift
    return (
        ((colour[y, x, 0] >> shift) << (2 * bits))
        | ((colour[y, x, 1] >> shift) << bits)
        | (colour[y, x, 2] >> shift)
    )


@njit(inline="always")
def _pixel(v, top):
    """``floor(v)`` clamped to [0, ``top``], compared as a float before it becomes an index (NaN: 0)."""
    if v >= top:
        return top
    if not v >= 0.0:
        return 0
    return int(v)


@njit()
def line_weights(colour, grey, p, n, offsets, log_odds, shift, temperature):
    """``region.contour_weights`` of ``RegionModel.profiles`` (their docstrings) in one pass: per line
    of point ``p`` (N, 2) along normal ``n`` (N, 2), the log-odds of the colour (uint8 (H, W, 3) BGR, or
    ``grey`` (H, W, 1); ``shift`` the bits a channel's bin drops) at the nearest pixel of each of ``offsets``
    (M,), their running sum before each derivative sample, and its weight against the line's best,
    ``exp((ℓ − max ℓ) / temperature)``: (N, M − 2)."""
    h, w = colour.shape[0], colour.shape[1]
    m = offsets.shape[0]
    out = np.empty((p.shape[0], m - 2))
    for i in range(p.shape[0]):
        cum = 0.0
        for j in range(m - 2):  # the nearest pixel, clamped to the frame before it becomes an index
            x = _pixel(p[i, 0] + offsets[j] * n[i, 0], w - 1)
            y = _pixel(p[i, 1] + offsets[j] * n[i, 1], h - 1)
            cum += log_odds[_bin(colour, y, x, grey, shift)]
            out[i, j] = cum
        top = out[i, 0]
        for j in range(1, m - 2):
            top = max(top, out[i, j])
        for j in range(m - 2):
            out[i, j] = math.exp((out[i, j] - top) / temperature)
    return out


@njit()
def project_lines(Xm, Am, Bm, Om, R, t, fx, fy, cx, cy):
    """``features.project_samples`` (its docstring) in one pass: the model-frame samples ``Xm`` (N, 3),
    their edges' end points ``Am``, ``Bm`` and the seen face's vertex off the edge ``Om`` at pose (R, t)
    in a pinhole (fx, fy, cx, cy): camera points (N, 3), pixels (N, 2), outward unit normals (N, 2)."""
    n = Xm.shape[0]
    X = np.empty((n, 3))
    p = np.empty((n, 2))
    normal = np.empty((n, 2))
    uv = np.empty((3, 2))
    for i in range(n):
        for a in range(3):
            X[i, a] = R[a, 0] * Xm[i, 0] + R[a, 1] * Xm[i, 1] + R[a, 2] * Xm[i, 2] + t[a]
        p[i, 0] = X[i, 0] / X[i, 2] * fx + cx
        p[i, 1] = X[i, 1] / X[i, 2] * fy + cy
        for k in range(3):
            Y = Am if k == 0 else (Bm if k == 1 else Om)
            x = R[0, 0] * Y[i, 0] + R[0, 1] * Y[i, 1] + R[0, 2] * Y[i, 2] + t[0]
            y = R[1, 0] * Y[i, 0] + R[1, 1] * Y[i, 1] + R[1, 2] * Y[i, 2] + t[1]
            z = R[2, 0] * Y[i, 0] + R[2, 1] * Y[i, 1] + R[2, 2] * Y[i, 2] + t[2]
            uv[k, 0] = x / z * fx + cx
            uv[k, 1] = y / z * fy + cy
        dx, dy = uv[1, 0] - uv[0, 0], uv[1, 1] - uv[0, 1]
        length = max(math.sqrt(dx * dx + dy * dy), 1e-9)
        nx, ny = -dy / length, dx / length
        if (uv[2, 0] - uv[0, 0]) * nx + (uv[2, 1] - uv[0, 1]) * ny > 0.0:  # outward: away from the face
            nx, ny = -nx, -ny
        normal[i, 0], normal[i, 1] = nx, ny
    return X, p, normal


@njit()
def edge_points(Xc, uv, mask, a, b, o, outline, length, step, R, t, fx, fy, cx, cy, outer_px):
    """``features.SilhouetteFeatures._edge_samples`` (its docstring) in one pass: along each edge (end
    points ``a``, ``b``, the seen face's vertex off it ``o``: vertex indices; ``length`` its length on the
    image, ``uv`` the vertices' pixels, ``Xc`` their camera points) points ``step`` apart (one on an edge
    at least half a step long), each kept where the mesh's filled projection ``mask`` is empty
    ``outer_px`` outside it (or the edge is an ``outline`` crease) and full as far inside. Returns the
    kept points in the model frame (pose R, t), and per point its edge's position in ``a``."""
    h, w = mask.shape
    total = 0
    for k in range(a.shape[0]):
        m = int(math.floor(length[k] / step))
        total += max(m, 1) if length[k] >= 0.5 * step else 0
    Xm = np.empty((total, 3))
    which = np.empty(total, np.int64)
    kept = 0
    for k in range(a.shape[0]):
        m = int(math.floor(length[k] / step))
        m = max(m, 1) if length[k] >= 0.5 * step else 0
        if m == 0:
            continue
        ia, ib, io = a[k], b[k], o[k]
        dx = (uv[ib, 0] - uv[ia, 0]) / max(length[k], 1e-9)
        dy = (uv[ib, 1] - uv[ia, 1]) / max(length[k], 1e-9)
        nx, ny = -dy, dx
        if (uv[io, 0] - uv[ia, 0]) * nx + (uv[io, 1] - uv[ia, 1]) * ny > 0.0:  # outward: off the face
            nx, ny = -nx, -ny
        for j in range(m):
            u = (j + 0.5) / m
            X0 = Xc[ia, 0] + u * (Xc[ib, 0] - Xc[ia, 0])
            X1 = Xc[ia, 1] + u * (Xc[ib, 1] - Xc[ia, 1])
            X2 = Xc[ia, 2] + u * (Xc[ib, 2] - Xc[ia, 2])
            px, py = X0 / X2 * fx + cx, X1 / X2 * fy + cy
            ox, oy = px + outer_px * nx, py + outer_px * ny  # the probes, in the frame as floats (NaN: out)
            qx, qy = px - outer_px * nx, py - outer_px * ny
            if not (0.0 <= ox < w and 0.0 <= oy < h and 0.0 <= qx < w and 0.0 <= qy < h):
                continue
            if not ((mask[int(oy), int(ox)] == 0 or outline[k]) and mask[int(qy), int(qx)] == 1):
                continue
            d0, d1, d2 = X0 - t[0], X1 - t[1], X2 - t[2]  # to the model frame: Rᵀ(X − t)
            Xm[kept, 0] = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2
            Xm[kept, 1] = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
            Xm[kept, 2] = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
            which[kept] = k
            kept += 1
    return Xm[:kept], which[:kept]


@njit()
def region_histograms(colour, grey, fg, ring, shift, n_bins):
    """The colour histograms of ``RegionModel.build``: per bin the pixels of ``colour`` (uint8 (H, W, 3)
    BGR, or ``grey`` (H, W, 1); ``shift`` the bits a channel's bin drops) where ``fg`` is set, and where
    ``ring`` is, in one pass over the level (float64 counts, ``n_bins`` each)."""
    h, w = fg.shape
    hf = np.zeros(n_bins)
    hb = np.zeros(n_bins)
    for y in range(h):
        for x in range(w):
            if not (fg[y, x] or ring[y, x]):
                continue
            b = _bin(colour, y, x, grey, shift)
            if fg[y, x]:
                hf[b] += 1.0
            else:
                hb[b] += 1.0
    return hf, hb
