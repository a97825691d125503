"""WDR losses (docs/method.md, "Training"): sigmoid focal objectness, the 3D ray-projection pose loss
(paper eq. 3–7), the 2D pixel loss kept for the ablation, and an optional range term.

Reduction: each loss is summed over its cells (positives and background for the focal loss,
positives for the pose losses) and the sum is averaged over the images of the batch, so a batch of 8
is the authors' scale and the learning rate scales linearly with the batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def sigmoid_focal_loss(
    logits: torch.Tensor, labels: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0
) -> torch.Tensor:
    """Focal loss (Lin et al. 2017) summed over non-ignored cells.

    ``FL = −α_t (1 − p_t)^γ log p_t``; logits (N, C), labels (N,) with −1 ignore, 0 background, c+1 class c.
    """
    keep = labels >= 0
    logits, labels = logits[keep], labels[keep]
    target = F.one_hot(labels, logits.shape[1] + 1)[:, 1:].to(logits.dtype)
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    a_t = alpha * target + (1 - alpha) * (1 - target)
    return (a_t * (1 - p_t) ** gamma * ce).sum()


def ray_projection_loss(
    corners_px: torch.Tensor,
    corners_cam: torch.Tensor,
    K_int: torch.Tensor,
    diameter: torch.Tensor,
    beta: float = 0.02,
) -> torch.Tensor:
    """3D loss (paper eq. 3–7), summed over cells: for each predicted corner pixel û, the ray
    v = K⁻¹[û, 1]; the true camera-frame corner X projected onto it, X̂ = v vᵀX / (vᵀv); then
    SmoothL1_β(X̂/d, X/d), mean over the 24 coordinates of a cell.

    corners_px (P, 8, 2) pixels, corners_cam (P, 8, 3) mm, K_int (3, 3) or one camera per cell
    (P, 3, 3) (fovea views each have their own), diameter (P,) mm.
    """
    ones = torch.ones_like(corners_px[..., :1])
    K_inv = torch.linalg.inv(K_int).to(corners_px.dtype)
    rays = torch.cat([corners_px, ones], dim=-1) @ K_inv.transpose(-1, -2)
    scale = (rays * corners_cam).sum(-1, keepdim=True) / (rays * rays).sum(-1, keepdim=True)
    d = diameter.view(-1, 1, 1).to(corners_px.dtype)
    per = F.smooth_l1_loss((scale * rays) / d, corners_cam / d, beta=beta, reduction="none")
    return per.mean(dim=(1, 2)).sum()


def range_loss(
    corners_px: torch.Tensor, target_px: torch.Tensor, depth_d: torch.Tensor, beta: float = 0.02
) -> torch.Tensor:
    """The range a cell's corners imply, summed over cells (not in the paper; it takes the fovea pass's
    range bias from ~2 % long to under 1 %).

    The ray loss measures each corner's error perpendicular to its ray, so a cell whose 8 corners
    shrink or grow together about their centroid — a range error of ΔZ — costs only about
    (ΔZ / Z) · d / 2 in it: at 9 d a 0.1 d range error (ADD-0.1d's whole tolerance) costs 0.006 d.
    This term costs it in diameters along the line of sight: with s the RMS distance of the corners
    from their centroid (pixels), ΔZ / d ≈ (Z / d) · log(s_true / s_pred), through SmoothL1_β.
    It is blind to a shift or rotation of the corners in the image (the ray loss's part).

    corners_px, target_px (P, 8, 2) pixels in the same camera; depth_d (P,) the target's depth in
    diameters (the mean camera-frame z of its corners / d).
    """

    def spread_sq(x):
        return ((x - x.mean(dim=1, keepdim=True)) ** 2).sum(-1).mean(-1)

    log_ratio = 0.5 * (torch.log(spread_sq(target_px) + 1e-6) - torch.log(spread_sq(corners_px) + 1e-6))
    err = depth_d.to(corners_px.dtype) * log_ratio
    return F.smooth_l1_loss(err, torch.zeros_like(err), beta=beta, reduction="sum")


def pixel_loss(corners_px: torch.Tensor, target_px: torch.Tensor) -> torch.Tensor:
    """2D loss for the ablation: L1 between predicted and true pixels, mean over the 16 coordinates
    of a cell, summed over cells. It weighs a far object's error like a near one's in pixels."""
    return (corners_px - target_px).abs().mean(dim=(1, 2)).sum()
