"""The card's camera-model table: export.lens_twins turns eval reports on lens twins (one held-out set's
poses through each lens) into the "camera_models" section, refusing sets that are not twins, and
export.card_lenses renders it with each lens's worst bin against its pinhole twin."""

import json
from pathlib import Path

import pytest

from export.card_lenses import camera_models_section
from export.lens_twins import build_section, main


def _twin(root: Path, name: str, lens: dict | None, seed: int = 8820) -> str:
    d = root / "data" / name
    (d / ".synth").mkdir(parents=True)
    for k in range(2):
        (d / "testing" / f"seq_{k:06d}").mkdir(parents=True)
    cfg = {"format_version": 1, "seed": seed, "frames": 6, "size": 1024} | (
        {"distortion": lens} if lens else {}
    )
    (d / ".synth" / "config.json").write_text(json.dumps(cfg))
    return f"data/{name}"


def _report(root: Path, data: str, far: float, sha: str, refined: bool = True) -> str:
    rep = {
        "model": "models/cube.onnx",
        "model_sha256": "m" * 64,
        "dataset": data,
        "data_sha256": sha,
        "refined": refined,
        "n_frames": 12,
        "add_0.1d": {"near": 95.0, "medium": 80.0, "far": far, "all": (95.0 + 80.0 + far) / 3},
    }
    path = root / f"{Path(data).name}.json"
    path.write_text(json.dumps(rep))
    return path.name


@pytest.fixture
def twins(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    pin = _report(tmp_path, _twin(tmp_path, "lens_pin", None), 89.5, "a" * 64)
    barrel = {"model": "plumb_bob", "coefficients": [-0.25, 0.0, 0.0, 0.0, 0.0]}
    pb = _report(tmp_path, _twin(tmp_path, "lens_pb", barrel), 82.6, "b" * 64)
    fisheye = {"model": "fisheye", "coefficients": [-0.05, 0.01, 0.0, 0.0]}
    fe = _report(tmp_path, _twin(tmp_path, "lens_fe", fisheye), 89.0, "c" * 64)
    return [pb, fe, pin]


def test_the_section_puts_the_pinhole_twin_first_with_each_lens_and_its_commands(twins):
    section = build_section(twins)
    assert [s["camera"] for s in section["sets"]] == ["pinhole", "fisheye", "plumb_bob"]
    pb = section["sets"][2]
    assert pb["coefficients"] == [-0.25, 0.0, 0.0, 0.0, 0.0] and pb["data"] == "data/lens_pb"
    assert pb["synth_command"].endswith(
        "--seed 8820 --renderer numpy --noise-scale 1 --distortion plumb_bob -0.25 0 0 0 0"
    )
    assert section["sets"][0]["synth_command"].endswith("--noise-scale 1")  # the pinhole twin: no lens flag
    assert "twin_of" not in pb


def test_the_card_states_each_lens_s_worst_bin_against_the_pinhole_twin(twins):
    lines = camera_models_section(build_section(twins))
    rows = [line for line in "\n".join(lines).splitlines() if line.startswith("| ") and "camera" not in line]
    rows = [r for r in rows if not r.startswith("|---")]
    assert rows == [
        "| pinhole | – | 95.0 | 80.0 | 89.5 | 88.2 | – | – | 12 |",
        "| fisheye | -0.05 0.01 0 0 | 95.0 | 80.0 | 89.0 | 88.0 | -0.5 | met | 12 |",
        "| plumb_bob | -0.25 0 0 0 0 | 95.0 | 80.0 | 82.6 | 85.9 | -6.9 | missed | 12 |",
    ]
    assert camera_models_section(None) == [] and camera_models_section({"sets": []}) == []


def test_sets_that_are_not_twins_or_lack_the_pinhole_camera_are_refused(twins, tmp_path, capsys):
    other = _report(tmp_path, _twin(tmp_path, "lens_other", None, seed=1), 90.0, "d" * 64)
    with pytest.raises(ValueError, match="not twins"):
        build_section([*twins, other])
    with pytest.raises(ValueError, match="exactly one pinhole twin"):
        build_section(twins[:2])
    out = tmp_path / "cube_eval.json"
    out.write_text(json.dumps({"eval": {}}))
    assert main(["--out", str(out), "--sets", *twins[:2]]) == 2
    assert "export.lens_twins: expected exactly one pinhole twin" in capsys.readouterr().err
    assert main(["--out", str(out), "--sets", *twins]) == 0
    doc = json.loads(out.read_text())
    assert doc["eval"] == {} and len(doc["camera_models"]["sets"]) == 3
