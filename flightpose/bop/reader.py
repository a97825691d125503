"""The BOP format's reader, as SwissCube ships it (docs/method.md, "SwissCube data layout").

:class:`BopDataset` reads a dataset root: the split list files, the scene files they point into
(scene_gt.json, scene_camera.json, scene_gt_info.json: the loaders below), the masks, models_info.json
and the mesh. The reader follows the list files, so a tree that places its scenes elsewhere reads the
same.

The layout itself (the file names, BopFormatError) is :mod:`flightpose.bop.layout`, the PLY mesh reader
:mod:`flightpose.bop.ply`; a user of those names imports them from there.

Every malformed file raises BopFormatError (a ValueError) naming the file, the entry and what was
expected against what was found. numpy + OpenCV only (the flight image has nothing else).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from flightpose.bop.layout import (
    IMAGE_DIRS,
    BopFormatError,
    BopMissingFileError,
    bbox_corners_path,
    list_file_path,
    mask_visib_path,
    model_ply_path,
    models_dir,
    models_info_path,
    scene_camera_path,
    scene_dir_of,
    scene_gt_info_path,
    scene_gt_path,
)
from flightpose.bop.ply import PlyMesh, load_ply
from flightpose.core.distortion import PINHOLE, Distortion
from flightpose.core.geometry import NUM_KEYPOINTS
from flightpose.core.tone import DEFAULT_RESPONSE_GAMMA, wide_to_8bit

# --------------------------------------------------------------------------------------------- JSON


def _load_json(path: Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise BopMissingFileError(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise BopFormatError(path, f"line {exc.lineno} column {exc.colno}", "valid JSON", exc.msg) from None
    except UnicodeDecodeError as exc:
        raise BopFormatError(path, f"byte {exc.start}", "UTF-8 text", "undecodable bytes") from None


def _image_keyed(path: Path, data: Any) -> dict[int, Any]:
    """A per-image JSON object; keys "12" and "000012" both mean image 12."""
    if not isinstance(data, dict):
        raise BopFormatError(path, "top level", "an object keyed by image id", type(data).__name__)
    out: dict[int, Any] = {}
    for key, value in data.items():
        if not re.fullmatch(r"\d+", key):
            raise BopFormatError(path, f"key {key!r}", 'an integer image id such as "12" or "000012"', key)
        image_id = int(key)
        if image_id in out:
            raise BopFormatError(path, f"key {key!r}", f"one entry per image id {image_id}", "a duplicate")
        out[image_id] = value
    return out


def _float_array(path: Path, entry: str, value: Any, n: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise BopFormatError(path, entry, f"{n} numbers", value) from None
    if arr.shape != (n,):
        raise BopFormatError(path, entry, f"{n} numbers", f"shape {arr.shape}" if arr.ndim else value)
    if not np.all(np.isfinite(arr)):
        raise BopFormatError(path, entry, f"{n} finite numbers", value)
    return arr


def _int_field(path: Path, entry: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
        raise BopFormatError(path, entry, "an integer", value)
    return int(value)


@dataclass(frozen=True)
class GtInstance:
    """One entry of scene_gt.json: model-to-camera pose (X_cam = R X_model + t), t in mm."""

    obj_id: int
    R: np.ndarray = field(repr=False)
    t_mm: np.ndarray


def load_scene_gt(path: str | Path) -> dict[int, list[GtInstance]]:
    """scene_gt.json: {image_id: [{cam_R_m2c: 9 floats row-major, cam_t_m2c: 3 floats mm, obj_id}]}."""
    path = Path(path)
    out: dict[int, list[GtInstance]] = {}
    for image_id, entries in _image_keyed(path, _load_json(path)).items():
        if not isinstance(entries, list):
            raise BopFormatError(
                path, f"image {image_id}", "a list of ground-truth objects", type(entries).__name__
            )
        instances = []
        for g, e in enumerate(entries):
            where = f"image {image_id} object {g}"
            if not isinstance(e, dict):
                raise BopFormatError(path, where, "an object", type(e).__name__)
            for k in ("cam_R_m2c", "cam_t_m2c", "obj_id"):
                if k not in e:
                    raise BopFormatError(path, f"{where} {k}", f"key {k!r}", f"keys {sorted(e)}")
            R = _float_array(path, f"{where} cam_R_m2c", e["cam_R_m2c"], 9).reshape(3, 3)
            t = _float_array(path, f"{where} cam_t_m2c", e["cam_t_m2c"], 3)
            if abs(np.linalg.det(R) - 1.0) > 1e-2 or np.abs(R @ R.T - np.eye(3)).max() > 1e-2:
                raise BopFormatError(
                    path,
                    f"{where} cam_R_m2c",
                    "a rotation matrix (R Rᵀ = I, det 1)",
                    f"det {np.linalg.det(R):.4f}",
                )
            instances.append(GtInstance(_int_field(path, f"{where} obj_id", e["obj_id"]), R, t))
        out[image_id] = instances
    return out


def read_image(
    path: str | Path, bit_depth: int = 8, grey: bool = False, response_gamma: float = DEFAULT_RESPONSE_GAMMA
) -> np.ndarray | None:
    """A frame file as the pipeline reads it: uint8, BGR (``grey``: one channel); a raw sensor's 16-bit PNG
    (``bit_depth`` over 8: scene_camera.json's ``cam_bit_depth``) put on the camera response
    (``flightpose.core.tone.wide_to_8bit``), as the service does with mono16; None when OpenCV cannot read
    it (``cv2.imread``'s answer)."""
    import cv2

    if int(bit_depth) <= 8:
        return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    samples = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if samples is None:
        return None
    if samples.dtype != np.uint16:
        raise BopFormatError(path, "image", f"a 16-bit PNG (cam_bit_depth {bit_depth})", str(samples.dtype))
    image = wide_to_8bit(samples, int(bit_depth), response_gamma)
    if image.ndim == 3 and grey:
        return cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
    if image.ndim == 2 and not grey:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return image


@dataclass(frozen=True)
class CameraInfo:
    K: np.ndarray
    depth_scale: float | None = None
    distortion: Distortion = PINHOLE  # the lens's; K is its pinhole part
    bit_depth: int = 8  # a mono raw sensor's 16-bit PNG frames hold this many bits (cam_bit_depth)


def _distortion(path: Path, image_id: int, e: dict) -> Distortion:
    """An entry's lens: ``cam_model`` (pinhole, plumb_bob, fisheye) and ``cam_dist`` (its coefficients in
    OpenCV's order); neither: pinhole; ``cam_dist`` alone: plumb_bob, the model of OpenCV's calibration."""
    model, dist = e.get("cam_model"), e.get("cam_dist")
    if model is None and dist is None:
        return PINHOLE
    if dist is not None and not isinstance(dist, list):
        raise BopFormatError(path, f"image {image_id} cam_dist", "a list of numbers", dist)
    try:
        return Distortion("plumb_bob" if model is None else model, tuple(dist or ()))
    except ValueError as exc:  # "field: expected …, found …"
        field, _, text = str(exc).partition(": expected ")
        expected, _, found = text.partition(", found ")
        key = "cam_model" if field == "model" else "cam_dist"
        raise BopFormatError(path, f"image {image_id} {key}", expected, found) from None


def _bit_depth(path: Path, image_id: int, e: dict) -> int:
    """An entry's ``cam_bit_depth``: the significant bits of a raw sensor's 16-bit frames (9–16; absent: 8,
    an 8-bit frame)."""
    bits = e.get("cam_bit_depth", 8)
    if isinstance(bits, bool) or not isinstance(bits, int) or not 8 <= bits <= 16:
        raise BopFormatError(path, f"image {image_id} cam_bit_depth", "an integer from 8 to 16", bits)
    return bits


def load_scene_camera(path: str | Path) -> dict[int, CameraInfo]:
    """scene_camera.json: {image_id: {cam_K: 9 floats row-major, depth_scale?, cam_model?, cam_dist?,
    cam_bit_depth?}} (the lens: :func:`_distortion`; the sensor's bits: :func:`_bit_depth`)."""
    path = Path(path)
    out: dict[int, CameraInfo] = {}
    for image_id, e in _image_keyed(path, _load_json(path)).items():
        if not isinstance(e, dict) or "cam_K" not in e:
            raise BopFormatError(
                path,
                f"image {image_id}",
                "an object with key 'cam_K'",
                sorted(e) if isinstance(e, dict) else type(e).__name__,
            )
        K = _float_array(path, f"image {image_id} cam_K", e["cam_K"], 9).reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
            raise BopFormatError(
                path, f"image {image_id} cam_K", "fx, fy > 0 and last row (0, 0, 1)", K.ravel().tolist()
            )
        ds = e.get("depth_scale")
        out[image_id] = CameraInfo(
            K,
            None if ds is None else float(ds),
            _distortion(path, image_id, e),
            _bit_depth(path, image_id, e),
        )
    return out


@dataclass(frozen=True)
class VisibInfo:
    """One entry of scene_gt_info.json (bbox as x, y, w, h in pixels)."""

    bbox_obj: tuple[int, int, int, int] | None
    bbox_visib: tuple[int, int, int, int] | None
    px_count_all: int | None
    px_count_visib: int | None
    visib_fract: float | None


def load_scene_gt_info(path: str | Path) -> dict[int, list[VisibInfo]]:
    """scene_gt_info.json: {image_id: [{bbox_obj, bbox_visib, px_count_all, px_count_visib, visib_fract}]}.

    Bounding boxes are (x, y, w, h) pixels; other keys (px_count_valid, ...) are ignored.
    """
    path = Path(path)
    out: dict[int, list[VisibInfo]] = {}
    for image_id, entries in _image_keyed(path, _load_json(path)).items():
        if not isinstance(entries, list):
            raise BopFormatError(
                path, f"image {image_id}", "a list of per-object entries", type(entries).__name__
            )
        infos = []
        for g, e in enumerate(entries):
            where = f"image {image_id} object {g}"
            if not isinstance(e, dict):
                raise BopFormatError(path, where, "an object", type(e).__name__)

            bbox = {
                key: None
                if key not in e
                else tuple(int(v) for v in _float_array(path, f"{where} {key}", e[key], 4))
                for key in ("bbox_obj", "bbox_visib")
            }
            count = {
                key: None if key not in e else _int_field(path, f"{where} {key}", e[key])
                for key in ("px_count_all", "px_count_visib")
            }
            vf = e.get("visib_fract")
            if vf is not None and (
                isinstance(vf, bool) or not isinstance(vf, (int, float)) or not 0 <= vf <= 1
            ):
                raise BopFormatError(path, f"{where} visib_fract", "a number in [0, 1]", vf)
            infos.append(
                VisibInfo(
                    bbox["bbox_obj"],
                    bbox["bbox_visib"],
                    count["px_count_all"],
                    count["px_count_visib"],
                    None if vf is None else float(vf),
                )
            )
        out[image_id] = infos
    return out


@dataclass(frozen=True)
class ModelInfo:
    """One entry of models_info.json (mm)."""

    obj_id: int
    diameter: float
    min_xyz: np.ndarray | None
    size_xyz: np.ndarray | None
    raw: dict = field(repr=False)


def load_models_info(path: str | Path) -> dict[int, ModelInfo]:
    """models_info.json: {obj_id: {diameter, min_x, min_y, min_z, size_x, size_y, size_z, symmetries_*}}."""
    path = Path(path)
    out: dict[int, ModelInfo] = {}
    data = _load_json(path)
    if not isinstance(data, dict):
        raise BopFormatError(path, "top level", "an object keyed by obj_id", type(data).__name__)
    for key, e in data.items():
        if not re.fullmatch(r"\d+", key):
            raise BopFormatError(path, f"key {key!r}", "an integer obj_id", key)
        if not isinstance(e, dict):
            raise BopFormatError(path, f"obj {key}", "an object", type(e).__name__)
        d = e.get("diameter")
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not np.isfinite(d) or d <= 0:
            raise BopFormatError(path, f"obj {key} diameter", "a positive number (mm)", d)
        axes = "xyz"
        mins = [e.get(f"min_{a}") for a in axes]
        sizes = [e.get(f"size_{a}") for a in axes]
        min_xyz = None if any(v is None for v in mins) else _float_array(path, f"obj {key} min_xyz", mins, 3)
        size_xyz = (
            None if any(v is None for v in sizes) else _float_array(path, f"obj {key} size_xyz", sizes, 3)
        )
        out[int(key)] = ModelInfo(int(key), float(d), min_xyz, size_xyz, e)
    return out


def load_bbox_corners(path: str | Path) -> list[np.ndarray]:
    """swisscube_bbox.json: one list of 8 corners (x, y, z in mm) per mesh, meshes in sorted file order.

    A single (8, 3) list (one object) is accepted too. Returns a list of (8, 3) float64 arrays.
    Note: the file keeps its own corner order (the authors wrote trimesh's); geometry.bbox_corners
    computes the runtime's order from the mesh.
    """
    path = Path(path)
    data = _load_json(path)
    try:
        arr = np.asarray(data, dtype=np.float64)
    except (TypeError, ValueError):
        raise BopFormatError(
            path, "top level", "a list of 8x3 corner lists", "a ragged or non-numeric list"
        ) from None
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (NUM_KEYPOINTS, 3) or arr.shape[0] == 0:
        raise BopFormatError(
            path, "top level", f"shape (n_objects, {NUM_KEYPOINTS}, 3)", f"shape {np.shape(data)}"
        )
    if not np.all(np.isfinite(arr)):
        raise BopFormatError(path, "top level", "finite corner coordinates", "NaN or infinity")
    return [a for a in arr]


# ------------------------------------------------------------------------------------------ dataset


def load_mask(path: str | Path) -> np.ndarray:
    """A mask_visib PNG as a bool (H, W) array (True where visible: value > 127, BOP writes 255)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise BopMissingFileError(path)
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise BopFormatError(path, "image", "a PNG OpenCV can decode", "undecodable data")
    if mask.ndim != 2:
        raise BopFormatError(path, "image", "a single-channel mask", f"shape {mask.shape}")
    return mask > 127


@dataclass(frozen=True)
class FrameRecord:
    """One ground-truth object in one image of a split."""

    image_path: Path
    mask_path: Path
    K: np.ndarray = field(repr=False)
    R: np.ndarray = field(repr=False)
    t_mm: np.ndarray
    obj_id: int
    scene_id: str  # scene directory relative to the dataset root, e.g. "seq_000000/000000"
    image_id: int  # frame number in the scene (key of scene_gt.json)
    gt_index: int  # index of the object in scene_gt.json[image_id]
    visib: VisibInfo | None = None
    distortion: Distortion = PINHOLE  # the lens the image was taken through (K is its pinhole part)
    bit_depth: int = 8  # over 8: the image is a raw sensor's 16-bit PNG of this many bits

    @property
    def depth_mm(self) -> float:
        return float(self.t_mm[2])

    def load_mask(self) -> np.ndarray:
        return load_mask(self.mask_path)


@dataclass(frozen=True)
class ImageRecord:
    """One listed image with all its ground-truth objects; ``objects`` is empty in a target-free frame
    (scene_gt.json entry ``[]``), which ``BopDataset.split`` (one record per object) does not yield."""

    image_path: Path
    K: np.ndarray = field(repr=False)
    scene_id: str
    image_id: int
    objects: tuple[GtInstance, ...] = ()
    distortion: Distortion = PINHOLE  # the lens the image was taken through (K is its pinhole part)
    bit_depth: int = 8  # over 8: the image is a raw sensor's 16-bit PNG of this many bits


class BopDataset:
    """A BOP dataset root. `split(name)` parses the list file and the scene files it points into."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise BopMissingFileError(self.root, "dataset root")
        self._scenes: dict[Path, tuple] = {}

    @property
    def models_dir(self) -> Path:
        return models_dir(self.root)

    def model_path(self, obj_id: int = 1) -> Path:
        return model_ply_path(self.root, obj_id)

    def load_mesh(self, obj_id: int = 1) -> PlyMesh:
        return load_ply(self.model_path(obj_id))

    @cached_property
    def models_info(self) -> dict[int, ModelInfo]:
        return load_models_info(models_info_path(self.root))

    def diameter(self, obj_id: int = 1) -> float:
        info = self.models_info
        if obj_id not in info:
            raise BopFormatError(
                models_info_path(self.root), f"obj {obj_id}", "an entry", f"obj_ids {sorted(info)}"
            )
        return info[obj_id].diameter

    def bbox_corners(self) -> list[np.ndarray]:
        return load_bbox_corners(bbox_corners_path(self.root))

    def list_file(self, split: str) -> Path:
        return list_file_path(self.root, split)

    def image_paths(self, split: str) -> list[Path]:
        """Image paths of a split list file, resolved relative to the list file's directory."""
        return [p for p, _ in self._list_entries(split)]

    def _list_entries(self, split: str) -> list[tuple[Path, int]]:
        path = self.list_file(split)
        if not path.is_file():
            raise BopMissingFileError(path, f"split {split!r}")
        out = []
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            line = line.strip()
            if line and not line.startswith("#"):
                out.append((path.parent / line, n))
        return out

    def _scene(self, scene_dir: Path):
        if scene_dir not in self._scenes:
            gt = load_scene_gt(scene_gt_path(scene_dir))
            cam = load_scene_camera(scene_camera_path(scene_dir))
            info_path = scene_gt_info_path(scene_dir)
            info = load_scene_gt_info(info_path) if info_path.is_file() else {}
            self._scenes[scene_dir] = (gt, cam, info)
        return self._scenes[scene_dir]

    def _listed(self, list_path: Path, image_path: Path, line_no: int):
        """A list file's entry checked against the scene files: (scene_dir, scene_id, image_id,
        (scene_gt, scene_camera, scene_gt_info)); a malformed or dangling entry raises, naming it."""
        where = f"line {line_no}"
        if not re.fullmatch(r"\d+", image_path.stem) or image_path.parent.name not in IMAGE_DIRS:
            raise BopFormatError(list_path, where, "a path like SCENE/rgb/NNNNNN.jpg", str(image_path))
        if not image_path.is_file():
            raise BopFormatError(list_path, where, "an existing image file", f"missing {image_path}")
        scene_dir = scene_dir_of(image_path)
        image_id = int(image_path.stem)
        tables = self._scene(scene_dir)
        for file, table in ((scene_gt_path(scene_dir), tables[0]), (scene_camera_path(scene_dir), tables[1])):
            if image_id not in table:
                raise BopFormatError(
                    file,
                    f"image {image_id}",
                    f"an entry (listed in {list_path.name} {where})",
                    "none",
                )
        try:
            scene_id = scene_dir.relative_to(self.root).as_posix()
        except ValueError:
            scene_id = scene_dir.as_posix()
        return scene_dir, scene_id, image_id, tables

    def split(self, name: str = "testing", obj_id: int | None = None) -> list[FrameRecord]:
        """One FrameRecord per ground-truth object of each listed image (optionally of one obj_id)."""
        list_path = self.list_file(name)
        records: list[FrameRecord] = []
        for image_path, line_no in self._list_entries(name):
            scene_dir, scene_id, image_id, (gt, cam, info) = self._listed(list_path, image_path, line_no)
            infos = info.get(image_id)
            if infos is not None and len(infos) != len(gt[image_id]):
                raise BopFormatError(
                    scene_gt_info_path(scene_dir),
                    f"image {image_id}",
                    f"{len(gt[image_id])} entries (as scene_gt.json)",
                    len(infos),
                )
            for g, inst in enumerate(gt[image_id]):
                if obj_id is not None and inst.obj_id != obj_id:
                    continue
                records.append(
                    FrameRecord(
                        image_path=image_path,
                        mask_path=mask_visib_path(scene_dir, image_id, g),
                        K=cam[image_id].K,
                        R=inst.R,
                        t_mm=inst.t_mm,
                        obj_id=inst.obj_id,
                        scene_id=scene_id,
                        image_id=image_id,
                        gt_index=g,
                        visib=None if infos is None else infos[g],
                        distortion=cam[image_id].distortion,
                        bit_depth=cam[image_id].bit_depth,
                    )
                )
        return records

    def images(self, name: str = "testing") -> list[ImageRecord]:
        """One ImageRecord per listed image, with or without objects (target-free sets)."""
        list_path = self.list_file(name)
        out: list[ImageRecord] = []
        for image_path, line_no in self._list_entries(name):
            _scene_dir, scene_id, image_id, (gt, cam, _info) = self._listed(list_path, image_path, line_no)
            camera, objects = cam[image_id], tuple(gt[image_id])
            out.append(
                ImageRecord(
                    image_path, camera.K, scene_id, image_id, objects, camera.distortion, camera.bit_depth
                )
            )
        return out
