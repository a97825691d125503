"""The README's measured tables are the model card's numbers (export.readme): generated from
models/cube_eval.json, so a re-measured card with a stale README fails here; its opening summary quotes the
same JSON, and its Python example runs as written."""

import ast
import importlib
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from export import readme

ROOT = Path(__file__).resolve().parents[1]
STATUSES = ("ok", "no_target", "too_few_inliers", "pnp_failed", "passes_disagree")


def _code_blocks(text: str, language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```$", text, flags=re.S | re.M)


def _summary_row(text: str, name: str) -> str:
    """The row ``name`` of the summary table that opens the README (before its first code block)."""
    head = text.split("```", 1)[0]
    rows = [line for line in head.splitlines() if line.startswith(f"| {name} |")]
    assert len(rows) == 1, f"README.md: expected one summary row '| {name} |' before the first code block"
    return rows[0]


@pytest.mark.skipif(not readme.EVAL_JSON.is_file(), reason="no shipped model card numbers")
def test_readme_tables_are_the_cards():
    assert readme.main(["--check"]) == 0, "README.md is stale: run python -m export.readme"
    text = (ROOT / "README.md").read_text()
    doc = json.loads(readme.EVAL_JSON.read_text())
    served = doc["eval"]["cube.onnx"]["add_0.1d"]["all"]
    assert (
        f"{served:.1f}**" in text.split("<!-- generated: accuracy -->")[1].split("<!-- end: accuracy -->")[0]
    )


def test_blocks_are_checked():
    with pytest.raises(ValueError, match="expected one of"):
        readme.render("<!-- generated: nope -->\nx\n<!-- end: nope -->", {})
    with pytest.raises(ValueError, match="opened"):
        readme.render("<!-- generated: accuracy -->\nno end", {})
    assert readme.render("plain prose", {}) == "plain prose"


def test_readme_runs_the_tests_as_ci_does():
    """The README's test command is the one .ci/run runs: in parallel processes (pytest-xdist,
    ``-n auto``), which keeps the suite within minutes on a loaded two-core machine."""
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if "pytest" in line]
    assert len(ci) == 1 and ci[0].startswith("python -m pytest ") and " -n auto" in ci[0], ci
    readme_text = (ROOT / "README.md").read_text()
    assert f"&& {ci[0]}\n" in readme_text, f"README.md does not run the tests as .ci/run does: {ci[0]}"


def test_readme_stays_a_short_read():
    """At most 250 lines of at most 120 characters: the measurements in full live in docs/results.md, every
    command with its options in docs/commands.md."""
    lines = (ROOT / "README.md").read_text().splitlines()
    long = [i for i, line in enumerate(lines, 1) if len(line) > 120]
    assert len(lines) <= 250 and not long, (len(lines), long)
    for doc in ("docs/results.md", "docs/commands.md", "docs/design.md", "models/cube.md"):
        assert (ROOT / doc).is_file() and doc in "\n".join(lines), doc


@pytest.mark.skipif(not readme.EVAL_JSON.is_file(), reason="no shipped model card numbers")
def test_readme_summary_quotes_the_cards_numbers():
    """The opening table's accuracy (ADD-0.1d, all, on the card's two held-out test sets: single frames and
    the stream loop) and the default path's p99 in the network session's p50 are the card's JSON's."""
    from flightpose.measure.bench_report import BUDGET_P99_SESSIONS, budget_verdict

    text = (ROOT / "README.md").read_text()
    doc = json.loads(readme.EVAL_JSON.read_text())
    test, held = doc["eval"]["cube.onnx"], doc["heldout"]
    sets = f"`{Path(test['dataset']).name}` / `{held['name']}`"
    single = f"{test['add_0.1d']['all']:.1f} / {held['fp32']['add_0.1d']['all']:.1f} % single frames"
    loop = (
        f"{test['closed_loop']['add_0.1d']['all']:.1f} / {held['fp32_loop']['add_0.1d']['all']:.1f} % "
        "the stream loop"
    )
    accuracy = _summary_row(text, "accuracy")
    for part in ("ADD-0.1d", sets, single, loop):
        assert part in accuracy, f"README.md's summary says {accuracy!r}; the card gives {part!r}"
    default = budget_verdict(doc["bench_track"]["results"][0])  # serve's default: the loop on JPEG frames
    latency = _summary_row(text, "latency")
    parts = [f"p99 {default['ratio']:.1f}× the network session's p50", f"(budget {BUDGET_P99_SESSIONS:g}×)"]
    if default.get("superseded_frames"):  # frames left unanswered are said where the p99 is
        frames = doc["bench_track"]["results"][0]["pacing"]["frames"]
        parts.append(f"{default['superseded_frames']} / {frames} frames superseded")
    for part in parts:
        assert part in latency, f"README.md's summary says {latency!r}; the card gives {part!r}"


def test_readme_python_example_runs():
    """The README's Python block runs as a newcomer would paste it (a fresh interpreter, the repository as
    the working directory) and answers each frame with a status, its path and a pose; each name it imports
    from flightpose comes from the module that defines it."""
    blocks = _code_blocks((ROOT / "README.md").read_text(), "python")
    assert len(blocks) == 1, f"README.md: expected one Python example, found {len(blocks)}"
    code = blocks[0]
    assert len(code.splitlines()) <= 10, "README.md: the Python example is ten lines at most"
    for node in ast.walk(ast.parse(code)):
        if isinstance(node, ast.ImportFrom) and node.module.startswith("flightpose"):
            module = importlib.import_module(node.module)
            for alias in node.names:
                home = getattr(module, alias.name).__module__
                assert home == node.module, (
                    f"README.md imports {alias.name} from {node.module}; it lives in {home}"
                )
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300, check=False
    )
    assert run.returncode == 0, run.stderr[-3000:]
    lines = run.stdout.splitlines()
    assert len(lines) == 3, run.stdout
    for line in lines:
        status, pose_from, *_ = line.split()
        assert status in STATUSES and pose_from in ("wide", "fovea", "refined", "tracked"), line
    assert lines[0].split()[0] == "ok" and "mm; true" in lines[0], run.stdout
