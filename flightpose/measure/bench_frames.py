"""The frames ``flightpose bench`` times: the flight scene shipped in the package (``SCENE``: a rendered
approach, a one-sequence BOP set) or a BOP split's JPEG files, spread over the split or in time order as
a camera's stream (``stream``: the indices where its sequences begin, each frame's capture stamp on the
stream's own clock, the set's frame rate), with the ground truth the answers are scored against
(``Truth``, ``add_accuracy``: ADD-0.1d); the synthetic keypoint-box frames of ``scripts/soak.py``; and
the payloads as the service receives them (JPEG as they are, or the raw pixels a camera link sends), a
lens's frames with its distortion in the header, and the image the service makes of one
(``frame_image``: decoded, remapped to the pinhole camera with its K). Runtime only: numpy, OpenCV, the
BOP reader, the protocol."""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from flightpose.core.distortion import PINHOLE
from flightpose.core.intrinsics import SWISSCUBE_SENSOR
from flightpose.core.tone import DEFAULT_RESPONSE_GAMMA
from flightpose.core.undistort import undistort_image
from flightpose.wire import protocol as P
from flightpose.wire.pixels import decode_pixels
from flightpose.wire.protocol import KNOWN_CAMERAS

CAMERA_ID = SWISSCUBE_SENSOR.name
#: The flight scene ``flightpose bench`` plays without ``--data``: a rendered approach with its ground
#: truth, written by ``python -m sim_link.bench_scene --out flightpose/measure/scene`` (package data).
SCENE = Path(__file__).resolve().parent / "scene"
#: The split of ``SCENE`` (its only one).
SCENE_SPLIT = "testing"


class Truth(NamedTuple):
    """What a run's answers are scored against: each frame's true pose (R, t in mm), the target's model
    points (``metrics.sample_vertices``: 1,000 vertices, seed 0, as ``flightpose eval``) and diameter."""

    poses: list[tuple[np.ndarray, np.ndarray]]
    points: np.ndarray
    diameter_mm: float


class Stream(NamedTuple):
    """Frames in the order bench sends them: (payload, K, lens) triples (after ``encode_frames``: (Frame,
    K) pairs, the lens in the header), the indices where a sequence (a new camera stream) begins, each
    frame's capture stamp (s, the stream's own clock: ``image_id / rate``),
    the camera's frame rate (Hz), and the ground truth (None where the set has no mesh). ``periodic``:
    the last frame's successor is the first (``forth_and_back``), so a cycled stream goes on — its
    stamps shifted by the span of a pass — rather than starting over."""

    frames: list
    starts: list[int]
    stamps: list[float]
    rate_hz: float
    truth: Truth | None
    periodic: bool = False


def forth_and_back(s: Stream) -> Stream:
    """One sequence played forwards then backwards (frames 0 … n−1, n−2 … 1): a closed path, so a cycle
    of it is one continuous stream at the camera's rate — one acquisition a run, as a flight approach,
    where cycling the sequence from its start makes every n-th frame an acquisition (for the 40-frame
    flight scene 2.5 % of the frames: their p99)."""
    if len(s.starts) != 1 or len(s.frames) < 3:
        raise ValueError(
            f"forth_and_back: expected one sequence of at least 3 frames, found {len(s.starts)} "
            f"sequences of {len(s.frames)} frames in all"
        )
    order = [*range(len(s.frames)), *range(len(s.frames) - 2, 0, -1)]
    period = 1.0 / s.rate_hz
    truth = s.truth._replace(poses=[s.truth.poses[k] for k in order]) if s.truth is not None else None
    stamps = [s.stamps[0] + k * period for k in range(len(order))]
    return Stream([s.frames[k] for k in order], [0], stamps, s.rate_hz, truth, periodic=True)


def scene_description(root: str | Path = SCENE) -> str:
    """One line on the shipped flight scene from its ``.synth/config.json`` (how it was rendered)."""
    config = json.loads((Path(root) / ".synth" / "config.json").read_text())
    near, far = config["depth_range_d"]
    motion = f", {config['motion']}" if config.get("motion") else ""
    return (
        f"the flight scene (a {config['size']}² SwissCube camera at {config['frame_rate_hz']:g} Hz, the "
        f"target approaching from {far:g} to {near:g} diameters{motion}; {config['generator']})"
    )


def _box_faces() -> list[list[int]]:
    """The 6 faces of a geometry.bbox_corners box (index 4*bx + 2*by + bz), corners in cyclic order."""
    faces = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        for side in (0, 1):
            quad = []
            for bu, bv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                b = [0, 0, 0]
                b[axis], b[u], b[v] = side, bu, bv
                quad.append(4 * b[0] + 2 * b[1] + b[2])
            faces.append(quad)
    return faces


def dataset_frames(root: str, split: str, n: int) -> list[tuple]:
    """``n`` frames spread evenly over a BOP split: (the image file's bytes, its K, its lens)."""
    return spread(root, split, n).frames


def spread(root: str, split: str, n: int) -> Stream:
    """``n`` frames spread evenly over a BOP split (each its own stream, stamped by the set's rate)."""
    from flightpose.bop.layout import recorded_frame_rate_hz
    from flightpose.bop.reader import BopDataset

    dataset = BopDataset(root)
    records = dataset.split(split)
    if not records:
        from flightpose.bop.layout import BopFormatError

        raise BopFormatError(Path(root) / f"{split}.txt", "images", "at least one image", "none")
    idx = np.unique(np.linspace(0, len(records) - 1, min(n, len(records))).round().astype(int))
    picked = [records[i] for i in idx]
    hz = recorded_frame_rate_hz(root)
    frames = [_file_frame(r) for r in picked]
    return Stream(frames, [0], [k / hz for k in range(len(picked))], hz, _truth(dataset, picked))


def sequence_frames(root: str, split: str, n: int) -> list[tuple]:
    """The first ``n`` frames of a BOP split in time order (scene by scene, image id within one): the
    stream a camera sends, for ``--track``: (bytes, K, lens). A split with fewer frames gives what it
    has."""
    return stream(root, split, n).frames


def stream_frames(root: str, split: str, n: int) -> tuple[list[tuple], list[int]]:
    """``sequence_frames`` and the indices among them where a sequence (a scene) begins."""
    s = stream(root, split, n)
    return s.frames, s.starts


def stream(root: str, split: str, n: int) -> Stream:
    """The first ``n`` frames of a BOP split in time order as a camera's stream: (JPEG bytes, K, lens),
    the indices where a sequence (a scene) begins — a new camera stream, where the loop starts over (a
    target does not jump from one approach to the next) —, each frame's capture stamp (the reader's
    image id over the set's recorded frame rate, ``flightpose eval --track``'s stamps), the rate and
    the ground truth."""
    from flightpose.bop.layout import recorded_frame_rate_hz
    from flightpose.bop.reader import BopDataset
    from flightpose.measure.scoring import frame_stamp

    dataset = BopDataset(root)
    records = _stream_records(dataset, split, n)
    scenes = [rec.scene_id for rec in records]
    starts = [i for i, scene in enumerate(scenes) if i == 0 or scene != scenes[i - 1]]
    hz = recorded_frame_rate_hz(root)
    frames = [_file_frame(rec) for rec in records]
    stamps = [frame_stamp(rec, hz) for rec in records]
    return Stream(frames, starts, stamps, hz, _truth(dataset, records))


def _file_frame(rec) -> tuple:
    """A record's frame as a camera sends it: its file's bytes, its K and its lens (the service remaps a
    lens's frame to the pinhole camera with that K, as ``frame_image`` does)."""
    return Path(rec.image_path).read_bytes(), np.asarray(rec.K), rec.distortion


def _stream_records(dataset, split: str, n: int) -> list:
    """The reader's record of each of the first ``n`` images of a split in time order (its first
    instance where an image shows several)."""
    from flightpose.bop.layout import BopFormatError

    records = sorted(dataset.split(split), key=lambda r: (r.scene_id, r.image_id, r.gt_index))
    if not records:
        raise BopFormatError(dataset.list_file(split), "images", "at least one image", "none")
    seen: dict[Path, object] = {}  # one frame per image, whatever its instances
    for rec in records:
        seen.setdefault(rec.image_path, rec)
        if len(seen) == n:
            break
    return list(seen.values())


def _truth(dataset, records: list) -> Truth | None:
    """The records' true poses with their target's model points and diameter; None where the set
    has no mesh or models_info for it (nothing to score ADD with)."""
    from flightpose.bop.layout import BopFormatError, BopMissingFileError
    from flightpose.measure.metrics import sample_vertices

    obj_id = records[0].obj_id
    try:
        points = sample_vertices(dataset.load_mesh(obj_id).vertices, 1000, 0)
        diameter = dataset.diameter(obj_id)
    except (BopFormatError, BopMissingFileError, OSError, ValueError):
        return None
    poses = [(np.asarray(r.R, np.float64), np.asarray(r.t_mm, np.float64)) for r in records]
    return Truth(poses, points, float(diameter))


def add_accuracy(answers: list[tuple[int, object]], truth: Truth) -> dict[str, float | int]:
    """ADD-0.1d of ``answers`` (frame index into ``truth.poses``, PoseEstimate), as ``flightpose eval``
    scores a frame: a frame whose answer is not an ``ok`` pose fails; ``predicted`` answers (the
    filter's prediction on a frame that supports no pose) are scored on their own as well."""
    from flightpose.measure.metrics import add

    def within(k: int, estimate) -> bool:
        R, t = truth.poses[k]
        return add(estimate.R, estimate.t, R, t, truth.points) <= 0.1 * truth.diameter_mm

    ok = [within(k, e) for k, e in answers if e.status == "ok"]
    predicted = [within(k, e) for k, e in answers if e.status == "predicted"]
    n = len(answers)
    return {
        "frames": n,
        "ok_frames": len(ok),
        "add_0.1d_pct": 100.0 * sum(ok) / n if n else None,
        "predicted_frames": len(predicted),
        "predicted_add_0.1d_pct": 100.0 * sum(predicted) / len(predicted) if predicted else None,
    }


def synthetic_frames(
    keypoints_mm: np.ndarray, n: int = 8, seed: int = 0, quality: int = 90
) -> tuple[list[bytes], np.ndarray]:
    """``n`` JPEG frames of the SwissCube camera showing the box of ``keypoints_mm`` (flat-shaded
    faces over a dark, noisy sky) at ranges 1.5 … 9 diameters; returns (jpeg bytes, K)."""
    import cv2

    from flightpose.core.camera import project
    from flightpose.core.geometry import random_rotation

    K_list, w, h = KNOWN_CAMERAS[CAMERA_ID]
    K = np.asarray(K_list, np.float64)
    kp = np.asarray(keypoints_mm, np.float64)
    diameter = float(np.linalg.norm(kp.max(0) - kp.min(0)))
    rng = np.random.default_rng(seed)
    shades = rng.integers(60, 230, size=(6, 3))
    out = []
    for i, d in enumerate(np.linspace(1.5, 9.0, n)):
        R = random_rotation(rng)
        z = d * diameter
        t = np.array([rng.uniform(-0.15, 0.15) * z, rng.uniform(-0.15, 0.15) * z, z])
        img = rng.normal(10.0, 3.0, (h, w, 3)).clip(0, 255).astype(np.uint8)
        uv = project(kp, R, t, K)
        depth = (kp @ R.T + t)[:, 2]
        faces = _box_faces()
        for f in sorted(range(6), key=lambda k: -depth[faces[k]].mean()):  # painter's algorithm
            poly = np.round(uv[faces[f]] * 16).astype(np.int32)
            cv2.fillConvexPoly(img, poly, tuple(int(c) for c in shades[f]), cv2.LINE_AA, shift=4)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError(f"frame {i}: JPEG encoding failed")
        out.append(buf.tobytes())
    return out, K


#: Frame encodings bench can send: the file's own JPEG bytes, or the raw pixels a camera link delivers.
ENCODINGS = ("jpeg", "bgr8", "mono8", "mono16")
#: the bits of the raw sensor bench's mono16 frames stand for (its linear counts, from the 8-bit grey)
MONO16_BITS = 12


class Frame:
    """One frame as the service receives it: its header (parsed outside the clock, as the service's
    ``parse`` stage, which bench leaves out) and its payload bytes."""

    __slots__ = ("header", "payload")

    def __init__(self, header: P.FrameHeader, payload: bytes):
        self.header, self.payload = header, payload


def encode_frames(jpegs: list[tuple], encoding: str) -> list[tuple[Frame, np.ndarray]]:
    """The frames (JPEG bytes, K[, lens]) as payloads of ``encoding``: JPEG as they are, raw bgr8 / mono8
    decoded once here, before the clock (a camera link sends pixels, not files); mono16 the grey frame's
    linear counts of a 12-bit raw sensor (the camera response undone, ``bit_depth`` 12); a lens with distortion
    goes in the header (``distortion``), its pixels as they are, for the service to remap."""
    import cv2

    if encoding not in ENCODINGS:
        raise ValueError(f"encoding: expected one of {list(ENCODINGS)}, found {encoding!r}")
    out = []
    for i, (jpeg, K, *lens) in enumerate(jpegs):
        lens = lens[0] if lens else PINHOLE
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"frame {i}: expected a JPEG OpenCV can decode, found undecodable data")
        h, w = image.shape[:2]
        if encoding == "jpeg":
            payload = jpeg
        elif encoding == "bgr8":
            payload = image.tobytes()
        elif encoding == "mono8":
            payload = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).tobytes()
        else:
            grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float64) / 255.0
            top = (1 << MONO16_BITS) - 1
            payload = np.round(top * grey**DEFAULT_RESPONSE_GAMMA).astype("<u2").tobytes()
        header = P.FrameHeader(
            protocol=P.PROTOCOL_VERSION,
            frame_id=i,
            stamp=P.Stamp(sec=i // 5, nanosec=(i % 5) * 200_000_000, base="sim"),
            width=w,
            height=h,
            encoding=encoding,
            K=np.asarray(K, np.float64).tolist(),
            distortion=None if lens.is_pinhole else lens.as_dict(),
            bit_depth=MONO16_BITS if encoding == "mono16" else None,
        )
        out.append((Frame(header, payload), np.asarray(K, np.float64)))
    return out


def frame_image(frame: Frame, modes, grey: bool = False) -> np.ndarray:
    """The image the service makes of ``frame`` (its decode stage): the payload decoded (``modes``: the
    artifact's input modes; ``grey``: a colour JPEG straight to grey) and, where the header carries a lens
    with distortion, remapped to the pinhole camera with its K (``flightpose.core.undistort``)."""
    header = frame.header
    image = decode_pixels(header, frame.payload, modes, grey=grey)
    return undistort_image(image, header.intrinsics, header.lens)


def release_offsets(stamps: list[float], starts: list[int], period_s: float) -> tuple[list[float], float]:
    """When each frame of a stream is due, in seconds after the first (``replay --rate 1``): within a
    sequence its capture stamp less the sequence's first, each sequence one frame period after the
    last one's final frame; and the span of one pass (the last offset plus a period), by which a
    cycled stream's next pass is shifted."""
    offsets, base, first = [], 0.0, stamps[0]
    begins = set(starts)
    for k, stamp in enumerate(stamps):
        if k in begins and k > 0:
            base, first = offsets[-1] + period_s, stamp
        offsets.append(base + stamp - first)
    return offsets, offsets[-1] + period_s
