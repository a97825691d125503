"""The README's measured tables are the model card's numbers (export.readme): generated from
models/cube_eval.json, so a re-measured card with a stale README fails here."""

import json
from pathlib import Path

import pytest

from export import readme

ROOT = Path(__file__).resolve().parents[1]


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
