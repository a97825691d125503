"""Ensemble-aware sampling quotas N_k (paper eq. 1–2), shared by training and inference."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: The paper's α (cells kept in all) and λ (sharpness of the level assignment); FusionConfig's defaults.
ALPHA = 10.0
LAMBDA = 1.0


def level_quotas(
    size: float, reference_sizes: Sequence[float], alpha: float = ALPHA, lam: float = LAMBDA
) -> np.ndarray:
    """Cells per pyramid level for an object of 2D size ``size`` (pixels): paper eq. 1–2.

    ``Δ_k = |log2(S / s_k)|``, ``N_k = round(α · exp(−λ Δ_k²) / Σ_j exp(−λ Δ_j²))``. With α = 10,
    λ = 1 and s = (32, 64, 128, 256, 512): S = 64 → [2, 6, 2, 0, 0]. λ = 0 spreads evenly; λ → ∞
    is the hard assignment to the nearest level.
    """
    s = np.asarray(reference_sizes, dtype=np.float64)
    if s.ndim != 1 or s.size == 0 or np.any(s <= 0):
        raise ValueError(f"reference_sizes: expected positive sizes, found {list(reference_sizes)}")
    size = max(float(size), 1e-6)
    delta = np.abs(np.log2(size / s))
    logits = -lam * delta**2
    w = np.exp(logits - logits.max())  # stable for large λ
    # round half away from zero, as the authors' code does with Python round on positives
    return np.floor(alpha * w / w.sum() + 0.5).astype(np.int64)


def object_size(points_2d: np.ndarray) -> float:
    """Object size S: the longer side of the 2D extent of the projected keypoints (pixels)."""
    p = np.asarray(points_2d, dtype=np.float64).reshape(-1, 2)
    extent = p.max(axis=0) - p.min(axis=0)
    return float(extent.max())
