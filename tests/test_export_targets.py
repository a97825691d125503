"""Ensemble-aware sampling: N_k positives per level as docs/method.md's table, the rest of the mask ignored,
background elsewhere."""

import cv2
import numpy as np
import pytest

from export.targets import Instance, assign_targets, centre_pixels, positives_per_level
from flightpose.core.camera import project
from flightpose.core.geometry import bbox_corners
from flightpose.core.intrinsics import SWISSCUBE_K_INT

STRIDES = (8, 16, 32, 64, 128)
REFS = (32, 64, 128, 256, 512)
SIZE = (512, 512)
METHOD_TABLE = {
    16: [10, 0, 0, 0, 0],
    32: [7, 3, 0, 0, 0],
    64: [2, 6, 2, 0, 0],
    128: [0, 2, 6, 2, 0],
    256: [0, 0, 2, 6, 2],
    512: [0, 0, 0, 3, 7],
}


def _cube_at_size(S: float):
    """A 100 mm cube in front of the SwissCube internal camera whose projected extent is S px."""
    kp = bbox_corners(np.array([[-50.0, -50.0, -50.0], [50.0, 50.0, 50.0]]))
    R = cv2.Rodrigues(np.array([0.3, -0.4, 0.2]))[0]
    lo, hi = 50.0, 1e6
    for _ in range(100):  # bisection on depth
        z = 0.5 * (lo + hi)
        px = project(kp, R, np.array([0.0, 0.0, z]), SWISSCUBE_K_INT)
        lo, hi = (z, hi) if np.ptp(px, axis=0).max() > S else (lo, z)
    return kp, R, np.array([0.0, 0.0, z]), px


@pytest.mark.parametrize("S", sorted(METHOD_TABLE))
def test_positive_quotas_match_method_table(S):
    kp, R, t, px = _cube_at_size(S)
    everywhere = np.ones(SIZE[::-1], bool)  # candidates on every level, so each quota is met in full
    inst = Instance(0, everywhere, px, kp @ R.T + t)
    tg = assign_targets([inst], SIZE, STRIDES, REFS, np.random.default_rng(0))
    assert positives_per_level(tg["labels"], SIZE, STRIDES) == METHOD_TABLE[S]


def test_in_mask_cells_are_ignored_and_background_is_elsewhere():
    kp, R, t, px = _cube_at_size(128)
    mask = np.zeros(SIZE[::-1], np.uint8)
    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(px).astype(np.int32)), 1)
    mask = mask.astype(bool)
    inst = Instance(0, mask, px, kp @ R.T + t)
    tg = assign_targets([inst], SIZE, STRIDES, REFS, np.random.default_rng(1))
    labels = tg["labels"]
    in_mask = np.concatenate([m & mask[y, x] for y, x, m in (centre_pixels(SIZE, s) for s in STRIDES)])
    assert set(np.unique(labels[~in_mask])) == {0}  # background exactly outside the mask
    assert set(np.unique(labels[in_mask])) <= {-1, 1}
    assert (labels == 1).sum() == 10 and (labels == -1).sum() == in_mask.sum() - 10
    pos = labels == 1
    np.testing.assert_allclose(tg["corners_cam"][pos], np.broadcast_to(kp @ R.T + t, (10, 8, 3)), rtol=1e-6)
    np.testing.assert_allclose(tg["corners_px"][pos][0], px, rtol=1e-6)
    # a different seed draws different positives among the same candidates
    other = assign_targets([inst], SIZE, STRIDES, REFS, np.random.default_rng(2))["labels"]
    assert not np.array_equal(other, labels) and ((other == 1) <= in_mask).all()


def test_small_mask_yields_fewer_positives_not_cells_outside_it():
    kp, R, t, px = _cube_at_size(16)
    mask = np.zeros(SIZE[::-1], bool)
    mask[250:262, 250:262] = True  # holds the centres of only a few P3 cells
    tg = assign_targets([Instance(0, mask, px, kp @ R.T + t)], SIZE, STRIDES, REFS, np.random.default_rng(0))
    per_level = positives_per_level(tg["labels"], SIZE, STRIDES)
    assert 0 < per_level[0] < 10 and sum(per_level[1:]) == 0
