"""Pose metrics against hand-computed cases; ADI <= ADD always."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightpose.measure import metrics as m

I = np.eye(3)
Z = np.zeros(3)


def rot_z(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def test_add_pure_translation_is_the_offset():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 5, 0]], float)
    assert m.add(I, [3, 4, 0], I, Z, pts) == pytest.approx(5.0)


def test_add_rotation_by_hand():
    # 180° about z moves (1,0,0) to (-1,0,0): distance 2; (0,0,1) stays: 0. Mean 1.
    pts = np.array([[1, 0, 0], [0, 0, 1]], float)
    assert m.add(rot_z(180), Z, I, Z, pts) == pytest.approx(1.0)


def test_adi_is_zero_for_a_symmetry_and_add_is_not():
    # The 4 corners of a square in z=0 are mapped onto each other by 90° about z.
    pts = np.array([[1, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]], float)
    assert m.adi(rot_z(90), Z, I, Z, pts) == pytest.approx(0.0, abs=1e-9)
    assert m.add(rot_z(90), Z, I, Z, pts) == pytest.approx(2.0)


def test_adi_by_hand():
    # gt points {0, 10} on x; estimate shifted by +3: nearest distances 3 (0->3) and 3 (10->13 or 7? 13).
    pts = np.array([[0, 0, 0], [10, 0, 0]], float)
    assert m.adi(I, [3, 0, 0], I, Z, pts) == pytest.approx(3.0)
    # shifted by +6: 0 -> nearest of {6, 16} is 6; 10 -> nearest is 6 (dist 4). Mean 5 < ADD 6.
    assert m.adi(I, [6, 0, 0], I, Z, pts) == pytest.approx(5.0)
    assert m.add(I, [6, 0, 0], I, Z, pts) == pytest.approx(6.0)


def test_adi_chunked_matches_dense(monkeypatch):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(10_000, 3)) * 50
    R, t = rot_z(7), np.array([1.0, -2.0, 3.0])
    big = m.adi(R, t, I, Z, pts)  # 10k x 10k distances, in bounded chunks
    assert 0 < big <= m.add(R, t, I, Z, pts)
    pts = pts[:2000]
    full = m.adi(R, t, I, Z, pts)
    monkeypatch.setattr(m, "_ADI_CHUNK_BYTES", 8 * 2000 * 97)  # 97 rows per chunk, ragged tail
    assert m.adi(R, t, I, Z, pts) == pytest.approx(full, rel=1e-12)
    small = pts[:300]
    gt, est = small, small @ R.T + t
    dense = np.linalg.norm(gt[:, None] - est[None], axis=2).min(axis=1).mean()
    assert m.adi(R, t, I, Z, small) == pytest.approx(dense, rel=1e-9)


def test_rep_by_hand():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    pts = np.array([[0, 0, 0]], float)
    # Point at (0,0,1000) -> (50,50); at (10,0,1000) -> (51,50): 1 px.
    assert m.rep(I, [10, 0, 1000], I, [0, 0, 1000], pts, K) == pytest.approx(1.0)


def test_rotation_and_translation_errors():
    assert m.rotation_error_deg(rot_z(30), I) == pytest.approx(30.0)
    assert m.rotation_error_deg(rot_z(180), I) == pytest.approx(180.0)
    assert m.rotation_error_deg(I, I) == 0.0
    assert m.translation_error([1, 2, 2], [0, 0, 0]) == pytest.approx(3.0)


def test_speed_score_by_hand():
    q_gt = np.array([1.0, 0, 0, 0])
    a = math.radians(10)
    q_est = np.array([math.cos(a / 2), 0, 0, math.sin(a / 2)])  # 10° about z
    t_gt, t_est = np.array([0, 0, 1000.0]), np.array([0, 30.0, 1040.0])  # error 50 mm of 1000 -> 0.05
    assert m.speed_score(q_est, t_est, q_gt, t_gt) == pytest.approx(a + 0.05)
    assert m.speed_score(-q_est, t_est, q_gt, t_gt) == pytest.approx(a + 0.05)  # sign of q is free
    # SPEED+: thresholds above both errors zero them; below, they stay.
    assert m.speed_score(q_est, t_est, q_gt, t_gt, rot_threshold_deg=11, trans_threshold=0.06) == 0.0
    assert m.speed_score(
        q_est, t_est, q_gt, t_gt, rot_threshold_deg=9, trans_threshold=0.06
    ) == pytest.approx(a)
    # batch: mean of per-pose scores
    batch = m.speed_score(
        np.stack([q_est, q_gt]), np.stack([t_est, t_gt]), np.stack([q_gt, q_gt]), np.stack([t_gt, t_gt])
    )
    assert batch == pytest.approx((a + 0.05) / 2)


def test_sample_vertices_with_replacement_and_seeded():
    v = np.arange(30, dtype=float).reshape(10, 3)
    a = m.sample_vertices(v, 1000, seed=3)
    assert a.shape == (1000, 3)
    assert np.array_equal(a, m.sample_vertices(v, 1000, seed=3))
    assert not np.array_equal(a, m.sample_vertices(v, 1000, seed=4))
    assert len(np.unique(a[:, 0])) == 10  # 1000 draws of 10 vertices: repeats, all rows are vertices
    assert set(a[:, 0]) <= set(v[:, 0])


def test_depth_bins_equal_thirds():
    labels, edges = m.depth_bins_equal_thirds([100, 200, 399, 400, 700, 1000])
    assert edges.tolist() == [100, 400, 700, 1000]
    assert labels.tolist() == [0, 0, 0, 1, 2, 2]


def test_depth_bins_fixed_in_diameters():
    labels, edges = m.depth_bins_fixed([5, 10, 39, 40, 69.9, 70, 100, 101], diameter=10)
    assert edges.tolist() == [10, 40, 70, 100]
    assert labels.tolist() == [-1, 0, 0, 1, 1, 2, 2, -1]


def test_accuracy_table_missing_counts_as_failure_and_empty_bin_is_none():
    add_d = [0.04, np.nan, 0.3, 0.15]
    rep_px = [1.0, np.nan, 30.0, 6.0]
    labels = [0, 0, 1, 1]
    t = m.accuracy_table(add_d, rep_px, labels)
    assert set(t) == {
        "add_0.05d",
        "add_0.1d",
        "add_0.2d",
        "add_0.5d",
        "rep_2px",
        "rep_5px",
        "rep_10px",
        "rep_20px",
    }
    assert t["add_0.05d"] == {"near": 50.0, "medium": 0.0, "far": None, "all": 25.0}
    assert t["add_0.2d"] == {"near": 50.0, "medium": 50.0, "far": None, "all": 50.0}
    assert t["add_0.5d"]["all"] == 75.0
    assert t["rep_10px"]["all"] == 50.0
    # strictly below the threshold, as the published code counts
    assert m.binned_accuracy([0.1], [0], [0.1], "x{}")["x0.1"]["all"] == 0.0


def test_wdr_accuracy_is_add_not_adi():
    # A symmetric square rotated by 90°: ADI is 0 but WDR's "ADI" (really ADD) fails at every threshold.
    pts = np.array([[1, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]], float) * 50
    diameter = 100 * math.sqrt(2)
    t_gt = [np.array([0, 0, 1000.0]), np.array([0, 0, 2000.0]), np.array([0, 0, 3000.0])]
    R_gt = [I, I, I]
    R_est = [rot_z(90), I, None]
    t_est = [t_gt[0], t_gt[1] + [0, 0, 0.08 * diameter], None]
    table = m.wdr_accuracy(R_est, t_est, R_gt, t_gt, pts, diameter)
    assert table["add_0.5d"] == {"near": 0.0, "medium": 100.0, "far": 0.0, "all": pytest.approx(100 / 3)}
    assert table["add_0.05d"]["medium"] == 0.0
    assert table["add_0.1d"]["medium"] == 100.0
    assert m.adi(rot_z(90), t_gt[0], I, t_gt[0], pts) == pytest.approx(0.0, abs=1e-9)
    assert "ADI" in m.wdr_accuracy.__doc__ and "ADD" in m.wdr_accuracy.__doc__


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 60), st.floats(1e-3, 1e3))
def test_adi_never_exceeds_add(seed, n, scale):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * scale
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    t = rng.normal(size=3) * scale
    t_gt = rng.normal(size=3) * scale
    assert m.adi(R, t, I, t_gt, pts) <= m.add(R, t, I, t_gt, pts)
