"""Pictures of poses (flightpose.measure.overlay): the box's geometry, where its lines land on the frame (the
protocol's pixel-edge K convention), the files a run writes, and ``flightpose eval --overlay``."""

import cv2
import numpy as np
import pytest

from flightpose.measure import overlay
from flightpose.measure.eval_cli import main as eval_main

try:
    from tests.bop_fixture import tiny_tree_and_model
except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
    from bop_fixture import tiny_tree_and_model

K = np.array([[800.0, 0, 256.0], [0, 800.0, 256.0], [0, 0, 1]])


def test_box_has_eight_corners_and_twelve_edges_three_at_each_corner():
    v = np.random.default_rng(0).uniform(-50, 50, (200, 3)) * (1.0, 0.6, 0.3)
    c = overlay.box_corners(v)
    assert c.shape == (8, 3)
    assert np.allclose(c.min(0), v.min(0)) and np.allclose(c.max(0), v.max(0))
    edges = overlay.box_edges(c)
    assert len(edges) == 12
    assert np.bincount(np.array(edges).ravel(), minlength=8).tolist() == [3] * 8


def test_lines_land_where_the_pixel_edge_camera_puts_the_corners():
    """A box corner at u = 300.0 (pixel-edge coordinates: the left edge of pixel 300) is drawn on
    pixel 299 / 300, not half a pixel to the right."""
    corners = overlay.box_corners(np.array([[-10.0, -10, -10], [10, 10, 10]]))
    R, t = np.eye(3), np.array([0.0, 0.0, 1000.0])
    uv = overlay.project(corners, K, R, t)
    image = np.zeros((512, 512, 3), np.uint8)
    overlay.draw_box(image, uv, overlay.box_edges(corners), (255, 255, 255), 1)
    ys, xs = np.nonzero(image[..., 0] > 100)
    assert abs(xs.min() - (uv[:, 0].min() - 0.5)) <= 1.0 and abs(xs.max() - (uv[:, 0].max() - 0.5)) <= 1.0
    assert abs(ys.min() - (uv[:, 1].min() - 0.5)) <= 1.0 and abs(ys.max() - (uv[:, 1].max() - 0.5)) <= 1.0
    assert overlay.project(corners, K, R, np.array([0.0, 0.0, -5.0])) is None  # behind the camera


def test_pick_spreads_frames_over_the_ranges_nearest_first():
    ranges = [5.0, 1.0, 9.0, 3.0, 7.0, 2.0, 8.0]
    picked = overlay.pick(ranges, 3)
    assert [ranges[i] for i in picked] == [1.0, 5.0, 9.0]
    assert sorted(overlay.pick(ranges, 20)) == list(range(7))


def test_write_names_frames_near_to_far_and_makes_a_contact_sheet(tmp_path):
    corners = overlay.box_corners(np.array([[-50.0, -50, -50], [50, 50, 50]]))
    shots = []
    for z in (3000.0, 600.0, 1500.0):
        image = np.full((512, 512, 3), 20, np.uint8)
        truth = (np.eye(3), np.array([0.0, 0.0, z]))
        shots.append(
            overlay.Shot(image, K, truth, truth, ["ok (refined)"], depth_mm=z, name=f"z{int(z)}", good=True)
        )
    paths = overlay.write(tmp_path / "ov", shots, corners, diameter_mm=173.2)
    names = [p.name for p in paths]
    assert names[-1] == "contact_sheet.png" and len(names) == 4
    assert [n.split("_")[1] for n in names[:3]] == ["03.5d", "08.7d", "17.3d"]
    frame = cv2.imread(str(paths[0]))
    assert frame.shape == (512, 512, 3)
    assert (frame[..., 1] > 150).any()  # the green box is on it
    sheet = cv2.imread(str(paths[-1]))
    assert sheet.shape[1] == 3 * overlay.THUMB_PX


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_tree_and_model(tmp_path_factory.mktemp("bop"))


def test_eval_overlay_writes_the_frames_it_evaluated(tiny, tmp_path, capsys):
    tree, model = tiny
    out = tmp_path / "overlay"
    args = ["--model", str(model), "--data", str(tree.root), "--threads", "1", "--refine", "off"]
    assert eval_main([*args, "--overlay", str(out), "--overlay-count", "4"]) == 0
    assert "overlay: 4 frames" in capsys.readouterr().out
    written = sorted(p.name for p in out.iterdir())
    assert len(written) == 5 and "contact_sheet.png" in written
    for name in written:
        assert cv2.imread(str(out / name)) is not None
