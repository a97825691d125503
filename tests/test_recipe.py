"""Training recipes (export.recipe, ``flightpose train --recipe``): the shipped chain parses, matches the
configs its runs logged, prints its plan; a tiny chain runs end to end, each stage from the one before;
malformed recipes are refused by file, stage, field, expected and found."""

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from export import recipe, train, train_config
from export.checkpoint import Checkpoint

ROOT = Path(__file__).resolve().parents[1]
CUBE = ROOT / "configs" / "recipes" / "cube.toml"
CHAIN_LOG = ROOT / "models" / "candidates" / "cube_chain_log.jsonl"
# keys the runs' logs lack were added to TrainConfig later: the behaviour then, as today's key says it
THEN = {"keypoint_scale": 1.0, "near_weight": 1.0, "near_depth_d": 2.0, "fovea_perspective_depth_d": None}
THEN_RANGE_VIEWS = "all"  # before range_loss_views, the range term applied to every entry
# where a run lived, not what it trained: paths, time limits, the runner's own stop
NOT_TRAINING = {"out_dir", "data", "extra_data", "cache_dir", "time_limit_min", "stop_iter"}


@pytest.fixture(autouse=True)
def _repo_root(monkeypatch):
    monkeypatch.chdir(ROOT)  # the recipe's config paths are relative to the repository, as --config's are


def _effective(stage, rec):
    return train_config.load_config(stage.config, stage.settings(rec.datasets[stage.data]))


def _comparable(config: dict) -> dict:
    out = {**THEN, **{k: v for k, v in config.items() if k not in NOT_TRAINING}}
    if out.get("range_loss_weight") and "range_loss_views" not in config:
        out["range_loss_views"] = THEN_RANGE_VIEWS
    return json.loads(json.dumps(out))  # tuples as lists, as the log has them


def test_shipped_recipe_parses_and_chains_from_imagenet():
    rec = recipe.load(CUBE)
    names = [s.name for s in rec.stages]
    assert names[0] == "fovea-base" and names[-1] == "keypoints-0.6"
    assert {"fovea", "range-term", "near-weighting", "runtime-fill-views"} <= set(names)
    assert rec.stages[0].init == "imagenet"
    for before, stage in zip(rec.stages, rec.stages[1:], strict=False):
        assert stage.init == before.name  # each from the one before
    steps = recipe.plan(rec)
    # the chain's iterations are the card's (models/cube_eval.json: 104,000 in all)
    card = json.loads((ROOT / "models" / "cube_eval.json").read_text())["training"]
    assert steps[-1].last == card["iterations"] == 104_000
    for stage in rec.stages:
        assert stage.evidence and rec.datasets[stage.data].command().startswith("flightpose synth --out ")


def test_shipped_recipe_gives_the_configs_the_chain_logged():
    """The last five stages' effective configs are those their runs logged (the chain log's start
    records), and the last one is models/cube.pt's own embedded config."""
    rec = recipe.load(CUBE)
    starts = [json.loads(line) for line in CHAIN_LOG.read_text().splitlines() if '"event": "start"' in line]
    logged = [s["config"] for s in starts]
    stages = rec.stages[-len(logged) :]
    assert [s.name for s in stages][0] == "range-term"
    for stage, config in zip(stages, logged, strict=True):
        effective = _comparable(dataclasses.asdict(_effective(stage, rec)))
        assert effective == _comparable(config), stage.name
    shipped = Checkpoint.load(ROOT / "models" / "cube.pt")
    assert _comparable(dataclasses.asdict(_effective(stages[-1], rec))) == _comparable(dict(shipped.config))
    assert shipped.iteration == stages[-1].iterations


def test_dry_run_prints_every_stage_and_runs_nothing(tmp_path, capsys):
    assert train.main(["--recipe", str(CUBE), "--out", str(tmp_path / "runs"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    rec = recipe.load(CUBE)
    for n, stage in enumerate(rec.stages, 1):
        assert f"[{n}] {stage.name}:" in out
        assert f"--out {tmp_path / 'runs' / stage.name}" in out
    assert out.count("flightpose train --config configs/fovea.toml") == len(rec.stages)
    assert "--set stop_iter=6500" in out and "--resume" in out
    assert not (tmp_path / "runs").exists()
    assert train.main(["--recipe", str(CUBE), "--from-stage", "near-weighting", "--dry-run"]) == 0
    later = capsys.readouterr().out
    assert "[1] near-weighting:" in later and "fovea-base:" not in later


TINY = [
    "input_size=[64, 64]",
    'backbone="darknet_lite"',
    "backbone_width=0.5",
    "fpn_channels=16",
    "head_channels=16",
    "head_depth=1",
    "gn_groups=8",
    "warmup_iters=1",
    "lr=0.04",
    "lr_steps=[]",
    "log_interval=1",
    "eval_interval=1000",
    "eval_max_images=2",
    "checkpoint_interval=1000",
    "augment_photometric=false",
]


def _tiny_recipe(tmp: Path, stages: str) -> Path:
    config = tmp / "tiny.toml"
    config.write_text("\n".join(TINY + [f'cache_dir = "{tmp / "cache"}"']) + "\n")
    path = tmp / "tiny_recipe.toml"
    path.write_text(
        f'[recipe]\nname = "tiny"\nout = "{tmp / "runs"}"\n\n'
        f'[datasets.tiny]\nout = "{tmp / "data"}"\n'
        "synth = { train_scenes = 2, val_scenes = 1, test_scenes = 0, frames = 2, size = 128, seed = 5, "
        "workers = 1 }\n\n" + stages.replace("CONFIG", str(config))
    )
    return path


TINY_STAGES = """
[[stage]]
name = "a"
config = "CONFIG"
init = "scratch"
data = "tiny"
iterations = 2
seed = 0
threads = 1
overrides = ["max_iters=4"]

[[stage]]
name = "b"
config = "CONFIG"
init = "a"
resume = true
data = "tiny"
iterations = 2
seed = 0
threads = 1
overrides = ["max_iters=4"]

[[stage]]
name = "c"
config = "CONFIG"
init = "b"
data = "tiny"
iterations = 2
seed = 1
threads = 1
overrides = ["max_iters=2", "lr=0.0", "warmup_iters=0"]
"""


def _log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def _parameters(state) -> dict:
    return {
        k: v
        for k, v in state.items()
        if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))
    }


def test_tiny_recipe_runs_end_to_end_each_stage_from_the_one_before(tmp_path, capsys):
    """A 3-stage chain on a set the recipe renders: a stops at 2 of a 4-iteration schedule, b resumes it to
    4, c starts from b's weights (at lr 0: c's weights are b's; a fresh model of seed 1 would differ)."""
    path = _tiny_recipe(tmp_path, TINY_STAGES)
    assert train.main(["--recipe", str(path)]) == 0
    assert "rendering" in capsys.readouterr().out
    runs = tmp_path / "runs"
    a, b, c = (Checkpoint.load(runs / n / "ckpt.pt") for n in "abc")
    assert (a.iteration, b.iteration, c.iteration) == (2, 4, 2)
    assert [r["iter"] for r in _log(runs / "b") if r.get("event") == "start"] == [2]
    start_c = next(r for r in _log(runs / "c") if r.get("event") == "start")
    assert start_c["init"] == str(runs / "b" / "ckpt.pt")
    pb, pc = _parameters(b.model), _parameters(c.model)
    assert pb.keys() == pc.keys() and all(torch.equal(pb[k], pc[k]) for k in pb)
    assert not all(torch.equal(_parameters(a.model)[k], pb[k]) for k in pb)  # b trained on from a
    # --from-stage c runs c alone, from b's checkpoint on disk
    assert train.main(["--recipe", str(path), "--from-stage", "c"]) == 0
    assert len([r for r in _log(runs / "c") if r.get("event") == "start"]) == 2


def _refused(tmp_path, stages: str, *fragments: str):
    path = _tiny_recipe(tmp_path, stages)
    with pytest.raises(recipe.RecipeError) as err:
        recipe.load(path)
    message = str(err.value)
    assert message.startswith(str(path)), message
    for fragment in fragments:
        assert fragment in message, message
    return message


STAGE = (
    'name = "a"\nconfig = "CONFIG"\ninit = "scratch"\ndata = "tiny"\niterations = 2\nseed = 0\nthreads = 1\n'
)


@pytest.mark.parametrize(
    ("change", "fragments"),
    [
        (lambda s: s.replace("seed = 0\n", ""), ["stage[0] 'a'", "seed", "expected an entry", "(none)"]),
        (lambda s: s + "colour = 3\n", ["'a'", "colour", "(an unknown field)"]),
        (
            lambda s: s.replace('init = "scratch"', 'init = "b"'),
            ["'a'", "init", "'imagenet' or 'scratch'", "'b'"],
        ),
        (lambda s: s.replace('init = "scratch"', 'init = "imagenet"'), ["'a'", "init", "pretrained = false"]),
        (lambda s: s.replace('data = "tiny"', 'data = "other"'), ["'a'", "data", "['tiny']", "'other'"]),
        (
            lambda s: s.replace("iterations = 2", 'iterations = "2"'),
            ["'a'", "iterations", "of type int", "'2'"],
        ),
        (lambda s: s + 'overrides = ["seed=3"]\n', ["'a'.overrides", "seed", "the stage's field 'seed'"]),
        (lambda s: s + 'overrides = ["colour=3"]\n', ["stage 'a'", "overrides", "unknown key 'colour'"]),
        (lambda s: s + 'overrides = ["max_iters=1"]\n', ["stage 'a'", "iterations", "at most", "found 2"]),
        (lambda s: s + 'overrides = ["stop_iter=1"]\n', ["overrides", "stop_iter", "recipe runner"]),
    ],
)
def test_malformed_stage_is_refused_by_file_stage_field(tmp_path, change, fragments):
    _refused(tmp_path, "[[stage]]\n" + change(STAGE), *fragments)


def test_malformed_recipe_is_refused(tmp_path):
    two = "[[stage]]\n" + STAGE + "\n[[stage]]\n" + STAGE
    _refused(tmp_path, two, "stage[1] 'a'", "name", "a name no earlier stage has")
    resumed = "[[stage]]\n" + STAGE + "resume = true\n"
    _refused(tmp_path, resumed, "init", "an earlier stage (resume continues its run)")
    _refused(tmp_path, "", "stage", "one or more [[stage]] tables")
    path = _tiny_recipe(tmp_path, "[[stage]]\n" + STAGE)
    path.write_text(path.read_text().replace(" seed = 5,", ""))
    with pytest.raises(recipe.RecipeError, match=r"datasets\.tiny\.synth: seed: expected an entry"):
        recipe.load(path)
    path.write_text(path.read_text().replace("frames = 2", "frame = 2"))
    with pytest.raises(
        recipe.RecipeError, match=r"datasets\.tiny\.synth: frame: expected a flightpose synth flag"
    ):
        recipe.load(path)
    with pytest.raises(recipe.RecipeError, match=r"nope\.toml: \(the file\): path"):
        recipe.load(tmp_path / "nope.toml")


def test_recipe_on_the_command_line_refuses_single_run_flags(tmp_path, capsys):
    assert train.main(["--recipe", str(tmp_path / "nope.toml"), "--dry-run"]) == 2
    assert "nope.toml" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["--recipe", str(CUBE), "--config", "configs/fovea.toml"])
    with pytest.raises(SystemExit):
        train.main(["--dry-run"])


def test_the_card_names_the_recipe_of_its_chain():
    """The card's training facts name the chain's recipe (the last stage's command alone cannot reproduce
    the weights); a card whose facts name none has no such line."""
    from export.card import _chain_lines

    training = json.loads((ROOT / "models" / "cube_eval.json").read_text())["training"]
    assert (ROOT / training["chain_recipe"]) == CUBE
    card = (ROOT / "models" / "cube.md").read_text()
    assert "`flightpose train --recipe configs/recipes/cube.toml`" in card
    assert _chain_lines({}) == []
