"""Every option of every command has help text, and its help shows the default as a new user expects:
stated once, never "(default: None)", and a required option says it is required instead of looking
defaulted. The parsers are built without running a command: `build_parser()` where a module has one,
otherwise the command's main, stopped where it would parse its arguments."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from pathlib import Path

import pytest

from flightpose.cli import VERBS

ROOT = Path(__file__).resolve().parents[1]
OPTIONAL_PACKAGES = {"torch", "tqdm", "mcap"}  # the train and hil extras

# `python -m` tools that are no verb of `flightpose`, and the function that builds or parses their arguments
MODULE_TOOLS = {
    "export.ab": "main",
    "export.calibrate": "build_parser",
    "export.curve": "main",
    "export.diagnose": "main",
    "export.refine_spec": "build_parser",
    "export.ship": "parse_args",
    "sim_link.empty": "build_parser",
    "flightpose.service.protocol_doc": "main",
}
SCRIPTS = [
    "scripts/fault_check.py",
    "scripts/soak.py",
    "scripts/integrity.py",
    "benchmarks/fusion_bench.py",
    "benchmarks/track_bench.py",
    "benchmarks/service_overhead_bench.py",
    "benchmarks/start_pool_bench.py",
    "benchmarks/refine_kernels_bench.py",
]


class _Built(Exception):
    def __init__(self, parser: argparse.ArgumentParser):
        self.parser = parser


def _stopped_at_parse(monkeypatch, call) -> argparse.ArgumentParser:
    """The parser `call` builds: argument parsing raises with it, so the command never runs."""

    def stop(self, args=None, namespace=None):
        raise _Built(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args", stop)
    with pytest.raises(_Built) as info:
        call()
    monkeypatch.undo()
    return info.value.parser


def _import(name: str):
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] in OPTIONAL_PACKAGES:
            pytest.skip(f"{name} needs {exc.name}")
        raise


def _parser_of(module, func_name: str, monkeypatch) -> argparse.ArgumentParser:
    if hasattr(module, "build_parser") and func_name in ("main", "build_parser"):
        return module.build_parser()
    func = getattr(module, func_name)
    return _stopped_at_parse(monkeypatch, lambda: func(["--help"]))


def _verb_parser(verb: str, monkeypatch) -> argparse.ArgumentParser:
    module_name, func_name, _, _ = VERBS[verb]
    return _parser_of(_import(module_name), func_name, monkeypatch)


def _script_parser(path: str, monkeypatch) -> argparse.ArgumentParser:
    monkeypatch.setattr(sys, "path", list(sys.path))  # the scripts put their folders on it
    spec = importlib.util.spec_from_file_location(Path(path).stem, ROOT / path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] in OPTIONAL_PACKAGES:
            pytest.skip(f"{path} needs {exc.name}")
        raise
    monkeypatch.setattr(sys, "argv", [path, "--help"])  # the benchmarks' main reads sys.argv
    return _stopped_at_parse(monkeypatch, lambda: module.main())


def _documented(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [
        a
        for a in parser._actions
        if not isinstance(a, argparse._HelpAction | argparse._VersionAction) and a.help != argparse.SUPPRESS
    ]


def _expanded(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    """The action's help as --help prints it (its %-placeholders filled in), on one line."""
    params = {k: v for k, v in vars(action).items() if v is not argparse.SUPPRESS}
    params["prog"] = parser.prog
    if params.get("choices") is not None:
        params["choices"] = ", ".join(map(str, params["choices"]))
    return " ".join((action.help % params).split())


def _name(action: argparse.Action) -> str:
    return action.option_strings[-1] if action.option_strings else action.dest


def _has_a_default_to_show(action: argparse.Action) -> bool:
    if action.required or action.nargs == 0:  # required, or a flag (store_true and the like)
        return False
    return action.default not in (None, argparse.SUPPRESS) and action.default != []


def check_parser(command: str, parser: argparse.ArgumentParser) -> None:
    actions = _documented(parser)
    assert actions, f"{command}: no options found"
    problems = []
    for action in actions:
        name = _name(action)
        if not (action.help or "").strip():
            problems.append(f"{name}: no help text")
            continue
        text = _expanded(parser, action)
        if "default: None" in text or "(default: None)" in text:
            problems.append(f"{name}: shows a None default: {text!r}")
        if text.count("default:") > 1:
            problems.append(f"{name}: shows its default twice: {text!r}")
        if action.required and action.option_strings:
            if "required" not in text or "default" in text:
                problems.append(f"{name}: required, but its help does not say so: {text!r}")
        elif _has_a_default_to_show(action) and "default" not in text:
            problems.append(f"{name}: its default {action.default!r} is not shown: {text!r}")
    page = " ".join(parser.format_help().split())
    if "(default: None)" in page:
        problems.append("--help shows '(default: None)'")
    assert not problems, f"{command}:\n  " + "\n  ".join(problems)


@pytest.mark.parametrize("verb", sorted(VERBS))
def test_every_option_of_a_verb_has_help_that_shows_its_default(verb, monkeypatch):
    check_parser(f"flightpose {verb}", _verb_parser(verb, monkeypatch))


@pytest.mark.parametrize("module_name", sorted(MODULE_TOOLS))
def test_every_option_of_a_module_tool_has_help_that_shows_its_default(module_name, monkeypatch):
    parser = _parser_of(_import(module_name), MODULE_TOOLS[module_name], monkeypatch)
    check_parser(f"python -m {module_name}", parser)


@pytest.mark.parametrize("path", SCRIPTS)
def test_every_option_of_a_script_has_help_that_shows_its_default(path, monkeypatch):
    check_parser(f"python {path}", _script_parser(path, monkeypatch))


def _action(parser: argparse.ArgumentParser, option: str) -> argparse.Action:
    return next(a for a in parser._actions if option in a.option_strings)


def test_serve_model_says_it_is_required(monkeypatch):
    parser = _verb_parser("serve", monkeypatch)
    text = _expanded(parser, _action(parser, "--model"))
    assert "required" in text and "default" not in text and "e.g." in text


def test_serve_frames_documents_both_endpoint_prefixes(monkeypatch):
    parser = _verb_parser("serve", monkeypatch)
    text = _expanded(parser, _action(parser, "--frames"))
    assert "'>'" in text and "'@'" in text


def test_the_checker_catches_what_it_is_for():
    p = argparse.ArgumentParser(prog="x")
    p.add_argument("--bare", default=3)
    p.add_argument("--none", help="n (default: %(default)s)")
    p.add_argument("--twice", default=1, help="t (default: %(default)s) (default: 1)")
    p.add_argument("--hidden", default=2, help="h")
    p.add_argument("--needed", required=True, help="the artifact (models/cube.onnx)")
    p.add_argument("--flag", action="store_true", help="a flag")
    with pytest.raises(AssertionError) as info:
        check_parser("x", p)
    message = str(info.value)
    for expected in ("--bare: no help", "--none: shows a None", "--twice: shows its default twice"):
        assert expected in message
    assert "--hidden: its default 2 is not shown" in message and "--needed: required" in message
    assert "--flag" not in message
