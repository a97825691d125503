"""A z-buffered triangle rasterizer in numpy: exact visibility, Blinn-Phong shading, anti-aliased edges.

Pixel convention (the same as ``flightpose.core.intrinsics.scale_intrinsics``): pixel (row i, column k) covers
[k, k+1) × [i, i+1) and its centre is (k + 0.5, i + 0.5). The visible mask is the z-buffer sampled at
pixel centres, so "pixel centre inside a front triangle of the projected mesh" reproduces it exactly.

Anti-aliasing: the object's crop is rasterized on a grid of half-pixel spacing that contains every
pixel centre *and* every pixel corner; the coverage is brought back to pixels with the separable tent
filter (1/4, 1/2, 1/4). The filter is centred on the pixel centre, so the anti-aliased silhouette has
no sub-pixel shift against the mask and the pose. Shading is computed once per pixel.

Only the crop the object covers is rasterized, per triangle over its own bounding box, with
barycentrics vectorised over that box; ``1/z`` is affine in the image, so depth interpolation is exact.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from flightpose.core.camera import project_camera_points

from .target import PANEL_TEXEL_MM, TargetModel

#: Triangles with a vertex closer than this (mm) are not drawn (the target never comes that close).
NEAR_MM = 1.0


@dataclass(frozen=True)
class Lights:
    """Lighting in the camera frame. Directions point from the target towards the source.

    Irradiances are linear BGR, in units where a white Lambertian face under irradiance 1 facing the
    source has radiance 1 (before exposure).
    """

    sun_dir: np.ndarray
    sun_irradiance: np.ndarray
    earth_dir: np.ndarray
    earth_irradiance: np.ndarray
    ambient: np.ndarray


class TargetLayer(NamedTuple):
    """The rendered object inside its crop box (x0, y0, x1, y1), pixels [x0, x1) × [y0, y1)."""

    box: tuple[int, int, int, int]
    color: np.ndarray  # (h, w, 3) float32 linear radiance, premultiplied by coverage
    alpha: np.ndarray  # (h, w) float32 coverage in [0, 1]
    mask: np.ndarray  # (h, w) bool, pixel centre covered by the object


class Raster(NamedTuple):
    """Half-pixel grid of the crop: sample (i, j) sits at pixel coords (x0 + j/2, y0 + i/2)."""

    box: tuple[int, int, int, int]
    face_id: np.ndarray  # (2h+1, 2w+1) int32, -1 where empty
    inv_z: np.ndarray  # (2h+1, 2w+1) float32, 1/z of the nearest surface (0 where empty)


def _empty_raster() -> Raster:
    return Raster((0, 0, 0, 0), np.full((1, 1), -1, np.int32), np.zeros((1, 1), np.float32))


def _front_faces(
    V: np.ndarray, faces: np.ndarray, K: np.ndarray, face_normals_cam: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The drawn faces (indices: beyond the near plane and front-facing) and every vertex's (u, v)."""
    z = V[:, 2]
    tri = V[faces]  # (M, 3, 3)
    ok = (z[faces] > NEAR_MM).all(axis=1)
    if face_normals_cam is None:
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    else:
        n = face_normals_cam
    ok &= np.einsum("ij,ij->i", n, tri.mean(axis=1)) < 0  # front-facing (towards the camera)
    zs = np.where(z > NEAR_MM, z, 1.0)  # behind the near plane: any finite value (those faces are culled)
    u, v = project_camera_points(np.column_stack([V[:, 0], V[:, 1], zs]), K).T
    return np.flatnonzero(ok), u, v


def _crop_box(fu: np.ndarray, fv: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """The pixel box (x0, y0, x1, y1) around the drawn faces' vertices, one pixel of margin; None if empty."""
    x0 = int(np.clip(np.floor(fu.min()) - 1, 0, width))
    x1 = int(np.clip(np.ceil(fu.max()) + 1, 0, width))
    y0 = int(np.clip(np.floor(fv.min()) - 1, 0, height))
    y1 = int(np.clip(np.ceil(fv.max()) + 1, 0, height))
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def _barycentric_planes(GX: np.ndarray, GY: np.ndarray, IZ: np.ndarray):
    """Per triangle (half-pixel grid vertices GX, GY; 1/z per vertex IZ): the barycentric coordinates as
    affine functions lambda_k = A_k x + B_k y + C_k, and 1/z = sum_k lambda_k / z_k = Az x + Bz y + Cz.
    Returns (good: non-degenerate, A, B, C, Az, Bz, Cz)."""
    x_0, x_1, x_2 = GX.T
    y_0, y_1, y_2 = GY.T
    area = (x_1 - x_0) * (y_2 - y_0) - (x_2 - x_0) * (y_1 - y_0)
    good = np.abs(area) > 1e-9
    area = np.where(good, area, 1.0)
    A = np.stack([y_1 - y_2, y_2 - y_0, y_0 - y_1], 1) / area[:, None]
    B = np.stack([x_2 - x_1, x_0 - x_2, x_1 - x_0], 1) / area[:, None]
    C = np.stack([x_1 * y_2 - x_2 * y_1, x_2 * y_0 - x_0 * y_2, x_0 * y_1 - x_1 * y_0], 1) / area[:, None]
    Az, Bz, Cz = (A * IZ).sum(1), (B * IZ).sum(1), (C * IZ).sum(1)
    return good, A, B, C, Az, Bz, Cz


def rasterize(
    vertices_cam: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    face_normals_cam: np.ndarray | None = None,
) -> Raster:
    """Z-buffer the front-facing triangles of a mesh given in camera coordinates (mm)."""
    V = np.asarray(vertices_cam, np.float64)
    keep, u, v = _front_faces(V, faces, K, face_normals_cam)
    if len(keep) == 0:
        return _empty_raster()
    fu, fv = u[faces[keep]], v[faces[keep]]
    box = _crop_box(fu, fv, width, height)
    if box is None:
        return _empty_raster()
    x0, y0, x1, y1 = box
    gw, gh = 2 * (x1 - x0) + 1, 2 * (y1 - y0) + 1
    zbuf = np.zeros((gh, gw), np.float32)
    fid = np.full((gh, gw), -1, np.int32)
    # Half-pixel grid coordinates of the vertices.
    GX, GY = 2.0 * (fu - x0), 2.0 * (fv - y0)
    IZ = 1.0 / V[:, 2][faces[keep]]
    jlo = np.clip(np.ceil(GX.min(1)), 0, gw).astype(int)
    jhi = np.clip(np.floor(GX.max(1)) + 1, 0, gw).astype(int)
    ilo = np.clip(np.ceil(GY.min(1)), 0, gh).astype(int)
    ihi = np.clip(np.floor(GY.max(1)) + 1, 0, gh).astype(int)
    good, A, B, C, Az, Bz, Cz = _barycentric_planes(GX, GY, IZ)
    xs_all = np.arange(gw, dtype=np.float32)
    ys_all = np.arange(gh, dtype=np.float32)
    for k in np.flatnonzero(good & (jhi > jlo) & (ihi > ilo)):
        ja, jb, ia, ib = jlo[k], jhi[k], ilo[k], ihi[k]
        xs, ys = xs_all[ja:jb], ys_all[ia:ib]
        a, b, c = A[k].astype(np.float32), B[k].astype(np.float32), C[k].astype(np.float32)
        lam = np.minimum(
            np.minimum(
                (a[0] * xs)[None, :] + (b[0] * ys + c[0])[:, None],
                (a[1] * xs)[None, :] + (b[1] * ys + c[1])[:, None],
            ),
            (a[2] * xs)[None, :] + (b[2] * ys + c[2])[:, None],
        )
        iz = (np.float32(Az[k]) * xs)[None, :] + (np.float32(Bz[k]) * ys + np.float32(Cz[k]))[:, None]
        zb = zbuf[ia:ib, ja:jb]
        win = (lam >= 0) & (iz > zb)
        zb[win] = iz[win]
        fid[ia:ib, ja:jb][win] = keep[k]
    return Raster((x0, y0, x1, y1), fid, zbuf)


def _tent_downsample(a: np.ndarray) -> np.ndarray:
    """(2h+1, 2w+1, ...) half-pixel samples → (h, w, ...) pixels, weights (1/4, 1/2, 1/4) per axis."""
    a = 0.25 * a[0:-1:2] + 0.5 * a[1::2] + 0.25 * a[2::2]
    return 0.25 * a[:, 0:-1:2] + 0.5 * a[:, 1::2] + 0.25 * a[:, 2::2]


def surface_materials(model: TargetModel, face: np.ndarray, X_model: np.ndarray) -> np.ndarray:
    """Material index per sample: the face's, or the panel's material map at the model point."""
    mat = model.face_material[face]
    panel = model.face_panel[face]
    present = np.flatnonzero(np.bincount(face, minlength=len(model.faces)))
    for p_index in np.unique(model.face_panel[present]):
        if p_index < 0:
            continue
        p = model.panels[p_index]
        sel = np.flatnonzero(panel == p_index)
        rows, cols = p.material_map.shape
        col = np.clip(((X_model[sel, p.a_axis] - p.origin[0]) / PANEL_TEXEL_MM).astype(np.int64), 0, cols - 1)
        row = np.clip(((X_model[sel, p.b_axis] - p.origin[1]) / PANEL_TEXEL_MM).astype(np.int64), 0, rows - 1)
        mat[sel] = p.material_map[row, col]
    return mat


#: Where to look for a covered sample when a pixel's centre is empty (edge pixels): its 8 neighbours
#: on the half-pixel grid, as offsets from the centre sample.
_NEIGHBOURS = ((0, -1), (0, 1), (-1, 0), (1, 0), (-1, -1), (-1, 1), (1, -1), (1, 1))


def _representative_samples(covered: np.ndarray, h: int, w: int) -> np.ndarray:
    """Per pixel of the (h, w) crop, the flat index into the half-pixel grid of the sample it is shaded
    at: its centre, or on the silhouette its first covered neighbour (``_NEIGHBOURS``); -1 where none."""
    gw = covered.shape[1]
    ci, cj = np.mgrid[1 : 2 * h : 2, 1 : 2 * w : 2]
    rep = np.where(covered[1::2, 1::2], ci * gw + cj, -1)
    for di, dj in _NEIGHBOURS:
        todo = (rep < 0) & covered[1 + di :: 2, 1 + dj :: 2][:h, :w]
        rep[todo] = ((ci + di) * gw + cj + dj)[todo]
    return rep


def _sample_points(ras: Raster, idx: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame point of each half-pixel sample (flat indices ``idx``): X = ray / (1/z), with
    ray = ((u - cx)/fx, (v - cy)/fy, 1)."""
    x0, y0 = ras.box[:2]
    gi, gj = np.divmod(idx, ras.face_id.shape[1])
    z = 1.0 / ras.inv_z.ravel()[idx]
    X = np.empty((len(idx), 3), np.float32)
    X[:, 0] = (x0 + 0.5 * gj - K[0, 2]) / K[0, 0] * z
    X[:, 1] = (y0 + 0.5 * gi - K[1, 2]) / K[1, 1] * z
    X[:, 2] = z
    return X


def _shade(
    model: TargetModel,
    lights: Lights,
    normals_cam: np.ndarray,
    face: np.ndarray,
    X: np.ndarray,
    mat: np.ndarray,
) -> np.ndarray:
    """Linear radiance (n, 3) of samples at camera points X on faces ``face`` of materials ``mat``: Lambert
    terms per (flat) face, Blinn-Phong per sample."""
    albedo = np.array([m.albedo for m in model.materials], np.float32)[mat]
    ks = np.array([m.specular for m in model.materials], np.float32)[mat]
    shin = np.array([m.shininess for m in model.materials], np.float32)[mat]
    Ls = np.asarray(lights.sun_dir, np.float32)
    Le = np.asarray(lights.earth_dir, np.float32)
    E_sun = np.asarray(lights.sun_irradiance, np.float32)
    # Per face (flat): Lambert terms.
    nf = normals_cam.astype(np.float32)
    ndl_f = np.maximum(nf @ Ls, 0.0)
    E_earth = np.asarray(lights.earth_irradiance, np.float32)
    irr_f = (
        ndl_f[:, None] * E_sun
        + np.maximum(nf @ Le, 0.0)[:, None] * E_earth
        + np.asarray(lights.ambient, np.float32)
    )
    # Per pixel: Blinn-Phong, normalised by (s + 8) / 8π so that shiny surfaces give small bright glints.
    half = Ls - X / np.linalg.norm(X, axis=1, keepdims=True)
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-6)
    ndh = np.maximum(np.einsum("ij,ij->i", nf[face], half), 0.0)
    spec = ks * (shin + 8.0) / np.float32(8.0 * np.pi) * np.power(ndh, shin) * ndl_f[face]
    return albedo * irr_f[face] + spec[:, None] * E_sun


def render_target(
    model: TargetModel,
    R: np.ndarray,
    t_mm: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    lights: Lights,
) -> TargetLayer:
    """Rasterize and shade the target at pose (R, t) (model → camera, mm) in a width × height image.

    Each pixel is shaded once, at its centre sample (or, on the silhouette, at a covered neighbour
    sample) and weighted by its tent-filtered coverage: the silhouette is anti-aliased, the shading is
    per pixel. Lambert terms are constant over a flat face; the Blinn-Phong term is per pixel.
    """
    R = np.asarray(R, np.float64)
    t = np.asarray(t_mm, np.float64).reshape(3)
    Vc = model.vertices @ R.T + t
    normals_cam = model.face_normals @ R.T
    ras = rasterize(Vc, model.faces, K, width, height, normals_cam)
    x0, y0, x1, y1 = ras.box
    h, w = y1 - y0, x1 - x0
    if h <= 0 or w <= 0:
        z = np.zeros((0, 0), np.float32)
        return TargetLayer(ras.box, np.zeros((0, 0, 3), np.float32), z, z.astype(bool))
    covered = ras.face_id >= 0
    alpha = _tent_downsample(covered.astype(np.float32))
    mask = covered[1::2, 1::2]
    rep = _representative_samples(covered, h, w)
    pix = np.flatnonzero(rep >= 0)
    idx = rep.ravel()[pix]
    face = ras.face_id.ravel()[idx]
    X = _sample_points(ras, idx, K)
    mat = surface_materials(model, face, (X - t.astype(np.float32)) @ R.astype(np.float32))
    radiance = _shade(model, lights, normals_cam, face, X, mat)
    color = np.zeros((h * w, 3), np.float32)
    color[pix] = radiance * alpha.ravel()[pix, None]
    return TargetLayer(ras.box, color.reshape(h, w, 3), np.ascontiguousarray(alpha), mask)
