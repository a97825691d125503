"""The dataset writer: ``flightpose synth`` renders a SwissCube-like set in the exact BOP layout.

    OUT/models/obj_000001.ply, models/models_info.json, swisscube_bbox.json
    OUT/training.txt, validation.txt, testing.txt          (image paths relative to OUT)
    OUT/<split>/seq_XXXXXX/000000/rgb/NNNNNN.jpg
                                  mask_visib/NNNNNN_000000.png     (255 = visible)
                                  scene_gt.json, scene_camera.json, scene_gt_info.json

Deterministic: sequence i of a split is a pure function of (seed, split, i, frames, size), whichever
worker renders it, so the same arguments give the same files byte for byte. Resumable: every file is
written atomically (temporary file, then rename) and a sequence's completion marker
(``OUT/.synth/done/<split>_seq_XXXXXX``) is written last; a rerun skips marked sequences and renders
the others again from scratch. ``OUT/.synth/config.json`` records the arguments that fix the content
(seed, frames, size) and a rerun with other values is refused rather than mixing two sets.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from flightpose.camera import project_camera_points

from .render import NEAR_MM
from .scene import SceneConfig, SceneSampler, render_frame
from .target import OBJ_ID, build_swisscube, write_atomic, write_models

SPLITS = ("training", "validation", "testing")
FORMAT_VERSION = 1
JPEG_QUALITY = 95
STATE_DIR = ".synth"


class SynthConfigError(ValueError):
    """An output folder holds a set made with other content-defining arguments."""


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1) + "\n").encode()


def _bbox_xywh(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    if len(xs) == 0:
        return [-1, -1, 0, 0]  # BOP's value for an object with no pixels
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()), int(ys.min()), int(ys.max())
    return [x0, y0, x1 - x0 + 1, y1 - y0 + 1]


def gt_info(mask: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> dict:
    """scene_gt_info entry. bbox_obj is the silhouette's box, out of the image where truncated (from the
    projected vertices); px_count_all / _visib count in-image pixels (BOP's definitions: with one
    object and nothing in front of it they are equal, so visib_fract is 1 unless it is out of view)."""
    model = build_swisscube()
    X = model.vertices @ R.T + t
    X = X[X[:, 2] > NEAR_MM]
    u, v = project_camera_points(X, K).T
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


def sequence_dir(out: Path, split: str, index: int) -> Path:
    return out / split / f"seq_{index:06d}" / "000000"


def _marker(out: Path, split: str, index: int) -> Path:
    return out / STATE_DIR / "done" / f"{split}_seq_{index:06d}"


def render_sequence(out_dir: str, split: str, index: int, frames: int, size: int, seed: int) -> int:
    """Render and write one sequence; returns the number of frames written."""
    out = Path(out_dir)
    cfg = SceneConfig().with_size(size)
    sampler = SceneSampler(cfg, seed)
    scene = sequence_dir(out, split, index)
    states = sampler.sequence(frames, SPLITS.index(split), index)
    scene_gt, scene_camera, scene_info = {}, {}, {}
    for i, state in enumerate(states):
        image, mask, R, t, K = render_frame(state, cfg)
        ok, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        ok2, png = cv2.imencode(".png", mask.astype(np.uint8) * 255)
        if not (ok and ok2):
            raise RuntimeError(f"{scene}: OpenCV could not encode frame {i}")
        write_atomic(scene / "rgb" / f"{i:06d}.jpg", jpg.tobytes())
        write_atomic(scene / "mask_visib" / f"{i:06d}_000000.png", png.tobytes())
        scene_gt[str(i)] = [
            {
                "cam_R_m2c": [float(x) for x in R.ravel()],
                "cam_t_m2c": [float(x) for x in t.ravel()],
                "obj_id": OBJ_ID,
            }
        ]
        scene_camera[str(i)] = {"cam_K": [float(x) for x in K.ravel()], "depth_scale": 1.0}
        scene_info[str(i)] = [gt_info(mask, R, t, K)]
    write_atomic(scene / "scene_gt.json", _json_bytes(scene_gt))
    write_atomic(scene / "scene_camera.json", _json_bytes(scene_camera))
    write_atomic(scene / "scene_gt_info.json", _json_bytes(scene_info))
    write_atomic(_marker(out, split, index), b"")
    return len(states)


def _render_task(task) -> int:
    return render_sequence(*task)


def _worker_init() -> None:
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


def _check_config(out: Path, config: dict) -> None:
    path = out / STATE_DIR / "config.json"
    if path.is_file():
        found = json.loads(path.read_text())
        if found != config:
            raise SynthConfigError(
                f"{path}: this folder holds a set made with {found}; expected {config}. "
                "Use another --out, or the same --seed/--frames/--size to resume."
            )
    else:
        write_atomic(path, _json_bytes(config))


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
) -> dict:
    """Write (or complete) a BOP tree under out_dir.

    Returns {"rendered": sequences rendered now, "skipped": already complete, "frames": in the set}.
    """
    out = Path(out_dir)
    counts = {"training": int(train_scenes), "validation": int(val_scenes), "testing": int(test_scenes)}
    if min(counts.values()) < 0 or frames < 1 or size < 16:
        raise ValueError(
            "expected scene counts >= 0, frames >= 1, size >= 16; "
            f"found {counts}, frames {frames}, size {size}"
        )
    out.mkdir(parents=True, exist_ok=True)
    _check_config(
        out, {"format_version": FORMAT_VERSION, "seed": int(seed), "frames": int(frames), "size": int(size)}
    )
    write_models(out)
    tasks = [
        (str(out), split, i, int(frames), int(size), int(seed))
        for split in SPLITS
        for i in range(counts[split])
        if not _marker(out, split, i).is_file()
    ]
    total = sum(counts.values())
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=total * frames,
            initial=(total - len(tasks)) * frames,
            unit="frame",
            desc="synth",
            dynamic_ncols=True,
        )
    run_tasks(_render_task, tasks, workers, bar)
    for split in SPLITS:
        lines = [
            f"{split}/seq_{i:06d}/000000/rgb/{k:06d}.jpg" for i in range(counts[split]) for k in range(frames)
        ]
        write_atomic(out / f"{split}.txt", ("\n".join(lines) + "\n" if lines else "").encode())
    return {"rendered": len(tasks), "skipped": total - len(tasks), "frames": total * frames}


def write_preview(path, seed: int = 0, size: int = 1024, tile: int = 256, n: int = 16) -> Path:
    """A contact sheet of ``n`` frames from near (1 d) to far (10 d), each labelled with its depth."""
    from .scene import sample_sequence

    cfg = SceneConfig().with_size(size)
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


def bench(frames: int = 60, size: int = 1024, seed: int = 0, repeats: int = 3) -> dict:
    """Single-core render speed: ``frames`` frames spread over the depth range (one per sequence), each
    rendered ``repeats`` times; returns the median frame time (ms) and frames/s (encoding excluded)."""
    import time

    cv2.setNumThreads(1)
    cfg = SceneConfig().with_size(size)
    sampler = SceneSampler(cfg, seed)
    states = [sampler.sequence(1, 0, i)[0] for i in range(frames)]
    render_frame(states[0], cfg)  # caches: texture, noise bank, rays
    per_frame = []
    for s in states:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            render_frame(s, cfg)
            times.append(time.perf_counter() - t0)
        per_frame.append(min(times))
    ms = np.array(per_frame) * 1e3
    return {
        "size": size,
        "frames": frames,
        "median_ms": float(np.median(ms)),
        "mean_ms": float(ms.mean()),
        "p90_ms": float(np.percentile(ms, 90)),
        "frames_per_s": float(1e3 / ms.mean()),
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="flightpose synth",
        description=(
            "Render a SwissCube-like wide-depth-range dataset (1 d to 10 d) in the BOP layout. "
            "Deterministic for a seed; rerun the same command to resume an interrupted run."
        ),
    )
    p.add_argument("--out", type=Path, help="dataset root to write (created; resumed if it exists)")
    p.add_argument("--train-scenes", type=int, default=0, help="training sequences")
    p.add_argument("--val-scenes", type=int, default=0, help="validation sequences")
    p.add_argument("--test-scenes", type=int, default=0, help="testing sequences")
    p.add_argument("--frames", type=int, default=100, help="frames per sequence (SwissCube: 100)")
    p.add_argument("--size", type=int, default=1024, help="square image size; K scales with it (100° FOV)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: all cores)")
    p.add_argument("--preview", type=Path, help="also write a 16-frame near-to-far contact sheet PNG here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--bench", type=int, metavar="N", help="measure the single-core render speed on N frames")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.bench:
        r = bench(args.bench, args.size, args.seed)
        print(
            f"flightpose synth: render {r['size']}x{r['size']}, 1 core, {r['frames']} frames over 1-10 d: "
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
            )
        except SynthConfigError as exc:
            print(f"flightpose synth: {exc}", file=sys.stderr)
            return 2
        print(
            f"flightpose synth: {args.out}: {summary['frames']} frames "
            f"({summary['rendered']} sequences rendered, {summary['skipped']} already complete)"
        )
    if args.preview is not None:
        sheet = write_preview(args.preview, seed=args.seed, size=args.size)
        print(f"flightpose synth: contact sheet {sheet}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
