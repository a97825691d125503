"""MCAP recordings of camera streams and poses (service-notes §4.1): writer, reader and two commands.

A recording is one MCAP file (profile ``flightpose``), one channel per stream, every message msgpack
with its schema (JSON Schema) stored in the file:

- ``/camera/frames`` — schema ``flightpose.RecordedFrame``: ``{"header": FrameHeader map as on the
  wire, "pixels": bytes as on the wire, "truth": null | {"R": 3×3, "t_mm": 3, "obj_id", "source",
  "gt_index"}}``. ``truth`` keeps the ground truth in mm at full precision (the header's ``gt_*`` are
  the wire's metres); ``source`` names the BOP image a frame came from.
- ``/flightpose/poses`` — schema ``flightpose.PoseMessage``: the service's pose body, bytes unchanged.

Beside them, the Foxglove view (``sim_link.foxglove``): the frames, the camera, the poses and the
target's box (estimated and true) in Foxglove's protobuf schemas, so the file opens in Foxglove as it
is. It duplicates each frame's pixels (``view=False`` / ``--no-view``: the msgpack channels alone);
replay reads the msgpack channels, so a recording written before the view or without it replays the
same.

``log_time`` is when the message was recorded (ns, unix epoch for live recordings, the capture stamp
for converted datasets) and is what replay times frames by (rosbag2); ``publish_time`` is the
frame's capture stamp (ns in its own time base); ``sequence`` counts per channel from 0.
The target (name, obj_id, diameter, mesh vertices in mm) travels as the attachment ``target``, so a
replay scores ADD on exactly the points ``flightpose eval`` uses.

    flightpose record --connect tcp://127.0.0.1:5560 --out rec.mcap [--duration 10] [--poses tcp://127.0.0.1:5556]
    flightpose bop2mcap --data DIR --split testing --out rec.mcap [--rate 10] [--limit 100]
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from flightpose.wire import protocol as P
from flightpose.wire.codec import encode_frame, split_frame

PROFILE = "flightpose"
FRAMES_TOPIC = "/camera/frames"
POSES_TOPIC = "/flightpose/poses"
FRAME_SCHEMA = "flightpose.RecordedFrame"
POSE_SCHEMA = "flightpose.PoseMessage"
TARGET_ATTACHMENT = "target"


class RecordingError(ValueError):
    """A recording that cannot be read as a flightpose recording (names the file and what is wrong)."""


@dataclass(frozen=True)
class Truth:
    """Ground truth of one frame: model → camera, mm (BOP cam_R_m2c, cam_t_m2c)."""

    R: np.ndarray
    t_mm: np.ndarray
    obj_id: int = 1
    source: str = ""
    gt_index: int = 0

    def to_map(self) -> dict[str, Any]:
        return {
            "R": np.asarray(self.R, np.float64).tolist(),
            "t_mm": np.asarray(self.t_mm, np.float64).tolist(),
            "obj_id": int(self.obj_id),
            "source": self.source,
            "gt_index": int(self.gt_index),
        }

    @classmethod
    def from_map(cls, m: dict[str, Any] | None) -> Truth | None:
        if m is None:
            return None
        return cls(
            np.asarray(m["R"], np.float64).reshape(3, 3),
            np.asarray(m["t_mm"], np.float64).reshape(3),
            int(m.get("obj_id", 1)),
            str(m.get("source", "")),
            int(m.get("gt_index", 0)),
        )


@dataclass(frozen=True)
class Frame:
    """One camera frame as the link sends it: its header map, its pixel bytes, its truth.

    ``t_ns`` is its place on the recording's timeline (MCAP log_time): replay schedules by it.
    """

    t_ns: int
    header: dict[str, Any]
    pixels: bytes
    truth: Truth | None = None

    @property
    def intrinsics(self) -> np.ndarray:
        """The sensor camera's K as a float64 3×3: the header's own, else its known camera's."""
        K = self.header.get("K") or P.KNOWN_CAMERAS[self.header["camera_id"]][0]
        return np.asarray(K, np.float64)

    def wire(self, frame_id: int | None = None) -> list[bytes]:
        """The multipart frame message, optionally renumbered (replay gives every send its own id)."""
        header = self.header if frame_id is None else {**self.header, "frame_id": int(frame_id)}
        try:
            return encode_frame(P.FrameHeader.model_validate(header), self.pixels)
        except ValueError:  # a recorded bad frame is replayed as it was recorded (bad-input HIL runs)
            return [P.FRAME_TOPIC, msgpack.packb(header, use_bin_type=True), self.pixels]


@dataclass(frozen=True)
class Target:
    """The object a recording shows: what replay needs to score ADD as `flightpose eval` does."""

    name: str
    obj_id: int
    diameter_mm: float
    vertices_mm: np.ndarray  # (N, 3) float64, the mesh vertices

    def to_bytes(self) -> bytes:
        v = np.ascontiguousarray(self.vertices_mm, dtype="<f8")
        return msgpack.packb(
            {
                "name": self.name,
                "obj_id": self.obj_id,
                "diameter_mm": float(self.diameter_mm),
                "n_vertices": len(v),
                "vertices_mm_f64le": v.tobytes(),
            },
            use_bin_type=True,
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> Target:
        m = msgpack.unpackb(data, raw=False)
        v = (
            np.frombuffer(m["vertices_mm_f64le"], dtype="<f8")
            .reshape(int(m["n_vertices"]), 3)
            .astype(np.float64)
        )
        return cls(str(m["name"]), int(m["obj_id"]), float(m["diameter_mm"]), v)


def header_map(header: P.FrameHeader) -> dict[str, Any]:
    """The header exactly as protocol.pack puts it on the wire."""
    return msgpack.unpackb(P.pack(header), raw=False)


def _frame_schema() -> bytes:
    schema = {
        "title": FRAME_SCHEMA,
        "type": "object",
        "required": ["header", "pixels"],
        "description": "one camera frame of the flightpose frame protocol (docs/protocol.md), msgpack",
        "properties": {
            "header": P.FrameHeader.model_json_schema(),
            "pixels": {
                "type": "string",
                "contentEncoding": "binary",
                "description": "the payload as on the wire: raw mono8/rgb8/bgr8 or a JPEG/PNG file",
            },
            "truth": {
                "type": ["object", "null"],
                "description": "ground truth, model→camera, mm",
                "properties": {
                    "R": {"type": "array", "description": "3×3 row-major"},
                    "t_mm": {"type": "array", "description": "translation (mm)"},
                    "obj_id": {"type": "integer"},
                    "source": {"type": "string"},
                    "gt_index": {"type": "integer"},
                },
            },
        },
    }
    return json.dumps(schema).encode()


class RecordingWriter:
    """Writes a recording; use as a context manager (the file is valid once closed)."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, view: bool = True):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="flightpose")
        frame_schema = self._writer.register_schema(FRAME_SCHEMA, "jsonschema", _frame_schema())
        pose_schema = self._writer.register_schema(
            POSE_SCHEMA, "jsonschema", json.dumps(P.PoseMessage.model_json_schema()).encode()
        )
        self._frames = self._writer.register_channel(
            FRAMES_TOPIC, "msgpack", frame_schema, {"protocol": str(P.PROTOCOL_VERSION)}
        )
        self._poses = self._writer.register_channel(
            POSES_TOPIC, "msgpack", pose_schema, {"protocol": str(P.PROTOCOL_VERSION)}
        )
        self._seq = {self._frames: 0, self._poses: 0}
        self.n_frames = self.n_poses = 0
        self.view = None
        if view:
            from sim_link.foxglove import FoxgloveView

            self.view = FoxgloveView(self._writer)
        if metadata:
            self._writer.add_metadata("flightpose", {str(k): str(v) for k, v in metadata.items()})

    def _add(self, channel: int, log_time_ns: int, data: bytes, publish_time_ns: int | None) -> None:
        self._writer.add_message(
            channel,
            log_time=int(log_time_ns),
            data=data,
            publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
            sequence=self._seq[channel],
        )
        self._seq[channel] += 1

    def add_frame(self, frame: Frame) -> None:
        stamp = frame.header.get("stamp") or {}
        publish = int(stamp.get("sec", 0)) * 1_000_000_000 + int(stamp.get("nanosec", 0)) if stamp else None
        data = msgpack.packb(
            {
                "header": frame.header,
                "pixels": bytes(frame.pixels),
                "truth": frame.truth.to_map() if frame.truth is not None else None,
            },
            use_bin_type=True,
        )
        self._add(self._frames, frame.t_ns, data, publish)
        self.n_frames += 1
        if self.view is not None:
            try:
                K = frame.intrinsics
            except (KeyError, TypeError, ValueError):  # a recorded bad frame: no camera to draw with
                K = None
            self.view.frame(frame.header, frame.pixels, K, frame.truth, frame.t_ns)

    def add_pose(self, body: bytes, log_time_ns: int) -> None:
        """A pose message body (msgpack, as received from the service)."""
        msg = msgpack.unpackb(body, raw=False) or {}
        stamp = msg.get("stamp") or {}
        publish = int(stamp.get("sec", 0)) * 1_000_000_000 + int(stamp.get("nanosec", 0)) if stamp else None
        self._add(self._poses, log_time_ns, bytes(body), publish)
        self.n_poses += 1
        if self.view is not None and isinstance(msg, dict):
            self.view.pose(msg, log_time_ns)

    def set_target(self, target: Target) -> None:
        if self.view is not None:
            from flightpose.measure.overlay import box_corners

            self.view.corners = box_corners(target.vertices_mm)
        now = time.time_ns()
        self._writer.add_attachment(now, now, TARGET_ATTACHMENT, "application/msgpack", target.to_bytes())

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Recording:
    """A recording opened for reading: ``frames()``, ``poses()``, ``target``, ``metadata``."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: recording not found")
        from mcap.reader import make_reader

        with open(self.path, "rb") as f:
            try:
                reader = make_reader(f)
                header = reader.get_header()
                self.target = None
                for att in reader.iter_attachments():
                    if att.name == TARGET_ATTACHMENT:
                        self.target = Target.from_bytes(att.data)
                self.metadata = {}
                for md in reader.iter_metadata():
                    if md.name == "flightpose":
                        self.metadata.update(md.metadata)
            except Exception as exc:  # mcap raises its own error types for a damaged or foreign file
                raise RecordingError(
                    f"{self.path}: not a readable MCAP file ({type(exc).__name__}: {exc})"
                ) from None
        if header.profile != PROFILE:
            raise RecordingError(f"{self.path}: MCAP profile: expected {PROFILE!r}, found {header.profile!r}")

    def _messages(self, topic: str):
        from mcap.reader import make_reader

        with open(self.path, "rb") as f:
            for _schema, _channel, message in make_reader(f).iter_messages(
                topics=[topic], log_time_order=True
            ):
                yield message

    def frames(self) -> Iterator[Frame]:
        for m in self._messages(FRAMES_TOPIC):
            d = msgpack.unpackb(m.data, raw=False)
            yield Frame(int(m.log_time), d["header"], d["pixels"], Truth.from_map(d.get("truth")))

    def poses(self) -> Iterator[tuple[int, dict[str, Any]]]:
        """(log_time ns, pose map) of every recorded pose."""
        for m in self._messages(POSES_TOPIC):
            yield int(m.log_time), msgpack.unpackb(m.data, raw=False)

    def __len__(self) -> int:
        return sum(1 for _ in self._messages(FRAMES_TOPIC))


# ---- BOP split → recording ----------------------------------------------------------------------


def bop_frames(
    data_dir: str | Path,
    split: str = "testing",
    rate_hz: float = 10.0,
    limit: int | None = None,
    obj_id: int = 1,
    t0_ns: int = 0,
) -> tuple[list[Frame], Target]:
    """The frames of a BOP split as the camera link sends them (image file bytes unchanged, so the
    service decodes exactly what ``flightpose eval`` reads), ``rate_hz`` apart on a sim timeline, and
    the target. ``limit`` picks the same evenly spread frames as ``flightpose eval --limit``."""
    import cv2

    from flightpose.bop.reader import BopDataset
    from flightpose.measure.evaluate import evenly_spaced

    if not rate_hz > 0:
        raise ValueError(f"rate: expected > 0, found {rate_hz}")
    ds = BopDataset(data_dir)
    records = ds.split(split, obj_id=obj_id)
    records = [records[i] for i in evenly_spaced(len(records), limit)]
    period = int(round(1e9 / rate_hz))
    frames = []
    for i, rec in enumerate(records):
        data = rec.image_path.read_bytes()
        encoding = P.Encoding.png if data[:8] == b"\x89PNG\r\n\x1a\n" else P.Encoding.jpeg
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise RecordingError(f"{rec.image_path}: not an image OpenCV can decode")
        t = t0_ns + i * period
        header = P.FrameHeader(
            protocol=P.PROTOCOL_VERSION,
            frame_id=i,
            stamp=P.Stamp.from_ns(t, P.TimeBase.sim),
            width=image.shape[1],
            height=image.shape[0],
            encoding=encoding,
            K=np.asarray(rec.K, np.float64).tolist(),
            distortion=None if rec.distortion.is_pinhole else rec.distortion.as_dict(),
            bit_depth=rec.bit_depth if rec.bit_depth > 8 else None,  # a raw sensor's 16-bit PNG
            gt_R=np.asarray(rec.R).tolist(),
            gt_t_m=(np.asarray(rec.t_mm, np.float64) * 1e-3).tolist(),
        )
        rel = (
            rec.image_path.relative_to(ds.root).as_posix()
            if rec.image_path.is_relative_to(ds.root)
            else str(rec.image_path)
        )
        frames.append(Frame(t, header_map(header), data, Truth(rec.R, rec.t_mm, obj_id, rel, rec.gt_index)))
    target = Target(
        f"obj_{obj_id:06d}",
        obj_id,
        ds.diameter(obj_id),
        np.asarray(ds.load_mesh(obj_id).vertices, np.float64),
    )
    return frames, target


def write_recording(
    path: str | Path,
    frames,
    target: Target | None = None,
    metadata: dict[str, str] | None = None,
    view: bool = True,
) -> Path:
    with RecordingWriter(path, metadata, view=view) as w:
        if target is not None:
            w.set_target(target)
        for f in frames:
            w.add_frame(f)
    return Path(path)


def bop_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="flightpose bop2mcap",
        description="Turn a BOP split (simulated or the real SwissCube) into an MCAP recording.",
    )
    p.add_argument(
        "--data", required=True, help="BOP dataset root, holding SPLIT.txt, models/, seq_*/ (required)"
    )
    p.add_argument("--split", default="testing", help="list file name without .txt (default: %(default)s)")
    p.add_argument("--out", required=True, help="the recording to write, e.g. REC.mcap (required)")
    p.add_argument(
        "--rate",
        type=float,
        default=10.0,
        help="frame rate of the recording's timeline, Hz (default: %(default)s)",
    )
    p.add_argument(
        "--limit",
        type=int,
        metavar="N",
        help="N frames spread evenly over the split, as eval --limit (default: all)",
    )
    p.add_argument("--obj-id", type=int, default=1, help="BOP obj_id of the target (default: %(default)s)")
    p.add_argument(
        "--no-view",
        action="store_true",
        help="leave out the Foxglove view channels (images, calibration, poses, boxes in Foxglove's "
        "schemas), which double a recording's size; replay needs only the msgpack channels",
    )
    args = p.parse_args(argv)
    from flightpose.bop.layout import BopFormatError

    try:
        frames, target = bop_frames(args.data, args.split, args.rate, args.limit, args.obj_id)
    except (BopFormatError, RecordingError, ValueError) as exc:
        print(f"flightpose bop2mcap: error: {exc}", file=sys.stderr)
        return 2
    write_recording(
        args.out,
        frames,
        target,
        {"source": f"bop:{Path(args.data).resolve()}:{args.split}", "rate_hz": f"{args.rate:g}"},
        view=not args.no_view,
    )
    print(
        f"{args.out}: {len(frames)} frames of {args.split} at {args.rate:g} Hz "
        f"({len(frames) / args.rate:.1f} s), target {target.name} d={target.diameter_mm:.2f} mm"
    )
    return 0


# ---- live stream → recording --------------------------------------------------------------------


def _subscribe(ctx, connect: str, poses: str | None) -> list:
    """The SUB sockets: the frame stream's (all topics) and, when ``poses`` is given, the service's pose
    topic's, in that order."""
    import zmq

    fs = ctx.socket(zmq.SUB)
    fs.setsockopt(zmq.LINGER, 0)
    fs.setsockopt(zmq.MAXMSGSIZE, P.MAX_MESSAGE_BYTES)
    fs.setsockopt(zmq.SUBSCRIBE, b"")
    fs.connect(connect)
    socks = [fs]
    if poses:
        ps = ctx.socket(zmq.SUB)
        ps.setsockopt(zmq.LINGER, 0)
        ps.setsockopt(zmq.SUBSCRIBE, P.POSE_TOPIC)
        ps.connect(poses)
        socks.append(ps)
    return socks


def _stream_frame(parts: list, now: int) -> Frame | None:
    """The recordable frame in a stream message received at ``now`` (ns), with its ground truth when the
    header carries one; None when the message cannot be split or its header is not a msgpack map."""
    try:
        head, pixels = split_frame(parts)
        header = msgpack.unpackb(head, raw=False)
    except Exception:  # not a frame of the protocol: nothing to record
        return None
    if not isinstance(header, dict):
        return None
    truth = None
    if header.get("gt_R") is not None and header.get("gt_t_m") is not None:
        truth = Truth(
            np.asarray(header["gt_R"], np.float64),
            np.asarray(header["gt_t_m"], np.float64) * 1e3,
        )
    return Frame(now, header, bytes(pixels), truth)


def record_stream(
    connect: str,
    out: str | Path,
    duration_s: float | None = None,
    poses: str | None = None,
    stop=None,
    context=None,
    target: Target | None = None,
    view: bool = True,
) -> tuple[int, int]:
    """Subscribe to a frame stream (and the service's poses) and write what arrives until
    ``duration_s`` or ``stop()``; returns (frames, poses) written. Frames that cannot be split or
    whose header is not msgpack are skipped (they are not a recordable frame)."""
    import zmq

    ctx = context or zmq.Context.instance()
    socks = _subscribe(ctx, connect, poses)
    ps = socks[1] if poses else None
    poller = zmq.Poller()
    for s in socks:
        poller.register(s, zmq.POLLIN)
    end = None if duration_s is None else time.monotonic() + duration_s
    try:
        with RecordingWriter(out, {"source": f"live:{connect}"}, view=view) as w:
            if target is not None:
                w.set_target(target)
            while not (stop and stop()) and (end is None or time.monotonic() < end):
                for sock, _ in poller.poll(50):
                    parts = sock.recv_multipart()
                    now = time.time_ns()
                    if sock is ps:
                        if len(parts) == 2 and parts[0] == P.POSE_TOPIC:
                            w.add_pose(parts[1], now)
                        continue
                    frame = _stream_frame(parts, now)
                    if frame is not None:
                        w.add_frame(frame)
            return w.n_frames, w.n_poses
    finally:
        for s in socks:
            s.close(linger=0)


def record_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="flightpose record", description="Record a live frame stream (and the service's poses) to MCAP."
    )
    p.add_argument(
        "--connect",
        required=True,
        help="the camera's bound PUB endpoint, e.g. tcp://127.0.0.1:5560 (required)",
    )
    p.add_argument("--out", required=True, help="the recording to write, e.g. REC.mcap (required)")
    p.add_argument("--duration", type=float, help="seconds to record (default: until Ctrl-C)")
    p.add_argument(
        "--poses", help="the service's PUB endpoint, to record its poses too (default: frames only)"
    )
    p.add_argument(
        "--no-view",
        action="store_true",
        help="leave out the Foxglove view channels (images, calibration, poses, boxes in Foxglove's "
        "schemas), which double a recording's size; replay needs only the msgpack channels",
    )
    args = p.parse_args(argv)
    stopping = []
    previous = {s: signal.signal(s, lambda *_: stopping.append(1)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        n_frames, n_poses = record_stream(
            args.connect,
            args.out,
            args.duration,
            args.poses,
            stop=lambda: bool(stopping),
            view=not args.no_view,
        )
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    print(f"{args.out}: {n_frames} frames, {n_poses} poses")
    return 0
