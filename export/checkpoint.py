"""Training checkpoints: the one definition of what a checkpoint holds (:class:`Checkpoint`), and the
one writer and reader of it, for training, export, diagnosis and the next day's run.

On disk a checkpoint is a ``torch.save`` dict: ``model`` (state_dict), ``optimizer`` (absent in a
shipped ``models/cube.pt``), ``iter``, ``config`` (TrainConfig as a dict), ``num_classes``, ``objects``
(obj_id, keypoints_mm, diameter_mm per class) and ``dataset`` (root, splits, image count). The dict is
built and read here alone, so an entry changes in one place, and a file that does not hold what the
schema says is refused by name (the file, the entry, what was expected, what was found) instead of
failing later as a ``KeyError`` deep in export.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

OPTIONAL = ("optimizer",)
#: the entries of a checkpoint file, in the order training writes them
KEYS = ("model", "optimizer", "iter", "config", "num_classes", "objects", "dataset")
OBJECT_KEYS = ("obj_id", "keypoints_mm", "diameter_mm")
KEYPOINTS_SHAPE = (8, 3)  # the box corners the head predicts, mm


class CheckpointError(ValueError):
    """A checkpoint that does not hold what the schema says. A ValueError, as the command lines'
    error handling expects; the message names the file, the entry, the expected and the found value."""

    def __init__(self, source: str | Path, key: str, expected: str, found: str):
        self.source, self.key, self.expected, self.found = str(source), key, expected, found
        super().__init__(f"{source}: checkpoint entry {key}: expected {expected}, found {found}")


def _found(value: Any) -> str:
    """A found value, short: its repr (cut at 80 characters), with its type where that is not plain."""
    text = repr(value)
    text = text if len(text) <= 80 else text[:77] + "..."
    return text if isinstance(value, int | float | str | type(None)) else f"{type(value).__name__} {text}"


def _integer(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _entries(state: Mapping, keys: tuple[str, ...], source, where: str, optional=()) -> None:
    """Every key of ``keys`` (but the ``optional``) present, and no other."""
    for key in keys:
        if key not in state and key not in optional:
            raise CheckpointError(source, f"{where}{key}", "an entry", f"none (entries: {list(state)})")
    extra = [k for k in state if k not in keys]
    if extra:
        raise CheckpointError(
            source, where.rstrip(".") or "(the file)", f"only {list(keys)}", f"also {extra}"
        )


@dataclasses.dataclass(frozen=True)
class CheckpointObject:
    """One class of the model: its BOP obj_id, the 8 keypoints its head predicts (mm) and its
    diameter (mm), as the training run had them (export writes them into the artifact)."""

    obj_id: int
    keypoints_mm: np.ndarray  # (8, 3) float64, read-only
    diameter_mm: float

    @classmethod
    def from_dict(cls, value: Any, source: str | Path, index: int) -> CheckpointObject:
        where = f"objects[{index}]"
        if not isinstance(value, Mapping):
            raise CheckpointError(source, where, f"a dict of {list(OBJECT_KEYS)}", _found(value))
        _entries(value, OBJECT_KEYS, source, where + ".")
        obj_id, d = value["obj_id"], value["diameter_mm"]
        if not _integer(obj_id) or obj_id < 1:
            raise CheckpointError(source, f"{where}.obj_id", "a BOP obj_id (an integer >= 1)", _found(obj_id))
        try:
            kp = np.array(value["keypoints_mm"], np.float64)
        except (TypeError, ValueError):
            kp = np.full((0,), np.nan)
        if kp.shape != KEYPOINTS_SHAPE or not np.all(np.isfinite(kp)):
            found = f"shape {kp.shape}" if kp.shape != KEYPOINTS_SHAPE else "non-finite values"
            raise CheckpointError(source, f"{where}.keypoints_mm", "8 finite (x, y, z) in mm", found)
        if (
            isinstance(d, bool)
            or not isinstance(d, int | float | np.number)
            or not (np.isfinite(d) and d > 0)
        ):
            raise CheckpointError(
                source, f"{where}.diameter_mm", "a diameter in mm (a number > 0)", _found(d)
            )
        kp.setflags(write=False)
        return cls(int(obj_id), kp, float(d))

    def to_dict(self) -> dict[str, Any]:
        return {
            "obj_id": self.obj_id,
            "keypoints_mm": self.keypoints_mm.tolist(),
            "diameter_mm": self.diameter_mm,
        }


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """What a training checkpoint holds, typed. ``model`` and ``optimizer`` are state_dicts as torch
    writes them; ``config`` is the TrainConfig as a dict, as the run had it (older runs lack newer keys:
    export fills them with today's defaults); ``dataset`` records where the images came from. Built by
    ``of_training`` or ``from_dict`` (which check the schema), written by ``save``, read by ``load``."""

    model: Mapping[str, torch.Tensor]
    iteration: int  # the file's "iter": iterations trained
    config: Mapping[str, Any]
    num_classes: int
    objects: tuple[CheckpointObject, ...]
    dataset: Mapping[str, Any]
    optimizer: Mapping[str, Any] | None = None  # None: a shipped checkpoint (weights for --init)

    @classmethod
    def of_training(cls, cfg, model: torch.nn.Module, optimizer, iteration: int, objects, train_images: int):
        """A training run's checkpoint at ``iteration``: ``cfg`` its TrainConfig, ``objects`` its classes
        (``export.data.ObjectModel``), the dataset entry naming the roots as absolute paths (export.ship
        makes the shipped copy's portable). Built through ``from_dict``: the schema holds for training's
        own checkpoints as for any file."""
        state = {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "iter": int(iteration),
            "config": dataclasses.asdict(cfg),
            "num_classes": len(objects),
            "objects": [
                {"obj_id": o.obj_id, "keypoints_mm": o.keypoints.tolist(), "diameter_mm": o.diameter}
                for o in objects
            ],
            "dataset": {
                "root": str(Path(cfg.data).resolve()),
                "extra_roots": [str(Path(r).resolve()) for r in cfg.extra_data],
                "train_split": cfg.train_split,
                "train_images": int(train_images),
                "val_split": cfg.val_split,
            },
        }
        return cls.from_dict(state, f"the checkpoint of iteration {iteration}")

    @classmethod
    def from_dict(cls, state: Any, source: str | Path = "checkpoint") -> Checkpoint:
        """The checkpoint of a ``torch.load``-ed dict; whatever the schema does not allow raises a
        :class:`CheckpointError` naming ``source``, the entry, the expected and the found value."""
        if not isinstance(state, Mapping):
            raise CheckpointError(source, "(the file)", f"a dict of {list(KEYS)}", _found(state))
        _entries(state, KEYS, source, "", OPTIONAL)
        model, optimizer, it, n = state["model"], state.get("optimizer"), state["iter"], state["num_classes"]
        if not isinstance(model, Mapping) or not model:
            raise CheckpointError(source, "model", "a non-empty state_dict (name -> tensor)", _found(model))
        for name, value in model.items():
            if not isinstance(value, torch.Tensor):
                raise CheckpointError(source, f"model[{name!r}]", "a tensor", type(value).__name__)
        if optimizer is not None and not isinstance(optimizer, Mapping):
            raise CheckpointError(source, "optimizer", "an optimizer state_dict", _found(optimizer))
        if not _integer(it) or it < 0:
            raise CheckpointError(source, "iter", "the iterations trained (an integer >= 0)", _found(it))
        for key in ("config", "dataset"):
            if not isinstance(state[key], Mapping):
                raise CheckpointError(source, key, "a dict", _found(state[key]))
        if not isinstance(state["objects"], list | tuple) or not state["objects"]:
            raise CheckpointError(
                source, "objects", "a non-empty list, a dict per class", _found(state["objects"])
            )
        objects = tuple(CheckpointObject.from_dict(o, source, i) for i, o in enumerate(state["objects"]))
        if not _integer(n) or n != len(objects):
            raise CheckpointError(
                source, "num_classes", f"{len(objects)} (the classes in objects)", _found(n)
            )
        return cls(model, int(it), state["config"], int(n), objects, state["dataset"], optimizer)

    def to_dict(self) -> dict[str, Any]:
        """The file's dict, in training's order of entries; no ``optimizer`` entry where there is none."""
        out: dict[str, Any] = {"model": self.model}
        if self.optimizer is not None:
            out["optimizer"] = self.optimizer
        out.update(
            iter=self.iteration,
            config=self.config,
            num_classes=self.num_classes,
            objects=[o.to_dict() for o in self.objects],
            dataset=self.dataset,
        )
        return out

    def save(self, path: str | Path) -> Path:
        """Write atomically (a crash mid-write leaves the previous checkpoint)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.to_dict(), tmp)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path, device="cpu") -> Checkpoint:
        return cls.from_dict(_read(path, device), path)

    def without_optimizer(self) -> Checkpoint:
        """The shippable part: everything but the optimiser state (which would triple the file)."""
        return dataclasses.replace(self, optimizer=None)

    @property
    def keypoints(self) -> list[np.ndarray]:
        """Each class's keypoints (8, 3) mm, in class order."""
        return [o.keypoints_mm for o in self.objects]


def _read(path: str | Path, device="cpu") -> Any:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint here")
    return torch.load(path, map_location=device, weights_only=False)


# The dict form, for a caller that edits a checkpoint's entries before writing it again (export.ship
# makes the shipped copy's paths portable): both ways through Checkpoint, so it meets the same schema.


def save(path: str | Path, state: Checkpoint | Mapping[str, Any]) -> Path:
    """Write a checkpoint (a :class:`Checkpoint`, or its dict form, checked first) atomically."""
    ckpt = state if isinstance(state, Checkpoint) else Checkpoint.from_dict(state, path)
    return ckpt.save(path)


def load(path: str | Path, device="cpu") -> dict[str, Any]:
    """A checkpoint file, checked, in its dict form (``Checkpoint.load`` gives the typed one)."""
    return Checkpoint.load(path, device).to_dict()


def without_optimizer(state: Mapping[str, Any]) -> dict[str, Any]:
    """The dict form's shippable part: everything but the optimiser state."""
    return Checkpoint.from_dict(state).without_optimizer().to_dict()


def read_weights(
    path: str | Path, device="cpu"
) -> tuple[Mapping[str, torch.Tensor], list[np.ndarray] | None]:
    """(state_dict, keypoints per class or None) of the weights to warm-start from: a checkpoint (checked
    as ``Checkpoint.load`` checks it), or a file of weights alone — a bare state_dict, or a dict whose
    ``model`` entry is one (with ``objects`` keypoints where it has them) — as other tools write them."""
    raw = _read(path, device)
    if isinstance(raw, Mapping) and all(k in raw for k in KEYS if k not in OPTIONAL):
        ckpt = Checkpoint.from_dict(raw, path)
        return ckpt.model, ckpt.keypoints
    if isinstance(raw, Mapping) and "model" in raw:
        objects = raw.get("objects")
        keypoints = [np.asarray(o["keypoints_mm"], np.float64) for o in objects] if objects else None
        return raw["model"], keypoints
    return raw, None


def warm_start(net: torch.nn.Module, path: str | Path, device="cpu", keypoints=None) -> None:
    """Load weights (``read_weights``: a checkpoint, or a bare state_dict) into ``net``; a mismatch is named.

    ``keypoints`` (per class, (8, 3) mm: this run's): where the checkpoint's own keypoints differ by a
    scale about their centre (TrainConfig.keypoint_scale), the head is re-expressed for the new ones
    (``export.network.rescale_keypoint_offsets``); keypoints that differ otherwise are refused."""
    state, old = read_weights(path, device)
    try:
        net.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(
            f"{path}: weights do not fit the model of this config "
            f"({str(exc).splitlines()[0][:200]}); check backbone, levels and channels"
        ) from None
    if keypoints is None or old is None:
        return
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
