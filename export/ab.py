"""The A/B protocol: candidates trained on a fixed budget, compared on validation.

``python -m export.ab --config configs/fovea.toml --iters 2000 --out runs/ab \\
    --candidate lite0_pretrained pretrained=true \\
    --candidate lite0_scratch pretrained=false \\
    --candidate darknet_lite backbone='"darknet_lite"' pretrained=false [--set data='"DIR"']``

Every candidate is one ``export.train`` run of the same config, data, seed and iteration budget,
differing only by its ``KEY=VALUE`` overrides (TOML values, as ``flightpose train --set``); the one
validation event at the end of the budget scores it: the most confident cell's corner error per depth
bin against the collapsed reference (all corners at the centroid: the line a network must get under
before it knows attitude), and validation ADD, for the wide pass and, where the config trains it, the
fovea pass. A candidate whose run already holds that final event is not trained again, so an
interrupted A/B resumes where it stopped. Writes ``OUT/ab.json`` and ``OUT/ab.md`` (the model card's
table: ``python -m export.ship --ab OUT/ab.json``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from export.curve import detected_percent, read_log
from flightpose.core.tables import markdown_table
from flightpose.measure.metrics import DEPTH_BIN_NAMES as BINS


def final_eval(log: Path, iters: int) -> dict | None:
    """The validation tables logged at iteration ``iters`` ({obj: table}), or None if not there yet."""
    if not log.is_file():
        return None
    evals, _ = read_log([log])
    return next((tables for it, tables in evals if it == iters), None)


def step_ms(log: Path) -> float | None:
    """Median training step time of the run (its logged ``step_ms``)."""
    steps = []
    for line in log.read_text().splitlines():
        rec = json.loads(line) if line.strip() else {}
        if "step_ms" in rec:
            steps.append(float(rec["step_ms"]))
    return sorted(steps)[len(steps) // 2] if steps else None


def train_command(config: str, iters: int, out: Path, overrides: list[str], seed: int) -> list[str]:
    sets = [
        f"max_iters={iters}",
        f"eval_interval={iters}",
        f"checkpoint_interval={iters}",
        f"seed={seed}",
        *overrides,
    ]
    cmd = [sys.executable, "-m", "export.train", "--config", config, "--out", str(out)]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def score(tables: dict) -> dict:
    """One candidate's row: per object table (wide, and ``…/fovea`` when trained) corner errors and ADD."""
    row = {}
    for name, table in tables.items():
        kind = "fovea" if name.endswith("/fovea") else "wide"
        row[kind] = {
            "corner_px": {b: table.get("corner_error_px", {}).get(b) for b in (*BINS, "all")},
            "collapsed_px": {b: table.get("collapsed_error_px", {}).get(b) for b in (*BINS, "all")},
            "add_0.1d": table.get("add_0.1d", {}).get("all"),
            "add_0.5d": table.get("add_0.5d", {}).get("all"),
            "detected": detected_percent(table),
        }
    return row


def run_ab(
    config: str, iters: int, out: Path, candidates: list[tuple[str, list[str]]], seed: int, shared=()
) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name, overrides in candidates:
        run_dir = out / name
        log = run_dir / "log.jsonl"
        tables = final_eval(log, iters)
        if tables is None:
            cmd = train_command(config, iters, run_dir, [*shared, *overrides], seed)
            print(f"[ab] {name}: {' '.join(cmd)}", flush=True)
            started = time.perf_counter()
            subprocess.run(cmd, check=True)
            print(f"[ab] {name}: {time.perf_counter() - started:.0f} s", flush=True)
            tables = final_eval(log, iters)
            if tables is None:
                raise RuntimeError(f"{log}: no validation event at iteration {iters} after the run")
        results[name] = {"overrides": overrides, "step_ms": step_ms(log), **score(tables)}
    doc = {"config": config, "iterations": iters, "seed": seed, "shared": list(shared), "candidates": results}
    (out / "ab.json").write_text(json.dumps(doc, indent=1))
    (out / "ab.md").write_text(format_ab(doc) + "\n")
    return doc


def format_ab(doc: dict) -> str:
    def num(v, fmt=".1f"):
        return "–" if v is None else format(v, fmt)

    def corners(p):
        return [f"{num(p['corner_px'][b])} ({num(p['collapsed_px'][b])})" for b in BINS]

    header = ("candidate", "overrides", "pass", *(f"{b} px" for b in BINS), "ADD-0.1d", "ADD-0.5d", "ms/step")
    rows = [
        [name, f"`{' '.join(c['overrides']) or '(config)'}`", kind, *corners(c[kind])]
        + [num(c[kind]["add_0.1d"]), num(c[kind]["add_0.5d"]), num(c["step_ms"], ".0f")]
        for name, c in doc["candidates"].items()
        for kind in ("wide", "fovea")
        if kind in c
    ]
    return "\n".join(
        [
            f"A/B on `{doc['config']}`, {doc['iterations']:,} iterations each, seed {doc['seed']}, same data; "
            "validation corner error in network-input px (collapsed reference in brackets) and ADD in %.",
            "",
            markdown_table(header, rows),
        ]
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.ab", description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True, help="the TOML recipe every candidate shares (required)")
    ap.add_argument(
        "--iters", type=int, default=3000, help="the budget of every candidate (default: %(default)s)"
    )
    ap.add_argument(
        "--out", default="runs/ab", help="one run folder per candidate, ab.json, ab.md (default: %(default)s)"
    )
    ap.add_argument(
        "--seed", type=int, default=0, help="training seed of every candidate (default: %(default)s)"
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an override every candidate shares (e.g. data, cache_dir), before its own",
    )
    ap.add_argument(
        "--candidate",
        nargs="+",
        action="append",
        required=True,
        metavar=("NAME", "KEY=VALUE"),
        help="a candidate's name and its config overrides (TOML values); repeat per candidate (required)",
    )
    args = ap.parse_args(argv)
    names = [c[0] for c in args.candidate]
    if len(set(names)) != len(names):
        ap.error(f"--candidate: names must be distinct, found {names}")
    for c in [["--set", *args.set], *args.candidate]:
        bad = [kv for kv in c[1:] if "=" not in kv]
        if bad:
            ap.error(f"--candidate {c[0]}: expected KEY=VALUE overrides, found {bad}")
    if args.iters < 1:
        ap.error(f"--iters: expected at least 1, found {args.iters}")
    candidates = [(c[0], c[1:]) for c in args.candidate]
    doc = run_ab(args.config, args.iters, Path(args.out), candidates, args.seed, args.set)
    print(format_ab(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
