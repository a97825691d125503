"""The model card's accuracy by the sky behind the target: black space, the Earth's limb, the Earth behind
(``flightpose.measure.background``), for the test set and the held-out set, single frames and the stream
loop. Kept apart from ``export.card`` so each section stays one reading of one JSON.
"""

from __future__ import annotations

from export.card_renderers import _bins
from flightpose.core.tables import markdown_table

SKIES = ("black", "limb", "earth")


def _rows(label: str, path: str, res: dict | None) -> list[list[str]]:
    """One row a sky of ``res``'s ``background`` (eval's JSON), ADD-0.1d per bin and the frames."""
    bg = (res or {}).get("background") or {}
    return [
        [label, path, sky, *_bins(bg[sky].get("add_0.1d") or {}), str(bg[sky].get("n", "–"))]
        for sky in SKIES
        if bg.get(sky)
    ]


def background_section(fp32: dict, heldout: dict | None, test_name: str) -> list[str]:
    """ADD-0.1d by sky: the test set and the held-out set, single frames (serve) and the stream loop
    (serve's default: the loop's answers); [] where no result carries the split."""
    held = heldout or {}
    held_name = held.get("name", "held out")
    rows = [
        *_rows(test_name, "single frames", fp32),
        *_rows(test_name, "the loop", fp32.get("closed_loop")),
        *_rows(held_name, "single frames", held.get("fp32")),
        *_rows(held_name, "the loop", held.get("fp32_loop")),
    ]
    if not rows:
        return []
    header = ("set", "path", "behind the target", "ADD-0.1d near", "medium", "far", "all", "frames")
    return [
        "## Accuracy by background (the sky behind the target)",
        'The frames classed by a ring around the true mask (`docs/method.md`, "Evaluation"): black space, the '
        "Earth's limb crossing the ring, the Earth filling it.",
        "",
        markdown_table(header, rows),
        "",
    ]
