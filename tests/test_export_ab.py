"""The A/B protocol: candidates of one recipe trained on one budget, scored from their final
validation event, resumable, tabled for the model card."""

import json

import pytest

from export import ab
from tests.bop_fixture import write_bop_tree

TINY = """
input_size = [64, 64]
backbone = "darknet_lite"
backbone_width = 0.5
fpn_channels = 16
head_channels = 16
head_depth = 1
gn_groups = 8
warmup_iters = 1
lr_steps = []
threads = 1
log_interval = 1
eval_max_images = 4
augment_photometric = false
"""


@pytest.fixture(scope="module")
def recipe(tmp_path_factory):
    root = tmp_path_factory.mktemp("ab")
    write_bop_tree(
        root / "bop",
        n_scenes=2,
        frames_per_scene=3,
        size_wh=(96, 96),
        splits=("training", "validation"),
        depth_range_d=(1.5, 4.0),
    )
    cfg = root / "tiny.toml"
    cfg.write_text(TINY + f'data = "{root / "bop"}"\ncache_dir = "{root / "cache"}"\n')
    return root, cfg


def test_candidates_train_once_on_one_budget_and_are_tabled(recipe, capsys):
    root, cfg = recipe
    out = root / "runs"
    argv = ["--config", str(cfg), "--iters", "4", "--out", str(out)]
    argv += ["--candidate", "slow", "lr=0.001", "--candidate", "fast", "lr=0.04"]
    assert ab.main(argv) == 0
    doc = json.loads((out / "ab.json").read_text())
    assert doc["iterations"] == 4 and list(doc["candidates"]) == ["slow", "fast"]
    for name, c in doc["candidates"].items():
        log = [json.loads(line) for line in (out / name / "log.jsonl").read_text().splitlines()]
        assert max(r["iter"] for r in log if "loss" in r) == 3  # the budget, not the config's max_iters
        assert c["wide"]["corner_px"]["all"] is not None and c["wide"]["collapsed_px"]["all"] is not None
        assert c["step_ms"] > 0
    table = (out / "ab.md").read_text()
    assert "| slow | `lr=0.001` | wide |" in table and "| fast | `lr=0.04` | wide |" in table
    # a finished candidate is not trained again: the A/B resumes where it stopped
    stamp = (out / "fast" / "log.jsonl").stat().st_mtime_ns
    assert ab.main(argv) == 0
    assert (out / "fast" / "log.jsonl").stat().st_mtime_ns == stamp


def test_bad_candidates_are_refused_naming_the_flag(recipe, capsys):
    _, cfg = recipe
    with pytest.raises(SystemExit):
        ab.main(["--config", str(cfg), "--candidate", "a", "lr0.1"])
    assert "KEY=VALUE" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ab.main(["--config", str(cfg), "--candidate", "a", "--candidate", "a"])
    assert "distinct" in capsys.readouterr().err
