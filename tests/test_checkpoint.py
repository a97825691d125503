"""export.checkpoint.Checkpoint: the shipped checkpoints load through it unchanged, a round trip keeps
every entry, and a file that breaks the schema is refused naming the file, the entry, the expected
and the found value."""

from pathlib import Path

import numpy as np
import pytest
import torch

from export.checkpoint import Checkpoint, CheckpointError, without_optimizer

MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED = [MODELS / "cube.pt", *sorted((MODELS / "candidates").glob("*.pt"))]


def _same(a, b) -> bool:
    """Equal entries, tensors compared by value and dtype, containers by type as well as content."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return type(a) is type(b) and list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and a == b


@pytest.mark.parametrize("path", [p for p in SHIPPED if p.is_file()], ids=lambda p: p.name)
def test_shipped_checkpoints_load_and_round_trip_unchanged(path, tmp_path):
    raw = torch.load(path, map_location="cpu", weights_only=False)
    ckpt = Checkpoint.load(path)
    assert ckpt.optimizer is None and ckpt.num_classes == len(ckpt.objects) == 1
    assert ckpt.iteration == raw["iter"] and ckpt.objects[0].keypoints_mm.shape == (8, 3)
    assert ckpt.objects[0].diameter_mm == raw["objects"][0]["diameter_mm"] > 0
    assert _same(ckpt.to_dict(), raw)
    again = Checkpoint.load(ckpt.save(tmp_path / "again.pt"))
    assert _same(torch.load(tmp_path / "again.pt", weights_only=False), raw)
    assert _same(again.to_dict(), raw)


def _state():
    return {
        "model": {"w": torch.zeros(2)},
        "optimizer": {"state": {}, "param_groups": []},
        "iter": 5,
        "config": {"backbone": "darknet_lite"},
        "num_classes": 1,
        "objects": [{"obj_id": 1, "keypoints_mm": np.ones((8, 3)).tolist(), "diameter_mm": 173.2}],
        "dataset": {"root": "data/cube", "train_images": 3},
    }


def test_a_round_trip_keeps_the_optimizer_and_shipping_drops_it(tmp_path):
    state = _state()
    ckpt = Checkpoint.from_dict(state, "x.pt")
    assert _same(Checkpoint.load(ckpt.save(tmp_path / "c.pt")).to_dict(), state)
    shipped = without_optimizer(state)
    assert "optimizer" not in shipped and list(shipped) == [k for k in state if k != "optimizer"]
    with pytest.raises(ValueError, match="read-only"):
        ckpt.objects[0].keypoints_mm[0, 0] = 2.0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda s: s.pop("iter"), r"bad.pt: checkpoint entry iter: expected an entry, found none"),
        (lambda s: s.update(iter="5"), r"entry iter: expected the iterations trained .*found '5'"),
        (
            lambda s: s.update(num_classes=2),
            r"entry num_classes: expected 1 \(the classes in objects\), found 2",
        ),
        (lambda s: s.update(model={"w": [0.0]}), r"entry model\['w'\]: expected a tensor, found list"),
        (lambda s: s.update(config=["x"]), r"entry config: expected a dict, found list \['x'\]"),
        (lambda s: s.update(extra=1), r"entry \(the file\): expected only .*found also \['extra'\]"),
        (
            lambda s: s["objects"][0].update(keypoints_mm=[[0.0, 0.0, 0.0]] * 4),
            r"entry objects\[0\].keypoints_mm: expected 8 finite \(x, y, z\) in mm, found shape \(4, 3\)",
        ),
        (
            lambda s: s["objects"][0].update(diameter_mm=-1.0),
            r"entry objects\[0\].diameter_mm: expected a diameter in mm \(a number > 0\), found -1.0",
        ),
    ],
)
def test_a_malformed_checkpoint_is_refused_by_file_entry_expected_and_found(tmp_path, change, message):
    state = _state()
    change(state)
    path = tmp_path / "bad.pt"
    torch.save(state, path)
    with pytest.raises(CheckpointError, match=message):
        Checkpoint.load(path)


def test_a_file_that_is_no_checkpoint_is_refused(tmp_path):
    path = tmp_path / "list.pt"
    torch.save([1, 2], path)
    with pytest.raises(CheckpointError, match=r"list.pt: checkpoint entry \(the file\): expected a dict"):
        Checkpoint.load(path)
    with pytest.raises(FileNotFoundError, match="no checkpoint here"):
        Checkpoint.load(tmp_path / "none.pt")
