"""The card's renderer validation: the served model on held-out sets of the same poses rendered by both
backends (numpy rasterizer, Mitsuba path tracing) at several sensor noise scales, so that the card says
whether its accuracy is a property of the model or of the renderer it was trained on.

    python -m export.validation --out models/cube_eval.json \\
        --sets data/eval123/mitsuba123_n0.json ... --network data/eval123/mitsuba123_n1_network.json ...

Each ``--sets`` / ``--network`` file is a ``flightpose eval --json`` report (served path / ``--refine
off``); the renderer, noise scale and synth flags come from the evaluated set's ``.synth/config.json``.
The compact ``"renderers"`` section replaces the one in ``--out``; ``python -m export.ship --recard``
then renders it in the card (``export.card``). Nothing here evaluates: the reports are the measurements.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

#: what a set's config.json leaves out when the flag was at its default (flightpose synth writes only
#: the entries that differ, so that the sets made before an entry existed keep their config)
CONFIG_DEFAULTS = {"renderer": "numpy", "noise_scale": 1.0}

#: the per-bin figures kept of each eval report (the card's table and its network-alone line)
BIN_KEYS = ("add_0.1d", "add_0.5d", "detected", "rotation_error_deg_median")


#: its section of NAME_eval.json (kept as stored by ``export.ship --reevaluate``)
SECTION = "renderers"


def relative(path: str | Path) -> str:
    """``path`` relative to the working directory: the JSON names no machine's absolute paths."""
    p = Path(path)
    return os.path.relpath(p) if p.is_absolute() else p.as_posix()


def compact(report: dict) -> dict:
    """The figures of one eval report that the card shows: per-bin ADD, detection, rotation error,
    and the signed median range error (the range bias) per bin."""
    out = {k: report[k] for k in BIN_KEYS if report.get(k) is not None}
    out["range_bias_pct"] = (report.get("range_error_pct") or {}).get("median")
    out["n_frames"] = report.get("n_frames")
    out["n_per_bin"] = report.get("n_per_bin")
    out["refined"] = bool(report.get("refined"))
    return out


def synth_config(data: Path) -> dict:
    """The synth flags that made ``data`` (its ``.synth/config.json``) and its number of test sequences."""
    cfg_path = data / ".synth" / "config.json"
    if not cfg_path.is_file():
        raise ValueError(f"{data}: no .synth/config.json: not a set written by flightpose synth")
    cfg = CONFIG_DEFAULTS | json.loads(cfg_path.read_text())
    cfg["test_scenes"] = len([p for p in (data / "testing").glob("seq_*") if p.is_dir()])
    return cfg


def synth_command(data: str, cfg: dict) -> str:
    """The command that renders ``data`` again (the same poses for the same seed at any noise scale)."""
    cmd = (
        f"flightpose synth --out {data} --train-scenes 0 --val-scenes 0 --test-scenes {cfg['test_scenes']} "
        f"--frames {cfg['frames']} --size {cfg['size']} --seed {cfg['seed']} --renderer {cfg['renderer']} "
        f"--noise-scale {cfg['noise_scale']:g}"
    )
    if cfg.get("depth_range_d"):
        cmd += " --depth-range {:g} {:g}".format(*cfg["depth_range_d"])
    return cmd + (f" --spp {cfg['spp']}" if cfg["renderer"] == "mitsuba" else "")


def eval_command(report: dict, json_path: str) -> str:
    refine = "" if report.get("refined") else " --refine off"
    return f"flightpose eval --model {report['model']} --data {report['dataset']}{refine} --json {json_path}"


def served_report(path: str | Path, hint: str) -> tuple[dict, str, dict]:
    """A served-path eval report: (the report, its data's path relative to here, the data's synth config);
    a ``--refine off`` report is refused with ``hint``."""
    rep = json.loads(Path(path).read_text())
    if not rep.get("refined"):
        raise ValueError(f"{path}: a --refine off report {hint}")
    data = relative(rep["dataset"])
    return rep, data, synth_config(Path(data))


def build_section(served_paths: list[str], network_paths: list[str]) -> dict:
    """The ``"renderers"`` section from the served-path reports (one per set) and the network-alone
    reports (each on one of those sets, matched by the data's sha256)."""
    sets, by_sha, model_sha = [], {}, set()
    for path in served_paths:
        rep, data, cfg = served_report(path, "among --sets (pass it with --network)")
        entry = {
            "data": data,
            "data_sha256": rep["data_sha256"],
            "renderer": cfg["renderer"],
            "noise_scale": float(cfg["noise_scale"]),
            "seed": cfg["seed"],
            "spp": cfg.get("spp") if cfg["renderer"] == "mitsuba" else None,
            "synth_command": synth_command(data, cfg),
            "eval_command": eval_command({**rep, "dataset": data}, relative(path)),
            "seconds_per_frame": rep.get("seconds_per_frame"),
            "served": compact(rep),
            "network": None,
        }
        if rep["data_sha256"] in by_sha:
            raise ValueError(f"{path}: the same data as {by_sha[rep['data_sha256']]['data']}")
        by_sha[rep["data_sha256"]] = entry
        model_sha.add(rep.get("model_sha256"))
        sets.append(entry)
    for path in network_paths:
        rep = json.loads(Path(path).read_text())
        if rep.get("refined"):
            raise ValueError(f"{path}: a served (refined) report among --network (pass it with --sets)")
        entry = by_sha.get(rep["data_sha256"])
        if entry is None:
            raise ValueError(f"{path}: its data ({rep['dataset']}) is none of the --sets")
        entry["network"] = compact(rep)
        entry["network_eval_command"] = eval_command({**rep, "dataset": entry["data"]}, relative(path))
        model_sha.add(rep.get("model_sha256"))
    if len(model_sha) != 1:
        raise ValueError(f"the reports evaluate {len(model_sha)} different models: expected one")
    sets.sort(key=lambda e: (e["renderer"], e["noise_scale"]))
    first = json.loads(Path(served_paths[0]).read_text())
    return {"model": relative(first["model"]), "model_sha256": model_sha.pop(), "sets": sets}


def write_section(prog: str, build, out: str | Path, name: str) -> int:
    """Build a card section (``build()``: a dict whose rows are its ``"sets"``, ``"scenarios"`` or
    ``"steps"``) and put it into the card's JSON ``out`` under ``name``, the rest kept: 0, or 2 with
    ``prog``'s message where a report does not fit."""
    try:
        section = build()
    except (ValueError, KeyError, OSError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    out = Path(out)
    doc = json.loads(out.read_text())
    doc[name] = section
    out.write_text(json.dumps(doc, indent=1, sort_keys=True, default=str))
    rows = next((len(section[k]) for k in ("sets", "scenarios", "steps") if k in section), 0)
    print(f"wrote {rows} rows into {out}['{name}']; python -m export.ship --recard renders them")
    return 0


def report_main(prog: str, doc: str, build, name: str, argv, report_help: str) -> int:
    """The CLI of a card section built from one report (``--report``) into the card's JSON (``--out``):
    ``build(report_path)`` gives the section, ``write_section`` puts it under ``name``; ``doc`` the
    module's docstring (its first paragraph: the help's description)."""
    ap = argparse.ArgumentParser(prog=f"python -m {prog}", description=doc.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="the card's JSON to update, e.g. models/cube_eval.json")
    ap.add_argument("--report", required=True, help=report_help)
    args = ap.parse_args(argv)
    return write_section(prog, lambda: build(args.report), args.out, name)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.validation", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="the card's JSON to update, e.g. models/cube_eval.json")
    ap.add_argument("--sets", nargs="+", required=True, help="flightpose eval --json reports, served path")
    ap.add_argument(
        "--network", nargs="*", default=[], help="the same with --refine off, on some of the sets"
    )
    args = ap.parse_args(argv)
    return write_section(
        "export.validation", lambda: build_section(args.sets, args.network), args.out, SECTION
    )


if __name__ == "__main__":
    sys.exit(main())
