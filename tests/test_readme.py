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
