"""The pinned versions (constraints.txt, which CI and the README's commands install with) cover every
package pyproject.toml asks for, each pinned exactly."""

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    return re.split(r"[\s<>=!~;\[]", requirement.strip(), maxsplit=1)[0].lower().replace("_", "-")


def test_every_dependency_is_pinned_exactly():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = {_name(r) for r in project["dependencies"]}
    for extra in project["optional-dependencies"].values():
        wanted |= {_name(r) for r in extra}
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep and version and "+" not in version, (
                f"constraints.txt: expected NAME==VERSION, found {line!r}"
            )
            pins[_name(name)] = version
    missing = sorted(wanted - set(pins))
    assert not missing, f"constraints.txt: no pin for {missing}"
    assert pins["torch"] == "2.13.0"  # the CPU build on disk
