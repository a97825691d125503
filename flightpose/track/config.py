"""The pose filter's parameters (``flightpose.track.filter.Tracker``), each with where its value comes from.

Units: s, mm, rad — the runtime's (fusion, the refinement, ``PoseEstimate``). Kept apart from the filter so
the numbers and their measurements can be read without its state machine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from flightpose.track.consistency import CHI2_6DOF_999
from flightpose.track.inputs import TrackError

__all__ = ["TrackConfig"]


@dataclass(frozen=True)
class TrackConfig:
    """Filter parameters. Units: s, mm, rad (the runtime's: fusion, the refinement, ``PoseEstimate``).

    The process noise is white acceleration; over ``dt`` it adds, per axis, the covariance
    ``q · [[dt³/3, dt²/2], [dt²/2, dt]]`` to (angle, rate) and to (position, velocity).
    """

    # q_ω, rad²/s³: the angular rate may wander by √(q_ω · 1 s) ≈ 0.6°/s in a second. A tumbling
    # target is torque-free (ω nearly constant); what moves ω in the camera frame is the chaser's own
    # attitude control, slow at these rates.
    angular_accel_psd: float = 1e-4
    # q_v, mm²/s³: the relative velocity may wander by √(q_v · 1 s) = 5 cm/s in a second. The target's
    # own motion needs less (proximity-operations thrusting is cm/s over minutes; the simulated
    # approaches accelerate ~5 mm/s²), but the measured translations err in runs of frames (a range
    # bias held over a stretch of the approach: lag-1 autocorrelation 0.6–0.7 on trackval and
    # valwide) where this filter assumes independent errors: with 25 (5 mm/s in a second) it grew
    # confident on those runs and gated out, dropped and re-acquired the track, and the tracked poses
    # fell below the measurements they filter. Chosen
    # on validation, serve --track's loop over the shipped artifact's poses, q_v swept 25 … 2.5e5 mm²/s³
    # (models/candidates/README.md, "The pose filter's process noise", there in m²/s³: 2.5e-5 … 2.5e-1):
    # tracked ADD-0.1d pooled over trackval + valwide 59.8 (25), 61.6, 64.1 (2.5e3), 64.8 (2.5e4), 62.7
    # (2.5e5). 2.5e3 rather than the 0.7 more of 2.5e4 (within the sweep's noise): it still cuts
    # independent translation noise 3× (tests/test_track).
    linear_accel_psd_mm2: float = 2.5e3
    # 1σ of the unknown rates when a track starts from one pose: covers 20°/s tumbles (rad/s) and
    # 0.4 m/s closing (mm/s). A track started at rest on a target closing faster than its rates' σ allows
    # lags it, and at 10 d (~60 px) the tracked fits follow the lagging prediction: the integrity
    # approach (0.52 m/s from 10.9 d at 10 Hz) ran +5 to +7 % long in range at its frames 4–5 (ADD
    # 0.5–0.64 d, `ok`) with 200 mm/s. Measured (the loop's served answers, ADD-0.1d; python
    # scripts/integrity.py in real time, two runs each): 200 → 400 mm/s, integrity `ok` with ADD > 0.5 d
    # 6–7 → 0 a run, scenarios passing 4 → 6 / 4 of 9; validation trackval 95.2 → 95.2 and valearth10
    # 98.8 → 98.8 (the filter's own estimate 95.2 → 94.8 and 99.4 → 99.4); held out (seeds 7711, 7712)
    # 96.5 → 96.3 and 93.0 → 92.5; the demo's approach in lock-step 85.0 → 88.3 (docs/results.md).
    initial_angular_rate_sigma: float = 0.35
    initial_velocity_sigma_mm: float = 400.0
    # Gate on the squared Mahalanobis distance (χ², 6 dof); at 99.9 % one good pose in 1,000 is rejected.
    gate_chi2: float = CHI2_6DOF_999
    # Consecutive accepted measurements before a new track is confirmed (acquisition → tracking).
    confirm_updates: int = 3
    # N: consecutive gated-out measurements after which the track is dropped (the track is wrong,
    # or the target moved in a way the model does not cover) and re-acquired.
    max_consecutive_rejections: int = 5
    # T: longest time without an accepted measurement before the track is dropped (s): 7 frames at
    # 5 Hz, longer than N rejections take there, so each rule has its own case. Coasting longer on a
    # constant-rate guess is not a track.
    max_gap_s: float = 1.5
    # Whether a tentative track (acquisition: started, not yet confirmed) places the fovea pass too
    # (fovea_prior_mm), from its last accepted pose. Only the position is used, and a fovea that finds no
    # target falls back to the wide pass, so a wrong tentative track costs one fovea pass, not a pose;
    # a right one saves the wide pass on the frames that confirm it (the frames that set the p99).
    place_fovea_when_tentative: bool = True
    # Frames a late measurement may reach back (Tracker.update_late: the network's pose of a frame that
    # was answered from the track before the network finished it). A detector on its own core lags the
    # frames by its run time: 60–100 ms on 2 idle cores, ~0.5 s measured beside a tracking loop at its
    # full rate on a loaded machine (25 frames at 50 Hz); re-filtering costs ~0.2 ms a frame.
    history: int = 32
    # τ (s): the edges' errors are correlated over this long (the same blur, noise pattern and edge
    # bias along a stretch of the approach), so the frames of one τ carry about one frame's
    # information: a refinement's edges (``EdgeInformation``) are fused with their information times
    # min(1, dt / τ), dt the time since the last edges fused (a detector's pose in between is independent
    # of them). At 5 Hz (dt = 0.2 s, where the process noise above was chosen) each frame counts whole;
    # at 60 Hz a twelfth, so the filter does not grow 12× as confident on errors that repeat frame to
    # frame and keeps weighing the detector's independent poses. Measured on validation, eval --track
    # ADD-0.1d: data/stream60val (60 Hz) 85.1 → 91.7, trackval (5 Hz) 83.0 → 82.7; dt counted from any
    # accepted measurement instead: 94.8 and 79.3; τ = 0.5 s: trackval 80.7.
    edge_correlation_s: float = 0.2

    def __post_init__(self):
        for name in (
            "angular_accel_psd",
            "linear_accel_psd_mm2",
            "initial_angular_rate_sigma",
            "initial_velocity_sigma_mm",
            "gate_chi2",
            "max_gap_s",
            "edge_correlation_s",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise TrackError(name, "a finite number > 0", value)
        for name in ("confirm_updates", "max_consecutive_rejections", "history"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise TrackError(name, "an integer ≥ 1", value)
