"""The dataset writer: ``flightpose synth`` renders a SwissCube-like set in the exact BOP layout.

    OUT/models/obj_000001.ply, models/models_info.json, swisscube_bbox.json
    OUT/training.txt, validation.txt, testing.txt          (image paths relative to OUT)
    OUT/<split>/seq_XXXXXX/000000/rgb/NNNNNN.jpg
                                  mask_visib/NNNNNN_000000.png     (255 = visible)
                                  scene_gt.json, scene_camera.json, scene_gt_info.json

Every path is flightpose.bop.reader's (its layout functions), the reader's own definition.

Deterministic: sequence i of a split is a pure function of (seed, split, i, frames, size), whichever
worker renders it, so the same arguments give the same files byte for byte. Resumable: every file is
written atomically (temporary file, then rename) and a sequence's completion marker
(``OUT/.synth/done/<split>_seq_XXXXXX``) is written last; a rerun skips marked sequences and renders
the others again from scratch. ``OUT/.synth/config.json`` records the arguments that fix the content
(seed, frames, size) and a rerun with other values is refused rather than mixing two sets. A split's
list file is written once every sequence of the split is complete.

Shardable: ``shard=(K, N)`` (``--shard K/N``, K counted from 0) renders sequences K, K + N, K + 2N, ...
of the whole plan (training, then validation, then testing), so N shards, run at once into one OUT,
write together the same files as one run. The files every shard writes (models, swisscube_bbox.json,
config.json, the list files) are the same bytes whichever shard writes them, each written atomically
through temporary files of that shard's own; the list files come from the full plan and are written by
whichever shard finds its split complete. Shards rendered into separate folders and merged afterwards:
run the command once more without ``--shard`` on the merged folder; it renders nothing and writes
the list files. A shard is a set of whole sequences because a sequence's ground-truth files (scene_gt,
scene_camera, scene_gt_info) and its completion marker are written by the one process that renders it.

Renderers: ``renderer="mitsuba"`` (``--renderer mitsuba --spp N``) shades the target with Mitsuba 3
(``sim_link.render_mitsuba``) inside the numpy rasterizer's crop; the masks, poses and every ground-truth
file are the rasterizer's, byte for byte, and the sensor (``sim_link.sensor``) is the same. The path tracer's
seed of a frame is a pure function of (seed, split, sequence, frame), so a Mitsuba set is deterministic
too. config.json records renderer and spp (the numpy default records neither, as before the keys).

The sky: ``p_earth_in_view`` (``--earth always|never|mixed|P``) is the fraction of sequences with the
Earth in view (``SceneConfig.p_earth_in_view``; mixed: the scenes' own 0.5, recorded nowhere, as before
the key). The same seed draws the same poses, motion and sensor whatever the sky (``scene._draw_world``);
at mixed the files are those of the sets made before the option, byte for byte.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from flightpose.bop import layout
from flightpose.core.camera import project_camera_points
from flightpose.core.distortion import MODELS, PINHOLE, Distortion
from flightpose.core.undistort import distort_pixels

from .render import NEAR_MM
from .scene import REFERENCE_FRAME_RATE_HZ, SceneConfig, SceneSampler, render_frame
from .sensor import SensorConfig, encode_jpeg, encode_png
from .target import OBJ_ID, build_swisscube, write_atomic, write_models

FORMAT_VERSION = 1
STATE_DIR = ".synth"
RENDERERS = ("numpy", "mitsuba")
DEFAULT_SPP = 64


class SynthConfigError(ValueError):
    """An output folder holds a set made with other content-defining arguments."""


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1) + "\n").encode()


def _bbox_xywh(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    if len(xs) == 0:
        return [-1, -1, 0, 0]  # BOP's value for an object with no pixels
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()), int(ys.min()), int(ys.max())
    return [x0, y0, x1 - x0 + 1, y1 - y0 + 1]


def gt_info(
    mask: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, distortion: Distortion = PINHOLE
) -> dict:
    """scene_gt_info entry. bbox_obj is the silhouette's box, out of the image where truncated (from the
    projected vertices, through the lens ``distortion``); px_count_all / _visib count in-image pixels
    (BOP's definitions: with one object and nothing in front of it they are equal, so visib_fract is 1
    unless it is out of view)."""
    model = build_swisscube()
    X = model.vertices @ R.T + t
    X = X[X[:, 2] > NEAR_MM]
    u, v = distort_pixels(project_camera_points(X, K), K, distortion).T
    # Pixel k (centre k + 0.5) is inside [u_min, u_max] for k in [ceil(u_min - .5), floor(u_max - .5)].
    bx0, bx1 = int(np.ceil(u.min() - 0.5)), int(np.floor(u.max() - 0.5))
    by0, by1 = int(np.ceil(v.min() - 0.5)), int(np.floor(v.max() - 0.5))
    ys, xs = np.nonzero(mask)
    n = int(len(xs))
    return {
        "bbox_obj": [bx0, by0, bx1 - bx0 + 1, by1 - by0 + 1],
        "bbox_visib": _bbox_xywh(xs, ys),
        "px_count_all": n,
        "px_count_valid": n,
        "px_count_visib": n,
        "visib_fract": 1.0 if n > 0 else 0.0,
    }


def _marker(out: Path, split: str, index: int) -> Path:
    return out / STATE_DIR / "done" / f"{split}_seq_{index:06d}"


#: an image size: square (one side) or (width, height)
Size = int | tuple[int, int]


def size_wh(size: Size) -> tuple[int, int]:
    """(width, height) of a ``size``."""
    if isinstance(size, int):
        return int(size), int(size)
    w, h = size
    return int(w), int(h)


def _size_json(size: Size) -> int | list[int]:
    """config.json's ``size``: one number for a square set (as every set before non-square ones), else
    [width, height]."""
    w, h = size_wh(size)
    return w if w == h else [w, h]


def scene_config(
    size: Size,
    depth_range_d: tuple[float, float] | None = None,
    sensor: SensorConfig | None = None,
    frame_rate_hz: float | None = None,
    distortion: Distortion = PINHOLE,
    p_earth_in_view: float | None = None,
) -> SceneConfig:
    """The scene set-up of a set: SwissCube's camera (its diagonal field of view) at ``size`` (square, or
    (width, height)), the depth range (in target diameters)
    SwissCube's 1–10 d unless given, the default sensor and the reference frame rate unless given, the
    lens ``distortion`` (pinhole unless given), the fraction of sequences with the Earth in view (the
    scenes' own unless given)."""
    cfg = replace(SceneConfig().with_size(size), distortion=distortion)
    if p_earth_in_view is not None:
        cfg = replace(cfg, p_earth_in_view=float(p_earth_in_view))
    if frame_rate_hz is not None:
        cfg = replace(cfg, frame_rate_hz=float(frame_rate_hz))
    if depth_range_d is not None:
        cfg = replace(cfg, depth_range_d=tuple(float(z) for z in depth_range_d))
    if sensor is not None:
        cfg = replace(cfg, sensor=sensor)
    return cfg


def make_shader(renderer: str = "numpy", spp: int = DEFAULT_SPP):
    """The target's shader for ``render_frame``: None (the numpy rasterizer's) or a MitsubaRenderer
    (imported here only, so the numpy backend never loads mitsuba)."""
    if renderer == "numpy":
        return None
    if renderer == "mitsuba":
        from .render_mitsuba import MitsubaRenderer

        return MitsubaRenderer(spp=int(spp), threads=1 if _ONE_THREAD else None)
    raise ValueError(f"renderer: expected one of {list(RENDERERS)}, found {renderer!r}")


def shader_seed(seed: int, split: str, index: int, frame: int) -> int:
    """The path tracer's seed of a frame: a pure function of (seed, split, sequence, frame)."""
    key = [int(seed), 0x3175, layout.SPLITS.index(split), int(index), int(frame)]
    return int(np.random.SeedSequence(key).generate_state(1)[0])


def render_sequence(
    out_dir: str,
    split: str,
    index: int,
    frames: int,
    size: Size,
    seed: int,
    depth_range_d: tuple[float, float] | None = None,
    sensor: SensorConfig | None = None,
    renderer: str = "numpy",
    spp: int = DEFAULT_SPP,
    frame_rate_hz: float | None = None,
    distortion: Distortion = PINHOLE,
    p_earth_in_view: float | None = None,
) -> int:
    """Render and write one sequence; returns the number of frames written. With ``distortion`` the
    frames are the lens's (``sim_link.lens``) and scene_camera.json says so (cam_model, cam_dist)."""
    out = Path(out_dir)
    cfg = scene_config(size, depth_range_d, sensor, frame_rate_hz, distortion, p_earth_in_view)
    lens = (
        {}
        if distortion.is_pinhole
        else {"cam_model": distortion.model, "cam_dist": list(distortion.coefficients)}
    )
    bits = cfg.sensor.bit_depth
    if bits > 8:  # a mono raw sensor: its frames say how many bits they hold
        lens["cam_bit_depth"] = bits
    sampler = SceneSampler(cfg, seed)
    scene = layout.sequence_dir(out, split, index)
    states = sampler.sequence(frames, layout.SPLITS.index(split), index)
    shader = make_shader(renderer, spp)
    scene_gt, scene_camera, scene_info = {}, {}, {}
    for i, state in enumerate(states):
        image, mask, R, t, K = render_frame(
            state, cfg, shader=shader, shader_seed=shader_seed(seed, split, index, i)
        )
        frame = encode_jpeg(image, cfg.sensor.jpeg_quality) if bits <= 8 else encode_png(image)
        ok, png = cv2.imencode(".png", mask.astype(np.uint8) * 255)
        if not ok:
            raise RuntimeError(f"{scene}: OpenCV could not encode the mask of frame {i}")
        write_atomic(layout.image_path(scene, i, bits), frame)
        write_atomic(layout.mask_visib_path(scene, i, 0), png.tobytes())
        scene_gt[str(i)] = [
            {
                "cam_R_m2c": [float(x) for x in R.ravel()],
                "cam_t_m2c": [float(x) for x in t.ravel()],
                "obj_id": OBJ_ID,
            }
        ]
        scene_camera[str(i)] = {"cam_K": [float(x) for x in K.ravel()], "depth_scale": 1.0, **lens}
        scene_info[str(i)] = [gt_info(mask, R, t, K, distortion)]
    write_atomic(layout.scene_gt_path(scene), _json_bytes(scene_gt))
    write_atomic(layout.scene_camera_path(scene), _json_bytes(scene_camera))
    write_atomic(layout.scene_gt_info_path(scene), _json_bytes(scene_info))
    write_atomic(_marker(out, split, index), b"")
    return len(states)


def _render_task(task) -> int:
    return render_sequence(*task)


_ONE_THREAD = False  # set in pool workers: one process per core, so one render thread each


def _worker_init() -> None:
    global _ONE_THREAD
    _ONE_THREAD = True
    cv2.setNumThreads(1)  # one process per core


def run_tasks(fn, tasks: list, workers: int, bar=None) -> None:
    """Run ``fn`` over ``tasks`` (each returns its frame count) on ``workers`` processes, one OpenCV
    thread each (in this process when one worker or one task suffices); ``bar`` (tqdm) is advanced
    and closed."""
    try:
        if workers <= 1 or len(tasks) <= 1:
            threads = cv2.getNumThreads()
            cv2.setNumThreads(1)
            try:
                for task in tasks:
                    n = fn(task)
                    if bar is not None:
                        bar.update(n)
            finally:
                cv2.setNumThreads(threads)
        else:
            method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
            with mp.get_context(method).Pool(min(workers, len(tasks)), initializer=_worker_init) as pool:
                for n in pool.imap_unordered(fn, tasks, chunksize=1):
                    if bar is not None:
                        bar.update(n)
    finally:
        if bar is not None:
            bar.close()


def parse_shard(text: str) -> tuple[int, int]:
    """``"K/N"`` -> (K, N): shard K of N, K counted from 0 (a Kubernetes job index, ``--array=0-(N-1)``
    in Slurm). Raises ValueError naming the flag, the expected and the found value."""
    k, sep, n = str(text).partition("/")
    try:
        shard = (int(k), int(n)) if sep else None
    except ValueError:
        shard = None
    if shard is None or not 0 <= shard[0] < shard[1]:
        raise ValueError(f"--shard: expected K/N with integers 0 <= K < N (e.g. 0/4 ... 3/4), found {text!r}")
    return shard


def _shard_tag(shard: tuple[int, int]) -> str:
    return f"shard-{shard[0]}-of-{shard[1]}"


def _write_shared(path: Path, data: bytes, shard: tuple[int, int]) -> None:
    """Write a file every shard writes with the same bytes: atomically (temporary file, then rename),
    through a temporary name of this shard's own, so shards running at once never share one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{_shard_tag(shard)}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _write_models(out: Path, shard: tuple[int, int]) -> None:
    """target.write_models, staged in OUT/.synth/<shard>/ and renamed into the BOP paths (shards running
    at once each write whole files of their own; the model files' bytes are target's)."""
    stage = out / STATE_DIR / _shard_tag(shard)
    write_models(stage)
    for rel in (
        layout.model_ply_path(Path(), OBJ_ID),
        layout.models_info_path(Path()),
        layout.bbox_corners_path(Path()),
    ):
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        os.replace(stage / rel, out / rel)
    left = sorted(p.relative_to(stage).as_posix() for p in stage.rglob("*") if p.is_file())
    if left:
        raise RuntimeError(f"{stage}: target.write_models wrote files the BOP layout does not name: {left}")
    shutil.rmtree(stage)


def _check_config(out: Path, config: dict, shard: tuple[int, int]) -> None:
    path = out / STATE_DIR / "config.json"
    if path.is_file():
        found = json.loads(path.read_text())
        if found != config:
            raise SynthConfigError(
                f"{path}: this folder holds a set made with {found}; expected {config}. "
                "Use another --out, or the same --seed/--frames/--size/--depth-range/--noise-scale/--renderer/--spp/--bit-depth/"
                "--frame-rate/--distortion/--earth to resume."
            )
    else:
        _write_shared(path, _json_bytes(config), shard)


def _set_config(
    frames: int,
    size: int,
    seed: int,
    depth_range_d: tuple[float, float] | None,
    noise_scale: float | None,
    renderer: str,
    spp: int,
    frame_rate_hz: float | None = None,
    distortion: Distortion = PINHOLE,
    p_earth_in_view: float | None = None,
    bit_depth: int = 8,
) -> tuple[dict, tuple[float, float] | None, SensorConfig]:
    """``generate``'s arguments checked: the set's config.json entries, the depth range to render (None:
    SwissCube's default) and the sensor."""
    config = {
        "format_version": FORMAT_VERSION,
        "seed": int(seed),
        "frames": int(frames),
        "size": _size_json(size),
    }
    if depth_range_d is not None:
        lo, hi = (float(z) for z in depth_range_d)
        if not 0.0 < lo < hi:
            raise ValueError(f"depth_range_d: expected 0 < near < far (diameters), found {lo}, {hi}")
        if (lo, hi) != SceneConfig().depth_range_d:  # the default range keeps the sets made before the key
            config["depth_range_d"] = [lo, hi]
            depth_range_d = (lo, hi)
        else:
            depth_range_d = None
    sensor = SensorConfig()
    if noise_scale is not None:
        if not (math.isfinite(noise_scale) and noise_scale >= 0.0):
            raise ValueError(f"noise_scale: expected a finite number >= 0, found {noise_scale}")
        sensor = replace(sensor, noise_scale=float(noise_scale))
    if not (isinstance(bit_depth, int) and 8 <= bit_depth <= 16):
        raise ValueError(f"bit_depth: expected an integer from 8 to 16, found {bit_depth!r}")
    sensor = replace(sensor, bit_depth=bit_depth)
    config.update(sensor.config_entries())  # the defaults write nothing: the sets made before the keys
    if renderer not in RENDERERS:
        raise ValueError(f"renderer: expected one of {list(RENDERERS)}, found {renderer!r}")
    if renderer != "numpy":  # the numpy backend keeps the sets made before the key
        if int(spp) < 1:
            raise ValueError(f"spp: expected an integer >= 1, found {spp}")
        config["renderer"] = renderer
        config["spp"] = int(spp)
    if frame_rate_hz is not None and float(frame_rate_hz) != REFERENCE_FRAME_RATE_HZ:
        hz = float(frame_rate_hz)
        if not (math.isfinite(hz) and hz > 0.0):
            raise ValueError(f"frame_rate_hz: expected a frame rate > 0 (Hz), found {frame_rate_hz}")
        config["frame_rate_hz"] = hz  # the reference rate keeps the sets made before the key
    if not distortion.is_pinhole:  # a pinhole lens keeps the sets made before the key
        config["distortion"] = distortion.as_dict()
    if p_earth_in_view is not None:
        p = float(p_earth_in_view)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p_earth_in_view: expected a probability in [0, 1], found {p_earth_in_view}")
        if p != SceneConfig().p_earth_in_view:  # the scenes' own sky keeps the sets made before the key
            config["p_earth_in_view"] = p
    return config, depth_range_d, sensor


def _list_complete_splits(
    out: Path, counts: dict[str, int], frames: int, shard: tuple[int, int], bit_depth: int = 8
) -> list[str]:
    """Write the list file of every split whose sequences are all complete (the other shards' count
    too: the last shard to finish lists a split); returns those splits."""
    listed = []
    for split in layout.SPLITS:
        if all(_marker(out, split, i).is_file() for i in range(counts[split])):
            images = [
                layout.image_path(layout.sequence_dir(out, split, i), f, bit_depth)
                for i in range(counts[split])
                for f in range(frames)
            ]
            _write_shared(layout.list_file_path(out, split), layout.list_file_bytes(out, images), shard)
            listed.append(split)
    return listed


def _checked_shard(
    counts: dict[str, int], frames: int, size: Size, shard: tuple[int, int]
) -> tuple[int, int]:
    """The shard (K, N), after checking it and the plan's sizes (scene counts, frames, size)."""
    if min(counts.values()) < 0 or frames < 1 or min(size_wh(size)) < 16:
        raise ValueError(
            "expected scene counts >= 0, frames >= 1, size >= 16; "
            f"found {counts}, frames {frames}, size {size}"
        )
    k, n = (int(x) for x in shard)
    if not 0 <= k < n:
        raise ValueError(f"shard: expected (K, N) with 0 <= K < N, found {tuple(shard)}")
    return k, n


def generate(
    out_dir,
    train_scenes: int,
    test_scenes: int,
    frames: int = 100,
    size: int = 1024,
    seed: int = 0,
    workers: int = 1,
    val_scenes: int = 0,
    progress: bool = True,
    shard: tuple[int, int] = (0, 1),
    depth_range_d: tuple[float, float] | None = None,
    noise_scale: float | None = None,
    renderer: str = "numpy",
    spp: int = DEFAULT_SPP,
    frame_rate_hz: float | None = None,
    distortion: Distortion = PINHOLE,
    p_earth_in_view: float | None = None,
    bit_depth: int = 8,
) -> dict:
    """Write (or complete) a BOP tree under out_dir; with ``shard=(K, N)`` only sequences K, K + N, ...
    of the plan (the dataset-level files and the complete splits' list files too, as every shard does).

    Returns {"rendered": sequences rendered now, "skipped": already complete (both of this shard),
    "frames": in the whole set, "shard_frames": in this shard, "listed": splits whose list file is
    written (all once every shard is complete)}.

    In config.json, so a folder never mixes two sets (the defaults write nothing): ``depth_range_d``
    (near, far, diameters: e.g. a near-range supplement, same camera and world); ``noise_scale``, the
    sensor's read and shot noise × S (0: none; the same seed draws the same poses at every scale);
    ``renderer`` "mitsuba", Mitsuba 3 at ``spp`` samples per pixel (``sim_link.render_mitsuba``) over
    the same backdrop and sensor, same poses, masks and ground truth; ``frame_rate_hz``, the same kind
    of motion at another camera rate (the scene's rates are per 5 Hz frame), read by ``eval --track``
    and ``bench``; ``distortion``, a lens (``sim_link.lens``: the same poses and K, the frames through it,
    cam_model and cam_dist in scene_camera.json); ``p_earth_in_view``, the fraction of sequences with
    the Earth in view (1: always, 0: never; the same poses at every value); ``bit_depth`` over 8, a mono
    raw sensor's linear counts of that many bits as 16-bit PNG frames under gray/ (``cam_bit_depth`` in
    scene_camera.json; the same poses).
    """
    out = Path(out_dir)
    counts = {"training": int(train_scenes), "validation": int(val_scenes), "testing": int(test_scenes)}
    k, n = _checked_shard(counts, frames, size, shard)
    world = (depth_range_d, noise_scale, renderer, spp, frame_rate_hz, distortion, p_earth_in_view, bit_depth)
    config, depth_range_d, sensor = _set_config(frames, size, seed, *world)
    rate = config.get("frame_rate_hz")
    out.mkdir(parents=True, exist_ok=True)
    _check_config(out, config, (k, n))
    _write_models(out, (k, n))
    plan = [(split, i) for split in layout.SPLITS for i in range(counts[split])]
    mine = plan[k::n]
    settings = (int(frames), size_wh(size), int(seed), depth_range_d, sensor, renderer, int(spp), rate)
    settings += (distortion, config.get("p_earth_in_view"))  # render_sequence's, after (out, split, index)
    tasks = [(str(out), split, i, *settings) for split, i in mine if not _marker(out, split, i).is_file()]
    bar = _progress_bar(len(mine) * frames, (len(mine) - len(tasks)) * frames, (k, n)) if progress else None
    run_tasks(_render_task, tasks, workers, bar)
    listed = _list_complete_splits(out, counts, frames, (k, n), sensor.bit_depth)
    return {
        "rendered": len(tasks),
        "skipped": len(mine) - len(tasks),
        "frames": len(plan) * frames,
        "shard_frames": len(mine) * frames,
        "listed": listed,
    }


def _progress_bar(total: int, done: int, shard: tuple[int, int]):
    from tqdm import tqdm

    k, n = shard
    desc = "synth" if n == 1 else f"synth {k}/{n}"
    return tqdm(total=total, initial=done, unit="frame", desc=desc, dynamic_ncols=True)


def write_preview(
    path, seed: int = 0, size: Size = 1024, tile: int = 256, n: int = 16, distortion: Distortion = PINHOLE
) -> Path:
    """A contact sheet of ``n`` frames from near (1 d) to far (10 d), each labelled with its depth (through
    the lens ``distortion``)."""
    from .scene import sample_sequence

    cfg = replace(SceneConfig().with_size(size), distortion=distortion)
    d = cfg.diameter_mm
    depths = np.linspace(cfg.depth_range_d[0], cfg.depth_range_d[1], n) * d
    tiles = []
    for k, z in enumerate(depths):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x9E7, k]))
        state = sample_sequence(rng, 1, cfg, depth_path=lambda i, z=z: z, earth_in_view=bool(k % 2 == 0))[0]
        image = cv2.resize(render_frame(state, cfg).image, (tile, tile), interpolation=cv2.INTER_AREA)
        cv2.putText(
            image, f"{z / d:.1f} d", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
        )
        tiles.append(image)
    cols = int(np.ceil(np.sqrt(n)))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    sheet = np.vstack([np.hstack(tiles[r * cols : (r + 1) * cols]) for r in range(len(tiles) // cols)])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), sheet):
        raise RuntimeError(f"{path}: OpenCV could not write the contact sheet")
    return path


def bench(
    frames: int = 60,
    size: Size = 1024,
    seed: int = 0,
    repeats: int = 3,
    renderer: str = "numpy",
    spp: int = DEFAULT_SPP,
    depth_range_d: tuple[float, float] | None = None,
) -> dict:
    """Render speed (OpenCV on one core; Mitsuba on all): ``frames`` frames spread over the depth range
    (one per sequence), each rendered ``repeats`` times; returns the median frame time (ms) and
    frames/s (encoding excluded)."""
    import time

    cv2.setNumThreads(1)
    cfg = scene_config(size, depth_range_d)
    sampler = SceneSampler(cfg, seed)
    shader = make_shader(renderer, spp)
    states = [sampler.sequence(1, 0, i)[0] for i in range(frames)]
    render_frame(states[0], cfg, shader=shader)  # caches: texture, noise bank, rays, BSDFs
    per_frame = []
    for s in states:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            render_frame(s, cfg, shader=shader)
            times.append(time.perf_counter() - t0)
        per_frame.append(min(times))
    ms = np.array(per_frame) * 1e3
    return {
        "size": list(size_wh(size)),
        "frames": frames,
        "renderer": renderer if shader is None else f"{renderer} {spp} spp",
        "depth_range_d": list(cfg.depth_range_d),
        "median_ms": float(np.median(ms)),
        "mean_ms": float(ms.mean()),
        "p90_ms": float(np.percentile(ms, 90)),
        "frames_per_s": float(1e3 / ms.mean()),
    }


def _shard_arg(text: str) -> tuple[int, int]:
    try:
        return parse_shard(text)
    except ValueError as exc:  # argparse prefixes "argument --shard: "
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--shard: ")) from None


def _add_set_arguments(p: argparse.ArgumentParser) -> None:
    """Where the set goes, its size, seed, and how its rendering is split."""
    p.add_argument("--out", type=Path, help="dataset root to write (created; resumed if it exists)")
    p.add_argument("--train-scenes", type=int, default=0, help="training sequences (default: %(default)s)")
    p.add_argument("--val-scenes", type=int, default=0, help="validation sequences (default: %(default)s)")
    p.add_argument("--test-scenes", type=int, default=0, help="testing sequences (default: %(default)s)")
    p.add_argument(
        "--frames", type=int, default=100, help="frames per sequence, as SwissCube (default: %(default)s)"
    )
    p.add_argument(
        "--size",
        type=int,
        nargs="+",
        default=[1024],
        metavar=("W", "H"),
        help="image size: W (square) or W H (e.g. 1920 1200); K scales with it, SwissCube's 100° diagonal field "
        "of view, the principal point at the centre (default: 1024)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the scenes (default: %(default)s)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: all cores)")
    p.add_argument(
        "--shard",
        type=_shard_arg,
        default=(0, 1),
        metavar="K/N",
        help=(
            "render only shard K of N (K from 0 to N-1: sequences K, K+N, ...); N shards into one --out "
            "write the same files as one run (default: 0/1, everything)"
        ),
    )


def _add_world_arguments(p: argparse.ArgumentParser) -> None:
    """What the scenes hold: depth range, sensor noise, renderer, camera rate."""
    p.add_argument(
        "--depth-range",
        type=float,
        nargs=2,
        metavar=("NEAR", "FAR"),
        help="depth range of the targets, in target diameters (default: SwissCube's 1 10); e.g. 1 2.5 "
        "renders a near-range supplement with the same camera and world",
    )
    p.add_argument(
        "--noise-scale",
        type=float,
        metavar="S",
        help="the sensor's read and shot noise times S (default: 1, the scenes' own; 0: noise-free); the "
        "same --seed gives the same poses at every S, so sets at several S measure what noise does",
    )
    p.add_argument(
        "--renderer",
        choices=RENDERERS,
        default="numpy",
        help="the target's renderer: numpy (the rasterizer) or mitsuba (Mitsuba 3 path tracing, scalar_rgb, "
        "pip extra 'render'); the poses, masks and ground truth are the same (default: %(default)s)",
    )
    p.add_argument(
        "--spp",
        type=int,
        default=DEFAULT_SPP,
        help="samples per pixel of --renderer mitsuba (default: %(default)s)",
    )
    p.add_argument(
        "--frame-rate",
        type=float,
        metavar="HZ",
        help="the camera's frame rate: the same kinds of motion sampled HZ times a second (default: 5, the "
        "rate the sets are read at); e.g. 60 renders a 60 Hz camera's stream for the tracking loop's bench",
    )
    p.add_argument(
        "--distortion",
        nargs="+",
        metavar=("MODEL", "C"),
        help="render through a lens: MODEL " + ", ".join(MODELS) + " and its coefficients in OpenCV's order "
        "(plumb_bob: k1 k2 p1 p2 k3 [k4 k5 k6]; fisheye: k1 k2 k3 k4), e.g. plumb_bob -0.25 0 0 0 0; the "
        "same --seed gives the same poses and K, scene_camera.json gains cam_model and cam_dist (default: pinhole)",
    )
    p.add_argument(
        "--earth",
        type=_earth_arg,
        metavar="always|never|mixed|P",
        help="the sky behind the target: the Earth in view in every sequence, none, the scenes' own mix "
        "(half), or a fraction P in [0, 1]; the same --seed gives the same poses, motion and sensor "
        "whatever the sky (default: mixed)",
    )
    p.add_argument(
        "--bit-depth",
        type=int,
        default=8,
        metavar="B",
        help="the sensor: 8, the colour camera's 8-bit JPEG frames; 9 to 16, a mono raw sensor's linear counts "
        "of B bits as 16-bit PNG frames under gray/ (scene_camera.json cam_bit_depth B, what `serve` takes as "
        "mono16 with bit_depth B); the same --seed gives the same poses (default: %(default)s)",
    )


EARTH_CHOICES = {"always": 1.0, "never": 0.0, "mixed": None}


def parse_earth(text: str) -> float | None:
    """``--earth`` → the fraction of sequences with the Earth in view (None: the scenes' own);
    ValueError naming the flag, the expected and the found."""
    if str(text) in EARTH_CHOICES:
        return EARTH_CHOICES[str(text)]
    try:
        p = float(text)
    except ValueError:
        p = math.nan
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"--earth: expected always, never, mixed or a probability in [0, 1], found {text!r}")
    return p


def _earth_arg(text: str) -> float | None:
    try:
        return parse_earth(text)
    except ValueError as exc:  # argparse prefixes "argument --earth: "
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--earth: ")) from None


def parse_distortion(values: list[str]) -> Distortion:
    """``--distortion MODEL C1 C2 …`` → the lens; ValueError naming the flag, the expected and the found."""
    model, *numbers = values
    try:
        coefficients = tuple(float(v) for v in numbers)
    except ValueError:
        raise ValueError(f"--distortion: expected MODEL and numbers, found {' '.join(values)!r}") from None
    try:
        return Distortion(model, coefficients)
    except ValueError as exc:
        raise ValueError(f"--distortion: {exc}") from None


def _add_output_arguments(p: argparse.ArgumentParser) -> None:
    """What else a run writes or measures: the contact sheet, the progress bar, the render bench."""
    p.add_argument("--preview", type=Path, help="also write a 16-frame near-to-far contact sheet PNG here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--bench",
        type=int,
        metavar="N",
        help="measure the render speed on N frames (numpy: one core; with --renderer, --spp, --depth-range)",
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="flightpose synth",
        description=(
            "Render a SwissCube-like wide-depth-range dataset (1 d to 10 d) in the BOP layout. "
            "Deterministic for a seed; rerun the same command to resume an interrupted run."
        ),
    )
    _add_set_arguments(p)
    _add_world_arguments(p)
    _add_output_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if len(args.size) > 2:
        build_parser().error(f"--size: expected W or W H, found {len(args.size)} numbers {args.size}")
    args.size = args.size[0] if len(args.size) == 1 else tuple(args.size)
    try:
        lens = PINHOLE if args.distortion is None else parse_distortion(args.distortion)
    except ValueError as exc:
        build_parser().error(str(exc))
    if args.bench:
        repeats = 3 if args.renderer == "numpy" else 1
        r = bench(args.bench, args.size, args.seed, repeats, args.renderer, args.spp, args.depth_range)
        near, far = r["depth_range_d"]
        print(
            f"flightpose synth: render {r['size'][0]}x{r['size'][1]} ({r['renderer']}), {r['frames']} frames over "
            f"{near:g}-{far:g} d: "
            f"median {r['median_ms']:.1f} ms, mean {r['mean_ms']:.1f} ms, p90 {r['p90_ms']:.1f} ms, "
            f"{r['frames_per_s']:.1f} frames/s"
        )
        return 0
    if args.out is None and args.preview is None:
        build_parser().error("give --out DIR (a dataset), --preview PNG (a contact sheet), or both")
    if args.out is not None:
        try:
            summary = generate(
                args.out,
                args.train_scenes,
                args.test_scenes,
                frames=args.frames,
                size=args.size,
                seed=args.seed,
                workers=args.workers,
                val_scenes=args.val_scenes,
                progress=not args.no_progress,
                shard=args.shard,
                depth_range_d=args.depth_range,
                noise_scale=args.noise_scale,
                renderer=args.renderer,
                spp=args.spp,
                frame_rate_hz=args.frame_rate,
                distortion=lens,
                p_earth_in_view=args.earth,
                bit_depth=args.bit_depth,
            )
        except SynthConfigError as exc:
            print(f"flightpose synth: {exc}", file=sys.stderr)
            return 2
        k, n = args.shard
        where = f"{args.out}:" if n == 1 else f"{args.out}: shard {k}/{n}: {summary['shard_frames']} of"
        print(
            f"flightpose synth: {where} {summary['frames']} frames "
            f"({summary['rendered']} sequences rendered, {summary['skipped']} already complete)"
        )
        if n > 1:
            waiting = [s for s in layout.SPLITS if s not in summary["listed"]]
            print(
                "flightpose synth: list files written: "
                + (", ".join(summary["listed"]) or "none")
                + (f"; {', '.join(waiting)} wait for the other shards" if waiting else "")
            )
    if args.preview is not None:
        sheet = write_preview(args.preview, seed=args.seed, size=args.size, distortion=lens)
        print(f"flightpose synth: contact sheet {sheet}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
