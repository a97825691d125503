"""Rotations as the pose filter (``flightpose.track.filter``) and its measures use them: SO(3)'s exponential
and logarithm (axis-angle vector ↔ rotation matrix), the cross-product matrix and the left Jacobian.

The convention is ``flightpose.estimate.fusion``'s covariance: a *left* perturbation about the camera axes,
``R = exp([δθ]×) · R̄``. Plain numpy on 3-vectors and 3×3 matrices (scalar arithmetic where it is
cheaper than numpy's calls for one rotation), so the filter's step stays cheap.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["left_jacobian", "skew", "so3_exp", "so3_log"]

_I3 = np.eye(3)


def skew(w: np.ndarray) -> np.ndarray:
    """``[w]×``: the cross-product matrix, ``[w]× x = w × x``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """``exp([φ]×)``: axis-angle vector (rad) → rotation matrix (Rodrigues)."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    th2 = x * x + y * y + z * z
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    if th2 < 1e-12:  # second order is exact to 1e-18 here
        return _I3 + K + 0.5 * (K @ K)
    th = math.sqrt(th2)
    return _I3 + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / th2) * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """``log(R)``: rotation matrix → axis-angle vector (rad), |φ| ≤ π, stable near 0 and near π."""
    c = max(-1.0, min(1.0, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)))
    s_vec = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # sin θ · axis
    if c > 0.999999:  # θ < 0.08°: sin θ ≈ θ
        return s_vec
    th = math.acos(c)
    if c > -0.99:
        return (th / math.sin(th)) * s_vec
    # Near π the antisymmetric part vanishes; the axis is in the symmetric part: (R + Rᵀ)/2 − c I = (1 − c) a aᵀ.
    B = 0.5 * (R + R.T) - c * _I3
    i = int(np.argmax(np.diag(B)))
    a = B[:, i] / math.sqrt(max(B[i, i] * (1.0 - c), 1e-300))
    a /= np.linalg.norm(a)
    if float(a @ s_vec) < 0.0:
        a = -a
    return th * a


def left_jacobian(phi: np.ndarray) -> np.ndarray:
    """J_l(φ): exp(φ + δ) ≈ exp(J_l(φ) δ) exp(φ)."""
    th2 = float(phi @ phi)
    K = skew(phi)
    if th2 < 1e-8:
        return _I3 + 0.5 * K + (K @ K) / 6.0
    th = math.sqrt(th2)
    return _I3 + ((1.0 - math.cos(th)) / th2) * K + ((th - math.sin(th)) / (th2 * th)) * (K @ K)
