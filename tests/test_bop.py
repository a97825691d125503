"""The BOP / SwissCube reader round-trips a tree written here; malformed files give named errors."""

import json

import numpy as np
import pytest

from flightpose.bop.layout import (
    SPLITS,
    BopFormatError,
    BopMissingFileError,
    bbox_corners_path,
    list_file_bytes,
    list_file_path,
    mask_visib_path,
    model_ply_path,
    models_info_path,
    rgb_path,
    scene_camera_path,
    scene_dir_of,
    scene_gt_path,
    sequence_dir,
)
from flightpose.bop.ply import PlyFormatError, load_ply
from flightpose.bop.reader import (
    BopDataset,
    load_bbox_corners,
    load_models_info,
    load_scene_camera,
    load_scene_gt,
    load_scene_gt_info,
)

try:
    from tests.bop_fixture import box_mesh, write_bop_tree, write_ply
except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
    from bop_fixture import box_mesh, write_bop_tree, write_ply


@pytest.mark.parametrize("padded", [False, True])
def test_round_trip(tmp_path, padded):
    tree = write_bop_tree(
        tmp_path, n_scenes=3, frames_per_scene=2, padded_keys=padded, splits=("training", "testing")
    )
    ds = BopDataset(tmp_path)
    for split in ("training", "testing"):
        records = ds.split(split)
        expected = tree.split_frames(split)
        assert len(records) == len(expected) > 0
        for r, e in zip(records, expected, strict=True):
            assert r.image_path == e["image_path"] and r.image_path.is_file()
            assert r.mask_path == e["mask_path"]
            np.testing.assert_allclose(r.K, e["K"])
            np.testing.assert_allclose(r.R, e["R"])
            np.testing.assert_allclose(r.t_mm, e["t_mm"])
            assert r.depth_mm == pytest.approx(e["t_mm"][2])
            assert (r.obj_id, r.scene_id, r.image_id, r.gt_index) == (1, e["scene_id"], e["image_id"], 0)
            assert r.visib.visib_fract == 1.0 and r.visib.px_count_visib == int(e["mask"].sum())
            assert np.array_equal(r.load_mask(), e["mask"])
    assert ds.split("testing", obj_id=2) == []
    assert ds.diameter(1) == pytest.approx(tree.diameter)
    mesh = ds.load_mesh(1)
    np.testing.assert_allclose(mesh.vertices, tree.vertices, atol=1e-4)
    assert np.array_equal(mesh.faces, tree.faces)
    assert mesh.colors.shape == (len(tree.vertices), 3) and mesh.colors.dtype == np.uint8
    (corners,) = ds.bbox_corners()
    assert corners.shape == (8, 3) and np.abs(corners).max() == 50


@pytest.mark.parametrize("binary", [False, True])
def test_ply_ascii_and_binary(tmp_path, binary):
    v, f = box_mesh(subdivisions=1)
    colors = (np.arange(len(v) * 3) % 256).astype(np.uint8).reshape(-1, 3)
    path = write_ply(tmp_path / "m.ply", v, f, colors, binary=binary)
    mesh = load_ply(path)
    np.testing.assert_allclose(mesh.vertices, v.astype(np.float32))
    assert np.array_equal(mesh.faces, f)
    assert np.array_equal(mesh.colors, colors)
    assert mesh.normals is None
    bare = load_ply(write_ply(tmp_path / "points.ply", v, binary=binary))
    assert bare.faces is None and bare.colors is None and len(bare.vertices) == len(v)


def test_ply_quads_are_triangulated_and_extra_elements_skipped(tmp_path):
    text = (
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "element face 1\nproperty list uchar int vertex_indices\nelement edge 1\nproperty int vertex1\n"
        "property int vertex2\nend_header\n"
        "0 0 0 0 0 1\n1 0 0 0 0 1\n1 1 0 0 0 1\n0 1 0 0 0 1\n4 0 1 2 3\n0 1\n"
    )
    (tmp_path / "q.ply").write_text(text)
    mesh = load_ply(tmp_path / "q.ply")
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert mesh.normals[:, 2].tolist() == [1, 1, 1, 1]


def _tree(tmp_path):
    write_bop_tree(tmp_path, n_scenes=1, frames_per_scene=2, subdivisions=0)
    return tmp_path, tmp_path / "seq_000000" / "000000"


def _edit_json(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def _raises(exc_type, fn, *needles):
    with pytest.raises(exc_type) as info:
        fn()
    msg = str(info.value)
    for n in needles:
        assert n in msg, msg
    assert isinstance(info.value, ValueError)
    return info.value


def test_scene_gt_errors_name_file_entry_expected_and_found(tmp_path):
    root, scene = _tree(tmp_path)
    gt = scene / "scene_gt.json"
    _edit_json(gt, lambda d: d["1"][0].__setitem__("cam_t_m2c", [1.0, 2.0]))
    err = _raises(
        BopFormatError,
        lambda: load_scene_gt(gt),
        "scene_gt.json",
        "image 1 object 0 cam_t_m2c",
        "expected 3 numbers",
        "found shape (2,)",
    )
    assert err.path == gt and err.entry == "image 1 object 0 cam_t_m2c"
    _edit_json(gt, lambda d: d["1"][0].pop("cam_t_m2c"))
    _raises(BopFormatError, lambda: load_scene_gt(gt), "image 1 object 0 cam_t_m2c", "key 'cam_t_m2c'")
    _edit_json(
        gt, lambda d: d.__setitem__("0", [{"cam_R_m2c": [2] * 9, "cam_t_m2c": [0, 0, 1], "obj_id": 1}])
    )
    _raises(BopFormatError, lambda: load_scene_gt(gt), "image 0 object 0 cam_R_m2c", "rotation matrix")
    gt.write_text('{"1": [], "000001": []}')
    _raises(BopFormatError, lambda: load_scene_gt(gt), "key '000001'", "duplicate")
    gt.write_text('{"frame1": []}')
    _raises(BopFormatError, lambda: load_scene_gt(gt), "key 'frame1'", "integer image id")
    gt.write_text('{"1": [}')
    _raises(BopFormatError, lambda: load_scene_gt(gt), "scene_gt.json", "line 1", "valid JSON")


def test_other_file_errors(tmp_path):
    root, scene = _tree(tmp_path)
    cam = scene / "scene_camera.json"
    _edit_json(cam, lambda d: d["0"].__setitem__("cam_K", [0, 0, 0, 0, 0, 0, 0, 0, 1]))
    _raises(
        BopFormatError, lambda: load_scene_camera(cam), "scene_camera.json", "image 0 cam_K", "fx, fy > 0"
    )
    info = scene / "scene_gt_info.json"
    _edit_json(info, lambda d: d["1"][0].__setitem__("visib_fract", 1.5))
    _raises(BopFormatError, lambda: load_scene_gt_info(info), "image 1 object 0 visib_fract", "[0, 1]", "1.5")
    mi = root / "models" / "models_info.json"
    _edit_json(mi, lambda d: d["1"].__setitem__("diameter", -3))
    _raises(
        BopFormatError, lambda: load_models_info(mi), "models_info.json", "obj 1 diameter", "positive", "-3"
    )
    bb = root / "swisscube_bbox.json"
    bb.write_text(json.dumps([[[0, 0, 0]] * 7]))
    _raises(
        BopFormatError, lambda: load_bbox_corners(bb), "swisscube_bbox.json", "(n_objects, 8, 3)", "(1, 7, 3)"
    )
    _raises(BopMissingFileError, lambda: load_scene_gt(scene / "nope.json"), "nope.json", "no such file")
    assert issubclass(BopMissingFileError, FileNotFoundError)


def test_split_errors(tmp_path):
    root, scene = _tree(tmp_path)
    ds = BopDataset(root)
    _raises(BopMissingFileError, lambda: ds.split("validation"), "validation.txt", "split 'validation'")
    (root / "testing.txt").write_text("seq_000000/000000/rgb/000000.jpg\nseq_000000/000000/rgb/000009.jpg\n")
    _raises(BopFormatError, lambda: BopDataset(root).split("testing"), "testing.txt", "line 2", "missing")
    (root / "testing.txt").write_text("seq_000000/000000/rgb/000000.jpg\nseq_000000/000000/rgb/000001.jpg\n")
    _edit_json(scene / "scene_gt.json", lambda d: d.pop("1"))
    _raises(
        BopFormatError,
        lambda: BopDataset(root).split("testing"),
        "scene_gt.json",
        "image 1",
        "testing.txt line 2",
    )


def test_ply_errors(tmp_path):
    v, f = box_mesh()
    good = write_ply(tmp_path / "good.ply", v, f, binary=True).read_bytes()
    (tmp_path / "short.ply").write_bytes(good[:-40])
    _raises(PlyFormatError, lambda: load_ply(tmp_path / "short.ply"), "short.ply", "element face")
    (tmp_path / "magic.ply").write_bytes(b"obj\n" + good)
    _raises(PlyFormatError, lambda: load_ply(tmp_path / "magic.ply"), "magic.ply", "header", "'ply' magic")
    (tmp_path / "type.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n0\n"
    )
    _raises(PlyFormatError, lambda: load_ply(tmp_path / "type.ply"), "header line 4", "property quad x")
    (tmp_path / "rows.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 1\n"
    )
    _raises(
        PlyFormatError, lambda: load_ply(tmp_path / "rows.ply"), "element vertex row 1", "3 numbers", "1 1"
    )
    (tmp_path / "idx.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"
    )
    _raises(PlyFormatError, lambda: load_ply(tmp_path / "idx.ply"), "element face", "[0, 2]", "[0, 7]")
    (tmp_path / "noxyz.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float u\nend_header\n0\n"
    )
    _raises(PlyFormatError, lambda: load_ply(tmp_path / "noxyz.ply"), "element vertex", "x, y, z")


def test_layout_functions_name_what_the_reader_reads(tmp_path):
    """A tree written only through the layout functions (as sim_link writes) reads back, and every path
    the reader hands out is the same functions' path."""
    import cv2

    assert SPLITS == ("training", "validation", "testing")
    scene = sequence_dir(tmp_path, "validation", 3)
    assert scene == tmp_path / "validation" / "seq_000003" / "000000"
    image = rgb_path(scene, 7)
    mask = np.zeros((8, 8), bool)
    mask[2:5, 3:6] = True
    for path, pixels in (
        (image, np.full((8, 8, 3), 40, np.uint8)),
        (mask_visib_path(scene, 7, 0), mask * 255),
    ):
        path.parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(path), pixels.astype(np.uint8))
    t = [10.0, -5.0, 500.0]
    gt = {"7": [{"cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": t, "obj_id": 1}]}
    scene_gt_path(scene).write_text(json.dumps(gt))
    scene_camera_path(scene).write_text(json.dumps({"7": {"cam_K": [20, 0, 4, 0, 20, 4, 0, 0, 1]}}))
    list_file_path(tmp_path, "validation").write_bytes(list_file_bytes(tmp_path, [image]))
    assert (tmp_path / "validation.txt").read_text() == "validation/seq_000003/000000/rgb/000007.jpg\n"
    assert list_file_bytes(tmp_path, []) == b""
    models_info_path(tmp_path).parent.mkdir()
    models_info_path(tmp_path).write_text(json.dumps({"1": {"diameter": 178.5}}))
    bbox_corners_path(tmp_path).write_text(json.dumps(np.ones((8, 3)).tolist()))

    ds = BopDataset(tmp_path)
    (r,) = ds.split("validation")
    assert (r.image_path, r.mask_path) == (image, mask_visib_path(scene, 7, 0))
    assert scene_dir_of(r.image_path) == scene and r.scene_id == "validation/seq_000003/000000"
    assert r.image_id == 7 and r.gt_index == 0 and r.t_mm.tolist() == t
    assert np.array_equal(r.load_mask(), mask)
    assert ds.list_file("validation") == list_file_path(tmp_path, "validation")
    assert ds.model_path(2) == model_ply_path(tmp_path, 2) == tmp_path / "models" / "obj_000002.ply"
    assert ds.diameter(1) == 178.5 and ds.bbox_corners()[0].shape == (8, 3)
