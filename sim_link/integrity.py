"""Integrity scenarios: rendered approaches with the disturbances an ``ok`` answer must not survive.

An ``ok`` means "this frame supports this pose". Each scenario is a stream of JPEG frames at the
camera's rate along a rendered approach (``sim_link.scene``: the range closing from 10 d to 1 d,
geometrically, the target drifting over the image) with one disturbance of ``frames_per_burst`` frames
placed at a seeded frame between 30 % and 60 % of the stream, so that a track is held when it comes:

- ``black``, ``white``, ``noise``, ``glare``: a burst of target-free frames of ``sim_link.empty``'s kind
  (``black``, ``white``, ``noise``, ``sun_glare``) replaces the approach's frames;
- ``jump``: the burst's frames are another sequence's, half its length further on (the target
  somewhere else: another position, attitude and range), then the stream's own frames again;
- ``gap``: no frames for ``gap_s`` seconds; the approach goes on meanwhile (the frames after the gap
  are the ones the camera would have taken then);
- ``leave``: the target slides out over a side of the image in ``EXCURSION_RAMP`` frames, stays out for
  the burst, and comes back in as many;
- ``corrupt``: the burst's JPEGs damaged, a bit flipped in the entropy-coded data (even frames) or
  the file cut short (odd ones);
- ``cold_start``: no track, a new stream for each of ``sim_link.empty.ALL_KINDS``, ``cold_frames``
  target-free frames of it.

Every frame carries its truth where the target is in view (``R`` model → camera, ``t_mm``) and whether
it *supports* a pose: the target is in view (a visible pixel) and its pixels are the camera's (a corrupt
frame supports its truth only where the damage left the target's edges where they were:
``target_intact``). A new stream begins where ``ScenarioFrame.stream`` changes: :func:`stream_stamp`
puts each stream's clock before the previous one's, so that the loop (``flightpose.loop.flight_loop``),
which starts a new stream when a frame's stamp goes back, meets each scenario with no track.

Deterministic: a scenario is a pure function of (``IntegrityConfig``, name); the frames are rendered
on demand and each (sequence, frame) once per :class:`ApproachRenderer`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from functools import lru_cache

import cv2
import numpy as np

from flightpose.core.so3 import so3_log
from flightpose.measure.metrics import add

from .empty import ALL_KINDS, render_empty
from .scene import SceneConfig, render_frame, sample_sequence
from .sensor import encode_jpeg
from .target import build_swisscube

SCENARIOS = ("black", "white", "noise", "glare", "jump", "gap", "leave", "corrupt", "cold_start")
#: the ``sim_link.empty`` kind of each burst scenario's frames
BURST_KINDS = {"black": "black", "white": "white", "noise": "noise", "glare": "sun_glare"}
#: the scenarios whose disturbance is a burst of frames after which the track must be found again
REACQUIRING = ("black", "white", "noise", "glare", "jump", "gap", "leave", "corrupt")
#: frames the target takes to slide out of the image (and back in) in ``leave``
EXCURSION_RAMP = 4
#: a corrupt frame still supports its truth where the target's edges (Sobel magnitude over its silhouette
#: grown by ``EDGE_MARGIN_PX``) correlate at least this much with the intact file's: a pose stands on the
#: target's edges (the refinement aligns the silhouette to them), and a flipped bit that only shifts the
#: brightness of the blocks after it (a DC drift) moves none, while one that desynchronises the Huffman
#: decoding turns them into block noise (correlation 0.1–0.7 on the approaches here)
EDGE_CORRELATION = 0.95
EDGE_MARGIN_PX = 3
#: χ²(6) at 99.99 %: a pose's NEES (6-DoF, its own covariance) above it is an overconfident covariance
NEES_BOUND_6DOF = 27.856
#: each stream's clock starts this many seconds before the previous one's (far beyond any stream)
STREAM_SPACING_S = 10_000.0


class IntegrityError(ValueError):
    """Arguments that cannot make the scenarios (the field, the expected and the found value)."""


@dataclass(frozen=True)
class IntegrityConfig:
    """What the scenarios are made of. ``frames``: each scenario's frames (the cold start's are
    ``cold_frames`` per kind); ``rate_hz``: the camera's rate (stamps and sending)."""

    frames: int = 80
    rate_hz: float = 10.0
    frames_per_burst: int = 10
    gap_s: float = 3.0
    cold_frames: int = 5
    sequences: int = 3
    far_d: float = 10.0
    near_d: float = 1.0
    size: int = 1024
    seed: int = 0
    jpeg_quality: int = 95
    scene: SceneConfig = field(default=SceneConfig(), repr=False)

    def __post_init__(self):
        n, b = self.frames, self.frames_per_burst
        if isinstance(b, bool) or not isinstance(b, int) or b < 1:
            raise IntegrityError(f"frames_per_burst: expected an integer ≥ 1, found {b!r}")
        lead = 2 * EXCURSION_RAMP + b + 20  # a held track before, the excursion, frames to find it again
        if isinstance(n, bool) or not isinstance(n, int) or n < lead:
            raise IntegrityError(f"frames: expected an integer ≥ {lead} with {b} frames a burst, found {n!r}")
        if not (self.rate_hz > 0 and self.gap_s > 0 and self.cold_frames >= 1 and self.sequences >= 2):
            raise IntegrityError(
                "rate_hz, gap_s: expected > 0; cold_frames ≥ 1; sequences ≥ 2 (a jump needs another); found "
                f"{self.rate_hz}, {self.gap_s}, {self.cold_frames}, {self.sequences}"
            )
        if not 1.0 <= self.near_d < self.far_d:
            raise IntegrityError(f"near_d, far_d: expected 1 ≤ near < far, found {self.near_d}, {self.far_d}")
        object.__setattr__(
            self, "scene", replace(self.scene, frame_rate_hz=self.rate_hz).with_size(self.size)
        )

    @property
    def gap_frames(self) -> int:
        return int(round(self.gap_s * self.rate_hz))

    @property
    def diameter_mm(self) -> float:
        return self.scene.diameter_mm


@dataclass(frozen=True)
class ScenarioFrame:
    """One frame of a scenario: what goes out (``jpeg`` at ``send_s`` from the scenario's start, stamped
    ``stamp_s`` on stream ``stream``'s clock) and what is true of it."""

    index: int
    stream: int
    send_s: float
    stamp_s: float
    kind: str  # "target", an empty kind, "elsewhere" (jump), "bitflip", "truncated"
    jpeg: bytes = field(repr=False)
    R: np.ndarray | None = field(default=None, repr=False)  # the truth, model → camera, where in view
    t_mm: np.ndarray | None = field(default=None, repr=False)
    visible_px: int = 0
    supported: bool = False  # the frame supports its truth's pose
    disturbed: bool = False  # inside the scenario's disturbance


@dataclass(frozen=True)
class Scenario:
    name: str
    frames: tuple[ScenarioFrame, ...]
    #: the first frame after each disturbance, from which re-acquisition is counted
    reacquire_from: tuple[int, ...]
    description: str

    @property
    def disturbed(self) -> tuple[int, ...]:
        return tuple(f.index for f in self.frames if f.disturbed)


def stream_stamp(stream: int, stamp_s: float) -> float:
    """A frame's stamp (s) on the stream clocks of a run: stream ``stream``'s clock starts
    ``STREAM_SPACING_S`` before the previous stream's, so that its first frame goes back in time."""
    return 1e6 - STREAM_SPACING_S * stream + stamp_s


# ---- the approaches -------------------------------------------------------------------------------


def _centre_path(cfg: IntegrityConfig, seq: int) -> Callable[[int], tuple[float, float]]:
    """Where sequence ``seq``'s target is on the image at frame i: a slow Lissajous drift of its own phase."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0x1C7E, seq]))
    phase = rng.uniform(0, 2 * np.pi, 2)
    w, h = cfg.scene.width, cfg.scene.height
    amp = 0.22 * min(w, h)
    step = 10.0 / cfg.rate_hz  # the drift per frame at 10 Hz

    def centre(i: int) -> tuple[float, float]:
        return (
            w / 2 + amp * math.sin(0.05 * step * i + phase[0]),
            h / 2 + 0.7 * amp * math.cos(0.037 * step * i + phase[1]),
        )

    return centre


@lru_cache(maxsize=1)
def target_radius_mm() -> float:
    """The radius of the sphere about the model's origin that holds the whole target (antennas too)."""
    return float(np.linalg.norm(build_swisscube().vertices, axis=1).max())


def _excursion(cfg: IntegrityConfig, start: int, out: int) -> Callable[[int, float, float], float]:
    """The extra image offset (px, along u) at frame i of ``leave``: 0 before ``start``, then a ramp of
    ``EXCURSION_RAMP`` frames to where the target (radius ``r_px`` on the image at its depth) is wholly past
    the right edge, ``out`` frames there, the ramp back."""
    ramp, w, K = EXCURSION_RAMP, cfg.scene.width, cfg.scene.K
    # a sphere of radius r_px (in px at its depth) is wholly past the right edge's plane once its centre
    # is this many radii past the edge on the image (the plane's tilt)
    radii = 1.05 * math.hypot(1.0, (w - K[0, 2]) / K[0, 0])

    def offset(i: int, u: float, r_px: float) -> float:
        k = i - start
        far = w + radii * r_px - u
        if k < 0 or k >= 2 * ramp + out:
            return 0.0
        if k < ramp:
            return far * (k + 1) / (ramp + 1)
        if k < ramp + out:
            return far
        return far * (2 * ramp + out - k) / (ramp + 1)

    return offset


def approach_states(cfg: IntegrityConfig, seq: int, length: int, excursion: tuple[int, int] | None = None):
    """Sequence ``seq``: ``length`` FrameStates closing from ``far_d`` to ``near_d`` geometrically (a
    constant fractional rate), the Earth in view in even sequences; ``excursion`` (start, frames out):
    the target leaves over the right edge (``leave``)."""
    scene = cfg.scene
    d, fx = cfg.diameter_mm, float(scene.K[0, 0])
    radius = target_radius_mm()
    n = max(length - 1, 1)

    def depth(i: int) -> float:
        return d * cfg.far_d * (cfg.near_d / cfg.far_d) ** (i / n)

    base = _centre_path(cfg, seq)
    shift = _excursion(cfg, *excursion) if excursion else None

    def centre(i: int) -> tuple[float, float]:
        u, v = base(i)
        if shift is not None:
            u += shift(i, u, fx * radius / depth(i))
        return u, v

    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xA770, seq]))
    return sample_sequence(rng, length, scene, depth, centre, earth_in_view=seq % 2 == 0)


class ApproachRenderer:
    """Renders (and keeps) the frames of the approaches: (jpeg, R, t_mm, visible mask)."""

    def __init__(self, cfg: IntegrityConfig, progress: Callable[[], None] | None = None):
        self.cfg = cfg
        self.model = build_swisscube()
        self._states: dict[tuple, list] = {}
        self._frames: dict[tuple, tuple] = {}
        self.progress = progress

    def frame(self, seq: int, i: int, length: int, excursion: tuple[int, int] | None = None):
        key = (seq, length, excursion)
        if (key, i) not in self._frames:
            if key not in self._states:
                self._states[key] = approach_states(self.cfg, seq, length, excursion)
            f = render_frame(self._states[key][i], self.cfg.scene, self.model)
            jpeg = encode_jpeg(f.image, self.cfg.jpeg_quality)
            self._frames[(key, i)] = (jpeg, np.asarray(f.R, float), np.asarray(f.t_mm, float), f.mask)
            if self.progress is not None:
                self.progress()
        return self._frames[(key, i)]


# ---- corruption -----------------------------------------------------------------------------------


def scan_span(jpeg: bytes) -> tuple[int, int]:
    """[start, end) of a baseline JPEG's entropy-coded data: after the SOS segment, before EOI."""
    sos = jpeg.find(b"\xff\xda")
    if sos < 0 or not jpeg.endswith(b"\xff\xd9"):
        raise IntegrityError("jpeg: expected a baseline JPEG with an SOS segment and an EOI, found neither")
    length = int.from_bytes(jpeg[sos + 2 : sos + 4], "big")
    return sos + 2 + length, len(jpeg) - 2


def flip_bit(jpeg: bytes, rng: np.random.Generator) -> bytes:
    """``jpeg`` with one bit flipped at a uniform position of its entropy-coded data."""
    start, end = scan_span(jpeg)
    out = bytearray(jpeg)
    out[int(rng.integers(start, end))] ^= 1 << int(rng.integers(8))
    return bytes(out)


def truncate(jpeg: bytes, rng: np.random.Generator) -> bytes:
    """``jpeg`` cut at a uniform fraction (20–90 %) of its entropy-coded data (no EOI)."""
    start, end = scan_span(jpeg)
    return jpeg[: start + int(rng.uniform(0.2, 0.9) * (end - start))]


def _quiet_decode(jpeg: bytes) -> np.ndarray | None:
    """cv2.imdecode with libjpeg's warnings on stderr kept out of the caller's terminal."""
    from flightpose.wire.pixels import imdecode_quiet

    image, _chatter = imdecode_quiet(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    return image


def _edges(image: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    return np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))


def target_intact(damaged: bytes, intact: bytes, mask: np.ndarray) -> bool:
    """Whether ``damaged`` decodes to the target's edges of ``intact``: the Sobel magnitudes over the
    target's silhouette (``mask``, grown by ``EDGE_MARGIN_PX``) correlate by ``EDGE_CORRELATION`` or more."""
    if not mask.any():
        return False
    a, b = _quiet_decode(damaged), _quiet_decode(intact)
    if a is None or a.shape != b.shape:
        return False
    k = 2 * EDGE_MARGIN_PX + 1
    region = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    ea, eb = _edges(a)[region], _edges(b)[region]
    if np.array_equal(ea, eb):
        return True
    return bool(np.corrcoef(ea, eb)[0, 1] >= EDGE_CORRELATION)


# ---- the scenarios ---------------------------------------------------------------------------------


def burst_start(cfg: IntegrityConfig, name: str) -> int:
    """The first disturbed frame of scenario ``name``: seeded, between 30 % and 60 % of the stream, at
    least 10 frames before the end of the stream once the disturbance is over."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xB0257, SCENARIOS.index(name)]))
    span = cfg.frames_per_burst + (2 * EXCURSION_RAMP if name == "leave" else 0)
    lo, hi = int(0.3 * cfg.frames), int(0.6 * cfg.frames)
    return min(int(rng.integers(lo, hi + 1)), cfg.frames - span - 10)


def _sequence_of(cfg: IntegrityConfig, name: str) -> int:
    return SCENARIOS.index(name) % cfg.sequences


def _target_frame(r: ApproachRenderer, seq, i, length, index, send_i, excursion=None, **kw) -> ScenarioFrame:
    jpeg, R, t, mask = r.frame(seq, i, length, excursion)
    visible = int(mask.sum())
    rate = r.cfg.rate_hz
    if visible == 0:  # out of view: no truth to hold a pose to
        frame = ScenarioFrame(index, 0, send_i / rate, send_i / rate, "out", jpeg)
    else:
        frame = ScenarioFrame(index, 0, send_i / rate, send_i / rate, "target", jpeg, R, t, visible, True)
    return replace(frame, **kw)


def _empty_frame(cfg: IntegrityConfig, name: str, kind: str, index: int, k: int, **kw) -> ScenarioFrame:
    """Target-free frame ``k`` of ``kind`` (``sim_link.empty.render_empty``'s ``index``) at ``index``."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xE4B7, SCENARIOS.index(name), index]))
    image = render_empty(kind, rng, k, cfg.scene)
    jpeg = encode_jpeg(image, cfg.jpeg_quality)
    t = index / cfg.rate_hz
    return replace(ScenarioFrame(index, 0, t, t, kind, jpeg, disturbed=True), **kw)


def _burst(cfg: IntegrityConfig, r: ApproachRenderer, name: str) -> Scenario:
    seq, n, a, b = _sequence_of(cfg, name), cfg.frames, burst_start(cfg, name), cfg.frames_per_burst
    kind = BURST_KINDS[name]
    frames = [
        _empty_frame(cfg, name, kind, i, i - a) if a <= i < a + b else _target_frame(r, seq, i, n, i, i)
        for i in range(n)
    ]
    text = f"{b} frames of sim_link.empty's {kind!r} from frame {a} of sequence {seq}"
    return Scenario(name, tuple(frames), (a + b,), text)


def _jump(cfg: IntegrityConfig, r: ApproachRenderer) -> Scenario:
    seq, n, a, b = _sequence_of(cfg, "jump"), cfg.frames, burst_start(cfg, "jump"), cfg.frames_per_burst
    other, shift = (seq + 1) % cfg.sequences, n // 2
    frames = []
    for i in range(n):
        if a <= i < a + b:
            f = _target_frame(r, other, (i + shift) % n, n, i, i, kind="elsewhere", disturbed=True)
        else:
            f = _target_frame(r, seq, i, n, i, i)
        frames.append(f)
    text = f"frames {a}..{a + b - 1} of sequence {seq} replaced by sequence {other}'s, {shift} frames on"
    return Scenario("jump", tuple(frames), (a, a + b), text)


def _gap(cfg: IntegrityConfig, r: ApproachRenderer) -> Scenario:
    seq, n, a, g = _sequence_of(cfg, "gap"), cfg.frames, burst_start(cfg, "gap"), cfg.gap_frames
    frames = [
        _target_frame(r, seq, i + (g if i >= a else 0), n + g, i, i + (g if i >= a else 0)) for i in range(n)
    ]
    text = f"no frames for {cfg.gap_s:g} s ({g} frames) before frame {a} of sequence {seq}"
    return Scenario("gap", tuple(frames), (a,), text)


def _leave(cfg: IntegrityConfig, r: ApproachRenderer) -> Scenario:
    seq, n, a, b = _sequence_of(cfg, "leave"), cfg.frames, burst_start(cfg, "leave"), cfg.frames_per_burst
    end = a + 2 * EXCURSION_RAMP + b
    frames = [_target_frame(r, seq, i, n, i, i, (a, b), disturbed=a <= i < end) for i in range(n)]
    text = (
        f"sequence {seq}'s target out over the right edge from frame {a}, out for {b} frames, back by {end}"
    )
    return Scenario("leave", tuple(frames), (end,), text)


def _corrupt(cfg: IntegrityConfig, r: ApproachRenderer) -> Scenario:
    seq, n, a, b = _sequence_of(cfg, "corrupt"), cfg.frames, burst_start(cfg, "corrupt"), cfg.frames_per_burst
    frames = []
    for i in range(n):
        f = _target_frame(r, seq, i, n, i, i)
        if a <= i < a + b:
            rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xC0441, i]))
            bitflip = (i - a) % 2 == 0
            damaged = flip_bit(f.jpeg, rng) if bitflip else truncate(f.jpeg, rng)
            mask = r.frame(seq, i, n)[3]
            intact = f.supported and target_intact(damaged, f.jpeg, mask)
            kind = "bitflip" if bitflip else "truncated"
            f = replace(f, jpeg=damaged, kind=kind, supported=intact, disturbed=True)
        frames.append(f)
    text = f"frames {a}..{a + b - 1} of sequence {seq}: a bit flipped (even) or cut short (odd)"
    return Scenario("corrupt", tuple(frames), (a + b,), text)


def _cold_start(cfg: IntegrityConfig) -> Scenario:
    frames, k = [], 0
    for stream, kind in enumerate(ALL_KINDS):
        for j in range(cfg.cold_frames):
            f = _empty_frame(cfg, "cold_start", kind, k, j, stream=stream, stamp_s=j / cfg.rate_hz)
            frames.append(f)
            k += 1
    text = f"a new stream of {cfg.cold_frames} target-free frames for each of {len(ALL_KINDS)} kinds"
    return Scenario("cold_start", tuple(frames), (), text)


def build_scenario(name: str, cfg: IntegrityConfig, renderer: ApproachRenderer | None = None) -> Scenario:
    """Scenario ``name`` (one of ``SCENARIOS``) of ``cfg``; ``renderer`` shares renders between them."""
    r = renderer or ApproachRenderer(cfg)
    if name in BURST_KINDS:
        return _burst(cfg, r, name)
    makers = {"jump": _jump, "gap": _gap, "leave": _leave, "corrupt": _corrupt}
    if name in makers:
        return makers[name](cfg, r)
    if name == "cold_start":
        return _cold_start(cfg)
    raise IntegrityError(f"scenario: expected one of {', '.join(SCENARIOS)}, found {name!r}")


def build_scenarios(
    names: Iterable[str], cfg: IntegrityConfig, progress: Callable[[], None] | None = None
) -> list[Scenario]:
    renderer = ApproachRenderer(cfg, progress)
    return [build_scenario(name, cfg, renderer) for name in names]


# ---- the pose errors --------------------------------------------------------------------------------


def add_d(R_est, t_est_mm, R_gt, t_gt_mm, vertices: np.ndarray, diameter_mm: float) -> float:
    """ADD (``flightpose.measure.metrics.add``) in diameters."""
    return add(R_est, t_est_mm, R_gt, t_gt_mm, vertices) / diameter_mm


def pose_error_wire(R_est, t_est_m, R_gt, t_gt_m) -> np.ndarray:
    """The error of a pose in the wire's covariance layout: (t_gt − t_est [m], log(R_gt R_estᵀ) [rad]),
    the rotation a left perturbation exp([δθ]×)·R about the camera axes (docs/protocol.md)."""
    return np.concatenate(
        [
            np.asarray(t_gt_m, float) - np.asarray(t_est_m, float),
            so3_log(np.asarray(R_gt, float) @ np.asarray(R_est, float).T),
        ]
    )


def nees(error: np.ndarray, covariance: np.ndarray) -> float:
    """eᵀ Σ⁻¹ e; inf where Σ is singular or not finite."""
    cov = np.asarray(covariance, float)
    if not np.all(np.isfinite(cov)):
        return math.inf
    try:
        return float(error @ np.linalg.solve(cov, error))
    except np.linalg.LinAlgError:
        return math.inf


def nees_wire(R_est, t_est_m, covariance_wire, R_gt, t_gt_m) -> dict[str, float]:
    """The NEES of a pose against the truth with the wire's covariance (6×6 row-major over x, y, z [m],
    rot x, y, z [rad]): ``pose`` (6-DoF, χ²(6) when the covariance is right), and the marginal
    ``translation`` and ``rotation`` (3-DoF each, their own blocks)."""
    cov = np.asarray(covariance_wire, float).reshape(6, 6)
    e = pose_error_wire(R_est, t_est_m, R_gt, t_gt_m)
    return {
        "pose": nees(e, cov),
        "translation": nees(e[:3], cov[:3, :3]),
        "rotation": nees(e[3:], cov[3:, 3:]),
    }
