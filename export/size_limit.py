"""The card's far limit of a smaller sensor: the served model on one held-out set rendered at another sensor
size (the same 100° optics), ADD-0.1d by range in 1-d steps, with where and why it stops — the range beyond
which the target is smaller on the image than the refinement's edge bias was measured for (``RefineConfig.
min_size_ratio`` of the artifact's smallest table size: not refined, the network's pose answers alone).

    python -m export.size_limit --out models/cube_eval.json --report data/size512_s8830.json

``--report`` is a ``flightpose eval --json`` report (served path) on such a set; the compact ``"size_limit"``
section replaces the one in ``--out``; ``python -m export.ship --recard`` renders it (``export.card_sizes``).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from export.validation import report_main, served_report, synth_command

#: the command, and what its ``--report`` is
PROG, REPORT_HELP = "export.size_limit", "flightpose eval --json report on the other sensor's set"
#: its section of NAME_eval.json (kept as stored by ``export.ship --reevaluate``)
SECTION = "size_limit"


def refine_limit_d(model_path: str, data: str, diameter_mm: float) -> tuple[float, float] | None:
    """(the smallest apparent size the artifact refines, px; the range in target diameters where a target
    seen by the camera of ``data``'s testing split shrinks to it) from the artifact's refinement; None
    without one."""
    from flightpose.bop.reader import BopDataset
    from flightpose.estimate.model import load_model
    from flightpose.estimate.pipeline import Estimator

    K = BopDataset(data).split("testing")[0].K

    refiner = Estimator(load_model(model_path, threads=1, warmup=0)).refiner
    if refiner is None or not len(refiner.features.edge_bias):
        return None
    px = refiner.config.min_size_ratio * float(refiner.features.edge_bias[0, 0])
    return px, float(K[0][0]) * refiner.diameter / px / diameter_mm


def _share(frames: list[dict], test) -> float:
    """The percentage of ``frames`` that pass ``test``."""
    return 100.0 * sum(1 for f in frames if test(f)) / len(frames)


def build_section(report_path: str) -> dict:
    """The ``"size_limit"`` section: per 1-d range step the frames, ADD-0.1d, detection and the shares the
    refinement answered and skipped as too small, and the refinement's limit on this sensor."""
    rep, data, cfg = served_report(report_path, "(the limit is the served path's)")
    D = float(rep["diameter_mm"])
    frames = rep.get("frames") or []
    if not frames:
        raise ValueError(f"{report_path}: expected per-frame results (flightpose eval --json), found none")
    steps = []
    for lo in range(
        math.floor(min(f["depth_mm"] for f in frames) / D), math.ceil(max(f["depth_mm"] for f in frames) / D)
    ):
        inside = [f for f in frames if lo <= f["depth_mm"] / D < lo + 1]
        if not inside:
            continue
        steps.append(
            {
                "d": [lo, lo + 1],
                "frames": len(inside),
                "add_0.1d": _share(inside, lambda f: f.get("add_mm") is not None and f["add_mm"] < 0.1 * D),
                "detected": _share(inside, lambda f: f["status"] == "ok"),
                "refined": _share(inside, lambda f: f.get("pose_from") == "refined"),
                "too_small": _share(inside, lambda f: f.get("refine_skipped") == "too_small"),
            }
        )
    limit = refine_limit_d(rep["model"], data, D)
    return {
        "data": data,
        "size": cfg["size"],
        "seed": cfg["seed"],
        "synth_command": synth_command(data, cfg),
        "eval_command": f"flightpose eval --model models/cube.onnx --data {data} --json {Path(report_path).as_posix()}",
        "model_sha256": rep["model_sha256"],
        "steps": steps,
        "refine_min_px": None if limit is None else limit[0],
        "refine_limit_d": None if limit is None else limit[1],
    }


def main(argv: list[str] | None = None) -> int:
    return report_main(PROG, __doc__, build_section, SECTION, argv, REPORT_HELP)


if __name__ == "__main__":
    sys.exit(main())
