"""Other camera sizes: a non-square set from ``flightpose synth --size W H``, and a non-square frame through
the whole single-frame path (wide pass, fovea views, refinement) with the shipped artifact."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from flightpose.bop.reader import BopDataset
from flightpose.core.intrinsics import intrinsics_from_fov
from flightpose.measure.metrics import add
from sim_link.scene import SceneConfig, SceneSampler, render_frame
from sim_link.synth import main

MODEL = Path(__file__).resolve().parents[1] / "models" / "cube.onnx"


def _synth(out: Path, *size: str) -> int:
    args = ["--test-scenes", "2", "--frames", "2", "--seed", "3", "--workers", "1", "--no-progress"]
    return main(["--out", str(out), *args, "--size", *size])


def test_a_non_square_set_has_its_size_and_the_same_field_of_view(tmp_path):
    assert _synth(tmp_path / "wide", "160", "100") == 0
    records = BopDataset(tmp_path / "wide").split("testing")
    assert len(records) == 4
    for rec in records:
        assert cv2.imread(str(rec.image_path)).shape == (100, 160, 3)
        np.testing.assert_allclose(rec.K, intrinsics_from_fov(160, 100, SceneConfig().diagonal_fov_deg))
    assert json.loads((tmp_path / "wide" / ".synth" / "config.json").read_text())["size"] == [160, 100]
    # a square set keeps one number, as every set before non-square ones
    assert _synth(tmp_path / "square", "96") == 0
    assert json.loads((tmp_path / "square" / ".synth" / "config.json").read_text())["size"] == 96
    with pytest.raises(SystemExit):
        _synth(tmp_path / "bad", "96", "96", "96")


@pytest.mark.skipif(not MODEL.is_file(), reason="models/cube.onnx is not in this checkout")
def test_a_non_square_frame_goes_through_the_whole_path():
    """A 1024 × 640 frame (the 1024² SwissCube camera's rows 192–832, cy moved) is estimated and refined like
    the square frame it is cut from: both within ADD-0.05d of the truth."""
    from flightpose.estimate.model import load_model
    from flightpose.estimate.pipeline import Estimator

    cfg = SceneConfig()
    state = SceneSampler(cfg, seed=3).sequence(1, 2, 5)[0]
    frame = render_frame(state._replace(t_mm=np.array([0.05, 0.02, 1.0]) * 3.5 * 178.5), cfg)
    estimator = Estimator(load_model(MODEL, threads=1))
    crop = np.ascontiguousarray(frame.image[192:832])
    K = frame.K.copy()
    K[1, 2] -= 192.0
    pts = np.asarray(estimator.refiner.model.vertices)
    for image, camera in ((frame.image, frame.K), (crop, K)):
        est, record = estimator.estimate(image, camera)
        assert est.ok and record.pose_from == "refined", (est.status, record.pose_from)
        assert add(est.R, est.t, frame.R, frame.t_mm, pts) / 178.5 < 0.05
