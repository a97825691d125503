"""mono16: a raw sensor's linear 10–16-bit samples on the wire, put on the model's camera response."""

from __future__ import annotations

import math

import cv2
import msgpack
import numpy as np
import pytest

from flightpose.core.tone import wide_to_8bit
from flightpose.wire import protocol as P
from flightpose.wire.codec import decode_header
from flightpose.wire.pixels import decode_pixels

MONO = ("colour", "mono")
K = [[200.0, 0.0, 64.0], [0.0, 200.0, 48.0], [0.0, 0.0, 1.0]]


def hdr(**changes) -> P.FrameHeader:
    h = {
        "protocol": P.PROTOCOL_VERSION,
        "frame_id": 3,
        "stamp": {"sec": 1_700_000_000, "nanosec": 5, "base": "unix"},
        "width": 128,
        "height": 96,
        "encoding": "mono16",
        "K": K,
    }
    h.update(changes)
    return decode_header(msgpack.packb(h))


def reason(header, payload, modes=MONO) -> str:
    with pytest.raises(P.ProtocolError) as info:
        decode_pixels(header, payload, modes)
    return info.value.reason.value


def _linear_12bit(grey: np.ndarray) -> np.ndarray:
    """The 12-bit linear counts that a camera of response sqrt writes as ``grey`` (8-bit)."""
    return np.round(4095.0 * (grey.astype(np.float64) / 255.0) ** 2).astype("<u2")


def test_the_tone_curve_is_the_camera_response_over_the_bit_depth():
    v = np.array([0, 1, 1024, 2048, 4095], np.uint16)
    expected = [round(255.0 * math.sqrt(x / 4095.0)) for x in v.tolist()]
    assert wide_to_8bit(v, 12, 2.0).tolist() == expected
    assert wide_to_8bit(np.array([65535], np.uint16), 16, 2.0).tolist() == [255]
    assert wide_to_8bit(np.array([1023], np.uint16), 10, 1.0).tolist() == [255]  # a linear camera


def test_a_raw_12_bit_frame_decodes_to_the_8_bit_frame_of_the_same_camera():
    grey = np.random.default_rng(0).integers(0, 256, (96, 128), dtype=np.uint8)
    samples = _linear_12bit(grey)
    image = decode_pixels(hdr(bit_depth=12), samples.tobytes(), MONO)
    assert image.dtype == np.uint8 and image.shape == (96, 128)
    err = np.abs(image.astype(int) - grey)
    # the round trip through 12 linear bits: a count is 0.6 levels of 8 bits at grey 8, 2.5 at grey 2
    assert err[grey >= 8].max() <= 1 and err.max() <= 2
    # little-endian words: the same samples big-endian are other values
    swapped = decode_pixels(hdr(bit_depth=16), samples.byteswap().tobytes(), MONO)
    assert not np.array_equal(swapped, image)


def test_a_16_bit_png_is_read_as_its_linear_samples():
    grey = np.random.default_rng(1).integers(0, 256, (96, 128), dtype=np.uint8)
    samples = _linear_12bit(grey)
    png = cv2.imencode(".png", samples.astype(np.uint16))[1].tobytes()
    raw = decode_pixels(hdr(bit_depth=12), samples.tobytes(), MONO)
    assert np.array_equal(decode_pixels(hdr(encoding="png", bit_depth=12), png, MONO), raw)


def test_wrong_sizes_ranges_and_depths_are_rejected_with_their_reason():
    samples = np.full((96, 128), 4000, "<u2")
    assert reason(hdr(bit_depth=12), samples.tobytes()[:-2]) == "payload_size"
    assert reason(hdr(bit_depth=12), samples.tobytes()[: 96 * 128]) == "payload_size"  # mono8's size
    over = samples.copy()
    over[5, 7] = 4096
    assert reason(hdr(bit_depth=12), over.tobytes()) == "sample_range"
    assert decode_pixels(hdr(), over.tobytes(), MONO).shape == (96, 128)  # 16 bits when absent
    assert reason(hdr(bit_depth=12), samples.tobytes(), ("colour",)) == "mode_not_supported"
    png8 = cv2.imencode(".png", np.zeros((96, 128), np.uint8))[1].tobytes()
    assert reason(hdr(encoding="png", bit_depth=12), png8) == "sample_range"
    assert decode_pixels(hdr(encoding="png", bit_depth=8), png8, MONO).dtype == np.uint8


@pytest.mark.parametrize(
    "changes",
    [
        {"encoding": "jpeg", "bit_depth": 12},  # an 8-bit encoding
        {"encoding": "mono8", "bit_depth": 10},
        {"bit_depth": 7},
        {"bit_depth": 17},
        {"bit_depth": 12.0},  # no conversions
    ],
)
def test_a_bit_depth_the_encoding_cannot_have_is_header_invalid(changes):
    with pytest.raises(P.ProtocolError) as info:
        hdr(**changes)
    assert info.value.reason.value == "header_invalid"
    assert "bit_depth" in info.value.text


def test_a_header_without_bit_depth_packs_as_before_the_field():
    h = hdr(encoding="bgr8")
    assert "bit_depth" not in h.model_dump(mode="json", exclude_none=False)
    assert hdr(bit_depth=12).significant_bits == 12 and h.significant_bits == 16


# ---- a raw sensor's sets: flightpose synth --bit-depth, read as the service reads mono16 ------------------
@pytest.fixture(scope="module")
def twins(tmp_path_factory):
    """(an 8-bit colour set, its 12-bit raw mono twin): the same seed, 2 sequences of 2 frames at 128²."""
    from sim_link.synth import main

    root = tmp_path_factory.mktemp("raw12")
    args = [
        "--test-scenes",
        "2",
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
    assert main(["--out", str(root / "colour"), *args]) == 0
    assert main(["--out", str(root / "raw12"), *args, "--bit-depth", "12"]) == 0
    return root / "colour", root / "raw12"


def test_a_12_bit_set_holds_16_bit_png_frames_of_the_same_poses(twins):
    from flightpose.bop.reader import BopDataset

    colour, raw = (BopDataset(p).split("testing") for p in twins)
    assert [r.image_path.suffix for r in raw] == [".png"] * 4 and all(
        r.image_path.parent.name == "gray" for r in raw
    )
    assert [r.bit_depth for r in raw] == [12] * 4 and [r.bit_depth for r in colour] == [8] * 4
    for a, b in zip(colour, raw, strict=True):
        assert np.allclose(a.R, b.R) and np.allclose(a.t_mm, b.t_mm) and np.allclose(a.K, b.K)
        samples = cv2.imread(str(b.image_path), cv2.IMREAD_UNCHANGED)
        assert samples.dtype == np.uint16 and samples.ndim == 2 and 0 < samples.max() <= 4095


def test_a_raw_frame_reads_as_the_8_bit_camera_would_have_delivered_it(twins):
    """On the tone curve, the 12-bit frame is the colour frame's grey within what the JPEG, the grey
    weights on linear values and the 12-bit darks change (a few levels)."""
    from flightpose.bop.reader import BopDataset, read_image

    colour, raw = (BopDataset(p).split("testing") for p in twins)
    for a, b in zip(colour, raw, strict=True):
        grey8 = read_image(a.image_path, a.bit_depth, grey=True).astype(int)
        grey12 = read_image(b.image_path, b.bit_depth, grey=True)
        assert grey12.dtype == np.uint8 and grey12.shape == grey8.shape
        assert np.median(np.abs(grey12.astype(int) - grey8)) <= 3
        assert read_image(b.image_path, b.bit_depth).shape == (
            *grey8.shape,
            3,
        )  # colour asked: 3 equal channels


def test_the_bit_depth_key_is_checked(tmp_path):
    import json

    from flightpose.bop.layout import BopFormatError
    from flightpose.bop.reader import load_scene_camera

    path = tmp_path / "scene_camera.json"
    entry = {"cam_K": [100.0, 0, 50, 0, 100.0, 50, 0, 0, 1]}
    for bad in (17, 7, "12", 12.0, True):
        path.write_text(json.dumps({"0": {**entry, "cam_bit_depth": bad}}))
        with pytest.raises(BopFormatError, match="cam_bit_depth"):
            load_scene_camera(path)
    path.write_text(json.dumps({"0": entry}))
    assert load_scene_camera(path)[0].bit_depth == 8
