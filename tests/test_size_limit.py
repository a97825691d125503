"""The card's far limit of a smaller sensor: export.size_limit bins a served eval report by range in 1-d steps
(ADD-0.1d, detection, the refined and too-small shares) with the refinement's own limit on that camera, and
export.card_sizes renders it with the reason."""

import json

import pytest

import export.size_limit as size_limit
from export.card_sizes import size_limit_section

D = 178.5


def _frame(z_d, ok=True, within=True, refined=True):
    return {
        "depth_mm": z_d * D,
        "status": "ok" if ok else "no_target",
        "add_mm": (0.05 if within else 0.3) * D if ok else None,
        "pose_from": "refined" if refined else "fovea",
        "refine_skipped": "" if refined else "too_small",
    }


@pytest.fixture
def report(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    d = tmp_path / "data" / "size512"
    (d / ".synth").mkdir(parents=True)
    (d / "testing" / "seq_000000").mkdir(parents=True)
    (d / ".synth" / "config.json").write_text(json.dumps({"seed": 8830, "frames": 4, "size": 512}))
    frames = [
        _frame(1.5),
        _frame(1.7, within=False),
        _frame(6.2, refined=False),
        _frame(6.8, ok=False, refined=False),
    ]
    rep = {"model": "models/cube.onnx", "model_sha256": "m" * 64, "dataset": "data/size512", "refined": True}
    (tmp_path / "r.json").write_text(json.dumps(rep | {"diameter_mm": D, "frames": frames}))
    monkeypatch.setattr(size_limit, "refine_limit_d", lambda model, data, diameter: (102.0, 5.3))
    return "r.json"


def test_the_far_limit_is_binned_by_range_with_the_refinement_s_own_limit(report):
    section = size_limit.build_section(report)
    assert [s["d"] for s in section["steps"]] == [[1, 2], [6, 7]]
    near, far = section["steps"]
    assert near == {
        "d": [1, 2],
        "frames": 2,
        "add_0.1d": 50.0,
        "detected": 100.0,
        "refined": 100.0,
        "too_small": 0.0,
    }
    assert far["detected"] == 50.0 and far["too_small"] == 100.0 and far["add_0.1d"] == 50.0
    assert section["size"] == 512 and section["refine_limit_d"] == 5.3
    text = "\n".join(size_limit_section(section))
    assert (
        "## The far limit at 512²" in text and "at 512² beyond 5.3 d the network's pose answers alone" in text
    )
    assert "| 6–7 | 2 | 50.0 | 50.0 | 0.0 | 100.0 |" in text
    assert size_limit_section(None) == [] and size_limit_section({"steps": []}) == []
