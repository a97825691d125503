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


def warm_start(net: torch.nn.Module, path: str | Path, device="cpu") -> None:
    """Load weights (a checkpoint's ``model``, or a bare state_dict) into ``net``; a mismatch is named."""
    init = load(path, device)
    state = init.get("model", init) if isinstance(init, dict) else init
    try:
        net.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(
            f"{path}: weights do not fit the model of this config "
            f"({str(exc).splitlines()[0][:200]}); check backbone, levels and channels"
        ) from None
