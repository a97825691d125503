"""Synthetic stand-ins for what the runtime consumes, with no model and no renderer: the network's
per-level predictions of a known pose (what fusion is tested and benchmarked on) and streams of
pose measurements along a known trajectory (the pose filter's). Seeded; numpy and flightpose only.

- ``simulate`` — per-level (scores, corners) of a network right up to ``noise_px``, with outlier cells,
  for a random pose at ``depth_d`` diameters in SwissCube's internal 512² camera.
- ``measurement_stream`` — a 5°/s tumble about a fixed axis while the range closes from 10 d (1.78 m) at
  2 cm/s, sampled at 5 Hz; each measurement the truth perturbed by noise drawn from the covariance it
  states (left rotation perturbation, (rotation, translation), correlated, growing with depth like a PnP
  covariance). In the runtime's units: t in mm, covariances over (rad, mm). ``flip`` turns a pose by one
  of the CubeSat's near-symmetries (an outlier).
"""

from __future__ import annotations

import math

import numpy as np

from flightpose.core.camera import project
from flightpose.core.geometry import bbox_corners, random_rotation
from flightpose.core.intrinsics import SWISSCUBE_K_INT
from flightpose.core.so3 import so3_exp
from flightpose.estimate.fusion import LevelPrediction
from flightpose.estimate.quotas import level_quotas, object_size
from flightpose.track.config import TrackConfig
from flightpose.track.inputs import Measurement

# ---- fusion's inputs -------------------------------------------------------------------------------

STRIDES = (8, 16, 32, 64, 128)
REFS = tuple(4 * s for s in STRIDES)
SIZE = 512
DIAMETER = 178.46
CORNERS = bbox_corners(np.array([[-50, -50, -56.75], [50, 50, 56.75]]))


def simulate(rng, depth_d, noise_px, outlier_frac=0.3, truncated=False):
    """Per-level predictions of a network that is right up to noise, with outlier cells."""
    R = random_rotation(rng)
    z = depth_d * DIAMETER
    half = (SIZE / 2) / SWISSCUBE_K_INT[0, 0] * z  # half field of view at that depth, mm
    reach = 0.9 if truncated else 0.5
    t = np.array([rng.uniform(-reach, reach) * half, rng.uniform(-reach, reach) * half, z])
    true_px = project(CORNERS, R, t, SWISSCUBE_K_INT)
    centre = true_px.mean(axis=0)
    extent = object_size(true_px)
    quotas = level_quotas(extent, REFS)
    levels = []
    for k, s in enumerate(STRIDES):
        n = (SIZE // s) ** 2
        scores = rng.uniform(0.0, 0.1, n).astype(np.float32)
        corners = rng.uniform(0, SIZE, (n, 8, 2)).astype(np.float32)
        g = SIZE // s
        jj, ii = np.meshgrid(np.arange(g), np.arange(g))
        cx, cy = jj.ravel() * s + s / 2, ii.ravel() * s + s / 2
        inside = np.flatnonzero((np.abs(cx - centre[0]) < extent / 2) & (np.abs(cy - centre[1]) < extent / 2))
        if inside.size == 0:
            inside = np.array([np.argmin((cx - centre[0]) ** 2 + (cy - centre[1]) ** 2)])
        # a trained network is confident on the level that suits the size and less elsewhere
        conf = 0.35 + 0.6 * quotas[k] / max(quotas.max(), 1)
        scores[inside] = np.clip(conf + rng.normal(0, 0.05, inside.size), 0.31, 0.999)
        corners[inside] = true_px + rng.normal(0, noise_px, (inside.size, 8, 2))
        bad = inside[rng.random(inside.size) < outlier_frac]
        corners[bad] += rng.normal(0, 40, (bad.size, 8, 2))
        levels.append(LevelPrediction(scores, corners))
    return levels, R, t


# ---- the pose filter's inputs ------------------------------------------------------------------------

RATE_HZ = 5.0
DT = 1.0 / RATE_HZ
TUMBLE = math.radians(5.0)  # rad/s


def correlation(rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(size=(6, 6))
    S = A @ A.T + 6.0 * np.eye(6)
    d = np.sqrt(np.diag(S))
    return S / np.outer(d, d)


def covariance(z: float, corr: np.ndarray) -> np.ndarray:
    """A PnP-like covariance over (rad, mm) at depth z (mm): ~1–2° of rotation, lateral mm, depth ∝ z²."""
    m = z * 1e-3  # the depth in m, the unit the shape below was written in
    s = np.array([math.radians(1.0 + m / 1.78)] * 3 + [1.0 + 3.0 * m] * 2 + [2.0 + 20.0 * m * m])
    return corr * np.outer(s, s)


def truth(stamps, rng, process_noise: TrackConfig | None = None):
    """The tumble + approach at `stamps`; with `process_noise`, plus a realisation of that config's
    white-acceleration noise (the motion the filter's model describes exactly)."""
    axis = rng.normal(size=3)
    w = TUMBLE * axis / np.linalg.norm(axis)
    # mm and mm/s: 10 d away, closing at 2 cm/s
    R, t, v = so3_exp(rng.normal(size=3)), np.array([50.0, -30.0, 1780.0]), np.array([2.0, 1.0, -20.0])
    Rs, ts = [R], [t]
    for dt in np.diff(stamps):
        if process_noise is None:
            R, t = so3_exp(w * dt) @ R, t + v * dt
        else:
            L = np.linalg.cholesky(np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]))
            ew = L @ rng.normal(size=(2, 3)) * math.sqrt(process_noise.angular_accel_psd)
            ev = L @ rng.normal(size=(2, 3)) * math.sqrt(process_noise.linear_accel_psd_mm2)
            R, w = so3_exp(w * dt + ew[0]) @ R, w + ew[1]
            t, v = t + v * dt + ev[0], v + ev[1]
        Rs.append(R)
        ts.append(t)
    return Rs, ts


def measure(R, t, corr, rng, noise_scale: float = 1.0) -> Measurement:
    S = covariance(float(t[2]), corr)
    e = noise_scale * (np.linalg.cholesky(S) @ rng.normal(size=6))
    return Measurement(so3_exp(e[:3]) @ R, t + e[3:], S)


def measurement_stream(seed: int, n: int = 300, process_noise=None, stamps=None):
    rng = np.random.default_rng(seed)
    corr = correlation(rng)
    stamps = np.arange(n) * DT if stamps is None else stamps
    Rs, ts = truth(stamps, rng, process_noise)
    meas = [measure(R, t, corr, rng) for R, t in zip(Rs, ts, strict=True)]
    return stamps, Rs, ts, meas, corr, rng


def flip(R: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A 90° or 180° turn about one of the body's axes: the CubeSat's near-symmetries."""
    axis = np.zeros(3)
    axis[rng.integers(3)] = 1.0
    angle = math.pi / 2 * rng.choice([-1, 1]) if rng.random() < 0.5 else math.pi
    return R @ so3_exp(angle * axis)
