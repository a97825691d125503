"""What the pose filter (``flightpose.track.filter``) fuses, checked at its door.

A fused pose (``Measurement``: R, t in mm, 6×6 covariance over (δθ rad, δt mm): a
``flightpose.estimate.fusion.PoseEstimate`` as it is), or the image's edges alone (``EdgeInformation``:
a refinement started from the filter's own prediction, fused in information form so the prediction
is not counted twice); and ``TrackError``, which names the malformed field of any tracker input. The
filter works in the runtime's units (mm, rad, s), so nothing here converts. Kept apart from the filter
so its inputs can be read without its state machine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "EdgeInformation",
    "Measurement",
    "TrackError",
    "edge_information",
    "measurement_from_estimate",
]


class TrackError(ValueError):
    """A tracker input is malformed: names the field, the expected and the found value."""

    def __init__(self, field_name: str, expected: str, found: object):
        self.field = field_name
        self.expected = expected
        self.found = found
        super().__init__(f"{field_name}: expected {expected}, found {found!r}")


@dataclass(frozen=True)
class Measurement:
    """One fused pose: ``R`` model → camera, ``t`` in mm, ``covariance`` 6×6 over (δθ rad, δt mm)."""

    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray

    def __post_init__(self):
        R = np.asarray(self.R, dtype=np.float64)
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        cov = np.asarray(self.covariance, dtype=np.float64)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise TrackError("R", "a finite 3×3 rotation", R.shape if R.shape != (3, 3) else "non-finite")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise TrackError("t", "3 finite numbers (mm)", t.tolist())
        if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
            raise TrackError(
                "covariance", "a finite 6×6 matrix", cov.shape if cov.shape != (6, 6) else "non-finite"
            )
        cov = 0.5 * (cov + cov.T)
        eig = np.linalg.eigvalsh(cov)
        if eig[0] < -1e-9 * abs(eig[-1]):  # a negative variance (beyond rounding) would corrupt the track
            raise TrackError(
                "covariance", "a positive semi-definite matrix", f"eigenvalues {eig[0]:.3g} … {eig[-1]:.3g}"
            )
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "covariance", cov)


def measurement_from_estimate(estimate) -> Measurement | None:
    """A fused pose (``PoseEstimate``) as a filter measurement; None when it has no pose, or no
    covariance the filter can weigh it by (the frame then coasts on the prediction)."""
    if not estimate.ok:
        return None
    try:
        return Measurement(estimate.R, estimate.t, estimate.covariance)
    except TrackError:
        return None


@dataclass(frozen=True)
class EdgeInformation:
    """What the filter fuses of a refinement started from its own prediction (``FlightLoop``'s tracked
    frames).

    The refined pose (``R``, ``t`` mm) is the maximum a posteriori of that prediction (the refinement's
    prior, ``prior_covariance``, 6×6 over (rad, mm)) and the image's edges, whose own information about
    the pose is ``information`` (6×6 over (rad, mm), linearised at the result). Fusing the pose again
    with the prediction would count the prediction twice; the filter fuses the edges alone, in
    information form (the iterated EKF's update: ``Tracker.update``), so it lands on the refined pose
    with the posterior covariance. Directions the edges leave free (a box's silhouette in some
    rotations) need no variance: they carry no information."""

    R: np.ndarray
    t: np.ndarray
    information: np.ndarray
    prior_covariance: np.ndarray

    @property
    def covariance(self) -> np.ndarray:
        """The refined pose's covariance: the prediction's and the edges' information together."""
        return np.linalg.inv(np.linalg.inv(self.prior_covariance) + self.information)


def edge_information(
    R: np.ndarray, t: np.ndarray, information: np.ndarray, prior_covariance: np.ndarray
) -> EdgeInformation | None:
    """``EdgeInformation`` of a refinement's result (``RefineResult``: R, t mm, ``information``) and the
    prior it started from (6×6 over (rad, mm)), both symmetrised; None when any of it is not finite."""
    info = np.asarray(information, np.float64)
    prior = np.asarray(prior_covariance, np.float64)
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
    if not all(np.all(np.isfinite(x)) for x in (R, t, info, prior)):
        return None
    return EdgeInformation(R, t, 0.5 * (info + info.T), 0.5 * (prior + prior.T))
