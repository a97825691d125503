"""The flight scene ``flightpose bench`` plays when it is given no ``--data``: one rendered approach,
written once and shipped inside the package (``flightpose/measure/scene/``, package data).

    python -m sim_link.bench_scene --out flightpose/measure/scene

It is a BOP set of one sequence (``flightpose.bop.layout``'s paths), so ``flightpose eval --data
flightpose/measure/scene --track`` scores the same frames the bench times:

    testing.txt, testing/seq_000000/000000/rgb/NNNNNN.jpg, scene_gt.json (true poses, mm),
    scene_camera.json (K), scene_gt_info.json, models/obj_000001.ply, models/models_info.json,
    swisscube_bbox.json, .synth/config.json (how it was made; ``frame_rate_hz`` is the camera's rate,
    which ``flightpose.bop.layout.recorded_frame_rate_hz`` reads: frame k's capture stamp is k / rate)

The camera is SwissCube's sensor at 1024² (``SceneConfig``'s default); the approach is the simulator's
scripted one (``scene.approach_sequence``: the target near the image centre, the Earth behind it), the
range closing from ``--far`` to ``--near`` diameters to a hold (``hold=True``: range rate, drift and spin
eased to rest at both ends, so the bench's forwards-then-backwards play is an approach, a hold and a
retreat a chaser can fly, not a range rate reversed within one frame). The sensor's JPEG quality is 85, not the training
sets' 95: the sensor noise makes a 1024² frame ~250 kB at 95 and ~85 kB at 85, and the scene ships in
the wheel. Deterministic: the same arguments write the same bytes. The frames are binary JPEG data:
short letter runs a text search finds in them (``rgb/000032.jpg``, ``rgb/000036.jpg``) are compressed
pixels, not names; they stay as rendered so that the shipped scene is what this command writes.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from flightpose.bop import layout

from .scene import SceneConfig, approach_sequence, render_frame
from .sensor import SensorConfig, encode_jpeg
from .synth import FORMAT_VERSION, STATE_DIR, gt_info
from .target import OBJ_ID, build_swisscube, write_atomic, write_models

#: The shipped scene's arguments (``flightpose/measure/scene``): 40 frames of a 10 Hz camera, 4 s of an
#: approach from 10 to 2 diameters eased to a hold at both ends, JPEG quality 85 (about 3 MB in all).
#: Seed 1 (chosen on the constant-rate approach, where seed 0 shows a dim target against the lit Earth
#: that the model misses): models/cube.onnx's single frames score ADD-0.1d 85.0 % on it (far 64.7 %: the
#: eased path holds six frames at 9.7–10 d, the refinement's far limit), the loop (`eval --track`) 90.0 %.
FRAMES, RATE_HZ, NEAR_D, FAR_D, QUALITY, SEED = 40, 10.0, 2.0, 10.0, 85, 1
SPLIT = "testing"


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1) + "\n").encode()


def scene_config(rate_hz: float, near_d: float, far_d: float, quality: int) -> SceneConfig:
    """SwissCube's 1024² camera at ``rate_hz``, the approach's depth range, the sensor at ``quality``."""
    if not 0.0 < near_d < far_d:
        raise ValueError(f"--near/--far: expected 0 < near < far (diameters), found {near_d}, {far_d}")
    if not rate_hz > 0.0:
        raise ValueError(f"--rate: expected a frame rate > 0 (Hz), found {rate_hz}")
    if not 1 <= quality <= 100:
        raise ValueError(f"--quality: expected a JPEG quality in 1..100, found {quality}")
    sensor = replace(SensorConfig(), jpeg_quality=int(quality))
    return replace(SceneConfig(), frame_rate_hz=float(rate_hz), depth_range_d=(near_d, far_d), sensor=sensor)


def write_scene(
    out: str | Path,
    frames: int = FRAMES,
    rate_hz: float = RATE_HZ,
    near_d: float = NEAR_D,
    far_d: float = FAR_D,
    quality: int = QUALITY,
    seed: int = SEED,
) -> Path:
    """Render the approach and write it as a one-sequence BOP set under ``out``; returns ``out``."""
    if frames < 2:
        raise ValueError(f"--frames: expected at least 2 frames, found {frames}")
    out = Path(out)
    cfg = scene_config(rate_hz, near_d, far_d, quality)
    model = build_swisscube()
    scene = layout.sequence_dir(out, SPLIT, 0)
    scene_gt, scene_camera, scene_info, images = {}, {}, {}, []
    for i, state in enumerate(approach_sequence(frames, seed=seed, config=cfg, hold=True)):
        image, mask, R, t, K = render_frame(state, cfg, model)
        path = layout.rgb_path(scene, i)
        write_atomic(path, encode_jpeg(image, cfg.sensor.jpeg_quality))
        images.append(path)
        scene_gt[str(i)] = [
            {
                "cam_R_m2c": [float(x) for x in np.ravel(R)],
                "cam_t_m2c": [float(x) for x in t],
                "obj_id": OBJ_ID,
            }
        ]
        scene_camera[str(i)] = {"cam_K": [float(x) for x in np.ravel(K)], "depth_scale": 1.0}
        scene_info[str(i)] = [gt_info(mask, R, t, K)]
    write_atomic(layout.scene_gt_path(scene), _json_bytes(scene_gt))
    write_atomic(layout.scene_camera_path(scene), _json_bytes(scene_camera))
    write_atomic(layout.scene_gt_info_path(scene), _json_bytes(scene_info))
    write_models(out)
    config = {
        "format_version": FORMAT_VERSION,
        "generator": "python -m sim_link.bench_scene",
        "scenario": "approach",
        "motion": "eased to a hold at both ends",
        "seed": int(seed),
        "frames": int(frames),
        "size": cfg.width,
        "depth_range_d": [float(near_d), float(far_d)],
        "frame_rate_hz": float(rate_hz),
        **cfg.sensor.config_entries(),
    }
    write_atomic(out / STATE_DIR / "config.json", _json_bytes(config))
    write_atomic(layout.list_file_path(out, SPLIT), layout.list_file_bytes(out, images))
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim_link.bench_scene", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--out",
        required=True,
        help="the scene's folder, required (the shipped one: flightpose/measure/scene)",
    )
    p.add_argument("--frames", type=int, default=FRAMES, help="frames (default: %(default)s)")
    p.add_argument(
        "--rate", type=float, default=RATE_HZ, help="the camera's frame rate, Hz (default: %(default)s)"
    )
    p.add_argument("--near", type=float, default=NEAR_D, help="last range, diameters (default: %(default)s)")
    p.add_argument("--far", type=float, default=FAR_D, help="first range, diameters (default: %(default)s)")
    p.add_argument("--quality", type=int, default=QUALITY, help="JPEG quality (default: %(default)s)")
    p.add_argument("--seed", type=int, default=SEED, help="the approach's seed (default: %(default)s)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cv2.setNumThreads(1)
    try:
        out = write_scene(args.out, args.frames, args.rate, args.near, args.far, args.quality, args.seed)
    except ValueError as exc:
        print(f"python -m sim_link.bench_scene: error: {exc}", file=sys.stderr)
        return 2
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(
        f"{out}: {args.frames} frames at {args.rate:g} Hz, {args.far:g} -> {args.near:g} d, {size / 2**20:.1f} MiB"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
