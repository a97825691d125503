"""Whether a pose stream is consistent and smooth: NEES and its χ² bands, jitter and lag.

What the pose filter (``flightpose.track.filter``) is judged by, and what the evaluation (``flightpose.measure.scoring``,
``flightpose.measure.evaluate``) and the export's covariance calibration report of any pose stream, raw or
tracked: the error of an estimate against the truth in the covariance's convention (``pose_error``),
its normalised estimation error squared (``nees``) with the χ² quantiles and the 95 % band of a mean
of them, and the temporal measures of a time-ordered sequence (``temporal_sums``: jitter and lag,
poolable over sequences).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from flightpose.core.so3 import so3_log

__all__ = [
    "CHI2_6DOF_95",
    "CHI2_6DOF_999",
    "TemporalSums",
    "chi2_quantile",
    "jitter",
    "lag_frames",
    "nees",
    "nees_band",
    "pose_error",
    "temporal_sums",
]

#: χ²(6) quantiles. 99.9 %: the pose filter's default gate. A 90° flip at 1° of rotation noise is at ~8,000.
CHI2_6DOF_999 = 22.4577
#: χ²(6) at 95 %: a consistent covariance has 95 % of its poses' NEES below it
CHI2_6DOF_95 = 12.591587
#: Normal quantile of 97.5 %, for the two-sided 95 % NEES band.
_Z_975 = 1.959964


def pose_error(R_ref: np.ndarray, t_ref: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 6-vector (δθ, δt) with ``R_ref = exp([δθ]×) R`` and ``t_ref = t + δt`` (the covariance's
    convention): the error of an estimate (R, t) against a reference (truth)."""
    return np.concatenate([so3_log(np.asarray(R_ref) @ np.asarray(R).T), np.asarray(t_ref) - np.asarray(t)])


def nees(error: np.ndarray, covariance: np.ndarray) -> float:
    """Normalised estimation error squared ``eᵀ P⁻¹ e`` (χ² with len(e) dof for a consistent filter)."""
    try:
        return float(error @ np.linalg.solve(covariance, error))
    except np.linalg.LinAlgError:
        return float("nan")


def chi2_quantile(dof: float, z: float) -> float:
    """χ²(dof) quantile at the normal quantile ``z`` (Wilson–Hilferty; < 0.5 % off from 6 dof up)."""
    k = float(dof)
    return k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3


def nees_band(dof: int, n: int) -> tuple[float, float]:
    """The two-sided 95 % band of the mean of ``n`` independent NEES values of ``dof`` dof each
    (Bar-Shalom: ``[χ²_{n·dof}(2.5 %), χ²_{n·dof}(97.5 %)] / n``). Samples of one track are correlated
    in time, so for a single sequence the band is indicative; use independent runs to test."""
    k = dof * max(int(n), 1)
    return chi2_quantile(k, -_Z_975) / max(int(n), 1), chi2_quantile(k, _Z_975) / max(int(n), 1)


# ------------------------------------------------------------------------------ temporal measures


@dataclass(frozen=True)
class TemporalSums:
    """Sums behind :func:`jitter` and :func:`lag_frames` for one sequence; ``+`` pools sequences
    (pairs never straddle two sequences)."""

    pairs: int = 0  # consecutive pairs with both estimates (jitter)
    rot_sq: float = 0.0  # Σ ‖Δ̂ − Δ‖² over pairs, rad²
    trans_sq: float = 0.0  # Σ ‖Δt̂ − Δt‖² over pairs, t's unit²
    lag_num_rot: float = 0.0  # −Σ e·Δ (rotation)
    lag_den_rot: float = 0.0  # Σ ‖Δ‖²
    lag_num_trans: float = 0.0
    lag_den_trans: float = 0.0

    def __add__(self, other: TemporalSums) -> TemporalSums:
        return TemporalSums(
            *(a + b for a, b in zip(self.__dict__.values(), other.__dict__.values(), strict=True))
        )

    @property
    def jitter_deg(self) -> float:
        return math.degrees(math.sqrt(self.rot_sq / self.pairs)) if self.pairs else float("nan")

    @property
    def jitter_trans(self) -> float:
        return math.sqrt(self.trans_sq / self.pairs) if self.pairs else float("nan")

    @property
    def lag_frames_rot(self) -> float:
        return self.lag_num_rot / self.lag_den_rot if self.lag_den_rot > 0 else float("nan")

    @property
    def lag_frames_trans(self) -> float:
        return self.lag_num_trans / self.lag_den_trans if self.lag_den_trans > 0 else float("nan")


def temporal_sums(
    R_est: Sequence[np.ndarray | None],
    t_est: Sequence[np.ndarray | None],
    R_true: Sequence[np.ndarray],
    t_true: Sequence[np.ndarray],
) -> TemporalSums:
    """One time-ordered sequence of estimates (None: no pose at that frame) against its truth."""
    pairs, rot2, tr2 = 0, 0.0, 0.0
    num_r = den_r = num_t = den_t = 0.0
    for k in range(1, len(R_true)):
        if R_est[k] is None:
            continue
        d_true = so3_log(R_true[k] @ R_true[k - 1].T)
        dt_true = np.asarray(t_true[k]) - np.asarray(t_true[k - 1])
        if R_est[k - 1] is not None:
            rot2 += float(np.sum((so3_log(R_est[k] @ R_est[k - 1].T) - d_true) ** 2))
            tr2 += float(np.sum((np.asarray(t_est[k]) - np.asarray(t_est[k - 1]) - dt_true) ** 2))
            pairs += 1
        e_r = so3_log(R_est[k] @ R_true[k].T)  # estimate relative to truth: −Δ when one frame late
        e_t = np.asarray(t_est[k]) - np.asarray(t_true[k])
        num_r -= float(e_r @ d_true)
        den_r += float(d_true @ d_true)
        num_t -= float(e_t @ dt_true)
        den_t += float(dt_true @ dt_true)
    return TemporalSums(pairs, rot2, tr2, num_r, den_r, num_t, den_t)


def jitter(
    R_est: Sequence[np.ndarray | None],
    t_est: Sequence[np.ndarray | None],
    R_true: Sequence[np.ndarray],
    t_true: Sequence[np.ndarray],
) -> tuple[float, float, int]:
    """Jitter of a pose sequence: RMS over consecutive pairs of the frame-to-frame change minus the
    truth's, ``‖log(R̂ₖ₊₁ R̂ₖᵀ) − log(Rₖ₊₁ Rₖᵀ)‖`` (deg) and ``‖(t̂ₖ₊₁ − t̂ₖ) − (tₖ₊₁ − tₖ)‖`` (t's unit).

    Pairs where either estimate is None are skipped. Returns (rotation deg, translation, pairs)."""
    s = temporal_sums(R_est, t_est, R_true, t_true)
    return s.jitter_deg, s.jitter_trans, s.pairs


def lag_frames(
    R_est: Sequence[np.ndarray | None],
    t_est: Sequence[np.ndarray | None],
    R_true: Sequence[np.ndarray],
    t_true: Sequence[np.ndarray],
) -> tuple[float, float]:
    """How many frames an estimate trails the truth, least squares along the truth's motion:
    ``−Σ eₖ·Δₖ / Σ ‖Δₖ‖²`` with eₖ the estimate's error against the truth at frame k and Δₖ the
    truth's change from frame k−1 to k. An estimate equal to the truth m frames earlier gives ≈ m
    (exactly m for constant velocity); noise averages out, slowly where the motion per frame is small
    against the noise (translation at long range). Returns (rotation, translation); NaN when the truth
    does not move or no frame has an estimate."""
    s = temporal_sums(R_est, t_est, R_true, t_true)
    return s.lag_frames_rot, s.lag_frames_trans
