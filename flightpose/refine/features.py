"""The features the refinement measures: the outer silhouette's moving edges of one target.

``SilhouetteFeatures`` samples the mesh of an ``EdgeModel`` (``flightpose.refine.edge_model``: the welded
mesh, its contour-candidate edges, the face normals and regions, per edge its part and that part's width)
at a pose, and finds each sample's image edge; the estimator (``flightpose.refine.solver``) moves the pose
until they agree.

- **Visibility** (per sampling): an edge is on the *contour generator* when one of its faces faces the
  camera and the other does not; a point sampled on it is on the *outer silhouette* when the filled
  projection of the whole mesh (``cv2.fillPoly``: the union of a closed mesh's triangles is its
  silhouette) is empty just outside it and full just inside. Occluded contour points and points where
  another part sticks out are dropped, so a hidden edge is never sampled. A part too narrow on the image
  to show two separable edges (a tape antenna far away) gives no samples.
- **Shading**: the image shows the outline of what is lit, not always the mesh's silhouette. Per flat
  region (a box side: faces joined across non-crease edges) seen at the pose, its contrast on the
  level's image (regions drawn far to near, ``cv2.fillConvexPoly``) to the background's median — the
  ``unseen_percentile`` of its interior pixels' contrast, so that a side whose panels are the colour of
  the Earth behind it still counts by its rails: a region whose contrast is under ``unseen_contrast`` of
  the most contrasted region's is *unseen* (an unlit side against black space). Its outer edges are not
  sampled — no image edge lies there, and the fit would otherwise pull them onto the lit side's edge,
  turning and shrinking the box — and its creases with seen regions are sampled instead, as the outline
  of the lit part.
- **Search** along each point's outward normal ``n`` on a 1-D profile of the linearised grey image (the
  camera's response curve undone, so the optics blur is a symmetric kernel): the derivative's peak of the
  model edge's voted polarity (``flightpose.refine.edge_search``; a bright Earth behind one edge and black
  space behind the next each get their own sign). Where the artifact knows the band of another material
  framing the faces (``RefineSpec.edge_band_mm``: the rails), the *profile model* places the silhouette
  step itself — two blurred steps, background → band → panel, fitted per point — instead of the bare
  peak, which the band's inner step pulls off the silhouette by a frame's lighting; the model is fitted
  once per sampling of the silhouette and its offsets reused while the pose moves less than
  ``resample_px``.
- **Region** (``flightpose.refine.region``): each candidate edge along a line weighted by how well the
  frame's colours agree that the target lies inside it and its background outside it (histograms of
  the target and of a ring around it, per level), so that neither the rail's inner edge nor the
  Earth's limb next to the silhouette captures a point where the appearance tells them apart. What remains of the image edge's outward offset against apparent size
  (``RefineSpec.edge_bias``, measured at true poses) is the edge bias the residuals are taken against.

Pixel convention: pixel-edge coordinates, pixel k covers [k, k+1) (``flightpose.core.camera``); OpenCV's
samplers take pixel centres at integers, so positions are shifted by ½ where they are sampled.
"""

from __future__ import annotations

import cv2
import numpy as np

from flightpose.refine.config import RefineConfig
from flightpose.refine.edge_kernels import edge_points, project_lines
from flightpose.refine.edge_model import EdgeModel
from flightpose.refine.edge_search import band_widths_px, median, search_edges
from flightpose.refine.region import RegionModel

__all__ = ["SilhouetteFeatures", "project_samples"]


def project_samples(samples, R: np.ndarray, t: np.ndarray, K: np.ndarray):
    """Model-frame samples (``samples``) at pose (R, t): camera points, pixels, outward normals. The
    samples stay on the outer silhouette while the pose moves a little, so an iteration re-projects
    them and re-draws visibility only when the pose has moved (``flightpose.refine.solver.fit_level``)."""
    Xm, Am, Bm, Om, _ = samples
    f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
    return project_lines(
        f64(Xm), f64(Am), f64(Bm), f64(Om), f64(R), f64(t).reshape(3), K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    )  # compiled (flightpose.refine.edge_kernels; project_samples_numpy the array version)


def project_samples_numpy(samples, R: np.ndarray, t: np.ndarray, K: np.ndarray):
    """``project_samples`` written in numpy: the array version the kernel is tested against."""
    Xm, Am, Bm, Om, _ = samples
    f, c = np.diag(K)[:2], K[:2, 2]
    X = Xm @ R.T + t
    P = np.stack([X, Am @ R.T + t, Bm @ R.T + t, Om @ R.T + t])
    uv = P[..., :2] / P[..., 2:3] * f + c
    p, pa, pb, po = uv
    d = pb - pa
    d /= np.maximum(np.linalg.norm(d, axis=1), 1e-9)[:, None]
    n = np.stack([-d[:, 1], d[:, 0]], 1)
    n[np.einsum("ij,ij->i", po - pa, n) > 0] *= -1.0  # outward: away from the seen face's far vertex
    return X, p, n


class SilhouetteFeatures:
    """The outer-silhouette samples of one target (an ``EdgeModel``) and their image edges: what the
    refinement measures at a pose."""

    def __init__(
        self,
        model: EdgeModel,
        config: RefineConfig,
        edge_bias: list[tuple[float, float]] | tuple = (),
        band_mm: float = 0.0,
    ):
        self.model = model
        self.config = config
        self.band_mm = float(band_mm)  # the profile model's band (RefineSpec.edge_band_mm); 0: the bare peak
        table = np.asarray(edge_bias, np.float64).reshape(-1, 2)
        self.edge_bias = table[np.argsort(table[:, 0])] if len(table) else table
        # the mesh's box diagonal (antennas included): the apparent extent that schedules the levels
        self.diameter = float(np.linalg.norm(np.ptp(model.vertices, axis=0)))
        c = self.config
        n_half = int(round(c.search_px / c.sample_px))
        self.offsets = (np.arange(-n_half, n_half + 1) * c.sample_px).astype(np.float32)

    def bias_px(self, K: np.ndarray, t: np.ndarray) -> float:
        """The expected outward offset of the image edge (pixels of the level whose camera is ``K``)."""
        if not len(self.edge_bias):
            return 0.0
        size = float(K[0, 0]) * self.diameter / max(float(t[2]), 1e-6)
        return float(np.interp(size, self.edge_bias[:, 0], self.edge_bias[:, 1]))

    def silhouette(
        self, R: np.ndarray, t: np.ndarray, K: np.ndarray, shape_hw, step_px: float, image=None, cache=None
    ):
        """Outer-silhouette samples at pose (R, t) in a camera K over an image of ``shape_hw``:
        (X camera-frame points (N, 3), p pixels (N, 2), n outward unit normals (N, 2), edge ids (N,)).
        """
        samples = self.samples(R, t, K, shape_hw, step_px, image, cache)
        return (*project_samples(samples, R, t, K), samples[-1])

    def samples(
        self, R: np.ndarray, t: np.ndarray, K: np.ndarray, shape_hw, step_px: float, image=None, cache=None
    ):
        """The outer-silhouette samples at pose (R, t), in the model frame: (points (N, 3), their edges'
        end points (N, 3) × 2, the seen face's vertex off the edge (N, 3), edge ids (N,)). With the
        level's ``image`` and ``RefineConfig.unseen_contrast``, the outline of what the image shows:
        an unseen region's outer edges are left out and its creases with seen regions sampled; a
        ``cache`` dict keeps that judgement for the next calls (one level of the refinement: the
        pose moves by a pixel or two between them, the regions' brightness does not; measured on
        validation: the refinement 2.6× faster, 3 of 550 frames fewer within ADD-0.1d)."""
        Xc, uv, mask, e, seen_face, outline = self._sampled_edges(R, t, K, shape_hw, image, cache)
        z3 = np.zeros((0, 3))
        empty = (z3, z3, z3, z3, np.zeros(0, np.int64))
        if len(e) == 0:
            return empty
        found = self._edge_samples(R, t, K, Xc, uv, mask, e, seen_face, outline, step_px)
        return empty if found is None else found

    def _sampled_edges(self, R, t, K, shape_hw, image, cache):
        """The edges to sample at pose (R, t): the contour generator's (less an unseen region's outer
        edges) and the outline creases of what the image shows, without parts too narrow on the image;
        with the camera-frame vertices ``Xc``, their pixels ``uv``, the mesh's filled projection, per
        edge the face whose far vertex is inward, and which edges are outline creases."""
        m, c = self.model, self.config
        Xc = m.vertices @ R.T + t
        z = Xc[:, 2]
        uv = Xc[:, :2] / z[:, None] * np.diag(K)[:2] + K[:2, 2]
        nc = m.face_normals @ R.T
        centroid = m.face_centroids @ R.T + t
        front = np.einsum("ij,ij->i", nc, centroid) < 0.0
        f0, f1 = m.edge_faces[:, 0], m.edge_faces[:, 1]
        contour = front[f0] != front[f1]
        contour |= (f0 == f1) & front[f0]
        seen_face = np.where(front[f0], f0, f1)
        h, w = shape_hw
        mask = self.mask(uv, (h, w))
        outline = np.zeros(len(f0), bool)
        if image is not None and c.unseen_contrast is not None:
            if cache is not None and "unseen" in cache:
                unseen = cache["unseen"]
            else:
                unseen = self.unseen_regions(image, uv, Xc, front, mask)
                if cache is not None:
                    cache["unseen"] = unseen
            if unseen is not None:
                r0, r1 = m.face_region[f0], m.face_region[f1]
                contour &= ~unseen[m.face_region[seen_face]]
                facing = -np.einsum("ij,ij->i", nc, centroid) / np.linalg.norm(centroid, axis=1)
                outline = (r0 != r1) & front[f0] & front[f1] & (unseen[r0] != unseen[r1])
                outline &= (facing[f0] > c.crease_min_cos) & (facing[f1] > c.crease_min_cos)
                seen_face = np.where(outline & unseen[r0], f1, seen_face)
                seen_face = np.where(outline & unseen[r1], f0, seen_face)
        e = np.flatnonzero(contour | outline)
        if len(e):  # parts too narrow on the image to show two separable edges
            zmid = 0.5 * (z[m.edges[e, 0]] + z[m.edges[e, 1]])
            e = e[m.edge_width_mm[e] * K[0, 0] / zmid >= c.min_width_px]
        return Xc, uv, mask, e, seen_face, outline

    def _edge_samples(self, R, t, K, Xc, uv, mask, e, seen_face, outline, step_px):
        """Points spaced along the edges ``e`` (``_sampled_edges``) that lie on the outer silhouette, in
        the model frame (the ``samples`` tuple); None when the edges are too short to hold one. Compiled
        (``edge_kernels.edge_points``; ``_edge_samples_numpy`` the array version)."""
        m, c = self.model, self.config
        a, b = m.edges[e, 0], m.edges[e, 1]
        length = np.linalg.norm(uv[b] - uv[a], axis=1)
        step = max(step_px, float(length.sum()) / c.max_points)
        if not np.any(length >= 0.5 * step):
            return None
        o = m.edge_opposite[e, np.where(seen_face[e] == m.edge_faces[e, 0], 0, 1)]
        f64 = lambda v: np.ascontiguousarray(v, np.float64)  # noqa: E731
        Xm, which = edge_points(
            f64(Xc), f64(uv), np.ascontiguousarray(mask, np.uint8), a, b, o, np.ascontiguousarray(outline[e]),
            length, step, f64(R), f64(t).reshape(3), K[0, 0], K[1, 1], K[0, 2], K[1, 2], c.outer_px,
        )  # fmt: skip
        return Xm, m.vertices[a[which]], m.vertices[b[which]], m.vertices[o[which]], e[which]

    def _edge_samples_numpy(self, R, t, K, Xc, uv, mask, e, seen_face, outline, step_px):
        """``_edge_samples`` written in numpy: the array version the kernel is tested against."""
        m, c = self.model, self.config
        f0 = m.edge_faces[:, 0]
        h, w = mask.shape
        a, b = m.edges[e, 0], m.edges[e, 1]
        pa, pb = uv[a], uv[b]
        length = np.linalg.norm(pb - pa, axis=1)
        total = float(length.sum())
        step = max(step_px, total / c.max_points)
        n_per = np.floor(length / step).astype(np.int64)
        n_per = np.where(length >= 0.5 * step, np.maximum(n_per, 1), 0)
        if n_per.sum() == 0:
            return None
        idx = np.repeat(np.arange(len(e)), n_per)
        first = np.repeat(np.cumsum(n_per) - n_per, n_per)
        u = (np.arange(len(idx)) - first + 0.5) / n_per[idx]
        X = Xc[a[idx]] + u[:, None] * (Xc[b[idx]] - Xc[a[idx]])
        p = X[:, :2] / X[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
        d = (pb - pa)[idx] / np.maximum(length[idx], 1e-9)[:, None]
        n = np.stack([-d[:, 1], d[:, 0]], 1)
        # outward: away from the seen face's vertex off the edge
        seen = np.where(seen_face[e] == f0[e], 0, 1)
        opp = uv[m.edge_opposite[e, seen]][idx]
        flip = np.einsum("ij,ij->i", opp - pa[idx], n) > 0
        n[flip] *= -1.0
        # the outer silhouette: the mesh's filled projection empty just outside, full just inside (an
        # unseen region's crease: full inside, the unseen region outside)
        out = p + c.outer_px * n
        inn = p - c.outer_px * n
        oi, ii = np.floor(out).astype(np.int64), np.floor(inn).astype(np.int64)
        inside = (oi[:, 0] >= 0) & (oi[:, 0] < w) & (oi[:, 1] >= 0) & (oi[:, 1] < h)
        inside &= (ii[:, 0] >= 0) & (ii[:, 0] < w) & (ii[:, 1] >= 0) & (ii[:, 1] < h)
        keep = np.zeros(len(p), bool)
        k = np.flatnonzero(inside)
        keep[k] = ((mask[oi[k, 1], oi[k, 0]] == 0) | outline[e][idx[k]]) & (mask[ii[k, 1], ii[k, 0]] == 1)
        ka = idx[keep]
        to_model = lambda Y: (Y - t) @ R  # noqa: E731
        return (
            to_model(X[keep]),
            m.vertices[a[ka]],
            m.vertices[b[ka]],
            m.vertices[m.edge_opposite[e, seen][ka]],
            e[ka],
        )

    def unseen_regions(self, image, uv, Xc, front, mask) -> np.ndarray | None:
        """Per flat region, whether it is unseen at this pose: seen from the camera but as bright as
        the background (``RefineConfig.unseen_contrast``): the ``unseen_percentile`` of its interior
        pixels' contrast to the background (a lit side whose panels match the Earth behind it still
        shows its rails), or its mean colour's; None when nothing can be judged."""
        m, c = self.model, self.config
        h, w = mask.shape
        labels = np.zeros((h, w), np.uint8)
        q = np.round(uv * 16.0 - 8.0).astype(np.int32)
        faces = np.flatnonzero(front)
        if not len(faces):  # no region seen: none to judge
            return None
        faces = faces[np.argsort(-Xc[:, 2][m.faces[faces]].mean(1))]  # far to near: nearer on top
        polygons = q[m.faces[faces]]
        for polygon, label in zip(polygons, (m.face_region[faces] + 1).tolist(), strict=True):
            cv2.fillConvexPoly(labels, polygon, label, cv2.LINE_8, 4)
        # the regions' sums over the rectangle the faces were drawn in: the same pixels in the same order
        x0, y0 = np.clip(polygons.reshape(-1, 2).min(0) // 16 - 1, 0, [w, h])
        x1, y1 = np.clip(polygons.reshape(-1, 2).max(0) // 16 + 2, 0, [w, h])
        n_regions = int(m.face_region.max()) + 1
        lab = labels[y0:y1, x0:x1].reshape(-1)
        px = np.bincount(lab, minlength=n_regions + 1)[1:]
        channels = 1 if image.ndim == 2 else image.shape[2]  # explicit: the rectangle may be empty
        inside = image[y0:y1, x0:x1].reshape(len(lab), channels)
        sums = [
            np.bincount(lab, weights=inside[:, k], minlength=n_regions + 1)[1:]
            for k in range(inside.shape[1])
        ]
        mean = np.stack(sums, 1) / np.maximum(px, 1)[:, None]
        background = mask.reshape(-1) == 0
        if np.count_nonzero(background) < 16:
            return None
        judged = px >= c.region_min_px
        if not judged.any():
            return None
        # the background's level: its median over every other row and column (a near target's level
        # holds 10⁴–10⁵ background pixels; measured on four validation sets, 5 of 1,339 answers other
        # than over all of them, ADD-0.1d unchanged, at a quarter of the sort)
        sub = mask[::2, ::2].reshape(-1) == 0
        pixels, background = (image[::2, ::2], sub) if np.count_nonzero(sub) >= 16 else (image, background)
        pixels = pixels.reshape(len(background), -1)
        level = np.array([median(pixels[:, k][background]) for k in range(pixels.shape[1])])
        contrast = np.linalg.norm(mean - level, axis=1)  # the mean colour's (a region without interior)
        if c.unseen_percentile is not None:  # the interior's (border pixels mix the neighbours')
            inner = _interior(labels[y0:y1, x0:x1]).reshape(-1)
            counts = np.bincount(lab[inner], minlength=n_regions + 1)[1:]
            got = _region_percentile(
                lab[inner], np.linalg.norm(inside[inner] - level, axis=1), counts, c.unseen_percentile
            )
            contrast = np.where(counts >= c.region_min_px, got, contrast)
        unseen = judged & (contrast < c.unseen_contrast * float(contrast[judged].max()))
        return unseen

    def mask(self, uv: np.ndarray, shape_hw) -> np.ndarray:
        """The filled projection of the mesh (vertices projected to ``uv``, pixel-edge coordinates): a
        convex part's silhouette is its vertices' hull, any other part is filled triangle by triangle."""
        m = self.model
        mask = np.zeros(shape_hw, np.uint8)
        q = np.round(uv * 16.0 - 8.0).astype(np.int32)  # 4 sub-pixel bits, pixel-centre convention
        for p, convex in enumerate(m.part_convex):
            if convex:
                hull = cv2.convexHull(q[m.part_vertices[p]])
                cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
            else:
                for tri in q[m.faces[m.vertex_part[m.faces[:, 0]] == p]]:
                    cv2.fillConvexPoly(mask, tri, 1, lineType=cv2.LINE_8, shift=4)
        return mask

    def search(
        self, image, p: np.ndarray, n: np.ndarray, edge_ids: np.ndarray, band_px=None, bias=None, region=None
    ):
        """Per point, the signed offset along ``n`` of the image edge of its model edge's polarity,
        and whether one stands above the noise: (d (N,), found (N,) bool, strength (N,), bias (N,));
        with the points' band widths ``band_px``, the silhouette step under the profile model, or a
        ``bias`` already fitted for these samples; ``region`` the region term's weights along the lines
        (``region_weights``) (``flightpose.refine.edge_search.search_edges``)."""
        c = self.config
        return search_edges(
            image, p, n, edge_ids, self.offsets, c.search_px, c.noise_k, band_px, bias, region
        )

    def region_model(self, L, R: np.ndarray, t: np.ndarray) -> RegionModel | None:
        """The region term's statistics on level ``L`` (its colour image) at pose (R, t); None when the
        region term is off (``RefineConfig.region_temperature`` None) or the level has no colour image."""
        c = self.config
        if c.region_temperature is None or L.colour is None:
            return None
        Xc = self.model.vertices @ R.T + t
        if np.any(Xc[:, 2] <= 1e-6):
            return None
        uv = Xc[:, :2] / Xc[:, 2:3] * np.diag(L.K)[:2] + L.K[:2, 2]
        return RegionModel.build(L.colour, self.mask(uv, L.colour.shape[:2]), c.region_ring_px, c.region_clip)

    def region_weights(
        self, region: RegionModel | None, L, p: np.ndarray, n: np.ndarray, coarseness: int = 0
    ):
        """The region term's weights along the search lines of points ``p`` (normals ``n``) on level ``L``,
        ``coarseness`` levels above the finest (the temperature × ``region_coarse_factor`` a level); None
        without a region model. An outline crease's line weighs as a silhouette's: where the side judged
        unseen beyond it looks like the target after all, its candidates further out win, and the robust
        weights then set the point aside (measured on validation: better than leaving the creases' lines
        to the edges alone, and than dropping those points)."""
        if region is None:
            return None
        c = self.config
        return region.line_weights(
            L.colour, p, n, self.offsets, c.region_temperature * c.region_coarse_factor**coarseness
        )

    def band_px(self, samples, R: np.ndarray, t: np.ndarray, K: np.ndarray, n: np.ndarray):
        """The samples' band widths for the profile model (pixels of camera ``K``); None without a band."""
        if not self.band_mm > 0.0:
            return None
        return band_widths_px(samples, R, t, K, n, self.band_mm)


def _interior(labels: np.ndarray) -> np.ndarray:
    """The pixels of a label image whose four neighbours carry the same label (a region's border
    pixels mix its neighbours' colours, more so at a coarse level)."""
    same = np.zeros(labels.shape, bool)
    same[1:-1, 1:-1] = (
        (labels[1:-1, 1:-1] == labels[:-2, 1:-1])
        & (labels[1:-1, 1:-1] == labels[2:, 1:-1])
        & (labels[1:-1, 1:-1] == labels[1:-1, :-2])
        & (labels[1:-1, 1:-1] == labels[1:-1, 2:])
    )
    return same


def _region_percentile(
    labels: np.ndarray, values: np.ndarray, counts: np.ndarray, q: float, bins: int = 256
) -> np.ndarray:
    """Per region (``labels`` 1…R, 0 unlabelled; ``counts`` its pixels) the ``q``-th percentile (0–100,
    the nearest rank) of ``values`` ≥ 0, to 1/``bins`` of their largest (one histogram per region, in
    one pass: a near target's regions hold 10⁵ pixels and the judgement runs at every level); 0 for a
    region without pixels."""
    out = np.zeros(len(counts))
    keep = labels > 0
    lab, val = labels[keep].astype(np.int64), values[keep]
    top = float(val.max()) if len(val) else 0.0
    if top <= 0.0:
        return out
    b = np.minimum((val * (bins / top)).astype(np.int64), bins - 1)
    hist = np.bincount((lab - 1) * bins + b, minlength=len(counts) * bins).reshape(len(counts), bins)
    rank = np.floor((q / 100.0) * np.maximum(counts - 1, 0)) + 1  # 1-based
    reached = np.cumsum(hist, axis=1) >= rank[:, None]
    has = counts > 0
    out[has] = (np.argmax(reached[has], axis=1) + 0.5) * (top / bins)
    return out
