"""The simulated flight camera: frames of the frame protocol (docs/protocol.md) on a ZeroMQ PUB socket.

Two sources: the live renderer on a scripted approach (``approach_frames``: the simulator's
``scene.approach_sequence``, the range closing from 10 d to 1 d) or a recording (``sim_link.recording``). Every
frame carries the capture stamp of the camera's timeline and, where the source knows it, the ground
truth (``gt_R``, ``gt_t_m``). Frames go out at the source's own timing scaled by a rate, by the
rosbag2 rule (``target = start + (t - t0) / rate`` on the monotonic clock, ``schedule``), which
``sim_link.replay`` sends by as well.

The link sends with an XPUB socket, which speaks PUB to subscribers and, unlike PUB, tells the sender
when a subscriber has joined: the first frame is not lost to the slow-joiner race.
Endpoints: ``tcp://host:port`` connects (to ``flightpose serve``'s bound frame socket);
``@tcp://*:port`` binds (then the service runs with ``--frames '>tcp://…'`` and ``flightpose record
--connect`` can listen in as well).

    python -m sim_link.camera_link --to tcp://127.0.0.1:5555 --frames 60 --rate 5
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterable, Iterator

import numpy as np
import zmq

from flightpose.wire import protocol as P
from sim_link.recording import Frame, Target, Truth, header_map

NS = 1_000_000_000

#: The demo camera's side: the SwissCube sensor (100° diagonal field of view) at the resolution the artifact is
#: made and calibrated for (``flightpose demo --size 512``: half of it, the WDR internal camera at 4×, so the far
#: target in half the pixels)
DEMO_SIZE = 1024


def approach_frames(
    n: int = 60,
    rate_hz: float = 5.0,
    size: int = DEMO_SIZE,
    encoding: str = "bgr8",
    seed: int = 0,
    t0_ns: int | None = None,
) -> Iterator[Frame]:
    """Frames rendered live (``sim_link.scene.render_frame``) along ``scene.approach_sequence``: the
    range closes from 10 d to 1 d with the Earth in view; ``1/rate_hz`` apart on the sim timeline, as
    raw ``bgr8`` (a flight camera) or ``jpeg``; each with its ground truth."""
    import cv2

    from sim_link.scene import SceneConfig, approach_sequence, render_frame
    from sim_link.target import OBJ_ID, build_swisscube

    if not rate_hz > 0:
        raise ValueError(f"rate: expected > 0, found {rate_hz}")
    config = SceneConfig().with_size(size)
    model = build_swisscube()
    period = int(round(1e9 / rate_hz))
    t0 = time.time_ns() if t0_ns is None else t0_ns
    for i, state in enumerate(approach_sequence(n, seed=seed, config=config)):
        frame = render_frame(state, config, model)
        if encoding == "jpeg":
            ok, buf = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, 92])
            pixels, enc = buf.tobytes(), P.Encoding.jpeg
        else:
            pixels, enc = np.ascontiguousarray(frame.image).tobytes(), P.Encoding.bgr8
        stamp = t0 + i * period
        R, t = np.asarray(frame.R, np.float64), np.asarray(frame.t_mm, np.float64)
        header = P.FrameHeader(
            protocol=P.PROTOCOL_VERSION,
            frame_id=i,
            stamp=P.Stamp.from_ns(stamp, P.TimeBase.sim),
            width=size,
            height=size,
            encoding=enc,
            K=np.asarray(frame.K, np.float64).tolist(),
            gt_R=R.tolist(),
            gt_t_m=(t * 1e-3).tolist(),
        )
        yield Frame(stamp, header_map(header), pixels, Truth(R, t, OBJ_ID, f"approach/{i:06d}", 0))


def approach_target() -> Target:
    """The target the approach shows (its mesh scores ADD in the replay report)."""
    from sim_link.target import OBJ_ID, build_swisscube

    model = build_swisscube()
    return Target("swisscube", OBJ_ID, model.diameter, np.asarray(model.vertices, np.float64))


# ---- the publisher ------------------------------------------------------------------------------


def schedule(
    frames: Iterable[Frame], rate: float = 1.0, loop: bool = False, start_ns: int | None = None
) -> Iterator[tuple[int, Frame, int]]:
    """(replay sequence number, frame, target send time on ``time.monotonic_ns``) by the rosbag2 rule
    target = start + (t - t0) / rate; with ``loop``, each pass shifts t0 by the recording's length
    (plus one mean frame gap, so the last and first frames do not coincide)."""
    if not rate > 0:
        raise ValueError(f"rate: expected > 0, found {rate}")
    frames = iter(frames)
    cache: list[Frame] = []
    start = time.monotonic_ns() if start_ns is None else start_ns
    seq, offset, t0 = 0, 0, None
    source: Iterable[Frame] = frames
    while True:
        for f in source:
            if t0 is None:
                t0 = f.t_ns
            if loop and source is frames:
                cache.append(f)
            yield seq, f, start + int((f.t_ns - t0 + offset) / rate)
            seq += 1
        if not loop or not cache:
            return
        span = cache[-1].t_ns - cache[0].t_ns
        offset += span + (span // (len(cache) - 1) if len(cache) > 1 else NS)
        source = cache


class CameraLink:
    """The camera's frame socket. ``send(frame, frame_id)`` never blocks: a subscriber that does not
    keep up loses frames at its high-water mark (PUB semantics), as from a real camera."""

    def __init__(self, endpoint: str, context: zmq.Context | None = None, sndhwm: int = 8):
        self.ctx = context or zmq.Context.instance()
        self.sock = self.ctx.socket(zmq.XPUB)
        self.sock.setsockopt(zmq.SNDHWM, sndhwm)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.subscribers = 0
        if endpoint.startswith("@"):
            self.sock.bind(endpoint[1:])
            self.endpoint = self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        else:
            self.sock.connect(endpoint)
            self.endpoint = endpoint
        self.sent = 0

    def _read_subscriptions(self, timeout_ms: int) -> None:
        while self.sock.poll(timeout_ms, zmq.POLLIN):
            msg = self.sock.recv()
            if msg[:1] == b"\x01":
                self.subscribers += 1
            elif msg[:1] == b"\x00":
                self.subscribers = max(0, self.subscribers - 1)
            timeout_ms = 0

    def wait_for_subscriber(self, timeout_s: float = 5.0) -> bool:
        """True once a subscriber (the service) has joined, False after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while self.subscribers == 0 and (left := end - time.monotonic()) > 0:
            self._read_subscriptions(int(left * 1000) + 1)
        return self.subscribers > 0

    def send(self, frame: Frame, frame_id: int | None = None) -> None:
        self.sock.send_multipart(frame.wire(frame_id), copy=len(frame.pixels) < zmq.COPY_THRESHOLD)
        self.sent += 1

    def close(self) -> None:
        self.sock.close(linger=0)

    def __enter__(self) -> CameraLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def publish(
    link: CameraLink, frames, rate: float = 1.0, loop: bool = False, max_frames: int | None = None
) -> int:
    """Open-loop camera: each frame at ``start + (t - t0) / rate`` (monotonic clock); returns frames sent."""
    n = 0
    for seq, frame, target_ns in schedule(frames, rate, loop):
        if max_frames is not None and n >= max_frames:
            break
        delay = (target_ns - time.monotonic_ns()) / 1e9
        if delay > 0:
            time.sleep(delay)
        link.send(frame, seq)
        n += 1
    return n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="flightpose camera",
        description="A simulated flight camera publishing the frame protocol.",
    )
    p.add_argument(
        "--to",
        default="tcp://127.0.0.1:5555",
        help="frame endpoint: connect, to `flightpose serve`, or '@tcp://*:PORT' to bind (default: %(default)s)",
    )
    p.add_argument(
        "--from", dest="source", metavar="REC.mcap", help="publish a recording instead of rendering"
    )
    p.add_argument(
        "--frames", type=int, default=60, help="frames of the rendered approach (default: %(default)s)"
    )
    p.add_argument(
        "--rate",
        type=float,
        default=5.0,
        help="rendered: frames per second; recording: time scale R (default: %(default)s)",
    )
    p.add_argument(
        "--encoding",
        choices=("bgr8", "jpeg"),
        default="bgr8",
        help="rendered frames' encoding (default: %(default)s)",
    )
    p.add_argument("--loop", action="store_true", help="recording: start over at the end")
    args = p.parse_args(argv)
    with CameraLink(args.to) as link:
        if not link.wait_for_subscriber(10.0):
            print(f"flightpose camera: no subscriber on {link.endpoint} within 10 s", file=sys.stderr)
            return 1
        if args.source:
            from sim_link.recording import Recording

            n = publish(link, list(Recording(args.source).frames()), args.rate, args.loop)
        else:
            n = publish(link, approach_frames(args.frames, args.rate, encoding=args.encoding), 1.0)
    print(f"flightpose camera: {n} frames sent to {link.endpoint}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
