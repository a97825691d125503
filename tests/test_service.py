"""`flightpose serve` over real ZeroMQ sockets on loopback with real ONNX sessions.

Two models: a *target* model, an ONNX graph of the artifact contract whose outputs are the exact
corner projections of a known pose (so the pose on the wire can be checked to the millimetre), and
the exporter's small random network (`export.onnx_export.build_test_model`) for the latency figures.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import msgpack
import numpy as np
import pytest
import zmq

from flightpose.core.camera import project
from flightpose.core.geometry import matrix_to_quaternion, rodrigues_to_matrix
from flightpose.core.intrinsics import scale_intrinsics
from flightpose.estimate.artifact import ArtifactMetadata
from flightpose.estimate.model import load_model
from flightpose.estimate.pipeline import Estimator
from flightpose.service.config import ServiceConfig
from flightpose.service.service import Service
from flightpose.wire import housekeeping as H
from flightpose.wire import protocol as P

ROOT = Path(__file__).resolve().parents[1]
SIZE = 128
K_INT = np.array([[76.0, 0.0, 64.0], [0.0, 76.0, 64.0], [0.0, 0.0, 1.0]])
K_SENSOR = scale_intrinsics(K_INT, 2.0)  # 256 × 256 sensor images
KEYPOINTS = np.array([[x, y, z] for x in (-50.0, 50.0) for y in (-50.0, 50.0) for z in (-50.0, 50.0)])
R_TRUE = rodrigues_to_matrix(np.array([0.2, -0.1, 0.3]))
T_TRUE = np.array([10.0, -20.0, 400.0])  # mm
LEVELS, STRIDES, REFS = ["P3", "P4"], [8, 16], [32.0, 64.0]
TIMEOUT = 10.0


def build_target_model(path: Path, input_modes: tuple[str, ...] | None = None) -> Path:
    """An artifact whose confident cells all predict the corners of (R_TRUE, T_TRUE), plus 0.2 px noise.
    ``input_modes`` None: an artifact without the key (colour only)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    corners = project(KEYPOINTS, R_TRUE, T_TRUE, K_INT).astype(np.float32)
    nodes = [
        helper.make_node("Cast", ["image"], ["f"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["f"], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "zero"], ["z"]),
    ]  # 0 × mean(image): keeps the input in the graph
    inits = [numpy_helper.from_array(np.zeros((), np.float32), "zero")]
    outputs = []
    for k, (lv, s) in enumerate(zip(LEVELS, STRIDES, strict=True)):
        n = (SIZE // s) ** 2
        scores = np.full((1, n, 1), 0.01, np.float32)
        scores[0, : 4 + k, 0] = 0.9
        pts = np.broadcast_to(corners, (1, n, 1, 8, 2)) + rng.normal(0, 0.2, (1, n, 1, 8, 2)).astype(
            np.float32
        )
        for name, arr in ((f"scores_{lv}", scores), (f"corners_{lv}", pts.astype(np.float32))):
            inits.append(numpy_helper.from_array(arr, name + "_c"))
            nodes.append(helper.make_node("Add", [name + "_c", "z"], [name]))
            outputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, list(arr.shape)))
    graph = helper.make_graph(
        nodes,
        "target",
        [helper.make_tensor_value_info("image", TensorProto.UINT8, [1, SIZE, SIZE, 3])],
        outputs,
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = ArtifactMetadata(
        format_version=1,
        object_name="testcube",
        class_names=["testcube"],
        keypoints_mm=KEYPOINTS.tolist(),
        diameter_mm=173.2,
        internal_K=K_INT.tolist(),
        input_size=(SIZE, SIZE),
        levels=LEVELS,
        strides=STRIDES,
        reference_sizes=REFS,
        fusion={"objectness_threshold": 0.3, "alpha": 10.0, "lam": 1.0},
        normalization={},
        backbone="constant",
        train_config={},
        dataset={},
        eval_summary={},
        **({} if input_modes is None else {"input_modes": input_modes}),
    )
    for key, value in meta.to_props().items():
        if input_modes is None and key == "flightpose.input_modes":
            continue  # as an artifact written before the key existed
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def target_model(tmp_path_factory) -> Path:
    return build_target_model(tmp_path_factory.mktemp("models") / "target.onnx")


@pytest.fixture(scope="module")
def mono_model(tmp_path_factory) -> Path:
    return build_target_model(tmp_path_factory.mktemp("models") / "mono.onnx", ("colour", "mono"))


def header(frame_id: int, encoding: str = "bgr8", width: int = 256, height: int = 256, **extra) -> dict:
    t = 1_700_000_000_123_456_789 + frame_id
    h = {
        "protocol": P.PROTOCOL_VERSION,
        "frame_id": frame_id,
        "stamp": {"sec": t // 10**9, "nanosec": t % 10**9, "base": "unix"},
        "width": width,
        "height": height,
        "encoding": encoding,
        "K": K_SENSOR.tolist(),
    }
    h.update(extra)
    return h


IMAGE = np.random.default_rng(1).integers(0, 255, (256, 256, 3), dtype=np.uint8)


class Client:
    """A camera (XPUB, so it knows when the service has subscribed) and a pose/event/health subscriber."""

    def __init__(self, frames: str, out: str, tx: zmq.Socket | None = None, curve: tuple | None = None):
        """``tx``: a camera socket already bound (the service connects to it); ``curve``: (the service's
        public key file, this client's secret key file)."""
        from flightpose.wire.auth import curve_client

        self.ctx = zmq.Context()
        self.pending: list[tuple[bytes, dict]] = []
        if tx is None:
            self.tx = self.ctx.socket(zmq.XPUB)
            self.tx.setsockopt(zmq.LINGER, 0)
            self.tx.setsockopt(zmq.XPUB_VERBOSE, 1)  # every (re)subscription, see wait_subscribed
            if curve:
                curve_client(self.tx, *curve)
            self.tx.connect(frames)
        else:
            self.tx = tx
        self.wait_subscribed()
        self.rx = self.ctx.socket(zmq.SUB)
        self.rx.setsockopt(zmq.LINGER, 0)
        self.rx.setsockopt(zmq.SUBSCRIBE, b"")
        if curve:
            curve_client(self.rx, *curve)
        self.rx.connect(out)
        self.next(b"health")  # proves the subscription is live before any frame is sent

    def wait_subscribed(self, timeout: float = TIMEOUT) -> None:
        """Until the service's frame socket has (re)subscribed (XPUB hands its subscription over)."""
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            assert self.tx.poll(int(left * 1000) + 1), "the service never subscribed to the frame socket"
            if self.tx.recv()[:1] == b"\x01":
                return
        raise AssertionError("the service never subscribed to the frame socket")

    def send(self, hdr: dict | bytes, pixels: bytes | np.ndarray = IMAGE) -> None:
        head = hdr if isinstance(hdr, bytes) else msgpack.packb(hdr)
        self.tx.send_multipart(
            [b"frame", head, pixels.tobytes() if isinstance(pixels, np.ndarray) else pixels]
        )

    def next(self, topic: bytes, timeout: float = TIMEOUT, where=lambda m: True) -> dict:
        """The first message on ``topic`` matching ``where``, earlier unclaimed ones first."""
        for i, (t, msg) in enumerate(self.pending):
            if t == topic and where(msg):
                del self.pending[i]
                return msg
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            if not self.rx.poll(int(left * 1000) + 1):
                break
            t, body = self.rx.recv_multipart()
            msg = msgpack.unpackb(body)
            if t == topic and where(msg):
                return msg
            self.pending.append((t, msg))
        raise AssertionError(f"no {topic!r} message within {timeout} s")

    def drain(self, seconds: float) -> list[tuple[bytes, dict]]:
        out, end = self.pending, time.monotonic() + seconds
        self.pending = []
        while (left := end - time.monotonic()) > 0:
            if self.rx.poll(int(left * 1000) + 1):
                t, body = self.rx.recv_multipart()
                out.append((t, msgpack.unpackb(body)))
        return out

    def close(self):
        self.ctx.destroy(linger=0)


class Running:
    """A Service on ephemeral loopback ports, run in a thread, with a connected client."""

    def __init__(self, model_path: Path, estimator_wrap=None, camera=None, curve=None, **config):
        self.model = load_model(model_path, threads=2)
        est = Estimator(self.model)
        cfg = {"frames": "tcp://127.0.0.1:*", "out": "tcp://127.0.0.1:*", "health_period_s": 0.2, **config}
        self.ctx = zmq.Context()
        self.service = Service(
            self.model, estimator_wrap(est) if estimator_wrap else est, ServiceConfig(**cfg), context=self.ctx
        )
        self.thread = threading.Thread(target=self.service.run, kwargs={"max_seconds": 55.0}, daemon=True)
        self.thread.start()
        self.client = Client(self.service.frames_endpoint, self.service.out_endpoint, camera, curve)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.service.request_stop()
        self.thread.join(timeout=TIMEOUT)
        assert not self.thread.is_alive(), "the service did not stop"
        self.client.close()
        self.ctx.destroy(linger=0)


def test_frames_in_poses_out_with_ids_and_stamps(target_model):
    jpeg = cv2.imencode(".jpg", IMAGE)[1].tobytes()
    png = cv2.imencode(".png", IMAGE)[1].tobytes()
    cases = [
        ("bgr8", IMAGE),
        ("rgb8", IMAGE[..., ::-1].copy()),
        ("jpeg", jpeg),
        ("png", png),
    ]
    with Running(target_model) as r:
        for fid, (enc, pixels) in enumerate(cases, start=100):
            hdr = header(fid, enc)
            r.client.send(hdr, pixels)
            msg = r.client.next(b"pose")
            assert msg["frame_id"] == fid, enc
            assert msg["stamp"] == hdr["stamp"], enc
            assert msg["status"] == "ok", (enc, msg)
            np.testing.assert_allclose(msg["translation_m"], T_TRUE * 1e-3, atol=2e-3)
            q = np.asarray(msg["quaternion"])
            assert abs(abs(float(q @ matrix_to_quaternion(R_TRUE))) - 1.0) < 1e-3
            cov = np.asarray(msg["covariance"]).reshape(6, 6)
            assert np.allclose(cov, cov.T) and np.all(np.diag(cov) > 0) and np.all(np.diag(cov)[:3] < 1e-3)
            # met on an idle machine; a loaded one may take longer than 200 ms: then marked late, as it must be
            assert msg["verdict"] == ("late" if msg["late"] else "met") and msg["deadline_ms"] == 200.0
            t = msg["timings_ms"]
            assert t["session"] > 0 and t["total"] >= t["session"] + t["fusion"] + t["warp"]
            assert msg["model_sha256"] == r.model.sha256 and msg["inliers"] >= 6
            assert msg["seq"] == fid - 100  # the service's first pose message is seq 0
        h = r.client.next(b"health", where=lambda m: m["counters"]["frames_accepted"] == len(cases))
        assert h["counters"]["poses_ok"] == len(cases) and h["counters"]["pose_messages"] == len(cases)
        assert h["latency_ms"]["count"] == len(cases) and h["model_sha256"] == r.model.sha256
        assert h["stage_max_ms"]["session"] > 0 and h["rss_bytes"] > 0
        assert h["rss_peak_bytes"] >= h["rss_bytes"]


def test_events_are_filled_from_the_table_and_a_wrong_call_raises_before_anything_is_sent(capsys):
    """Service.event on real sockets: a declared event's message is byte for byte the EventMessage of
    its filled-in text; an undeclared name, a missing or an extra field raises and sends nothing; a
    stderr-only event is logged and never published."""
    from flightpose.service.messages import log_event
    from flightpose.wire import telemetry as T

    ctx = zmq.Context()
    try:
        cfg = ServiceConfig(frames="tcp://127.0.0.1:*", out="tcp://127.0.0.1:*")
        service = Service(SimpleNamespace(sha256="ab" * 32), None, cfg, context=ctx)
        rx = ctx.socket(zmq.SUB)
        rx.setsockopt(zmq.SUBSCRIBE, P.EVENT_TOPIC)
        rx.connect(service.out_endpoint)
        end = time.monotonic() + TIMEOUT
        while not rx.poll(50):  # PUB/SUB: publish until the subscription has arrived
            assert time.monotonic() < end, "the event subscriber never joined"
            service.event("SERVICE_STOPPING")
        time.sleep(0.1)
        while rx.poll(0):
            rx.recv_multipart()
        before = (dict(service.seq), service.counters.snapshot())
        for name, fields in [
            ("FRAME_STALLED", {"frame_id": 5}),
            ("FRAME_STALE", {"frame_id": 5, "age_ms": 250.0}),
            ("FRAME_STALE", {"frame_id": 5, "age_ms": 250.0, "deadline_ms": 200.0, "text": "by hand"}),
        ]:
            with pytest.raises(T.EventError):
                service.event(name, **fields)
        assert (dict(service.seq), service.counters.snapshot()) == before and not rx.poll(100)

        service.event("FRAME_STALE", frame_id=5, age_ms=250.04, deadline_ms=200.0)
        topic, body = rx.recv_multipart()
        msg = msgpack.unpackb(body)
        expected = H.EventMessage(
            seq=before[0][P.EVENT_TOPIC],
            id=6,
            name="FRAME_STALE",
            severity="WARNING_LO",
            text="frame 5: 250.0 ms old at dequeue, deadline 200 ms: dropped",
            throttled=0,
            stamp=P.Stamp(**msg["stamp"]),
        )
        assert topic == P.EVENT_TOPIC and body == P.pack(expected)

        capsys.readouterr()
        service.event("TRACKER_ERROR", frame_id=5, error="ValueError", detail="singular")
        assert not rx.poll(200) and service.seq[P.EVENT_TOPIC] == before[0][P.EVENT_TOPIC] + 1
        rec = json.loads(capsys.readouterr().err.strip())
        assert (rec["event"], rec["level"], rec["severity"], rec["event_id"]) == (
            "TRACKER_ERROR",
            "error",
            "WARNING_HI",
            18,
        )
        assert rec["text"] == "frame 5: ValueError: singular"
        log_event("MODEL_LOAD_FAILED", path="m.onnx", detail="not found", error="FileNotFoundError")
        rec = json.loads(capsys.readouterr().err.strip())
        assert (rec["level"], rec["severity"], rec["error"]) == ("critical", "FATAL", "FileNotFoundError")
        with pytest.raises(T.EventError, match="Service.event"):
            log_event("FRAME_STALE", frame_id=5, age_ms=250.0, deadline_ms=200.0)  # a published event
    finally:
        ctx.destroy(linger=0)


def test_resident_bytes_peak_is_never_below_current():
    from flightpose.service.messages import resident_bytes

    block = np.ones(40_000_000 // 8)  # fresh pages: the kernel's high-water mark lags /proc/self/statm
    rss, peak = resident_bytes()
    assert peak >= rss > block.nbytes


def test_every_loop_count_the_service_carries_is_a_loop_stat_and_a_health_counter():
    """``LOOP_COUNTERS`` maps stream-loop counts onto health counters: each key a ``LoopStats`` field, each
    value a counter the telemetry declares (a key missing from either raised on every tracked frame)."""
    from flightpose.loop.flight_loop import LoopStats
    from flightpose.service.service import LOOP_COUNTERS
    from flightpose.wire.telemetry import COUNTERS

    assert set(LOOP_COUNTERS) <= set(LoopStats().snapshot())
    assert set(LOOP_COUNTERS.values()) <= {c.name for c in COUNTERS}


def test_mono_frames_are_rejected_by_a_colour_model_and_served_by_a_mono_one(target_model, mono_model):
    grey = IMAGE[..., 0].copy()
    raw12 = np.round(4095.0 * (grey / 255.0) ** 2).astype("<u2")  # a 12-bit sensor's linear counts
    cases = [
        ("mono8", grey, {}),
        ("jpeg", cv2.imencode(".jpg", grey)[1].tobytes(), {}),
        ("mono16", raw12, {"bit_depth": 12}),
    ]
    with Running(target_model) as r:  # an artifact without input_modes: colour only
        for fid, (enc, pixels, extra) in enumerate(cases):
            r.client.send(header(fid, enc, **extra), pixels)
            msg = r.client.next(b"pose")
            assert (msg["frame_id"], msg["status"], msg["reason"]) == (fid, "rejected", "mode_not_supported")
            assert "mono" in msg["detail"], msg["detail"]
        r.client.send(header(9))
        assert r.client.next(b"pose")["status"] == "ok"
    with Running(mono_model) as r:
        for fid, (enc, pixels, extra) in enumerate(cases):
            r.client.send(header(fid, enc, **extra), pixels)
            msg = r.client.next(b"pose")
            assert (msg["frame_id"], msg["status"]) == (fid, "ok"), msg


def _bad_inputs() -> list[tuple[str, list[bytes], str, int | None]]:
    good = msgpack.packb(header(7))
    jpeg = cv2.imencode(".jpg", IMAGE)[1].tobytes()
    nan_k = K_SENSOR.tolist()
    nan_k[0][0] = float("nan")
    return [
        ("truncated header", [b"frame", good[: len(good) // 2], IMAGE.tobytes()], "header_not_msgpack", None),
        ("not msgpack", [b"frame", b"\xc1\xc1 not msgpack", IMAGE.tobytes()], "header_not_msgpack", None),
        ("wrong topic", [b"camera", good, IMAGE.tobytes()], "multipart", None),
        (
            "wrong version",
            [b"frame", msgpack.packb(header(11, protocol=99)), IMAGE.tobytes()],
            "protocol_version",
            11,
        ),
        ("short payload", [b"frame", msgpack.packb(header(12)), IMAGE.tobytes()[:-1]], "payload_size", 12),
        (
            "corrupt jpeg",
            [b"frame", msgpack.packb(header(13, "jpeg")), jpeg[: len(jpeg) // 3]],
            "decode_failed",
            13,
        ),
        (
            "garbage jpeg",
            [b"frame", msgpack.packb(header(14, "jpeg")), b"\xff\xd8" + b"\x00" * 500],
            "decode_failed",
            14,
        ),
        (
            "absurd size",
            [b"frame", msgpack.packb(header(15, width=100_000, height=100_000)), b""],
            "absurd_size",
            15,
        ),
        (
            "NaN intrinsics",
            [b"frame", msgpack.packb(header(16, K=nan_k)), IMAGE.tobytes()],
            "bad_intrinsics",
            16,
        ),
        (
            "unknown encoding",
            [b"frame", msgpack.packb(header(17, "yuv422")), IMAGE.tobytes()],
            "unknown_encoding",
            17,
        ),
        (
            "jpeg of another size",
            [b"frame", msgpack.packb(header(18, "jpeg", width=200)), jpeg],
            "size_mismatch",
            18,
        ),
        (
            "width as a float",
            [b"frame", msgpack.packb(header(19, width=256.0)), IMAGE.tobytes()],
            "header_invalid",
            19,
        ),
        (
            "no encoding",
            [
                b"frame",
                msgpack.packb({k: v for k, v in header(20).items() if k != "encoding"}),
                IMAGE.tobytes(),
            ],
            "header_invalid",
            20,
        ),
        (
            "protocol 2.0",
            [b"frame", msgpack.packb(header(21, protocol=2.0)), IMAGE.tobytes()],
            "protocol_version",
            21,
        ),
        (
            "single-part frame with a header over 64 KiB",
            [msgpack.packb(header(22, camera_id="x" * (P.MAX_HEADER_BYTES + 100))) + IMAGE.tobytes()],
            "header_too_large",
            None,
        ),
        (
            "gt_t_m of 2 numbers",
            [b"frame", msgpack.packb(header(23, gt_t_m=[0.0, 0.4])), IMAGE.tobytes()],
            "header_invalid",
            23,
        ),
        (
            "gt_t_m with NaN",
            [b"frame", msgpack.packb(header(24, gt_t_m=[0.0, float("nan"), 0.4])), IMAGE.tobytes()],
            "header_invalid",
            24,
        ),
        (
            "NaN deadline",
            [b"frame", msgpack.packb(header(25, deadline_ms=float("nan"))), IMAGE.tobytes()],
            "header_invalid",
            25,
        ),
        (
            "width given twice",
            [b"frame", _key_twice(header(26), "width", 128), IMAGE.tobytes()],
            "header_invalid",
            26,
        ),
        (
            "unknown k_convention",
            [b"frame", msgpack.packb(header(27, k_convention="opencv")), IMAGE.tobytes()],
            "header_invalid",
            27,
        ),
    ]


def _key_twice(hdr: dict, key: str, value) -> bytes:
    """``hdr`` as msgpack with ``key`` written a second time (msgpack.packb never does; a hand-rolled
    encoder may): the last one wins in a plain unpacker."""
    one = msgpack.packb(hdr)
    assert one[0] == 0x80 | len(hdr) and len(hdr) < 15  # a fixmap
    return bytes([one[0] + 1]) + one[1:] + msgpack.packb(key) + msgpack.packb(value)


#: what the service's reject details say for the cases above that are about a header field
_DETAILS = {
    "single-part frame with a header over 64 KiB": f"header: expected at most {P.MAX_HEADER_BYTES} bytes, found ",
    "gt_t_m of 2 numbers": "gt_t_m: expected 3 finite numbers (x, y, z), found 2 numbers",
    "gt_t_m with NaN": "gt_t_m: expected 3 finite numbers (x, y, z), found non-finite values",
    "NaN deadline": "deadline_ms: expected a finite number, found nan (float)",
    "width given twice": "width: expected each key once in a map, found it 2 times",
    "unknown k_convention": "k_convention: expected 'pixel_edge' or 'pixel_centre', found 'opencv' (str)",
}


def test_every_bad_input_is_rejected_with_its_reason_and_the_next_frame_is_served(target_model):
    cases = _bad_inputs()
    with Running(target_model) as r:
        for i, (name, parts, reason, fid) in enumerate(cases):
            r.client.tx.send_multipart(parts)
            msg = r.client.next(b"pose")
            assert (msg["status"], msg["reason"], msg["frame_id"]) == ("rejected", reason, fid), (name, msg)
            assert msg["detail"], name
            if name in _DETAILS:
                assert msg["detail"].startswith(_DETAILS[name]), (name, msg["detail"])
            if fid is not None:  # a readable header's stamp is echoed, whatever the reason
                assert msg["stamp"] == header(fid)["stamp"], (name, msg["stamp"])
            t = msg["timings_ms"]  # a rejection reports the time it really took
            assert t["total"] > 0 and t["total"] >= t["queue"] + t["parse"] + t["decode"] - 1e-6, (name, t)
            good = 1000 + i
            r.client.send(header(good))
            msg = r.client.next(b"pose")
            assert (msg["frame_id"], msg["status"]) == (good, "ok"), name
        h = r.client.next(b"health", where=lambda m: m["counters"]["frames_accepted"] == 2 * len(cases))
        assert h["counters"]["frames_rejected"] == len(cases)
        expected: dict[str, int] = {}
        for _, _, reason, _ in cases:
            expected[reason] = expected.get(reason, 0) + 1
        assert h["rejections"] == expected
        ev = r.client.next(b"event", where=lambda m: m["name"] == "FRAME_REJECTED", timeout=1.0)
        assert ev["id"] == 3 and ev["severity"] == "WARNING_LO"
        ev2 = r.client.next(b"event", where=lambda m: m["name"] == "FRAME_REJECTED", timeout=1.0)
        assert ev2["id"] == ev["id"] and ev2["seq"] > ev["seq"]  # the same type, told apart by seq


class _KRecorder:
    """The real estimator, recording the K each frame gave it."""

    def __init__(self, est):
        self.est, self.seen = est, []

    def __getattr__(self, name):
        return getattr(self.est, name)

    def estimate(self, image, K, **kw):
        self.seen.append(np.array(K, dtype=np.float64))
        return self.est.estimate(image, K, **kw)


def test_a_pixel_centre_K_is_served_as_the_equivalent_pixel_edge_K(target_model):
    """An OpenCV-calibrated K (pixel centres at integers: cx, cy 0.5 less) sent with k_convention
    pixel_centre reaches the estimator as the pixel-edge K and gets the same answer; a known camera's K
    with pixel_centre is rejected (k_convention describes an explicit K only)."""
    recorders: list[_KRecorder] = []

    def wrap(est):
        recorders.append(_KRecorder(est))
        return recorders[0]

    k_centre = K_SENSOR - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    with Running(target_model, estimator_wrap=wrap) as r:
        r.client.send(header(40))  # K_SENSOR, pixel-edge by default
        edge = r.client.next(b"pose")
        r.client.send(header(41, K=k_centre.tolist(), k_convention="pixel_centre"))
        centre = r.client.next(b"pose")
        r.client.send(header(42, K=None, camera_id="swisscube", k_convention="pixel_centre"))
        known = r.client.next(b"pose")
    assert (edge["frame_id"], edge["status"]) == (40, "ok") and (centre["frame_id"], centre["status"]) == (
        41,
        "ok",
    )
    seen = recorders[0].seen
    assert len(seen) == 2  # the third never reached the estimator
    np.testing.assert_array_equal(seen[0], K_SENSOR)
    np.testing.assert_array_equal(seen[1], K_SENSOR)  # converted on receipt: cx, cy + 0.5
    for field in ("quaternion", "translation_m", "covariance", "reprojection_rms_px", "inliers"):
        assert centre[field] == edge[field], field
    assert (known["status"], known["reason"], known["frame_id"]) == ("rejected", "header_invalid", 42)
    assert known["detail"].startswith("k_convention: expected pixel_edge or absent when K is not sent")


def test_every_topic_has_consecutive_sequence_numbers(target_model):
    with Running(target_model) as r:
        for fid in range(6):
            r.client.send(header(fid) if fid % 2 else header(fid, width=255))  # every other one rejected
            r.client.next(b"pose", where=lambda m, fid=fid: m["frame_id"] == fid)
        got = r.client.drain(0.6)
    by_topic: dict[bytes, list[int]] = {}
    for topic, msg in got:
        by_topic.setdefault(topic, []).append(msg["seq"])
    poses = [m for t, m in got if t == b"pose"]
    assert not poses  # each was claimed by next(); the pose seqs are checked below
    for topic, seqs in by_topic.items():
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), (topic, seqs)
    assert by_topic.get(b"health") and by_topic.get(b"event")


def test_pose_seq_counts_every_pose_message(target_model):
    with Running(target_model) as r:
        seqs = []
        for fid in range(5):
            r.client.send(header(fid) if fid != 2 else header(fid, encoding="png"))
            seqs.append(r.client.next(b"pose")["seq"])
        assert seqs == [0, 1, 2, 3, 4]
        h = r.client.next(b"health", where=lambda m: m["counters"]["pose_messages"] == 5)
        assert h["counters"]["pose_messages"] == seqs[-1] + 1


def test_decoder_chatter_becomes_a_counted_event_and_stderr_stays_json(target_model, capfd):
    jpg = bytearray(cv2.imencode(".jpg", IMAGE)[1].tobytes())
    jpg[-600:-2] = bytes(598)  # zeroed entropy-coded data: it decodes, and libjpeg complains on stderr
    with Running(target_model) as r:
        r.client.send(header(1, "jpeg"), bytes(jpg))
        assert r.client.next(b"pose")["frame_id"] == 1
        ev = r.client.next(b"event", where=lambda m: m["name"] == "DECODER_MESSAGE")
        assert "frame 1" in ev["text"] and "JPEG" in ev["text"]
        h = r.client.next(b"health", where=lambda m: m["counters"]["decoder_messages"] >= 1)
        assert h["counters"]["decoder_messages"] == 1
    err = capfd.readouterr().err
    assert err and all(json.loads(line)["event"] for line in err.splitlines())  # JSON lines only


def _bomb_jpeg() -> bytes:
    """A 1024² JPEG whose SOF declares 8000 × 8000: full decoding costs 0.3–0.7 s and ~190 MB."""
    import struct

    img = np.random.default_rng(0).integers(0, 255, (1024, 1024, 3), dtype=np.uint8)
    out, i = bytearray(cv2.imencode(".jpg", img)[1].tobytes()), 2
    while not (0xC0 <= out[i + 1] <= 0xCF and out[i + 1] not in (0xC4, 0xC8, 0xCC)):
        i += 2 + struct.unpack(">H", out[i + 2 : i + 4])[0]
    out[i + 5 : i + 9] = struct.pack(">HH", 8000, 8000)
    return bytes(out)


def test_a_decompression_bomb_is_refused_in_microseconds_and_the_next_frame_is_served(target_model):
    bomb = _bomb_jpeg()
    with Running(target_model) as r:
        decode = []
        for k in range(3):
            r.client.send(header(10 + k, "jpeg", width=1024, height=1024), bomb)
            msg = r.client.next(b"pose")
            assert (msg["status"], msg["reason"]) == ("rejected", "size_mismatch"), msg
            assert "8000x8000" in msg["detail"]
            decode.append(msg["timings_ms"]["decode"])
            r.client.send(header(20 + k))  # the next valid frame: served, not dropped as stale
            assert r.client.next(b"pose")["frame_id"] == 20 + k
        assert min(decode) < 5.0, decode
        h = r.client.next(b"health", where=lambda m: m["counters"]["frames_accepted"] == 6)
        assert h["counters"]["frames_stale"] == 0 and h["rejections"] == {"size_mismatch": 3}


def test_burst_faster_than_the_service_drops_stale_frames_and_counts_them(target_model):
    n = 60
    with Running(target_model) as r:
        big = np.random.default_rng(2).integers(0, 255, (256, 256, 3), dtype=np.uint8)
        for fid in range(n):  # as fast as the socket takes them
            r.client.send(header(fid), big)
        got = r.client.drain(1.5)
        poses = [m for t, m in got if t == b"pose"]
        events = [m for t, m in got if t == b"event"]
        h = r.client.next(b"health")
        c = h["counters"]
        ids = [m["frame_id"] for m in poses]
        assert len(ids) == len(set(ids)) == c["frames_accepted"] == c["pose_messages"]
        assert c["frames_received"] == c["frames_superseded"] + c["frames_stale"] + c["frames_accepted"]
        assert c["frames_received"] <= n and c["frames_superseded"] + c["frames_stale"] > 0
        assert len(ids) < n and ids == sorted(ids)  # never a backlog served in order
        assert n - 1 in ids  # newest frame wins
        assert [e["id"] for e in events if e["name"] == "FRAMES_SUPERSEDED"][:1] == [7]


class _Slow:
    """The real estimator, 30 ms slower: to make deadlines fail on purpose."""

    def __init__(self, est):
        self.est = est

    def estimate(self, image, K, **kw):
        time.sleep(0.03)
        return self.est.estimate(image, K, **kw)

    def close(self):
        self.est.close()


def test_late_results_are_published_marked_and_stale_frames_dropped(target_model):
    with Running(target_model, estimator_wrap=_Slow, budget_ms=10.0) as r:
        r.client.send(header(1))
        msg = r.client.next(b"pose")
        assert msg["frame_id"] == 1 and msg["status"] == "ok" and msg["late"] and msg["verdict"] == "late"
        assert msg["timings_ms"]["total"] > 10.0
        ev = r.client.next(b"event", where=lambda m: m["name"] == "DEADLINE_MISS")
        assert ev["id"] == 4 and ev["severity"] == "WARNING_HI" and "frame 1" in ev["text"]
        r.client.send(header(2, deadline_ms=1e-6))  # older than its deadline as soon as it is dequeued
        ev = r.client.next(b"event", where=lambda m: m["name"] == "FRAME_STALE")
        assert "frame 2" in ev["text"]
        r.client.send(header(3, deadline_ms=5000.0))
        msg = r.client.next(b"pose")
        assert msg["frame_id"] == 3 and not msg["late"] and msg["deadline_ms"] == 5000.0
        h = r.client.next(b"health", where=lambda m: m["counters"]["frames_accepted"] == 2)
        assert h["counters"]["frames_stale"] == 1 and h["deadline_misses"] == 1
        assert h["stage_misses"]["total"] == 1 and h["stage_max_ms"]["total"] > 30.0


def _serve(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen(
        [sys.executable, "-m", "flightpose.service.cli", *args],
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        cwd=ROOT,
    )


def test_sigterm_drains_sends_final_health_and_exits_0(target_model):
    proc = _serve(
        [
            "--model",
            str(target_model),
            "--frames",
            "tcp://127.0.0.1:*",
            "--out",
            "tcp://127.0.0.1:*",
            "--health-period",
            "0.2",
            "--max-seconds",
            "50",
        ]
    )
    try:
        endpoints = None
        end = time.monotonic() + 30
        while endpoints is None and time.monotonic() < end:
            line = proc.stderr.readline()
            assert line, "the service exited before listening"
            rec = json.loads(line)  # every stderr line is a JSON record
            if rec["event"] == "ENDPOINTS":
                endpoints = rec
        client = Client(endpoints["frames"], endpoints["out"])
        client.send(header(5))
        assert client.next(b"pose")["frame_id"] == 5
        proc.send_signal(signal.SIGTERM)
        final = client.next(b"health", where=lambda m: m["final"])
        assert final["state"] == "draining" and final["counters"]["frames_accepted"] == 1
        assert proc.wait(timeout=TIMEOUT) == 0
        rest = [json.loads(x) for x in proc.stderr.read().splitlines()]
        assert {"SIGNAL", "SERVICE_STOPPING", "SERVICE_STOPPED"} <= {x["event"] for x in rest}
        client.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("kind", ["missing", "garbage"])
def test_missing_or_invalid_model_fails_at_start_up_with_one_line(tmp_path, kind, capsys):
    from flightpose.service.cli import main

    path = tmp_path / "cube.onnx"
    if kind == "garbage":
        path.write_bytes(b"not an onnx file")
    assert main(["--model", str(path), "--frames", "tcp://127.0.0.1:*", "--out", "tcp://127.0.0.1:*"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1
    rec = json.loads(lines[0])
    assert rec["event"] == "MODEL_LOAD_FAILED" and str(path) in rec["text"]


def test_health_command_prints_latest_health_or_fails_on_timeout(target_model, capsys):
    from flightpose.service.health import main

    with Running(target_model) as r:
        assert main(["--connect", r.service.out_endpoint, "--timeout", "5"]) == 0
        msg = json.loads(capsys.readouterr().out)
        assert msg["model_sha256"] == r.model.sha256 and msg["protocol"] == P.PROTOCOL_VERSION
        assert msg["rss_peak_bytes"] >= msg["rss_bytes"]
    with zmq.Context() as ctx, ctx.socket(zmq.PUB) as silent:
        port = silent.bind_to_random_port("tcp://127.0.0.1")
        assert main(["--connect", f"tcp://127.0.0.1:{port}", "--timeout", "0.3"]) == 1
    assert "no health message" in capsys.readouterr().err


# A client written from docs/protocol.md alone: plain msgpack + pyzmq, run in its own interpreter
# so that nothing of flightpose can be imported by accident. It reads the field tables of the doc and
# checks that every message it receives has exactly the documented fields.
DOC_CLIENT = r"""
import re, sys, time, msgpack, numpy as np, zmq
frames_ep, out_ep, doc_path = sys.argv[1:4]
doc = open(doc_path, encoding="utf-8").read()
version = int(re.search(r"^# flightpose wire protocol, version (\d+)$", doc, re.M).group(1))
fields = {}
for name, body in re.findall(r"^### (\w+)\n(.*?)(?=^##)", doc, re.S | re.M):
    fields[name] = {m for m in re.findall(r"^\| `(\w+)` \|", body, re.M)}
ctx = zmq.Context()
tx = ctx.socket(zmq.XPUB); tx.connect(frames_ep); assert tx.poll(10000); tx.recv()
rx = ctx.socket(zmq.SUB); rx.setsockopt(zmq.SUBSCRIBE, b""); rx.connect(out_ep)
seen = {}
def pump(want, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not want(seen):
        if rx.poll(100):
            topic, body = rx.recv_multipart()
            msg = msgpack.unpackb(body)
            kind = {b"pose": "PoseMessage", b"event": "EventMessage", b"health": "HealthMessage"}[topic]
            assert set(msg) == fields[kind], (kind, set(msg) ^ fields[kind])
            if kind == "PoseMessage":
                assert set(msg["timings_ms"]) == fields["StageTimes"]
                kind += ":" + msg["status"]
            if kind == "HealthMessage":
                assert set(msg["latency_ms"]) == fields["LatencyStats"]
                assert set(msg["stamp"]) == fields["Stamp"]
            seen[kind] = msg
pump(lambda s: "HealthMessage" in s)
K = [[152.0, 0.0, 128.0], [0.0, 152.0, 128.0], [0.0, 0.0, 1.0]]
t = time.time_ns()
header = {"protocol": version, "frame_id": 42, "stamp": {"sec": t // 10**9, "nanosec": t % 10**9, "base": "unix"},
          "width": 256, "height": 256, "encoding": "bgr8", "K": K}
tx.send_multipart([b"frame", msgpack.packb(header), np.zeros((256, 256, 3), np.uint8).tobytes()])
pump(lambda s: "PoseMessage:ok" in s)
tx.send_multipart([b"frame", msgpack.packb({**header, "frame_id": 43}), b"short"])
pump(lambda s: "PoseMessage:rejected" in s and "EventMessage" in s)
ok, bad = seen["PoseMessage:ok"], seen["PoseMessage:rejected"]
assert ok["frame_id"] == 42 and ok["stamp"] == header["stamp"] and len(ok["quaternion"]) == 4
assert len(ok["translation_m"]) == 3 and len(ok["covariance"]) == 36
assert bad["frame_id"] == 43 and bad["reason"] == "payload_size"
assert bad["reason"] in re.findall(r"^\| `(\w+)` \|", doc.split("## Reject reasons")[1], re.M)
assert bad["seq"] == ok["seq"] + 1  # per-topic sequence numbers, as the doc says
assert seen["EventMessage"]["severity"] in re.findall(r"\| \d+ \| `\w+` \| (\w+) \|", doc)
assert not any(m.startswith("flightpose") for m in sys.modules)
print("decoded", sorted(seen))
"""


def test_a_client_written_from_the_docs_decodes_every_message(target_model):
    with Running(target_model) as r:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        out = subprocess.run(
            [
                sys.executable,
                "-c",
                DOC_CLIENT,
                r.service.frames_endpoint,
                r.service.out_endpoint,
                str(ROOT / "docs" / "protocol.md"),
            ],
            capture_output=True,
            text=True,
            timeout=40,
            env=env,
            cwd="/",
        )
        assert out.returncode == 0, out.stderr[-3000:]
        assert "PoseMessage:ok" in out.stdout and "PoseMessage:rejected" in out.stdout


@pytest.fixture(scope="module")
def random_model(tmp_path_factory) -> Path:
    onnx_export = pytest.importorskip("export.onnx_export")
    return onnx_export.build_test_model(
        tmp_path_factory.mktemp("models") / "random.onnx", input_size=(128, 128), seed=0
    )


def _health_where(client: Client, cond, timeout: float = TIMEOUT) -> dict:
    return client.next(b"health", timeout=timeout, where=cond)


@pytest.mark.parametrize("mode", ["bind", "connect"])
def test_oversized_parts_are_answered_or_counted_and_the_link_survives(target_model, mode):
    """A part over the limit is answered message_too_large; one over MAXMSGSIZE (twice the limit) never
    reaches the service, libzmq drops it with the connection: the socket monitor counts it, and a
    connecting frame socket, which libzmq would leave dead after that protocol error, reconnects."""
    limit = 300_000  # a 256² bgr8 frame is 196,608 bytes
    camera, cam_ctx, cfg = None, None, {}
    if mode == "connect":
        cam_ctx = zmq.Context()
        camera = cam_ctx.socket(zmq.XPUB)
        camera.setsockopt(zmq.LINGER, 0)
        camera.setsockopt(zmq.XPUB_VERBOSE, 1)
        port = camera.bind_to_random_port("tcp://127.0.0.1")
        cfg = {"frames": f">tcp://127.0.0.1:{port}"}
    try:
        with Running(target_model, camera=camera, max_message_bytes=limit, **cfg) as r:
            r.client.send(header(1), bytes(limit + 1000))
            msg = r.client.next(b"pose")
            assert (msg["frame_id"], msg["status"], msg["reason"]) == (1, "rejected", "message_too_large")
            assert msg["stamp"] == header(1)["stamp"]
            r.client.send(header(2), bytes(2 * limit + 1000))  # over MAXMSGSIZE: no answer can come
            h = _health_where(r.client, lambda m: m["counters"]["frame_link_drops"] >= 1)
            assert h["counters"]["frame_link_drops"] == 1 and h["counters"]["frames_received"] == 1
            ev = r.client.next(b"event", where=lambda m: m["name"] == "FRAME_LINK_DROPPED")
            assert ev["severity"] == "WARNING_LO" and ("reconnected" in ev["text"]) == (mode == "connect")
            r.client.wait_subscribed()  # the link is back (the camera reconnects, or the service does)
            r.client.send(header(3))
            msg = r.client.next(b"pose")
            assert (msg["frame_id"], msg["status"]) == (3, "ok")
            assert not any(m["frame_id"] == 2 for t, m in r.client.pending if t == b"pose")
    finally:
        if cam_ctx is not None:
            cam_ctx.destroy(linger=0)


def _keys(tmp_path: Path) -> dict[str, Path]:
    from flightpose.wire.auth import keys_main

    assert keys_main(["--out", str(tmp_path / "service"), "service"]) == 0
    assert keys_main(["--out", str(tmp_path / "clients"), "camera"]) == 0
    assert keys_main(["--out", str(tmp_path / "other"), "stranger"]) == 0
    return {
        "server_public": tmp_path / "service" / "service.key",
        "server_secret": tmp_path / "service" / "service.key_secret",
        "clients": tmp_path / "clients",
        "camera": tmp_path / "clients" / "camera.key_secret",
        "stranger": tmp_path / "other" / "stranger.key_secret",
    }


def test_curve_lets_allowed_clients_in_and_refuses_and_counts_the_others(target_model, tmp_path):
    from flightpose.wire.auth import curve_client

    k = _keys(tmp_path)
    curve = {"curve_key": str(k["server_secret"]), "curve_clients": str(k["clients"])}
    with Running(target_model, curve=(k["server_public"], k["camera"]), **curve) as r:
        r.client.send(header(1))
        assert r.client.next(b"pose")["frame_id"] == 1  # the allowed camera is served, encrypted
        ctx = zmq.Context()
        try:
            intruders = []
            for who in ("plain", "stranger"):  # no CURVE at all; CURVE with a key not in the allow-list
                tx, rx = ctx.socket(zmq.PUB), ctx.socket(zmq.SUB)
                rx.setsockopt(zmq.SUBSCRIBE, b"")
                for sock in (tx, rx):
                    sock.setsockopt(zmq.LINGER, 0)
                    if who == "stranger":
                        curve_client(sock, k["server_public"], k["stranger"])
                tx.connect(r.service.frames_endpoint)
                rx.connect(r.service.out_endpoint)
                intruders.append((tx, rx))
            h = _health_where(r.client, lambda m: m["counters"]["peers_refused"] >= 4)
            for i, (tx, _) in enumerate(intruders):
                tx.send_multipart([b"frame", msgpack.packb(header(100 + i)), IMAGE.tobytes()])
            r.client.send(header(2))
            assert r.client.next(b"pose")["frame_id"] == 2
            time.sleep(0.3)
            for _, rx in intruders:  # nothing reaches a refused subscriber
                assert not rx.poll(0)
            h = r.client.next(b"health")
            assert h["counters"]["frames_received"] == 2 and h["counters"]["frames_accepted"] == 2
            ev = r.client.next(b"event", where=lambda m: m["name"] == "PEER_REFUSED")
            assert ev["severity"] == "WARNING_HI" and "socket" in ev["text"]
        finally:
            ctx.destroy(linger=0)
        from flightpose.service.health import main as health_main

        keys = ["--curve-server-key", str(k["server_public"]), "--curve-key", str(k["camera"])]
        assert health_main(["--connect", r.service.out_endpoint, "--timeout", "5", *keys]) == 0
        assert health_main(["--connect", r.service.out_endpoint, "--timeout", "0.5"]) == 1  # no keys


def test_curve_setup_errors_name_the_file_and_exit_2(target_model, tmp_path, capsys):
    from flightpose.service.cli import main

    k = _keys(tmp_path)
    base = ["--model", str(target_model), "--frames", "tcp://127.0.0.1:*", "--out", "tcp://127.0.0.1:*"]
    cases = [
        (["--curve-key", str(k["server_public"]), "--curve-clients", str(k["clients"])], "secret key"),
        (["--curve-key", str(tmp_path / "nope"), "--curve-clients", str(k["clients"])], "not found"),
        (
            ["--curve-key", str(k["server_secret"]), "--curve-clients", str(tmp_path / "service" / "x")],
            "not found",
        ),
    ]
    for extra, words in cases:
        assert main(base + extra) == 2
        rec = json.loads(capsys.readouterr().err.strip().splitlines()[-1])
        assert rec["event"] == "AUTH_SETUP_FAILED" and words in rec["text"], rec
    assert main(base + ["--curve-key", str(k["server_secret"])]) == 2  # both or neither
    assert "curve_clients" in capsys.readouterr().err


def test_keys_verb_makes_a_pair_and_never_overwrites(tmp_path, capsys):
    import zmq.auth

    from flightpose.cli import main

    assert main(["keys", "--out", str(tmp_path / "k"), "camera"]) == 0
    public, secret = tmp_path / "k" / "camera.key", tmp_path / "k" / "camera.key_secret"
    pub, sec = zmq.auth.load_certificate(secret)
    assert zmq.auth.load_certificate(public) == (pub, None) and len(pub) == 40 and len(sec) == 40
    assert secret.stat().st_mode & 0o077 == 0
    assert main(["keys", "--out", str(tmp_path / "k"), "camera"]) == 2
    assert "not overwritten" in capsys.readouterr().err


@pytest.fixture(scope="module")
def two_pass_model(tmp_path_factory) -> Path:
    try:
        from tests.bop_fixture import write_constant_model
    except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
        from bop_fixture import write_constant_model

    K_int = scale_intrinsics(K_SENSOR, 0.5)  # 128² internal camera of the 256² sensor
    return write_constant_model(
        tmp_path_factory.mktemp("two_pass") / "two_pass.onnx", R_TRUE, T_TRUE, K_int, fovea_fill=0.6
    )


def test_a_two_pass_model_reports_the_fovea_pass_and_the_deadline_skips_it(two_pass_model):
    """An artifact trained for the fovea pass: the pose says which pass gave it and what placed the
    fovea, the fovea stages are timed; a frame whose budget cannot afford the fovea pass gets the wide
    pose, marked, and counted."""

    def thrifty(est):  # any budget is "too small" once the fovea pass's cost is known
        from dataclasses import replace

        est.fovea_config = replace(est.fovea_config, deadline_margin=1e9)
        return est

    with Running(two_pass_model, estimator_wrap=thrifty) as r:
        r.client.send(header(1), IMAGE)
        msg = r.client.next(b"pose")
        assert msg["pose_from"] == "fovea" and msg["fovea_placed_by"] == "wide" and msg["fovea_skipped"] == ""
        assert msg["status"] in ("ok", "passes_disagree"), msg
        t = msg["timings_ms"]
        assert t["fovea_session"] > 0 and t["fovea_warp"] > 0
        assert t["total"] >= t["session"] + t["fovea_session"]
        r.client.send(header(2), IMAGE)
        msg = r.client.next(b"pose")
        assert msg["pose_from"] == "wide" and msg["fovea_skipped"] == "deadline" and msg["status"] == "ok"
        assert msg["fovea_placed_by"] is None and msg["timings_ms"]["fovea_session"] == 0.0
        h = r.client.next(b"health", where=lambda m: m["counters"]["frames_accepted"] == 2)
        assert h["counters"]["fovea_skipped_deadline"] == 1
        assert h["stage_max_ms"]["fovea_session"] > 0


def test_serve_reacquire_option_reaches_the_loop(target_model):
    """``--no-reacquire`` (a computer too slow for a full acquisition inside a frame period) turns the
    stream loop's re-acquisition on a lost frame off; the default keeps it on."""
    from flightpose.service.cli import _service_config, build_parser

    for argv, expected in (([], True), (["--no-reacquire"], False)):
        args = build_parser().parse_args(["--model", str(target_model), *argv])
        assert _service_config(args).reacquire is expected


def test_serve_track_alternatives_option_reaches_the_loop(target_model):
    """``--no-track-alternatives`` keeps a tracked frame's refinement to one start; the default tries the
    alternative starts (within a quarter of the camera's period)."""
    from flightpose.service.cli import _service_config, build_parser

    for argv, expected in (([], True), (["--no-track-alternatives"], False)):
        args = build_parser().parse_args(["--model", str(target_model), *argv])
        assert _service_config(args).track_alternatives is expected


class _Pooled:
    """The real estimator, with a stand-in start pool whose worker dies after the first frame."""

    def __init__(self, est):
        self.est = est
        self.refiner = SimpleNamespace(pool=SimpleNamespace(submitted=0, alive=True))

    def estimate(self, image, K, **kw):
        pool = self.refiner.pool
        pool.submitted += 2
        pool.alive = pool.submitted < 3  # alive for the first frame, gone from the second
        return self.est.estimate(image, K, **kw)

    def close(self):
        self.est.close()


def test_the_start_pool_s_starts_are_counted_and_its_loss_raised_once(target_model):
    with Running(target_model, estimator_wrap=_Pooled, track=False) as r:
        for fid in (1, 2, 3):
            r.client.send(header(fid), IMAGE)
            r.client.next(b"pose")
        ev = r.client.next(b"event", where=lambda m: m["name"] == "REFINE_POOL_LOST", timeout=2.0)
        assert "frame 2" in ev["text"]
        h = r.client.next(b"health", where=lambda m: m["counters"]["frames_accepted"] == 3)
        assert h["counters"]["refine_pool_starts"] == 6
        assert r.service.counters.snapshot().get("refine_pool_starts") == 6
        with pytest.raises(AssertionError, match="no b'event' message"):  # raised once: no second event
            r.client.next(b"event", where=lambda m: m["name"] == "REFINE_POOL_LOST", timeout=0.5)
