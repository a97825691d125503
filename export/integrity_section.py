"""The card's integrity table: what ``python scripts/integrity.py`` measured of ``flightpose serve`` (driven
in real time through bursts, a jump, a gap, the target leaving, corrupt JPEGs and cold starts), scenario by
scenario, against its four rules.

    python -m export.integrity_section --out models/cube_eval.json --report data/integrity.json

``--report`` is the script's ``--json`` report; its compact ``"integrity"`` section (counts per scenario, no
per-frame records, no machine paths) replaces the one in ``--out``; ``python -m export.ship --recard`` then
renders it in the card (``export.card_integrity``). Nothing here runs the service: the report is the measurement.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from export.validation import relative, report_main

#: the command, and what its ``--report`` is
PROG, REPORT_HELP = "export.integrity_section", "python scripts/integrity.py --json's report"
#: its section of NAME_eval.json (kept as stored by ``export.ship --reevaluate``)
SECTION = "integrity"

#: the report's per-scenario lists of frames, kept as counts
COUNTED = ("unsupported_ok", "ok_add_over_0.1d", "ok_add_over_0.5d", "ok_nees_over_bound")


def _count(v) -> int:
    return len(v) if isinstance(v, list) else int(v or 0)


def build_section(report_path: str) -> dict:
    """The ``"integrity"`` section of one integrity report: the run's setting and per scenario its answers
    by status, the counted failures, the NEES median, the frames to re-acquire and the rules' verdicts."""
    rep = json.loads(Path(report_path).read_text())
    if not rep.get("results"):
        raise ValueError(f"{report_path}: expected an integrity report with results, found none")
    scenarios = []
    for r in rep["results"]:
        reacquire = r.get("reacquire_frames")
        scenarios.append(
            {
                "scenario": r["scenario"],
                "frames": r["frames"],
                "statuses": dict(r.get("statuses") or {}),
                **{k: _count(r.get(k)) for k in COUNTED},
                "ok_with_truth": _count(r.get("ok_with_truth")),
                "nees_median": r.get("nees_median"),
                "reacquire_frames": reacquire if isinstance(reacquire, list) else None,
                "rules": dict(r["rules"]),
            }
        )
    cfg = rep.get("config") or {}
    return {
        "command": f"python scripts/integrity.py --json {relative(report_path)}",
        "model": relative(rep["model"]),
        "model_sha256": rep["model_sha256"],
        "rate_hz": rep["rate_hz"],
        "nees_bound": rep["nees_bound"],
        "frames_per_burst": cfg.get("frames_per_burst"),
        "seed": cfg.get("seed"),
        "cpu_count": rep.get("cpu_count"),
        "loadavg": rep.get("loadavg"),
        "scenarios": scenarios,
        "ok": bool(rep.get("ok")),
    }


def main(argv: list[str] | None = None) -> int:
    return report_main(PROG, __doc__, build_section, SECTION, argv, REPORT_HELP)


if __name__ == "__main__":
    sys.exit(main())
