"""The shipped models' accuracy floor: a seeded, never-trained-on set rendered here,
evaluated through the flight pipeline, against the figures the model card states."""

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
FLOOR = MODELS / "cube_floor.json"

pytestmark = pytest.mark.skipif(not FLOOR.exists(), reason="no shipped model yet (models/cube_floor.json)")


@pytest.fixture(scope="module")
def floor_set(tmp_path_factory):
    from export.floor import FLOOR_SET, render_floor_set

    floor = json.loads(FLOOR.read_text())
    assert floor["set"] == FLOOR_SET, "models/cube_floor.json was made for another set: re-run export.ship"
    return render_floor_set(tmp_path_factory.mktemp("floor")), floor


@pytest.mark.parametrize("name,key", [("cube.onnx", "fp32"), ("cube_int8.onnx", "int8")])
def test_shipped_model_keeps_its_accuracy(floor_set, name, key):
    from flightpose.measure.evaluate import evaluate

    root, floor = floor_set
    result = evaluate(MODELS / name, root, "testing", threads=2)
    from export.floor import floor_tolerance

    assert result["n_frames"] == floor["n_frames"]
    for metric, card in (("add_0.1d", floor[key]), ("add_0.5d", floor[f"{key}_add_0.5d"])):
        got, tol = result[metric]["all"], floor_tolerance(card)
        assert got >= card - tol, f"{name}: {metric} all {got:.1f} < card {card:.1f} - {tol:.1f}"
    # the median errors may not grow by more than half of the card's (nor detection drop 5 points)
    from export.floor import floor_errors

    now, then = floor_errors(result), floor[f"{key}_errors"]
    assert now["rot_deg_median"] <= 1.5 * then["rot_deg_median"] + 0.5, (now, then)
    assert now["e_t_median"] <= 1.5 * then["e_t_median"] + 0.005, (now, then)
    assert now["detected"] >= then["detected"] - 5.0, (now, then)


def test_card_quotes_the_floor():
    card = (MODELS / "cube.md").read_text()
    floor = json.loads(FLOOR.read_text())
    assert f"FP32 {floor['fp32']:.1f}" in card and f"INT8 {floor['int8']:.1f}" in card
