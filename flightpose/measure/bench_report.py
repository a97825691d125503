"""The ``flightpose bench`` document as a person reads it: its columns (the stages a frame from memory goes
through), each column's latency statistics, the flight budget and the verdict against it, and the text report
``flightpose bench`` prints. Read by the bench (``flightpose.measure.bench``), the model card and the README
tables (``export.card``, ``export.readme``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flightpose.measure.eval_report import format_starts
from flightpose.wire import telemetry as T

#: The end-to-end stage, by its wire name (``timings_ms.total``, the last of ``telemetry.STAGES``).
TOTAL = T.STAGES[-1].name
#: The bench's columns: the service's stages (``telemetry.STAGES``) less the two a frame from memory
#: skips (queue: no socket buffer; parse: no header), plus ``track``, the pose filter's update on the
#: frame's pose (flightpose.track.filter), which the service runs after it stamps ``total``. Here
#: ``total`` covers decode → track, and in a paced run the frame's wait from its scheduled capture as
#: well. Through the stream loop the loop's own update is inside its step, so ``track`` is 0 and
#: ``total`` covers it.
STAGES = (*(s.name for s in T.STAGES if s.name not in ("queue", "parse", TOTAL)), "track", TOTAL)
#: The fovea pass (two-pass artifacts): statistics over the frames it ran on.
FOVEA_STAGES = tuple(s for s in STAGES if s.startswith("fovea_"))
#: The flight budget of the default path: frames per second and p99 end to end (ms), or p99 as a
#: multiple of the network session's own p50 (machines differ ~3× in network speed; the ratio does not).
BUDGET_FPS, BUDGET_P99_MS, BUDGET_P99_SESSIONS = 60.0, 30.0, 5.0


def stats(values: list[float]) -> dict[str, float | None]:
    """One column's latency statistics (ms): the frames that ran it, p50 / p90 / p95 / p99, max, mean and std
    (each None where none ran it)."""
    a = np.asarray(values, np.float64)
    if a.size == 0:
        return dict.fromkeys(("p50", "p90", "p95", "p99", "max", "mean", "std")) | {"n": 0}
    p50, p90, p95, p99 = np.percentile(a, [50, 90, 95, 99])
    return {
        "n": int(a.size),  # frames that ran the stage
        "p50": float(p50),
        "p90": float(p90),
        "p95": float(p95),
        "p99": float(p99),
        "max": float(a.max()),
        "mean": float(a.mean()),
        "std": float(a.std()),
    }


def budget_verdict(result: dict[str, Any]) -> dict[str, Any] | None:
    """One bench result against the flight budget: FPS, p99 (ms), the reference session p50 (the
    session alone timed between frames, ``session_reference_ms``; a document from before it: the
    frames' own session stage), their ratio and whether the budget is met (None: nothing to judge).
    A paced run's FPS is the rate it answered the camera at (at most the camera's, ``paced_hz``) and
    its p99 counts from the scheduled capture; a closed stream run's is ``time_compression`` × the
    camera's rate, which no camera sent. A paced run that left frames unanswered (superseded by a newer
    one while the loop was busy) does not meet it, whatever its p99: those frames have no pose."""
    total = result["latency_ms"].get("total") or {}
    ref = result.get("session_reference_ms") or {}
    source = "the session alone, between frames"
    if not ref.get("p50"):
        ref, source = result["latency_ms"].get("session") or {}, "the frames' session stage"
    if total.get("p99") is None or not ref.get("p50") or result.get("fps") is None:
        return None
    ratio = total["p99"] / ref["p50"]
    # a paced run that keeps up with a 60 Hz camera answers at 60 FPS, up to the clock's rounding
    absolute = result["fps"] >= BUDGET_FPS * (1.0 - 1e-9) and total["p99"] <= BUDGET_P99_MS
    pacing = result.get("pacing") or {}
    superseded = int(pacing.get("superseded_frames") or 0)  # frames the camera sent that got no answer
    return {
        "fps": result["fps"],
        "p99_ms": total["p99"],
        "session_p50_ms": ref["p50"],
        "session_source": source,
        "ratio": ratio,
        "met": bool((absolute or ratio <= BUDGET_P99_SESSIONS) and superseded == 0),
        "superseded_frames": superseded,
        "paced_hz": pacing.get("rate_hz") if pacing.get("paced") else None,
        "time_compression": pacing.get("time_compression"),
    }


def format_budget(v: dict[str, Any]) -> str:
    how = ""
    if v.get("paced_hz"):
        how = f" (paced: the camera's {v['paced_hz']:g} Hz)"
    elif v.get("time_compression"):
        how = f" (closed loop: time compressed {v['time_compression']:.1f}×)"
    return (
        f"flight budget (≥ {BUDGET_FPS:g} FPS and p99 ≤ {BUDGET_P99_MS:g} ms, or p99 ≤ {BUDGET_P99_SESSIONS:g}× "
        f"the session's p50): {v['fps']:.1f} FPS{how}, p99 {v['p99_ms']:.1f} ms = {v['ratio']:.1f}× the "
        f"session's p50 {v['session_p50_ms']:.2f} ms ({v['session_source']})"
        + (f", {v['superseded_frames']} frames superseded (no answer)" if v.get("superseded_frames") else "")
        + " — "
        + ("met" if v["met"] else "not met")
    )


def format_headline(result: dict[str, Any]) -> list[str]:
    """What a newcomer reads first: the path, its latency end to end and the budget's verdict."""
    total = result["latency_ms"]["total"]
    since = "from capture" if (result.get("pacing") or {}).get("paced") else "per frame"
    lines = [f"path: {result.get('path', 'the flight pipeline')}"]
    if total["p50"] is not None:
        lines.append(
            f"latency {since}: p50 {total['p50']:.1f} ms, p99 {total['p99']:.1f} ms, max {total['max']:.1f} ms"
        )
    verdict = budget_verdict(result)
    why = (
        "a lock-step run is not timed" if (result.get("pacing") or {}).get("lockstep") else "no session timed"
    )
    lines.append(format_budget(verdict) if verdict else f"flight budget: not judged ({why})")
    return lines


def format_paths(result: dict[str, Any]) -> list[str]:
    """The paths the frames took: statuses, ``pose_from``, the loop's stats, the pacing, ADD-0.1d."""
    status = ", ".join(f"{k} {v}" for k, v in sorted(result["statuses"].items()))
    src = ", ".join(f"{k} {v}" for k, v in sorted(result.get("pose_from", {}).items()))
    lines = [f"  poses: {status}", f"  passes {result.get('passes', 'wide')}; pose from: {src}"]
    if result.get("refine_starts"):
        lines.append("  " + format_starts(result["refine_starts"]))
    loop = result.get("loop")
    if loop:
        keys = ("acquisition", "refined", "predicted", "lost", "offered", "detections", "restarts")
        lines.append("  loop: " + ", ".join(f"{k} {loop[k]}" for k in keys if k in loop))
    pacing = result.get("pacing") or {}
    if pacing.get("paced"):
        wait = pacing["wait_ms"]
        lines.append(
            f"  paced at {pacing['rate_hz']:g} Hz: {pacing['queued_frames']} of {pacing['frames']} frames "
            f"released while the loop was busy, {pacing.get('superseded_frames', 0)} superseded by a newer "
            f"one (not run: serve's queue keeps the newest); wait p50 {wait['p50'] or 0:.2f} / max "
            f"{wait['max'] or 0:.2f} ms; back to back the path would answer {result['fps_from_mean_latency']:.1f} FPS"
        )
    elif pacing.get("time_compression"):
        lines.append(
            f"  TIME-COMPRESSED: closed loop at {result['fps']:.1f} FPS on a {pacing['rate_hz']:g} Hz "
            f"stream ({pacing['time_compression']:.1f}× its time): the detector's poses arrive more frames late "
            "than in flight"
        )
    acc = result.get("accuracy")
    if acc and acc["frames"]:
        line = (
            f"  ADD-0.1d {acc['add_0.1d_pct']:.1f} % of {acc['frames']} answers ({acc['ok_frames']} ok poses)"
        )
        if acc["predicted_frames"]:
            line += f"; the {acc['predicted_frames']} predicted: {acc['predicted_add_0.1d_pct']:.1f} % within 0.1 d"
        lines.append(line)
    return lines


def format_bench(doc: dict[str, Any]) -> str:
    s = doc["system"]
    th = s["threads"]
    lines = [f"flightpose bench: {r['model']['path']}" for r in doc["results"][:1]]
    lines += [f"frames {doc['frames_source']}"]
    for r in doc["results"]:
        if len(doc["results"]) > 1:
            lines.append(f"{r['model']['path']}:")
        lines += format_headline(r)
    lines += [
        "",
        f"{doc['scenario']}, {doc['timed_frames']} timed frames after {doc['warmup_frames']} warm-up, "
        f"{doc['wall_s']:.1f} s",
        f"cpu {s['cpu']} ({s['cores_usable']} of {s['cpu_count']} cores usable); threads: onnxruntime intra "
        f"{th['onnxruntime_intra_op']} inter 1, spinning off; opencv {th['opencv']}; blas {th['blas']}",
    ]
    for r in doc["results"]:
        m = r["model"]
        lines += [
            "",
            f"model {m['path']}  sha256 {m['sha256'][:16]}…  {m['backbone']}  input "
            f"{m['input_size'][0]}x{m['input_size'][1]}  loaded in {r['load_s']:.2f} s, first frame "
            f"{r['first_frame_ms']:.1f} ms",
            f"  {'stage (ms)':<14}" + "".join(f"{q:>8}" for q in ("p50", "p90", "p95", "p99", "max", "mean")),
        ]
        for stage in STAGES:
            v = r["latency_ms"][stage]
            if v["p50"] is None:  # a stage that never ran (the fovea pass of a wide-only model)
                continue
            lines.append(
                f"  {stage:<14}"
                + "".join(f"{v[q]:8.2f}" for q in ("p50", "p90", "p95", "p99", "max", "mean"))
            )
        lines.append(f"  FPS {r['fps']:.2f}" if r["fps"] is not None else "  FPS — (lock-step: not timed)")
        lines += format_paths(r)
    lines.append(f"peak RSS {doc['rss_peak_bytes'] / 2**20:.0f} MiB (process, all models)")
    if "ratios" in doc:
        rt = doc["ratios"]["vs_over_model"]
        lines += [
            "",
            "ratios (--vs / --model): " + "  ".join(f"{k} {v:.3f}" for k, v in rt.items() if v is not None),
        ]
    return "\n".join(lines)


def path_words(loop: bool, detector: bool, pool: bool) -> str:
    """The path a bench's frames take, in words: the stream ``loop`` or single frames, the ``detector``
    process beside the loop, the refinement's start ``pool`` (``flightpose.refine.pool``)."""
    beside = ", a network start's further starts in a worker process" if pool else ""
    if not loop:
        return f"single frames (serve --no-track): the single-frame path and the pose filter's update{beside}"
    if not detector:
        return "the stream loop without a refinement mesh: the track places each frame's fovea pass"
    return (
        "serve's default: the stream loop (acquire, then track by refinement from the filter's "
        f"prediction), the network beside it in a detector process{beside}"
    )
