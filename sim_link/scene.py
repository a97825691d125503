"""The simulated world around the target: camera, Sun, Earth, stars, motion, and the sensor.

Frames are sampled as *sequences* of smooth relative motion (SwissCube's layout: 100 frames a
sequence). Across a set, by construction:

- the depth t_z is uniform over [1 d, 10 d]: along a sequence it is a triangle wave of a phase that
  starts uniformly over its period, and a triangle wave of a uniform phase is uniform;
- the attitude is uniform on SO(3): R_k = exp(k [ω]) R_0 with R_0 uniform (Haar is left-invariant);
- the target's centre moves smoothly over the image; some sequences let it leave the frame partly.

The world frame of a sequence is the camera frame of its first frame. The Earth (radius 6371 km, the
camera 400–800 km above it) is in view in a fraction ``SceneConfig.p_earth_in_view`` of the sequences
(half by default; the draw leaves the target's motion as it is, ``_draw_world``); the Sun is a
directional light (irradiance 1), the Earth lights the target by reflection (albedo 0.3, phase and
solid angle), and frames where the target is in the Earth's shadow are dropped. The sensor
(``sim_link.sensor``) applies an exposure gain, optics blur, shot and read noise, a gamma-2 tone curve
and clipping (over-exposure).

``render_frame(state)`` returns ``(bgr_image, visib_mask, R, t_mm, K)``; ``SceneSampler`` draws
sequences; ``approach_sequence`` is a scripted approach from 10 d to 1 d for live camera links.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import NamedTuple

import cv2
import numpy as np

from flightpose.core.camera import project_camera_points
from flightpose.core.distortion import PINHOLE, Distortion
from flightpose.core.geometry import random_rotation, rodrigues_to_matrix
from flightpose.core.intrinsics import SWISSCUBE_SENSOR, intrinsics_from_fov

from .lens import lens_canvas
from .render import Lights, render_target
from .sensor import SensorConfig, apply_sensor
from .target import TargetModel, build_swisscube

EARTH_RADIUS_KM = 6371.0
#: The frame rate the motion's per-frame rates (``SceneConfig``) are stated at: the rate the project's
#: sets are read at (``flightpose eval --track``: image id / 5 Hz) unless their config says otherwise.
REFERENCE_FRAME_RATE_HZ = 5.0
EARTH_ALBEDO = 0.3
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
SUN_IRRADIANCE_BGR = np.array([0.93, 0.97, 1.0], np.float32)
#: The Earth's probability the sequences' random streams are laid out at: a sequence's coin and world are
#: drawn as at this probability whatever ``p_earth_in_view``, so its motion and sensor never depend on it.
REFERENCE_P_EARTH_IN_VIEW = 0.5


@dataclass(frozen=True)
class SceneConfig:
    """Camera, depth range and world statistics. Defaults reproduce SwissCube's set-up: its sensor
    (``flightpose.core.intrinsics.SWISSCUBE_SENSOR``, rendered with the unrounded K) and its target."""

    width: int = SWISSCUBE_SENSOR.width
    height: int = SWISSCUBE_SENSOR.height
    diagonal_fov_deg: float = SWISSCUBE_SENSOR.diagonal_fov_deg
    diameter_mm: float = build_swisscube().diameter  # body diagonal, the unit of depth_range_d
    depth_range_d: tuple[float, float] = (1.0, 10.0)
    p_earth_in_view: float = REFERENCE_P_EARTH_IN_VIEW  # the fraction of sequences with the Earth in view
    p_truncated_sequence: float = 0.15
    altitude_km: tuple[float, float] = (400.0, 800.0)
    # the motion's rates are per frame at REFERENCE_FRAME_RATE_HZ (SwissCube's sequences); a camera at
    # another frame_rate_hz samples the same motion more or less often
    rotation_rate_deg: tuple[float, float] = (0.5, 3.0)  # per reference frame
    depth_phase_rate: tuple[float, float] = (0.0015, 0.006)  # of the depth period per reference frame
    frame_rate_hz: float = 5.0
    n_stars: int = 2500
    # the sensor's statistics (exposure, blur, noise, JPEG quality): sim_link.sensor
    sensor: SensorConfig = SensorConfig()
    # the lens (flightpose.core.distortion; sim_link.lens renders through it): K is its pinhole part
    distortion: Distortion = PINHOLE

    @property
    def K(self) -> np.ndarray:
        return intrinsics_from_fov(self.width, self.height, self.diagonal_fov_deg)

    def with_size(self, size: int | tuple[int, int]) -> SceneConfig:
        """The same camera (same diagonal field of view) at another resolution: ``size`` square, or
        (width, height)."""
        w, h = (size, size) if isinstance(size, int) else size
        return replace(self, width=int(w), height=int(h))


class FrameState(NamedTuple):
    """Everything needed to render one frame, deterministically."""

    R: np.ndarray  # (3, 3) model → camera
    t_mm: np.ndarray  # (3,)
    earth_center_cam_km: np.ndarray
    earth_rotation: np.ndarray  # (3, 3) camera → Earth-fixed, for the texture
    sun_dir_cam: np.ndarray  # unit, towards the Sun
    stars_cam: np.ndarray  # (N, 3) unit directions
    star_flux: np.ndarray  # (N,)
    exposure: float
    blur_sigma_px: float
    read_noise: float
    shot_noise: float
    noise_offset: tuple[int, int]


class RenderedFrame(NamedTuple):
    image: np.ndarray  # (H, W, 3) uint8 BGR
    mask: np.ndarray  # (H, W) bool visible mask
    R: np.ndarray
    t_mm: np.ndarray
    K: np.ndarray


# ------------------------------------------------------------------------------------ world geometry


def _tri(x):
    """Triangle wave of period 2 with values in [0, 1]."""
    return 1.0 - np.abs(np.mod(x, 2.0) - 1.0)


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    return rodrigues_to_matrix(np.asarray(axis, float) / np.linalg.norm(axis) * angle)


def _direction_at_angle(rng: np.random.Generator, angle: float) -> np.ndarray:
    """A unit vector at ``angle`` from the optical axis (+z), uniform azimuth."""
    az = rng.uniform(0, 2 * np.pi)
    return np.array([math.sin(angle) * math.cos(az), math.sin(angle) * math.sin(az), math.cos(angle)])


def in_earth_shadow(earth_center_km: np.ndarray, sun_dir: np.ndarray) -> bool:
    """Cylindrical shadow test for a point at the origin (the target, metres from the camera)."""
    c = -np.asarray(earth_center_km, float)  # the target relative to the Earth's centre
    along = float(c @ sun_dir)
    return along < 0 and float(np.linalg.norm(c - along * sun_dir)) < EARTH_RADIUS_KM


def earthshine(earth_center_km: np.ndarray, sun_dir: np.ndarray) -> np.ndarray:
    """Irradiance (BGR) reflected by the Earth onto a surface facing it: A·E_sun·sin²ρ·(1+cos φ)/2."""
    dist = float(np.linalg.norm(earth_center_km))
    sin2 = (EARTH_RADIUS_KM / dist) ** 2
    phase = 0.5 * (1.0 + float(-np.asarray(earth_center_km) @ sun_dir) / dist)
    return EARTH_ALBEDO * sin2 * phase * SUN_IRRADIANCE_BGR * np.array([1.0, 0.93, 0.85], np.float32)


# ----------------------------------------------------------------------------------------- sequences


class SceneSampler:
    """Draws sequences of FrameStates. Sequence ``i`` of a sampler is a pure function of (seed, i)."""

    def __init__(self, config: SceneConfig = SceneConfig(), seed: int = 0):
        self.config = config
        self.seed = int(seed)

    def rng(self, *key: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, *[int(k) for k in key]]))

    def sequence(self, n_frames: int, split: int, index: int) -> list[FrameState]:
        """``n_frames`` accepted frames of sequence ``index`` of ``split``; frames in shadow are dropped.

        The starting depth phase of sequence i is ``frac(c + i·φ)`` (φ the golden ratio, c uniform per
        split): uniform for each sequence, and well spread over the sequences of any set.
        """
        c = self.rng(split, 0x0DE9).random()
        phase = 2.0 * ((c + index * GOLDEN) % 1.0)
        return sample_sequence(self.rng(split, index), n_frames, self.config, depth_phase=phase)

    def poses(self, n_frames: int, split: int, index: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """The (R, t_mm) of a sequence, without rendering."""
        return [(s.R, s.t_mm) for s in self.sequence(n_frames, split, index)]


def _sample_world(rng: np.random.Generator, cfg: SceneConfig, earth_in_view: bool):
    alt = rng.uniform(*cfg.altitude_km)
    dist = EARTH_RADIUS_KM + alt
    rho = math.asin(EARTH_RADIUS_KM / dist)  # angular radius of the Earth
    half_fov = math.radians(cfg.diagonal_fov_deg) / 2
    if earth_in_view:
        angle = rng.uniform(max(0.0, rho - math.radians(35)), rho + half_fov - math.radians(4))
    else:
        angle = rng.uniform(min(math.pi, rho + half_fov + math.radians(8)), math.pi)
    earth_dir = _direction_at_angle(rng, angle)
    # Mostly from behind the camera (a lit target), sometimes from anywhere (back-lit, glare).
    for _ in range(100):
        sun = _random_unit(rng)
        if rng.random() < 0.75 and sun[2] > 0.3:
            continue
        if not in_earth_shadow(earth_dir * dist, sun):
            break
    orbit_axis = np.cross(earth_dir, _random_unit(rng))
    stars = rng.standard_normal((cfg.n_stars, 3))
    stars /= np.linalg.norm(stars, axis=1, keepdims=True)
    flux = 10 ** (-0.4 * rng.uniform(0, 6.5, cfg.n_stars)) * 0.35
    return dict(
        dist=dist,
        earth_dir=earth_dir,
        sun=sun,
        orbit_axis=orbit_axis,
        stars=stars,
        flux=flux,
        earth_rot0=random_rotation(rng),
    )


class _Motion(NamedTuple):
    """A sequence's relative motion as ``sample_sequence`` draws it: a spin about a fixed axis, and
    triangle waves in depth (with a wobble) and across the image."""

    R0: np.ndarray
    w_axis: np.ndarray
    w_rate: float
    phase_z: float
    rate_z: float
    wobble: tuple[float, float, float]
    phase_xy: np.ndarray
    rate_xy: np.ndarray
    keep_inside: float


def _draw_motion(rng: np.random.Generator, cfg: SceneConfig, depth_phase: float | None) -> _Motion:
    """Draw a sequence's relative motion (``depth_phase``: the depth wave's starting phase, or drawn)."""
    R0 = random_rotation(rng)
    w_axis = _random_unit(rng)
    w_rate = math.radians(rng.uniform(*cfg.rotation_rate_deg))
    phase_z = rng.uniform(0, 2) if depth_phase is None else float(depth_phase)
    rate_z = rng.uniform(*cfg.depth_phase_rate) * rng.choice([-1.0, 1.0])
    wobble = (rng.uniform(0, 0.04), rng.uniform(0.02, 0.1), rng.uniform(0, 2 * np.pi))
    phase_xy = rng.uniform(0, 2, 2)
    rate_xy = rng.uniform(0.001, 0.008, 2) * rng.choice([-1.0, 1.0], 2)
    truncated = rng.random() < cfg.p_truncated_sequence
    keep_inside = rng.uniform(0.0, 0.6) if truncated else 1.0
    return _Motion(R0, w_axis, w_rate, phase_z, rate_z, wobble, phase_xy, rate_xy, keep_inside)


def _target_pose(
    motion: _Motion, i: int, cfg: SceneConfig, depth_path=None, center_path=None, s: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The target's rotation and translation (mm) in the camera at frame ``i`` of ``motion`` (at time
    ``s`` in reference frames, ``i`` unless given), or along the scripted ``depth_path`` / ``center_path``
    (of the frame index) where given."""
    s = float(i) if s is None else s
    K = cfg.K
    d = cfg.diameter_mm
    z_lo, z_hi = cfg.depth_range_d[0] * d, cfg.depth_range_d[1] * d
    if depth_path is not None:
        z = float(depth_path(i))
    else:
        wobble = motion.wobble
        phase = motion.phase_z + motion.rate_z * s + wobble[0] * math.sin(wobble[1] * s + wobble[2])
        z = z_lo + (z_hi - z_lo) * float(_tri(phase))
    r_px = K[0, 0] * 0.5 * d / z
    if center_path is not None:
        u, v = center_path(i)
    else:
        keep_inside = motion.keep_inside
        m = min(keep_inside * r_px, 0.5 * cfg.width - 1), min(keep_inside * r_px, 0.5 * cfg.height - 1)
        px, py = _tri(motion.phase_xy + motion.rate_xy * s)
        u = m[0] + px * (cfg.width - 2 * m[0])
        v = m[1] + py * (cfg.height - 2 * m[1])
    t = z * np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
    R = _rotation_about(motion.w_axis, motion.w_rate * s) @ motion.R0
    return R, t


class _Drift(NamedTuple):
    """A sequence's slow camera slew and orbit motion (radians per reference frame), and the axis the
    Earth spins about."""

    cam_axis: np.ndarray
    cam_rate: float
    orbit_rate: float
    earth_spin_axis: np.ndarray


def _draw_drift(rng: np.random.Generator) -> _Drift:
    cam_axis = _random_unit(rng)
    cam_rate = math.radians(rng.uniform(0.0, 0.15))
    orbit_rate = math.radians(0.06)
    earth_spin_axis = _random_unit(rng)
    return _Drift(cam_axis, cam_rate, orbit_rate, earth_spin_axis)


class _Sky(NamedTuple):
    """The world seen from the camera at one instant."""

    Rc: np.ndarray  # camera → world
    Ro: np.ndarray  # the orbit's rotation since the sequence began
    earth_cam: np.ndarray  # the Earth's centre in the camera frame, km
    sun_cam: np.ndarray  # the direction to the Sun in the camera frame


def _sky_at(world: dict, drift: _Drift, k: int, step: float) -> _Sky:
    """The sky after ``k`` frames of ``step`` reference frames each."""
    Rc = _rotation_about(drift.cam_axis, drift.cam_rate * k * step)  # camera → world
    Ro = _rotation_about(world["orbit_axis"], drift.orbit_rate * k * step)
    earth_cam = Rc.T @ (Ro @ world["earth_dir"]) * world["dist"]
    sun_cam = Rc.T @ world["sun"]
    return _Sky(Rc, Ro, earth_cam, sun_cam)


def _frame_state(
    rng: np.random.Generator,
    cfg: SceneConfig,
    world: dict,
    drift: _Drift,
    sensor: tuple,
    sky: _Sky,
    pose: tuple[np.ndarray, np.ndarray],
    i: int,
    k: int,
    step: float,
) -> FrameState:
    """Frame ``i`` (the ``k``-th instant of the sky): the target at ``pose``, the sequence's sensor
    (exposure, blur, read, shot) with a small per-frame exposure flicker, and this frame's noise offset."""
    exposure, blur, read, shot = sensor
    flicker = 2.0 ** (0.05 * math.sin(0.3 * i * step))
    return FrameState(
        R=pose[0],
        t_mm=pose[1],
        earth_center_cam_km=sky.earth_cam,
        earth_rotation=world["earth_rot0"]
        @ _rotation_about(drift.earth_spin_axis, 0.0005 * k * step)
        @ sky.Ro.T
        @ sky.Rc,
        sun_dir_cam=sky.sun_cam,
        stars_cam=world["stars"] @ sky.Rc,
        star_flux=world["flux"],
        exposure=exposure * flicker,
        blur_sigma_px=blur,
        read_noise=read,
        shot_noise=shot,
        noise_offset=cfg.sensor.draw_offset(rng),
    )


def sample_sequence(
    rng: np.random.Generator,
    n_frames: int,
    cfg: SceneConfig = SceneConfig(),
    depth_path=None,
    center_path=None,
    earth_in_view: bool | None = None,
    depth_phase: float | None = None,
    pose_time=None,
) -> list[FrameState]:
    """One sequence of smooth relative motion (see the module docstring for the distributions).

    ``depth_path(i) -> mm`` and ``center_path(i) -> (u, v)`` script the motion instead (approaches);
    ``depth_phase`` in [0, 2) fixes the starting phase of the depth triangle wave; ``pose_time(i)``, the
    target's motion time at frame ``i`` in frames (``i`` unless given: a scripted approach eases it).
    """
    if earth_in_view is None:
        world, earth_in_view, world_rng = _draw_world(rng, cfg)
    else:
        world, world_rng = _sample_world(rng, cfg, earth_in_view), rng
    motion = _draw_motion(rng, cfg, depth_phase)
    drift = _draw_drift(rng)  # camera slew and orbit motion (slow)
    sensor = cfg.sensor.draw_sequence(rng)  # per sequence (with a small per-frame exposure flicker)
    step = REFERENCE_FRAME_RATE_HZ / _frame_rate(cfg)  # reference frames per frame (1 at 5 Hz)

    frames: list[FrameState] = []
    k = 0
    while len(frames) < n_frames:
        if k > 4 * n_frames:  # an orbit arc spent in eclipse: start a fresh world, same motion
            world = _sample_world(world_rng, cfg, earth_in_view)
            k = 0
        sky = _sky_at(world, drift, k, step)
        if in_earth_shadow(sky.earth_cam, sky.sun_cam):
            k += 1
            continue
        i = len(frames)
        when = i if pose_time is None else pose_time(i)
        pose = _target_pose(motion, i, cfg, depth_path, center_path, s=when * step)
        frames.append(_frame_state(rng, cfg, world, drift, sensor, sky, pose, i, k, step))
        k += 1
    return frames


def _draw_world(rng: np.random.Generator, cfg: SceneConfig) -> tuple[dict, bool, np.random.Generator]:
    """A sequence's world with the Earth in view with probability ``cfg.p_earth_in_view``: (the world,
    whether the Earth is in view, the stream the world's later redraws come from).

    The coin u and a world are drawn from ``rng`` as at ``REFERENCE_P_EARTH_IN_VIEW``, Earth in view where
    u < 0.5: so ``rng`` goes on to the same motion, drift and sensor at every probability (the Sun's
    draws, which avoid the Earth's shadow, vary in number with the Earth). Where u < p_earth_in_view
    disagrees, that world is set aside and the sequence's comes from a stream of its own (``rng``'s
    jumped state); at the reference probability every world is ``rng``'s.
    """
    u = rng.random()
    reference = bool(u < REFERENCE_P_EARTH_IN_VIEW)
    in_view = bool(u < cfg.p_earth_in_view)
    world = _sample_world(rng, cfg, reference)
    if in_view == reference:
        return world, in_view, rng
    own = np.random.Generator(rng.bit_generator.jumped())
    return _sample_world(own, cfg, in_view), in_view, own


def _frame_rate(cfg: SceneConfig) -> float:
    hz = cfg.frame_rate_hz
    if isinstance(hz, bool) or not (isinstance(hz, (int, float)) and math.isfinite(hz) and hz > 0):
        raise ValueError(f"SceneConfig.frame_rate_hz: expected a frame rate > 0 (Hz), found {hz!r}")
    return float(hz)


def approach_sequence(
    n_frames: int, seed: int = 0, config: SceneConfig = SceneConfig(), hold: bool = False
) -> list[FrameState]:
    """A scripted approach: depth from ``config.depth_range_d``'s far end to its near end, the target near
    the image centre, the Earth in view. ``hold``: the motion eased in and out (time along the path
    ``n·(1 − cos(π i/n))/2``), so range rate, drift and spin come to rest at both ends — an approach to a
    hold point a chaser can fly, which played back from its end is one continuous approach–hold–retreat
    (``flightpose.measure.bench_frames.forth_and_back``); else at constant rates."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xA770]))
    d = config.diameter_mm
    z_far, z_near = config.depth_range_d[1] * d, config.depth_range_d[0] * d
    n = max(n_frames - 1, 1)
    cx, cy = config.width / 2, config.height / 2
    amp = 0.12 * min(config.width, config.height)

    def when(i: int) -> float:  # the path's time at frame i, frames
        return 0.5 * n * (1.0 - math.cos(math.pi * i / n)) if hold else float(i)

    return sample_sequence(
        rng,
        n_frames,
        config,
        depth_path=lambda i: z_far + (z_near - z_far) * when(i) / n,
        center_path=lambda i: (
            cx + amp * math.sin(0.05 * when(i)),
            cy + 0.6 * amp * math.cos(0.037 * when(i)),
        ),
        earth_in_view=True,
        pose_time=when,
    )


# ------------------------------------------------------------------------------------------ backdrop


def _fractal_noise(rng: np.random.Generator, shape: tuple[int, int], octaves: int, base: int) -> np.ndarray:
    h, w = shape
    out = np.zeros(shape, np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        gh, gw = base * 2**o, 2 * base * 2**o
        g = rng.random((gh, gw)).astype(np.float32)
        g = np.concatenate([g, g[:, :1]], axis=1)  # wrap in longitude
        out += amp * cv2.resize(g, (w + w // gw, h), interpolation=cv2.INTER_CUBIC)[:, :w]
        total += amp
        amp *= 0.55
    return out / total


@lru_cache(maxsize=1)
def earth_texture() -> np.ndarray:
    """Equirectangular (lat × lon) linear BGR albedo of a procedural Earth with clouds (cached)."""
    rng = np.random.default_rng(2021)
    h, w = 1024, 2048
    land_n = _fractal_noise(rng, (h, w), 8, 3)
    cloud_n = _fractal_noise(rng, (h, w), 8, 3)
    tone = _fractal_noise(rng, (h, w), 4, 8)
    lat = np.linspace(90, -90, h, dtype=np.float32)[:, None]
    ocean = np.array([0.16, 0.06, 0.02], np.float32)
    green = np.array([0.05, 0.14, 0.08], np.float32)
    desert = np.array([0.20, 0.32, 0.42], np.float32)
    ice = np.array([0.80, 0.80, 0.78], np.float32)
    land = (land_n > 0.53).astype(np.float32)[..., None]
    dryness = np.clip((tone - 0.35) * 3.0, 0, 1)[..., None] * np.clip(1.2 - np.abs(lat) / 50, 0, 1)[..., None]
    ground = ocean * (1 - land) + land * (green * (1 - dryness) + desert * dryness)
    polar = np.clip((np.abs(lat) - 68) / 8, 0, 1)[..., None]
    ground = ground * (1 - polar) + ice * polar
    cloud = np.clip((cloud_n - 0.5) * 7.0, 0, 1)[..., None] ** 1.5
    return (ground * (1 - cloud) + np.float32(0.75) * cloud).astype(np.float32)


def _pixel_rays(width: int, height: int, K: np.ndarray, step: int) -> np.ndarray:
    """Unit rays (3, h, w) through the centres of the step × step blocks of a (height, width) image."""
    us = (np.arange(width // step, dtype=np.float64) + 0.5) * step
    vs = (np.arange(height // step, dtype=np.float64) + 0.5) * step
    x = np.broadcast_to(((us - K[0, 2]) / K[0, 0])[None, :], (len(vs), len(us)))
    y = np.broadcast_to(((vs - K[1, 2]) / K[1, 1])[:, None], (len(vs), len(us)))
    rays = np.stack([x, y, np.ones_like(x)])
    return (rays / np.linalg.norm(rays, axis=0, keepdims=True)).astype(np.float32)


@lru_cache(maxsize=4)
def _rays_cached(width: int, height: int, K_key: tuple, step: int) -> np.ndarray:
    return _pixel_rays(width, height, np.asarray(K_key).reshape(3, 3), step)


def _dot(rays: np.ndarray, v: np.ndarray) -> np.ndarray:
    return rays[0] * np.float32(v[0]) + rays[1] * np.float32(v[1]) + rays[2] * np.float32(v[2])


def backdrop_step(width: int, height: int) -> int:
    """The backdrop is smooth at the scale of a few pixels: it is computed on a coarser grid."""
    size = min(width, height)
    return 4 if size >= 512 else (2 if size >= 256 else 1)


def _earth_surface(
    state: FrameState, rays: np.ndarray, b: np.ndarray, closest2: np.ndarray, ii: np.ndarray, E, sun
) -> np.ndarray:
    """Radiance (len(ii), 3) of the Earth's surface where the backdrop's rays ``ii`` (flat indices) hit
    it: the texture's albedo lit by the Sun past the terminator, plus a haze brighter at grazing angles.
    ``b`` is each ray's distance to its closest approach, ``closest2`` that approach's squared distance."""
    hs, ws = rays.shape[1:]
    rr = rays.reshape(3, -1)[:, ii].T
    tt = b.ravel()[ii] - np.sqrt(np.float32(EARTH_RADIUS_KM**2) - closest2.ravel()[ii])
    n = (rr * tt[:, None] - E.astype(np.float32)) / np.float32(EARTH_RADIUS_KM)
    mu = n @ sun.astype(np.float32)
    lit = np.clip((mu + 0.03) / 0.25, 0, 1) * np.clip(mu, 0.0, 1.0) ** 0.8
    ne = n @ np.asarray(state.earth_rotation, np.float32).T
    tex = earth_texture()
    th, tw = tex.shape[:2]
    lat = np.arcsin(np.clip(ne[:, 2], -1, 1))
    lon = np.arctan2(ne[:, 1], ne[:, 0])
    map_x = np.full(hs * ws, -1.0, np.float32)
    map_y = np.full(hs * ws, -1.0, np.float32)
    map_x[ii] = (lon / (2 * np.pi) + 0.5) * tw - 0.5
    map_y[ii] = np.clip((0.5 - lat / np.pi) * th - 0.5, 0, th - 1)
    albedo = cv2.remap(
        tex,
        map_x.reshape(hs, ws),
        map_y.reshape(hs, ws),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    ).reshape(-1, 3)[ii]
    grazing = 1.0 - np.clip(-(rr * n).sum(1), 0, 1)
    haze = (0.03 + 0.5 * grazing**4) * np.clip(mu + 0.15, 0, 1)
    return albedo * (lit * SUN_IRRADIANCE_BGR[0])[:, None] + haze[:, None] * np.array(
        [0.45, 0.3, 0.16], np.float32
    )


def _add_earth(img: np.ndarray, state: FrameState, rays: np.ndarray, E, sun, dist: float) -> None:
    """Add the atmosphere's glow to the backdrop ``img`` (on the rays' grid), then paint the Earth's
    disk over it (its surface plus 0.3 of the glow behind)."""
    b = _dot(rays, E)  # distance along the ray to the closest point
    closest2 = np.maximum(np.float32(dist * dist) - b * b, np.float32(1.0))
    closest = np.sqrt(closest2)
    # Atmosphere: glow by the altitude of the ray's closest approach, lit by the Sun there.
    alt = np.where(b > 0, closest - np.float32(EARTH_RADIUS_KM), np.float32(1e4))
    glow = np.exp(-np.clip(alt, 0.0, 1e3) / np.float32(14.0)) * (alt > -5.0)
    limb_lit = np.clip((b * _dot(rays, sun) - np.float32(E @ sun)) / closest + np.float32(0.25), 0, 1)
    img += (glow * limb_lit)[..., None] * np.array([0.55, 0.32, 0.14], np.float32)
    hit = (alt < 0) & (b > 0)
    if hit.any():
        ii = np.flatnonzero(hit)
        surface = _earth_surface(state, rays, b, closest2, ii, E, sun)
        flat = img.reshape(-1, 3)
        flat[ii] = surface + flat[ii] * 0.3


def _add_sun_glare(img: np.ndarray, rays: np.ndarray, sun) -> None:
    """The disk itself saturates; the glare falls off as a power law."""
    ang = np.arccos(np.clip(_dot(rays, sun), -1, 1))
    glare = 0.02 / (1.0 + (ang / 0.03) ** 2) ** 1.2 + 50.0 * (ang < 0.0047)
    img += glare[..., None] * SUN_IRRADIANCE_BGR


def render_backdrop(state: FrameState, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Earth (texture, clouds, terminator, atmosphere rim), Sun glare and stars: (H, W, 3) float32."""
    step = backdrop_step(width, height)
    rays = _rays_cached(width, height, tuple(np.asarray(K, float).ravel()), step)  # (3, h, w)
    hs, ws = rays.shape[1:]
    E = np.asarray(state.earth_center_cam_km, np.float64)
    sun = np.asarray(state.sun_dir_cam, np.float64)
    img = np.zeros((hs, ws, 3), np.float32)
    dist = float(np.linalg.norm(E))
    rho = math.asin(EARTH_RADIUS_KM / dist)
    half_diag = math.atan(
        math.hypot(max(K[0, 2], width - K[0, 2]) / K[0, 0], max(K[1, 2], height - K[1, 2]) / K[1, 1])
    )
    # Earth disk + 2° of atmosphere: only if it can reach the image.
    if math.acos(float(E[2]) / dist) < rho + half_diag + math.radians(2):
        _add_earth(img, state, rays, E, sun, dist)
    if sun[2] > math.cos(half_diag + math.radians(25)):
        _add_sun_glare(img, rays, sun)
    if step > 1:
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_LINEAR)
    _add_stars(img, state, K, E, dist)
    return img


def _add_stars(img: np.ndarray, state: FrameState, K: np.ndarray, E: np.ndarray, dist: float) -> None:
    h, w = img.shape[:2]
    S = state.stars_cam
    front = S[:, 2] > 0.2
    S, flux = S[front], state.star_flux[front]
    b = S @ E
    behind_earth = (b > 0) & (dist * dist - b * b < EARTH_RADIUS_KM**2 + 2.0 * EARTH_RADIUS_KM * 100)
    S, flux = S[~behind_earth], flux[~behind_earth]
    u, v = (project_camera_points(S, K) - 0.5).T  # − 0.5: the splat below puts pixel centres at integers
    ok = (u >= 0) & (v >= 0) & (u < w - 1) & (v < h - 1)
    u, v, flux = u[ok], v[ok], flux[ok].astype(np.float32)
    iu, iv = u.astype(np.int64), v.astype(np.int64)
    fu, fv = (u - iu).astype(np.float32), (v - iv).astype(np.float32)
    flat = img.reshape(-1, 3)
    tint = np.array([1.0, 0.95, 0.9], np.float32)
    for du, dv, wgt in (
        (0, 0, (1 - fu) * (1 - fv)),
        (1, 0, fu * (1 - fv)),
        (0, 1, (1 - fu) * fv),
        (1, 1, fu * fv),
    ):
        np.add.at(flat, (iv + dv) * w + iu + du, (wgt * flux)[:, None] * tint)


# ------------------------------------------------------------------------------------------- a frame


def frame_lights(state: FrameState) -> Lights:
    """The target's lighting in a frame: the Sun, the Earth's reflected light and a faint ambient term."""
    earth_dir = np.asarray(state.earth_center_cam_km, float)
    earth_dir = earth_dir / np.linalg.norm(earth_dir)
    return Lights(
        sun_dir=np.asarray(state.sun_dir_cam, float),
        sun_irradiance=SUN_IRRADIANCE_BGR,
        earth_dir=earth_dir,
        earth_irradiance=earthshine(state.earth_center_cam_km, state.sun_dir_cam),
        ambient=np.full(3, 0.004, np.float32),
    )


def render_frame(
    state: FrameState,
    config: SceneConfig = SceneConfig(),
    model: TargetModel | None = None,
    shader=None,
    shader_seed: int = 0,
) -> RenderedFrame:
    """Render one frame: ``(bgr_image, visib_mask, R, t_mm, K)``.

    The numpy rasterizer always gives the visible mask and the target's crop (the ground truth).
    ``shader`` (e.g. ``sim_link.render_mitsuba.MitsubaRenderer``; ``None``: the numpy shading) shades
    the target in that crop instead, as ``shader.shade(model, R, t, K, w, h, lights, box, seed)`` →
    ``TargetLayer``; either layer is composited over the same backdrop and goes through the same sensor.
    With ``config.distortion`` the scene is rendered on the lens's pinhole canvas and sampled through the
    lens (``sim_link.lens``) before the sensor; R, t and K are the pinhole scene's.
    """
    model = model or build_swisscube()
    K = config.K
    w, h = config.width, config.height
    if config.distortion.is_pinhole:
        radiance, mask, box = _scene_radiance(state, model, K, (w, h), shader, shader_seed)
    else:
        canvas = lens_canvas(K, (w, h), config.distortion)
        radiance, mask, _ = _scene_radiance(state, model, canvas.K, canvas.size, shader, shader_seed)
        radiance, mask, box = canvas.sample(radiance, mask)
    image = apply_sensor(radiance, state, box, config.sensor.bit_depth)
    return RenderedFrame(image, mask, np.asarray(state.R), np.asarray(state.t_mm), K)


def _scene_radiance(state: FrameState, model: TargetModel, K: np.ndarray, size_wh, shader, shader_seed: int):
    """(radiance (H, W, 3) float32, the target's visible mask, its box) of a pinhole camera ``K``."""
    w, h = size_wh
    radiance = render_backdrop(state, K, w, h)
    lights = frame_lights(state)
    layer = render_target(model, state.R, state.t_mm, K, w, h, lights)
    shaded = layer
    if shader is not None:
        shaded = shader.shade(model, state.R, state.t_mm, K, w, h, lights, layer.box, shader_seed)
    x0, y0, x1, y1 = layer.box
    mask = np.zeros((h, w), bool)
    if x1 > x0 and y1 > y0:
        crop = radiance[y0:y1, x0:x1]
        crop *= (1.0 - shaded.alpha)[..., None]
        crop += shaded.color
        mask[y0:y1, x0:x1] = layer.mask
    return radiance, mask, layer.box
