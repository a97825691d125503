"""The sensor: everything between the scene's radiance and the bytes of a frame, after any renderer.

Linear BGR radiance (float32, units of ``sim_link.render.Lights``) goes through, in this order:

1. exposure: ``s = exposure · L`` (a gain per frame: the sequence's exposure with a small flicker);
2. optics blur: a Gaussian point-spread function of ``blur_sigma_px`` (none below 0.05 px);
3. shot and read noise: ``s + σ·n`` with ``σ = sqrt(shot·s + read²)`` (the Poisson–Gaussian model, Foi et
   al. 2008), ``n`` standard normal from a fixed bank read at the frame's offset;
4. response: ``sqrt(max(s, 0))``, a gamma-2 tone curve;
5. quantisation: ``round(255 · v)`` saturated to [0, 255] (over-exposure clips here), uint8;
6. encoding: baseline JPEG at ``jpeg_quality``.

A sensor of ``bit_depth`` over 8 is a mono raw sensor instead: after step 3 its linear luminance
(OpenCV's BGR → grey weights on the linear values) is quantised to ``round((2^b − 1)·s)`` saturated
(uint16, no response curve), and the frame is a 16-bit PNG (``flightpose.wire.pixels.wide_to_8bit`` puts
it back on the tone curve above).

The per-frame values (exposure, blur, noise levels, noise offset) are drawn per sequence by
:meth:`SensorConfig.draw` and carried by ``sim_link.scene.FrameState``; the statistics they are drawn
from are the fields of :class:`SensorConfig`, which a dataset's config.json records where they differ
from the defaults (:meth:`SensorConfig.config_entries`). Either backend's radiance (the numpy
rasterizer's, Mitsuba's) passes through the same :func:`apply_sensor`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from typing import NamedTuple, Protocol

import cv2
import numpy as np

#: Frame offsets into the noise bank are drawn in [0, NOISE_BANK_MARGIN) on each axis.
NOISE_BANK_MARGIN = 64


@dataclass(frozen=True)
class SensorConfig:
    """The statistics of the sensor model, drawn per sequence (module docstring for the chain).

    ``noise_scale`` multiplies the drawn read and shot noise (0: noise-free frames, 2: twice the noise);
    it is applied after the draw, so the same seed gives the same poses and exposures at every level.
    """

    exposure_base: float = 0.9
    exposure_log2_range: tuple[float, float] = (-1.0, 0.6)  # exposure = base · 2^U(range)
    p_blur: float = 0.7  # fraction of sequences with optics blur
    blur_sigma_range_px: tuple[float, float] = (0.0, 0.9)
    read_noise_range: tuple[float, float] = (0.0004, 0.002)
    shot_noise_range: tuple[float, float] = (0.0002, 0.0015)
    noise_scale: float = 1.0
    jpeg_quality: int = 95
    bit_depth: int = 8  # 8: the colour 8-bit JPEG frame; 9–16: a mono raw sensor's linear counts, 16-bit PNG

    def draw(self, rng: np.random.Generator) -> SensorState:
        """One sequence's sensor values, in the generator's order: exposure, blur, read, shot, offset.

        The noise offset is drawn per frame (:meth:`draw_offset`); this draws the sequence's first one
        only for callers that need a whole state at once (target-free frames)."""
        exposure, blur, read, shot = self.draw_sequence(rng)
        return SensorState(exposure, blur, read, shot, self.draw_offset(rng))

    def draw_sequence(self, rng: np.random.Generator) -> tuple[float, float, float, float]:
        """(exposure, blur_sigma_px, read_noise, shot_noise) of a sequence."""
        exposure = self.exposure_base * 2.0 ** rng.uniform(*self.exposure_log2_range)
        blur = rng.uniform(*self.blur_sigma_range_px) if rng.random() < self.p_blur else 0.0
        read = rng.uniform(*self.read_noise_range) * self.noise_scale
        shot = rng.uniform(*self.shot_noise_range) * self.noise_scale
        return exposure, blur, read, shot

    @staticmethod
    def draw_offset(rng: np.random.Generator) -> tuple[int, int]:
        """A frame's (row, column) offset into the noise bank."""
        return (int(rng.integers(0, NOISE_BANK_MARGIN)), int(rng.integers(0, NOISE_BANK_MARGIN)))

    def config_entries(self) -> dict:
        """The fields that differ from the defaults, for a dataset's config.json (JSON values; tuples as
        lists). The defaults write nothing, so the configs of sets made before a field existed stay valid.
        """
        default = SensorConfig()
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value != getattr(default, f.name):
                out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    def as_dict(self) -> dict:
        return asdict(self)


class SensorState(NamedTuple):
    """One frame's sensor values (``sim_link.scene.FrameState`` carries the same fields)."""

    exposure: float
    blur_sigma_px: float
    read_noise: float
    shot_noise: float
    noise_offset: tuple[int, int]


class HasSensorState(Protocol):
    exposure: float
    blur_sigma_px: float
    read_noise: float
    shot_noise: float
    noise_offset: tuple[int, int]


@lru_cache(maxsize=2)
def _noise_bank(height: int, width: int) -> np.ndarray:
    """Standard normal noise, fixed for a size; each frame reads it at its own offset."""
    rng = np.random.default_rng(0x5E75)
    m = NOISE_BANK_MARGIN
    return rng.standard_normal((height + m, width + m, 3), dtype=np.float32)


def expose(radiance: np.ndarray, exposure: float) -> np.ndarray:
    """Step 1, in place: the exposure gain."""
    radiance *= np.float32(exposure)
    return radiance


def blur(s: np.ndarray, sigma_px: float, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Step 2: the optics' Gaussian PSF. With ``box`` (x0, y0, x1, y1) only that region, grown by 3σ + 1,
    is blurred, in place: the backdrop is already smooth (rendered on a coarser grid), the target is not."""
    if sigma_px <= 0.05:
        return s
    if box is None:
        return cv2.GaussianBlur(s, (0, 0), sigma_px)
    h, w = s.shape[:2]
    m = int(math.ceil(3 * sigma_px)) + 1
    x0, y0, x1, y1 = box
    x0, y0, x1, y1 = max(x0 - m, 0), max(y0 - m, 0), min(x1 + m, w), min(y1 + m, h)
    if x1 > x0 and y1 > y0:
        s[y0:y1, x0:x1] = cv2.GaussianBlur(s[y0:y1, x0:x1], (0, 0), sigma_px)
    return s


def add_noise(
    s: np.ndarray, shot_noise: float, read_noise: float, noise_offset: tuple[int, int]
) -> np.ndarray:
    """Step 3: Poisson–Gaussian noise, ``s + sqrt(shot·s + read²)·n``."""
    h, w = s.shape[:2]
    sigma = cv2.sqrt(cv2.addWeighted(s, float(shot_noise), s, 0.0, float(read_noise) ** 2))
    oy, ox = noise_offset
    return cv2.add(s, cv2.multiply(sigma, _noise_bank(h, w)[oy : oy + h, ox : ox + w]))


def respond(s: np.ndarray) -> np.ndarray:
    """Step 4: the gamma-2 tone curve, ``sqrt(max(s, 0))``."""
    return cv2.sqrt(cv2.max(s, 0.0))


def quantise(v: np.ndarray) -> np.ndarray:
    """Step 5: ``round(255·v)`` saturated to uint8 (values above 1 clip: over-exposure)."""
    return cv2.convertScaleAbs(v, alpha=255.0)


def linear_counts(s: np.ndarray, bits: int) -> np.ndarray:
    """A raw mono sensor's quantisation: the linear BGR signal's luminance as ``round((2^bits − 1)·s)``,
    saturated to [0, 2^bits − 1], uint16."""
    grey = cv2.cvtColor(s, cv2.COLOR_BGR2GRAY) if s.ndim == 3 else s
    top = float((1 << int(bits)) - 1)
    return np.round(np.clip(grey, 0.0, 1.0) * top).astype(np.uint16)


def apply_sensor(
    radiance: np.ndarray,
    state: HasSensorState,
    blur_box: tuple[int, int, int, int] | None = None,
    bit_depth: int = 8,
) -> np.ndarray:
    """Steps 1–5: float32 linear BGR radiance → uint8 BGR (``bit_depth`` over 8: a mono raw sensor's
    uint16 linear counts, :func:`linear_counts`). ``radiance`` is consumed (scaled in place).

    ``blur_box`` is the target's crop: only it (with a margin) is blurred; ``None`` blurs everything.
    """
    s = expose(radiance, state.exposure)
    s = blur(s, state.blur_sigma_px, blur_box)
    s = add_noise(s, state.shot_noise, state.read_noise, state.noise_offset)
    if bit_depth > 8:
        return linear_counts(s, bit_depth)
    return quantise(respond(s))


def encode_png(image: np.ndarray) -> bytes:
    """A raw sensor's frame (uint16 counts, or uint8) as a lossless PNG of the same depth."""
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {image.shape} {image.dtype} frame as PNG")
    return buf.tobytes()


def encode_jpeg(image: np.ndarray, quality: int = SensorConfig.jpeg_quality) -> bytes:
    """Step 6: baseline JPEG (OpenCV's libjpeg) of a uint8 BGR frame."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {image.shape} {image.dtype} frame as JPEG")
    return buf.tobytes()
