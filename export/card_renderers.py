"""The model card's section on the renderers: the served model on the same held-out poses rendered by
both of the simulator's backends at several sensor-noise levels (``export.validation`` writes its data
into the card's JSON), with the far range bias against its goal. Kept apart from ``export.card`` so the
card's renderer stays one reading of one JSON per section.
"""

from __future__ import annotations

from flightpose.core.tables import markdown_table

BINS = ("near", "medium", "far", "all")

#: the far bin's range bias goal: |median signed range error| below this, in % of the range, at every
#: noise level and with either renderer (a range bias is what a docking approach integrates)
FAR_RANGE_BIAS_GOAL_PCT = 0.2


def _bins(d: dict) -> list[str]:
    """One cell per depth bin (BINS), "–" where the bin has no figure (as the card's own)."""
    return ["–" if d.get(b) is None else f"{d[b]:.1f}" for b in BINS]


def _num(d: dict, k: str, fmt: str) -> str:
    v = d.get(k)
    return "–" if v is None else format(v, fmt)


def _far_bias(res: dict) -> float | None:
    return (res.get("range_bias_pct") or {}).get("far")


def _far_bias_verdict(res: dict) -> str:
    """ "met" / "missed" against FAR_RANGE_BIAS_GOAL_PCT, "–" without a far bias."""
    bias = _far_bias(res)
    if bias is None:
        return "–"
    return "met" if abs(bias) < FAR_RANGE_BIAS_GOAL_PCT else "missed"


def _renderers_row(s: dict) -> list[str]:
    """One set's row of the table: renderer, noise scale, ADD-0.1d per bin, ADD-0.5d, detection, far
    range bias, median rotation error and the far bias verdict."""
    return [
        s["renderer"],
        f"{s['noise_scale']:g}",
        *_bins(s["served"]["add_0.1d"]),
        _num(s["served"].get("add_0.5d") or {}, "all", ".1f"),
        _num(s["served"].get("detected") or {}, "all", ".1f"),
        "–" if _far_bias(s["served"]) is None else f"{_far_bias(s['served']):+.3f}",
        _num(s["served"].get("rotation_error_deg_median") or {}, "all", ".2f"),
        _far_bias_verdict(s["served"]),
    ]


def _renderers_intro(sets: list[dict]) -> str:
    """The sentence above the table: the poses (frames, seeds, spp, frames per bin) and what it measures."""
    seeds = sorted({str(s["seed"]) for s in sets})
    n_frames = sorted({str(s["served"].get("n_frames")) for s in sets})
    spp = sorted({str(s["spp"]) for s in sets if s.get("spp")})
    counts = {
        " / ".join(str((s["served"].get("n_per_bin") or {}).get(b, "?")) for b in BINS[:3])
        for s in sets
        if s["served"].get("n_per_bin")
    }
    per_bin = ", ".join(sorted(counts))
    return (
        f"The same {' / '.join(n_frames)} held-out poses (seed {', '.join(seeds)}, depths 1–10 d, never trained "
        "on) rendered by the numpy rasterizer and by Mitsuba 3 path tracing"
        + (f" ({', '.join(spp)} spp)" if spp else "")
        + ", each through the same sensor model with its read and shot noise times the noise scale "
        "(`flightpose synth --renderer … --noise-scale …`); ADD in % of frames below k·d, range bias = "
        "median signed range error in % of the range"
        + (f"; frames near / medium / far: {per_bin}" if per_bin else "")
        + "."
    )


def _network_line(network: list[dict]) -> str:
    """The network alone (the sets measured with ``--refine off``) beside the served model."""
    return (
        "- The network alone (`--refine off`), ADD-0.1d near / medium / far / all: "
        + "; ".join(
            f"{s['renderer']} at noise {s['noise_scale']:g}: {' / '.join(_bins(s['network']['add_0.1d']))}"
            f" (served: {' / '.join(_bins(s['served']['add_0.1d']))})"
            for s in network
        )
        + "."
    )


def _renderers_section(renderers: dict | None) -> list[str]:
    """The served model on the same held-out poses rendered by both backends at several sensor noise
    scales (``python -m export.validation``): whether the card's accuracy survives a change of renderer
    and of noise, and the far range bias against its goal on each."""
    if not renderers or not renderers.get("sets"):
        return []
    sets = renderers["sets"]
    rows = [_renderers_row(s) for s in sets]
    header = (
        "renderer", "noise scale", "ADD-0.1d near", "medium", "far", "all", "ADD-0.5d all", "detected (%)",
        "far range bias (%)", "rotation error (median, °)", f"far bias < {FAR_RANGE_BIAS_GOAL_PCT:g} %",
    )  # fmt: skip
    network = [s for s in sets if s.get("network")]
    lines = [
        "## Two renderers, three noise levels (served FP32)",
        _renderers_intro(sets),
        "",
        markdown_table(header, rows),
        "",
    ]
    if network:
        lines += [_network_line(network)]
    missed = [
        f"{s['renderer']} at noise {s['noise_scale']:g}"
        for s in sets
        if _far_bias_verdict(s["served"]) != "met"
    ]
    lines += [
        f"- Far range bias goal (|median| < {FAR_RANGE_BIAS_GOAL_PCT:g} % at every noise level, either renderer): "
        + ("met on every set." if not missed else "not met for " + ", ".join(missed) + "."),
        *[f"- `{s['data']}`: `{s['synth_command']}`; sha256 `{s['data_sha256']}`." for s in sets],
        "",
    ]
    return lines
