"""Poses on the wire: the pose fields of a pose message <-> a pose in the runtime's units.

The runtime holds a pose as ``R`` (model → camera) and ``t`` in mm (fusion's ``PoseEstimate``, the
refinement, the pose filter, the metrics), with a 6×6 covariance over (δθ rad, δt mm), rotation first;
the wire carries ``quaternion``, ``translation_m`` and a row-major covariance over (x, y, z [m], rot x,
y, z [rad]) as in ROS PoseWithCovariance: here, and only here, mm and m meet. :func:`pose_message`
writes those fields, :func:`pose_from_message` reads them back. This module needs nothing of
:mod:`flightpose.wire.protocol`.
"""

from __future__ import annotations

from typing import Any, Literal, NamedTuple

import numpy as np

from flightpose.core.geometry import matrix_to_quaternion, quaternion_to_matrix

#: The translation units a pose may be given or read in: "mm" (the runtime's: ``PoseEstimate``, the pose
#: filter, the metrics) or "m" (the wire's own). A covariance is over (δθ rad, δt in the same unit),
#: rotation first.
LengthUnit = Literal["mm", "m"]
_WIRE_ORDER = [3, 4, 5, 0, 1, 2]  # (rot, trans) <-> the wire's (trans, rot), either way
_MM_PER_M = np.array([1.0, 1.0, 1.0, 1e3, 1e3, 1e3])  # scales a (rot, trans) vector from m to mm


class Pose(NamedTuple):
    """A pose read off the wire: ``R`` model → camera (3×3), ``t`` in the unit asked for, ``covariance``
    6×6 over (δθ rad, δt in that unit), rotation first, or None where the message had none."""

    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray | None


def _check_unit(unit: str) -> None:
    if unit not in ("mm", "m"):
        raise ValueError(f"unit: expected 'mm' or 'm', found {unit!r}")


def covariance_to_wire(cov_rot_trans_mm: np.ndarray) -> list[float] | None:
    """Fusion's 6×6 (rot rad, trans mm) → the wire's row-major (x, y, z [m], rot x, y, z [rad])."""
    cov = np.asarray(cov_rot_trans_mm, dtype=np.float64)
    scale = np.array([1e-3, 1e-3, 1e-3, 1.0, 1.0, 1.0])
    out = cov[np.ix_(_WIRE_ORDER, _WIRE_ORDER)] * np.outer(scale, scale)
    if not np.all(np.isfinite(out)):
        return None
    return out.ravel().tolist()


def covariance_from_wire(values: list[float] | None, unit: LengthUnit = "mm") -> np.ndarray | None:
    """The wire's row-major 6×6 (x, y, z [m], rot x, y, z [rad]) → (rot rad, trans ``unit``), or None."""
    _check_unit(unit)
    if values is None:
        return None
    cov = np.asarray(values, np.float64).reshape(6, 6)[np.ix_(_WIRE_ORDER, _WIRE_ORDER)]
    return cov * np.outer(_MM_PER_M, _MM_PER_M) if unit == "mm" else cov


def pose_message(
    R: np.ndarray | None,
    t: np.ndarray | None,
    covariance: np.ndarray | None = None,
    *,
    unit: LengthUnit = "mm",
    filtered: bool = False,
) -> dict[str, Any]:
    """The pose fields of a :class:`PoseMessage` from a pose in the runtime's units: ``R`` model →
    camera, ``t`` in ``unit`` ("mm": a ``PoseEstimate``, the pose filter's; "m": as the wire has it),
    ``covariance`` 6×6 over (δθ rad, δt ``unit``). ``quaternion``, ``translation_m``, ``covariance`` (or
    with ``filtered`` the ``filtered_*`` three); all null when ``R`` is None (no pose), the covariance
    null when absent or not finite. :func:`pose_from_message` reads them back."""
    _check_unit(unit)
    prefix = "filtered_" if filtered else ""
    fields: dict[str, Any] = dict.fromkeys(
        (f"{prefix}quaternion", f"{prefix}translation_m", f"{prefix}covariance")
    )
    if R is None:
        return fields
    fields[f"{prefix}quaternion"] = [float(v) for v in matrix_to_quaternion(R)]
    if unit == "mm":
        fields[f"{prefix}translation_m"] = [float(v) * 1e-3 for v in t]
        cov_mm = covariance
    else:
        fields[f"{prefix}translation_m"] = [float(v) for v in t]
        # through mm, so the wire values are those covariance_to_wire gives a fusion covariance
        cov_mm = None if covariance is None else covariance * np.outer(_MM_PER_M, _MM_PER_M)
    fields[f"{prefix}covariance"] = None if cov_mm is None else covariance_to_wire(cov_mm)
    return fields


def pose_from_message(msg: dict[str, Any], *, unit: LengthUnit = "mm", filtered: bool = False) -> Pose | None:
    """The pose of an unpacked pose message in the runtime's units (``pose_message``'s inverse): the
    measured pose of an ``ok`` message, or with ``filtered`` the filter's pose (``serve --track``,
    whatever the status); None where the message has none."""
    _check_unit(unit)
    prefix = "filtered_" if filtered else ""
    q, t = msg.get(f"{prefix}quaternion"), msg.get(f"{prefix}translation_m")
    if q is None or t is None or (not filtered and msg.get("status") != "ok"):
        return None
    t_m = np.asarray(t, np.float64)
    return Pose(
        quaternion_to_matrix(np.asarray(q, np.float64)),
        t_m * 1e3 if unit == "mm" else t_m,
        covariance_from_wire(msg.get(f"{prefix}covariance"), unit),
    )
