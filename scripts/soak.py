"""Soak of `flightpose serve`: N frames at the service's maximum rate, one frame in flight.

    python scripts/soak.py [--model models/cube.onnx] [--frames 20000] [--data DIR [--split testing]]
                           [--max-seconds 1800] [--timeout 10] [--json out.json]

Starts ``flightpose serve`` as a subprocess on ephemeral loopback ports (the helpers of
``scripts/fault_check.py``), then sends ``--frames`` JPEG frames, the next as soon as the previous
answer arrived (one frame in flight: the service's maximum rate, never a queue), each with a bounded
wait (``--timeout``). Frames: 1024² JPEGs of the known camera ``swisscube`` (the model's box drawn at
1.5 … 9 diameters, ``flightpose.measure.bench_frames.synthetic_frames``), or the JPEGs of a BOP split (``--data``,
as ``flightpose bench --data``), ``--images`` distinct ones cycled through. Then SIGTERM.

Checks (exit 0 when all hold, 1 when one fails, 2 when the service cannot be started):

- completed: all N frames sent within ``--max-seconds`` (the soak stops by itself when the time is up);
- answered once: every frame the service accepted is answered exactly once (by ``frame_id``): no
  duplicate, no answer for a frame never sent, and every unanswered frame is one the service counted
  as stale or superseded; the service's ``frames_received`` is the frames sent (nothing lost on the
  link) and its ``frames_accepted`` the frames answered;
- seq: the pose ``seq`` seen is consecutive from 0;
- RSS: the service's VmRSS (``/proc/PID/status``, sampled every N/1000 frames) grows by at most
  ``--rss-growth`` % (5) between frame ``--rss-from`` (1,000; N/2 when N is smaller than 2,000) and N,
  each end taken as the median of the samples in a window of 5 % of that span (the allocator frees and
  takes back a few MiB of decode buffers from frame to frame: one sample can sit in such a dip);
- shutdown: the final health (``final = true``) arrives, and the service exits 0 after SIGTERM.

Reported besides: latency percentiles p50/p90/p99/max of the client round trip (send → answer) and of
the service's ``timings_ms.total``, FPS, pose statuses, and from the final health the deadline misses,
stale and superseded frames, rejections and link drops; the load average (other work on the machine
shows there) and the CPU seconds the service used.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fault_check import consecutive, start_service  # noqa: E402  (scripts/ is not a package)

from flightpose.measure.bench_frames import CAMERA_ID, dataset_frames, synthetic_frames
from flightpose.measure.bench_report import stats  # noqa: E402
from flightpose.wire.protocol import KNOWN_CAMERAS, PROTOCOL_VERSION  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")


# ---- frames -------------------------------------------------------------------------------------


def make_frames(model: str, data: str | None, split: str, n_images: int) -> tuple[list[dict], str]:
    """The distinct frames to cycle through: dicts of pixels (file bytes) and header fields."""
    import cv2

    frames = []
    if data:
        for blob, K, lens in dataset_frames(data, split, n_images):
            img = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise ValueError(f"{data}/{split}: an image that OpenCV cannot read")
            enc = "png" if blob[:4] == b"\x89PNG" else "jpeg"
            K = np.asarray(K, np.float64)
            frames.append(
                {
                    "pixels": blob,
                    "width": img.shape[1],
                    "height": img.shape[0],
                    "encoding": enc,
                    "K": K.tolist(),
                    **({} if lens.is_pinhole else {"distortion": lens.as_dict()}),  # the service remaps
                }
            )
        return frames, f"{len(frames)} frames of {data}/{split}.txt, evenly spread"
    from flightpose.estimate.model import load_model

    keypoints = load_model(model, threads=1, warmup=0).metadata.keypoints  # the model's own box
    images, _ = synthetic_frames(keypoints, n_images, seed=0)
    _, w, h = KNOWN_CAMERAS[CAMERA_ID]
    for jpeg in images:
        frames.append({"pixels": jpeg, "width": w, "height": h, "encoding": "jpeg", "camera_id": CAMERA_ID})
    return frames, f"synthetic: {n_images} JPEG frames of camera '{CAMERA_ID}' ({w}x{h}), seed 0"


def header(frame_id: int, frame: dict) -> bytes:
    t = time.time_ns()
    h = {
        "protocol": PROTOCOL_VERSION,
        "frame_id": frame_id,
        "stamp": {"sec": t // 10**9, "nanosec": t % 10**9, "base": "unix"},
        **{k: v for k, v in frame.items() if k != "pixels"},
    }
    return msgpack.packb(h)


# ---- the service process ------------------------------------------------------------------------


def proc_status(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM (bytes) of a process, from /proc/PID/status; {} once it is gone."""
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("VmRSS:", "VmHWM:")):
                    key, value, _unit = line.split()
                    out[key[:-1]] = int(value) * 1024
    except (OSError, ValueError):
        pass
    return out


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of a process (all its threads), seconds."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK
    except (OSError, ValueError, IndexError):
        return None


# ---- the soak -----------------------------------------------------------------------------------


class Soak:
    def __init__(self, frames_ep: str, out_ep: str, pid: int, timeout_s: float):
        self.ctx = zmq.Context()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.RCVHWM, 100_000)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(out_ep)
        self.cam = self.ctx.socket(zmq.XPUB)  # XPUB: learn when the service has subscribed
        self.cam.setsockopt(zmq.LINGER, 0)
        self.cam.connect(frames_ep)
        if not self.cam.poll(int(timeout_s * 1000)):
            raise RuntimeError("the service never subscribed to the frame link")
        self.cam.recv()
        self.pid = pid
        self.timeout_s = timeout_s
        self.answers: dict[int, int] = {}  # frame_id -> answers
        self.unknown = 0  # answers for a frame id never sent
        self.seqs: list[int] = []
        self.statuses: dict[str, int] = {}
        self.rtt_ms: list[float] = []
        self.total_ms: list[float] = []
        self.late = 0
        self.healths: list[dict] = []
        self.final_health: dict | None = None
        self.dropped_known = 0  # stale + superseded as last seen in health
        self.dropped_frames: list[int] = []  # in-flight frames the service said it dropped
        self.timeouts: list[int] = []
        self.events: dict[str, int] = {}

    def _take(self, msg_topic: bytes, msg: dict, sent: int) -> int | None:
        """Book one message; returns the frame_id of a pose."""
        if msg_topic == b"pose":
            fid = msg["frame_id"]
            self.seqs.append(msg["seq"])
            if fid is None or fid >= sent:
                self.unknown += 1
                return fid
            self.answers[fid] = self.answers.get(fid, 0) + 1
            if self.answers[fid] == 1:
                self.statuses[msg["status"]] = self.statuses.get(msg["status"], 0) + 1
                self.total_ms.append(float(msg["timings_ms"]["total"]))
                self.late += bool(msg["late"])
            return fid
        if msg_topic == b"health":
            self.healths.append(
                {
                    "uptime_s": round(msg["uptime_s"], 3),
                    "rss_bytes": msg["rss_bytes"],
                    "accepted": msg["counters"]["frames_accepted"],
                }
            )
            if msg["final"]:
                self.final_health = msg
        elif msg_topic == b"event":
            self.events[msg["name"]] = self.events.get(msg["name"], 0) + 1
        return None

    def wait_health(self) -> dict:
        end = time.monotonic() + self.timeout_s
        while (left := end - time.monotonic()) > 0:
            if self.sub.poll(int(left * 1000) + 1):
                t, body = self.sub.recv_multipart()
                msg = msgpack.unpackb(body)
                self._take(t, msg, 0)
                if t == b"health":
                    return msg
        raise TimeoutError(f"no health message within {self.timeout_s:g} s")

    def one(self, fid: int, frame: dict) -> str:
        """Send frame ``fid``, wait for its answer: 'answered', 'dropped' (stale/superseded) or 'timeout'."""
        t0 = time.perf_counter()
        self.cam.send_multipart([b"frame", header(fid, frame), frame["pixels"]])
        end = time.monotonic() + self.timeout_s
        while (left := end - time.monotonic()) > 0:
            if not self.sub.poll(int(left * 1000) + 1):
                break
            t, body = self.sub.recv_multipart()
            msg = msgpack.unpackb(body)
            got = self._take(t, msg, fid + 1)
            if t == b"pose" and got == fid and self.answers[fid] == 1:
                self.rtt_ms.append((time.perf_counter() - t0) * 1e3)
                return "answered"
            if t == b"health":  # one frame in flight: a new drop in the counters is this frame
                c = msg["counters"]
                dropped = c["frames_stale"] + c["frames_superseded"]
                if dropped > self.dropped_known:
                    self.dropped_known = dropped
                    if not self.answers.get(fid):
                        self.dropped_frames.append(fid)
                        return "dropped"
        self.timeouts.append(fid)
        return "timeout"

    def drain(self, seconds: float, sent: int, until_final: bool = False) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            if until_final and self.final_health is not None:
                return
            if self.sub.poll(int(left * 1000) + 1):
                t, body = self.sub.recv_multipart()
                self._take(t, msgpack.unpackb(body), sent)

    def close(self) -> None:
        self.ctx.destroy(linger=0)


def _base_report(args: argparse.Namespace, frames: list[dict], source: str, start_s: float) -> dict:
    return {
        "model": args.model,
        "frames_requested": args.frames,
        "frames_source": source,
        "distinct_images": len(frames),
        "jpeg_bytes_mean": int(np.mean([len(f["pixels"]) for f in frames])),
        "threads": args.threads,
        "one_in_flight": True,
        "per_frame_timeout_s": args.timeout,
        "max_seconds": args.max_seconds,
        "cpu_count": os.cpu_count(),
        "loadavg_start": [round(x, 2) for x in os.getloadavg()],
        "service_start_s": round(start_s, 2),
    }


def _drive(args, soak: Soak, proc, frames: list[dict], t_start: float, rss_from: int, every: int) -> dict:
    """Send the frames one in flight, sampling the service's VmRSS; stop early on the time limit,
    on the service's exit or on 3 timeouts in a row."""
    n = args.frames
    soak.wait_health()
    cpu0 = cpu_seconds(proc.pid)
    rss: list[tuple[int, int]] = [(0, proc_status(proc.pid).get("VmRSS", 0))]  # (answered, VmRSS)
    sent, consecutive_timeouts, stopped_by = 0, 0, None
    t0 = time.perf_counter()
    for fid in range(n):
        if time.monotonic() - t_start > args.max_seconds:
            stopped_by = "max_seconds"
            break
        res = soak.one(fid, frames[fid % len(frames)])
        sent = fid + 1
        consecutive_timeouts = consecutive_timeouts + 1 if res == "timeout" else 0
        if res == "timeout" and (proc.poll() is not None or consecutive_timeouts >= 3):
            stopped_by = "service exited" if proc.poll() is not None else "3 timeouts in a row"
            break
        if sent % every == 0 or sent in (rss_from, n):
            rss.append((sent, proc_status(proc.pid).get("VmRSS", 0)))
        if args.progress and sent % max(1, n // 10) == 0:
            el = time.perf_counter() - t0
            print(
                f"soak: {sent}/{n} frames, {el:.0f} s, {sent / el:.1f} FPS, VmRSS {rss[-1][1] / 2**20:.1f} MiB",
                file=sys.stderr,
                flush=True,
            )
    wall = time.perf_counter() - t0
    cpu1 = cpu_seconds(proc.pid)
    cpu = round(cpu1 - cpu0, 2) if cpu0 is not None and cpu1 is not None else None
    return {"sent": sent, "rss": rss, "wall": wall, "cpu_s": cpu, "hwm": proc_status(proc.pid).get("VmHWM"),
            "stopped_by": stopped_by}  # fmt: skip


def _stop(proc, soak: Soak | None, sent: int) -> tuple[int | str, float]:
    """SIGTERM, collect the final health and poses, wait for the exit: (exit code, seconds)."""
    t_term = time.monotonic()
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    if soak is not None:
        soak.drain(10.0, sent, until_final=True)
    try:
        code = proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        code = f"killed (no exit within 30 s of SIGTERM): {proc.wait()}"
    exit_s = time.monotonic() - t_term
    if soak is not None:
        soak.drain(0.3, sent, until_final=True)
        soak.close()
    return code, exit_s


def _rss_summary(rss: list[tuple[int, int]], rss_from: int, every: int, sent: int, hwm) -> dict:
    """Growth between the medians of the first and last windows after ``rss_from``, and the slope."""
    rss_at = dict(rss)
    p0, p1 = rss_at.get(rss_from), rss_at.get(sent)  # the point samples, reported
    w = max(every, (sent - rss_from) // 20)
    head = [v for k, v in rss if rss_from <= k <= rss_from + w]
    tail = [v for k, v in rss if sent - w <= k <= sent and k >= rss_from]
    r0 = float(np.median(head)) if head and sent > rss_from else None
    r1 = float(np.median(tail)) if tail and sent > rss_from else None
    window = [v for k, v in rss if k >= rss_from]
    slope = None
    if len(window) >= 2:
        xs = np.array([k for k, _ in rss if k >= rss_from], float)
        slope = float(np.polyfit(xs, np.array(window, float), 1)[0]) * 1000 / 1024  # KiB per 1,000 frames
    growth = (r1 - r0) / r0 * 100 if r0 and r1 else None
    return {
        "source": "/proc/PID/status VmRSS of the service",
        "from_frame": rss_from,
        "window_frames": w,
        "at_from_mib": _mib(r0),
        "at_end_mib": _mib(r1),
        "at_from_point_mib": _mib(p0),
        "at_end_point_mib": _mib(p1),
        "window_min_mib": _mib(min(window)) if window else None,
        "at_start_mib": _mib(rss[0][1]) if rss else None,
        "window_max_mib": _mib(max(window)) if window else None,
        "growth_pct": _r(growth, 3),
        "slope_kib_per_1000_frames": _r(slope, 1),
        "vmhwm_mib": _mib(hwm),
        "samples": [[k, v] for k, v in rss[:: max(1, len(rss) // 250)]],
        "_growth": growth,
    }


def _final_health(soak: Soak) -> dict:
    fh = soak.final_health or {}
    c = fh.get("counters", {})
    return {
        "received": soak.final_health is not None,
        "frames_received": c.get("frames_received"),
        "frames_accepted": c.get("frames_accepted"),
        "frames_stale": c.get("frames_stale"),
        "frames_superseded": c.get("frames_superseded"),
        "deadline_misses": fh.get("deadline_misses"),
        "stage_overruns": c.get("stage_overruns"),
        "frames_rejected": c.get("frames_rejected"),
        "rejections": fh.get("rejections"),
        "frame_link_drops": c.get("frame_link_drops"),
        "pose_messages": c.get("pose_messages"),
        "estimator_errors": c.get("estimator_errors"),
        "rss_bytes": fh.get("rss_bytes"),
        "rss_peak_bytes": fh.get("rss_peak_bytes"),
        "latency_ms_last_1024": fh.get("latency_ms"),
        "stage_max_ms": fh.get("stage_max_ms"),
        "budget_ms": fh.get("budget_ms"),
    }


def _answers(soak: Soak, sent: int) -> dict:
    answered = sum(1 for v in soak.answers.values() if v >= 1)
    return {
        "answered": answered,
        "unanswered": sent - answered,
        "duplicates": sum(v - 1 for v in soak.answers.values() if v > 1),
        "unknown_frame_id": soak.unknown,
        "dropped_by_service_seen": len(soak.dropped_frames),
        "timeouts": len(soak.timeouts),
        "timeout_frame_ids": soak.timeouts[:20],
    }


def _service_args(args: argparse.Namespace) -> list[str]:
    """The `flightpose serve` flags the soak sets beyond the model: threads, health period, budget."""
    extra = ["--threads", str(args.threads), "--health-period", str(args.health_period)]
    if args.budget_ms is not None:
        extra += ["--budget-ms", str(args.budget_ms)]
    return extra


def _pose_seq(soak: Soak) -> dict:
    """The pose messages' sequence numbers: first, last, how many, and whether they run 0, 1, 2, ..."""
    return {
        "first": soak.seqs[0] if soak.seqs else None,
        "last": soak.seqs[-1] if soak.seqs else None,
        "messages": len(soak.seqs),
        "consecutive_from_0": bool(soak.seqs) and soak.seqs[0] == 0 and consecutive(soak.seqs),
    }


def _checks(args: argparse.Namespace, report: dict, soak: Soak, sent: int, growth, code) -> dict:
    """The soak's verdicts: every frame sent, each answered once (the unanswered ones the service says
    it dropped), consecutive pose numbers, bounded RSS growth, a final health report, exit 0 on SIGTERM."""
    answers = report["answers"]
    c = (soak.final_health or {}).get("counters", {})
    svc_dropped = c.get("frames_stale", 0) + c.get("frames_superseded", 0)
    return {
        "completed": sent == args.frames,
        "answered_exactly_once": answers["duplicates"] == 0
        and soak.unknown == 0
        and answers["unanswered"] == svc_dropped
        and c.get("frames_received") == sent
        and c.get("frames_accepted") == answers["answered"],
        "pose_seq_consecutive": report["pose_seq"]["consecutive_from_0"],
        "rss_growth": growth is not None and growth <= args.rss_growth,
        "final_health": soak.final_health is not None,
        "sigterm_exit_0": code == 0,
    }


def run(args: argparse.Namespace) -> dict:
    frames, source = make_frames(args.model, args.data, args.split, args.images)
    n = args.frames
    rss_from = args.rss_from if n >= 2 * args.rss_from else max(1, n // 2)
    every = max(1, n // 1000)
    t_start = time.monotonic()
    try:
        proc, frames_ep, out_ep = start_service(args.model, _service_args(args))
    except (RuntimeError, json.JSONDecodeError) as exc:
        raise SystemExit(f"cannot start the service: {exc}") from exc
    report = _base_report(args, frames, source, time.monotonic() - t_start)
    soak, sent = None, 0
    try:
        soak = Soak(frames_ep, out_ep, proc.pid, args.timeout)
        drive = _drive(args, soak, proc, frames, t_start, rss_from, every)
        sent = drive["sent"]
        report["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
        soak.drain(0.5, sent)  # a late duplicate would show here
    finally:
        code, exit_s = _stop(proc, soak, sent)

    answers = _answers(soak, sent)
    fh = soak.final_health or {}
    rss = _rss_summary(drive["rss"], rss_from, every, sent, drive["hwm"])
    growth = rss.pop("_growth")
    wall = drive["wall"]
    report.update(
        {
            "model_sha256": fh.get("model_sha256"),
            "model_name": fh.get("model_name"),
            "frames_sent": sent,
            "stopped_by": drive["stopped_by"],
            "wall_s": round(wall, 2),
            "fps": round(answers["answered"] / wall, 2) if wall > 0 else None,
            "service_cpu_s": drive["cpu_s"],
            "answers": answers,
            "pose_seq": _pose_seq(soak),
            "statuses": dict(sorted(soak.statuses.items())),
            "late_answers": soak.late,
            "latency_ms": {
                "round_trip": {k: _r(v) for k, v in stats(soak.rtt_ms).items()},
                "service_total": {k: _r(v) for k, v in stats(soak.total_ms).items()},
            },
            "rss": rss,
            "final_health": _final_health(soak),
            "events": dict(sorted(soak.events.items())),
            "health_samples": soak.healths[:: max(1, len(soak.healths) // 200)],
            "sigterm": {"exit": code, "seconds": round(exit_s, 2)},
        }
    )
    report["checks"] = _checks(args, report, soak, sent, growth, code)
    report["ok"] = all(report["checks"].values())
    return report


def _r(x, nd: int = 2):
    return None if x is None else round(float(x), nd)


def _mib(b):
    return None if b is None else round(b / 2**20, 1)


def format_report(r: dict) -> str:
    a, s, q, fh = r["answers"], r["rss"], r["pose_seq"], r["final_health"]
    lat = r["latency_ms"]
    lines = [
        f"flightpose soak: {r['model']} ({r['model_name']}, sha256 {(r['model_sha256'] or '?')[:12]}), "
        f"{r['frames_sent']}/{r['frames_requested']} frames, one in flight, "
        f"threads {r['threads']}",
        f"  frames {r['frames_source']}, {r['jpeg_bytes_mean'] / 1024:.0f} KiB each on average",
        f"  wall {r['wall_s']:.1f} s, {r['fps']} FPS, service CPU {r['service_cpu_s']} s; load average "
        f"{r['loadavg_start'][0]} -> {r.get('loadavg_end', ['?'])[0]} on {r['cpu_count']} cores"
        + (f"; stopped by {r['stopped_by']}" if r["stopped_by"] else ""),
        f"  answers {a['answered']} unique, {a['unanswered']} unanswered ({a['dropped_by_service_seen']} "
        f"dropped by the service, {a['timeouts']} timeouts), {a['duplicates']} duplicates, "
        f"{a['unknown_frame_id']} unknown ids; pose seq {q['first']}..{q['last']} "
        f"({q['messages']} messages) {'consecutive' if q['consecutive_from_0'] else 'NOT consecutive'}",
        "  statuses "
        + ", ".join(f"{k} {v}" for k, v in r["statuses"].items())
        + f"; late {r['late_answers']}",
        f"  {'latency (ms)':<16}" + "".join(f"{k:>8}" for k in ("p50", "p90", "p99", "max", "mean")),
    ]
    for name in ("round_trip", "service_total"):
        v = lat[name]
        lines.append(
            f"  {name:<16}"
            + "".join(
                f"{v[k]:8.2f}" if v[k] is not None else "       -"
                for k in ("p50", "p90", "p99", "max", "mean")
            )
        )
    lines += [
        f"  VmRSS (median over {s['window_frames']} frames) at frame {s['from_frame']}: {s['at_from_mib']} MiB "
        f"-> at {r['frames_sent']}: {s['at_end_mib']} MiB ({s['growth_pct']:+.2f} %, limit "
        f"{r['rss_limit_pct']:g} %); points {s['at_from_point_mib']} -> {s['at_end_point_mib']} MiB, "
        f"range {s['window_min_mib']}..{s['window_max_mib']} MiB, slope {s['slope_kib_per_1000_frames']} "
        f"KiB/1k frames; at start {s['at_start_mib']} MiB, VmHWM {s['vmhwm_mib']} MiB"
        if s["growth_pct"] is not None
        else f"  VmRSS: no samples at frame {s['from_frame']} and the end",
        f"  final health: received {fh['frames_received']}, accepted {fh['frames_accepted']}, stale "
        f"{fh['frames_stale']}, superseded {fh['frames_superseded']}, deadline misses {fh['deadline_misses']} "
        f"(budget {fh['budget_ms']} ms), stage overruns {fh['stage_overruns']}, rejected {fh['frames_rejected']}, "
        f"link drops {fh['frame_link_drops']}, estimator errors {fh['estimator_errors']}",
        f"  SIGTERM: exit {r['sigterm']['exit']} in {r['sigterm']['seconds']} s, final health "
        f"{'received' if fh['received'] else 'MISSING'}",
        "checks: " + ", ".join(f"{k} {'ok' if v else 'FAILED'}" for k, v in r["checks"].items()),
        "PASS" if r["ok"] else "FAIL",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--model",
        default=str(ROOT / "models" / "cube.onnx"),
        help="the ONNX artifact (default: the repository's models/cube.onnx)",
    )
    p.add_argument("--frames", type=int, default=20_000, help="frames to send (default: %(default)s)")
    p.add_argument("--data", metavar="DIR", help="send the JPEGs of a BOP split instead of synthetic frames")
    p.add_argument("--split", default="testing", help="split of --data (default: %(default)s)")
    p.add_argument(
        "--images", type=int, default=8, help="distinct frames cycled through (default: %(default)s)"
    )
    p.add_argument("--threads", type=int, default=2, help="serve --threads (default: %(default)s)")
    p.add_argument("--budget-ms", type=float, help="serve --budget-ms (default: the service's)")
    p.add_argument(
        "--health-period", type=float, default=1.0, help="serve --health-period (default: %(default)s)"
    )
    p.add_argument(
        "--timeout", type=float, default=10.0, help="seconds to wait for one answer (default: %(default)s)"
    )
    p.add_argument(
        "--max-seconds", type=float, default=1800.0, help="stop sending after this (default: %(default)s)"
    )
    p.add_argument("--rss-from", type=int, default=1000, help="RSS baseline frame (default: %(default)s)")
    p.add_argument(
        "--rss-growth", type=float, default=5.0, help="allowed RSS growth, %% (default: %(default)s)"
    )
    p.add_argument("--progress", action="store_true", help="a progress line on stderr every 10 %%")
    p.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    args = p.parse_args(argv)
    if args.frames < 1 or args.images < 1 or args.timeout <= 0:
        p.error("--frames and --images must be ≥ 1, --timeout > 0")
    from flightpose.bop.layout import BopFormatError
    from flightpose.estimate.artifact import MetadataError
    from flightpose.estimate.model import ModelError

    try:
        report = run(args)
    except (
        SystemExit,
        RuntimeError,
        TimeoutError,
        ModelError,
        MetadataError,
        BopFormatError,
        OSError,
    ) as exc:
        print(f"soak: error: {exc}", file=sys.stderr)
        return 2
    report["rss_limit_pct"] = args.rss_growth
    print(format_report(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
        print(f"json: {args.json}")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
