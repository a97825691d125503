"""The README's measured tables, generated from the model card's numbers (``models/cube_eval.json``), so
the README and the card cannot disagree.

    python -m export.readme            # rewrite the generated blocks of README.md
    python -m export.readme --check    # exit 1 when README.md is not what the JSON gives

A block sits between ``<!-- generated: NAME -->`` and ``<!-- end: NAME -->``; everything else in the
README is prose. Blocks: ``accuracy`` (the served path vs the network alone on the card's test sets)
and ``latency`` (the card's benches, with the flight budget's ratio).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from export.card import BENCH_KEYS
from flightpose.core.tables import markdown_table

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
EVAL_JSON = ROOT / "models" / "cube_eval.json"
BINS = ("near", "medium", "far", "all")


def _bins(table: dict) -> str:
    return " / ".join("–" if table.get(b) is None else f"{table[b]:.1f}" for b in BINS)


def _worse(res: dict) -> str:
    pct = ((res.get("paths") or {}).get("made_worse") or {}).get("pct")
    return "–" if pct is None else f"{pct:.1f} %"


def accuracy_block(doc: dict, name: str = "cube") -> str:
    """ADD-0.1d per bin, network alone vs served, on the test split and the held-out set."""
    ev = doc["eval"]
    served, network = ev[f"{name}.onnx"], ev.get("network")
    rows = [(f"`{served.get('dataset', '?')}`", served, network, ev[f"{name}_int8.onnx"])]  # the test split's
    held = doc.get("heldout")
    if held:
        rows.append(
            (
                f"`data/{held['name']}`",  # rows of at most 120 characters: the prose says what each set is
                held["fp32"],
                held.get("fp32_network"),
                held["int8"],
            )
        )
    header = ("set", "network alone", "served: refined (FP32)", "INT8", "made worse")
    table = [
        [
            label,
            _bins(net["add_0.1d"]) if net else "–",
            f"**{_bins(res['add_0.1d'])}**",
            _bins(int8["add_0.1d"]),
            _worse(res),
        ]
        for label, res, net, int8 in rows
    ]
    return markdown_table(header, table)


def _p(stage: dict | None) -> str:
    if not stage or stage.get("p50") is None:
        return "–"
    return f"{stage['p50']:.1f} / {stage['p99']:.1f}"


def latency_block(doc: dict) -> str:
    """The card's benches: per path the decode, the refinement and the total (p50 / p99 ms), FPS, p99 in
    the network session's p50 (the session alone between the loop's frames where the bench timed it:
    ``flightpose.measure.bench_report.budget_verdict``) and the flight budget's verdict."""
    from flightpose.measure.bench_report import budget_verdict

    labels = {
        "bench": "serve --no-track (JPEG): single frames",
        "bench_track": "serve (JPEG): the loop",
        "bench_track_raw": "serve (raw bgr8): the loop",
        "bench_track_raw_int8": "serve (raw bgr8), INT8: the loop",
        "bench_int8": "serve --no-track (JPEG), INT8: single frames",
        "bench_flight": "serve (JPEG), flight scene, 10 Hz: the loop",
        "bench_flight_int8": "serve (JPEG), INT8, flight scene, 10 Hz: the loop",
        "bench_one_core": "serve (JPEG), one core, 10 Hz: the loop",
    }
    rows = []
    for key in BENCH_KEYS:
        bench = doc.get(key)
        if not bench:
            continue
        r = bench["results"][0]
        lat = r["latency_ms"]
        v = budget_verdict(r)
        rows.append(
            [
                labels[key],
                _p(lat.get("decode")),
                _p(lat.get("refine")),
                _p(lat.get("total")),
                f"{r['fps']:.1f}",
            ]
            + (["–", "–"] if v is None else [f"{v['ratio']:.1f}", _verdict(v)])
        )
    header = ("path", "decode", "refine", "total", "FPS", "p99 / session p50", "budget")
    return markdown_table(header, rows)


def _verdict(v: dict) -> str:
    """The budget column: met / not met, with the frames that got no answer where there were any."""
    if v["met"]:
        return "met"
    n = v.get("superseded_frames") or 0
    return f"not met ({n} unanswered)" if n else "not met"


def loop_block(doc: dict, name: str = "cube") -> str:
    """``serve``'s stream loop (``eval --track``) on the test split and the held-out set, ADD-0.1d per bin,
    beside the single-frame path's."""
    ev, held = doc["eval"], doc.get("heldout") or {}
    served = ev[f"{name}.onnx"]
    rows = [(f"`{served.get('dataset', '?')}`", served.get("closed_loop"), served)]
    if held:
        rows.append((f"`data/{held['name']}`", held.get("fp32_loop"), held.get("fp32")))
    table = [
        [label, f"**{_bins(loop['add_0.1d'])}**", _bins(single["add_0.1d"]), _worse(loop)]
        for label, loop, single in rows
        if loop and single
    ]
    return markdown_table(("set", "the stream loop (eval --track)", "single frames", "made worse"), table)


BLOCKS = {"accuracy": accuracy_block, "loop": loop_block, "latency": latency_block}


def render(text: str, doc: dict) -> str:
    """``text`` with every generated block rewritten from ``doc``; a block name it does not know, or a
    block not closed, is an error naming it."""

    def one(m: re.Match) -> str:
        name = m.group(1)
        if name not in BLOCKS:
            raise ValueError(f"README block {name!r}: expected one of {sorted(BLOCKS)}")
        return f"<!-- generated: {name} -->\n{BLOCKS[name](doc)}\n<!-- end: {name} -->"

    out, n = re.subn(r"<!-- generated: (\w+) -->\n.*?<!-- end: \1 -->", one, text, flags=re.S)
    opened = len(re.findall(r"<!-- generated: \w+ -->", text))
    if opened != n:
        raise ValueError(
            f"README: {opened} generated blocks opened, {n} closed with their '<!-- end: NAME -->'"
        )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.readme", description=__doc__.splitlines()[0])
    p.add_argument("--readme", type=Path, default=README, help="the README (default: %(default)s)")
    p.add_argument("--json", type=Path, default=EVAL_JSON, help="the card's numbers (default: %(default)s)")
    p.add_argument("--check", action="store_true", help="only check: exit 1 when the README is stale")
    args = p.parse_args(argv)
    text = args.readme.read_text()
    new = render(text, json.loads(args.json.read_text()))
    if args.check:
        if new != text:
            print(
                f"{args.readme}: generated blocks differ from {args.json}: run python -m export.readme",
                file=sys.stderr,
            )
            return 1
        return 0
    args.readme.write_text(new)
    print(f"wrote the generated blocks of {args.readme} from {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
