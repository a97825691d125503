"""sim_link.render: the visible mask is the projected mesh (pixel centres), the image is anti-aliased."""

import numpy as np

from flightpose.core.camera import project
from flightpose.core.geometry import bbox_corners, random_rotation
from flightpose.core.intrinsics import intrinsics_from_fov
from sim_link.render import Lights, rasterize, render_target
from sim_link.target import build_swisscube

LIGHTS = Lights(
    np.array([0, 0, -1.0]),
    np.ones(3, np.float32),
    np.array([0, 1.0, 0]),
    np.full(3, 0.1, np.float32),
    np.full(3, 0.01, np.float32),
)


def projected_silhouette(vertices, faces, R, t, K, w, h):
    """Independent reference: pixel centres inside any projected triangle (float64, no z-buffer)."""
    uv = project(vertices, R, t, K)
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    out = np.zeros((h, w), bool)
    for a, b, c in uv[faces]:
        lo, hi = np.floor(np.min([a, b, c], 0)).astype(int), np.ceil(np.max([a, b, c], 0)).astype(int)
        x0, y0, x1, y1 = max(lo[0], 0), max(lo[1], 0), min(hi[0] + 1, w), min(hi[1] + 1, h)
        if x1 <= x0 or y1 <= y0:
            continue
        X, Y = xs[y0:y1, x0:x1], ys[y0:y1, x0:x1]
        e = [(q[0] - p[0]) * (Y - p[1]) - (q[1] - p[1]) * (X - p[0]) for p, q in ((a, b), (b, c), (c, a))]
        inside = ((e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0)) | ((e[0] <= 0) & (e[1] <= 0) & (e[2] <= 0))
        out[y0:y1, x0:x1] |= inside
    return out


def test_zbuffer_keeps_the_nearest_surface():
    K = intrinsics_from_fov(64, 64, 60.0)
    big = np.array([[-50, -50, 500.0], [50, -50, 500.0], [0, 50, 500.0]])
    small = np.array([[-10, -10, 300.0], [10, -10, 300.0], [0, 10, 300.0]])
    v = np.concatenate([small, big])
    faces = np.array([[0, 2, 1], [3, 5, 4]])  # both face the camera (normals towards -z)
    ras = rasterize(v, faces, K, 64, 64)
    fid = ras.face_id[1::2, 1::2]
    assert (fid == 0).sum() > 0 and (fid == 1).sum() > (fid == 0).sum()
    # Drawn in the other order, the near triangle still wins.
    ras2 = rasterize(v, faces[::-1], K, 64, 64)
    assert ((ras2.face_id[1::2, 1::2] == 1) == (fid == 0)).all()


def test_mask_reproduces_projected_mesh():
    m = build_swisscube()
    rng = np.random.default_rng(0)
    w = h = 96
    K = intrinsics_from_fov(w, h, 100.0)
    for depth_d in (1.2, 3.0, 6.0, 9.5):
        R = random_rotation(rng)
        t = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), depth_d * m.diameter])
        layer = render_target(m, R, t, K, w, h, LIGHTS)
        x0, y0, x1, y1 = layer.box
        mask = np.zeros((h, w), bool)
        mask[y0:y1, x0:x1] = layer.mask
        ref = projected_silhouette(m.vertices, m.faces, R, t, K, w, h)
        iou = (mask & ref).sum() / (mask | ref).sum()
        assert iou >= 0.98, (depth_d, iou)
        # Coverage is fractional on edges (anti-aliasing) and 1 inside.
        assert ((layer.alpha > 0.05) & (layer.alpha < 0.95)).any() and layer.alpha.max() == 1.0
        # The mask lies inside the projected box corners.
        uv = project(bbox_corners(m.vertices), R, t, K)
        ys, xs = np.nonzero(mask)
        assert (xs + 0.5 >= uv[:, 0].min()).all() and (xs + 0.5 <= uv[:, 0].max()).all()
        assert (ys + 0.5 >= uv[:, 1].min()).all() and (ys + 0.5 <= uv[:, 1].max()).all()
