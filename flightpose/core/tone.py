"""A raw sensor's linear samples on a camera's tone curve: what the network and the refinement read.

The frames the models are made for are 8-bit, on the camera response ``v = s^(1/γ)`` (the simulator's
``sqrt``, γ = 2: ``sim_link.sensor``; the refinement undoes it, ``RefineSpec.response_gamma``). A raw
sensor (``mono16`` on the wire, a 16-bit PNG on disk) delivers linear counts ``c`` of ``b`` significant bits:
``round(255·(c / (2^b − 1))^(1/γ))`` is the 8-bit frame a camera of that response would have delivered.
numpy only.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["DEFAULT_RESPONSE_GAMMA", "wide_to_8bit"]

#: the camera response (gamma) of the frames a model without a refinement key was made for: the simulator's
#: tone curve, ``sqrt`` (sim_link.sensor); a model with one carries its own (``RefineSpec.response_gamma``)
DEFAULT_RESPONSE_GAMMA = 2.0


@lru_cache(maxsize=8)
def _tone_table(bits: int, gamma: float) -> np.ndarray:
    """The 65,536-entry table of ``wide_to_8bit``: entries above ``2^bits − 1`` saturate."""
    top = float((1 << bits) - 1)
    v = np.minimum(np.arange(1 << 16, dtype=np.float64) / top, 1.0)
    return np.round(255.0 * v ** (1.0 / gamma)).astype(np.uint8)


def wide_to_8bit(samples: np.ndarray, bits: int, gamma: float = DEFAULT_RESPONSE_GAMMA) -> np.ndarray:
    """A raw sensor's linear 16-bit samples (``bits`` significant) as the 8-bit frame of a camera with the
    response ``v^(1/gamma)``: ``round(255·(s / (2^bits − 1))^(1/gamma))``, one table read a pixel."""
    return _tone_table(int(bits), float(gamma)).take(samples)
