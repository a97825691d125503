"""Training checkpoints: the one definition of what a checkpoint holds, written by training and read
by export, diagnosis and the next day's run.

A checkpoint is a ``torch.save`` dict: ``model`` (state_dict), ``optimizer`` (absent in a shipped
``models/cube.pt``), ``iter``, ``config`` (TrainConfig as a dict), ``num_classes``, ``objects``
(obj_id, keypoints_mm, diameter_mm per class) and ``dataset`` (root, splits, image count).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

OPTIONAL = ("optimizer",)


def save(path: str | Path, state: dict[str, Any]) -> Path:
    """Write atomically (a crash mid-write leaves the previous checkpoint)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load(path: str | Path, device="cpu") -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint here")
    return torch.load(path, map_location=device, weights_only=False)


def without_optimizer(state: dict[str, Any]) -> dict[str, Any]:
    """The shippable part: everything but the optimiser state (which would triple the file)."""
    return {k: v for k, v in state.items() if k not in OPTIONAL}


def warm_start(net: torch.nn.Module, path: str | Path, device="cpu", keypoints=None) -> None:
    """Load weights (a checkpoint's ``model``, or a bare state_dict) into ``net``; a mismatch is named.

    ``keypoints`` (per class, (8, 3) mm: this run's): where the checkpoint's own keypoints differ by a
    scale about their centre (TrainConfig.keypoint_scale), the head is re-expressed for the new ones
    (``export.network.rescale_keypoint_offsets``); keypoints that differ otherwise are refused."""
    init = load(path, device)
    state = init.get("model", init) if isinstance(init, dict) else init
    try:
        net.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(
            f"{path}: weights do not fit the model of this config "
            f"({str(exc).splitlines()[0][:200]}); check backbone, levels and channels"
        ) from None
    if keypoints is None or not isinstance(init, dict) or "objects" not in init:
        return
    old = [np.asarray(o["keypoints_mm"], np.float64) for o in init["objects"]]
    new = [np.asarray(k, np.float64) for k in keypoints]
    scales = {keypoint_scale_between(a, b, path) for a, b in zip(old, new, strict=True)}
    if len(scales) != 1:
        raise ValueError(f"{path}: keypoints rescaled by different factors per class ({sorted(scales)})")
    (scale,) = scales
    if scale == 1.0:
        return
    from export.network import rescale_keypoint_offsets

    rescale_keypoint_offsets(net.head, scale)


def keypoint_scale_between(old: np.ndarray, new: np.ndarray, path: str | Path = "checkpoint") -> float:
    """The factor s with ``new − c = s·(old − c)`` (c the corners' centre, the same for both); rounded
    to 1e-9. Keypoints that are not such a rescaling raise, naming the checkpoint and both sets."""
    c_old, c_new = old.mean(axis=0), new.mean(axis=0)
    a, b = old - c_old, new - c_new
    s = float((a * b).sum() / (a * a).sum())
    tol = 1e-6 * float(np.abs(a).max())
    if np.abs(c_old - c_new).max() > tol or np.abs(b - s * a).max() > tol:
        raise ValueError(
            f"{path}: its keypoints {old.round(3).tolist()} are not a rescaling of this run's "
            f"{new.round(3).tolist()} about their centre; warm-start from weights of the same object"
        )
    return round(s, 9)
