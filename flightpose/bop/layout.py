"""The BOP layout, as SwissCube ships it (docs/method.md, "SwissCube data layout"): its file names.

    root/
      models/obj_000001.ply, models_info.json, swisscube_bbox.json (optional)
      training.txt, validation.txt, testing.txt   image paths relative to the list file
      <split>/seq_XXXXXX/000000/rgb/NNNNNN.jpg   (a mono raw sensor's set: gray/NNNNNN.png, 16 bits)
                               mask_visib/NNNNNN_GGGGGG.png   (255 = visible, G = index in scene_gt)
                               scene_gt.json, scene_camera.json, scene_gt_info.json

The layout is defined once, here (SPLITS and the path functions): the reader (:mod:`flightpose.bop.reader`,
:mod:`flightpose.bop.ply`) and the writers in sim_link (synth, empty) all go through it. Every missing or
malformed file raises :class:`BopFormatError` (defined here, with the layout it checks) naming the
file, the entry and what was expected against what was found.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

# The split list files. sim_link.synth seeds sequence i of a split by the split's index here, so the
# order is part of every generated set's content.
SPLITS = ("training", "validation", "testing")
IMAGE_DIRS = ("rgb", "gray")  # BOP's colour and greyscale image folders; SwissCube has rgb


def list_file_path(root: str | Path, split: str) -> Path:
    """root/<split>.txt: one image path a line, relative to root."""
    return Path(root) / f"{split}.txt"


def list_file_bytes(root: str | Path, image_paths) -> bytes:
    """The text of a list file at ``root`` naming ``image_paths`` (in order): POSIX paths relative to
    root, one a line, a final newline; no bytes at all for no image."""
    lines = [Path(p).relative_to(root).as_posix() for p in image_paths]
    return ("\n".join(lines) + "\n" if lines else "").encode()


def sequence_dir(root: str | Path, split: str, sequence: int) -> Path:
    """root/<split>/seq_XXXXXX/000000: the one BOP scene of SwissCube sequence ``sequence``."""
    return Path(root) / split / f"seq_{int(sequence):06d}" / "000000"


def scene_dir_of(image_path: str | Path) -> Path:
    """The scene directory an image lies in (SCENE/rgb/NNNNNN.jpg -> SCENE)."""
    return Path(image_path).parent.parent


def rgb_path(scene_dir: str | Path, image_id: int) -> Path:
    return Path(scene_dir) / "rgb" / f"{int(image_id):06d}.jpg"


def image_path(scene_dir: str | Path, image_id: int, bit_depth: int = 8) -> Path:
    """A frame's file: the colour JPEG under rgb/ (8 bits), or a mono raw sensor's 16-bit PNG under gray/
    (``bit_depth`` over 8; scene_camera.json's ``cam_bit_depth`` says how many bits)."""
    if int(bit_depth) <= 8:
        return rgb_path(scene_dir, image_id)
    return Path(scene_dir) / "gray" / f"{int(image_id):06d}.png"


def mask_visib_path(scene_dir: str | Path, image_id: int, gt_index: int) -> Path:
    """The visible-part mask of object ``gt_index`` (its index in scene_gt.json) in image ``image_id``."""
    return Path(scene_dir) / "mask_visib" / f"{int(image_id):06d}_{int(gt_index):06d}.png"


def scene_gt_path(scene_dir: str | Path) -> Path:
    return Path(scene_dir) / "scene_gt.json"


def scene_camera_path(scene_dir: str | Path) -> Path:
    return Path(scene_dir) / "scene_camera.json"


def scene_gt_info_path(scene_dir: str | Path) -> Path:
    return Path(scene_dir) / "scene_gt_info.json"


def models_dir(root: str | Path) -> Path:
    return Path(root) / "models"


def model_ply_path(root: str | Path, obj_id: int) -> Path:
    return models_dir(root) / f"obj_{int(obj_id):06d}.ply"


def models_info_path(root: str | Path) -> Path:
    return models_dir(root) / "models_info.json"


def bbox_corners_path(root: str | Path) -> Path:
    """root/swisscube_bbox.json: SwissCube's own file of the 8 box corners (optional in the reader)."""
    return Path(root) / "swisscube_bbox.json"


class BopFormatError(ValueError):
    """A dataset file is missing or malformed: `path`, `entry` (key / line / element), expected, found."""

    def __init__(self, path: str | Path, entry: str, expected: str, found: Any):
        self.path = Path(path)
        self.entry = entry
        self.expected = expected
        self.found = found
        found_text = found if isinstance(found, str) else repr(found)
        if len(found_text) > 120:
            found_text = found_text[:117] + "..."
        super().__init__(f"{self.path}: {entry}: expected {expected}, found {found_text}")


class BopMissingFileError(BopFormatError, FileNotFoundError):
    """A file the layout requires does not exist."""

    def __init__(self, path: str | Path, entry: str = "file"):
        super().__init__(path, entry, "an existing file", "no such file")


#: Where ``flightpose synth`` records the arguments that fixed a set's content (BOP itself has no
#: stamps and no frame rate; a set the project renders says its camera's rate here when it is not 5 Hz).
SYNTH_CONFIG = Path(".synth") / "config.json"
#: The rate the project's sets are read at when they record none (SwissCube's sequences, read as 5 Hz).
DEFAULT_FRAME_RATE_HZ = 5.0


def recorded_frame_rate_hz(root: str | Path) -> float:
    """The camera's frame rate a set under ``root`` was rendered at (its synth config's
    ``frame_rate_hz``), or ``DEFAULT_FRAME_RATE_HZ`` for a set that records none (BOP sets, and the
    project's sets at the default rate)."""
    import json

    path = Path(root) / SYNTH_CONFIG
    if not path.is_file():
        return DEFAULT_FRAME_RATE_HZ
    try:
        hz = json.loads(path.read_text()).get("frame_rate_hz", DEFAULT_FRAME_RATE_HZ)
    except (ValueError, AttributeError) as exc:
        raise BopFormatError(path, "frame_rate_hz", "a JSON object", f"unreadable ({exc})") from exc
    if isinstance(hz, bool) or not isinstance(hz, (int, float)) or not hz > 0:
        raise BopFormatError(path, "frame_rate_hz", "a frame rate > 0 (Hz)", repr(hz))
    return float(hz)
