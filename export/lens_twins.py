"""The card's camera-model table: the served model on twins of one held-out set — the same poses, the same
seed, rendered through each lens (``flightpose synth --distortion``) — so that the card says what a lens
with distortion costs against the pinhole camera, bin by bin.

    python -m export.lens_twins --out models/cube_eval.json --sets R_pinhole.json R_plumb_bob.json ...

Each ``--sets`` file is a ``flightpose eval --json`` report (served path) on one twin; the lens and the seed
come from the evaluated set's ``.synth/config.json``. The ``"camera_models"`` section replaces the one in
``--out``; ``python -m export.ship --recard`` then renders it in the card (``export.card``). Nothing here
evaluates: the reports are the measurements.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from export.validation import compact, relative, served_report, synth_command, write_section

#: its section of NAME_eval.json (kept as stored by ``export.ship --reevaluate``)
SECTION = "camera_models"


def _lens(cfg: dict) -> tuple[str, list[float]]:
    """(camera model, coefficients) of a set's synth config (no ``distortion``: pinhole)."""
    d = cfg.get("distortion") or {"model": "pinhole", "coefficients": []}
    return str(d["model"]), [float(c) for c in d.get("coefficients") or []]


def build_section(served_paths: list[str]) -> dict:
    """The ``"camera_models"`` section from one served-path report per twin: the twins share one seed,
    frame count and size, one of them is the pinhole camera, and one model evaluated them all."""
    sets, model_sha = [], set()
    for path in served_paths:
        rep, data, cfg = served_report(path, "(the table is the served path's)")
        camera, coefficients = _lens(cfg)
        flags = f" --distortion {camera} " + " ".join(f"{c:g}" for c in coefficients) if coefficients else ""
        sets.append(
            {
                "data": data,
                "data_sha256": rep["data_sha256"],
                "camera": camera,
                "coefficients": coefficients,
                "seed": cfg["seed"],
                "twin_of": (cfg["seed"], cfg["frames"], cfg["size"], cfg["test_scenes"]),
                "synth_command": synth_command(data, cfg) + flags,
                "eval_command": f"flightpose eval --model {rep['model']} --data {data} --json {relative(path)}",
                "served": compact(rep),
            }
        )
        model_sha.add(rep.get("model_sha256"))
    if len(model_sha) != 1:
        raise ValueError(f"the reports evaluate {len(model_sha)} different models: expected one")
    twins = {tuple(s.pop("twin_of")) for s in sets}
    if len(twins) != 1:
        raise ValueError(f"the sets are not twins: (seed, frames, size, sequences) {sorted(twins)}")
    pinhole = [s["data"] for s in sets if s["camera"] == "pinhole"]
    if len(pinhole) != 1:
        raise ValueError(f"expected exactly one pinhole twin among the sets, found {len(pinhole)}: {pinhole}")
    sets.sort(key=lambda s: (s["camera"] != "pinhole", s["camera"], s["coefficients"]))
    first = json.loads(Path(served_paths[0]).read_text())
    return {"model": relative(first["model"]), "model_sha256": model_sha.pop(), "sets": sets}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.lens_twins", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="the card's JSON to update, e.g. models/cube_eval.json")
    ap.add_argument("--sets", nargs="+", required=True, help="flightpose eval --json reports, one per twin")
    args = ap.parse_args(argv)
    return write_section("export.lens_twins", lambda: build_section(args.sets), args.out, SECTION)


if __name__ == "__main__":
    sys.exit(main())
