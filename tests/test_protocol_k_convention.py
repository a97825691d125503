"""The pixel convention of a frame's K (``k_convention``): the estimator always sees pixel-edge K."""

from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np
import pytest

from flightpose.core.camera import project
from flightpose.core.intrinsics import SWISSCUBE_SENSOR, intrinsics_from_fov
from flightpose.wire import protocol as P
from flightpose.wire.codec import decode_header

ROOT = Path(__file__).resolve().parents[1]
#: a centred 1024² sensor, as this project writes K (pixel-edge: cx = W/2) and as OpenCV does (W/2 − 0.5)
K_EDGE = intrinsics_from_fov(1024, 1024, 100.0)
K_CENTRE = K_EDGE - np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.5], [0.0, 0.0, 0.0]])


def hdr(**changes) -> dict:
    h = {
        "protocol": P.PROTOCOL_VERSION,
        "frame_id": 3,
        "stamp": {"sec": 1_700_000_000, "nanosec": 0, "base": "sim"},
        "width": 1024,
        "height": 1024,
        "encoding": "mono8",
        "K": K_EDGE.tolist(),
    }
    h.update(changes)
    return {k: v for k, v in h.items() if v is not ...}


def decode(**changes) -> P.FrameHeader:
    return decode_header(msgpack.packb(hdr(**changes)))


def rejection(**changes) -> P.ProtocolError:
    with pytest.raises(P.ProtocolError) as info:
        decode(**changes)
    return info.value


def test_the_sensors_principal_point_is_512_edge_and_511_5_centre():
    assert K_EDGE[0, 2] == K_EDGE[1, 2] == 512.0  # intrinsics_from_fov: pixel-edge, W/2
    assert K_CENTRE[0, 2] == K_CENTRE[1, 2] == 511.5  # OpenCV's calibration: (W - 1)/2


def test_the_default_is_pixel_edge_and_K_reaches_the_estimator_unchanged():
    for h in (decode(), decode(k_convention=None), decode(k_convention="pixel_edge")):
        assert h.k_convention is P.KConvention.pixel_edge
        np.testing.assert_array_equal(h.intrinsics, K_EDGE)


def test_a_pixel_centre_K_gives_the_estimator_the_equivalent_pixel_edge_K():
    edge = decode()
    centre = decode(K=K_CENTRE.tolist(), k_convention="pixel_centre")
    assert centre.k_convention is P.KConvention.pixel_centre
    assert centre.K == K_CENTRE.tolist()  # the header keeps what was sent
    np.testing.assert_array_equal(centre.intrinsics, edge.intrinsics)  # the estimator's K: identical
    assert centre.intrinsics[0, 2] == 512.0 and centre.intrinsics[1, 2] == 512.0
    # the same K mislabelled (sent as pixel_edge) is half a pixel off: the field is what makes the two agree
    assert decode(K=K_CENTRE.tolist()).intrinsics[0, 2] == 511.5


def test_the_shift_is_the_sign_of_the_pixel_centre_convention():
    """A point at pixel-centre coordinate u is at u + 0.5 in pixel-edge coordinates (pixel k: centre k
    vs [k, k+1)): projecting through either header's K and reading it in its own convention lands in
    the same pixel, and the converted K projects exactly where the pixel-edge one does."""
    K = [[800.0, 0.3, 300.25], [0.0, 790.0, 200.75], [0.0, 0.0, 1.0]]  # with skew: only cx, cy move
    centre = decode_header(msgpack.packb(hdr(width=640, height=480, K=K, k_convention="pixel_centre")))
    points = np.array([[0.1, -0.05, 2.0], [-0.3, 0.2, 3.0], [0.0, 0.0, 1.0]])
    R, t = np.eye(3), np.zeros(3)
    uv_centre = project(points, R, t, np.asarray(K))
    uv_edge = project(points, R, t, centre.intrinsics)
    np.testing.assert_allclose(uv_edge - uv_centre, 0.5, atol=1e-12)
    np.testing.assert_array_equal(np.floor(uv_edge), np.round(uv_centre))  # the pixel either one names
    assert (
        centre.intrinsics[0, 1] == 0.3
        and centre.intrinsics[0, 0] == 800.0
        and centre.intrinsics[1, 1] == 790.0
    )


def test_an_unknown_k_convention_is_header_invalid_naming_the_field_the_values_and_the_value():
    for bad, shown in (("opencv", "'opencv'"), ("pixel_center", "'pixel_center'"), (1, "1 (int)")):
        err = rejection(k_convention=bad)
        assert err.reason is P.RejectReason.header_invalid and err.frame_id == 3 and err.stamp is not None
        assert err.text.startswith("k_convention: expected "), err.text
        if isinstance(bad, str):
            assert "'pixel_edge'" in err.text and "'pixel_centre'" in err.text, err.text
        assert err.text.endswith(f"found {shown}" + (" (str)" if isinstance(bad, str) else "")), err.text
    assert rejection(k_convention=b"pixel_edge").reason is P.RejectReason.header_invalid  # bin is no string


def test_k_convention_applies_to_an_explicit_K_only():
    """A known camera's K is pixel-edge already: with camera_id and no K, pixel_edge (or nothing) is
    accepted and pixel_centre is rejected, naming the field and the camera; with K and camera_id (K
    wins) it converts K."""
    published = np.asarray(SWISSCUBE_SENSOR.published_K)
    for k_convention in (..., None, "pixel_edge"):
        h = decode(K=..., camera_id="swisscube", k_convention=k_convention)
        np.testing.assert_array_equal(h.intrinsics, published)
    err = rejection(K=..., camera_id="swisscube", k_convention="pixel_centre")
    assert err.reason is P.RejectReason.header_invalid and err.frame_id == 3
    assert err.text.startswith("k_convention: expected pixel_edge or absent when K is not sent"), err.text
    assert "found 'pixel_centre' with camera_id 'swisscube' and no K" in err.text, err.text
    # neither K nor camera_id: the missing intrinsics are the error, whatever k_convention says
    assert rejection(K=..., k_convention="pixel_centre").reason is P.RejectReason.bad_intrinsics
    both = decode(K=K_CENTRE.tolist(), camera_id="swisscube", k_convention="pixel_centre")
    np.testing.assert_array_equal(both.intrinsics, K_EDGE)


def test_k_convention_survives_the_round_trip_and_bad_K_is_still_bad_intrinsics():
    h = decode(K=K_CENTRE.tolist(), k_convention="pixel_centre")
    back = decode_header(P.pack(h))
    assert back == h and back.k_convention is P.KConvention.pixel_centre
    assert msgpack.unpackb(P.pack(decode()))["k_convention"] == "pixel_edge"
    nan_k = K_CENTRE.tolist()
    nan_k[0][2] = float("nan")
    assert rejection(K=nan_k, k_convention="pixel_centre").reason is P.RejectReason.bad_intrinsics


def test_the_doc_states_the_convention_and_the_opencv_correction():
    doc = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    assert "| `k_convention` | string: `pixel_edge`, `pixel_centre` |" in doc
    assert "**pixel-edge**" in doc and "`cx = 512.0`" in doc and "`cx = 511.5`" in doc
    assert "add 0.5 to `K[0][2]` and `K[1][2]`" in doc
    assert "`k_convention` applies to an explicit K only" in doc
