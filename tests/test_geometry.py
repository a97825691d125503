import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from flightpose.core.camera import internal_warp, invert_affine, project, warp_points, warp_to_internal
from flightpose.core.geometry import (
    bbox_corners,
    compose,
    invert,
    matrix_to_quaternion,
    matrix_to_rodrigues,
    quaternion_to_matrix,
    random_rotation,
    rodrigues_to_matrix,
    rotation_angle_deg,
)
from flightpose.core.intrinsics import (
    SWISSCUBE_INTERNAL_SIZE,
    SWISSCUBE_K_INT,
    SWISSCUBE_SENSOR,
    intrinsics_from_fov,
    scale_intrinsics,
    validate_intrinsics,
)
from flightpose.estimate.quotas import level_quotas, object_size

REFS = (32, 64, 128, 256, 512)


@pytest.mark.parametrize(
    "size,expected",
    [
        (16, [10, 0, 0, 0, 0]),
        (32, [7, 3, 0, 0, 0]),
        (64, [2, 6, 2, 0, 0]),
        (128, [0, 2, 6, 2, 0]),
        (256, [0, 0, 2, 6, 2]),
        (512, [0, 0, 0, 3, 7]),
    ],
)
def test_level_quotas_match_the_method_table(size, expected):
    assert level_quotas(size, REFS).tolist() == expected


def test_level_quotas_limits():
    assert level_quotas(100, REFS, lam=0).tolist() == [2, 2, 2, 2, 2]
    assert level_quotas(120, REFS, lam=1e6).tolist() == [0, 0, 10, 0, 0]  # hard assignment
    with pytest.raises(ValueError, match="reference_sizes"):
        level_quotas(10, [])


def test_swisscube_camera():
    K = intrinsics_from_fov(1024, 1024, 100.0)
    assert K[0, 0] == pytest.approx(607.573, abs=0.01) and K[0, 2] == 512
    np.testing.assert_allclose(scale_intrinsics(K, 0.5)[:2, :2], SWISSCUBE_K_INT[:2, :2], atol=1e-3)
    with pytest.raises(ValueError, match="NaN"):
        validate_intrinsics(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="3x3"):
        validate_intrinsics(np.eye(2))


def test_one_swisscube_sensor_gives_the_numbers_each_part_had():
    """K_int, the wire's known camera and the simulator's K all come from SWISSCUBE_SENSOR, and each is
    the value it was written as before there was one definition."""
    from flightpose.wire.protocol import KNOWN_CAMERAS

    k_int_before = [[303.7865, 0.0, 256.0], [0.0, 303.7865, 256.0], [0.0, 0.0, 1.0]]
    wire_before = [[607.573, 0.0, 512.0], [0.0, 607.573, 512.0], [0.0, 0.0, 1.0]]
    np.testing.assert_allclose(SWISSCUBE_K_INT, k_int_before, rtol=0, atol=1e-9)
    assert SWISSCUBE_K_INT.tolist() == k_int_before  # to the bit: training targets, export metadata
    assert SWISSCUBE_INTERNAL_SIZE == (512, 512)
    K_wire, w, h = KNOWN_CAMERAS["swisscube"]
    assert (K_wire, w, h) == (wire_before, 1024, 1024)  # the protocol table, docs/protocol.md
    assert all(type(v) is float for row in K_wire for v in row)  # plain floats, as msgpack sees them
    assert f"{K_wire}" == "[[607.573, 0.0, 512.0], [0.0, 607.573, 512.0], [0.0, 0.0, 1.0]]"  # the docs table
    # the simulator renders with the unrounded lens: f = (diagonal / 2) / tan(fov / 2)
    f = 0.5 * math.hypot(1024, 1024) / math.tan(math.radians(100.0) / 2.0)
    assert SWISSCUBE_SENSOR.K.tolist() == [[f, 0.0, 512.0], [0.0, f, 512.0], [0.0, 0.0, 1.0]]
    assert 0 < abs(SWISSCUBE_SENSOR.K[0, 0] - 607.573) < 1e-4  # published to 3 decimals
    assert SWISSCUBE_SENSOR.size == (1024, 1024)
    with pytest.raises(ValueError, match="aspect"):
        SWISSCUBE_SENSOR.internal_camera((512, 256))


def test_warp_to_internal_keeps_rays_and_moves_points_with_the_image():
    K = intrinsics_from_fov(1024, 1024, 100.0)
    K[0, 2] += 5.0  # an off-centre sensor
    image = np.zeros((1024, 1024, 3), np.uint8)
    image[600:610, 300:310] = 255
    warped, M = warp_to_internal(image, K, SWISSCUBE_K_INT, (512, 512))
    assert warped.shape == (512, 512, 3)
    centre = warp_points(np.array([[304.5, 604.5]]), M)[0]
    ys, xs = np.nonzero(warped[..., 0] > 200)
    assert abs(xs.mean() - centre[0]) < 0.6 and abs(ys.mean() - centre[1]) < 0.6
    # a 3D point projects through K then M exactly where K_int projects it
    R, t = random_rotation(np.random.default_rng(0)), np.array([10.0, -20.0, 900.0])
    p = np.array([[30.0, 40.0, 50.0]])
    np.testing.assert_allclose(
        warp_points(project(p, R, t, K), M), project(p, R, t, SWISSCUBE_K_INT), atol=1e-9
    )
    np.testing.assert_allclose(warp_points(warp_points(p[:, :2], M), invert_affine(M)), p[:, :2], atol=1e-9)
    assert internal_warp(SWISSCUBE_K_INT, SWISSCUBE_K_INT) == pytest.approx(np.eye(3)[:2])
    # border is gray
    assert warped[0, 0].tolist() == [0, 0, 0] and warped[0, 511].tolist() == [128, 128, 128]


def test_bbox_corner_order():
    c = bbox_corners(np.array([[-1.0, -2.0, -3.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]))
    assert c[0].tolist() == [-1, -2, -3] and c[7].tolist() == [1, 2, 3] and c[4].tolist() == [1, -2, -3]
    assert c[1].tolist() == [-1, -2, 3] and c[2].tolist() == [-1, 2, -3]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 1e-3))
@example([-5.960464477539063e-08, 0.0, 0.0, 0.015625])  # a half turn less 7.6e-6 rad (cv2's pi branch)
def test_rotation_parameterisations_round_trip(q):
    R = quaternion_to_matrix(np.array(q))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(R)), R, atol=1e-9)
    assert matrix_to_quaternion(R)[0] >= 0
    # cv2.Rodrigues rounds tiny angles, and within ~1e-5 rad of pi (its branch for the axis of a half
    # turn) it is off by up to 1.8e-5 (measured over 2,000 axes at pi - 1e-9 ... pi - 1e-2): 0.001 deg
    np.testing.assert_allclose(rodrigues_to_matrix(matrix_to_rodrigues(R)), R, atol=5e-5)


def test_quaternion_convention_is_w_first_hamilton():
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])  # +90° about z
    np.testing.assert_allclose(quaternion_to_matrix(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_pose_algebra():
    rng = np.random.default_rng(1)
    Ra, Rb = random_rotation(rng), random_rotation(rng)
    ta, tb = rng.normal(size=3), rng.normal(size=3)
    R, t = compose(Ra, ta, Rb, tb)
    x = rng.normal(size=3)
    np.testing.assert_allclose(R @ x + t, Ra @ (Rb @ x + tb) + ta)
    Ri, ti = invert(R, t)
    R0, t0 = compose(Ri, ti, R, t)
    np.testing.assert_allclose(R0, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t0, 0, atol=1e-12)
    assert rotation_angle_deg(R, R) == pytest.approx(0, abs=1e-5)


def test_object_size():
    assert object_size(np.array([[0, 0], [10, 3], [4, 20]])) == 20


def test_importing_flightpose_loads_no_torch_nor_ground_side():
    code = (
        "import sys, flightpose, flightpose.estimate.fusion, flightpose.estimate.model, flightpose.estimate.pipeline, flightpose.cli;"
        "bad = [m for m in ('torch', 'export', 'sim_link') if m in sys.modules]; print(bad); sys.exit(bool(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
