"""Target-free frames: what the camera sees when the target is not there, in the BOP layout.

    OUT/models/obj_000001.ply, models/models_info.json, swisscube_bbox.json   (as sim_link.synth)
    OUT/validation.txt, testing.txt                       (image paths relative to OUT)
    OUT/<split>/seq_KKKKKK/000000/rgb/NNNNNN.jpg          (sequence K = kind K of KINDS)
                                  scene_gt.json            {"N": []}: no object in the frame
                                  scene_camera.json        {"N": {"cam_K": [...], "depth_scale": 1.0}}
                                  scene_gt_info.json       {"N": []}
    OUT/empty_kinds.json   {"kinds": [...], "scenes": {"<split>/seq_KKKKKK/000000": kind}}

``flightpose.bop.reader.BopDataset.images(split)`` reads the frames (``split()`` yields one record per
object, so none here). The kinds, ``KINDS``, evenly over each split:

- ``black``: even frames exactly 0 (the independent client's frame), odd ones a dark sensor frame
  (read and shot noise through the gamma-2 curve);
- ``grey``: a uniform level; even frames exact, odd ones through the sensor;
- ``white``: a saturated or nearly saturated sensor (radiance 0.8–4 before exposure);
- ``noise``: i.i.d. uniform bytes (the client's frame), Gaussian noise around a level, or heavy
  sensor noise on a dark sky, in turn;
- ``stars``: the star field alone (the Earth and the Sun well out of view);
- ``earth_limb``: the Earth's limb and atmosphere crossing the view, lit by the Sun;
- ``earth_full``: the Earth filling the whole view (camera near nadir);
- ``sun_glare``: the Sun in or near the view (its glare), the Earth in view in a third of the frames.

The backdrop is sim_link.scene's (``render_backdrop``) and the sensor sim_link.sensor's
(``apply_sensor``, ``encode_jpeg``), with the sensor statistics of ``sample_sequence``
(``SensorConfig.draw``). Deterministic: frame i of kind k of a split is a pure
function of (seed, split, k, i, size); the same arguments give the same files byte for byte.
Resumable: a kind's marker (``OUT/.empty/done/``) is written after its last file, and a rerun renders
only the kinds without one.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from flightpose.bop import layout
from flightpose.core.geometry import random_rotation

from .scene import (
    EARTH_RADIUS_KM,
    FrameState,
    SceneConfig,
    _direction_at_angle,
    _random_unit,
    in_earth_shadow,
    render_backdrop,
)
from .sensor import SensorConfig, apply_sensor, encode_jpeg
from .synth import run_tasks
from .target import write_atomic, write_models

KINDS = ("black", "grey", "white", "noise", "stars", "earth_limb", "earth_full", "sun_glare")
#: kinds the no-target rule is never fitted on (``--family novel``): its false-pose rate on kinds it
#: never saw. A Sun disc of many sizes and places, the Sun at the frame's edge, a glare streak (sensor
#: smear), lens-flare ghosts, the Moon, a second lit object, an Earth limb with bright, saturating
#: clouds.
NOVEL_KINDS = (
    "sun_disc",
    "sun_edge",
    "glare_streak",
    "lens_flare",
    "moon",
    "bright_object",
    "earth_bright_clouds",
)
FAMILIES = {"fitted": KINDS, "novel": NOVEL_KINDS}
ALL_KINDS = KINDS + NOVEL_KINDS  # a kind's index here keys its frames and its sequence folder
SPLITS = ("validation", "testing")  # of flightpose.bop.reader.SPLITS; the index here keys frame_rng
KINDS_FILE = "empty_kinds.json"
FORMAT_VERSION = 1


class EmptySetError(ValueError):
    """Arguments out of range, or an output folder that holds a set made with other arguments."""


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1) + "\n").encode()


def frame_rng(seed: int, split: str, kind: str, index: int) -> np.random.Generator:
    """The generator of frame ``index`` of ``kind`` in ``split``: a pure function of the four."""
    key = [int(seed), 0xE3B7, SPLITS.index(split), ALL_KINDS.index(kind), int(index)]
    return np.random.default_rng(np.random.SeedSequence(key))


def _sensor(rng: np.random.Generator) -> dict:
    """Exposure, blur and noise drawn as sim_link.scene.sample_sequence draws them."""
    return SensorConfig().draw(rng)._asdict()


def _state(
    rng: np.random.Generator,
    cfg: SceneConfig,
    earth_angle: float | None,
    sun_angle: float | None,
) -> FrameState:
    """A FrameState with no target: the Earth's centre at ``earth_angle`` (rad) from the optical axis
    (``None``: behind the camera) and the Sun at ``sun_angle`` (``None``: out of the view, not in the
    Earth's shadow)."""
    dist = EARTH_RADIUS_KM + rng.uniform(*cfg.altitude_km)
    half_diag = math.radians(cfg.diagonal_fov_deg) / 2
    if earth_angle is None:
        rho = math.asin(EARTH_RADIUS_KM / dist)
        earth_angle = rng.uniform(min(math.pi, rho + half_diag + math.radians(8)), math.pi)
    earth = _direction_at_angle(rng, earth_angle) * dist
    for _ in range(200):
        if sun_angle is None:
            sun = _random_unit(rng)
            if sun[2] > math.cos(half_diag + math.radians(30)):  # keep the Sun's glare out of view
                continue
        else:
            sun = _direction_at_angle(rng, sun_angle)
        # the camera is outside the Earth's shadow; an Earth in view shows (part of) its day side
        if in_earth_shadow(earth, sun) or float(-earth @ sun) / dist < -0.5:
            if sun_angle is not None:
                sun_angle = rng.uniform(0.0, sun_angle + 1e-3)
            continue
        break
    stars = rng.standard_normal((cfg.n_stars, 3))
    stars /= np.linalg.norm(stars, axis=1, keepdims=True)
    flux = 10 ** (-0.4 * rng.uniform(0, 6.5, cfg.n_stars)) * 0.35
    return FrameState(
        R=np.eye(3),
        t_mm=np.zeros(3),
        earth_center_cam_km=earth,
        earth_rotation=random_rotation(rng),
        sun_dir_cam=sun,
        stars_cam=stars,
        star_flux=flux,
        **_sensor(rng),
    )


def _through_sensor(radiance: np.ndarray, state: FrameState) -> np.ndarray:
    return apply_sensor(np.ascontiguousarray(radiance, np.float32), state)


def render_empty(kind: str, rng: np.random.Generator, index: int, cfg: SceneConfig) -> np.ndarray:
    """One target-free (H, W, 3) uint8 BGR frame of ``kind`` (see the module docstring)."""
    w, h = cfg.width, cfg.height
    K = cfg.K
    half_diag = math.radians(cfg.diagonal_fov_deg) / 2
    if kind not in ALL_KINDS:
        raise EmptySetError(f"kind: expected one of {list(ALL_KINDS)}, found {kind!r}")
    if kind in NOVEL_KINDS:
        return _render_novel(kind, rng, cfg)
    if kind == "black":
        if index % 2 == 0:
            return np.zeros((h, w, 3), np.uint8)
        return _through_sensor(np.zeros((h, w, 3), np.float32), _state(rng, cfg, None, None))
    if kind == "grey":
        level = rng.uniform(0.02, 0.7)  # radiance; after the gamma-2 curve 36-213 of 255
        if index % 2 == 0:
            return np.full((h, w, 3), int(round(255 * math.sqrt(level))), np.uint8)
        state = _state(rng, cfg, None, None)._replace(exposure=1.0)
        return _through_sensor(np.full((h, w, 3), level, np.float32), state)
    if kind == "white":
        state = _state(rng, cfg, None, None)._replace(exposure=1.0)
        return _through_sensor(np.full((h, w, 3), rng.uniform(0.8, 4.0), np.float32), state)
    if kind == "noise":
        mode = index % 3
        if mode == 0:  # i.i.d. uniform bytes
            return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        if mode == 1:  # Gaussian around a level, colour or mono
            level, sigma = rng.uniform(20, 235), rng.uniform(5, 80)
            shape = (h, w, 3) if rng.random() < 0.5 else (h, w, 1)
            g = np.clip(level + sigma * rng.standard_normal(shape, dtype=np.float32), 0, 255)
            return np.broadcast_to(g.astype(np.uint8), (h, w, 3)).copy()
        # heavy sensor noise on a dark sky (a hot, high-gain sensor)
        state = _state(rng, cfg, None, None)._replace(
            read_noise=rng.uniform(0.01, 0.1), shot_noise=rng.uniform(0.01, 0.05), exposure=4.0
        )
        return _through_sensor(render_backdrop(state, K, w, h), state)
    if kind == "stars":
        state = _state(rng, cfg, None, None)
        state = state._replace(exposure=state.exposure * 2.0 ** rng.uniform(0.0, 3.0))  # faint stars too
        return _through_sensor(render_backdrop(state, K, w, h), state)
    dist_hint = EARTH_RADIUS_KM + cfg.altitude_km[1]
    rho_min = math.asin(EARTH_RADIUS_KM / dist_hint)  # the Earth's smallest angular radius
    if kind == "earth_limb":
        # the limb (at ρ from the Earth's centre) crosses the view: centre within ρ ± 0.8 half-FOV
        angle = rng.uniform(rho_min - 0.8 * half_diag, rho_min + 0.8 * half_diag)
        state = _state(rng, cfg, angle, None)
        return _through_sensor(render_backdrop(state, K, w, h), state)
    if kind == "earth_full":
        angle = rng.uniform(0.0, max(rho_min - half_diag - math.radians(3), 0.0))
        state = _state(rng, cfg, angle, None)
        return _through_sensor(render_backdrop(state, K, w, h), state)
    # sun_glare: the Sun within the view or up to 15° outside it
    earth_angle = rng.uniform(0.0, rho_min + 0.8 * half_diag) if rng.random() < 1 / 3 else None
    state = _state(rng, cfg, earth_angle, rng.uniform(0.0, half_diag + math.radians(15)))
    radiance = render_backdrop(state, K, w, h)
    if rng.random() < 0.5:  # stray light: a broad veiling halo around the Sun (lens and baffle scatter)
        radiance += _halo(state.sun_dir_cam, K, w, h, rng.uniform(0.005, 0.3), rng.uniform(0.05, 0.4))
    return _through_sensor(radiance, state)


def _pixel_of(direction: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Where a camera-frame direction lands on the image (pixel-edge coordinates; any z > 0)."""
    return direction[:2] / max(float(direction[2]), 1e-6) * np.diag(K)[:2] + K[:2, 2]


def _disc(w: int, h: int, centre, radius: float, soft: float = 1.0) -> np.ndarray:
    """(H, W) float32 coverage of a disc, its edge a ``soft``-pixel ramp."""
    x = np.arange(w, dtype=np.float32) + 0.5 - np.float32(centre[0])
    y = np.arange(h, dtype=np.float32) + 0.5 - np.float32(centre[1])
    r = np.sqrt(x[None, :] ** 2 + y[:, None] ** 2)
    return np.clip((np.float32(radius) - r) / np.float32(max(soft, 1e-3)) + 0.5, 0.0, 1.0)


def _render_sun_kind(
    kind: str, rng: np.random.Generator, cfg: SceneConfig, half_diag: float, half_side: float, rho_min: float
) -> np.ndarray:
    """One frame of "sun_disc", "sun_edge", "glare_streak" or "lens_flare": the Sun in (or at the edge
    of) the frame, its disc as the optics spread it, and the kind's artefact."""
    w, h, K = cfg.width, cfg.height, cfg.K
    if kind == "sun_edge":  # the Sun's centre within ±4° of a side of the frame
        sun_angle = half_side + math.radians(rng.uniform(-4.0, 4.0))
    else:
        sun_angle = rng.uniform(0.0, 0.9 * half_side)
    earth_angle = rng.uniform(0.0, rho_min + 0.8 * half_diag) if rng.random() < 0.25 else None
    state = _state(rng, cfg, earth_angle, sun_angle)
    radiance = render_backdrop(state, K, w, h)
    sun = state.sun_dir_cam
    # the Sun's disc as the optics spread it: a core of many sizes and a halo
    core = rng.uniform(0.004, 0.08)  # rad: ~3 to ~70 px at 1024²
    radiance += _halo(sun, K, w, h, rng.uniform(0.5, 8.0), core)
    if kind != "sun_edge" or rng.random() < 0.5:
        radiance += _halo(sun, K, w, h, rng.uniform(0.01, 0.2), rng.uniform(0.1, 0.5))
    if sun[2] > 0:
        c = _pixel_of(sun, K)
        if kind == "glare_streak":  # smear: a saturated column (frame transfer) and a diagonal streak
            _add_glare_streak(radiance, c, rng)
        if kind == "lens_flare":  # ghosts along the line from the source through the image centre
            _add_lens_flare(radiance, c, rng)
    return _through_sensor(radiance, state)


def _add_moon(radiance: np.ndarray, centre: np.ndarray, rng: np.random.Generator) -> None:
    """Add a textured, half-lit grey disc at pixel ``centre`` to ``radiance`` (H, W, 3), in place."""
    h, w = radiance.shape[:2]
    r = rng.uniform(12.0, 0.25 * w)
    disc = _disc(w, h, centre, r, soft=1.0)
    texture = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), max(1.0, r / 12))
    light = np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a)])
    x = (np.arange(w, dtype=np.float32) + 0.5 - np.float32(centre[0])) / np.float32(r)
    y = (np.arange(h, dtype=np.float32) + 0.5 - np.float32(centre[1])) / np.float32(r)
    shade = np.clip(0.5 + 0.9 * (x[None, :] * light[0] + y[:, None] * light[1]), 0.0, 1.0)
    albedo = np.float32(rng.uniform(0.08, 0.5)) * (1.0 + 0.6 * texture / (np.abs(texture).max() + 1e-6))
    radiance += (disc * shade * albedo)[..., None] * np.array([0.95, 0.97, 1.0], np.float32)


def _add_bright_object(radiance: np.ndarray, centre: np.ndarray, rng: np.random.Generator) -> None:
    """Add a lit convex polygon (a panel, a piece of debris) or a rod at pixel ``centre``, its faces
    flat-shaded, to ``radiance`` (H, W, 3), in place."""
    h, w = radiance.shape[:2]
    size = rng.uniform(8.0, 0.15 * w)
    n = int(rng.integers(3, 9))
    angles = np.sort(rng.uniform(0, 2 * math.pi, n))
    stretch = rng.uniform(1.0, 6.0)
    pts = np.stack([np.cos(angles) * size * stretch, np.sin(angles) * size], 1)
    rot = rng.uniform(0, math.pi)
    Rz = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]])
    poly = (pts @ Rz.T + centre).astype(np.int32)
    layer = np.zeros((h, w), np.float32)
    cv2.fillConvexPoly(layer, cv2.convexHull(poly), 1.0, cv2.LINE_AA)
    if rng.random() < 0.5:  # a second facet, in another shade: a box corner's two lit sides
        cut = poly.copy()
        cut[: n // 2] = centre.astype(np.int32)
        half = np.zeros((h, w), np.float32)
        cv2.fillConvexPoly(half, cv2.convexHull(cut), 1.0, cv2.LINE_AA)
        layer = np.maximum(layer * 0.55, half)
    colour = np.array(rng.uniform(0.4, 1.0, 3), np.float32) * np.float32(rng.uniform(0.05, 1.5))
    radiance += cv2.GaussianBlur(layer, (0, 0), 0.7)[..., None] * colour


def _render_novel(kind: str, rng: np.random.Generator, cfg: SceneConfig) -> np.ndarray:
    """One frame of a kind of ``NOVEL_KINDS`` (the module's ``render_empty`` dispatches here)."""
    w, h, K = cfg.width, cfg.height, cfg.K
    half_diag = math.radians(cfg.diagonal_fov_deg) / 2
    half_side = math.atan(0.5 * w / float(K[0, 0]))  # the half-FOV across a side
    dist_hint = EARTH_RADIUS_KM + cfg.altitude_km[1]
    rho_min = math.asin(EARTH_RADIUS_KM / dist_hint)
    if kind == "earth_bright_clouds":  # the limb in view, over-exposed 2-6x: clouds saturate
        angle = rng.uniform(rho_min - 0.8 * half_diag, rho_min + 0.8 * half_diag)
        state = _state(rng, cfg, angle, None)
        state = state._replace(exposure=state.exposure * rng.uniform(2.0, 6.0))
        return _through_sensor(render_backdrop(state, K, w, h), state)
    if kind in ("sun_disc", "sun_edge", "glare_streak", "lens_flare"):
        return _render_sun_kind(kind, rng, cfg, half_diag, half_side, rho_min)
    state = _state(rng, cfg, None, None)
    radiance = render_backdrop(state, K, w, h)
    centre = np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h])
    if kind == "moon":
        _add_moon(radiance, centre, rng)
    else:  # bright_object
        _add_bright_object(radiance, centre, rng)
    return _through_sensor(radiance, state)


def _add_glare_streak(radiance: np.ndarray, c: np.ndarray, rng: np.random.Generator) -> None:
    """Add the Sun's smear at pixel ``c`` to ``radiance`` (H, W, 3), in place: a saturated column
    (frame transfer) and a diagonal streak."""
    h, w = radiance.shape[:2]
    x0 = int(np.clip(round(c[0]), 0, w - 1))
    band = max(1, int(rng.integers(1, 6)))
    radiance[:, max(0, x0 - band) : x0 + band] += np.float32(rng.uniform(0.3, 3.0))
    angle = rng.uniform(0.0, math.pi)
    streak = np.zeros((h, w), np.float32)
    d = np.array([math.cos(angle), math.sin(angle)]) * 2 * max(w, h)
    p0, p1 = (c - d).astype(int), (c + d).astype(int)
    cv2.line(
        streak,
        tuple(int(v) for v in p0),
        tuple(int(v) for v in p1),
        1.0,
        int(rng.integers(2, 12)),
    )
    radiance += cv2.GaussianBlur(streak, (0, 0), rng.uniform(1.0, 6.0))[..., None] * np.float32(
        rng.uniform(0.2, 1.5)
    )


def _add_lens_flare(radiance: np.ndarray, c: np.ndarray, rng: np.random.Generator) -> None:
    """Add lens-flare ghosts to ``radiance`` (H, W, 3), in place, along the line from the source at
    pixel ``c`` through the image centre."""
    h, w = radiance.shape[:2]
    centre = np.array([w / 2, h / 2])
    for _ in range(int(rng.integers(3, 8))):
        at = centre + (centre - c) * rng.uniform(-1.2, 1.6)
        r = rng.uniform(6.0, 0.12 * w)
        ghost = _disc(w, h, at, r, soft=rng.uniform(1.0, 0.3 * r))
        tint = np.array(rng.uniform(0.5, 1.0, 3), np.float32)
        radiance += ghost[..., None] * tint * np.float32(rng.uniform(0.02, 0.3))


def _halo(sun: np.ndarray, K: np.ndarray, w: int, h: int, gain: float, width_rad: float) -> np.ndarray:
    """Veiling glare ``gain / (1 + (θ / width)²)``, θ the angle from the Sun: (H, W, 3) float32."""
    x = (np.arange(w, dtype=np.float32) + 0.5 - np.float32(K[0, 2])) / np.float32(K[0, 0])
    y = (np.arange(h, dtype=np.float32) + 0.5 - np.float32(K[1, 2])) / np.float32(K[1, 1])
    X, Y = np.meshgrid(x, y)
    cos = (X * sun[0] + Y * sun[1] + sun[2]) / np.sqrt(X * X + Y * Y + 1)
    theta = np.arccos(np.clip(cos, -1.0, 1.0))
    g = np.float32(gain) / (1.0 + (theta / np.float32(width_rad)) ** 2)
    return g[..., None] * np.array([0.93, 0.97, 1.0], np.float32)


def frames_per_kind(frames: int, kinds: tuple[str, ...] = KINDS) -> int:
    """``frames`` per split spread evenly over ``kinds`` (rounded up to a multiple of their number)."""
    return -(-int(frames) // len(kinds))


def scene_dir(out: Path, split: str, kind: str) -> Path:
    return layout.sequence_dir(out, split, ALL_KINDS.index(kind))


def render_kind(out_dir: str, split: str, kind: str, n: int, size: int, seed: int) -> int:
    """Render and write the ``n`` frames of one kind of a split; returns ``n``."""
    out = Path(out_dir)
    cfg = SceneConfig().with_size(size)
    scene = scene_dir(out, split, kind)
    K = [float(x) for x in cfg.K.ravel()]
    for i in range(n):
        image = render_empty(kind, frame_rng(seed, split, kind, i), i, cfg)
        write_atomic(layout.rgb_path(scene, i), encode_jpeg(image, cfg.sensor.jpeg_quality))
    ids = [str(i) for i in range(n)]
    write_atomic(layout.scene_gt_path(scene), _json_bytes({i: [] for i in ids}))
    write_atomic(
        layout.scene_camera_path(scene), _json_bytes({i: {"cam_K": K, "depth_scale": 1.0} for i in ids})
    )
    write_atomic(layout.scene_gt_info_path(scene), _json_bytes({i: [] for i in ids}))
    write_atomic(_marker(out, split, kind), b"")
    return n


def _marker(out: Path, split: str, kind: str) -> Path:
    return out / ".empty" / "done" / f"{split}_{kind}"


def _task(task) -> int:
    return render_kind(*task)


def _checked_config(out: Path, frames: int, size: int, seed: int, splits, family: str) -> tuple[dict, int]:
    """The set's config ({format_version, seed, per_kind, size[, family]}) and its frames per kind,
    after checking the arguments and that ``out`` holds no set made with another config."""
    if frames < 1 or size < 16 or not splits or any(s not in SPLITS for s in splits):
        raise EmptySetError(
            f"expected frames >= 1, size >= 16, splits among {list(SPLITS)}; "
            f"found frames {frames}, size {size}, splits {list(splits)}"
        )
    if family not in FAMILIES:
        raise EmptySetError(f"family: expected one of {list(FAMILIES)}, found {family!r}")
    n = frames_per_kind(frames, FAMILIES[family])
    config = {"format_version": FORMAT_VERSION, "seed": int(seed), "per_kind": n, "size": int(size)}
    if family != "fitted":
        config["family"] = family
    cfg_path = out / ".empty" / "config.json"
    if cfg_path.is_file() and json.loads(cfg_path.read_text()) != config:
        raise EmptySetError(
            f"{cfg_path}: this folder holds a set made with {json.loads(cfg_path.read_text())}; "
            f"expected {config}. Use another --out."
        )
    return config, n


def _write_lists(out: Path, kinds: tuple[str, ...], n: int) -> None:
    """Each split's image list (a split is listed once all its kinds are written, this run or an earlier
    one) and OUT/empty_kinds.json, the kind of every listed scene."""
    scenes = {}
    for split in SPLITS:
        images = []
        if all(_marker(out, split, kind).is_file() for kind in kinds):
            for kind in kinds:
                scene = scene_dir(out, split, kind)
                scenes[scene.relative_to(out).as_posix()] = kind
                images += [layout.rgb_path(scene, i) for i in range(n)]
        write_atomic(layout.list_file_path(out, split), layout.list_file_bytes(out, images))
    write_atomic(out / KINDS_FILE, _json_bytes({"kinds": list(kinds), "scenes": scenes}))


def generate_empty(
    out_dir,
    frames: int = 1000,
    size: int = 1024,
    seed: int = 0,
    workers: int = 1,
    splits: tuple[str, ...] = SPLITS,
    progress: bool = True,
    family: str = "fitted",
) -> dict:
    """Write a target-free BOP tree: ``frames`` per split (evenly over the kinds of ``family``: KINDS,
    the ones the no-target rule is fitted on, or NOVEL_KINDS, held out from it) in each of ``splits``.

    Returns {"frames": frames written per split, "per_kind": frames per kind and split, "splits"}.
    A folder made with other (frames, size, seed) is refused (EmptySetError) rather than mixed.
    """
    out = Path(out_dir)
    config, n = _checked_config(out, frames, size, seed, splits, family)
    kinds = FAMILIES[family]
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / ".empty" / "config.json", _json_bytes(config))
    write_models(out)
    tasks = [
        (str(out), split, kind, n, int(size), int(seed))
        for split in splits
        for kind in kinds
        if not _marker(out, split, kind).is_file()  # resumable: a kind written whole is kept
    ]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks) * n, unit="frame", desc="empty", dynamic_ncols=True)
    run_tasks(_task, tasks, workers, bar)
    _write_lists(out, kinds, n)
    return {"frames": n * len(kinds), "per_kind": n, "splits": list(splits), "rendered": len(tasks)}


def load_kinds(root: str | Path) -> dict[str, str]:
    """{scene id ("testing/seq_000000/000000"): kind} from OUT/empty_kinds.json ({} when absent)."""
    path = Path(root) / KINDS_FILE
    if not path.is_file():
        return {}
    data = json.loads(path.read_text())
    scenes = data.get("scenes") if isinstance(data, dict) else None
    if not isinstance(scenes, dict):
        raise EmptySetError(
            f"{path}: scenes: expected an object of scene id -> kind, found {type(scenes).__name__}"
        )
    return {str(k): str(v) for k, v in scenes.items()}


def write_preview(
    path, seed: int = 0, size: int = 1024, tile: int = 192, per_kind: int = 4, kinds=KINDS
) -> Path:
    """A contact sheet: one row per kind, ``per_kind`` frames each (testing split), labelled."""
    cfg = SceneConfig().with_size(size)
    rows = []
    for kind in kinds:
        tiles = []
        for i in range(per_kind):
            img = render_empty(kind, frame_rng(seed, "testing", kind, i), i, cfg)
            img = cv2.resize(img, (tile, tile), interpolation=cv2.INTER_AREA)
            cv2.putText(img, kind, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 200, 255), 1, cv2.LINE_AA)
            tiles.append(img)
        rows.append(np.hstack(tiles))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.vstack(rows)):
        raise RuntimeError(f"{path}: OpenCV could not write the contact sheet")
    return path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim_link.empty",
        description=(
            "Render a target-free set (black, grey, white, noise, stars, Earth limb, Earth filling the view, "
            "Sun glare) in the BOP layout, for the no-target decision. Deterministic for a seed."
        ),
    )
    p.add_argument("--out", type=Path, help="dataset root to write")
    p.add_argument(
        "--frames",
        type=int,
        default=1000,
        help="frames per split, evenly over the kinds (default: %(default)s)",
    )
    p.add_argument(
        "--size",
        type=int,
        default=1024,
        help="square image size; K scales with it, 100° FOV (default: %(default)s)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the frames (default: %(default)s)")
    p.add_argument(
        "--splits",
        default="validation,testing",
        help="comma-separated, of validation,testing (default: %(default)s)",
    )
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: all cores)")
    p.add_argument(
        "--family",
        choices=tuple(FAMILIES),
        default="fitted",
        help="the kinds: fitted (those the no-target rule is fitted on) or novel (held out from it: "
        "Sun discs, the Sun at the edge, glare streaks, lens flare, the Moon, a second lit object, "
        "bright clouds) (default: %(default)s)",
    )
    p.add_argument("--preview", type=Path, help="write a contact sheet PNG (one row per kind) here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.out is None and args.preview is None:
        build_parser().error("give --out DIR (a dataset), --preview PNG (a contact sheet), or both")
    if args.out is not None:
        try:
            s = generate_empty(
                args.out,
                args.frames,
                args.size,
                args.seed,
                args.workers,
                tuple(x for x in args.splits.split(",") if x),
                not args.no_progress,
                args.family,
            )
        except EmptySetError as exc:
            print(f"sim_link.empty: {exc}", file=sys.stderr)
            return 2
        print(
            f"sim_link.empty: {args.out}: {s['frames']} target-free frames per split "
            f"({s['per_kind']} per kind) in {', '.join(s['splits'])}"
        )
    if args.preview is not None:
        sheet = write_preview(args.preview, args.seed, args.size, kinds=FAMILIES[args.family])
        print(f"sim_link.empty: contact sheet {sheet}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
