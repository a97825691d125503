"""Lens distortion: the camera model a frame's pixels come from, beyond the pinhole K.

Three models, each OpenCV's, with OpenCV's coefficient order (a calibration's ``dist`` vector as it is):

- ``pinhole`` — no distortion, no coefficients (the default: a frame, a BOP camera or a set without one);
- ``plumb_bob`` — Brown–Conrady, ``cv2.undistortPoints``' model: k1 k2 p1 p2 k3, or k1 k2 p1 p2 k3 k4 k5 k6
  (the rational model's denominator k4–k6);
- ``fisheye`` — Kannala–Brandt, ``cv2.fisheye``'s: θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸), k1–k4.

K is the lens's pinhole part (pixel-edge, as every K of this project); the coefficients act on normalised
coordinates, so they are the same in either pixel convention.

Plain Python only: the wire validates a frame header's ``distortion`` with :class:`Distortion`, and a wire
client loads no OpenCV. The remap to the pinhole camera and the point maps are
:mod:`flightpose.core.undistort`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real

#: Each model's coefficient names, in OpenCV's order; the counts a model accepts.
COEFFICIENT_NAMES: dict[str, tuple[str, ...]] = {
    "pinhole": (),
    "plumb_bob": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "fisheye": ("k1", "k2", "k3", "k4"),
}
COEFFICIENT_COUNTS: dict[str, tuple[int, ...]] = {"pinhole": (0,), "plumb_bob": (5, 8), "fisheye": (4,)}
MODELS = tuple(COEFFICIENT_NAMES)


def _counts_text(model: str) -> str:
    counts, names = COEFFICIENT_COUNTS[model], COEFFICIENT_NAMES[model]
    spelled = " or ".join(f"{n} ({' '.join(names[:n])})" if n else "0" for n in counts)
    return f"{spelled} numbers for {model}"


@dataclass(frozen=True)
class Distortion:
    """A lens's distortion model and its coefficients (OpenCV's order). Raises ValueError naming the
    field, the expected and the found value for an unknown model, a count the model does not take, or a
    coefficient that is not a finite number. Hashable: the remap tables are cached by it."""

    model: str = "pinhole"
    coefficients: tuple[float, ...] = ()

    def __post_init__(self):
        if not isinstance(self.model, str) or self.model not in COEFFICIENT_NAMES:
            raise ValueError(f"model: expected one of {', '.join(MODELS)}, found {self.model!r}")
        values = self.coefficients
        if isinstance(values, (str, bytes)) or not hasattr(values, "__len__"):
            raise ValueError(f"coefficients: expected a list of numbers, found {values!r}"[:200])
        bad = [v for v in values if isinstance(v, bool) or not isinstance(v, Real)]
        if bad:
            raise ValueError(f"coefficients: expected numbers, found {bad[0]!r} ({type(bad[0]).__name__})")
        if len(values) not in COEFFICIENT_COUNTS[self.model]:
            raise ValueError(
                f"coefficients: expected {_counts_text(self.model)}, found {len(values)}: {list(values)}"[
                    :200
                ]
            )
        names = COEFFICIENT_NAMES[self.model]
        infinite = [f"{n} = {v}" for n, v in zip(names, values, strict=False) if not math.isfinite(v)]
        if infinite:
            raise ValueError(f"coefficients: expected finite numbers, found {', '.join(infinite)}")
        object.__setattr__(self, "coefficients", tuple(float(v) for v in values))

    @property
    def is_pinhole(self) -> bool:
        """No distortion: the pinhole model, or a model whose coefficients are all zero."""
        return not any(self.coefficients)

    def as_dict(self) -> dict:
        """``{"model", "coefficients"}``: the frame header's ``distortion`` map."""
        return {"model": self.model, "coefficients": list(self.coefficients)}

    def __str__(self) -> str:
        return self.model + "".join(
            f" {n}={v:g}" for n, v in zip(COEFFICIENT_NAMES[self.model], self.coefficients, strict=False)
        )


PINHOLE = Distortion()
