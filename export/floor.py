"""The CI accuracy floor: a seeded set never trained on, the shipped artifacts' figures on it (written by
``export.ship`` to OUT/NAME_floor.json and quoted by the card) and how far below them
``tests/test_model_floor.py`` lets a figure fall.

One module for the set, its measurement and its tolerance, so that the shipping, the card and the test
cannot disagree on any of them; light to import (the renderer and the evaluation load on use).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

#: The CI accuracy-floor set: seeded, never trained on (the training set uses another seed).
FLOOR_SET = {"train_scenes": 0, "test_scenes": 10, "frames": 10, "size": 1024, "seed": 2026}
FLOOR_TOLERANCE_POINTS = 5.0


def floor_tolerance(card_pct: float) -> float:
    """How far below the card a floor figure may fall: a quarter of it, at least 3 points, at most
    FLOOR_TOLERANCE_POINTS (on 100 frames one frame is one point). Relative, so a card figure of a
    few points still leaves a check that can fail (the ADD-0.5d figure carries it while ADD-0.1d is
    low)."""
    return float(min(FLOOR_TOLERANCE_POINTS, max(3.0, 0.25 * card_pct)))


def render_floor_set(root: str | Path) -> Path:
    from sim_link.synth import generate

    generate(
        root,
        FLOOR_SET["train_scenes"],
        FLOOR_SET["test_scenes"],
        frames=FLOOR_SET["frames"],
        size=FLOOR_SET["size"],
        seed=FLOOR_SET["seed"],
        workers=1,
        progress=False,
    )
    return Path(root)


def floor_errors(result: dict) -> dict[str, float]:
    """Median errors over the floor set (a missed frame counts as infinitely wrong): they keep the
    floor test able to fail even where ADD-0.1d is low."""
    rot = [np.inf if f["rot_deg"] is None else f["rot_deg"] for f in result["frames"]]
    te = [np.inf if f["e_t"] is None else f["e_t"] for f in result["frames"]]
    return {
        "rot_deg_median": float(np.median(rot)),
        "e_t_median": float(np.median(te)),
        "detected": float(result["detected"]["all"]),
    }


def measure_floor(fp32_path: Path, int8_path: Path, threads: int) -> dict:
    """Both artifacts on the floor set, rendered into a temporary folder: OUT/NAME_floor.json's entries."""
    from flightpose.measure.evaluate import evaluate

    with tempfile.TemporaryDirectory() as tmp:
        floor_root = render_floor_set(tmp)
        floor = {"set": FLOOR_SET, "tolerance_points": FLOOR_TOLERANCE_POINTS}
        for key, path in (("fp32", fp32_path), ("int8", int8_path)):
            res = evaluate(path, floor_root, "testing", threads=threads)
            floor[key], floor["n_frames"] = res["add_0.1d"]["all"], res["n_frames"]
            floor[f"{key}_add_0.5d"] = res["add_0.5d"]["all"]
            floor[f"{key}_errors"] = floor_errors(res)
    return floor
