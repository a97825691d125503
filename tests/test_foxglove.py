"""Recordings Foxglove opens (sim_link.foxglove): every channel of a recording read back through the
mcap reader and checked against its schema — the Foxglove view's protobuf messages decoded with the
schema stored in the file, the flightpose channels validated by the protocol's models — and the view's
geometry (the box on the image it belongs to, the calibration's pixel convention)."""

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from flightpose.measure import overlay
from flightpose.wire import protocol as P
from flightpose.wire.pose import pose_message
from sim_link import foxglove as F
from sim_link.recording import POSES_TOPIC, Recording, RecordingWriter, bop_frames

try:
    from tests.bop_fixture import write_bop_tree
except ImportError:  # tests/ is not a package: pytest puts it on sys.path itself
    from bop_fixture import write_bop_tree


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A BOP split as a recording with the service's poses (the truth moved 5 mm, one frame unanswered)."""
    root = tmp_path_factory.mktemp("bop")
    tree = write_bop_tree(root, n_scenes=2, frames_per_scene=3)
    frames, target = bop_frames(tree.root, "testing", 10.0, None, 1)
    path = root / "rec.mcap"
    with RecordingWriter(path, {"source": "test"}) as w:
        w.set_target(target)
        for k, f in enumerate(frames):
            w.add_frame(f)
            stamp = P.Stamp.model_validate(f.header["stamp"])
            if k == 0:
                body = P.PoseMessage(seq=k, frame_id=f.header["frame_id"], stamp=stamp, status="no_target")
            else:
                pose = pose_message(f.truth.R, f.truth.t_mm + [5.0, 0.0, 0.0])
                body = P.PoseMessage(seq=k, frame_id=f.header["frame_id"], stamp=stamp, status="ok", **pose)
            w.add_pose(P.pack(body), f.t_ns + 1_000_000)
    return path, frames, target


def _read(path):
    decoders = DecoderFactory()
    out = []
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            decoded = None
            if channel.message_encoding == "protobuf":
                decoded = decoders.decoder_for(channel.message_encoding, schema)(message.data)
            out.append((schema, channel, message, decoded))
    return out


def test_every_channel_holds_messages_of_its_schema(recording):
    path, frames, _ = recording
    by_topic: dict[str, list] = {}
    for schema, channel, message, decoded in _read(path):
        by_topic.setdefault(channel.topic, []).append((schema, message, decoded))
        if channel.message_encoding == "protobuf":
            assert schema.encoding == "protobuf"
            assert schema.name in F.VIEW_SCHEMAS[channel.topic], (channel.topic, schema.name)
            assert type(decoded).DESCRIPTOR.full_name == schema.name  # decoded with the file's schema
        else:
            assert channel.message_encoding == "msgpack" and schema.encoding == "jsonschema"
            body = P.unpack(message.data)
            if channel.topic == POSES_TOPIC:
                P.PoseMessage.model_validate(body)
            else:
                P.FrameHeader.model_validate(body["header"])
    n = len(frames)
    assert {t: len(v) for t, v in by_topic.items()} == {
        "/camera/frames": n,
        POSES_TOPIC: n,
        F.IMAGE_TOPIC: n,
        F.CALIBRATION_TOPIC: n,
        F.TRUTH_BOX_TOPIC: n,
        F.POSE_VIEW_TOPIC: n - 1,  # the unanswered frame has no pose
        F.BOX_TOPIC: n - 1,
    }
    assert {s.name for s, _, _ in by_topic[F.IMAGE_TOPIC]} == {"foxglove.CompressedImage"}


def test_boxes_lie_on_their_image_and_the_calibration_is_in_pixel_centres(recording):
    path, frames, target = recording
    rows = _read(path)
    stamps = {f.header["frame_id"]: P.Stamp.model_validate(f.header["stamp"]).to_ns() for f in frames}
    images = {d.timestamp.ToNanoseconds(): d for _, c, _, d in rows if c.topic == F.IMAGE_TOPIC}
    assert sorted(images) == sorted(stamps.values())
    corners = overlay.box_corners(target.vertices_mm)
    edges = overlay.box_edges(corners)
    for f in frames:
        ns = stamps[f.header["frame_id"]]
        (calib,) = [
            d for _, c, _, d in rows if c.topic == F.CALIBRATION_TOPIC and d.timestamp.ToNanoseconds() == ns
        ]
        K = f.intrinsics
        assert calib.K[2] == pytest.approx(K[0, 2] - 0.5) and calib.K[5] == pytest.approx(K[1, 2] - 0.5)
        assert calib.width == f.header["width"] and calib.height == f.header["height"]
        (truth,) = [
            d
            for _, c, _, d in rows
            if c.topic == F.TRUTH_BOX_TOPIC and d.points[0].timestamp.ToNanoseconds() == ns
        ]
        uv = overlay.project(corners, K, f.truth.R, f.truth.t_mm)
        got = np.array([[p.x, p.y] for p in truth.points[0].points])
        assert np.allclose(got, [uv[k] for e in edges for k in e])  # pixel-edge origin, as Foxglove's
    poses = [d for _, c, _, d in rows if c.topic == F.POSE_VIEW_TOPIC]
    boxes = {d.points[0].timestamp.ToNanoseconds() for _, c, _, d in rows if c.topic == F.BOX_TOPIC}
    assert boxes == {p.timestamp.ToNanoseconds() for p in poses} <= set(images)
    f = frames[1]
    (p,) = [p for p in poses if p.timestamp.ToNanoseconds() == stamps[f.header["frame_id"]]]
    assert p.pose.position.x == pytest.approx((f.truth.t_mm[0] + 5.0) * 1e-3)
    q = np.array([p.pose.orientation.w, p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z])
    from flightpose.core.geometry import quaternion_to_matrix

    assert np.allclose(quaternion_to_matrix(q), f.truth.R, atol=1e-9)


def test_replay_reads_a_recording_with_or_without_the_view(recording, tmp_path):
    path, frames, target = recording
    rec = Recording(path)
    assert [f.pixels for f in rec.frames()] == [f.pixels for f in frames]
    bare = tmp_path / "bare.mcap"
    with RecordingWriter(bare, view=False) as w:
        w.set_target(target)
        for f in frames:
            w.add_frame(f)
    assert {c.topic for _, c, _, _ in _read(bare)} == {"/camera/frames"}
    assert [f.pixels for f in Recording(bare).frames()] == [f.pixels for f in frames]
    assert bare.stat().st_size < 0.75 * path.stat().st_size


@pytest.mark.parametrize(
    "lens, model, D",
    [
        (None, "plumb_bob", [0.0] * 5),
        ({"model": "pinhole", "coefficients": []}, "plumb_bob", [0.0] * 5),
        (
            {"model": "plumb_bob", "coefficients": [-0.25, 0.1, 0.0, 0.0, 0.0]},
            "plumb_bob",
            [-0.25, 0.1, 0, 0, 0],
        ),
        ({"model": "plumb_bob", "coefficients": [0.1] * 8}, "rational_polynomial", [0.1] * 8),
        (
            {"model": "fisheye", "coefficients": [-0.05, 0.01, 0.0, 0.0]},
            "kannala_brandt",
            [-0.05, 0.01, 0, 0],
        ),
    ],
)
def test_the_calibration_carries_the_frames_lens(tmp_path, lens, model, D):
    from mcap.writer import Writer

    header = {
        "width": 4,
        "height": 2,
        "encoding": "mono16",
        "frame_id": 1,
        **({"distortion": lens} if lens else {}),
    }
    path = tmp_path / "view.mcap"
    with open(path, "wb") as fh:
        writer = Writer(fh)
        writer.start()
        K = np.array([[100.0, 0, 2.0], [0, 100.0, 1.0], [0, 0, 1]])
        F.FoxgloveView(writer).frame(header, np.arange(8, dtype="<u2").tobytes(), K, None, 1_000)
        writer.finish()
    rows = {c.topic: d for _, c, _, d in _read(path)}
    image, calib = rows[F.IMAGE_TOPIC], rows[F.CALIBRATION_TOPIC]
    assert image.step == 8 and image.encoding == "mono16"  # two bytes a sample
    assert calib.distortion_model == model and list(calib.D) == pytest.approx(D)
