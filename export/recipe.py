"""Training recipes: a chain of training runs as data (``configs/recipes/*.toml``), read, checked and run
by ``flightpose train --recipe FILE [--out DIR] [--from-stage NAME] [--dry-run]``.

Why: shipped weights are the end of a chain of fine-tuning runs, each from the one before, and a model
card's one command line ("fine-tuned from models/cube.pt") cannot reproduce them from a fresh clone. A
recipe lists every stage — its base config, ``--set`` overrides, init (an earlier stage, or the
backbone's own start), the rendered data it trains on (with the ``flightpose synth`` flags that render
it, since datasets are rendered, not downloaded), iterations, seed and threads — and this module turns
each stage into the ``flightpose train`` command line it is, run through ``export.train.main`` itself
(which hands itself to ``main`` here, so this module imports the trainer's config, never the trainer),
so a recipe cannot drift from what the trainer accepts.

A recipe file::

    [recipe]
    name = "cube"
    out = "runs/cube-recipe"            # each stage trains in OUT/<stage name>/

    [datasets.cube1024_many]            # a rendered BOP root: synth flags, seed and size required
    out = "data/cube1024_many"
    synth = { train_scenes = 1600, val_scenes = 40, test_scenes = 0, frames = 5, size = 1024, seed = 11 }

    [[stage]]
    name = "fovea"
    config = "configs/fovea.toml"       # relative to the working directory, as --config is
    init = "imagenet"                   # "imagenet" / "scratch" (the config's backbone) or an earlier stage
    resume = false                      # true: continue init's run (optimiser and schedule) instead
    data = "cube1024_many"
    iterations = 22000                  # this stage's iterations (a resumed stage: beyond init's)
    seed = 0
    threads = 2
    workers = 1
    device = "auto"                     # optional
    overrides = ["max_iters=22000"]     # as --set KEY=VALUE
    evidence = "where each value was recovered from"

Every error names the file, the stage, the field, what was expected and what was found.
"""

from __future__ import annotations

import dataclasses
import shlex
import shutil
import sys
import tomllib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from export import checkpoint
from export.train_config import load_config

INITS = ("imagenet", "scratch")  # the config's own start: the backbone's ImageNet weights, or random
STAGE_FIELDS = {
    "name": str,
    "config": str,
    "init": str,
    "resume": bool,
    "data": str,
    "iterations": int,
    "seed": int,
    "threads": int,
    "workers": int,
    "device": str,
    "overrides": list,
    "notes": str,
    "evidence": str,
}
REQUIRED = ("name", "config", "init", "data", "iterations", "seed", "threads")
# config keys a stage sets through its own fields (or the runner does), never through overrides
OWNED = {"data": "data", "seed": "seed", "threads": "threads", "workers": "workers", "device": "device"}
RUNNER_KEYS = ("out_dir", "stop_iter")
REQUIRED_SYNTH = ("seed", "size")


class RecipeError(ValueError):
    """A recipe that does not say what a chain needs; a ValueError, as the command lines expect."""

    def __init__(self, source: str | Path, where: str, field: str, expected: str, found: Any):
        self.source, self.where, self.field = str(source), where, field
        text = found if isinstance(found, str) and found.startswith("(") else repr(found)
        super().__init__(f"{source}: {where}: {field}: expected {expected}, found {text}")


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A rendered BOP root and the ``flightpose synth`` flags that render it (deterministically)."""

    name: str
    out: str
    synth: tuple[tuple[str, Any], ...]

    def argv(self) -> list[str]:
        args = ["--out", self.out]
        for key, value in self.synth:
            args += [f"--{key.replace('_', '-')}", str(value)]
        return args

    def command(self) -> str:
        return shlex.join(["flightpose", "synth", *self.argv()])

    def rendered(self, split: str = "training") -> bool:
        from flightpose.bop.layout import list_file_path

        return list_file_path(self.out, split).is_file()


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    config: str
    init: str
    data: str
    iterations: int
    seed: int
    threads: int
    resume: bool = False
    workers: int | None = None
    device: str | None = None
    overrides: tuple[str, ...] = ()
    notes: str = ""
    evidence: str = ""

    def settings(self, dataset: Dataset) -> list[str]:
        """The ``--set`` values of this stage, the stage's own fields first."""
        own = [f"data={_value(dataset.out)}", f"seed={self.seed}", f"threads={self.threads}"]
        own += [f"workers={self.workers}"] if self.workers is not None else []
        own += [f"device={_value(self.device)}"] if self.device is not None else []
        return own + list(self.overrides)


@dataclasses.dataclass(frozen=True)
class Recipe:
    path: Path
    name: str
    out: str
    datasets: Mapping[str, Dataset]
    stages: tuple[Stage, ...]

    def stage(self, name: str) -> Stage:
        for s in self.stages:
            if s.name == name:
                return s
        raise RecipeError(self.path, "--from-stage", "name", f"one of {[s.name for s in self.stages]}", name)


@dataclasses.dataclass(frozen=True)
class Step:
    """One stage as it runs: its folder, its train argv and the chain's iterations it covers."""

    stage: Stage
    out: Path
    argv: tuple[str, ...]
    first: int  # iterations of the chain before this stage
    last: int
    copy_from: Path | None  # a resumed stage continues from a copy of its init's checkpoint
    init_ckpt: Path | None

    def command(self) -> str:
        return shlex.join(["flightpose", "train", *self.argv])


def _value(text: str) -> str:
    """A ``--set`` value that reads back as this string: bare where TOML would not read it as another
    type (as the historic command lines wrote paths), quoted otherwise."""
    try:
        parsed = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
    return text if isinstance(parsed, str) else f'"{text}"'


def _check_type(path, where, field, value, kind):
    ok = isinstance(value, kind) and not (kind is int and isinstance(value, bool))
    if not ok:
        raise RecipeError(path, where, field, f"a value of type {kind.__name__}", value)


def _dataset(path: Path, name: str, table: Any) -> Dataset:
    where = f"datasets.{name}"
    if not isinstance(table, Mapping):
        raise RecipeError(path, where, "(the table)", "a table with out and synth", table)
    extra = sorted(set(table) - {"out", "synth"})
    if extra:
        raise RecipeError(path, where, extra[0], "only out and synth", f"({extra[0]} = {table[extra[0]]!r})")
    for field in ("out", "synth"):
        if field not in table:
            raise RecipeError(path, where, field, "an entry", "(none)")
    _check_type(path, where, "out", table["out"], str)
    synth = table["synth"]
    if not isinstance(synth, Mapping):
        raise RecipeError(path, where, "synth", "a table of flightpose synth flags", synth)
    from sim_link.synth import build_parser

    flags = {s for a in build_parser()._actions for s in a.option_strings}
    for key, value in synth.items():
        if key == "out" or f"--{key.replace('_', '-')}" not in flags:
            known = sorted(f[2:].replace("-", "_") for f in flags if f.startswith("--") and f != "--out")
            raise RecipeError(path, f"{where}.synth", key, f"a flightpose synth flag ({known})", "(unknown)")
        if isinstance(value, Mapping | list):
            raise RecipeError(path, f"{where}.synth", key, "a number or string", value)
    for key in REQUIRED_SYNTH:  # a set is rendered, not downloaded: without its seed and size it is lost
        if key not in synth:
            raise RecipeError(path, f"{where}.synth", key, "an entry (a rendered set needs it)", "(none)")
    return Dataset(name, table["out"], tuple(synth.items()))


def _stage(path: Path, index: int, table: Any, datasets, earlier: list[Stage]) -> Stage:
    where = f"stage[{index}]"
    if not isinstance(table, Mapping):
        raise RecipeError(path, where, "(the table)", "a [[stage]] table", table)
    if isinstance(table.get("name"), str):
        where = f"stage[{index}] {table['name']!r}"
    for key in table:
        if key not in STAGE_FIELDS:
            raise RecipeError(path, where, key, f"one of {sorted(STAGE_FIELDS)}", "(an unknown field)")
    for key in REQUIRED:
        if key not in table:
            raise RecipeError(path, where, key, "an entry", "(none)")
    for key, value in table.items():
        _check_type(path, where, key, value, STAGE_FIELDS[key])
    names = [s.name for s in earlier]
    if table["name"] in names:
        raise RecipeError(path, where, "name", "a name no earlier stage has", table["name"])
    if table["data"] not in datasets:
        raise RecipeError(path, where, "data", f"one of the [datasets] ({sorted(datasets)})", table["data"])
    init = table["init"]
    if init not in INITS and init not in names:
        raise RecipeError(
            path, where, "init", f"{' or '.join(map(repr, INITS))} or an earlier stage {names}", init
        )
    if table.get("resume") and init in INITS:
        raise RecipeError(path, where, "init", "an earlier stage (resume continues its run)", init)
    if table["iterations"] < 1:
        raise RecipeError(path, where, "iterations", "at least 1", table["iterations"])
    if table["threads"] < 0 or table.get("workers", 0) < 0:
        field = "threads" if table["threads"] < 0 else "workers"
        raise RecipeError(path, where, field, "0 or more", table[field])
    overrides = table.get("overrides", [])
    for item in overrides:
        key = item.partition("=")[0].strip() if isinstance(item, str) else None
        if not isinstance(item, str) or "=" not in item or not key:
            raise RecipeError(path, f"{where}.overrides", "(an item)", "KEY=VALUE, as --set takes", item)
        if key in OWNED:
            raise RecipeError(
                path, f"{where}.overrides", key, f"set by the stage's field {OWNED[key]!r}", item
            )
        if key in RUNNER_KEYS:
            raise RecipeError(
                path, f"{where}.overrides", key, "set by the recipe runner (--out, iterations)", item
            )
    return Stage(**{**table, "overrides": tuple(overrides)})


def load(path: str | Path) -> Recipe:
    """Read and check a recipe: fields, datasets, inits; then every stage's effective config through
    ``export.train_config.load_config`` (so an unknown key or bad value is refused now, not hours in)."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise RecipeError(path, "(the file)", "path", "a recipe TOML file", "(no such file)") from None
    except tomllib.TOMLDecodeError as e:
        raise RecipeError(path, "(the file)", "syntax", "TOML", f"({e})") from None
    extra = sorted(set(doc) - {"recipe", "datasets", "stage"})
    if extra:
        raise RecipeError(path, "(the file)", extra[0], "only [recipe], [datasets.*], [[stage]]", "(a table)")
    head = doc.get("recipe", {})
    _check_type(path, "recipe", "(the table)", head, dict)
    for key in ("name", "out"):
        if key not in head:
            raise RecipeError(path, "recipe", key, "an entry", "(none)")
        _check_type(path, "recipe", key, head[key], str)
    tables = doc.get("datasets", {})
    _check_type(path, "datasets", "(the table)", tables, dict)
    datasets = {name: _dataset(path, name, table) for name, table in tables.items()}
    raw = doc.get("stage", [])
    if not isinstance(raw, list) or not raw:
        raise RecipeError(path, "stage", "(the list)", "one or more [[stage]] tables", raw)
    stages: list[Stage] = []
    for i, table in enumerate(raw):
        stages.append(_stage(path, i, table, datasets, stages))
    if stages[0].init not in INITS:
        raise RecipeError(
            path, f"stage[0] {stages[0].name!r}", "init", f"one of {list(INITS)}", stages[0].init
        )
    recipe = Recipe(path, head["name"], head["out"], datasets, tuple(stages))
    plan(recipe)  # the effective configs and the iteration arithmetic, checked now
    return recipe


def _config(recipe: Recipe, stage: Stage, settings: list[str]):
    where = f"stage {stage.name!r}"
    if not Path(stage.config).is_file():
        raise RecipeError(
            recipe.path, where, "config", "a TrainConfig TOML file", f"({stage.config}: no such file)"
        )
    try:
        return load_config(stage.config, settings)
    except (ValueError, TypeError) as e:
        raise RecipeError(
            recipe.path, where, "overrides", "keys and values TrainConfig takes", f"({e})"
        ) from None


def plan(recipe: Recipe, out: str | Path | None = None, from_stage: str | None = None) -> list[Step]:
    """Each stage's folder, train argv and chain iterations; from ``from_stage`` on when given."""
    root = Path(out or recipe.out)
    steps: list[Step] = []
    ends: dict[str, int] = {}  # the iteration each stage's run (not the chain) ends at
    chain: dict[str, int] = {}  # the chain's iterations after each stage
    for stage in recipe.stages:
        where = f"stage {stage.name!r}"
        dataset = recipe.datasets[stage.data]
        settings = stage.settings(dataset)
        cfg = _config(recipe, stage, settings)
        start = ends[stage.init] if stage.resume else 0
        end = start + stage.iterations
        if end > cfg.max_iters:
            raise RecipeError(
                recipe.path, where, "iterations",
                f"at most max_iters - {start} = {cfg.max_iters - start} (max_iters {cfg.max_iters})",
                stage.iterations,
            )  # fmt: skip
        if stage.init == "imagenet" and not cfg.pretrained:
            raise RecipeError(
                recipe.path, where, "init", "'scratch' (the config has pretrained = false)", "imagenet"
            )
        if stage.init == "scratch" and cfg.pretrained:
            raise RecipeError(
                recipe.path, where, "init", "'imagenet' (the config has pretrained = true)", "scratch"
            )
        stage_out = root / stage.name
        argv = ["--config", stage.config, "--out", str(stage_out)]
        copy_from = init_ckpt = None
        if stage.resume:
            copy_from = root / stage.init / "ckpt.pt"
            argv.append("--resume")
        elif stage.init not in INITS:
            init_ckpt = root / stage.init / "ckpt.pt"
            argv += ["--init", str(init_ckpt)]
        if end < cfg.max_iters:
            settings = [*settings, f"stop_iter={end}"]
        for item in settings:
            argv += ["--set", item]
        first = chain[stage.init] if stage.init in chain else 0
        ends[stage.name], chain[stage.name] = end, first + stage.iterations
        steps.append(Step(stage, stage_out, tuple(argv), first, chain[stage.name], copy_from, init_ckpt))
    if from_stage is not None:
        recipe.stage(from_stage)
        steps = steps[[s.stage.name for s in steps].index(from_stage) :]
    return steps


def describe(recipe: Recipe, steps: list[Step]) -> str:
    """The plan as text: each stage's data (rendered or the command that renders it) and command line."""
    lines = [f"recipe {recipe.name} ({recipe.path}): {len(steps)} of {len(recipe.stages)} stages"]
    for n, step in enumerate(steps, 1):
        s, dataset = step.stage, recipe.datasets[step.stage.data]
        start = "resumes" if s.resume else "from"
        lines += [
            f"[{n}] {s.name}: {s.iterations} iterations (chain {step.first:,}–{step.last:,}), seed {s.seed}, "
            f"{s.threads} threads; {start} {s.init}",
            f"    data {dataset.out}: "
            + ("rendered" if dataset.rendered() else f"missing, rendered by: {dataset.command()}"),
        ]
        if step.copy_from is not None:
            lines.append(f"    cp {step.copy_from} {step.out / 'ckpt.pt'}")
        lines.append(f"    {step.command()}")
    return "\n".join(lines)


def run_step(recipe: Recipe, step: Step, train: Callable[[list[str]], int]) -> None:
    """Render the stage's data when missing, then train it (``train``: ``export.train.main``); check it
    ran all its iterations."""
    dataset = recipe.datasets[step.stage.data]
    if not dataset.rendered():
        from sim_link import synth

        print(f"recipe: rendering {dataset.out}: {dataset.command()}", flush=True)
        if synth.main(dataset.argv()):
            raise RuntimeError(f"{recipe.path}: stage {step.stage.name!r}: {dataset.command()} failed")
    for need in (step.copy_from, step.init_ckpt):
        if need is not None and not need.is_file():
            raise FileNotFoundError(
                f"{recipe.path}: stage {step.stage.name!r} starts from {need}, which is missing: run the recipe "
                f"from stage {step.stage.init!r} (--from-stage {step.stage.init})"
            )
    if step.copy_from is not None:
        step.out.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(step.copy_from, step.out / "ckpt.pt")
    print(f"recipe: stage {step.stage.name}: {step.command()}", flush=True)
    if train(list(step.argv)):
        raise RuntimeError(f"{recipe.path}: stage {step.stage.name!r}: training failed")
    done = checkpoint.Checkpoint.load(step.out / "ckpt.pt").iteration
    expected = (
        checkpoint.Checkpoint.load(step.copy_from).iteration if step.copy_from else 0
    ) + step.stage.iterations
    if done != expected:  # a time limit in the config stopped it early
        raise RuntimeError(
            f"{recipe.path}: stage {step.stage.name!r} stopped at iteration {done}, expected {expected}: "
            f"continue it with flightpose train {shlex.join(list(step.argv[:4]))} --resume ..., then --from-stage"
        )


def main(
    path: str | Path,
    out: str | None = None,
    from_stage: str | None = None,
    dry_run: bool = False,
    *,
    train: Callable[[list[str]], int],
) -> int:
    """``flightpose train --recipe``: the plan, then (unless ``dry_run``) every stage in order, each
    trained by ``train`` (``export.train.main``, which calls this with itself)."""
    try:
        recipe = load(path)
        steps = plan(recipe, out, from_stage)
    except RecipeError as e:
        print(f"flightpose train: {e}", file=sys.stderr)
        return 2
    print(describe(recipe, steps), flush=True)
    if dry_run:
        return 0
    for step in steps:
        run_step(recipe, step, train)
    print(f"recipe {recipe.name}: done; the chain's weights are {steps[-1].out / 'ckpt.pt'}")
    return 0
