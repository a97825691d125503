"""``flightpose demo``: the whole system in one command, no argument needed.

Starts ``flightpose serve`` (a subprocess, as on the flight computer) with models/cube.onnx on
loopback ports, points the simulated camera at it on the scripted approach (10 d → 1 d, d the
target's diameter, 178.5 mm for SwissCube; the Earth in view, the SwissCube camera at 1024², ``--size
512`` half of it; each frame rendered live as the camera takes it), prints one line a second (frame,
true range, pose error, latency), stops the service with SIGTERM, and ends with the report: the
`flightpose eval` accuracy table for the frames served and the latency / drop counters. A camera other
than the one the artifact is made for (``--size``) is followed by the same approach at 1024² through a
fresh service, and the two cameras' ADD-0.1d side by side. The service's log lives in a temporary
directory removed at the end (its last lines are printed if the service fails); ``--log PATH`` keeps
it.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

DEFAULT_MODEL = "models/cube.onnx"


def _serve_command(model: str, threads: int) -> list[str]:
    """`flightpose serve` on ephemeral loopback ports, reporting its health every second."""
    return [
        sys.executable,
        "-m",
        "flightpose.cli",
        "serve",
        "--model",
        model,
        "--threads",
        str(threads),
        "--frames",
        "tcp://127.0.0.1:*",
        "--out",
        "tcp://127.0.0.1:*",
        "--health-period",
        "1",
    ]


def _pump_log(proc: subprocess.Popen, log, endpoints: list[str], ready: threading.Event) -> None:
    """The service's stderr, into the log file; the ENDPOINTS line tells where it listens (``endpoints``
    becomes [frames, out], or ["error", text] on a critical record; ``ready`` is set then, or at EOF)."""
    for line in proc.stderr:
        log.write(line)
        log.flush()
        if not ready.is_set():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if rec.get("event") == "ENDPOINTS":
                endpoints[:] = [rec["frames"], rec["out"]]
                ready.set()
            elif rec.get("level") == "critical":
                endpoints[:] = ["error", rec.get("text", "")]
                ready.set()
    log.close()
    ready.set()


def start_service(
    model: str, threads: int, log_path: Path, timeout_s: float = 60.0
) -> tuple[subprocess.Popen, str, str]:
    """`flightpose serve` on ephemeral loopback ports; returns (process, frames endpoint, out endpoint)
    once it logs its ENDPOINTS line. Its structured log goes to ``log_path``."""
    proc = subprocess.Popen(
        _serve_command(model, threads),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        bufsize=1,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    log = open(log_path, "w")
    endpoints: list[str] = []
    ready = threading.Event()
    threading.Thread(
        target=_pump_log, args=(proc, log, endpoints, ready), name="serve-log", daemon=True
    ).start()
    deadline = time.monotonic() + timeout_s
    while not ready.wait(0.1):
        if proc.poll() is not None or time.monotonic() > deadline:
            break
    if len(endpoints) != 2 or endpoints[0] == "error":
        reason = endpoints[1] if endpoints else f"no ENDPOINTS line within {timeout_s:g} s"
        stop_service(proc)
        raise RuntimeError(f"the service did not start: {reason}")
    return proc, endpoints[0], endpoints[1]


def stop_service(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


class LiveLine:
    """One status line a second: frame, true range, pose error, latency, drops so far."""

    def __init__(self, n_frames: int, target, period_s: float = 1.0):
        from flightpose.measure import metrics

        self.n, self.target, self.period = n_frames, target, period_s
        self.pts = metrics.sample_vertices(target.vertices_mm, 1000, 0)
        self.last = 0.0
        self.answered = 0

    def __call__(self, send, frame, msg, recv_ns) -> None:
        from flightpose.measure import metrics
        from sim_link.replay import pose_from_message

        self.answered += 1
        now = time.monotonic()
        if now - self.last < self.period and send.seq != self.n - 1:
            return
        self.last = now
        truth = frame.truth
        d = self.target.diameter_mm
        pose = pose_from_message(msg)
        if pose is None:
            err = f"{msg.get('status', '?'):<16}"
        else:
            add_d = metrics.add(pose[0], pose[1], truth.R, truth.t_mm, self.pts) / d
            rot = metrics.rotation_error_deg(pose[0], truth.R)
            err = f"ADD {add_d:5.3f} d rot {rot:5.1f}°"
        latency = (recv_ns - send.scheduled_ns) / 1e6
        dropped = send.seq + 1 - self.answered
        print(
            f"frame {send.seq + 1:4d}/{self.n}  range {truth.t_mm[2] / d:5.2f} d  {err}  "
            f"latency {latency:6.1f} ms  dropped {dropped}",
            flush=True,
        )


def main(argv: list[str] | None = None) -> int:
    from sim_link.camera_link import DEMO_SIZE

    p = argparse.ArgumentParser(prog="flightpose demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=DEFAULT_MODEL, help="the ONNX artifact (default: %(default)s)")
    p.add_argument("--frames", type=int, default=60, help="frames of the approach (default: %(default)s)")
    p.add_argument("--rate", type=float, default=5.0, help="camera frame rate, Hz (default: %(default)s)")
    p.add_argument("--threads", type=int, default=2, help="service compute threads (default: %(default)s)")
    p.add_argument(
        "--size",
        type=int,
        default=DEMO_SIZE,
        help="the camera: SwissCube's optics (100° diagonal field of view) at SIZE² pixels; the artifact is made "
        "for 1024², a smaller sensor sees the far target in fewer pixels (default: %(default)s)",
    )
    p.add_argument(
        "--encoding",
        choices=("bgr8", "jpeg"),
        default="bgr8",
        help="camera pixel encoding (default: %(default)s)",
    )
    p.add_argument("--json", metavar="OUT", help="write the report as JSON")
    p.add_argument(
        "--log", metavar="PATH", help="keep the service's JSON-lines log there (default: not kept)"
    )
    from sim_link.replay import add_overlay_arguments

    add_overlay_arguments(p)
    args = p.parse_args(argv)
    if not Path(args.model).is_file():
        print(
            f"flightpose demo: error: model {args.model} not found; build the shipped model first "
            f"(README) or pass --model M",
            file=sys.stderr,
        )
        return 2
    if args.frames < 1 or not args.rate > 0:
        print("flightpose demo: error: --frames must be ≥ 1 and --rate > 0", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="flightpose-demo-") as tmp:
        log_path = Path(args.log) if args.log else Path(tmp) / "serve.log"
        return _run(args, log_path, keep_log=bool(args.log))


def _log_tail(path: Path, n: int = 15) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-n:])


def _run(args, log_path: Path, keep_log: bool) -> int:
    from sim_link.camera_link import DEMO_SIZE, approach_target
    from sim_link.replay import format_report, print_overlays

    got = _served_approach(args, args.size, log_path, keep_log, live_lines=True)
    if isinstance(got, int):
        return got
    report, code, collector = got
    print()
    print(format_report(report, source=f"live-rendered camera at {args.rate:g} Hz"))
    print(f"service exit code {code}" + (f"; its log: {log_path}" if keep_log else ""))
    if args.size != DEMO_SIZE and report.get("accuracy"):
        # beside it, what the artifact's own camera makes of the same approach
        print(
            f"\nthe same approach through the camera the artifact is made for ({DEMO_SIZE}²), for comparison:"
        )
        ref_log = log_path.with_name(f"{log_path.stem}_{DEMO_SIZE}{log_path.suffix}")
        ref = _served_approach(args, DEMO_SIZE, ref_log, keep_log, live_lines=False)
        if isinstance(ref, int):
            return ref
        print(side_by_side(report["accuracy"], ref[0].get("accuracy") or {}, args.size, DEMO_SIZE))
        report["native_camera"] = {"size": DEMO_SIZE, "accuracy": ref[0].get("accuracy")}
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=float))
        print(f"json: {args.json}")
    if args.overlay:
        print_overlays(collector.shots, approach_target(), args.overlay, args.overlay_count)
    return 0


def side_by_side(accuracy: dict, native: dict, size: int, native_size: int) -> str:
    """ADD-0.1d per depth bin of the demo's camera beside the artifact's own, on the same approach."""
    from flightpose.core.tables import markdown_table

    bins = ("near", "medium", "far", "all")

    def row(name: str, acc: dict) -> list[str]:
        add = acc.get("add_0.1d") or {}
        return [name, *("–" if add.get(b) is None else f"{add[b]:.1f}" for b in bins)]

    rows = [row(f"{size}² (this run)", accuracy), row(f"{native_size}²", native)]
    return markdown_table(("camera, ADD-0.1d %", *bins), rows)


def _served_approach(args, size: int, log_path: Path, keep_log: bool, live_lines: bool):
    """The scripted approach at ``size``² rendered live into a fresh ``flightpose serve``: (the replay's
    report, the service's exit code, the answered frames) or 2 where the service or the link failed;
    ``live_lines``: one line a second as the frames are answered."""
    from sim_link.camera_link import approach_frames, approach_target
    from sim_link.replay import OverlayCollector, replay

    print(
        f"flightpose demo: starting `flightpose serve --model {args.model} --threads {args.threads}`"
        + (f" (log {log_path})" if keep_log else ""),
        flush=True,
    )
    try:
        proc, frames_ep, out_ep = start_service(args.model, args.threads, log_path)
    except RuntimeError as exc:
        print(f"flightpose demo: error: {exc}\n{_log_tail(log_path)}", file=sys.stderr)
        return 2
    try:
        print(f"service up: frames in on {frames_ep}, poses out on {out_ep}", flush=True)
        target = approach_target()
        print(
            f"camera: {args.frames} frames rendered live, as the camera takes them, on a scripted approach "
            f"from 10 d to 1 d (d = the target's diameter, {target.diameter_mm:.1f} mm), "
            f"the SwissCube camera at {size}x{size}, {args.encoding} at {args.rate:g} Hz"
            + ("; one line a second:" if live_lines else ""),
            flush=True,
        )
        frames = approach_frames(args.frames, args.rate, size=size, encoding=args.encoding)
        collector = OverlayCollector(LiveLine(args.frames, target) if live_lines else None)
        first = next(frames)  # the renderer's first frame builds its caches: not on the camera's clock
        report = replay(
            itertools.chain([first], frames),
            target,
            frames_ep,
            out_ep,
            rate=1.0,
            on_answer=collector,
            connect_timeout_s=10.0,
        )
    except (ConnectionError, RuntimeError) as exc:
        print(f"flightpose demo: error: {exc}\n{_log_tail(log_path)}", file=sys.stderr)
        return 2
    finally:
        code = stop_service(proc)
    if report.get("accuracy"):
        report["accuracy"]["split"] = "the live-rendered approach"
    return report, code, collector


if __name__ == "__main__":
    raise SystemExit(main())
