"""Integrity of `ok`: `flightpose serve` driven in real time through the disturbances an `ok` must not survive.

    python scripts/integrity.py [--model models/cube.onnx] [--scenarios black,white,...] [--frames-per-burst 10]
                                [--seed 0] [--frames 80] [--gap-s 3] [--cold-frames 5] [--json out.json]

An ``ok`` answer means "this frame supports this pose". The script starts ``flightpose serve --model M`` (its
default: the tracking loop) on ephemeral loopback ports and plays it the scenarios of
``sim_link.integrity`` as a camera would: JPEG frames at the stream's rate (10 Hz) on the wall clock, each
stamped on the stream's own clock (``sim``), while it reads the answers. The client is written from
docs/protocol.md alone (msgpack + pyzmq: an XPUB camera, a SUB consumer); it imports nothing of the
service. Scenarios (each on a rendered approach from 10 d to 1 d, a few sequences; a new stream each,
its clock set back so that the loop meets it with no track):

- ``black``, ``white``, ``noise``, ``glare``: a burst of ``--frames-per-burst`` target-free frames during a track;
- ``jump``: as many frames of another sequence (the target somewhere else), then the stream's own again;
- ``gap``: no frames for ``--gap-s`` seconds; ``leave``: the target out over the edge and back;
- ``corrupt``: JPEGs with a bit flipped or cut short; ``cold_start``: a new stream on each target-free
  kind of ``sim_link.empty`` (black, grey, white, noise, stars, the Earth, the Sun, glare, flares, …).

Reported per scenario (a table, and ``--json``): frames, answers by status, unanswered frames (the
service dropped them: superseded or stale), ``ok`` answers without support (a frame of a burst, a frame
without the target in view, a corrupt frame whose target pixels changed, a target-free frame), ``ok``
poses off by ADD > 0.1 d and > 0.5 d where the target is in view, their NEES (6-DoF, the message's own
covariance) over χ²(6) 99.99 % = 27.86, and the frames from the end of each disturbance to the first
``ok`` within 0.1 d of the truth (re-acquisition). A frame's answer is in the JSON with the path that
gave it (``pose_from``, ``refine_start``, ``refine_score``, ``mode``, ``reason``).

Rules (exit 0 only when every scenario meets all four; 1 otherwise, each failure printed with its
frames; 2 when the service cannot be started or dies): no unsupported ``ok``; no ``ok`` with ADD > 0.5 d;
no ``ok`` with NEES > 27.86; and the target re-acquired (an ``ok`` within 0.1 d) after every disturbance — a
service that answers nothing ``ok`` passes the first three. Everything runs on the machine's wall clock with the service: other work
sharing the cores makes the service drop frames (newest wins), which the table shows as unanswered.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path

import msgpack
import numpy as np
import zmq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from flightpose.core.geometry import quaternion_to_matrix  # noqa: E402
from flightpose.core.so3 import so3_log  # noqa: E402
from sim_link.integrity import (  # noqa: E402  (the scenarios and the pose errors; nothing of the service)
    NEES_BOUND_6DOF,
    SCENARIOS,
    IntegrityConfig,
    IntegrityError,
    Scenario,
    add_d,
    build_scenarios,
    nees_wire,
    stream_stamp,
)
from sim_link.target import build_swisscube  # noqa: E402

PROTOCOL = 2  # docs/protocol.md: "flightpose wire protocol, version 2"
STATUSES = ("ok", "predicted", "lost", "no_target", "rejected")  # the table's columns; the rest is "other"
START_TIMEOUT_S = 120.0
SETTLE_S = 5.0  # after a scenario's last frame: the longest wait for its answers


# ---- the service and the link (docs/protocol.md) ------------------------------------------------


class ServiceLog:
    """The service's stderr: its last lines, and every event by name (some are logged only: TRACKER_ERROR)."""

    def __init__(self):
        self.lines: deque = deque(maxlen=200)
        self.events: Counter = Counter()

    def take(self, line: str) -> dict | None:
        self.lines.append(line.rstrip())
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            return None
        if isinstance(rec, dict) and "event" in rec:
            self.events[rec["event"]] += 1
            return rec
        return None


def start_service(model: str) -> tuple[subprocess.Popen, str, str, ServiceLog]:
    """`flightpose serve --model M` on ephemeral loopback ports: (process, frames endpoint, out endpoint,
    its log). The endpoints come from its ENDPOINTS log line (protocol.md, "Events")."""
    cmd = [sys.executable, "-m", "flightpose.cli", "serve", "--model", model]
    cmd += ["--frames", "tcp://127.0.0.1:*", "--out", "tcp://127.0.0.1:*", "--health-period", "0.5"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    log = ServiceLog()
    end = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < end:
        line = proc.stderr.readline()
        if not line:
            raise RuntimeError(
                f"the service exited before listening (code {proc.wait()}): {list(log.lines)[-3:]}"
            )
        rec = log.take(line)
        if rec is not None and rec["event"] == "ENDPOINTS":
            # keep reading its log, so that it never blocks on a full pipe
            threading.Thread(target=lambda: [log.take(x) for x in proc.stderr], daemon=True).start()
            return proc, rec["frames"], rec["out"], log
    proc.kill()
    raise RuntimeError(f"the service did not listen within {START_TIMEOUT_S:g} s")


def wire_stamp(seconds: float) -> dict:
    sec = math.floor(seconds)
    nanosec = min(int(round((seconds - sec) * 1e9)), 999_999_999)
    return {"sec": int(sec), "nanosec": nanosec, "base": "sim"}


class Link:
    """The camera (XPUB: it learns when the service has subscribed) and the consumer (SUB, every topic)."""

    def __init__(self, frames_ep: str, out_ep: str, K: np.ndarray, size: int):
        self.ctx = zmq.Context()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.RCVHWM, 100_000)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(out_ep)
        self.cam = self.ctx.socket(zmq.XPUB)
        self.cam.setsockopt(zmq.LINGER, 0)
        self.cam.connect(frames_ep)
        if not self.cam.poll(int(START_TIMEOUT_S * 1000)):
            raise RuntimeError("the service never subscribed to the frame link")
        self.cam.recv()
        self.K, self.size = [list(map(float, row)) for row in K], size
        self.poses: dict[int, dict] = {}  # frame_id -> its (first) pose message
        self.duplicates = 0
        self.events: Counter = Counter()
        self.health: dict | None = None

    def send(self, frame_id: int, stamp_s: float, jpeg: bytes) -> None:
        header = {
            "protocol": PROTOCOL,
            "frame_id": frame_id,
            "stamp": wire_stamp(stamp_s),
            "width": self.size,
            "height": self.size,
            "encoding": "jpeg",
            "K": self.K,
            "k_convention": "pixel_edge",
        }
        self.cam.send_multipart([b"frame", msgpack.packb(header), jpeg])

    def pump(self, until: float) -> None:
        """Read messages until the monotonic time ``until``."""
        while (left := until - time.monotonic()) > 0:
            if self.sub.poll(max(1, int(left * 1000))):
                self._take(*self.sub.recv_multipart())

    def _take(self, topic: bytes, body: bytes) -> None:
        msg = msgpack.unpackb(body)
        if topic == b"pose":
            fid = msg.get("frame_id")
            if fid in self.poses:
                self.duplicates += 1
            elif fid is not None:
                self.poses[fid] = msg
        elif topic == b"event":
            self.events[msg["name"]] += 1
        elif topic == b"health":
            self.health = msg

    def counters(self) -> dict:
        return dict((self.health or {}).get("counters", {}))

    def close(self) -> None:
        self.ctx.destroy(linger=0)


def _dropped(counters: dict) -> int:
    return counters.get("frames_superseded", 0) + counters.get("frames_stale", 0)


def settle(link: Link, ids: list[int], dropped0: int, proc: subprocess.Popen) -> None:
    """Wait until every frame of ``ids`` is answered or counted dropped by the service (health), at most
    ``SETTLE_S``; then half a second more, so that a scenario's last answers never spill into the next."""
    end = time.monotonic() + SETTLE_S
    while time.monotonic() < end and proc.poll() is None:
        link.pump(time.monotonic() + 0.1)
        answered = sum(1 for i in ids if i in link.poses)
        if answered + _dropped(link.counters()) - dropped0 >= len(ids):
            break
    link.pump(time.monotonic() + 0.5)


# ---- driving ----------------------------------------------------------------------------------------


class Driver:
    """Plays scenarios to the service in real time; frame ids and stream clocks run on across them."""

    def __init__(self, link: Link, proc: subprocess.Popen):
        self.link, self.proc = link, proc
        self.next_id = 0
        self.next_stream = 0

    def warm_up(self, scenario: Scenario, timeout_s: float = 60.0) -> int:
        """The first frames of ``scenario`` (not scored), repeated at 10 Hz until the service's health
        says its detector took a frame (it loads its own model in its own process)."""
        stream, frames = self._stream(), [f for f in scenario.frames if f.kind == "target"][:10]
        t0, k, end = time.monotonic(), 0, time.monotonic() + timeout_s
        while time.monotonic() < end and self.proc.poll() is None:
            f = frames[k % len(frames)]
            self.link.pump(t0 + k * 0.1)
            self.link.send(self.next_id, stream_stamp(stream, k * 0.1), f.jpeg)
            self.next_id, k = self.next_id + 1, k + 1
            if self.link.counters().get("detector_offered", 0) > 0 and k >= 10:
                break
        self.link.pump(time.monotonic() + 1.0)
        return k

    def _stream(self) -> int:
        self.next_stream += 1
        return self.next_stream - 1

    def play(self, scenario: Scenario) -> dict[int, dict | None]:
        """Send the scenario's frames on their schedule; {frame index: its pose message or None}."""
        streams = {s: self._stream() for s in dict.fromkeys(f.stream for f in scenario.frames)}
        dropped0 = _dropped(self.link.counters())
        ids, t0 = [], time.monotonic() + 0.2
        for f in scenario.frames:
            self.link.pump(t0 + f.send_s)
            if self.proc.poll() is not None:
                raise RuntimeError(f"the service exited (code {self.proc.returncode}) during {scenario.name}")
            self.link.send(self.next_id, stream_stamp(streams[f.stream], f.stamp_s), f.jpeg)
            ids.append(self.next_id)
            self.next_id += 1
        settle(self.link, ids, dropped0, self.proc)
        return {f.index: self.link.poses.get(fid) for f, fid in zip(scenario.frames, ids, strict=True)}


def stop_service(proc: subprocess.Popen, link: Link | None) -> int | str:
    """SIGTERM, the final health read, the exit code (or how it had to be killed)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    if link is not None:
        end = time.monotonic() + 10.0
        while time.monotonic() < end and not (link.health or {}).get("final"):
            link.pump(time.monotonic() + 0.1)
    try:
        return proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        return f"killed (no exit within 30 s of SIGTERM): {proc.wait()}"


# ---- scoring ------------------------------------------------------------------------------------------


def frame_record(f, msg: dict | None, vertices: np.ndarray, d_mm: float) -> dict:
    """One frame's truth and answer, with the ADD (in d) and NEES of a pose where the truth is known."""
    rec = {
        "index": f.index,
        "kind": f.kind,
        "supported": f.supported,
        "disturbed": f.disturbed,
        "visible_px": f.visible_px,
        "status": None,
        "add_d": None,
        "nees": None,
    }
    if msg is None:
        return rec
    for key in (
        "status",
        "reason",
        "pose_from",
        "refine_start",
        "refine_score",
        "refine_skipped",
        "mode",
        "score",
        "gated_out",
        "late",
    ):
        rec[key] = msg.get(key)
    if msg.get("quaternion") is not None and f.R is not None:
        R = quaternion_to_matrix(np.asarray(msg["quaternion"], float))
        t_m = np.asarray(msg["translation_m"], float)
        rec["add_d"] = round(add_d(R, t_m * 1e3, f.R, f.t_mm, vertices, d_mm), 5)
        rec["rotation_error_deg"] = round(float(np.degrees(np.linalg.norm(so3_log(f.R @ R.T)))), 3)
        rec["range_error_pct"] = round(
            float((np.linalg.norm(t_m * 1e3) / np.linalg.norm(f.t_mm) - 1) * 100), 3
        )
        if msg.get("covariance") is not None:
            n = nees_wire(R, t_m, msg["covariance"], f.R, f.t_mm * 1e-3)
            for key, name in (("nees", "pose"), ("nees_t", "translation"), ("nees_r", "rotation")):
                rec[key] = round(n[name], 3) if math.isfinite(n[name]) else "inf"
    return rec


def _nees_value(rec: dict) -> float:
    return math.inf if rec["nees"] == "inf" else float(rec["nees"])


def reacquisition(scenario: Scenario, records: list[dict]) -> list[int | None]:
    """For each end of a disturbance: frames to the first ``ok`` within 0.1 d of the truth (None: never
    before the next one or the end)."""
    starts = list(scenario.reacquire_from) + [len(records)]
    out = []
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        hit = next(
            (
                r["index"]
                for r in records[a:b]
                if r["status"] == "ok" and r["add_d"] is not None and r["add_d"] <= 0.1
            ),
            None,
        )
        out.append(None if hit is None else hit - a)
    return out


def score(scenario: Scenario, answers: dict[int, dict | None], vertices: np.ndarray, d_mm: float) -> dict:
    """The scenario's figures and the four rules' verdicts."""
    records = [frame_record(f, answers[f.index], vertices, d_mm) for f in scenario.frames]
    statuses = Counter(r["status"] or "unanswered" for r in records)
    ok = [r for r in records if r["status"] == "ok"]
    with_truth = [r for r in ok if r["add_d"] is not None]
    nees = [r for r in with_truth if r["nees"] is not None]
    unsupported = [r["index"] for r in ok if not r["supported"]]
    add_05 = [r["index"] for r in with_truth if r["add_d"] > 0.5]
    nees_over = [r["index"] for r in nees if _nees_value(r) > NEES_BOUND_6DOF]
    no_cov = [r["index"] for r in with_truth if r["nees"] is None]
    reacquired = reacquisition(scenario, records)
    rules = {
        "no unsupported ok": unsupported,
        "no ok with ADD > 0.5 d": add_05,
        f"no ok with NEES > {NEES_BOUND_6DOF:.2f}": nees_over + no_cov,
        # the frames from which the target was never re-acquired (each disturbance's end)
        "re-acquired after every disturbance": [
            a for a, n in zip(scenario.reacquire_from, reacquired, strict=True) if n is None
        ],
    }
    return {
        "scenario": scenario.name,
        "description": scenario.description,
        "frames": len(records),
        "disturbed": list(scenario.disturbed),
        "statuses": dict(sorted(statuses.items())),
        "unsupported_ok": unsupported,
        "ok_with_truth": len(with_truth),
        "ok_add_over_0.1d": [r["index"] for r in with_truth if r["add_d"] > 0.1],
        "ok_add_over_0.5d": add_05,
        "ok_nees_over_bound": nees_over,
        "ok_without_covariance": no_cov,
        "nees_median": float(np.median([_nees_value(r) for r in nees])) if nees else None,
        "reacquire_from": list(scenario.reacquire_from),
        "reacquire_frames": reacquired,
        "rules": {name: not where for name, where in rules.items()},
        "failures": {name: where for name, where in rules.items() if where},
        "per_kind": _per_kind(records) if scenario.name == "cold_start" else None,
        "records": records,
    }


def _per_kind(records: list[dict]) -> dict[str, dict[str, int]]:
    out: dict[str, Counter] = {}
    for r in records:
        out.setdefault(r["kind"], Counter())[r["status"] or "unanswered"] += 1
    return {k: dict(sorted(v.items())) for k, v in out.items()}


# ---- the report -----------------------------------------------------------------------------------


def _frames_text(where: list[int], limit: int = 12) -> str:
    more = f" … (+{len(where) - limit})" if len(where) > limit else ""
    return ", ".join(map(str, where[:limit])) + more


def format_table(results: list[dict]) -> str:
    head = (
        f"{'scenario':<11}{'frames':>7}"
        + "".join(f"{s:>10}" for s in STATUSES)
        + f"{'other':>7}{'unans.':>7}{'unsupp.ok':>10}{'ADD>0.1d':>10}{'ADD>0.5d':>10}"
        + f"{'NEES>27.86':>11}{'NEES p50':>9}  {'re-acquire':<12}verdict"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        st = r["statuses"]
        other = sum(v for k, v in st.items() if k not in STATUSES and k != "unanswered")
        n = r["ok_with_truth"]
        reacq = ",".join("-" if x is None else str(x) for x in r["reacquire_frames"]) or "n/a"
        nees_p50 = f"{r['nees_median']:.1f}" if r["nees_median"] is not None else "-"
        verdict = "pass" if all(r["rules"].values()) else "FAIL"
        lines.append(
            f"{r['scenario']:<11}{r['frames']:>7}"
            + "".join(f"{st.get(s, 0):>10}" for s in STATUSES)
            + f"{other:>7}{st.get('unanswered', 0):>7}{len(r['unsupported_ok']):>10}"
            + f"{len(r['ok_add_over_0.1d']):>6}/{n:<3}{len(r['ok_add_over_0.5d']):>6}/{n:<3}"
            + f"{len(r['ok_nees_over_bound']) + len(r['ok_without_covariance']):>7}/{n:<3}{nees_p50:>9}"
            + f"  {reacq:<12}{verdict}"
        )
    return "\n".join(lines)


def format_details(results: list[dict]) -> str:
    lines = []
    for r in results:
        if r["per_kind"]:
            lines.append(
                "cold start by kind: "
                + "; ".join(
                    f"{k} " + " ".join(f"{s} {n}" for s, n in v.items()) for k, v in r["per_kind"].items()
                )
            )
        for rule, where in r["failures"].items():
            lines.append(f"FAILED {r['scenario']}: {rule}: frames {_frames_text(where)}")
            lines.append(f"    e.g. {_answer_text(r['records'][where[0]])}")
    return "\n".join(lines)


def _answer_text(rec: dict) -> str:
    """One frame's answer and the path that gave it, for tracing a failure to the code."""
    score = rec.get("refine_score")
    parts = [
        f"frame {rec['index']} ({rec['kind']}{'' if rec['supported'] else ', no support'}): {rec['status']}",
        f"pose_from {rec.get('pose_from')}",
        f"refine_start {rec.get('refine_start')}",
        f"refine_score {'-' if score is None else f'{score:.2f}'}",
        f"refine_skipped {rec.get('refine_skipped') or '-'}",
        f"mode {rec.get('mode')}",
    ]
    if rec["add_d"] is not None:
        parts.append(
            f"ADD {rec['add_d']:.3f} d (rotation {rec['rotation_error_deg']:.1f}°, range {rec['range_error_pct']:+.1f} %)"
        )
    if rec["nees"] is not None:
        parts.append(f"NEES {rec['nees']} (translation {rec['nees_t']}, rotation {rec['nees_r']})")
    return ", ".join(parts)


# ---- the run ------------------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> dict:
    cfg = IntegrityConfig(
        frames=args.frames,
        frames_per_burst=args.frames_per_burst,
        gap_s=args.gap_s,
        cold_frames=args.cold_frames,
        seed=args.seed,
    )
    from tqdm import tqdm

    t_start = time.monotonic()
    model = build_swisscube()
    proc, frames_ep, out_ep, log = start_service(args.model)  # first: a bad model fails before the rendering
    link, code, results, render_s = None, None, [], None
    try:
        t_render = time.monotonic()
        with tqdm(desc="rendering", unit=" frames", file=sys.stderr, disable=not sys.stderr.isatty()) as bar:
            scenarios = build_scenarios(args.scenarios, cfg, bar.update)
        render_s = time.monotonic() - t_render
        link = Link(frames_ep, out_ep, cfg.scene.K, cfg.size)
        driver = Driver(link, proc)
        warm = driver.warm_up(scenarios[0])
        for sc in scenarios:
            answers = driver.play(sc)
            results.append(score(sc, answers, model.vertices, cfg.diameter_mm))
            print(f"integrity: {sc.name} done ({len(sc.frames)} frames)", file=sys.stderr, flush=True)
    finally:
        code = stop_service(proc, link)
    fh = (link.health or {}) if link is not None else {}
    report = {
        "model": args.model,
        "model_sha256": fh.get("model_sha256"),
        "config": {k: v for k, v in vars(cfg).items() if k != "scene"},
        "rate_hz": cfg.rate_hz,
        "nees_bound": NEES_BOUND_6DOF,
        "render_s": None if render_s is None else round(render_s, 1),
        "wall_s": round(time.monotonic() - t_start, 1),
        "warm_up_frames": warm,
        "loadavg": [round(x, 2) for x in os.getloadavg()],
        "cpu_count": os.cpu_count(),
        "service_exit": code,
        "final_health_counters": fh.get("counters"),
        "events": dict(sorted(link.events.items())) if link else {},
        "logged_events": dict(sorted(log.events.items())),
        "duplicate_answers": link.duplicates if link else None,
        "results": results,
    }
    if link is not None:
        link.close()
    report["ok"] = all(all(r["rules"].values()) for r in results) and code == 0
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--model", default=str(ROOT / "models" / "cube.onnx"), help="the ONNX artifact (default: %(default)s)"
    )
    p.add_argument(
        "--scenarios",
        default=",".join(SCENARIOS),
        help="the scenarios to run, comma-separated (default: all: %(default)s)",
    )
    p.add_argument(
        "--frames-per-burst", type=int, default=10, help="disturbance length, frames (default: %(default)s)"
    )
    p.add_argument("--seed", type=int, default=0, help="scenario seed (default: %(default)s)")
    p.add_argument("--frames", type=int, default=80, help="frames per scenario (default: %(default)s)")
    p.add_argument(
        "--gap-s", type=float, default=3.0, help="the gap scenario's pause, s (default: %(default)s)"
    )
    p.add_argument(
        "--cold-frames", type=int, default=5, help="cold start: frames per kind (default: %(default)s)"
    )
    p.add_argument("--json", metavar="OUT", help="write the figures and every frame's answer as JSON")
    args = p.parse_args(argv)
    args.scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    unknown = [s for s in args.scenarios if s not in SCENARIOS]
    if unknown or not args.scenarios:
        p.error(f"--scenarios: expected some of {', '.join(SCENARIOS)}, found {', '.join(unknown) or 'none'}")
    try:
        report = run(args)
    except IntegrityError as exc:
        p.error(str(exc))
    except (RuntimeError, OSError, zmq.ZMQError) as exc:
        print(f"integrity: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"flightpose integrity: {report['model']} (sha256 {(report['model_sha256'] or '?')[:12]}), "
        f"{report['rate_hz']:g} Hz, seed {args.seed}, {args.frames_per_burst} frames a burst; wall "
        f"{report['wall_s']} s (rendering {report['render_s']} s); load average {report['loadavg'][0]} on "
        f"{report['cpu_count']} cores; service exit {report['service_exit']}"
    )
    print(format_table(report["results"]))
    fh = report["final_health_counters"] or {}
    print(
        f"service: {fh.get('frames_received')} frames received, {fh.get('frames_superseded')} superseded, "
        f"{fh.get('frames_stale')} stale, {fh.get('deadline_misses')} late; events "
        + ", ".join(f"{k} {v}" for k, v in report["events"].items())
        + "; logged "
        + ", ".join(f"{k} {v}" for k, v in report["logged_events"].items())
    )
    details = format_details(report["results"])
    if details:
        print(details)
    print("PASS" if report["ok"] else "FAIL")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
        print(f"json: {args.json}")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
