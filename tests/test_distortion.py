"""Lens distortion end to end: the model (flightpose.core.distortion), the remap to the pinhole camera with
the same K (flightpose.core.undistort), the frame header's ``distortion``, the BOP keys, the simulator's
lens (sim_link.lens, ``flightpose synth --distortion``), and a pose through a distorted frame."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest

from flightpose.bop.layout import BopFormatError
from flightpose.bop.reader import BopDataset, load_scene_camera
from flightpose.core.distortion import PINHOLE, Distortion
from flightpose.core.intrinsics import SWISSCUBE_SENSOR
from flightpose.core.undistort import (
    distort_pixels,
    opencv_K,
    remap_tables,
    undistort_image,
    undistort_pixels,
)
from flightpose.wire import protocol as P
from flightpose.wire.codec import decode_header
from sim_link.scene import SceneConfig, render_frame
from sim_link.target import build_swisscube
from tests.test_refine import _state
from tests.test_service import IMAGE, K_SENSOR, Running, build_target_model, header

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "cube.onnx"
D = build_swisscube().diameter
K = SWISSCUBE_SENSOR.K  # 1024², 100° diagonal
BARREL = Distortion("plumb_bob", (-0.25, 0.0, 0.0, 0.0, 0.0))
FISHEYE = Distortion("fisheye", (-0.05, 0.01, 0.0, 0.0))
RATIONAL = Distortion("plumb_bob", (-0.3, 0.1, 1e-3, -2e-3, 0.01, 0.01, 2e-3, 1e-3))


# ---- the model --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("model", "coefficients", "words"),
    [
        ("kannala", (0.1,), ("model: expected one of pinhole, plumb_bob, fisheye", "found 'kannala'")),
        ("plumb_bob", (0.1, 0.0, 0.0, 0.0), ("coefficients: expected 5 (k1 k2 p1 p2 k3) or 8", "found 4")),
        ("fisheye", (0.1,) * 5, ("coefficients: expected 4 (k1 k2 k3 k4) numbers for fisheye", "found 5")),
        ("pinhole", (0.1,), ("coefficients: expected 0 numbers for pinhole", "found 1")),
        ("fisheye", (0.1, math.nan, 0.0, 0.0), ("coefficients: expected finite numbers", "found k2 = nan")),
        ("plumb_bob", (math.inf, 0, 0, 0, 0), ("coefficients: expected finite numbers", "found k1 = inf")),
        ("fisheye", ("0.1", 0, 0, 0), ("coefficients: expected numbers", "found '0.1' (str)")),
        ("fisheye", (True, 0, 0, 0), ("coefficients: expected numbers", "found True (bool)")),
    ],
)
def test_a_lens_is_validated_naming_the_field_the_expected_and_the_found(model, coefficients, words):
    with pytest.raises(ValueError) as info:
        Distortion(model, coefficients)
    for word in words:
        assert word in str(info.value), str(info.value)


def test_a_lens_without_distortion_is_the_pinhole_and_the_image_is_untouched():
    assert PINHOLE.is_pinhole and Distortion("plumb_bob", (0, 0, 0, 0, 0)).is_pinhole
    assert not BARREL.is_pinhole and BARREL.coefficients == (-0.25, 0.0, 0.0, 0.0, 0.0)
    assert hash(Distortion("fisheye", [-0.05, 0.01, 0, 0])) == hash(FISHEYE)  # a list is kept as a tuple
    assert undistort_image(IMAGE, K_SENSOR, PINHOLE) is IMAGE


# ---- the remap tables ---------------------------------------------------------------------------


def _table_points(lens: Distortion, step: int = 16):
    """(pinhole pixels p, the table's distorted positions q of them) on a grid over the image, pixel-edge."""
    map_x, map_y = remap_tables(K, lens, (1024, 1024))
    v, u = np.mgrid[0:1024:step, 0:1024:step]
    q = np.c_[map_x[v, u].ravel(), map_y[v, u].ravel()].astype(np.float64) + 0.5
    return np.c_[u.ravel(), v.ravel()] + 0.5, q


@pytest.mark.parametrize("lens", [BARREL, FISHEYE, RATIONAL], ids=["plumb_bob", "fisheye", "rational"])
def test_the_remap_tables_are_inverted_by_cv2_undistort_points_over_the_image(lens):
    """For a grid of pinhole pixels p, cv2.undistortPoints (cv2.fisheye.undistortPoints) of the table's
    entry, distort(p), gives p back within 0.05 px. k1 = −0.25 alone folds at r = 1.155 (701 px from
    the centre, the image's corners are at 724 px): the tables mark the pixels past it, and OpenCV's
    fixed-point iteration converges too slowly in the last 5 % before it, so there the grid stops at
    r = 1.1."""
    p, q = _table_points(lens)
    r = np.linalg.norm((p - K[:2, 2]) / K[0, 0], axis=1)
    reached = q[:, 0] >= 0
    if lens is BARREL:
        assert reached[r < 1.15].all() and not reached[r > 1.16].any()  # the corners see no ray
        reached &= r <= 1.1
    else:
        assert reached.all()
    K_cv, coeffs = opencv_K(K), np.asarray(lens.coefficients)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    src = (q[reached] - 0.5).reshape(-1, 1, 2)
    if lens.model == "fisheye":
        back = cv2.fisheye.undistortPoints(src, K_cv, coeffs, R=np.eye(3), P=K_cv, criteria=criteria)
    else:
        back = cv2.undistortPoints(src, K_cv, coeffs, R=None, P=K_cv, criteria=criteria)
    err = np.linalg.norm(back.reshape(-1, 2) + 0.5 - p[reached], axis=1)
    assert err.max() < 0.05, err.max()
    # the point maps agree with the tables, and plumb_bob's is cv2.projectPoints' formula
    assert np.abs(distort_pixels(p[reached], K, lens) - q[reached]).max() < 1e-3
    assert np.linalg.norm(undistort_pixels(q[reached], K, lens) - p[reached], axis=1).max() < 0.01
    if lens.model == "plumb_bob":
        rays = np.c_[p, np.ones(len(p))] @ np.linalg.inv(K).T
        cv_q, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K_cv, coeffs)
        np.testing.assert_allclose(distort_pixels(p, K, lens), cv_q.reshape(-1, 2) + 0.5, atol=1e-9)


def test_the_tables_are_built_once_per_camera_and_read_only():
    first = remap_tables(K, FISHEYE, (1024, 1024))
    assert remap_tables(K.copy(), Distortion("fisheye", (-0.05, 0.01, 0, 0)), (1024, 1024))[0] is first[0]
    assert remap_tables(K, FISHEYE, (512, 1024))[0] is not first[0]
    with pytest.raises(ValueError):
        first[0][0, 0] = 0.0


# ---- a pose through a distorted frame ---------------------------------------------------------


@pytest.fixture(scope="module")
def estimator():
    from flightpose.estimate.model import load_model
    from flightpose.estimate.pipeline import Estimator

    return Estimator(load_model(MODEL, threads=2))


@pytest.mark.skipif(not MODEL.is_file(), reason="models/cube.onnx is not in this checkout")
@pytest.mark.parametrize("lens", [BARREL, FISHEYE], ids=["plumb_bob", "fisheye"])
def test_a_distorted_frame_gives_its_pose_back_through_the_single_frame_path(estimator, lens):
    """A target at 3 d rendered through the lens (sim_link.lens) and remapped to the pinhole camera with
    the same K: the single-frame path's pose within 0.01 d (ADD) of the truth; the frame read as if
    it were pinhole is off by more than 0.03 d (the lens moves the silhouette by pixels)."""
    from flightpose.measure.metrics import add

    frame = render_frame(_state(False, 3.0), replace(SceneConfig(), distortion=lens))
    pts = build_swisscube().vertices
    estimate, record = estimator.estimate(undistort_image(frame.image, frame.K, lens), frame.K)
    assert estimate.ok, (estimate.status, record)
    assert add(estimate.R, estimate.t, frame.R, frame.t_mm, pts) / D < 0.01
    assert np.all(np.isfinite(estimate.covariance))
    unremapped, _ = estimator.estimate(frame.image, frame.K)
    assert not unremapped.ok or add(unremapped.R, unremapped.t, frame.R, frame.t_mm, pts) / D > 0.03


# ---- the wire -----------------------------------------------------------------------------------


def test_a_header_without_distortion_packs_as_before_and_one_with_it_round_trips():
    h = decode_header(msgpack.packb(header(5)))
    assert h.lens is PINHOLE
    assert list(msgpack.unpackb(P.pack(h))) == [
        "protocol",
        "frame_id",
        "stamp",
        "width",
        "height",
        "encoding",
        "K",
        "camera_id",
        "k_convention",
        "gt_R",
        "gt_t_m",
        "deadline_ms",
    ]  # the fields a frame packed before `distortion` existed, in their order
    lensed = decode_header(msgpack.packb(header(6, distortion=FISHEYE.as_dict())))
    assert lensed.lens == FISHEYE
    assert decode_header(P.pack(lensed)) == lensed


BAD_LENSES = [
    (
        "unknown model",
        {"model": "kannala_brandt", "coefficients": [0.1]},
        "distortion: model: expected one of",
    ),
    (
        "wrong count",
        {"model": "plumb_bob", "coefficients": [-0.25, 0.0]},
        "distortion: coefficients: expected 5",
    ),
    (
        "NaN",
        {"model": "fisheye", "coefficients": [0.1, math.nan, 0.0, 0.0]},
        "distortion: coefficients: expected finite",
    ),
]


def test_a_bad_lens_is_rejected_with_its_reason_and_the_next_frame_is_served(tmp_path):
    """Unknown model, wrong count, NaN: ``rejected`` / ``bad_distortion`` with a detail naming the problem;
    a wrongly typed lens is ``header_invalid``; the good frame after each is answered; and a distorted
    frame reaches the estimator remapped to the pinhole camera with its K (decode time)."""
    seen = []

    class Recorder:
        def __init__(self, est):
            self.est = est

        def __getattr__(self, name):
            return getattr(self.est, name)

        def estimate(self, image, K, **kw):
            seen.append(np.array(image))
            return self.est.estimate(image, K, **kw)

    model = build_target_model(tmp_path / "target.onnx")
    typed = ("coefficients not numbers", {"model": "fisheye", "coefficients": ["a", 0, 0, 0]}, "distortion.")
    with Running(model, estimator_wrap=Recorder) as r:
        for i, (name, lens, detail) in enumerate([*BAD_LENSES, typed]):
            r.client.send(header(10 + i, distortion=lens))
            msg = r.client.next(b"pose")
            reason = "header_invalid" if lens is typed[1] else "bad_distortion"
            assert (msg["status"], msg["reason"], msg["frame_id"]) == ("rejected", reason, 10 + i), (
                name,
                msg,
            )
            assert msg["detail"].startswith(detail), (name, msg["detail"])
            r.client.send(header(100 + i))
            msg = r.client.next(b"pose")
            assert (msg["frame_id"], msg["status"]) == (100 + i, "ok"), name
        r.client.send(header(200, distortion=BARREL.as_dict()))
        msg = r.client.next(b"pose")
        h = r.client.next(b"health", where=lambda m: m["counters"]["frames_accepted"] == 9)
    assert msg["status"] == "ok" and msg["frame_id"] == 200
    assert h["rejections"] == {"bad_distortion": 3, "header_invalid": 1}
    assert len(seen) == 5 and np.array_equal(seen[0], IMAGE)
    np.testing.assert_array_equal(seen[-1], undistort_image(IMAGE, K_SENSOR, BARREL))
    assert not np.array_equal(seen[-1], IMAGE)


# ---- BOP and the simulator ----------------------------------------------------------------------


def _scene_camera(tmp_path: Path, entries: dict) -> Path:
    path = tmp_path / "scene_camera.json"
    k = [100.0, 0.0, 32.0, 0.0, 100.0, 32.0, 0.0, 0.0, 1.0]
    path.write_text(json.dumps({key: {"cam_K": k, **e} for key, e in entries.items()}))
    return path


def test_the_bop_reader_reads_cam_model_and_cam_dist(tmp_path):
    cams = load_scene_camera(
        _scene_camera(
            tmp_path,
            {
                "0": {},
                "1": {"cam_dist": [-0.25, 0, 0, 0, 0]},
                "2": {"cam_model": "fisheye", "cam_dist": [-0.05, 0.01, 0, 0]},
                "3": {"cam_model": "pinhole"},
            },
        )
    )
    assert cams[0].distortion is PINHOLE and cams[3].distortion.is_pinhole
    assert cams[1].distortion == BARREL  # cam_dist alone: OpenCV's plumb_bob
    assert cams[2].distortion == FISHEYE
    for entry, words in (
        ({"cam_dist": [0.1, 0.2]}, ("image 0 cam_dist", "expected 5 (k1 k2 p1 p2 k3) or 8", "found 2")),
        (
            {"cam_model": "kb", "cam_dist": [0.1]},
            ("image 0 cam_model", "expected one of pinhole", "found 'kb'"),
        ),
        ({"cam_model": "fisheye", "cam_dist": 0.1}, ("image 0 cam_dist", "expected a list of numbers")),
        ({"cam_model": "fisheye", "cam_dist": [0, None, 0, 0]}, ("image 0 cam_dist", "expected numbers")),
    ):
        with pytest.raises(BopFormatError) as info:
            load_scene_camera(_scene_camera(tmp_path, {"0": entry}))
        for word in words:
            assert word in str(info.value), str(info.value)


def test_synth_distortion_writes_the_lens_and_keeps_the_poses_and_eval_remaps(tmp_path):
    """``flightpose synth --distortion``: scene_camera.json gains cam_model and cam_dist, the poses and K
    are the pinhole set's (same seed), the reader carries the lens onto every record, eval reads the
    frame remapped (in colour), and the lens's mask remapped by the runtime is the pinhole mask."""
    from flightpose.measure.evaluate import _read_frame
    from sim_link.synth import main

    args = [
        "--test-scenes",
        "1",
        "--frames",
        "2",
        "--size",
        "128",
        "--seed",
        "4",
        "--workers",
        "1",
        "--no-progress",
    ]
    assert main(["--out", str(tmp_path / "pin"), *args]) == 0
    assert (
        main(["--out", str(tmp_path / "lens"), *args, "--distortion", "fisheye", "-0.05", "0.01", "0", "0"])
        == 0
    )
    scene = Path("testing/seq_000000/000000")
    gt = [(tmp_path / s / scene / "scene_gt.json").read_text() for s in ("pin", "lens")]
    assert gt[0] == gt[1]
    cam = json.loads((tmp_path / "lens" / scene / "scene_camera.json").read_text())
    assert cam["0"]["cam_model"] == "fisheye" and cam["0"]["cam_dist"] == [-0.05, 0.01, 0.0, 0.0]
    assert "cam_dist" not in json.loads((tmp_path / "pin" / scene / "scene_camera.json").read_text())["0"]
    config = json.loads((tmp_path / "lens" / ".synth" / "config.json").read_text())
    assert config["distortion"] == FISHEYE.as_dict()
    pin, lens = (BopDataset(tmp_path / s).split("testing") for s in ("pin", "lens"))
    assert [r.distortion for r in lens] == [FISHEYE, FISHEYE] and pin[0].distortion is PINHOLE
    np.testing.assert_array_equal(pin[0].K, lens[0].K)
    image, encoded = _read_frame(lens[0], mono=False, grey=True)
    raw = cv2.imread(str(lens[0].image_path))
    assert encoded is None and image.shape == raw.shape
    np.testing.assert_array_equal(image, undistort_image(raw, lens[0].K, FISHEYE))
    # the simulator's lens and the runtime's remap are inverses: the lens's mask, remapped, is the pinhole one
    state = _state(False, 3.0)
    cfg = SceneConfig().with_size(256)
    pinhole = render_frame(state, cfg)
    through = render_frame(state, replace(cfg, distortion=BARREL))
    back = undistort_image(through.mask.astype(np.uint8) * 255, through.K, BARREL, border=0) > 127
    iou = (back & pinhole.mask).sum() / (back | pinhole.mask).sum()
    assert iou > 0.97 and (through.mask ^ pinhole.mask).sum() > 0.05 * pinhole.mask.sum(), iou
