"""The model card's integrity table: ``flightpose serve`` in real time through the disturbances an ``ok``
must not survive (``export.integrity_section`` writes its data into the card's JSON from
``scripts/integrity.py``'s report), scenario by scenario against the four rules. Kept apart from
``export.card`` so the card's renderer stays one reading of one JSON per section.
"""

from __future__ import annotations

from flightpose.core.tables import markdown_table


def _of(n: int, total: int) -> str:
    return f"{n} / {total}"


def integrity_section(section: dict | None) -> list[str]:
    """The card's lines for the ``"integrity"`` section (none without it)."""
    if not section or not section.get("scenarios"):
        return []
    bound = section["nees_bound"]
    rows = []
    for s in section["scenarios"]:
        st = s["statuses"]
        ok, truth = st.get("ok", 0), s["ok_with_truth"]
        frames = s["reacquire_frames"]  # per disturbance; None where it was never re-acquired
        reacquire = (
            "n/a" if frames is None else ", ".join("never" if f is None else str(f) for f in frames) or "–"
        )
        rows.append(
            [
                s["scenario"],
                s["frames"],
                ok,
                st.get("predicted", 0),
                st.get("lost", 0),
                s["unsupported_ok"],
                _of(s["ok_add_over_0.1d"], truth),
                _of(s["ok_add_over_0.5d"], truth),
                _of(s["ok_nees_over_bound"], truth),
                "–" if s["nees_median"] is None else f"{s['nees_median']:.1f}",
                reacquire,
                "pass" if all(s["rules"].values()) else "FAIL",
            ]
        )
    header = (
        "scenario",
        "frames",
        "ok",
        "predicted",
        "lost",
        "ok unsupported",
        "ok ADD > 0.1 d",
        "ok ADD > 0.5 d",
        f"ok NEES > {bound:.2f}",
        "NEES p50",
        "frames to re-acquire",
        "verdict",
    )
    load = section.get("loadavg")
    load_text = f", load average {load[0]:.2f} on {section.get('cpu_count')} cores" if load else ""
    passed = sum(all(s["rules"].values()) for s in section["scenarios"])
    return [
        f"## Integrity (`{section['command']}`: `flightpose serve` in real time at {section['rate_hz']:g} Hz)",
        f"Bursts of {section['frames_per_burst']} frames, seed {section['seed']}, model sha256 "
        f"{section['model_sha256'][:12]}{load_text}. Rules: no `ok` without support, none with ADD > 0.5 d, none "
        f"with NEES > {bound:.2f} (χ²(6) 99.99 %), the target re-acquired after every disturbance: {passed} of "
        f"{len(section['scenarios'])} scenarios pass.",
        markdown_table(header, rows),
        "",
    ]
