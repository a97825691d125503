"""flightpose.core.camera's virtual camera (the fovea pass): exact pose round trips, the fovea view of a
rendered frame against a direct render of the virtual camera, covariance rotation."""

import dataclasses

import numpy as np
import pytest

from flightpose.core.camera import look_at_rotation, project, virtual_camera, warp_image
from flightpose.core.geometry import random_rotation
from flightpose.core.intrinsics import intrinsics_from_fov
from sim_link.render import Lights, render_target
from sim_link.target import build_swisscube

LIGHTS = Lights(
    np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0]),
    np.ones(3, np.float32),
    np.array([0, 1.0, 0]),
    np.full(3, 0.15, np.float32),
    np.full(3, 0.02, np.float32),
)


def test_look_at_turns_the_direction_onto_the_optical_axis():
    rng = np.random.default_rng(0)
    for d in [*rng.normal(size=(200, 3)), [0, 0, 1.0], [0, 0, -1.0], [1e-9, 0, 1.0]]:
        R = look_at_rotation(d)
        assert R @ R.T == pytest.approx(np.eye(3), abs=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        assert R @ (np.asarray(d) / np.linalg.norm(d)) == pytest.approx([0, 0, 1.0], abs=1e-12)
    with pytest.raises(ValueError, match="direction"):
        look_at_rotation([0, 0, 0])


def test_pose_round_trip_through_the_virtual_camera_is_exact():
    rng = np.random.default_rng(1)
    K = intrinsics_from_fov(1024, 1024, 100.0)
    pts = rng.uniform(-100, 100, (8, 3))
    for _ in range(300):
        R = random_rotation(rng)
        t = np.array([*rng.uniform(-1500, 1500, 2), rng.uniform(180, 1800)])
        est = t + rng.normal(0, 20, 3)  # the wide pass's estimate, a little off
        cam = virtual_camera(est, 178.46, (128, 128), 0.6)
        R_c, t_c = cam.pose_to_virtual(R, t)
        R2, t2 = cam.pose_to_sensor(R_c, t_c)
        assert np.abs(R2 - R).max() < 1e-9 and np.abs(t2 - t).max() < 1e-9
        # the same rays: a point's sensor pixel maps by H onto its virtual pixel
        x_s = project(pts, R, t, K)
        x_v = project(pts, R_c, t_c, cam.K_v)
        h = np.c_[x_s, np.ones(len(x_s))] @ cam.homography(K).T
        assert np.abs(h[:, :2] / h[:, 2:] - x_v).max() < 1e-6
    # the target's diameter spans `fill` of the width at the estimated distance
    cam = virtual_camera([0, 0, 1784.6], 178.46, (128, 128), 0.6)
    assert cam.K_v[0, 0] * 178.46 / 1784.6 == pytest.approx(0.6 * 128)


def test_covariance_turns_with_the_camera():
    rng = np.random.default_rng(2)
    cam = virtual_camera([300.0, -200.0, 900.0], 178.46, (128, 128), 0.6)
    A = rng.normal(size=(6, 6))
    cov_c = A @ A.T
    cov = cam.covariance_to_sensor(cov_c)
    # sampling check: perturb in the virtual frame, map to the sensor, compare second moments
    R_c, t_c = np.eye(3), np.array([0, 0, 900.0])
    d = rng.multivariate_normal(np.zeros(6), cov_c * 1e-8, 20000)
    from flightpose.core.geometry import rodrigues_to_matrix

    R0, t0 = cam.pose_to_sensor(R_c, t_c)
    out = []
    for v in d:
        R, t = cam.pose_to_sensor(rodrigues_to_matrix(v[:3]) @ R_c, t_c + v[3:])
        import cv2

        out.append(np.r_[cv2.Rodrigues(R @ R0.T)[0].ravel(), t - t0])
    emp = np.cov(np.asarray(out).T)
    assert np.abs(emp - cov * 1e-8).max() < 0.05 * np.abs(cov * 1e-8).max()


@pytest.mark.parametrize("depth_d", [1.5, 4.0, 9.0])
def test_fovea_view_matches_a_direct_render_of_the_virtual_camera(depth_d):
    model = build_swisscube()
    rng = np.random.default_rng(int(depth_d * 10))
    R = random_rotation(rng)
    z = depth_d * model.diameter
    t = np.array([0.35 * z, -0.2 * z, z])  # off-axis: the virtual camera must turn
    K = intrinsics_from_fov(1024, 1024, 100.0)

    def composite(layer, w, h):
        img = np.zeros((h, w, 4), np.float32)  # colour and coverage
        x0, y0, x1, y1 = layer.box
        img[y0:y1, x0:x1, :3] = layer.color
        img[y0:y1, x0:x1, 3] = layer.alpha
        return img, layer

    sensor, _ = composite(render_target(model, R, t, K, 1024, 1024, LIGHTS), 1024, 1024)
    cam = virtual_camera(t + np.array([8.0, -5.0, 30.0]), model.diameter, (128, 128), 0.6)
    view = cam.view(sensor, K, border_value=0)
    R_c, t_c = cam.pose_to_virtual(R, t)
    # lights are given in the camera frame: the virtual camera sees them turned by R_v
    lights_v = dataclasses.replace(
        LIGHTS, sun_dir=cam.R_v @ LIGHTS.sun_dir, earth_dir=cam.R_v @ LIGHTS.earth_dir
    )
    direct, layer = composite(render_target(model, R_c, t_c, cam.K_v, 128, 128, lights_v), 128, 128)
    mask = np.zeros((128, 128), bool)
    x0, y0, x1, y1 = layer.box
    mask[y0:y1, x0:x1] = layer.mask
    assert mask.sum() > 500  # the target fills the fovea
    # inside the silhouette (away from its edge) the resampled view is the render. The renderer shades
    # each pixel at its centre (the panel texture is point-sampled) while the view is area-filtered
    # from 1024², so compare the two at the scale both resolve (σ 1.5 px).
    import cv2

    core = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    blur = [cv2.GaussianBlur(np.ascontiguousarray(a[..., :3]), (0, 0), 1.5) for a in (view, direct)]
    err = np.abs(blur[0] - blur[1])[core].mean()
    scale = blur[1][core].mean()
    assert err < 0.2 * scale, (err, scale)
    # and nothing is shifted: the coverages' centroids agree to a few hundredths of a pixel
    wa, wb = view[..., 3], direct[..., 3]
    ys, xs = np.mgrid[0:128, 0:128]
    ca = np.array([(xs * wa).sum(), (ys * wa).sum()]) / wa.sum()
    cb = np.array([(xs * wb).sum(), (ys * wb).sum()]) / wb.sum()
    assert np.abs(ca - cb).max() < 0.05, (ca, cb)
    # the silhouettes coincide
    a, b = wa > 0.5, wb > 0.5
    assert (a & b).sum() / (a | b).sum() > 0.95


def test_warp_image_keeps_the_pixel_edge_convention():
    """A pure 2× reduction maps pixel-edge coordinate x to x/2: a bright 2×2 block at [10, 12) lands
    on output pixel 5 exactly (OpenCV's pixel-centre convention would shift it by a quarter pixel)."""
    img = np.zeros((32, 32), np.float32)
    img[10:12, 10:12] = 1.0
    M = np.array([[0.5, 0, 0], [0, 0.5, 0]])
    out = warp_image(img, M, (16, 16), border_value=0)
    assert out[5, 5] == pytest.approx(1.0, abs=1e-6)
    assert out.sum() == pytest.approx(1.0, abs=1e-6)


def test_training_views_shrink_their_fill_as_the_runtime_fovea_does():
    """export.data.FoveaViews with the runtime's perspective rule: each view's focal length is the one
    flightpose.core.camera.perspective_fill gives at the view's own (jittered) distance; without it the fill
    is constant and the cache key is the one caches had before the rule."""
    from export.data import FoveaViews, cache_key
    from flightpose.core.camera import perspective_fill

    d, size = 180.0, (128, 128)
    t = np.array([40.0, -30.0, 1.3 * d])
    flat = FoveaViews(count=2, fill=0.6, centre_jitter=0.0, zoom_jitter=0.2, seed=3)
    near = FoveaViews(count=2, fill=0.6, centre_jitter=0.0, zoom_jitter=0.2, seed=3, perspective_depth_d=4.0)
    for a, b in zip(flat.cameras(7, t, d, size), near.cameras(7, t, d, size), strict=True):
        z = a.K_v[0, 0] / (0.6 * size[0])  # f_v = fill·w·Z/d: the view's distance in diameters
        assert a.K_v[0, 0] == pytest.approx(0.6 * size[0] * z)
        assert b.K_v[0, 0] == pytest.approx(perspective_fill(0.6, z, 4.0) * size[0] * z)
        assert b.K_v[0, 0] < a.K_v[0, 0]
    assert perspective_fill(0.6, 6.0, 4.0) == 0.6 and perspective_fill(0.6, 1.0, None) == 0.6
    K = np.eye(3)
    assert cache_key("x", "training", size, K, flat) != cache_key("x", "training", size, K, near)
