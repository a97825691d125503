"""The model card's far limit of a smaller sensor (``export.size_limit`` writes its data into the card's
JSON): ADD-0.1d by range in 1-d steps on a held-out set at that size, and the range beyond which the
refinement does not run there. Kept apart from ``export.card`` so the card's renderer stays one reading of
one JSON per section.
"""

from __future__ import annotations

from flightpose.core.tables import markdown_table


def size_limit_section(section: dict | None) -> list[str]:
    """The card's lines for the ``"size_limit"`` section (none without it)."""
    if not section or not section.get("steps"):
        return []
    rows = [
        [
            f"{s['d'][0]}–{s['d'][1]}",
            s["frames"],
            *(f"{s[k]:.1f}" for k in ("add_0.1d", "detected", "refined", "too_small")),
        ]
        for s in section["steps"]
    ]
    header = ("range, d", "frames", "ADD-0.1d %", "detected %", "refined %", "too small to refine %")
    size = section["size"]
    why = ""
    if section.get("refine_limit_d") is not None:
        why = (
            f" The refinement runs on targets at least {section['refine_min_px']:.0f} px across (the smallest "
            f"size its edge bias was measured for, less a step): at {size}² beyond {section['refine_limit_d']:.1f} d "
            "the network's pose answers alone, and a far target there spans half the pixels it does at 1024²."
        )
    return [
        f"## The far limit at {size}² (served single frames by range; the same 100° optics)",
        f"A held-out set of seed {section['seed']}: `{section['synth_command']}`; `{section['eval_command']}`.{why}",
        markdown_table(header, rows),
        "",
    ]
