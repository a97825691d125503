"""The WDR losses: the 3D ray-projection loss is zero for perfect predictions and does not change
when the object moves along the optical axis with a fixed 3D error; the 2D pixel loss does."""

import numpy as np
import pytest
import torch

from export.losses import pixel_loss, range_loss, ray_projection_loss, sigmoid_focal_loss
from flightpose.core.geometry import bbox_corners, random_rotation
from flightpose.core.intrinsics import SWISSCUBE_K_INT

K = torch.tensor(SWISSCUBE_K_INT, dtype=torch.float64)
KEYPOINTS = bbox_corners(np.array([[-50.0, -40.0, -30.0], [50.0, 40.0, 30.0]]))
DIAMETER = float(np.linalg.norm([100.0, 80.0, 60.0]))


def _project(X: np.ndarray) -> np.ndarray:
    uvw = X @ SWISSCUBE_K_INT.T
    return uvw[..., :2] / uvw[..., 2:]


def _camera_corners(R, t):
    return KEYPOINTS @ R.T + t


def _loss3d(pred_px, X):
    return ray_projection_loss(
        torch.tensor(pred_px[None]), torch.tensor(X[None]), K, torch.tensor([DIAMETER], dtype=torch.float64)
    ).item()


def _with_3d_error(X: np.ndarray, error: float, rng) -> np.ndarray:
    """Pixels whose rays miss each corner X by exactly ``error`` mm (perpendicular to the ray)."""
    out = []
    for x in X:
        ray = x / np.linalg.norm(x)
        u = np.cross(ray, rng.normal(size=3))
        u /= np.linalg.norm(u)
        theta = np.arcsin(error / np.linalg.norm(x))  # |X − V X| = |X| sin θ
        out.append(np.cos(theta) * ray + np.sin(theta) * u)
    return _project(np.asarray(out))


def test_3d_loss_is_zero_for_perfect_predictions():
    rng = np.random.default_rng(0)
    for depth in (1.0, 4.0, 10.0):
        X = _camera_corners(random_rotation(rng), np.array([30.0, -20.0, depth * DIAMETER]))
        assert _loss3d(_project(X), X) == pytest.approx(0.0, abs=1e-12)


def test_3d_loss_is_invariant_along_the_optical_axis_and_2d_loss_is_not():
    rng = np.random.default_rng(1)
    R = random_rotation(rng)
    error = 0.01 * DIAMETER  # below SmoothL1's transition (0.02 d): 0.5 (e/d)² / β per corner
    losses3d, losses2d = [], []
    for depth in (1.5, 3.0, 6.0, 10.0):
        X = _camera_corners(R, np.array([0.0, 0.0, depth * DIAMETER]))
        pred = _with_3d_error(X, error, np.random.default_rng(2))
        losses3d.append(_loss3d(pred, X))
        losses2d.append(pixel_loss(torch.tensor(pred[None]), torch.tensor(_project(X)[None])).item())
    expected = 8 * 0.5 * 0.01**2 / 0.02 / 24  # mean over the 24 coordinates
    np.testing.assert_allclose(losses3d, expected, rtol=1e-6)
    assert losses2d[0] > 5 * losses2d[-1]  # the same 3D error costs ~1/z in pixels


def test_3d_loss_grows_with_the_error():
    rng = np.random.default_rng(3)
    X = _camera_corners(random_rotation(rng), np.array([10.0, 5.0, 3 * DIAMETER]))
    small = _loss3d(_with_3d_error(X, 1.0, rng), X)
    large = _loss3d(_with_3d_error(X, 20.0, rng), X)
    assert 0 < small < large


def _range(pred_px, true_px, depth_d):
    return range_loss(
        torch.tensor(pred_px[None]), torch.tensor(true_px[None]), torch.tensor([depth_d], dtype=torch.float64)
    ).item()


def test_range_loss_costs_a_range_error_in_diameters_where_the_ray_loss_barely_sees_it():
    rng = np.random.default_rng(4)
    R = random_rotation(rng)
    beta = 0.02
    ratios = []
    for depth in (2.0, 5.0, 9.0):
        t = np.array([0.02, -0.01, 1.0]) * depth * DIAMETER
        X = _camera_corners(R, t)
        true_px = _project(X)
        far = _project(_camera_corners(R, t * (1 + 0.1 / depth)))  # 0.1 d further along the line of sight
        # SmoothL1 in its linear part: |e| − β/2 with e ≈ 0.1 d (weak perspective: a few % off at 2 d)
        assert _range(far, true_px, depth) == pytest.approx(0.1 - beta / 2, rel=0.05)
        ratios.append(_loss3d(far, X) / _range(far, true_px, depth))
        shifted = true_px + np.array([3.0, -2.0])  # a shift of the whole box: no range error
        assert _range(shifted, true_px, depth) == pytest.approx(0.0, abs=1e-9)
        assert _range(true_px, true_px, depth) == pytest.approx(0.0, abs=1e-12)
    assert ratios[0] > ratios[1] > ratios[2] and ratios[2] < 0.01  # the ray loss loses sight of range


def test_range_loss_gradient_pushes_a_shrunk_box_outwards():
    true_px = _project(_camera_corners(np.eye(3), np.array([0.0, 0.0, 6 * DIAMETER])))
    centre = true_px.mean(0)
    pred = torch.tensor((centre + 0.95 * (true_px - centre))[None], requires_grad=True)
    range_loss(pred, torch.tensor(true_px[None]), torch.tensor([6.0], dtype=torch.float64)).backward()
    outward = ((pred.detach() - pred.detach().mean(1, keepdim=True)) * pred.grad).sum()
    assert outward < 0  # descending the gradient moves the corners away from their centroid


def test_focal_loss_skips_ignored_cells_and_rewards_confidence():
    labels = torch.tensor([0, 1, -1, 0])
    good = torch.tensor([[-6.0], [6.0], [6.0], [-6.0]])
    bad = torch.tensor([[6.0], [-6.0], [6.0], [6.0]])
    ignored_changed = good.clone()
    ignored_changed[2] = -100.0
    assert sigmoid_focal_loss(good, labels) < 1e-3 < sigmoid_focal_loss(bad, labels)
    assert sigmoid_focal_loss(good, labels) == pytest.approx(
        sigmoid_focal_loss(ignored_changed, labels).item()
    )
