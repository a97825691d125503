"""The frames ``flightpose bench`` times: a BOP split's JPEG files (spread over the split, or in time
order as a camera's stream, with the indices where its sequences begin), or synthetic SwissCube-camera
frames of the model's own keypoint box made here with OpenCV; and their payloads as the service receives
them (JPEG as they are, or the raw pixels a camera link sends). Runtime only: numpy, OpenCV, the
protocol."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flightpose.core.intrinsics import SWISSCUBE_SENSOR
from flightpose.wire import protocol as P
from flightpose.wire.protocol import KNOWN_CAMERAS

CAMERA_ID = SWISSCUBE_SENSOR.name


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


def dataset_frames(root: str, split: str, n: int) -> list[tuple[bytes, np.ndarray]]:
    """``n`` frames spread evenly over a BOP split: (the image file's bytes, its K)."""
    from flightpose.bop.reader import BopDataset

    records = BopDataset(root).split(split)
    if not records:
        from flightpose.bop.layout import BopFormatError

        raise BopFormatError(Path(root) / f"{split}.txt", "images", "at least one image", "none")
    idx = np.unique(np.linspace(0, len(records) - 1, min(n, len(records))).round().astype(int))
    return [(Path(records[i].image_path).read_bytes(), np.asarray(records[i].K)) for i in idx]


def sequence_frames(root: str, split: str, n: int) -> list[tuple[bytes, np.ndarray]]:
    """The first ``n`` frames of a BOP split in time order (scene by scene, image id within one): the
    stream a camera sends, for ``--track``. A split with fewer frames gives what it has."""
    return stream_frames(root, split, n)[0]


def stream_frames(root: str, split: str, n: int) -> tuple[list[tuple[bytes, np.ndarray]], list[int]]:
    """``sequence_frames`` and the indices among them where a sequence (a scene) begins: a new camera
    stream, where the loop starts over (a target does not jump from one approach to the next)."""
    records = _stream_records(root, split, n)
    scenes = [scene for _, _, scene in records]
    starts = [i for i, scene in enumerate(scenes) if i == 0 or scene != scenes[i - 1]]
    return [(Path(path).read_bytes(), K) for path, K, _ in records], starts


def _stream_records(root: str, split: str, n: int) -> list[tuple[Path, np.ndarray, object]]:
    """(image path, K, scene) of the first ``n`` images of a split in time order."""
    from flightpose.bop.layout import BopFormatError
    from flightpose.bop.reader import BopDataset

    records = sorted(BopDataset(root).split(split), key=lambda r: (r.scene_id, r.image_id, r.gt_index))
    if not records:
        raise BopFormatError(Path(root) / f"{split}.txt", "images", "at least one image", "none")
    seen: dict[Path, tuple[np.ndarray, object]] = {}  # one frame per image, whatever its instances
    for rec in records:
        seen.setdefault(rec.image_path, (np.asarray(rec.K), rec.scene_id))
        if len(seen) == n:
            break
    return [(Path(path), K, scene) for path, (K, scene) in seen.items()]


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
ENCODINGS = ("jpeg", "bgr8", "mono8")


class Frame:
    """One frame as the service receives it: its header (parsed outside the clock, as the service's
    ``parse`` stage, which bench leaves out) and its payload bytes."""

    __slots__ = ("header", "payload")

    def __init__(self, header: P.FrameHeader, payload: bytes):
        self.header, self.payload = header, payload


def encode_frames(jpegs: list[tuple[bytes, np.ndarray]], encoding: str) -> list[tuple[Frame, np.ndarray]]:
    """The frames (JPEG bytes, K) as payloads of ``encoding``: JPEG as they are, raw bgr8 / mono8
    decoded once here, before the clock (a camera link sends pixels, not files)."""
    import cv2

    if encoding not in ENCODINGS:
        raise ValueError(f"encoding: expected one of {list(ENCODINGS)}, found {encoding!r}")
    out = []
    for i, (jpeg, K) in enumerate(jpegs):
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"frame {i}: expected a JPEG OpenCV can decode, found undecodable data")
        h, w = image.shape[:2]
        if encoding == "jpeg":
            payload = jpeg
        elif encoding == "bgr8":
            payload = image.tobytes()
        else:
            payload = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).tobytes()
        header = P.FrameHeader(
            protocol=P.PROTOCOL_VERSION,
            frame_id=i,
            stamp=P.Stamp(sec=i // 5, nanosec=(i % 5) * 200_000_000, base="sim"),
            width=w,
            height=h,
            encoding=encoding,
            K=np.asarray(K, np.float64).tolist(),
        )
        out.append((Frame(header, payload), np.asarray(K, np.float64)))
    return out
