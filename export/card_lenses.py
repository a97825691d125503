"""The model card's camera-model table: the served model on twins of one held-out set — the same poses
through the pinhole camera and through each lens (``export.lens_twins`` writes its data into the card's
JSON) — bin by bin, with each lens's gap to its pinhole twin. Kept apart from ``export.card`` so the card's
renderer stays one reading of one JSON per section.
"""

from __future__ import annotations

from export.card_renderers import BINS, _bins
from flightpose.core.tables import markdown_table

#: the issue's goal for a lens with distortion: within this many points of the pinhole twin in every bin
LENS_GAP_GOAL_POINTS = 1.0


def _gap(add: dict, pinhole: dict) -> str:
    """The worst bin's gap to the pinhole twin (points; "–" for the twin itself or a bin missing)."""
    gaps = [add[b] - pinhole[b] for b in BINS[:3] if add.get(b) is not None and pinhole.get(b) is not None]
    return "–" if not gaps else f"{min(gaps):+.1f}"


def camera_models_section(section: dict | None) -> list[str]:
    """The card's lines for the ``"camera_models"`` section (none without it)."""
    if not section or not section.get("sets"):
        return []
    sets = section["sets"]
    pinhole = next(s for s in sets if s["camera"] == "pinhole")["served"]["add_0.1d"]
    rows = []
    for s in sets:
        add = s["served"]["add_0.1d"]
        coefficients = " ".join(f"{c:g}" for c in s["coefficients"]) or "–"
        worst = "–" if s["camera"] == "pinhole" else _gap(add, pinhole)
        verdict = "–" if worst == "–" else ("met" if float(worst) >= -LENS_GAP_GOAL_POINTS else "missed")
        rows.append(
            [s["camera"], coefficients, *_bins(add), worst, verdict, s["served"].get("n_frames", "–")]
        )
    header = (
        "camera",
        "coefficients",
        *BINS,
        "worst bin vs pinhole",
        f"within {LENS_GAP_GOAL_POINTS:g} point",
        "frames",
    )
    seeds = ", ".join(sorted({str(s["seed"]) for s in sets}))
    return [
        "## Camera models (served single frames, ADD-0.1d %: the same poses through each lens)",
        f"Twins of one held-out set (seed {seeds}); the frames are remapped to the pinhole camera after decode. "
        "Commands, each twin: " + "; ".join(f"`{s['synth_command']}`" for s in sets) + ".",
        markdown_table(header, rows),
        "",
    ]
