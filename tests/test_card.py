"""The model card is a function of its JSON: models/cube.md regenerates byte-identical from
models/cube_eval.json and the shipped artifact's metadata (what ``python -m export.ship --recard`` does)."""

import json
from pathlib import Path

import pytest

MODELS = Path(__file__).resolve().parents[1] / "models"

pytestmark = pytest.mark.skipif(
    not (MODELS / "cube_eval.json").is_file(), reason="no shipped model yet (models/cube_eval.json)"
)


def test_committed_card_regenerates_byte_identical_from_its_json():
    from export.card import render_card
    from flightpose.estimate.model import load_model

    doc = json.loads((MODELS / "cube_eval.json").read_text())
    meta = load_model(MODELS / "cube.onnx", threads=1, warmup=0).metadata.model_dump(mode="json")
    text = render_card(doc, meta, "cube")
    committed = (MODELS / "cube.md").read_text()
    assert text == committed, (
        "models/cube.md differs from its JSON: run python -m export.ship --recard --out models"
    )


def test_card_lists_the_benches_in_order_and_skips_missing_ones():
    from export.card import BENCH_KEYS, render_card
    from flightpose.estimate.model import load_model

    doc = json.loads((MODELS / "cube_eval.json").read_text())
    meta = load_model(MODELS / "cube.onnx", threads=1, warmup=0).metadata.model_dump(mode="json")
    present = [k for k in BENCH_KEYS if doc.get(k)]
    assert len(present) >= 2
    full = render_card(doc, meta)
    fewer = render_card({**doc, present[-1]: None}, meta)
    assert full.count("## End-to-end latency per stage") == len(present)
    assert fewer.count("## End-to-end latency per stage") == len(present) - 1


def test_learning_curve_counts_the_iterations_the_card_states():
    """The curve counts the whole chain's iterations, as the card's training line does (a log that begins part
    way through the chain: ``export.ship --training-log-start``), so its last validation is the last iteration."""
    doc = json.loads((MODELS / "cube_eval.json").read_text())
    if not doc.get("curve"):
        pytest.skip("the card has no learning curve")
    iterations = [
        int(line.split("|")[1])
        for line in doc["curve"].splitlines()
        if line.startswith("| ") and line[2].isdigit()
    ]
    assert iterations and iterations[-1] == doc["training"]["iterations"], (
        f"the learning curve ends at iteration {iterations[-1] if iterations else None}, the card states "
        f"{doc['training']['iterations']}: python -m export.ship --recard --training-log ... --training-log-start N"
    )


def test_the_card_splits_accuracy_by_the_sky_behind_the_target():
    from export.card_background import background_section

    def res(all_pct):
        return {"background": {"black": {"n": 7, "add_0.1d": {"near": 100.0, "all": all_pct}}, "earth": {}}}

    fp32 = res(90.0) | {"closed_loop": res(80.0)}
    heldout = {"name": "held", "fp32": res(70.0), "fp32_loop": res(60.0)}
    lines = background_section(fp32, heldout, "test")
    rows = [line for line in "\n".join(lines).splitlines() if line.startswith(("| test", "| held"))]
    assert rows == [
        "| test | single frames | black | 100.0 | – | – | 90.0 | 7 |",
        "| test | the loop | black | 100.0 | – | – | 80.0 | 7 |",
        "| held | single frames | black | 100.0 | – | – | 70.0 | 7 |",
        "| held | the loop | black | 100.0 | – | – | 60.0 | 7 |",
    ]  # a sky without frames (earth here) has no row
    assert background_section({}, None, "test") == []  # results from before the split: no section


def test_a_side_by_side_bench_splits_into_two_documents_and_the_card_states_int8_over_fp32():
    """``bench --vs`` measures FP32 and INT8 in one run; the card keeps each as its own bench document and
    states the INT8 speed-up (FP32 time ÷ INT8 time) from the pair's ratios, for acquisition and the loop."""
    from export.card import _side_by_side_lines
    from export.ship import split_vs

    def result(path, total, loop=None):
        lat = {s: {q: total for q in ("p50", "p90", "p99", "mean")} for s in ("total", "session")}
        acc = {"add_0.1d_pct": 94.0 if "int8" not in path else 93.5}
        return {"model": {"path": path}, "latency_ms": lat, "loop": loop, "accuracy": acc}

    ratios = {"total_mean": 0.8, "total_p50": 0.9, "total_p99": 0.5, "session_p50": 0.7}
    doc = {
        "timed_frames": 200,
        "results": [result("models/cube.onnx", 100.0), result("models/cube_int8.onnx", 80.0)],
        "ratios": {"vs_over_model": ratios},
    }
    fp32, int8 = split_vs(doc)
    assert [d["results"][0]["model"]["path"] for d in (fp32, int8)] == [
        "models/cube.onnx",
        "models/cube_int8.onnx",
    ]
    assert fp32["side_by_side"]["with"] == "cube_int8.onnx" and int8["side_by_side"]["with"] == "cube.onnx"
    assert "ratios" not in fp32 and fp32["timed_frames"] == 200
    rows = [
        line
        for line in "\n".join(_side_by_side_lines([fp32, int8])).splitlines()
        if line.startswith("| single")
    ]
    assert rows == ["| single frames (acquisition) | 1.25× | 1.11× | 2.00× | 1.43× | 94.0 / 93.5 |"]
    assert _side_by_side_lines([fp32]) == [] and _side_by_side_lines([int8]) == []  # one half: no ratio


def test_the_paced_flight_scene_is_compared_with_lock_step_frame_by_frame():
    """The card's flight-scene bench says how many frames real time answered as lock-step does (the paths
    ``eval --track`` takes), matched by capture stamp (a superseded frame has no answer to compare)."""
    from export.card import _lockstep_line
    from export.ship import path_agreement

    def doc(answers, add_pct):
        log = [{"stamp": 0.1 * k, "status": s, "pose_from": p} for k, (s, p) in answers.items()]
        return {"results": [{"frames_log": log, "accuracy": {"add_0.1d_pct": add_pct}}]}

    paced = doc({0: ("ok", "refined"), 1: ("predicted", "tracked"), 3: ("ok", "refined")}, 66.7)
    lock = doc(
        {0: ("ok", "refined"), 1: ("ok", "refined"), 2: ("ok", "refined"), 3: ("ok", "refined")}, 100.0
    )
    agree = path_agreement(paced, lock)
    assert agree == {
        "frames": 3,
        "same": 2,
        "ok": {"paced": 2, "lockstep": 3},
        "add_0.1d_pct": {"paced": 66.7, "lockstep": 100.0},
    }
    (line,) = _lockstep_line(agree)
    assert "2 of 3 frames answered alike" in line and "ADD-0.1d 66.7 / 100.0 %" in line
    assert _lockstep_line(None) == []


def test_the_latency_section_names_the_machine_its_benches_ran_on():
    from export.card import _machine_line

    system = {
        "cpu": "AMD EPYC",
        "machine": "x86_64",
        "cores_usable": 1,
        "cpu_count": 2,
        "versions": {"numpy": "2"},
    }
    (line, blank) = _machine_line([{"results": []}, {"system": system}])
    assert line.startswith(
        "The benches below ran on one machine: AMD EPYC (x86_64), 1 of 2 cores usable; numpy 2."
    )
    assert blank == "" and _machine_line([]) == [] and _machine_line([{"results": []}]) == []
