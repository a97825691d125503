"""Training data: a BOP split cached once in the internal camera, then cheap augmented batches.

The 2 cores must run the network, not JPEG decoding. ``build_cache`` decodes every image of a split
once, warps it (and its visible masks) to the internal camera and writes uint8 ``.npy`` memmaps under
a cache folder keyed by the dataset path, split, size and K_int. The warp ``K_int·K⁻¹`` keeps every
pixel's viewing ray, so the poses are unchanged (a lens's frames and masks are remapped to the pinhole
camera with its K first, ``flightpose.core.undistort``). A training batch is then a few affine warps and
lookup tables per image (``TrainBatches``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from export.augment import AugmentConfig, geometric, photometric
from export.targets import Instance, assign_targets
from flightpose.bop.reader import BopDataset, read_image
from flightpose.core.camera import (
    VirtualCamera,
    internal_warp,
    perspective_fill,
    project,
    virtual_camera,
    warp_image,
)
from flightpose.core.geometry import bbox_corners
from flightpose.core.undistort import undistort_image, undistort_mask
from flightpose.estimate.fusion import FusionConfig

CACHE_VERSION = 2  # 2: per-entry camera K and view kind (wide / fovea)


@dataclass(frozen=True)
class ObjectModel:
    obj_id: int
    keypoints: np.ndarray  # (8, 3) mm, geometry.bbox_corners of the mesh (scaled: scaled_keypoints)
    diameter: float  # mm, models_info.json
    vertices: np.ndarray  # (N, 3) mm, for ADD


def scaled_keypoints(corners: np.ndarray, scale: float) -> np.ndarray:
    """The 8 box corners moved towards the box centre: ``c + scale·(p − c)``, c their mean; 1 = the
    paper's corners (TrainConfig.keypoint_scale)."""
    corners = np.asarray(corners, np.float64)
    c = corners.mean(axis=0, keepdims=True)
    return c + float(scale) * (corners - c)


def load_objects(root: str | Path, obj_ids, keypoint_scale: float = 1.0) -> list[ObjectModel]:
    ds = BopDataset(root)
    out = []
    for obj_id in sorted(obj_ids):
        v = ds.load_mesh(obj_id).vertices
        kp = bbox_corners(v) if keypoint_scale == 1.0 else scaled_keypoints(bbox_corners(v), keypoint_scale)
        out.append(ObjectModel(obj_id, kp, ds.diameter(obj_id), v))
    return out


@dataclass(frozen=True)
class FoveaViews:
    """How the cache makes fovea views (the close pass of "detect wide, estimate close").

    Per image, ``count`` virtual cameras (``flightpose.core.camera.virtual_camera``) pointed at the target
    with the errors a wide pass makes: the centre off by a normal offset of ``centre_jitter`` × the
    fovea width (each axis) and the zoom off by a log-normal factor of σ ``zoom_jitter``. Either may be
    a sequence, one value per view (cycled): e.g. zoom (0.15, 0.5) gives each image one view as a
    re-zoomed pass sees it and one as a first pass placed by a wide pose sees it.
    """

    count: int = 0
    fill: float = 0.6
    centre_jitter: float | tuple[float, ...] = 0.06
    zoom_jitter: float | tuple[float, ...] = 0.15
    seed: int = 0
    # the runtime's perspective rule (flightpose.core.camera.perspective_fill, FoveaConfig.perspective_depth_d):
    # nearer than this many diameters a view's fill shrinks as the runtime's does; None: constant fill
    perspective_depth_d: float | None = None

    def jitter(self, view: int) -> tuple[float, float]:
        """(centre, zoom) jitter of fovea view ``view``."""

        def pick(v):
            return float(v[view % len(v)]) if isinstance(v, (tuple, list)) else float(v)

        return pick(self.centre_jitter), pick(self.zoom_jitter)

    def cameras(self, i: int, t_mm: np.ndarray, diameter: float, size_wh) -> list[VirtualCamera]:
        rng = np.random.default_rng([self.seed, int(i)])
        t = np.asarray(t_mm, np.float64)
        out = []
        for v in range(self.count):
            centre_jitter, zoom_jitter = self.jitter(v)
            cam = virtual_camera(t, diameter, size_wh, self.fill)
            # an estimate of the target off by (dx, dy) fovea pixels and a zoom factor
            dx, dy = rng.normal(0.0, centre_jitter * size_wh[0], 2)
            zoom = float(np.exp(rng.normal(0.0, zoom_jitter)))
            f = cam.K_v[0, 0]
            ray = cam.R_v.T @ np.array([dx / f, dy / f, 1.0])
            est = ray / np.linalg.norm(ray) * np.linalg.norm(t) * zoom
            fill = perspective_fill(self.fill, np.linalg.norm(est) / diameter, self.perspective_depth_d)
            out.append(virtual_camera(est, diameter, size_wh, fill))
        return out


def cache_key(root: str | Path, split: str, size_wh, K_int, fovea: FoveaViews | None = None) -> str:
    root = Path(root).resolve()
    lst = root / f"{split}.txt"
    st = lst.stat() if lst.is_file() else None
    ident = {
        "v": CACHE_VERSION,
        "root": str(root),
        "split": split,
        "size": list(size_wh),
        "K_int": np.round(np.asarray(K_int, np.float64), 6).tolist(),
        "list": None if st is None else [st.st_size, st.st_mtime_ns],
    }
    if fovea is not None and fovea.count:
        ident["fovea"] = dataclasses.asdict(fovea)
        if ident["fovea"]["perspective_depth_d"] is None:  # the caches made before the rule keep their key
            del ident["fovea"]["perspective_depth_d"]
    return hashlib.sha1(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class _CacheArrays:
    """A cache's per-entry arrays while they are filled: images and masks memory-mapped in its folder."""

    images: np.ndarray  # (n, h, w, 3) uint8
    masks: np.ndarray  # (n, h, w) uint8: 0 none, g+1 instance slot g
    R: np.ndarray  # (n, slots, 3, 3)
    t: np.ndarray  # (n, slots, 3)
    obj_id: np.ndarray  # (n, slots), -1 where the slot is empty
    K: np.ndarray  # (n, 3, 3)
    view: np.ndarray  # (n,): 0 wide, 1 fovea


def _open_cache_arrays(folder: Path, n: int, slots: int, size_wh: tuple[int, int]) -> _CacheArrays:
    w, h = size_wh
    mm = np.lib.format.open_memmap
    return _CacheArrays(
        mm(folder / "images.npy", "w+", np.uint8, (n, h, w, 3)),
        mm(folder / "masks.npy", "w+", np.uint8, (n, h, w)),
        np.zeros((n, slots, 3, 3)),
        np.zeros((n, slots, 3)),
        np.full((n, slots), -1, np.int64),
        np.zeros((n, 3, 3)),
        np.zeros(n, np.int64),
    )


def _image_entries(
    i: int, recs: list, K: np.ndarray, K_int: np.ndarray, per: int, fovea, bop: BopDataset, size_wh
) -> list[tuple]:
    """Image ``i``'s entries: (entry index, 3×3 map sensor → entry pixels, entry K, rotation sensor →
    entry frame, view), the wide one first, then its fovea views."""
    entries = [(i * per, np.vstack([internal_warp(K, K_int), [0, 0, 1]]), K_int, np.eye(3), 0)]
    if fovea:
        main = recs[0]
        for v, cam in enumerate(fovea.cameras(i, main.t_mm, bop.diameter(main.obj_id), size_wh)):
            entries.append((i * per + 1 + v, cam.homography(K), cam.K_v, cam.R_v, 1))
    return entries


def _cache_image(
    arrays: _CacheArrays, i: int, path: Path, recs: list, per: int, K_int: np.ndarray, fovea, bop, size_wh
) -> None:
    """Decode image ``i`` (at ``path``, its records ``recs``) and write each of its entries: the image and
    instance masks warped into the entry's camera, and every instance's pose in that camera."""
    w, h = size_wh
    image = read_image(path, recs[0].bit_depth)  # a raw sensor's 16-bit frame on the camera response
    if image is None:
        raise ValueError(f"{path}: expected an image OpenCV can decode, found undecodable data")
    K, lens = np.asarray(recs[0].K, np.float64), recs[0].distortion
    # a lens's frame and masks in the pinhole camera with its K, where the poses project (as the service
    # remaps before the pipeline)
    image = undistort_image(image, K, lens)
    raw_masks = [undistort_mask(r.load_mask().astype(np.uint8), K, lens) for r in recs]
    for e, H, K_e, R_v, kind in _image_entries(i, recs, K, K_int, per, fovea, bop, size_wh):
        arrays.images[e] = warp_image(image, H, size_wh)
        labels = np.zeros((h, w), np.uint8)
        for g, (r, raw) in enumerate(zip(recs, raw_masks, strict=True)):
            m = warp_image(raw, H, size_wh, border_value=0, interpolation=cv2.INTER_NEAREST)
            labels[m > 0] = g + 1
            arrays.R[e, g], arrays.t[e, g], arrays.obj_id[e, g] = R_v @ r.R, R_v @ r.t_mm, r.obj_id
        arrays.masks[e] = labels
        arrays.K[e], arrays.view[e] = K_e, kind


def build_cache(
    root: str | Path,
    split: str,
    size_wh: tuple[int, int],
    K_int: np.ndarray,
    cache_dir: str | Path,
    workers: int = 2,
    limit: int | None = None,
    fovea: FoveaViews | None = None,
) -> Path:
    """Decode + warp a split once; return the cache folder (reused when it is already complete).

    Each image gives one entry in the internal camera (view 0, "wide") and, with ``fovea``, its
    ``fovea.count`` fovea views (view 1) resampled from the full-resolution image by virtual cameras;
    every entry keeps its own camera K and the pose in that camera."""
    K_int = np.asarray(K_int, np.float64)
    fovea = fovea if fovea is not None and fovea.count > 0 else None
    key = cache_key(root, split, size_wh, K_int, fovea)
    out = Path(cache_dir) / f"{Path(root).name}-{split}-{size_wh[0]}x{size_wh[1]}-{key}"
    if (out / "meta.json").is_file():
        return out
    by_image, images = _split_images(root, split, limit)
    per = 1 + (fovea.count if fovea else 0)  # entries per image
    n, slots = len(images) * per, max(len(by_image[p]) for p in images)
    w, h = size_wh
    bop = BopDataset(root)
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    arrays = _open_cache_arrays(tmp, n, slots, size_wh)

    def load(i: int):
        _cache_image(arrays, i, images[i], by_image[images[i]], per, K_int, fovea, bop, size_wh)

    with ThreadPoolExecutor(max(1, workers)) as pool:  # cv2 releases the GIL
        n_img = len(images)
        list(tqdm(pool.map(load, range(n_img)), total=n_img, desc=f"cache {split} {w}x{h}", leave=False))
    arrays.images.flush()
    arrays.masks.flush()
    meta = {
        "version": CACHE_VERSION,
        "root": str(Path(root).resolve()),
        "split": split,
        "size": [w, h],
        "K_int": K_int.tolist(),
        "count": n,
        "images": [str(p) for p in images],
        "entries_per_image": per,
        "fovea": dataclasses.asdict(fovea) if fovea else None,
        "obj_ids": sorted({int(o) for o in arrays.obj_id.ravel() if o >= 0}),
    }
    arrays_out = {"R": arrays.R, "t": arrays.t, "obj_id": arrays.obj_id, "K": arrays.K, "view": arrays.view}
    return _publish(tmp, out, arrays_out, meta)


def _split_images(root: str | Path, split: str, limit: int | None) -> tuple[dict[Path, list], list[Path]]:
    """A split's records grouped by image, and its first ``limit`` images in sorted order."""
    records = BopDataset(root).split(split)
    by_image: dict[Path, list] = defaultdict(list)
    for r in records:
        by_image[r.image_path].append(r)
    images = sorted(by_image)[:limit]
    if not images:
        raise ValueError(f"{root}/{split}.txt: expected at least one image, found none")
    return by_image, images


def _publish(tmp: Path, out: Path, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Write the label arrays and ``meta.json`` (last: it marks the cache complete) into ``tmp``, then
    rename it to ``out``; returns ``out``."""
    for name, array in arrays.items():
        np.save(tmp / f"{name}.npy", array)
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    try:
        tmp.rename(out)
    except OSError:  # another process finished the same cache first
        shutil.rmtree(tmp, ignore_errors=True)
    return out


class CachedSplit:
    """A cache folder opened read-only (memmaps: pages load on demand, shared between processes)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.meta = json.loads((self.path / "meta.json").read_text())
        self.images = np.load(self.path / "images.npy", mmap_mode="r")
        self.masks = np.load(self.path / "masks.npy", mmap_mode="r")
        self.R = np.load(self.path / "R.npy")
        self.t = np.load(self.path / "t.npy")
        self.obj_id = np.load(self.path / "obj_id.npy")
        self.K_int = np.asarray(self.meta["K_int"])
        self.K = np.load(self.path / "K.npy")  # (n, 3, 3): each entry's own camera
        self.view = np.load(self.path / "view.npy")  # (n,): 0 wide (internal camera), 1 fovea
        self.size = tuple(self.meta["size"])

    def __len__(self) -> int:
        return len(self.images)


class _StackedRows:
    """Rows of several arrays read as one (the images or masks of joined caches): an int or an index
    array picks rows, each from the cache that holds it, without copying the memmaps."""

    def __init__(self, parts: list[np.ndarray]):
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(a) for a in parts])
        self.shape = (int(self.offsets[-1]), *parts[0].shape[1:])
        self.dtype = parts[0].dtype

    def __len__(self) -> int:
        return self.shape[0]

    def _locate(self, i: int) -> tuple[np.ndarray, int]:
        i = int(i)
        if not -self.shape[0] <= i < self.shape[0]:
            raise IndexError(f"row {i} of {self.shape[0]}")
        i %= self.shape[0]
        j = int(np.searchsorted(self.offsets, i, side="right")) - 1
        return self.parts[j], i - int(self.offsets[j])

    def __getitem__(self, index):
        if np.isscalar(index) or (isinstance(index, np.ndarray) and index.ndim == 0):
            part, k = self._locate(index)
            return part[k]
        rows = [self._locate(i) for i in np.asarray(index).ravel()]
        return np.stack([part[k] for part, k in rows]) if rows else np.empty((0, *self.shape[1:]), self.dtype)


class JoinedSplit:
    """Several cached splits (the training split of each data root) as one: entries in order, every
    entry with its own camera K and pose, so roots of any camera join as long as the caches share the
    internal camera and the input size."""

    def __init__(self, splits: list[CachedSplit]):
        if not splits:
            raise ValueError("JoinedSplit: expected at least one cached split, found none")
        first = splits[0]
        for s in splits[1:]:
            if tuple(s.size) != tuple(first.size) or not np.allclose(s.K_int, first.K_int):
                raise ValueError(
                    f"{s.path}: expected input size {tuple(first.size)} and K_int {first.K_int.tolist()} "
                    f"(as {first.path}), found {tuple(s.size)} and {s.K_int.tolist()}"
                )
        slots = max(s.obj_id.shape[1] for s in splits)

        def padded(a: np.ndarray, fill) -> np.ndarray:
            if a.shape[1] == slots:
                return a
            pad = np.full((a.shape[0], slots - a.shape[1], *a.shape[2:]), fill, a.dtype)
            return np.concatenate([a, pad], axis=1)

        self.parts = splits
        self.path = first.path
        self.size, self.K_int = first.size, first.K_int
        self.images = _StackedRows([s.images for s in splits])
        self.masks = _StackedRows([s.masks for s in splits])
        self.R = np.concatenate([padded(s.R, 0.0) for s in splits])
        self.t = np.concatenate([padded(s.t, 0.0) for s in splits])
        self.obj_id = np.concatenate([padded(s.obj_id, -1) for s in splits])
        self.K = np.concatenate([s.K for s in splits])
        self.view = np.concatenate([s.view for s in splits])
        self.meta = dict(first.meta) | {
            "count": len(self.images),
            "images": [im for s in splits for im in s.meta["images"]],
            "obj_ids": sorted({int(o) for s in splits for o in s.meta["obj_ids"]}),
            "joined": [str(s.path) for s in splits],
        }

    def __len__(self) -> int:
        return len(self.images)


class TrainBatches(torch.utils.data.Dataset):
    """Item ``it`` is the whole batch of iteration ``it``: indices and augmentation are drawn from a
    generator seeded by (seed, rank, it), so a resumed run sees exactly the batches it would have."""

    def __init__(
        self,
        split: CachedSplit,
        objects: list[ObjectModel],
        batch_size: int,
        strides,
        reference_sizes,
        augment: AugmentConfig | None,
        seed: int = 0,
        rank: int = 0,
        quota_alpha: float = FusionConfig().alpha,
        quota_lam: float = FusionConfig().lam,
        length: int = 10**9,
        curriculum_iters: int = 0,
        curriculum_max_depth_mm: float = float("inf"),
        fovea_fraction: float | None = None,
        near_weight: float = 1.0,
        near_depth_mm: float = 0.0,
    ):
        self.split, self.batch_size, self.augment = split, batch_size, augment
        self.strides, self.reference_sizes = tuple(strides), tuple(reference_sizes)
        self.seed, self.rank, self.alpha, self.lam, self.length = seed, rank, quota_alpha, quota_lam, length
        self.class_of = {o.obj_id: c for c, o in enumerate(objects)}
        self.objects = objects
        self.curriculum_iters = curriculum_iters
        # the wide / fovea mixture: None draws entries uniformly, p draws a fovea entry with probability p
        self.pools = (np.flatnonzero(split.view == 0), np.flatnonzero(split.view == 1))
        if fovea_fraction is not None and fovea_fraction > 0 and self.pools[1].size == 0:
            raise ValueError(
                f"fovea_fraction: {fovea_fraction} asks for fovea views, but cache {split.path} has none "
                "(set fovea_views > 0)"
            )
        self.fovea_fraction = fovea_fraction
        depth = np.where(split.obj_id >= 0, split.t[:, :, 2], np.inf).min(axis=1)
        # sampling weight per entry: near_weight for a target nearer than near_depth_mm, else 1
        weight = np.where(depth < near_depth_mm, float(near_weight), 1.0)
        self.near_weight = float(near_weight)
        self.cumulative = [np.cumsum(weight[p]) for p in self.pools]  # per pool (wide, fovea)
        self.cumulative_all = np.cumsum(weight)
        self.curriculum_pool = np.flatnonzero(depth < curriculum_max_depth_mm)
        if curriculum_iters > 0 and self.curriculum_pool.size == 0:
            raise ValueError(
                f"curriculum_max_depth: no training image has a target nearer than "
                f"{curriculum_max_depth_mm:.0f} mm"
            )

    def __len__(self) -> int:
        return self.length

    def sample(self, i: int, rng: np.random.Generator, augment: bool = True) -> dict[str, np.ndarray]:
        s, K = self.split, self.split.K[i]
        image, masks = np.array(s.images[i]), np.array(s.masks[i])
        slots = [
            g for g in range(s.obj_id.shape[1]) if s.obj_id[i, g] >= 0 and s.obj_id[i, g] in self.class_of
        ]
        classes = [self.class_of[int(s.obj_id[i, g])] for g in slots]
        poses = [(s.R[i, g], s.t[i, g]) for g in slots]
        kps = [self.objects[c].keypoints for c in classes]
        if augment and self.augment is not None and self.augment.geometric:
            image, masks, poses = geometric(rng, image, masks, poses, kps, K, self.augment)
        if augment and self.augment is not None:
            image = photometric(rng, image, self.augment)
        instances = [
            Instance(c, masks == g + 1, project(kp, R, t, K), kp @ np.asarray(R).T + np.asarray(t))
            for g, c, (R, t), kp in zip(slots, classes, poses, kps, strict=True)
        ]
        targets = assign_targets(
            instances, s.size, self.strides, self.reference_sizes, rng, self.alpha, self.lam
        )
        # fovea: whether the entry is a fovea view (1) or the wide internal-camera image (0)
        return {"image": image, "K": K.astype(np.float32), "fovea": np.int64(s.view[i]), **targets}

    def _draw(self, rng: np.random.Generator, pool: int | None, n: int) -> np.ndarray:
        """``n`` entry indices of ``pool`` (0 wide, 1 fovea, None all), uniform or near-weighted
        (uniform draws keep the generator calls of runs before the weighting: same batches)."""
        entries = np.arange(len(self.split)) if pool is None else self.pools[pool]
        if self.near_weight == 1.0:
            return entries[rng.integers(0, max(1, entries.size), n)]
        cum = self.cumulative_all if pool is None else self.cumulative[pool]
        return entries[np.searchsorted(cum, rng.random(n) * cum[-1], side="right")]

    def __getitem__(self, it: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.rank, int(it)])
        warm = int(it) < self.curriculum_iters  # curriculum phase: near targets, no augmentation
        if warm:
            idx = self.curriculum_pool[rng.integers(0, len(self.curriculum_pool), self.batch_size)]
        elif self.fovea_fraction is None:
            idx = self._draw(rng, None, self.batch_size)
        else:
            n_close = (
                int((rng.random(self.batch_size) < self.fovea_fraction).sum()) if self.pools[1].size else 0
            )
            idx = np.concatenate([self._draw(rng, 1, n_close), self._draw(rng, 0, self.batch_size - n_close)])
        samples = [self.sample(int(i), rng, augment=not warm) for i in idx]
        return {k: torch.from_numpy(np.stack([smp[k] for smp in samples])) for k in samples[0]}
