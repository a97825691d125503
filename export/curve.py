"""The learning curve of a training run, from its log(s): ``python -m export.curve LOG [LOG ...] --out PNG``

Reads the validation events that ``export.train`` writes to ``log.jsonl`` every ``eval_interval``
iterations (``{"iter": N, "eval": {obj: table}}``) and shows, per depth bin, the most confident cell's
corner error against the collapsed (all-corners-at-the-centroid) reference — the line a network must
get under before it estimates attitude at all — with ADD-0.1d / ADD-0.5d (all) and the learning rate.
Several logs (a run and its ``--resume`` continuations) are read in order; where two hold the same
iteration, the later log wins. ``--start N``: the log begins part way through a chain of runs, at the
chain's iteration N (its iteration 0 is N), and the curve counts the chain's iterations.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from flightpose.core.tables import markdown_table
from flightpose.measure.metrics import DEPTH_BIN_NAMES as BINS


def read_log(
    paths: list[str | Path], start: int = 0
) -> tuple[list[tuple[int, dict]], list[tuple[int, float]]]:
    """(validation points sorted by iteration: (iter, {obj: table})), (learning rate: (iter, lr))), the
    iterations counted from ``start`` (the chain's iteration at the log's iteration 0)."""
    evals: dict[int, dict] = {}
    lrs: dict[int, float] = {}
    for path in paths:
        path = Path(path)
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{n}: not a JSON line ({e.msg}); found {line[:60]!r}") from None
            if "eval" in rec:
                evals[start + int(rec["iter"])] = rec["eval"]
            elif "lr" in rec and "iter" in rec:
                lrs[start + int(rec["iter"])] = float(rec["lr"])
    return sorted(evals.items()), sorted(lrs.items())


def detected_percent(table: dict) -> float | None:
    """A validation table's detection rate over all frames: current tables carry it per depth bin
    (``{"near": …, "all": …}``, as `flightpose eval`), logs written before 2026-12-14 as one number."""
    detected = table.get("detected")
    return detected.get("all") if isinstance(detected, dict) else detected


def curve_rows(evals: list[tuple[int, dict]], obj: str | None = None) -> list[dict]:
    """One row per validation point of one object (the first in the log unless named)."""
    rows = []
    for it, result in evals:
        name = obj or next(iter(result))
        if name not in result:
            raise KeyError(f"iteration {it}: no validation table for {name!r}; found {sorted(result)}")
        table = result[name]
        row = {"iter": it, "object": name}
        for b in BINS + ("all",):
            row[f"corner_{b}"] = table.get("corner_error_px", {}).get(b)
            row[f"collapsed_{b}"] = table.get("collapsed_error_px", {}).get(b)
        row["add_0.1d"] = table.get("add_0.1d", {}).get("all")
        row["add_0.5d"] = table.get("add_0.5d", {}).get("all")
        row["detected"] = detected_percent(table)
        rows.append(row)
    return rows


def format_rows(rows: list[dict]) -> str:
    def cell(v):
        return "-" if v is None else f"{v:.1f}"

    header = ("iteration", *(f"{b} px (collapsed)" for b in BINS), "ADD-0.1d", "ADD-0.5d")
    table = [
        [r["iter"], *(f"{cell(r[f'corner_{b}'])} ({cell(r[f'collapsed_{b}'])})" for b in BINS)]
        + [cell(r["add_0.1d"]), cell(r["add_0.5d"])]
        for r in rows
    ]
    return markdown_table(header, table)


def plot_learning_curve(rows: list[dict], lrs: list[tuple[int, float]], path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("no validation points to plot: the log holds no 'eval' events (eval_interval?)")
    its = [r["iter"] for r in rows]
    fig, (ax, ax_add) = plt.subplots(1, 2, figsize=(11, 4.2), dpi=120)
    for b, colour in zip(BINS, ("tab:red", "tab:orange", "tab:blue"), strict=True):
        ax.plot(its, [r[f"corner_{b}"] for r in rows], "o-", color=colour, label=f"{b}: best cell")
        ax.plot(
            its, [r[f"collapsed_{b}"] for r in rows], "--", color=colour, alpha=0.6, label=f"{b}: collapsed"
        )
    ax.set_xlabel("iteration")
    ax.set_ylabel("mean corner error (px, network input)")
    ax.set_title("validation corner error vs the collapsed reference")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax_add.plot(its, [r["add_0.1d"] for r in rows], "o-", label="ADD-0.1d (all)")
    ax_add.plot(its, [r["add_0.5d"] for r in rows], "s-", label="ADD-0.5d (all)")
    ax_add.set_xlabel("iteration")
    ax_add.set_ylabel("% of validation frames")
    ax_add.grid(alpha=0.3)
    if lrs:
        ax_lr = ax_add.twinx()
        ax_lr.step([i for i, _ in lrs], [lr for _, lr in lrs], where="post", color="0.6", lw=0.8)
        ax_lr.set_yscale("log")
        ax_lr.set_ylabel("learning rate", color="0.5")
    ax_add.legend(fontsize=8, loc="upper left")
    ax_add.set_title("validation accuracy (fusion) and learning rate")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m export.curve", description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", help="log.jsonl files of one run, oldest first")
    ap.add_argument("--out", help="write the plot here (PNG)")
    ap.add_argument("--object", help="object table to read (default: the first one, e.g. obj_000001)")
    ap.add_argument(
        "--start",
        type=int,
        default=0,
        help="the chain's iteration at the log's iteration 0, for a log that begins part way through a "
        "chain of runs (default: %(default)s)",
    )
    args = ap.parse_args(argv)
    evals, lrs = read_log(args.logs, start=args.start)
    rows = curve_rows(evals, args.object)
    if not rows:
        print(f"{', '.join(args.logs)}: no validation events ('eval') in the log", file=sys.stderr)
        return 1
    print(format_rows(rows))
    if args.out:
        print(f"wrote {plot_learning_curve(rows, lrs, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
