"""Every reader of a BOP set's frames outside ``flightpose eval`` gives the pipeline a lens's frame remapped
to the pinhole camera with its K (flightpose.core.undistort), as the service does: ``flightpose bench
--data`` (its frames carry the lens in the header and its runner remaps them), the no-target and
covariance fits (export.calibrate), the training cache (export.data). Real sets from ``flightpose synth``,
a pinhole one and its twin through a barrel lens (same seed: the same poses and K)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from flightpose.bop.reader import BopDataset
from flightpose.core.distortion import PINHOLE, Distortion
from flightpose.core.undistort import undistort_image
from flightpose.measure.bench_frames import encode_frames, frame_image, spread, stream
from flightpose.wire.pixels import decode_pixels

BARREL = Distortion("plumb_bob", (-0.25, 0.0, 0.0, 0.0, 0.0))
MODES = ("colour", "mono")  # an artifact taking either camera mode


@pytest.fixture(scope="module")
def twins(tmp_path_factory) -> tuple[Path, Path]:
    """(pinhole set, its barrel-lens twin): 2 sequences of 3 frames at 256²."""
    from sim_link.synth import main

    root = tmp_path_factory.mktemp("lens_readers")
    args = [
        "--test-scenes",
        "2",
        "--frames",
        "3",
        "--size",
        "256",
        "--seed",
        "7",
        "--workers",
        "1",
        "--no-progress",
    ]
    assert main(["--out", str(root / "pin"), *args]) == 0
    assert (
        main(["--out", str(root / "lens"), *args, "--distortion", "plumb_bob", "-0.25", "0", "0", "0", "0"])
        == 0
    )
    return root / "pin", root / "lens"


def _decoded(jpeg: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)


@pytest.mark.parametrize("encoding", ["jpeg", "bgr8", "mono8", "mono16"])
def test_bench_sends_a_lens_frame_with_its_lens_and_reads_it_remapped(twins, encoding):
    """bench's frames of a lens set carry the record's lens; sent in any encoding, its header says so and
    the image bench's runner gives the pipeline (``frame_image``, the service's decode) is the file
    remapped to the pinhole camera, not the file as it is."""
    got = spread(str(twins[1]), "testing", 3)
    assert [lens for _, _, lens in got.frames] == [BARREL] * 3
    (frame, K), *_ = encode_frames(got.frames, encoding)
    assert frame.header.lens == BARREL
    np.testing.assert_array_equal(K, got.frames[0][1])
    raw = _decoded(got.frames[0][0])
    if encoding in ("mono8", "mono16"):
        raw = cv2.cvtColor(raw, cv2.COLOR_BGR2GRAY)
    if encoding == "mono16":  # 12 linear bits and back: the darkest levels move by a level or two
        assert frame.header.bit_depth == 12
        back = decode_pixels(frame.header.model_copy(update={"distortion": None}), frame.payload, MODES)
        assert np.abs(back.astype(int) - raw).max() <= 2
        raw = back
    image = frame_image(frame, MODES)
    np.testing.assert_array_equal(image, undistort_image(raw, K, BARREL))
    assert image.shape == raw.shape and np.abs(image.astype(int) - raw.astype(int)).max() > 50


def test_bench_sends_a_pinhole_frame_as_it_is(twins):
    """A pinhole set's frames (and bare (bytes, K) pairs) go without ``distortion`` and are read as decoded."""
    got = stream(str(twins[0]), "testing", 4)
    assert [lens for _, _, lens in got.frames] == [PINHOLE] * 4 and got.starts == [0, 3]
    (frame, _), (bare, _) = encode_frames([got.frames[0], got.frames[0][:2]], "jpeg")
    assert frame.header.distortion is None and bare.header.distortion is None
    np.testing.assert_array_equal(frame_image(frame, MODES), _decoded(got.frames[0][0]))


def test_bench_runner_steps_the_remapped_frame(twins, tmp_path):
    """``Runner.step``: the image the estimator gets from a lens frame is the remapped one."""
    from flightpose.measure.bench import Runner

    try:
        from tests.bop_fixture import write_two_pass_model
    except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
        from bop_fixture import write_two_pass_model

    runner = Runner(str(write_two_pass_model(tmp_path / "two_pass.onnx")), threads=1)
    seen = []
    estimate = runner.estimator.estimate
    runner.estimator.estimate = lambda image, K, **kw: seen.append(image) or estimate(image, K, **kw)
    ((frame, K),) = encode_frames(spread(str(twins[1]), "testing", 1).frames, "jpeg")
    runner.step(frame, K)
    np.testing.assert_array_equal(seen[0], undistort_image(_decoded(frame.payload), K, BARREL))


def test_calibrate_reads_a_lens_record_remapped(twins):
    """export.calibrate's reader (the no-target and covariance fits): the record's image remapped."""
    from export.calibrate import _read

    pin, lens = (BopDataset(root).split("testing")[0] for root in twins)
    raw = cv2.imread(str(lens.image_path))
    np.testing.assert_array_equal(_read(lens), undistort_image(raw, lens.K, BARREL))
    assert np.abs(_read(lens).astype(int) - raw.astype(int)).max() > 0
    np.testing.assert_array_equal(_read(pin), cv2.imread(str(pin.image_path)))


def test_the_training_cache_of_a_lens_set_is_its_pinhole_twins(twins, tmp_path):
    """export.data's cache: a lens set's masks, remapped before the warp to the internal camera, are its
    pinhole twin's (the poses project there); the raw lens masks would not be."""
    from export.data import CachedSplit, build_cache
    from flightpose.core.intrinsics import SWISSCUBE_K_INT, scale_intrinsics

    K_int = scale_intrinsics(np.asarray(SWISSCUBE_K_INT), 0.25)
    pin, lens = (
        CachedSplit(build_cache(root, "testing", (128, 128), K_int, tmp_path, workers=1)) for root in twins
    )
    np.testing.assert_array_equal(pin.R, lens.R)
    a, b = np.asarray(pin.masks) > 0, np.asarray(lens.masks) > 0
    assert (a & b).sum() / (a | b).sum() > 0.9
    raw = [BopDataset(twins[1]).split("testing")[i].load_mask() for i in range(len(a))]
    moved = [(r ^ BopDataset(twins[0]).split("testing")[i].load_mask()).sum() for i, r in enumerate(raw)]
    assert max(moved) > 0.1 * max(m.sum() for m in raw)  # the lens moves the target: the test can fail
