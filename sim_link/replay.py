"""``flightpose replay``: a recording into the service, the poses back, accuracy and latency out.

Timing (service-notes §4.2, rosbag2 ``rosbag2_playback_time.md``): frame k goes out at
``start + (t_k - t_0) / rate`` on the monotonic clock (``t`` the recording's log_time; the camera
link's ``schedule``, which its open-loop ``publish`` keeps to as well), however
long the service takes: a service slower than the stream loses frames (the camera link's PUB drops
at its high-water mark, the service keeps the newest) and the report counts them; the replayer never
waits for it. ``--lockstep`` instead sends the next frame once the answer to the last one is in (or
after ``--answer-timeout``), for deterministic accuracy runs. ``--loop`` starts over at the end and
shifts t_0 by the recording's length. Every send gets its own ``frame_id`` (the replay sequence
number) and keeps the recorded capture stamp.

Report: ADD-0.1d (and the rest of the `flightpose eval` table) per near / medium / far / all against
the recorded ground truth, scored by ``flightpose.measure.scoring.summarize`` on the recording's target mesh,
so the numbers are those of `flightpose eval` on the same frames; latency from each frame's scheduled
send time to its pose (so a stalled service shows in the tail, no coordinated omission) p50 / p90 /
p99 / max; frames sent, poses received, rejected, dropped (sent and never answered), late (the
service's deadline verdict), and the send jitter of the replayer itself.

With ``flightpose serve --track`` the pose messages carry the filter's pose (``mode``,
``filtered_quaternion``, ...) and the report gains a ``tracked`` section scored by the code of
`flightpose eval --track` (``flightpose.measure.scoring``: ``summarize`` / ``frame_errors``, ``TrackedScores``
over ``flightpose.track.filter``'s ``temporal_sums`` and ``nees``): the same accuracy table for the filtered poses, jitter and
lag of the raw and the filtered poses (``tracked["raw"]`` holds the raw ones), NEES of each against
the truth under its own covariance, measurements gated out and the share of pose messages in tracking
mode; ``tracked_frames`` holds the filtered poses' per-frame errors. A sequence (what jitter and lag
pair frames within) is a run of consecutive recording frames of one scene and instance: a loop's
restart or another scene starts a new one, as `eval --track` scores each BOP sequence apart. Without
``--track`` (every ``mode`` null) the report has neither.

    flightpose replay rec.mcap --to tcp://127.0.0.1:5555 --poses tcp://127.0.0.1:5556 --rate 1 --json r.json
"""

from __future__ import annotations

import argparse
import functools
import json
import signal
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

from flightpose.wire import protocol as P
from flightpose.wire.pixels import decode_pixels
from flightpose.wire.pose import Pose, pose_from_message
from sim_link.camera_link import NS, CameraLink, schedule
from sim_link.recording import Frame, Recording, RecordingError, Target


def connect_poses(ctx: zmq.Context, endpoint: str, timeout_s: float = 5.0) -> zmq.Socket:
    """A SUB to the service's ``pose`` topic, returned once its connection is up (or raise)."""
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVHWM, 100_000)
    sock.setsockopt(zmq.SUBSCRIBE, P.POSE_TOPIC)
    monitor = sock.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED)
    try:
        sock.connect(endpoint)
        up = bool(monitor.poll(int(timeout_s * 1000)))
    finally:
        sock.disable_monitor()
        monitor.close(linger=0)
    if not up:
        sock.close(linger=0)
        raise ConnectionError(f"no service answering on {endpoint} within {timeout_s:g} s")
    time.sleep(0.05)  # the subscription travels after the handshake; let it reach the service's PUB
    return sock


@dataclass
class Send:
    seq: int
    index: int  # position of the frame in the recording (one pass)
    scheduled_ns: int
    sent_ns: int


@dataclass
class ReplayRun:
    """What a replay did: every send, every answer (by frame_id), and how long it took."""

    mode: str
    rate: float
    sends: list[Send] = field(default_factory=list)
    answers: dict[int, tuple[int, dict[str, Any]]] = field(default_factory=dict)
    frames: list[Frame] = field(default_factory=list)  # the distinct frames sent, in first-send order
    foreign: int = 0  # pose messages for frame ids this replay did not send
    duration_s: float = 0.0


def _take_answers(
    poses: zmq.Socket,
    run: ReplayRun,
    by_seq: dict[int, Send],
    on_answer: Callable[[Send, Frame, dict[str, Any], int], None] | None,
    timeout_ms: int,
) -> None:
    """Take every pose message waiting on ``poses`` (waiting up to ``timeout_ms`` for the first) into
    ``run.answers`` by frame_id, counting those for frames this replay did not send (or answered twice)
    as foreign; ``on_answer`` sees each new answer."""
    while poses.poll(timeout_ms, zmq.POLLIN):
        parts = poses.recv_multipart()
        now = time.monotonic_ns()
        timeout_ms = 0
        if len(parts) != 2 or parts[0] != P.POSE_TOPIC:
            continue
        msg = msgpack.unpackb(parts[1], raw=False)
        fid = msg.get("frame_id")
        send = by_seq.get(fid)
        if send is None or fid in run.answers:
            run.foreign += 1
            continue
        run.answers[fid] = (now, msg)
        if on_answer is not None:
            on_answer(send, run.frames[send.index], msg, now)


def _sleep_until(target_ns: int, take: Callable[[int], None]) -> None:
    """Wait for a frame's scheduled send time, collecting answers (``take``) while waiting."""
    while (left := target_ns - time.monotonic_ns()) > 2_000_000:
        take(left // 1_000_000 - 1)  # collect answers while waiting; poll wakes up ±1 ms
    if left > 0:
        time.sleep(left / NS)


def _await_answers(
    take: Callable[[int], None], run: ReplayRun, deadline_ns: int, seq: int | None = None
) -> None:
    """Collect answers until the one to send ``seq`` (None: to every send) is in, or ``deadline_ns``."""

    def done() -> bool:
        return seq in run.answers if seq is not None else len(run.answers) >= len(run.sends)

    while not done() and (left := deadline_ns - time.monotonic_ns()) > 0:
        take(max(1, left // 1_000_000))


def run_replay(
    frames: Iterable[Frame],
    link,
    poses: zmq.Socket,
    rate: float = 1.0,
    lockstep: bool = False,
    loop: bool = False,
    max_sends: int | None = None,
    duration_s: float | None = None,
    answer_timeout_s: float = 10.0,
    drain_s: float = 2.0,
    on_answer: Callable[[Send, Frame, dict[str, Any], int], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> ReplayRun:
    """Send ``frames`` (a list, or a live renderer's iterator) through ``link`` (a ``CameraLink``) and
    collect the answers on ``poses``."""
    run = ReplayRun("lockstep" if lockstep else "timed", rate)
    by_seq: dict[int, Send] = {}
    started = time.monotonic_ns()
    index: dict[int, int] = {}  # id(frame) -> position in run.frames (frames may come from a live renderer)
    take = functools.partial(_take_answers, poses, run, by_seq, on_answer)
    end = None if duration_s is None else started + int(duration_s * NS)
    for seq, frame, target in schedule(frames, rate, loop, start_ns=started):
        if (max_sends is not None and seq >= max_sends) or (stop and stop()):
            break
        if lockstep:
            target = time.monotonic_ns()
        else:
            _sleep_until(target, take)
        if end is not None and time.monotonic_ns() >= end:
            break
        if id(frame) not in index:
            index[id(frame)] = len(run.frames)
            run.frames.append(frame)
        link.send(frame, seq)
        send = Send(seq, index[id(frame)], target, time.monotonic_ns())
        by_seq[seq] = send
        run.sends.append(send)
        if lockstep:
            _await_answers(take, run, time.monotonic_ns() + int(answer_timeout_s * NS), seq)
        else:
            take(0)
    _await_answers(take, run, time.monotonic_ns() + int(drain_s * NS))
    run.duration_s = (time.monotonic_ns() - started) / NS
    return run


# ---- the report ---------------------------------------------------------------------------------


def _pct(values: list[float]) -> dict[str, float | None]:
    a = np.asarray(values, np.float64)
    if a.size == 0:
        return {"p50": None, "p90": None, "p99": None, "max": None, "mean": None}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


def _send_row(
    s: Send, frame: Frame, answer: tuple[int, dict[str, Any]] | None, pts: np.ndarray | None
) -> dict[str, Any]:
    """The report's row for one send: its status and latency (from the scheduled send time), and with
    the frame's truth its depth and score, and with a target's points the pose's errors."""
    row: dict[str, Any] = {"seq": s.seq, "index": s.index, "status": "dropped", "latency_ms": None}
    if answer is not None:
        recv_ns, msg = answer
        row["status"] = msg.get("status")
        row["latency_ms"] = (recv_ns - s.scheduled_ns) / 1e6
        row["service_total_ms"] = (msg.get("timings_ms") or {}).get("total")
        row["late"] = bool(msg.get("late"))
    if frame.truth is not None:
        t = frame.truth
        row.update(
            image=t.source,
            gt_index=t.gt_index,
            depth_mm=float(t.t_mm[2]),
            score=float(answer[1].get("score", 0.0)) if answer else 0.0,
        )
        if pts is not None:
            row.update(_errors(pose_from_message(answer[1]) if answer else None, frame, pts))
    return row


def _accuracy(per_frame: list[dict[str, Any]], target: Target | None) -> dict[str, Any] | None:
    """The `flightpose eval` accuracy table of the scored rows (None: no target, or nothing scored)."""
    from flightpose.measure.scoring import summarize

    scored = [r for r in per_frame if "add_mm" in r]
    if target is None or not scored:
        return None
    acc = summarize(scored, target.diameter_mm)
    acc.update(split="replay", diameter_mm=target.diameter_mm, target=target.name)
    return acc


def build_report(
    run: ReplayRun, target: Target | None, n_points: int = 1000, seed: int = 0
) -> dict[str, Any]:
    """Counters, latency and (with a target and ground truth) the `flightpose eval` accuracy tables;
    with a ``serve --track`` service also the ``tracked`` section (``tracked_report``)."""
    from flightpose.measure import metrics

    per_frame, latencies, jitter = [], [], []
    pts = metrics.sample_vertices(target.vertices_mm, n_points, seed) if target is not None else None
    counts = {"sent": len(run.sends), "received": len(run.answers), "rejected": 0, "dropped": 0, "late": 0}
    for s in run.sends:
        jitter.append((s.sent_ns - s.scheduled_ns) / 1e6)
        answer = run.answers.get(s.seq)
        row = _send_row(s, run.frames[s.index], answer, pts)
        if answer is None:
            counts["dropped"] += 1
        else:
            latencies.append(row["latency_ms"])
            counts["rejected"] += row["status"] == "rejected"
            counts["late"] += row["late"]
        per_frame.append(row)
    report: dict[str, Any] = {
        "mode": run.mode,
        "rate": run.rate,
        "duration_s": run.duration_s,
        **counts,
        "foreign_poses": run.foreign,
        "latency_ms": _pct(latencies),
        "send_jitter_ms": _pct(jitter),
        "statuses": {
            k: sum(1 for r in per_frame if r["status"] == k) for k in sorted({r["status"] for r in per_frame})
        },
    }
    report["accuracy"] = _accuracy(per_frame, target)
    if any(msg.get("mode") is not None for _, msg in run.answers.values()):  # serve --track
        report["tracked"], report["tracked_frames"] = tracked_report(run, target, pts)
    report["frames"] = per_frame
    return report


def _errors(pose: Pose | None, frame: Frame, pts: np.ndarray) -> dict[str, float | None]:
    """`flightpose.measure.scoring.frame_errors` of a pose (mm; None: no pose) against the frame's truth."""
    from flightpose.measure.scoring import frame_errors

    R, t_mm = (pose.R, pose.t) if pose is not None else (None, None)
    return frame_errors(R, t_mm, frame.truth.R, frame.truth.t_mm, frame.intrinsics, pts)


def _with_count(table: dict[str, Any], values: list[float]) -> dict[str, Any]:
    """A stream's temporal scores (``TrackedScores.raw`` / ``tracked``) with the number of its finite
    NEES values, which the replay report adds to `flightpose eval --track`'s keys."""
    return {**table, "nees_n": int(np.isfinite(np.asarray(values, np.float64)).sum())}


def _tracked_row(
    scores, s: Send, frame: Frame, msg: dict[str, Any], pts: np.ndarray | None
) -> dict[str, Any]:
    """The ``tracked_frames`` row of one send with truth (``msg``: its answer, {} when none), after adding
    its raw and filtered poses to ``scores`` (a ``TrackedScores``)."""
    truth = frame.truth
    R_true, t_true = np.asarray(truth.R, np.float64), np.asarray(truth.t_mm, np.float64)
    raw = pose_from_message(msg)  # mm, the runtime's units (the filter's), as the scores take them
    trk = pose_from_message(msg, filtered=True)
    e_trk = scores.add(R_true, t_true, raw, trk, raw)
    mahalanobis = msg.get("mahalanobis")
    row: dict[str, Any] = {
        "seq": s.seq,
        "index": s.index,
        "image": truth.source,
        "gt_index": truth.gt_index,
        "depth_mm": float(truth.t_mm[2]),
        "status": "ok" if trk is not None else (msg.get("status") or "dropped"),
        "mode": msg.get("mode"),
        "gated_out": bool(msg.get("gated_out")),
        "mahalanobis": mahalanobis,
        "nees": e_trk if e_trk is not None and np.isfinite(e_trk) else None,
    }
    if pts is not None:
        row.update(_errors(trk, frame, pts))
    return row


def tracked_report(
    run: ReplayRun, target: Target | None, pts: np.ndarray | None
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The ``tracked`` section of a replay against a ``serve --track`` service, and its per-frame rows.

    The filtered pose of each answer is scored by the scorer of `flightpose eval --track`
    (``flightpose.measure.scoring``): ``summarize`` over ``frame_errors`` (a frame without a filtered pose
    fails every threshold, so the table has the raw table's frames and depth bins), and
    ``TrackedScores`` for jitter, lag and NEES (each pose under its own covariance, the published raw
    pose standing for the measurement); a sequence is a run of consecutive recording frames of one
    scene and instance. ``gated_out`` and ``tracking_pct`` count the pose messages."""
    from flightpose.measure.scoring import TrackedScores, summarize

    scores = TrackedScores()
    rows: list[dict[str, Any]] = []
    gated = tracking = messages = n_sequences = 0
    last: tuple | None = None  # (recording index, sequence key) of the previous frame with truth

    for s in run.sends:
        frame = run.frames[s.index]
        answer = run.answers.get(s.seq)
        msg = answer[1] if answer is not None else {}
        if answer is not None:
            messages += 1
            gated += bool(msg.get("gated_out"))
            tracking += msg.get("mode") == "tracking"
        if frame.truth is None:  # no truth: nothing to score, and the sequence is broken
            scores.end_sequence()
            last = None
            continue
        truth = frame.truth
        key = (truth.source.rsplit("/", 1)[0] if "/" in truth.source else "", truth.gt_index)
        if last is None or s.index != last[0] + 1 or key != last[1]:
            scores.end_sequence()
            n_sequences += 1
        last = (s.index, key)
        rows.append(_tracked_row(scores, s, frame, msg, pts))
    scores.end_sequence()

    out: dict[str, Any] = {}
    if target is not None and pts is not None and rows:
        out.update(summarize(rows, target.diameter_mm))
        out.update(split="replay", diameter_mm=target.diameter_mm, target=target.name)
    out.update(_with_count(scores.tracked(), scores.tracked_nees))
    out.update(
        gated_out=int(gated),
        tracking_pct=100.0 * tracking / max(1, messages),
        n_messages=int(messages),
        n_sequences=int(n_sequences),
        raw=_with_count(scores.raw(), scores.raw_nees),
    )
    return out, rows


def format_report(report: dict[str, Any], source: str | None = None) -> str:
    """The report as text; ``source`` names where the frames came from when they were not replayed
    from a recording (the demo's live-rendered camera)."""
    from flightpose.measure.eval_report import format_table

    lines = []
    if report.get("accuracy"):
        lines += [format_table(report["accuracy"]), ""]
    else:
        lines += ["accuracy: not scored (the recording has no target mesh or no ground truth)", ""]
    if report.get("tracked"):
        lines += [format_tracked(report["tracked"]), ""]
    lat, jit = report["latency_ms"], report["send_jitter_ms"]

    def ms(v):
        return "   -  " if v is None else f"{v:7.1f}"

    how = "lock-step replay" if report["mode"] == "lockstep" else f"timed replay at rate {report['rate']:g}"
    sender = "replayer"
    if source is not None:
        how, sender = source, "camera"
    lines += [
        f"{how}, {report['duration_s']:.1f} s",
        f"latency capture→pose ms   p50 {ms(lat['p50'])}  p90 {ms(lat['p90'])}  p99 {ms(lat['p99'])}  "
        f"max {ms(lat['max'])}",
        f"frames   sent {report['sent']}  received {report['received']}  rejected {report['rejected']}  "
        f"dropped {report['dropped']}  late {report['late']}",
        f"{sender} send jitter ms  p50 {ms(jit['p50'])}  max {ms(jit['max'])}",
    ]
    return "\n".join(lines)


def format_tracked(tracked: dict[str, Any]) -> str:
    """The ``tracked`` section as text: the filtered poses' accuracy table (as `eval --track` prints
    it), then raw against tracked jitter, lag and NEES, gated-out measurements and tracking share."""
    from flightpose.measure.eval_report import format_table, temporal_rows

    lines = ["tracked (the service's pose filter, serve --track):"]
    if "n_per_bin" in tracked:
        lines.append(format_table(tracked))
    lines += temporal_rows(tracked["raw"], tracked)
    lines.append(
        f"gated out {tracked['gated_out']}, in tracking mode {tracked['tracking_pct']:.1f} % of "
        f"{tracked['n_messages']} pose messages; {tracked['n_sequences']} sequences"
    )
    return "\n".join(lines)


def plot_report(report: dict[str, Any], path: str | Path) -> Path:
    """Latency per frame (dropped frames marked) and ADD/d against the true range."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["frames"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), dpi=110)
    seq = [r["seq"] for r in rows if r["latency_ms"] is not None]
    a1.plot(
        seq,
        [r["latency_ms"] for r in rows if r["latency_ms"] is not None],
        ".-",
        lw=0.8,
        label="capture→pose",
    )
    dropped = [r["seq"] for r in rows if r["status"] == "dropped"]
    if dropped:
        a1.plot(dropped, [0] * len(dropped), "rx", label=f"dropped ({len(dropped)})")
    a1.set_xlabel("replay frame")
    a1.set_ylabel("latency (ms)")
    a1.legend(fontsize=8)
    acc = report.get("accuracy")
    if acc:
        d = acc["diameter_mm"]
        x = [r["depth_mm"] / d for r in rows if "add_mm" in r]
        y = [np.nan if r["add_mm"] is None else r["add_mm"] / d for r in rows if "add_mm" in r]
        a2.semilogy(x, y, "o", ms=3)
        a2.axhline(0.1, color="0.4", ls="--", lw=1, label="0.1 d")
        a2.set_xlabel("true range (diameters)")
        a2.set_ylabel("ADD / d")
        a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


# ---- the command --------------------------------------------------------------------------------


def replay(
    frames: Iterable[Frame],
    target: Target | None,
    to: str,
    poses: str,
    *,
    rate: float = 1.0,
    lockstep: bool = False,
    loop: bool = False,
    duration_s: float | None = None,
    max_sends: int | None = None,
    connect_timeout_s: float = 5.0,
    answer_timeout_s: float = 10.0,
    drain_s: float = 2.0,
    on_answer=None,
    stop=None,
    context: zmq.Context | None = None,
) -> dict[str, Any]:
    """Connect to a running service, replay, and return the report (``build_report``)."""
    ctx = context or zmq.Context.instance()
    sub = connect_poses(ctx, poses, connect_timeout_s)
    try:
        with CameraLink(to, ctx) as link:
            if not link.wait_for_subscriber(connect_timeout_s):
                raise ConnectionError(
                    f"no service subscribed to frames on {link.endpoint} within {connect_timeout_s:g} s"
                )
            run = run_replay(
                frames,
                link,
                sub,
                rate,
                lockstep,
                loop,
                max_sends,
                duration_s,
                answer_timeout_s,
                drain_s,
                on_answer,
                stop,
            )
    finally:
        sub.close(linger=0)
    return build_report(run, target)


class OverlayCollector:
    """An ``on_answer`` hook that keeps each answered frame and its message for ``write_overlays``,
    calling ``then`` (another hook, e.g. the demo's live line) after."""

    def __init__(self, then=None):
        self.then = then
        self.shots: list[tuple[Frame, dict[str, Any]]] = []

    def __call__(self, send, frame, msg, recv_ns) -> None:
        self.shots.append((frame, msg))
        if self.then is not None:
            self.then(send, frame, msg, recv_ns)


def write_overlays(
    answered: list[tuple[Frame, dict[str, Any]]], target: Target | None, directory, count: int = 24
) -> list[Path]:
    """``replay --overlay`` / ``demo --overlay``: ``count`` answered frames (spread over the true
    depths, or the estimated ones without truth) pictured with the service's box and the true one
    (``flightpose.measure.overlay``); the paths written. Needs the target's mesh (a recording with a target)."""
    from flightpose.measure import metrics, overlay

    if target is None:
        raise ValueError("--overlay: the recording carries no target mesh to draw")
    corners = overlay.box_corners(target.vertices_mm)
    pts = metrics.sample_vertices(target.vertices_mm, 1000, 0)
    d = target.diameter_mm
    rows = []
    for frame, msg in answered:
        try:
            header = P.FrameHeader.model_validate(frame.header)
            image = np.array(decode_pixels(header, frame.pixels, modes=("colour", "mono")))
        except (ValueError, P.ProtocolError):
            continue  # a bad-input frame has no picture
        pose = pose_from_message(msg)
        truth = frame.truth
        t = truth.t_mm if truth is not None else pose.t if pose is not None else None
        rows.append((frame, msg, image, pose, float(t[2]) if t is not None else float("nan")))
    shots = []
    for i in overlay.pick([r[4] for r in rows], count):
        frame, msg, image, pose, depth = rows[i]
        truth = frame.truth
        errors = None
        if truth is not None:
            errors = {
                **_errors(pose, frame, pts),
                "range_err": overlay.range_error(pose.t if pose else None, truth.t_mm),
            }
        good = None if not errors or errors.get("add_mm") is None else errors["add_mm"] < 0.1 * d
        shots.append(
            overlay.Shot(
                image=image,
                K=frame.intrinsics,
                estimate=(pose.R, pose.t) if pose is not None else None,
                truth=(truth.R, truth.t_mm) if truth is not None else None,
                lines=overlay.error_lines(msg.get("status", "?"), msg.get("pose_from") or "", errors, d),
                depth_mm=depth,
                name=f"frame_{msg.get('frame_id')}",
                good=good,
            )
        )
    return overlay.write(directory, shots, corners, d)


def add_overlay_arguments(p: argparse.ArgumentParser) -> None:
    """``--overlay DIR`` and ``--overlay-count N``, as replay and demo take them."""
    from flightpose.measure import overlay

    overlay.add_arguments(p, "the service's box")


def print_overlays(answered, target, directory, count) -> None:
    """Write the overlays and say where (``write_overlays``)."""
    written = write_overlays(answered, target, directory, count)
    print(f"overlay: {len(written) - 1} frames and {written[-1]}" if written else "overlay: no frames")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="flightpose replay",
        description="Replay a recording into `flightpose serve` and report accuracy and latency.",
    )
    p.add_argument("recording", help="REC.mcap (flightpose record / bop2mcap)")
    p.add_argument(
        "--to",
        default="tcp://127.0.0.1:5555",
        help="the service's frame endpoint: connect, or '@…' to bind (default: %(default)s)",
    )
    p.add_argument(
        "--poses", default="tcp://127.0.0.1:5556", help="the service's PUB endpoint (default: %(default)s)"
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument(
        "--rate", type=float, default=1.0, help="time scale R: 2 plays twice as fast (default: %(default)s)"
    )
    mode.add_argument("--lockstep", action="store_true", help="next frame when the last one's pose is in")
    p.add_argument("--loop", action="store_true", help="start over at the end (until --duration or Ctrl-C)")
    p.add_argument(
        "--duration", type=float, help="stop sending after S seconds (default: at the recording's end)"
    )
    p.add_argument(
        "--answer-timeout",
        type=float,
        default=10.0,
        help="lock-step: seconds to wait per pose (default: %(default)s)",
    )
    p.add_argument("--json", metavar="OUT", help="write the report (with per-frame rows) as JSON")
    p.add_argument("--plot", metavar="PNG", help="plot latency per frame and ADD against range")
    add_overlay_arguments(p)
    return p


def _open_recording(args: argparse.Namespace) -> tuple[Recording, list[Frame]] | None:
    """The recording and its frames; None (having said why on stderr) when it cannot be replayed."""
    try:
        rec = Recording(args.recording)
        frames = list(rec.frames())
    except RecordingError as exc:
        print(f"flightpose replay: error: {exc}", file=sys.stderr)
        return None
    if not frames:
        print(f"flightpose replay: error: {args.recording}: no frames on /camera/frames", file=sys.stderr)
        return None
    if args.overlay and rec.target is None:
        print(
            f"flightpose replay: error: --overlay: {args.recording} carries no target mesh", file=sys.stderr
        )
        return None
    return rec, frames


def _replay_until_signalled(args: argparse.Namespace, rec: Recording, frames: list[Frame], collector):
    """``replay`` with the arguments, stopping cleanly on SIGINT / SIGTERM; the report."""
    stopping: list[int] = []
    previous = {s: signal.signal(s, lambda *_: stopping.append(1)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return replay(
            frames,
            rec.target,
            args.to,
            args.poses,
            rate=args.rate,
            lockstep=args.lockstep,
            loop=args.loop,
            duration_s=args.duration,
            answer_timeout_s=args.answer_timeout,
            on_answer=collector,
            stop=lambda: bool(stopping),
        )
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    opened = _open_recording(args)
    if opened is None:
        return 2
    rec, frames = opened
    collector = OverlayCollector() if args.overlay else None
    try:
        report = _replay_until_signalled(args, rec, frames, collector)
    except (ConnectionError, ValueError) as exc:
        print(f"flightpose replay: error: {exc}", file=sys.stderr)
        return 2
    print(format_report(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=float))
        print(f"json: {args.json}")
    if args.plot:
        print(f"plot: {plot_report(report, args.plot)}")
    if collector is not None:
        print_overlays(collector.shots, rec.target, args.overlay, args.overlay_count)
    return 0


if __name__ == "__main__":
    sys.exit(main())
