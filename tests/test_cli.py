"""The `flightpose` command: usage, and each verb's help naming itself and only files of the repository."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from flightpose.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_no_verb_prints_usage_and_fails(capsys):
    assert main([]) == 2
    captured = capsys.readouterr()
    assert "usage: flightpose VERB" in captured.err and "serve" in captured.err and captured.out == ""
    assert main(["--help"]) == 0 and "usage: flightpose VERB" in capsys.readouterr().out
    assert main(["nonsense"]) == 2


def _help(verb: str, capsys) -> str:
    with pytest.raises(SystemExit) as info:
        main([verb, "--help"])
    assert info.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("verb", ["camera", "serve", "health", "keys"])
def test_a_verbs_help_shows_its_own_name(verb, capsys):
    assert _help(verb, capsys).startswith(f"usage: flightpose {verb} ")


def _files_named(text: str) -> set[str]:
    return set(re.findall(r"\b[\w./-]+\.(?:md|py|toml|onnx)\b", text))


def test_export_help_names_only_files_in_the_repository(capsys):
    pytest.importorskip("torch")
    text = _help("export", capsys)
    assert text.startswith("usage: flightpose export ")
    named = _files_named(text)
    assert named, text  # it does point somewhere: to files a user of the repository has
    missing = [f for f in named if not (ROOT / f).exists()]
    assert not missing, f"help names files outside the repository: {missing}"
