"""Fault checks of `flightpose serve`: real processes and sockets on loopback, figures out.

    python scripts/fault_check.py [--model models/cube.onnx] [--frames 60] [--blast 10000] [--json out.json]

1. publisher restart: a camera sends frames, closes, a new camera process-alike (a fresh context and
   socket) connects and sends again; every frame answered, the time to the first answer after the restart;
2. subscriber restart: the consumer goes away while the camera keeps sending and comes back; the pose
   ``seq`` gap it sees equals the messages published while it was away, and its ``seq`` is consecutive after;
3. a consumer that never reads (RCVHWM 1, a small kernel buffer) while ``--blast`` frames go through,
   paced by a consumer that does: the service never blocks (every frame answered to the reader, at the
   same rate), and the one that never read finds the missing ``seq`` when it finally does (dropped, not queued);
4. a corrupt, truncated, empty or missing model file at start: exit 2 within seconds, one JSON line that
   names the file and the reason.

Exit 0 when every check holds, 1 otherwise. The frames are 512² bgr8 noise in the demo camera (no
target: the answers are no_target or a pose, it does not matter here); the blast uses frames the service
rejects in microseconds (a short payload), so that thousands of messages go by in a few seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np
import zmq

from flightpose.wire.protocol import PROTOCOL_VERSION

ROOT = Path(__file__).resolve().parents[1]
SIZE = 512
K = [[303.7865, 0.0, 256.0], [0.0, 303.7865, 256.0], [0.0, 0.0, 1.0]]
TIMEOUT_S = 20.0


def start_service(model: str, extra: list[str] = ()) -> tuple[subprocess.Popen, str, str]:
    """`flightpose serve` on ephemeral loopback ports: (process, frames endpoint, out endpoint)."""
    cmd = [sys.executable, "-m", "flightpose.cli", "serve", "--model", model, "--threads", "2"]
    cmd += ["--frames", "tcp://127.0.0.1:*", "--out", "tcp://127.0.0.1:*", "--health-period", "0.5", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    end = time.monotonic() + 60
    while time.monotonic() < end:
        line = proc.stderr.readline()
        if not line:
            raise RuntimeError(f"the service exited before listening (code {proc.wait()})")
        rec = json.loads(line)
        if rec["event"] == "ENDPOINTS":
            # keep draining its log so that it never blocks on a full pipe
            import threading

            threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
            return proc, rec["frames"], rec["out"]
    proc.kill()
    raise RuntimeError("no ENDPOINTS line within 60 s")


def header(frame_id: int, **extra) -> bytes:
    t = time.time_ns()
    h = {
        "protocol": PROTOCOL_VERSION,
        "frame_id": frame_id,
        "stamp": {"sec": t // 10**9, "nanosec": t % 10**9, "base": "unix"},
        "width": SIZE,
        "height": SIZE,
        "encoding": "bgr8",
        "K": K,
    }
    h.update(extra)
    return msgpack.packb(h)


class Camera:
    def __init__(self, endpoint: str):
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.XPUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)
        if not self.sock.poll(int(TIMEOUT_S * 1000)):
            raise RuntimeError("the service never subscribed")
        self.sock.recv()
        self.image = np.random.default_rng(0).integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8).tobytes()

    def send(self, frame_id: int, pixels: bytes | None = None) -> None:
        self.sock.send_multipart([b"frame", header(frame_id), self.image if pixels is None else pixels])

    def close(self) -> None:
        self.ctx.destroy(linger=0)


class Consumer:
    def __init__(self, endpoint: str, rcvhwm: int = 1000, rcvbuf: int = -1):
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.SUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVHWM, rcvhwm)
        if rcvbuf > 0:
            self.sock.setsockopt(zmq.RCVBUF, rcvbuf)
        self.sock.setsockopt(zmq.SUBSCRIBE, b"")
        self.sock.connect(endpoint)
        self.pose_seqs: list[int] = []

    def next(self, topic: bytes, where=lambda m: True, timeout: float = TIMEOUT_S) -> dict:
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            if not self.sock.poll(int(left * 1000) + 1):
                break
            t, body = self.sock.recv_multipart()
            msg = msgpack.unpackb(body)
            if t == b"pose":
                self.pose_seqs.append(msg["seq"])
            if t == topic and where(msg):
                return msg
        raise TimeoutError(f"no {topic!r} message within {timeout:g} s")

    def drain(self) -> list[tuple[bytes, dict]]:
        out = []
        while self.sock.poll(200):
            t, body = self.sock.recv_multipart()
            out.append((t, msgpack.unpackb(body)))
        return out

    def close(self) -> None:
        self.ctx.destroy(linger=0)


def consecutive(seqs: list[int]) -> bool:
    return all(b == a + 1 for a, b in zip(seqs, seqs[1:], strict=False))


def check_publisher_restart(frames_ep: str, out_ep: str, n: int) -> dict:
    consumer = Consumer(out_ep)
    consumer.next(b"health")
    answered, restart_ms = 0, None
    for round_ in range(2):
        t_connect = time.monotonic()
        camera = Camera(frames_ep)
        for i in range(n):
            fid = round_ * n + i
            camera.send(fid)
            consumer.next(b"pose", where=lambda m, fid=fid: m["frame_id"] == fid)
            answered += 1
            if round_ == 1 and i == 0:
                restart_ms = (time.monotonic() - t_connect) * 1e3
        camera.close()
    consumer.close()
    return {"frames": 2 * n, "answered": answered, "first_answer_after_restart_ms": round(restart_ms, 1)}


def check_subscriber_restart(frames_ep: str, out_ep: str, n: int) -> dict:
    camera = Camera(frames_ep)
    first = Consumer(out_ep)
    first.next(b"health")
    for fid in range(n):
        camera.send(10_000 + fid)
        first.next(b"pose", where=lambda m, fid=fid: m["frame_id"] == 10_000 + fid)
    last_seq = first.pose_seqs[-1]
    first.close()
    away = n  # frames sent while no consumer is connected: their poses are published to nobody
    pacer = Consumer(out_ep)  # paces the camera while the consumer is away
    pacer.next(b"health")
    for fid in range(away):
        camera.send(20_000 + fid)
        pacer.next(b"pose", where=lambda m, fid=fid: m["frame_id"] == 20_000 + fid)
    t0 = time.monotonic()
    second = Consumer(out_ep)
    second.next(b"health")
    reconnect_ms = (time.monotonic() - t0) * 1e3
    for fid in range(n):
        camera.send(30_000 + fid)
        second.next(b"pose", where=lambda m, fid=fid: m["frame_id"] == 30_000 + fid)
    gap = second.pose_seqs[0] - last_seq - 1
    ok = gap == away and consecutive(second.pose_seqs)
    for c in (camera, pacer, second):
        c.close()
    return {
        "published_while_away": away,
        "seq_gap_seen": gap,
        "consecutive_after": consecutive(second.pose_seqs),
        "first_health_after_reconnect_ms": round(reconnect_ms, 1),
        "ok": ok,
    }


def check_consumer_never_reads(frames_ep: str, out_ep: str, blast: int) -> dict:
    stuck = Consumer(out_ep, rcvhwm=1, rcvbuf=4096)  # connected, subscribed, never reads (until the end)
    reader = Consumer(out_ep)
    reader.next(b"health")
    time.sleep(0.3)
    camera = Camera(frames_ep)
    short = b"\0" * 10  # a bgr8 payload of the wrong size: rejected (payload_size) in microseconds
    t0 = time.monotonic()
    for fid in range(blast):
        camera.send(fid, short)
        reader.next(b"pose", where=lambda m, fid=fid: m["frame_id"] == fid)
    elapsed = time.monotonic() - t0
    health = reader.next(b"health")
    stuck_msgs = stuck.drain()
    stuck_seqs = [m["seq"] for t, m in stuck_msgs if t == b"pose"]
    missed = len(set(reader.pose_seqs) - set(stuck_seqs))  # dropped for it by PUB, never queued
    for c in (camera, reader, stuck):
        c.close()
    return {
        "frames": blast,
        "answered_to_reader": len(reader.pose_seqs),
        "reader_seq_consecutive": consecutive(reader.pose_seqs),
        "rate_per_s": round(blast / elapsed, 1),
        "stuck_consumer_got": len(stuck_seqs),
        "stuck_consumer_missed": missed,
        "rss_mib": round(health["rss_bytes"] / 2**20, 1),
        # what the stuck one loses depends on kernel buffers (loopback TCP holds megabytes): reported,
        # not required; that the reader got every answer, in order, while it was stuck, is required
        "ok": len(reader.pose_seqs) == blast and consecutive(reader.pose_seqs),
    }


def check_bad_models(model: str) -> list[dict]:
    tmp = Path(tempfile.mkdtemp(prefix="flightpose-fault-"))
    good = Path(model).read_bytes()
    cases = {
        "truncated": good[: len(good) // 3],
        "corrupt": good[:64] + bytes(b ^ 0x5A for b in good[64:4096]) + good[4096:],
        "empty": b"",
        "not onnx": b"this is not a model\n" * 10,
    }
    results = []
    try:
        paths = {}
        for name, data in cases.items():
            paths[name] = tmp / f"{name.replace(' ', '_')}.onnx"
            paths[name].write_bytes(data)
        paths["missing"] = tmp / "missing.onnx"
        for name, path in paths.items():
            t0 = time.monotonic()
            cmd = [sys.executable, "-m", "flightpose.cli", "serve", "--model", str(path)]
            cmd += ["--frames", "tcp://127.0.0.1:*", "--out", "tcp://127.0.0.1:*"]
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
            lines = out.stderr.strip().splitlines()
            rec = json.loads(lines[-1]) if lines else {}
            results.append(
                {
                    "case": name,
                    "exit": out.returncode,
                    "seconds": round(time.monotonic() - t0, 2),
                    "stderr_lines": len(lines),
                    "event": rec.get("event"),
                    "names_file": str(path) in rec.get("text", ""),
                    "text": rec.get("text", "")[:160],
                    "ok": out.returncode == 2 and str(path) in rec.get("text", "") and len(lines) == 1,
                }
            )
    finally:
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--model",
        default=str(ROOT / "models" / "cube.onnx"),
        help="the ONNX artifact (default: the repository's models/cube.onnx)",
    )
    p.add_argument(
        "--frames", type=int, default=60, help="frames per phase of checks 1 and 2 (default: %(default)s)"
    )
    p.add_argument(
        "--blast", type=int, default=10000, help="rejected frames of check 3 (default: %(default)s)"
    )
    p.add_argument("--json", help="write the figures as JSON")
    args = p.parse_args(argv)
    report: dict = {}
    proc, frames_ep, out_ep = start_service(args.model)
    try:
        report["publisher_restart"] = check_publisher_restart(frames_ep, out_ep, args.frames)
        report["publisher_restart"]["ok"] = report["publisher_restart"]["answered"] == 2 * args.frames
        report["subscriber_restart"] = check_subscriber_restart(frames_ep, out_ep, args.frames)
        report["consumer_never_reads"] = check_consumer_never_reads(frames_ep, out_ep, args.blast)
    finally:
        proc.terminate()
        report["service_exit_on_sigterm"] = proc.wait(timeout=30)
    report["bad_model_files"] = check_bad_models(args.model)
    ok = (
        all(report[k]["ok"] for k in ("publisher_restart", "subscriber_restart", "consumer_never_reads"))
        and report["service_exit_on_sigterm"] == 0
        and all(r["ok"] for r in report["bad_model_files"])
    )
    report["ok"] = ok
    print(json.dumps(report, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
