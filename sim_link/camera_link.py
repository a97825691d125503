"""The simulated flight camera: frames of the frame protocol (docs/protocol.md) on a ZeroMQ PUB socket.

Two sources: the live renderer on a scripted approach (``approach_frames``: the target tumbles
slowly while the range closes from 10 d to 1 d) or a recording (``sim_link.recording``). Every
frame carries the capture stamp of the camera's timeline and, where the source knows it, the ground
truth (``gt_R``, ``gt_t_m``). Frames go out at the source's own timing scaled by a rate, by the
rosbag2 rule (``target = start + (t - t0) / rate`` on the monotonic clock), with ``sim_link.replay``.

The link sends with an XPUB socket, which speaks PUB to subscribers and, unlike PUB, tells the sender
when a subscriber has joined: the first frame is not lost to the slow-joiner race.
Endpoints: ``tcp://host:port`` connects (to ``flightpose serve``'s bound frame socket);
``@tcp://*:port`` binds (then the service runs with ``--frames '>tcp://…'`` and ``flightpose record
--connect`` can listen in as well).

    python -m sim_link.camera_link --to tcp://127.0.0.1:5555 --frames 60 --rate 5
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import zmq

from flightpose import protocol as P
from flightpose.camera import SWISSCUBE_K_INT, SWISSCUBE_INTERNAL_SIZE
from sim_link.recording import Frame, Target, Truth, header_map

#: The demo camera: the SwissCube sensor at half resolution (512², fx 303.79 px, 100° diagonal FOV),
#: which is also the WDR internal camera, so the service's warp is the identity.
DEMO_K = np.asarray(SWISSCUBE_K_INT, np.float64)
DEMO_SIZE = tuple(SWISSCUBE_INTERNAL_SIZE)


# ---- the scripted approach ----------------------------------------------------------------------

def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def approach_trajectory(n: int, diameter_mm: float, start_d: float = 10.0, end_d: float = 1.0,
                        tumble_deg_per_frame: float = 3.0, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` poses (R, t_mm), model → camera: the range closes linearly from ``start_d`` to ``end_d``
    diameters, the target tumbles about a fixed random axis, and drifts around the optical axis by
    up to 8 % of the range (it stays in a 100° field of view at every range)."""
    if n < 1:
        raise ValueError(f"n: expected ≥ 1, found {n}")
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    R0 = _axis_angle(q[1:], 2 * math.acos(min(1.0, abs(q[0]) / np.linalg.norm(q))))
    axis = rng.normal(size=3)
    out = []
    for i in range(n):
        s = i / max(1, n - 1)
        z = (start_d + (end_d - start_d) * s) * diameter_mm
        R = _axis_angle(axis, math.radians(tumble_deg_per_frame * i)) @ R0
        t = np.array([0.08 * z * math.sin(2 * math.pi * s), 0.05 * z * math.cos(3 * math.pi * s), z])
        out.append((R, t))
    return out


# ---- the renderer (adapter) ---------------------------------------------------------------------

def render_image(model, R: np.ndarray, t_mm: np.ndarray, K: np.ndarray, size_wh: tuple[int, int],
                 exposure: float = 1.0, seed: int = 0) -> np.ndarray:
    """One BGR uint8 camera image of the target at (R, t): the simulator's per-frame renderer.

    Adapter: uses ``sim_link.synth.render_frame`` when the simulator provides one, else composes
    ``sim_link.render.render_target`` over a black sky with sensor noise and an sRGB tone curve.
    """
    try:
        from sim_link.synth import render_frame  # the simulator's own frame renderer, when present
    except ImportError:
        render_frame = None
    if render_frame is not None:
        return render_frame(model, R, t_mm, K, size_wh, seed=seed)
    from sim_link.render import Lights, render_target

    w, h = size_wh
    sun = np.array([0.4, -0.5, -0.77])
    lights = Lights(sun_dir=sun / np.linalg.norm(sun), sun_irradiance=np.array([2.6, 2.6, 2.6]),
                    earth_dir=np.array([0.0, 1.0, 0.0]), earth_irradiance=np.array([0.35, 0.3, 0.2]),
                    ambient=np.array([0.03, 0.03, 0.03]))
    layer = render_target(model, R, t_mm, K, w, h, lights)
    linear = np.zeros((h, w, 3), np.float32)
    x0, y0, x1, y1 = layer.box
    if x1 > x0 and y1 > y0:
        linear[y0:y1, x0:x1] = layer.color * exposure
    rng = np.random.default_rng(seed)
    img = np.power(np.clip(linear, 0.0, 1.0), 1 / 2.2) * 255.0 + rng.normal(0.0, 2.0, (h, w, 1)).astype(np.float32)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Approach:
    """A rendered approach: the frames and the target they show (for the replay's scoring)."""

    frames: list[Frame]
    target: Target


def approach_frames(n: int = 60, rate_hz: float = 5.0, K: np.ndarray = DEMO_K, size_wh=DEMO_SIZE,
                    encoding: str = "bgr8", start_d: float = 10.0, end_d: float = 1.0, seed: int = 0,
                    t0_ns: int | None = None) -> Iterator[Frame]:
    """Frames rendered live along ``approach_trajectory``, ``1/rate_hz`` apart on the sim timeline,
    as raw ``bgr8`` (a flight camera) or ``jpeg``; each with its ground truth."""
    import cv2

    from sim_link.target import OBJ_ID, build_swisscube

    model = build_swisscube()
    poses = approach_trajectory(n, model.diameter, start_d, end_d, seed=seed)
    period = int(round(1e9 / rate_hz))
    t0 = time.time_ns() if t0_ns is None else t0_ns
    w, h = size_wh
    for i, (R, t) in enumerate(poses):
        image = render_image(model, R, t, K, size_wh, seed=seed * 100_003 + i)
        if encoding == "jpeg":
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 92])
            pixels, enc = buf.tobytes(), P.Encoding.jpeg
        else:
            pixels, enc = image.tobytes(), P.Encoding.bgr8
        stamp = t0 + i * period
        header = P.FrameHeader(protocol=P.PROTOCOL_VERSION, frame_id=i, stamp=P.Stamp.from_ns(stamp, P.TimeBase.sim),
                               width=w, height=h, encoding=enc, K=np.asarray(K, np.float64).tolist(),
                               gt_R=R.tolist(), gt_t_m=(t * 1e-3).tolist())
        yield Frame(stamp, header_map(header), pixels, Truth(R, t, OBJ_ID, f"approach/{i:06d}", 0))


def approach_target() -> Target:
    from sim_link.target import OBJ_ID, build_swisscube

    model = build_swisscube()
    return Target("swisscube", OBJ_ID, model.diameter, np.asarray(model.vertices, np.float64))


# ---- the publisher ------------------------------------------------------------------------------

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


def publish(link: CameraLink, frames, rate: float = 1.0, loop: bool = False, max_frames: int | None = None) -> int:
    """Open-loop camera: each frame at ``start + (t - t0) / rate`` (monotonic clock); returns frames sent."""
    from sim_link.replay import schedule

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
    p = argparse.ArgumentParser(prog="python -m sim_link.camera_link",
                                description="A simulated flight camera publishing the frame protocol.")
    p.add_argument("--to", default="tcp://127.0.0.1:5555",
                   help="frame endpoint: connect (default, to `flightpose serve`), or '@tcp://*:PORT' to bind")
    p.add_argument("--from", dest="source", metavar="REC.mcap", help="publish a recording instead of rendering")
    p.add_argument("--frames", type=int, default=60, help="frames of the rendered approach [%(default)s]")
    p.add_argument("--rate", type=float, default=5.0,
                   help="rendered: frames per second; recording: time scale R [%(default)s]")
    p.add_argument("--encoding", choices=("bgr8", "jpeg"), default="bgr8", help="rendered frames' encoding")
    p.add_argument("--loop", action="store_true", help="start over at the end")
    args = p.parse_args(argv)
    with CameraLink(args.to) as link:
        if not link.wait_for_subscriber(10.0):
            print(f"camera_link: no subscriber on {link.endpoint} within 10 s", file=sys.stderr)
            return 1
        if args.source:
            from sim_link.recording import Recording

            n = publish(link, list(Recording(args.source).frames()), args.rate, args.loop)
        else:
            n = publish(link, approach_frames(args.frames, args.rate, encoding=args.encoding), 1.0, args.loop)
    print(f"camera_link: {n} frames sent to {link.endpoint}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
