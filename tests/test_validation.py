"""The card's renderer validation: export.validation turns eval reports into the compact "renderers"
section (relative paths, each set's sha256 and commands), and export.card renders that section as the
"Two renderers, three noise levels" table with the far range bias verdict computed, never written."""

import json
from pathlib import Path

import pytest

from export.card_renderers import FAR_RANGE_BIAS_GOAL_PCT, _renderers_section
from export.validation import build_section, main


def _bins(near, medium, far, all_):
    return {"near": near, "medium": medium, "far": far, "all": all_}


def _report(data: str, sha: str, refined: bool, far_bias: float, add_far: float = 70.0) -> dict:
    return {
        "model": "models/cube.onnx",
        "model_sha256": "m" * 64,
        "dataset": data,
        "data_sha256": sha,
        "refined": refined,
        "n_frames": 6,
        "n_per_bin": {"near": 2, "medium": 2, "far": 2},
        "seconds_per_frame": 0.1,
        "add_0.1d": _bins(90.0, 80.0, add_far, 80.0),
        "add_0.5d": _bins(100.0, 100.0, 90.0, 96.7),
        "detected": _bins(100.0, 100.0, 95.0, 98.3),
        "range_error_pct": {
            "median": _bins(0.01, -0.02, far_bias, 0.0),
            "median_abs": _bins(0.1, 0.2, 0.3, 0.2),
        },
        "rotation_error_deg_median": _bins(0.3, 0.7, 1.2, 0.7),
        "adi_0.1d": _bins(1.0, 1.0, 1.0, 1.0),  # left out of the section
    }


def _dataset(root: Path, name: str, renderer: str, noise: float) -> str:
    d = root / name
    (d / ".synth").mkdir(parents=True)
    for k in range(2):
        (d / "testing" / f"seq_{k:06d}").mkdir(parents=True)
    cfg = {"format_version": 1, "seed": 123, "frames": 3, "size": 1024}
    if renderer != "numpy":  # as flightpose synth writes it: the numpy backend and noise 1 write no entry
        cfg |= {"renderer": renderer, "spp": 64}
    if noise != 1.0:
        cfg["noise_scale"] = noise
    (d / ".synth" / "config.json").write_text(json.dumps(cfg))
    return f"data/{name}"


@pytest.fixture
def reports(tmp_path, monkeypatch):
    """Two sets (numpy and mitsuba at noise 1) with served and network-alone reports, in a working
    directory of their own so that every path is relative."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").mkdir()
    served, network = [], []
    for renderer, sha, bias in (("mitsuba", "a" * 64, 0.35), ("numpy", "b" * 64, -0.05)):
        data = _dataset(tmp_path / "data", f"{renderer}123_n1", renderer, 1.0)
        for refined, out in ((True, served), (False, network)):
            path = f"{renderer}{'' if refined else '_network'}.json"
            (tmp_path / path).write_text(
                json.dumps(_report(data, sha, refined, bias, 70.0 if refined else 50.0))
            )
            out.append(path)
    return served, network


def test_section_holds_relative_paths_hashes_and_commands(reports):
    served, network = reports
    section = build_section(served, network)
    assert section["model"] == "models/cube.onnx" and section["model_sha256"] == "m" * 64
    assert [(s["renderer"], s["noise_scale"]) for s in section["sets"]] == [("mitsuba", 1.0), ("numpy", 1.0)]
    mit, num = section["sets"]
    assert mit["data"] == "data/mitsuba123_n1" and mit["data_sha256"] == "a" * 64
    assert mit["synth_command"] == (
        "flightpose synth --out data/mitsuba123_n1 --train-scenes 0 --val-scenes 0 --test-scenes 2 "
        "--frames 3 --size 1024 --seed 123 --renderer mitsuba --noise-scale 1 --spp 64"
    )
    assert num["synth_command"].endswith("--renderer numpy --noise-scale 1") and num["spp"] is None
    assert mit["eval_command"] == (
        "flightpose eval --model models/cube.onnx --data data/mitsuba123_n1 --json mitsuba.json"
    )
    assert mit["network_eval_command"].endswith("--refine off --json mitsuba_network.json")
    assert mit["served"]["range_bias_pct"]["far"] == 0.35 and mit["network"]["add_0.1d"]["far"] == 50.0
    assert "adi_0.1d" not in mit["served"]
    assert not any(str(v).startswith("/") for s in section["sets"] for v in s.values() if isinstance(v, str))


def test_cli_replaces_the_section_and_keeps_the_rest(reports, tmp_path):
    served, network = reports
    out = tmp_path / "cube_eval.json"
    out.write_text(json.dumps({"eval": {"x": 1}, "renderers": {"sets": []}}))
    assert main(["--out", str(out), "--sets", *served, "--network", *network]) == 0
    doc = json.loads(out.read_text())
    assert doc["eval"] == {"x": 1} and len(doc["renderers"]["sets"]) == 2


def test_mismatched_reports_are_refused(reports, tmp_path, capsys):
    served, network = reports
    with pytest.raises(ValueError, match="--refine off report among --sets"):
        build_section(network[:1], [])
    with pytest.raises(ValueError, match="served .* among --network"):
        build_section(served, served[:1])
    with pytest.raises(ValueError, match="none of the --sets"):
        build_section(served[:1], network[1:])
    other = json.loads(Path(served[1]).read_text()) | {"model_sha256": "n" * 64}
    Path(served[1]).write_text(json.dumps(other))
    with pytest.raises(ValueError, match="2 different models"):
        build_section(served, [])
    out = tmp_path / "cube_eval.json"
    out.write_text("{}")
    assert main(["--out", str(out), "--sets", *served]) == 2
    assert "different models" in capsys.readouterr().err and json.loads(out.read_text()) == {}


def _set(renderer, noise, far_bias, network=None):
    served = {
        "add_0.1d": _bins(90.0, 80.0, 70.0, 80.0),
        "add_0.5d": {"all": 96.7},
        "detected": {"all": 98.3},
        "range_bias_pct": {"far": far_bias},
        "rotation_error_deg_median": {"all": 0.71},
        "n_frames": 6,
        "n_per_bin": {"near": 2, "medium": 3, "far": 1},
    }
    return {
        "renderer": renderer,
        "noise_scale": noise,
        "seed": 123,
        "spp": 64 if renderer == "mitsuba" else None,
        "data": f"data/{renderer}123_n{noise:g}",
        "data_sha256": "c" * 64,
        "synth_command": f"flightpose synth --renderer {renderer}",
        "served": served,
        "network": network,
    }


def test_renderers_section_renders_rows_and_the_far_bias_verdict():
    net = {"add_0.1d": _bins(60.0, 50.0, 40.0, 50.0)}
    renderers = {
        "sets": [_set("mitsuba", 0.0, 0.05), _set("mitsuba", 1.0, -0.31, net), _set("numpy", 2.0, None)]
    }
    text = "\n".join(_renderers_section(renderers))
    assert text.startswith("## Two renderers, three noise levels")
    rows = [line for line in text.splitlines() if line.startswith("| mitsuba") or line.startswith("| numpy")]
    assert rows[0] == "| mitsuba | 0 | 90.0 | 80.0 | 70.0 | 80.0 | 96.7 | 98.3 | +0.050 | 0.71 | met |"
    assert rows[1].endswith("| -0.310 | 0.71 | missed |")
    assert rows[2].endswith("| – | 0.71 | – |")
    assert f"far bias < {FAR_RANGE_BIAS_GOAL_PCT:g} %" in text
    assert "mitsuba at noise 1: 60.0 / 50.0 / 40.0 / 50.0 (served: 90.0 / 80.0 / 70.0 / 80.0)" in text
    assert "not met for mitsuba at noise 1, numpy at noise 2." in text
    assert "(64 spp)" in text and "seed 123" in text and "frames near / medium / far: 2 / 3 / 1." in text
    assert "`data/numpy123_n2`: `flightpose synth --renderer numpy`" in text


def test_renderers_section_is_absent_without_sets():
    assert _renderers_section(None) == [] and _renderers_section({"sets": []}) == []


def test_synth_command_names_the_flags_config_json_records():
    from export.validation import synth_command

    cfg = {"seed": 5, "frames": 2, "size": 512, "test_scenes": 4, "renderer": "numpy", "noise_scale": 0.0}
    assert synth_command("data/x", cfg | {"depth_range_d": [1.0, 2.5]}) == (
        "flightpose synth --out data/x --train-scenes 0 --val-scenes 0 --test-scenes 4 --frames 2 --size 512 "
        "--seed 5 --renderer numpy --noise-scale 0 --depth-range 1 2.5"
    )
