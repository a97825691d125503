"""The card's integrity table: export.integrity_section turns scripts/integrity.py's report into the compact
"integrity" section (counts, no per-frame records, no machine paths), and export.card_integrity renders
it scenario by scenario with the four rules' verdict."""

import json

import pytest

from export.card_integrity import integrity_section
from export.integrity_section import build_section, main

RULES_OK = {
    "no unsupported ok": True,
    "no ok with ADD > 0.5 d": True,
    "no ok with NEES > 27.86": True,
    "re-acquired after every disturbance": True,
}


def _report(tmp_path) -> str:
    black = {
        "scenario": "black",
        "frames": 80,
        "statuses": {"ok": 45, "predicted": 22, "lost": 11, "unanswered": 2},
        "unsupported_ok": [],
        "ok_with_truth": 45,
        "ok_add_over_0.1d": [0, 1, 2],
        "ok_add_over_0.5d": [],
        "ok_nees_over_bound": [4, 5],
        "nees_median": 18.43,
        "reacquire_frames": [11, None],  # the second disturbance never re-acquired
        "rules": RULES_OK | {"no ok with NEES > 27.86": False},
        "records": [{"index": 0}],
    }
    cold = {
        "scenario": "cold_start",
        "frames": 75,
        "statuses": {"no_target": 75},
        "unsupported_ok": 0,
        "ok_with_truth": 0,
        "ok_add_over_0.1d": 0,
        "ok_add_over_0.5d": 0,
        "ok_nees_over_bound": 0,
        "nees_median": None,
        "reacquire_frames": 0,
        "rules": RULES_OK,
    }
    rep = {
        "model": str(tmp_path / "models" / "cube.onnx"),
        "model_sha256": "a" * 64,
        "rate_hz": 10.0,
        "nees_bound": 27.856,
        "config": {"frames_per_burst": 10, "seed": 0},
        "cpu_count": 2,
        "loadavg": [1.5, 1.2, 1.0],
        "results": [black, cold],
        "ok": False,
    }
    path = tmp_path / "integrity.json"
    path.write_text(json.dumps(rep))
    return path.name


def test_the_section_counts_each_scenario_s_failures_and_keeps_no_records_or_machine_paths(
    tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    section = build_section(_report(tmp_path))
    black, cold = section["scenarios"]
    assert (
        black["ok_add_over_0.1d"] == 3 and black["ok_nees_over_bound"] == 2 and black["unsupported_ok"] == 0
    )
    assert cold["reacquire_frames"] is None and "records" not in black
    assert section["model"] == "models/cube.onnx" and section["command"].endswith("--json integrity.json")
    assert not section["ok"]


def test_the_card_states_each_scenario_against_the_rules(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    lines = integrity_section(build_section(_report(tmp_path)))
    text = "\n".join(lines)
    assert "1 of 2 scenarios pass" in text and "load average 1.50 on 2 cores" in text
    rows = [line for line in text.splitlines() if line.startswith(("| black", "| cold_start"))]
    assert rows == [
        "| black | 80 | 45 | 22 | 11 | 0 | 3 / 45 | 0 / 45 | 2 / 45 | 18.4 | 11, never | FAIL |",
        "| cold_start | 75 | 0 | 0 | 0 | 0 | 0 / 0 | 0 / 0 | 0 / 0 | – | n/a | pass |",
    ]
    assert integrity_section(None) == [] and integrity_section({"scenarios": []}) == []


def test_a_report_without_results_is_refused(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"results": []}))
    out = tmp_path / "cube_eval.json"
    out.write_text(json.dumps({"eval": {}}))
    assert main(["--out", str(out), "--report", str(bad)]) == 2
    assert "expected an integrity report with results" in capsys.readouterr().err
    with pytest.raises(ValueError):
        build_section(str(bad))
