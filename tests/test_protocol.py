"""The wire protocol: models, codec, pixel decoding, and the generated docs/protocol.md."""

from __future__ import annotations

import struct
import time
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightpose.service import protocol_doc
from flightpose.wire import housekeeping as H
from flightpose.wire import protocol as P
from flightpose.wire import telemetry as T
from flightpose.wire.codec import decode_header, encode_frame, split_frame
from flightpose.wire.pixels import corruption_report, decode_pixels, stream_geometry
from flightpose.wire.pose import covariance_to_wire, pose_from_message, pose_message

ROOT = Path(__file__).resolve().parents[1]
K = [[152.0, 0.0, 64.0], [0.0, 152.0, 48.0], [0.0, 0.0, 1.0]]


def hdr(**changes) -> dict:
    h = {
        "protocol": P.PROTOCOL_VERSION,
        "frame_id": 9,
        "stamp": {"sec": 1_700_000_000, "nanosec": 5, "base": "spacecraft"},
        "width": 128,
        "height": 96,
        "encoding": "bgr8",
        "K": K,
    }
    h.update(changes)
    return h


def reason_of(raw: bytes) -> tuple[str, int | None]:
    with pytest.raises(P.ProtocolError) as info:
        decode_header(raw)
    return info.value.reason.value, info.value.frame_id


def test_header_round_trip_keeps_every_field():
    h = P.FrameHeader.model_validate(hdr(gt_R=np.eye(3).tolist(), gt_t_m=[0.0, 0.1, 2.0], deadline_ms=50.0))
    back = decode_header(P.pack(h))
    assert back == h and back.stamp.to_ns() == 1_700_000_000 * 10**9 + 5 and back.stamp.base == "spacecraft"
    np.testing.assert_array_equal(back.intrinsics, np.asarray(K))


def test_known_camera_replaces_K():
    h = decode_header(msgpack.packb(hdr(K=None, camera_id="swisscube")))
    assert h.intrinsics[0, 0] == pytest.approx(607.573)
    assert reason_of(msgpack.packb(hdr(K=None, camera_id="hubble"))) == ("unknown_camera", 9)
    assert reason_of(msgpack.packb(hdr(K=None))) == ("bad_intrinsics", 9)


@pytest.mark.parametrize(
    "raw, reason, frame_id",
    [
        (msgpack.packb(hdr())[:20], "header_not_msgpack", None),
        (b"\xc1", "header_not_msgpack", None),
        (msgpack.packb([1, 2, 3]), "header_not_msgpack", None),
        (msgpack.packb(hdr(protocol=P.PROTOCOL_VERSION + 1)), "protocol_version", 9),
        (msgpack.packb(hdr(protocol=1)), "protocol_version", 9),  # version 1 clients must upgrade
        (msgpack.packb({k: v for k, v in hdr().items() if k != "protocol"}), "protocol_version", 9),
        (msgpack.packb(hdr(encoding="yuyv")), "unknown_encoding", 9),
        (msgpack.packb(hdr(width=0)), "absurd_size", 9),
        (msgpack.packb(hdr(height=10**9)), "absurd_size", 9),
        (msgpack.packb(hdr(width=8000, height=8000)), "absurd_size", 9),
        (msgpack.packb(hdr(K=[[float("nan"), 0, 64], [0, 152, 48], [0, 0, 1]])), "bad_intrinsics", 9),
        (msgpack.packb(hdr(K=[[float("inf"), 0, 64], [0, 152, 48], [0, 0, 1]])), "bad_intrinsics", 9),
        (msgpack.packb(hdr(K=[[-152.0, 0, 64], [0, 152, 48], [0, 0, 1]])), "bad_intrinsics", 9),
        (msgpack.packb(hdr(K=[[152.0, 0], [0, 152, 48], [0, 0, 1]])), "bad_intrinsics", 9),
        (msgpack.packb(hdr(frame_id="seven")), "header_invalid", None),
        (msgpack.packb(hdr(frame_id=-1)), "header_invalid", None),
        (msgpack.packb(hdr(stamp=None)), "header_invalid", 9),
        (msgpack.packb(hdr(surprise=1)), "header_invalid", 9),
        (msgpack.packb(hdr(deadline_ms=float("nan"))), "header_invalid", 9),
        (msgpack.packb(hdr(deadline_ms=float("inf"))), "header_invalid", 9),
        (msgpack.packb(hdr(camera_id="x" * 70_000)), "header_too_large", None),
        (msgpack.packb(hdr(gt_t_m=[0.0, 2.0])), "header_invalid", 9),
        (msgpack.packb(hdr(gt_t_m=[0.0, 0.1, 2.0, 1.0])), "header_invalid", 9),
        (msgpack.packb(hdr(gt_t_m=[0.0, float("nan"), 2.0])), "header_invalid", 9),
        (msgpack.packb(hdr(gt_t_m=[0.0, 0.1, float("inf")])), "header_invalid", 9),
        (msgpack.packb(hdr(gt_R=[[1.0, 0.0], [0.0, 1.0]])), "header_invalid", 9),
        (msgpack.packb(hdr(gt_R=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])), "header_invalid", 9),
        (
            msgpack.packb(hdr(gt_R=[[1.0, 0.0, 0.0], [0.0, float("nan"), 0.0], [0.0, 0.0, 1.0]])),
            "header_invalid",
            9,
        ),
    ],
)
def test_bad_headers_name_their_reason_and_frame_id(raw, reason, frame_id):
    assert reason_of(raw) == (reason, frame_id)


def _detail_of(raw: bytes) -> str:
    with pytest.raises(P.ProtocolError) as info:
        decode_header(raw)
    return info.value.text


@pytest.mark.parametrize(
    "header, field, found",
    [
        (hdr(gt_t_m=[0.0, 2.0]), "gt_t_m", "2 numbers"),
        (hdr(gt_t_m=[0.0, float("nan"), 2.0]), "gt_t_m", "nan"),
        (hdr(gt_R=[[1.0, 0.0], [0.0, 1.0]]), "gt_R", "2 rows"),
        (hdr(gt_R=[[float("inf")] * 3] * 3), "gt_R", "inf"),
        (hdr(deadline_ms=float("nan")), "deadline_ms", "nan"),
        (hdr(deadline_ms=60_000.5), "deadline_ms", "60000.5"),
        (hdr(width=128.0), "width", "128.0 (float)"),
        (hdr(width=9000), "width", "9000 (int)"),
        (hdr(encoding="yuyv"), "encoding", "'yuyv'"),
        ({k: v for k, v in hdr().items() if k != "width"}, "width", "absent"),
        (hdr(surprise=1), "surprise", "unknown field"),
        (hdr(stamp={"sec": 1, "nanosec": 0, "base": "tai"}), "stamp.base", "'tai'"),
        (hdr(K=[[152.0, 0.0], [0.0, 152.0, 48.0], [0.0, 0.0, 1.0]]), "K", "shape"),
        (hdr(K=None, camera_id="hubble"), "camera_id", "'hubble'"),
        (hdr(width=8000, height=8000), "width × height", "8000x8000"),
        (hdr(k_convention="opencv"), "k_convention", "'opencv'"),
    ],
)
def test_every_header_detail_reads_field_expected_found(header, field, found):
    """The detail of a rejected header is "field: expected X, found Y" (the reject reasons table)."""
    text = _detail_of(msgpack.packb(header))
    assert text.startswith(f"{field}: expected "), text
    assert ", found " in text and found in text.split(", found ", 1)[1], text


def test_a_nan_deadline_is_told_a_finite_number_is_expected():
    text = _detail_of(msgpack.packb(hdr(deadline_ms=float("nan"))))
    assert text == "deadline_ms: expected a finite number, found nan (float)"
    assert "60000" not in text  # not "should be ≤ 60000": NaN is not over the limit, it is no number
    assert _detail_of(msgpack.packb(hdr(deadline_ms=float("-inf")))).endswith("found -inf (float)")


def test_ground_truth_translation_is_checked_like_the_rotation():
    ok = decode_header(msgpack.packb(hdr(gt_R=np.eye(3).tolist(), gt_t_m=[0.0, 0.1, 2])))
    assert ok.gt_t_m == [0.0, 0.1, 2.0] and ok.gt_R == np.eye(3).tolist()
    for bad in ([0.0, 2.0], [], [0.0, 0.1, float("nan")]):
        text = _detail_of(msgpack.packb(hdr(gt_t_m=bad)))
        assert text.startswith("gt_t_m: expected 3 finite numbers (x, y, z), found "), text
    text = _detail_of(msgpack.packb(hdr(gt_R=[[1.0, 0.0], [0.0, 1.0]])))
    assert text.startswith("gt_R: expected a 3×3 matrix of finite numbers, found 2 rows"), text


def _with_key_twice(header: dict, key: str, value, inner: str | None = None) -> bytes:
    """The msgpack header with ``key`` written a second time (in the ``inner`` map, e.g. the stamp):
    msgpack.packb never writes that, a hand-rolled encoder may."""

    def fixmap(d: dict, extra: tuple | None) -> bytes:
        items = [msgpack.packb(k) + (v if isinstance(v, bytes) else msgpack.packb(v)) for k, v in d.items()]
        if extra is not None:
            items.append(msgpack.packb(extra[0]) + msgpack.packb(extra[1]))
        assert len(items) < 16
        return bytes([0x80 | len(items)]) + b"".join(items)

    if inner is None:
        return fixmap(header, (key, value))
    return fixmap({**header, inner: fixmap(header[inner], (key, value))}, None)


def test_a_key_given_twice_is_rejected_naming_it():
    assert msgpack.unpackb(_with_key_twice(hdr(), "width", 64))["width"] == 64  # msgpack: the last wins
    with pytest.raises(P.ProtocolError) as info:
        decode_header(_with_key_twice(hdr(), "width", 64))
    err = info.value
    assert err.reason is P.RejectReason.header_invalid and err.frame_id == 9 and err.stamp is not None
    assert err.text == "width: expected each key once in a map, found it 2 times"
    with pytest.raises(P.ProtocolError) as info:
        decode_header(_with_key_twice(hdr(), "width", 128))  # the same value twice: still ambiguous
    assert info.value.reason is P.RejectReason.header_invalid
    with pytest.raises(P.ProtocolError) as info:
        decode_header(_with_key_twice(hdr(), "frame_id", 10))
    assert info.value.frame_id is None and info.value.text.startswith("frame_id: expected each key once")
    with pytest.raises(P.ProtocolError) as info:
        decode_header(_with_key_twice(hdr(), "sec", 5, inner="stamp"))
    err = info.value
    assert err.reason is P.RejectReason.header_invalid and err.frame_id == 9 and err.stamp is None
    assert err.text == "stamp.sec: expected each key once in a map, found it 2 times"
    assert reason_of(_with_key_twice(hdr(protocol=1), "width", 64))[0] == "protocol_version"  # that first
    assert decode_header(msgpack.packb(hdr())).width == 128  # one of each: served


def _without(field: str) -> dict:
    return {k: v for k, v in hdr().items() if k != field}


@pytest.mark.parametrize(
    "header, reason",
    [
        (hdr(width="128"), "header_invalid"),  # the doc's types: an int is an int, not a string
        (hdr(width=128.0), "header_invalid"),  # nor a float
        (hdr(height=True), "header_invalid"),  # nor a bool
        (hdr(frame_id=9.0), "header_invalid"),
        (hdr(protocol=float(P.PROTOCOL_VERSION)), "protocol_version"),  # 2.0 == 2 in Python
        (hdr(protocol=str(P.PROTOCOL_VERSION)), "protocol_version"),
        (hdr(protocol=True), "protocol_version"),
        (_without("width"), "header_invalid"),  # was absurd_size
        (_without("encoding"), "header_invalid"),  # was unknown_encoding
        (hdr(encoding=b"bgr8"), "header_invalid"),  # msgpack bin is not a string
        (hdr(encoding=3), "header_invalid"),
        (hdr(stamp={"sec": 1.0, "nanosec": 0, "base": "unix"}), "header_invalid"),
        (hdr(deadline_ms=0), "header_invalid"),
        (hdr(deadline_ms=60_000.5), "header_invalid"),
        (hdr(deadline_ms=True), "header_invalid"),
        (hdr(frame_id=2**63), "header_invalid"),
    ],
)
def test_header_types_are_strict_and_missing_fields_are_header_invalid(header, reason):
    assert reason_of(msgpack.packb(header))[0] == reason


def test_header_types_accepted_as_the_doc_says():
    h = decode_header(msgpack.packb(hdr(K=[[152, 0, 64], [0, 152, 48], [0, 0, 1]], deadline_ms=60_000)))
    assert h.K[0][0] == 152.0 and h.deadline_ms == 60_000.0  # a msgpack integer is a valid float
    assert decode_header(msgpack.packb(hdr(frame_id=2**63 - 1))).frame_id == 2**63 - 1


def test_a_rejection_echoes_the_stamp_and_frame_id_when_readable():
    with pytest.raises(P.ProtocolError) as info:
        decode_header(msgpack.packb(hdr(protocol=1)))
    err = info.value
    assert err.reason is P.RejectReason.protocol_version and err.frame_id == 9
    assert err.stamp is not None and err.stamp.to_ns() == 1_700_000_000 * 10**9 + 5
    assert "expected the int" in err.text and "found 1 (int)" in err.text
    with pytest.raises(P.ProtocolError) as info:
        decode_header(msgpack.packb(hdr(width=128.0)))
    assert info.value.stamp is not None and "width" in info.value.text and "float" in info.value.text
    with pytest.raises(P.ProtocolError) as info:
        decode_header(msgpack.packb(hdr(protocol=1, stamp={"sec": "x"})))
    assert info.value.stamp is None


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_only_ever_raise_protocol_error(raw):
    try:
        decode_header(raw)
    except P.ProtocolError as err:
        assert err.reason in P.RejectReason and err.text


@settings(max_examples=100, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(list(hdr()) + ["x"]),
        st.one_of(
            st.none(),
            st.integers(-5, 10**12),
            st.floats(),
            st.text(max_size=5),
            st.lists(st.floats(), max_size=4),
        ),
        max_size=9,
    )
)
def test_arbitrary_maps_only_ever_raise_protocol_error(fields):
    try:
        decode_header(msgpack.packb({**hdr(), **fields}))
    except P.ProtocolError as err:
        assert err.reason in P.RejectReason


def test_raw_payloads_decode_without_copy_and_check_their_size():
    h = decode_header(msgpack.packb(hdr()))
    img = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    parts = encode_frame(h, img)
    head, pixels = split_frame(parts)
    out = decode_pixels(decode_header(head), pixels)
    assert np.shares_memory(out, img)  # a view of the received buffer, not a copy
    np.testing.assert_array_equal(out, img)
    mono = decode_pixels(
        decode_header(msgpack.packb(hdr(encoding="mono8"))), img[..., 0].tobytes(), ("colour", "mono")
    )
    np.testing.assert_array_equal(mono, img[..., 0])
    rgb = decode_pixels(decode_header(msgpack.packb(hdr(encoding="rgb8"))), img[..., ::-1].tobytes())
    np.testing.assert_array_equal(rgb, img)
    for n in (0, img.size - 1, img.size + 1, img.size // 3):
        with pytest.raises(P.ProtocolError) as info:
            decode_pixels(h, img.tobytes()[:n] if n <= img.size else img.tobytes() + b"\0")
        assert info.value.reason is P.RejectReason.payload_size and info.value.frame_id == 9


def test_single_part_frames_split_after_the_header():
    h = decode_header(msgpack.packb(hdr(encoding="mono8")))
    img = np.arange(96 * 128, dtype=np.uint32).astype(np.uint8).reshape(96, 128)
    (blob,) = encode_frame(h, img, single_part=True)
    head, pixels = split_frame([blob])
    np.testing.assert_array_equal(decode_pixels(decode_header(head), pixels, ("mono",)), img)
    with pytest.raises(P.ProtocolError) as info:
        split_frame([b"\xdc\xff"])  # a truncated array header
    assert info.value.reason is P.RejectReason.header_not_msgpack
    with pytest.raises(P.ProtocolError) as info:
        split_frame([b"frame", b"x"])
    assert info.value.reason is P.RejectReason.multipart


def _header_of_size(n: int) -> bytes:
    """A valid-looking msgpack header of exactly ``n`` bytes (a long camera_id)."""
    length = n - len(msgpack.packb(hdr(camera_id="")))
    raw = msgpack.packb(hdr(camera_id="x" * length))
    raw = msgpack.packb(hdr(camera_id="x" * (length - (len(raw) - n))))  # less the string's length bytes
    assert len(raw) == n, len(raw)
    return raw


@pytest.mark.parametrize("over", [1, 16, 17, 1000, 200_000])
def test_a_header_over_the_limit_is_header_too_large_in_either_form(over):
    """The doc: header_too_large is "the header is over MAX_HEADER_BYTES bytes", whatever the frame's
    form; a one-part frame's header that runs past the limit is that, not header_not_msgpack."""
    raw = _header_of_size(P.MAX_HEADER_BYTES + over)
    pixels = bytes(128 * 96 * 3)
    assert reason_of(raw)[0] == "header_too_large"  # multipart: the header part's own size
    try:
        head, _ = split_frame([raw + pixels])
        decode_header(head)  # just over: split after the header, then measured
    except P.ProtocolError as err:
        assert err.reason is P.RejectReason.header_too_large, err
        assert err.text.startswith(f"header: expected at most {P.MAX_HEADER_BYTES} bytes, found "), err.text
    else:
        raise AssertionError("a header over the limit was accepted")


def test_a_header_at_the_limit_splits_and_a_short_truncated_one_is_not_msgpack():
    raw = _header_of_size(P.MAX_HEADER_BYTES)
    head, pixels = split_frame([raw + b"\x01\x02"])
    assert bytes(head) == raw and bytes(pixels) == b"\x01\x02"
    assert reason_of(bytes(head))[0] == "header_invalid"  # camera_id over 64 characters: read, not too large
    with pytest.raises(P.ProtocolError) as info:
        split_frame([msgpack.packb(hdr())[:-3]])  # ends before the map does, within the limit
    assert info.value.reason is P.RejectReason.header_not_msgpack
    assert info.value.text.startswith("header: expected a msgpack map"), info.value.text


def test_compressed_payloads_decode_and_corrupt_ones_are_rejected():
    img = np.random.default_rng(1).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    png = cv2.imencode(".png", img)[1].tobytes()
    jpg = cv2.imencode(".jpg", img)[1].tobytes()
    np.testing.assert_array_equal(decode_pixels(decode_header(msgpack.packb(hdr(encoding="png"))), png), img)
    h = decode_header(msgpack.packb(hdr(encoding="jpeg")))
    assert decode_pixels(h, jpg).shape == (96, 128, 3)
    for bad in (b"", jpg[:40], b"\xff\xd8\xff" + bytes(200), bytes(1000)):
        with pytest.raises(P.ProtocolError) as info:
            decode_pixels(h, bad)
        assert info.value.reason is P.RejectReason.decode_failed
    small = decode_header(msgpack.packb(hdr(encoding="jpeg", width=64)))
    with pytest.raises(P.ProtocolError) as info:
        decode_pixels(small, jpg)
    assert info.value.reason is P.RejectReason.size_mismatch
    with pytest.raises(P.ProtocolError) as info:  # a PNG sent as jpeg is not decoded as whatever it is
        decode_pixels(h, png)
    assert info.value.reason is P.RejectReason.decode_failed and "not a JPEG" in info.value.text


def test_a_jpeg_its_decoder_reports_damaged_is_rejected_and_its_report_kept():
    """libjpeg fills in what a bit flip cost it and returns an image; the frame is rejected (decode_failed),
    never posed, and the decoder's own line goes to on_message as before."""
    img = np.random.default_rng(2).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    jpg = bytearray(cv2.imencode(".jpg", img)[1].tobytes())
    for i in range(len(jpg) // 2, len(jpg) - 8, 97):
        jpg[i] ^= 0x10
    h = decode_header(msgpack.packb(hdr(encoding="jpeg")))
    said = []
    with pytest.raises(P.ProtocolError) as info:
        decode_pixels(h, bytes(jpg), on_message=said.append)
    assert info.value.reason is P.RejectReason.decode_failed and "corrupt" in info.value.text, info.value.text
    assert said and "Corrupt JPEG data" in said[0]
    assert corruption_report("libpng warning: iCCP: known incorrect sRGB profile") == ""
    assert corruption_report("x\nPremature end of JPEG file\n") == "Premature end of JPEG file"


def _set_jpeg_size(jpg: bytes, width: int, height: int) -> bytes:
    """The JPEG with its SOF's dimensions replaced (the entropy-coded data left as it is)."""
    out, i = bytearray(jpg), 2
    while True:
        marker, length = out[i + 1], struct.unpack(">H", out[i + 2 : i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            out[i + 5 : i + 9] = struct.pack(">HH", height, width)
            return bytes(out)
        i += 2 + length


def test_a_jpeg_declaring_a_huge_image_is_rejected_before_decoding():
    """The decompression bomb: a 1024² JPEG whose SOF says 8000×8000, under a 1024×1024 header. Decoding
    it took 300–700 ms and 190 MB; read from its SOF it is refused in microseconds."""
    img = np.random.default_rng(0).integers(0, 255, (1024, 1024, 3), dtype=np.uint8)
    bomb = _set_jpeg_size(cv2.imencode(".jpg", img)[1].tobytes(), 8000, 8000)
    h = decode_header(msgpack.packb(hdr(encoding="jpeg", width=1024, height=1024)))
    best = float("inf")
    for _ in range(5):  # the best of five: a shared machine's scheduling is not the code's cost
        t0 = time.perf_counter()
        with pytest.raises(P.ProtocolError) as info:
            decode_pixels(h, bomb)
        best = min(best, time.perf_counter() - t0)
    assert info.value.reason is P.RejectReason.size_mismatch and info.value.frame_id == 9
    assert "8000x8000" in info.value.text and "over the limit" in info.value.text
    assert best < 0.005, f"{best * 1e3:.2f} ms"
    png = bytearray(cv2.imencode(".png", img[:96, :128])[1].tobytes())
    png[16:24] = struct.pack(">II", 30000, 30000)  # IHDR width, height (its CRC no longer matches)
    with pytest.raises(P.ProtocolError) as info:
        decode_pixels(decode_header(msgpack.packb(hdr(encoding="png"))), bytes(png))
    assert info.value.reason is P.RejectReason.size_mismatch and "IHDR says 30000x30000" in info.value.text


def test_stream_geometry_reads_sof_and_ihdr():
    colour = np.random.default_rng(2).integers(0, 255, (40, 60, 3), dtype=np.uint8)
    grey = colour[..., 0].copy()
    jpeg, png = P.Encoding.jpeg, P.Encoding.png
    assert stream_geometry(jpeg, cv2.imencode(".jpg", colour)[1].tobytes()) == (60, 40, 3)
    assert stream_geometry(jpeg, cv2.imencode(".jpg", grey)[1].tobytes()) == (60, 40, 1)
    progressive = cv2.imencode(".jpg", colour, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    assert stream_geometry(jpeg, progressive) == (60, 40, 3)
    assert stream_geometry(png, cv2.imencode(".png", colour)[1].tobytes()) == (60, 40, 3)
    assert stream_geometry(png, cv2.imencode(".png", grey)[1].tobytes()) == (60, 40, 1)
    rgba = cv2.cvtColor(colour, cv2.COLOR_BGR2BGRA)
    assert stream_geometry(png, cv2.imencode(".png", rgba)[1].tobytes()) == (60, 40, 3)
    # an endless run of segments without a SOF is given up on after JPEG_MAX_SEGMENTS, quickly
    com = b"\xff\xfe\x00\x04ab"
    t0 = time.perf_counter()
    with pytest.raises(P.ProtocolError) as info:
        stream_geometry(jpeg, b"\xff\xd8" + com * 1_000_000)
    assert (
        info.value.reason is P.RejectReason.decode_failed and time.perf_counter() - t0 < 0.5
    )  # a full scan would take seconds


def test_mono_frames_are_rejected_unless_the_model_takes_mono():
    grey = np.random.default_rng(3).integers(0, 255, (96, 128), dtype=np.uint8)
    cases = [
        ("mono8", grey.tobytes()),
        ("jpeg", cv2.imencode(".jpg", grey)[1].tobytes()),
        ("png", cv2.imencode(".png", grey)[1].tobytes()),
    ]
    for enc, payload in cases:
        h = decode_header(msgpack.packb(hdr(encoding=enc)))
        with pytest.raises(P.ProtocolError) as info:
            decode_pixels(h, payload)  # the default: colour only, as an artifact without input_modes
        assert info.value.reason is P.RejectReason.mode_not_supported and "mono" in info.value.text, enc
        image = decode_pixels(h, payload, ("colour", "mono"))
        assert image.shape == (96, 128), enc
    colour = np.random.default_rng(4).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    with pytest.raises(P.ProtocolError) as info:
        decode_pixels(decode_header(msgpack.packb(hdr())), colour.tobytes(), ("mono",))
    assert info.value.reason is P.RejectReason.mode_not_supported


def test_decoder_messages_are_captured_not_printed(capfd):
    img = np.random.default_rng(5).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    jpg = bytearray(cv2.imencode(".jpg", img)[1].tobytes())
    jpg[-300:-2] = bytes(298)  # zeroed entropy data: libjpeg warns "Corrupt JPEG data…" on stderr
    png = cv2.imencode(".png", img)[1].tobytes()
    got: list[str] = []
    with pytest.raises(P.ProtocolError) as info:  # the damage it reports rejects the frame (never posed)
        decode_pixels(decode_header(msgpack.packb(hdr(encoding="jpeg"))), bytes(jpg), on_message=got.append)
    assert info.value.reason is P.RejectReason.decode_failed
    with pytest.raises(P.ProtocolError) as info:
        decode_pixels(
            decode_header(msgpack.packb(hdr(encoding="png"))), png[: len(png) // 2], on_message=got.append
        )
    assert info.value.reason is P.RejectReason.decode_failed
    out, err = capfd.readouterr()
    assert err == "" and out == ""
    assert any("JPEG" in m for m in got) and any("png" in m.lower() for m in got), got


def test_covariance_goes_to_ros_order_and_metres():
    cov = np.diag([1.0, 2.0, 3.0, 1e6, 4e6, 9e6])  # rot rad², trans mm²
    wire = np.asarray(covariance_to_wire(cov)).reshape(6, 6)
    np.testing.assert_allclose(np.diag(wire), [1.0, 4.0, 9.0, 1.0, 2.0, 3.0])
    cov[0, 3] = cov[3, 0] = 1e3  # rot_x–t_x, rad·mm
    assert np.asarray(covariance_to_wire(cov)).reshape(6, 6)[3, 0] == pytest.approx(1.0)
    assert covariance_to_wire(np.full((6, 6), np.nan)) is None


def _pose_case(seed: int = 0):
    """A fused pose (R, t mm, covariance over (rad, mm)) and a filtered one (R, t m, covariance (rad, m))."""
    from flightpose.core.geometry import random_rotation

    rng = np.random.default_rng(seed)
    A, B = rng.normal(size=(6, 6)), rng.normal(size=(6, 6))
    cov_mm = A @ A.T * np.outer([1e-2, 1e-2, 1e-2, 3.0, 3.0, 30.0], [1e-2, 1e-2, 1e-2, 3.0, 3.0, 30.0])
    cov_m = B @ B.T * 1e-6
    fused = (random_rotation(rng), np.array([12.3, -45.6, 789.01]) + rng.normal(size=3), cov_mm)
    filtered = (random_rotation(rng), np.array([0.0123, -0.0456, 0.78901]) + 1e-3 * rng.normal(size=3), cov_m)
    return fused, filtered


@pytest.mark.parametrize("seed", range(5))
def test_pose_message_puts_the_bytes_the_service_put_on_the_wire(seed):
    """pose_message replaces the service's own conversions: the packed message is byte-identical to one
    built as service.py built it (estimate quaternion and t·1e-3; the filter's t and mm-scaled covariance)."""
    from flightpose.core.geometry import matrix_to_quaternion

    (R, t_mm, cov_mm), (Rf, t_m, cov_m) = _pose_case(seed)
    to_mm = np.array([1.0, 1.0, 1.0, 1e3, 1e3, 1e3])
    common = dict(seq=3, frame_id=4, stamp=P.Stamp.from_ns(10**9 + 5), status="ok", mode="tracking")
    by_hand = P.PoseMessage(
        **common,
        quaternion=[float(v) for v in matrix_to_quaternion(R)],
        translation_m=[float(v) * 1e-3 for v in t_mm],
        covariance=covariance_to_wire(cov_mm),
        filtered_quaternion=[float(v) for v in matrix_to_quaternion(Rf)],
        filtered_translation_m=[float(v) for v in t_m],
        filtered_covariance=covariance_to_wire(cov_m * np.outer(to_mm, to_mm)),
    )
    by_protocol = P.PoseMessage(
        **common,
        **pose_message(R, t_mm, cov_mm),
        **pose_message(Rf, t_m, cov_m, unit="m", filtered=True),
    )
    assert P.pack(by_protocol) == P.pack(by_hand)
    # the same pose in metres puts the same quaternion and (to rounding) the same numbers on the wire
    in_m = pose_message(R, t_mm * 1e-3, cov_mm * np.outer(1 / to_mm, 1 / to_mm), unit="m")
    assert in_m["quaternion"] == by_hand.quaternion
    np.testing.assert_allclose(in_m["translation_m"], by_hand.translation_m, rtol=1e-14)
    np.testing.assert_allclose(in_m["covariance"], by_hand.covariance, rtol=1e-12)


def test_pose_message_without_pose_or_finite_covariance_is_null():
    assert pose_message(None, None) == {"quaternion": None, "translation_m": None, "covariance": None}
    assert set(pose_message(None, None, filtered=True)) == {
        "filtered_quaternion",
        "filtered_translation_m",
        "filtered_covariance",
    }
    (R, t_mm, _), _ = _pose_case()
    fields = pose_message(R, t_mm, np.full((6, 6), np.nan))
    assert fields["covariance"] is None and len(fields["quaternion"]) == 4 and fields["quaternion"][0] >= 0
    assert pose_message(R, t_mm)["covariance"] is None
    with pytest.raises(ValueError, match="unit"):
        pose_message(R, t_mm, unit="km")


@pytest.mark.parametrize("unit", ["mm", "m"])
def test_pose_from_message_reads_back_what_pose_message_wrote(unit):
    (R, t_mm, cov_mm), (Rf, t_m, cov_m) = _pose_case(1)
    to_mm = np.array([1.0, 1.0, 1.0, 1e3, 1e3, 1e3])
    msg = P.unpack(
        P.pack(
            P.PoseMessage(
                seq=0,
                status="ok",
                **pose_message(R, t_mm, cov_mm),
                **pose_message(Rf, t_m, cov_m, unit="m", filtered=True),
            )
        )
    )
    mm_to_unit = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0]) if unit == "mm" else 1 / to_mm  # (rot, trans)
    pose, filtered = pose_from_message(msg, unit=unit), pose_from_message(msg, unit=unit, filtered=True)
    np.testing.assert_allclose(pose.R, R, atol=1e-12)
    np.testing.assert_allclose(pose.t, t_mm * mm_to_unit[3:], rtol=1e-14)
    np.testing.assert_allclose(pose.covariance, cov_mm * np.outer(mm_to_unit, mm_to_unit), rtol=1e-12)
    cov_f_mm = cov_m * np.outer(to_mm, to_mm)
    np.testing.assert_allclose(filtered.R, Rf, atol=1e-12)
    np.testing.assert_allclose(filtered.t, t_m * 1e3 * mm_to_unit[3:], rtol=1e-14)
    np.testing.assert_allclose(filtered.covariance, cov_f_mm * np.outer(mm_to_unit, mm_to_unit), rtol=1e-12)
    # the measured pose is an ok message's only; the filter's is there whatever the status
    assert pose_from_message({**msg, "status": "no_target"}) is None
    assert pose_from_message({**msg, "status": "no_target"}, filtered=True) is not None
    assert pose_from_message({**msg, "covariance": None}).covariance is None
    assert pose_from_message({}) is None and pose_from_message({}, filtered=True) is None


def test_output_messages_pack_to_plain_msgpack():
    pose = P.PoseMessage(
        seq=0,
        frame_id=1,
        stamp=P.Stamp.from_ns(10**9 + 7),
        status="rejected",
        reason=P.RejectReason.payload_size,
        detail="short",
    )
    back = msgpack.unpackb(P.pack(pose))
    assert back["reason"] == "payload_size" and back["stamp"] == {"sec": 1, "nanosec": 7, "base": "unix"}
    assert set(back) == set(P.PoseMessage.model_fields) and set(back["timings_ms"]) == set(T.STAGE_NAMES)
    assert {"seq"} <= set(P.PoseMessage.model_fields) & set(H.EventMessage.model_fields)
    assert "seq" in H.HealthMessage.model_fields and back["seq"] == 0


def test_every_declaration_is_unique_and_complete():
    assert len({e.id for e in T.EVENTS}) == len(T.EVENTS) and len({e.name for e in T.EVENTS}) == len(T.EVENTS)
    assert set(H.Severity.__args__) == {s.value for s in T.Severity}  # the wire's and the table's
    assert len({c.name for c in T.COUNTERS}) == len(T.COUNTERS)
    assert list(P.StageTimes.model_fields) == list(T.STAGE_NAMES)  # the pose message's timings_ms, in order
    assert all(c.unit and c.meaning for c in T.COUNTERS) and all(P.REJECT_REASONS.values())
    counters = T.Counters()
    counters.inc("frames_received", 3)
    assert counters["frames_received"] == 3
    with pytest.raises(KeyError, match="not declared"):
        counters.inc("frames_recieved")


def _text(name: str, **fields) -> str:
    return T.event_def(name).text(fields)


def test_event_texts_are_filled_from_the_declarations_as_the_service_wrote_them():
    """The texts on the wire are those the service composed by hand before the table had formats."""
    exc, frame_id, total, deadline, session = ValueError("bad\ninput"), 7, 123.456, 100.0, 98.76
    assert _text("ESTIMATOR_ERROR", frame_id=frame_id, error=type(exc).__name__, detail=str(exc)) == (
        f"frame {frame_id}: {type(exc).__name__}: {exc}"
    )
    assert _text("DEADLINE_MISS", frame_id=7, total_ms=total, deadline_ms=deadline, session_ms=0) == (
        f"frame 7: {total:.1f} ms, deadline {deadline:g} ms (session {0:.1f} ms)"
    )
    assert _text("FRAME_STALE", frame_id=None, age_ms=session, deadline_ms=12.5) == (
        f"frame None: {session:.1f} ms old at dequeue, deadline {12.5:g} ms: dropped"
    )
    over = [("session", 130.04, 120.0), ("fusion", 51.26, 50.0)]
    stages = [{"stage": n, "took_ms": v, "budget_ms": b} for n, v, b in over]
    assert _text("STAGE_OVERRUN", frame_id=3, stages=stages) == "frame 3: " + ", ".join(
        f"{n} {v:.1f}/{b:.1f} ms" for n, v, b in over
    )
    chatter = "Corrupt JPEG data: 598 extraneous bytes\n" * 30
    assert _text("DECODER_MESSAGE", frame_id=1, lines=chatter.splitlines()) == (
        "frame 1: " + " | ".join(chatter.splitlines())[:400]
    )
    assert _text("FRAMES_SUPERSEDED", replaced=3, total=10) == (
        "3 frames replaced by newer ones before the estimator took them (10 in all)"
    )
    assert _text("FRAME_REJECTED", frame_id=2, reason="payload_size", detail="short") == (
        "frame 2: payload_size: short"
    )
    sha, modes = "ab" * 32, ("colour", "mono")
    started = dict(model="cube", sha256=sha, frames="tcp://*:1", out="tcp://*:2", budget_ms=200.0, threads=2)
    head = f"model cube sha256 {sha[:16]}… frames tcp://*:1 out tcp://*:2 budget 200 ms threads 2 modes "
    assert _text("SERVICE_STARTED", **started, modes=modes) == head + "colour,mono curve off"
    assert _text("SERVICE_STARTED", **started, modes=modes[:1], curve_clients=3) == (
        head + "colour curve on (3 client keys)"
    )
    ended = "a frame connection ended (peer closed or restarted, or a part over MAXMSGSIZE)"
    assert _text("FRAME_LINK_DROPPED") == ended
    assert _text("FRAME_LINK_DROPPED", endpoint="tcp://cam:5") == ended + "; reconnected to tcp://cam:5"
    assert _text("PEER_REFUSED", socket="frame", status=400) == (
        "frame socket: the ZAP handler refused the client's key (status 400)"
    )
    assert _text("PEER_REFUSED", socket="output", cause="the peer broke off") == (
        "output socket: handshake failed (the peer broke off)"
    )
    assert _text("SERVICE_STOPPING") == "draining: answering the frame in the slot, then the final health"


@pytest.mark.parametrize(
    ("name", "fields", "words"),
    [
        ("FRAME_STALLED", {"frame_id": 1}, "not declared"),
        ("FRAME_STALE", {"frame_id": 1, "age_ms": 3.0}, "missing ['deadline_ms']"),
        (
            "FRAME_STALE",
            {"frame_id": 1, "age_ms": 3.0, "deadline_ms": 2.0, "late": True},
            "extra ['late']",
        ),
        ("SERVICE_STOPPING", {"text": "by hand"}, "extra ['text']"),
        ("PEER_REFUSED", {"socket": "frame", "status": 1, "cause": "x"}, "extra ['cause']"),
        (
            "DEADLINE_MISS",
            {"frame_id": 1, "total_ms": "slow", "deadline_ms": 1.0, "session_ms": 0.0},
            "do not fit",
        ),
        ("STAGE_OVERRUN", {"frame_id": 1, "stages": [{"stage": "session", "took_ms": 2.0}]}, "do not fit"),
        ("MODEL_LOAD_FAILED", {"path": "m.onnx", "detail": "gone"}, "missing ['error']"),
    ],
)
def test_an_undeclared_event_or_a_missing_extra_or_wrong_field_is_an_error(name, fields, words):
    with pytest.raises(T.EventError) as info:
        T.event_def(name).text(fields)
    assert words in str(info.value) and name in str(info.value)


def test_every_declared_format_is_well_formed():
    for e in T.EVENTS:
        assert e.meaning and e.formats and len(set(e.formats)) == len(e.formats)
        choices = [T._format_fields(f) for f in e.formats]
        assert len(set(choices)) == len(choices), f"{e.name}: two formats with the same fields"
        assert e.published or e.throttle == 0, f"{e.name}: a stderr-only event is never throttled"
    with pytest.raises(ValueError, match="log keys"):
        T.EventDef(99, "X", T.Severity.ACTIVITY_LO, "by {level}", "a field that would overwrite a log key")
    with pytest.raises(ValueError, match="not names"):
        T.EventDef(99, "X", T.Severity.ACTIVITY_LO, "positional {}", "a field without a name")


def test_severity_carries_its_log_level():
    import logging

    assert T.Severity.FATAL.log_level == logging.CRITICAL and T.Severity.FATAL.log_name == "critical"
    assert T.Severity.WARNING_HI.log_name == "error" and T.Severity.WARNING_LO.log_name == "warning"
    assert {T.Severity.ACTIVITY_HI.log_name, T.Severity.ACTIVITY_LO.log_name} == {"info"}
    assert T.Severity("WARNING_LO") is T.Severity.WARNING_LO


def test_the_doc_limits_are_the_service_defaults(monkeypatch):
    import functools

    from flightpose.service import config

    cfg = config.ServiceConfig()
    doc = protocol_doc.render()
    assert f"`RCVHWM` {cfg.rcvhwm} messages" in doc and f"`SNDHWM` ({cfg.sndhwm})" in doc
    assert f"`MAXMSGSIZE` = {cfg.max_transport_bytes} bytes" in doc and f"`--frames {cfg.frames}`" in doc
    changed = functools.partial(config.ServiceConfig, rcvhwm=7, sndhwm=99, out="tcp://*:6000")
    monkeypatch.setattr(config, "ServiceConfig", changed)
    doc = protocol_doc.render()
    assert "`RCVHWM` 7 messages" in doc and "`SNDHWM` (99)" in doc and "`--out tcp://*:6000`" in doc
    assert "RCVHWM` 4" not in doc


def test_event_throttle_suppresses_and_reports_the_count():
    now = [0.0]
    th = T.EventThrottle(clock=lambda: now[0])
    assert th.admit("DEADLINE_MISS") == (True, 0)
    assert th.admit("DEADLINE_MISS") == (False, 0) and th.admit("DEADLINE_MISS") == (False, 0)
    now[0] = 1.5
    assert th.admit("DEADLINE_MISS") == (True, 2)
    assert all(th.admit("SERVICE_STARTED")[0] for _ in range(10))  # not throttled


def test_protocol_doc_is_current_and_lists_every_declaration():
    doc = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    assert doc == protocol_doc.render(), (
        "run: python -m flightpose.service.protocol_doc --write docs/protocol.md"
    )
    assert protocol_doc.main(["--check", str(ROOT / "docs" / "protocol.md")]) == 0
    for name in [e.name for e in T.EVENTS] + [c.name for c in T.COUNTERS] + list(P.REJECT_REASONS):
        assert f"`{name}`" in doc
    for model in (P.FrameHeader, P.PoseMessage, H.EventMessage, H.HealthMessage):
        for field in model.model_fields:
            assert f"| `{field}` |" in doc
    assert f"# flightpose wire protocol, version {P.PROTOCOL_VERSION}" in doc
    assert "| `frame_id` | int | – | yes | ≥ 0, < 2^63 |" in doc  # the limits the service checks
    assert "| `deadline_ms` | float \\| null | ms | optional | > 0, ≤ 60000, finite |" in doc
    assert "CURVE" in doc and "flightpose keys" in doc and "`seq`" in doc


def test_doc_check_fails_on_a_stale_file(tmp_path):
    stale = tmp_path / "protocol.md"
    stale.write_text(protocol_doc.render().replace("metres", "feet"))
    assert protocol_doc.main(["--check", str(stale)]) == 1
    assert protocol_doc.main(["--write", str(stale)]) == 0 and protocol_doc.main(["--check", str(stale)]) == 0
    assert protocol_doc.main(["--check", str(tmp_path / "absent.md")]) == 1


def test_pose_statuses_are_the_estimators_one_list_and_each_is_counted():
    """One list of outcomes (flightpose.estimate.fusion.Status): the wire's status adds the service's own
    ``rejected`` to it, and the health message counts every outcome (``poses_<status>``)."""
    import typing

    from flightpose.core.status import Status
    from flightpose.wire.telemetry import COUNTERS

    assert typing.get_args(P.PoseStatus) == (*typing.get_args(Status), "rejected")
    counted = {c.name for c in COUNTERS}
    assert {f"poses_{s}" for s in typing.get_args(Status)} <= counted


def test_a_colour_jpeg_decodes_straight_to_grey_when_asked_and_raw_frames_are_untouched():
    """decode_pixels(grey=True): the tracking loop's decode of a colour JPEG — one channel, the colour
    decode's luminance to within JPEG rounding; raw frames stay the zero-copy colour view."""

    rng = np.random.default_rng(0)
    bgr = cv2.GaussianBlur(rng.integers(0, 255, (64, 80, 3), dtype=np.uint8), (5, 5), 2.0)
    jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    header = P.FrameHeader.model_validate(hdr(width=80, height=64, encoding="jpeg"))
    colour = decode_pixels(header, jpeg)
    grey = decode_pixels(header, jpeg, grey=True)
    assert colour.shape == (64, 80, 3) and grey.shape == (64, 80) and grey.dtype == np.uint8
    assert np.abs(grey.astype(int) - cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY).astype(int)).max() <= 2
    raw = P.FrameHeader.model_validate(hdr(width=80, height=64, encoding="bgr8"))
    assert decode_pixels(raw, bgr.tobytes(), grey=True).shape == (64, 80, 3)
