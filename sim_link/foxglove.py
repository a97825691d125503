"""The Foxglove view of a recording: channels in Foxglove's own schemas (protobuf, from the
``foxglove-schemas-protobuf`` package), written beside the recording's msgpack channels so that
Foxglove — the viewer robotics and space teams open MCAP files with — shows the frames, the camera,
the poses and the target's box with no plug-in. Replay reads the msgpack channels only; these are
the view.

| topic | schema | from |
|---|---|---|
| ``/camera/image`` | ``foxglove.CompressedImage`` (jpeg, png) or ``foxglove.RawImage`` (bgr8, rgb8, mono8, mono16) | each frame's pixels, unchanged |
| ``/camera/calibration`` | ``foxglove.CameraCalibration`` | each frame's K (see below) and its lens's distortion (plumb_bob, rational_polynomial for 8 coefficients, kannala_brandt for fisheye) |
| ``/camera/truth_box`` | ``foxglove.ImageAnnotations`` | the true pose's box (frames with truth) |
| ``/flightpose/pose`` | ``foxglove.PoseInFrame`` | each ``ok`` pose, model → camera, metres |
| ``/flightpose/box`` | ``foxglove.ImageAnnotations`` | the pose's box, projected with its frame's K |

Every message of a frame — its image, calibration and boxes, and its pose — carries the frame's
capture stamp, so Foxglove's image panel lays the boxes on the image they belong to. Frame ids:
``camera`` (the optical frame, x right, y down, z forward, as the protocol's).

Two pixel conventions meet here. The protocol's K is in pixel-edge coordinates (pixel k covers [k,
k + 1)); ``foxglove.CameraCalibration`` follows ROS's ``CameraInfo``, pixel centres at integers, so
its principal point is the protocol's minus half a pixel. Image annotations use the top-left corner
of the top-left pixel as their origin (Foxglove's ``PointsAnnotation``): the protocol's convention,
so the projected box is written as it is computed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flightpose.core.geometry import matrix_to_quaternion

IMAGE_TOPIC = "/camera/image"
CALIBRATION_TOPIC = "/camera/calibration"
TRUTH_BOX_TOPIC = "/camera/truth_box"
POSE_VIEW_TOPIC = "/flightpose/pose"
BOX_TOPIC = "/flightpose/box"
CAMERA_FRAME = "camera"
#: topic → the Foxglove schema it carries (CompressedImage or RawImage on the image topic)
VIEW_SCHEMAS = {
    IMAGE_TOPIC: ("foxglove.CompressedImage", "foxglove.RawImage"),
    CALIBRATION_TOPIC: ("foxglove.CameraCalibration",),
    TRUTH_BOX_TOPIC: ("foxglove.ImageAnnotations",),
    POSE_VIEW_TOPIC: ("foxglove.PoseInFrame",),
    BOX_TOPIC: ("foxglove.ImageAnnotations",),
}
ESTIMATE_RGBA = (0.31, 0.86, 0.24, 1.0)
TRUTH_RGBA = (1.0, 1.0, 1.0, 0.8)
_RAW_CHANNELS = {"bgr8": 3, "rgb8": 3, "mono8": 1, "mono16": 1}
_SAMPLE_BYTES = {"mono16": 2}  # the others: one byte a sample


def _calibration_distortion(header: dict[str, Any]) -> tuple[str, list[float]]:
    """The header's lens as CameraCalibration's (distortion_model, D): none → plumb_bob with zeros,
    plumb_bob of 5 → plumb_bob, of 8 → rational_polynomial, fisheye → kannala_brandt."""
    lens = header.get("distortion")
    if not isinstance(lens, dict):
        return "plumb_bob", [0.0] * 5
    model, coefficients = str(lens.get("model", "")), [float(c) for c in lens.get("coefficients", ())]
    if model == "fisheye":
        return "kannala_brandt", coefficients
    if model == "plumb_bob" and len(coefficients) == 8:
        return "rational_polynomial", coefficients
    return "plumb_bob", coefficients if model == "plumb_bob" else [0.0] * 5


_KEEP_FRAMES = 256  # frames whose K and stamp a later pose can still be drawn with


def _stamp_ns(header: dict[str, Any], fallback_ns: int) -> int:
    stamp = header.get("stamp") or {}
    try:
        return int(stamp["sec"]) * 1_000_000_000 + int(stamp.get("nanosec", 0))
    except (KeyError, TypeError, ValueError):
        return int(fallback_ns)


class FoxgloveView:
    """Writes the view channels into an open ``mcap.writer.Writer`` (schemas and channels registered
    on first use). ``corners``: the target's box (8, 3, model frame, mm) for the box annotations."""

    def __init__(self, writer):
        self._writer = writer
        self._channels: dict[tuple[str, str], int] = {}
        self._seq: dict[int, int] = {}
        self.corners: np.ndarray | None = None
        self._frames: dict[int, tuple[np.ndarray, int]] = {}  # frame_id → (K, stamp ns)

    # ---- plumbing ------------------------------------------------------------------------------
    def _write(self, topic: str, message, log_time_ns: int, publish_time_ns: int) -> None:
        from mcap_protobuf.schema import register_schema

        name = type(message).DESCRIPTOR.full_name
        key = (topic, name)
        if key not in self._channels:
            schema = register_schema(self._writer, type(message))
            self._channels[key] = self._writer.register_channel(topic, "protobuf", schema)
        channel = self._channels[key]
        seq = self._seq.get(channel, 0)
        self._writer.add_message(
            channel,
            log_time=int(log_time_ns),
            data=message.SerializeToString(),
            publish_time=int(publish_time_ns),
            sequence=seq,
        )
        self._seq[channel] = seq + 1

    @staticmethod
    def _timestamp(ns: int):
        from google.protobuf.timestamp_pb2 import Timestamp

        ts = Timestamp()
        ts.FromNanoseconds(int(ns))
        return ts

    # ---- what a frame shows ------------------------------------------------------------------------
    def frame(
        self, header: dict[str, Any], pixels: bytes, K: np.ndarray | None, truth, log_time_ns: int
    ) -> None:
        """A recorded frame: its image and calibration, and its true box when it carries truth and the
        target is known. A frame whose header names no size or encoding is not shown."""
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

        try:
            width, height = int(header["width"]), int(header["height"])
            encoding = str(header["encoding"])
        except (KeyError, TypeError, ValueError):
            return
        stamp = _stamp_ns(header, log_time_ns)
        ts = self._timestamp(stamp)
        if encoding in _RAW_CHANNELS:
            image = RawImage(
                timestamp=ts,
                frame_id=CAMERA_FRAME,
                width=width,
                height=height,
                encoding=encoding,
                step=width * _RAW_CHANNELS[encoding] * _SAMPLE_BYTES.get(encoding, 1),
                data=bytes(pixels),
            )
        else:
            image = CompressedImage(timestamp=ts, frame_id=CAMERA_FRAME, data=bytes(pixels), format=encoding)
        self._write(IMAGE_TOPIC, image, log_time_ns, stamp)
        if K is None:
            return
        K = np.asarray(K, np.float64).reshape(3, 3)
        Kc = K.copy()
        Kc[0, 2] -= 0.5  # pixel-edge → pixel-centre coordinates (ROS CameraInfo)
        Kc[1, 2] -= 0.5
        P = np.zeros((3, 4))
        P[:, :3] = Kc
        distortion_model, D = _calibration_distortion(header)
        calibration = CameraCalibration(
            timestamp=ts,
            frame_id=CAMERA_FRAME,
            width=width,
            height=height,
            distortion_model=distortion_model,
            D=D,
            K=[float(v) for v in Kc.reshape(9)],
            R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            P=[float(v) for v in P.reshape(12)],
        )
        self._write(CALIBRATION_TOPIC, calibration, log_time_ns, stamp)
        frame_id = header.get("frame_id")
        if isinstance(frame_id, int):
            self._frames[frame_id] = (K, stamp)
            while len(self._frames) > _KEEP_FRAMES:
                self._frames.pop(next(iter(self._frames)))
        if truth is not None and self.corners is not None:
            box = self._box(K, truth.R, truth.t_mm, stamp, TRUTH_RGBA, 1.0)
            if box is not None:
                self._write(TRUTH_BOX_TOPIC, box, log_time_ns, stamp)

    def pose(self, msg: dict[str, Any], log_time_ns: int) -> None:
        """A pose message (unpacked): its pose when ``ok``, and its box when its frame was recorded."""
        from foxglove_schemas_protobuf.Pose_pb2 import Pose
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
        from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
        from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

        from flightpose.wire.pose import pose_from_message

        pose = pose_from_message(msg)
        if pose is None:
            return
        known = self._frames.get(msg.get("frame_id")) if isinstance(msg.get("frame_id"), int) else None
        stamp = _stamp_ns(msg, known[1] if known else log_time_ns)
        w, x, y, z = (float(v) for v in matrix_to_quaternion(pose.R))
        t_m = np.asarray(pose.t, np.float64) * 1e-3
        view = PoseInFrame(
            timestamp=self._timestamp(stamp),
            frame_id=CAMERA_FRAME,
            pose=Pose(
                position=Vector3(x=float(t_m[0]), y=float(t_m[1]), z=float(t_m[2])),
                orientation=Quaternion(x=x, y=y, z=z, w=w),
            ),
        )
        self._write(POSE_VIEW_TOPIC, view, log_time_ns, stamp)
        if known is not None and self.corners is not None:
            box = self._box(known[0], pose.R, pose.t, stamp, ESTIMATE_RGBA, 2.0)
            if box is not None:
                self._write(BOX_TOPIC, box, log_time_ns, stamp)

    def _box(self, K, R, t_mm, stamp_ns: int, rgba, thickness: float):
        """The box at pose (R, t) as a LINE_LIST annotation (None when it is behind the camera)."""
        from foxglove_schemas_protobuf.Color_pb2 import Color
        from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
        from foxglove_schemas_protobuf.Point2_pb2 import Point2
        from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation

        from flightpose.measure.overlay import box_edges, project

        uv = project(self.corners, K, R, t_mm)
        if uv is None:
            return None
        points = [
            Point2(x=float(uv[k, 0]), y=float(uv[k, 1])) for edge in box_edges(self.corners) for k in edge
        ]
        r, g, b, a = rgba
        line = PointsAnnotation(
            timestamp=self._timestamp(stamp_ns),
            type=PointsAnnotation.Type.LINE_LIST,
            points=points,
            outline_color=Color(r=r, g=g, b=b, a=a),
            thickness=thickness,
        )
        return ImageAnnotations(points=[line])
