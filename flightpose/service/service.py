"""``flightpose serve``: the onboard pose service (docs/design.md, "The runtime path of one frame").

Two threads. The receiver drains the frame socket into a one-slot buffer (newest frame wins, the
replaced ones are counted); the estimator, in the main thread, takes the newest frame and runs
validate → decode → warp → ONNX session → fusion → sensor camera, then publishes one message on the
PUB socket. Only the estimator thread touches the PUB socket (ZeroMQ sockets are not thread-safe).

Times: every deadline and stage time is measured on ``time.monotonic_ns`` from the moment the
receiver took the frame off the socket; the pose carries the frame's own capture stamp, untouched.

Loss: every published message carries its topic's ``seq``; what libzmq drops without a message (a
connection that failed its handshake, a part over MAXMSGSIZE, which takes the connection with it) is
seen on the sockets' monitors by the receiver thread and counted (``peers_refused``,
``frame_link_drops``).

Its settings are ``flightpose.service.config.ServiceConfig``; the messages it publishes and the JSON
lines it logs are built by ``flightpose.service.messages``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import zmq

from flightpose.core.tone import DEFAULT_RESPONSE_GAMMA
from flightpose.core.undistort import undistort_image
from flightpose.estimate.record import FrameRecord
from flightpose.service.config import ServiceConfig
from flightpose.service.messages import (
    answer_message,
    event_message,
    filter_fields,
    latency_stats,
    log_event_line,
    rejection_message,
    resident_bytes,
)
from flightpose.service.receiver import MONITORED, LatestFrame, LinkWatch, Receiver, attach
from flightpose.track.filter import Tracker
from flightpose.wire import housekeeping as H
from flightpose.wire import protocol as P
from flightpose.wire import telemetry as T
from flightpose.wire.codec import decode_header, split_frame
from flightpose.wire.pixels import COLOUR_ONLY, decode_pixels

NS_PER_MS = 1_000_000


# ---- the service --------------------------------------------------------------------------------

#: the stream loop's counts (``LoopStats`` fields) the service's health counters carry, and as what
LOOP_COUNTERS = {
    "offered": "detector_offered",
    "detections": "detector_fused",
    "restarts": "detector_restarts",
    "reacquired": "loop_reacquired",
    "voted_in": "detector_voted_in",
    "voted_out": "detector_voted_out",
}


class Service:
    """Owns the sockets, the receiver thread and the estimator loop."""

    def __init__(
        self, model, estimator, config: ServiceConfig, context: zmq.Context | None = None, detector=None
    ):
        """``detector``: with ``config.track``, the network beside the tracking loop
        (``flightpose.loop.detector.ProcessDetector``; None: the network runs only to acquire); the service
        closes it when it stops."""
        self.model, self.estimator, self.config = model, estimator, config
        self.ctx = context or zmq.Context.instance()
        self.counters = T.Counters()
        self.throttle = T.EventThrottle()
        self.rejections: dict[str, int] = {}
        self.stage_budget = config.stage_budgets()
        self.stage_max = dict.fromkeys(T.STAGE_NAMES, 0.0)
        self.stage_misses = dict.fromkeys(T.STAGE_NAMES, 0)
        self.latencies: deque[float] = deque(maxlen=P.LATENCY_WINDOW)
        self.stop_event = threading.Event()
        self.slot = LatestFrame()
        self.started_ns = time.monotonic_ns()
        self.seq = dict.fromkeys(P.OUT_TOPICS, 0)  # the next seq of each output topic
        self.state = "running"
        self.sha256 = str(getattr(model, "sha256", ""))
        meta = getattr(model, "metadata", None)
        self.model_name = str(getattr(meta, "object_name", ""))
        self.input_modes = tuple(getattr(meta, "input_modes", COLOUR_ONLY))
        # the camera response a raw sensor's 16-bit samples are put on (flightpose.wire.pixels.wide_to_8bit)
        refine = getattr(meta, "refine", None)
        self.response_gamma = float(getattr(refine, "response_gamma", DEFAULT_RESPONSE_GAMMA))
        self.thread_info: dict[str, Any] = {}
        self._superseded_seen = 0
        # --track is the stream loop (flightpose.loop.flight_loop): acquisition and tracking with a
        # refinement mesh, the filter's prediction placing the fovea pass without one
        self.tracker = Tracker() if config.tracks(estimator) else None
        self.loop = None
        self.detector = detector
        if self.tracker is not None:
            from flightpose.loop.flight_loop import FlightLoop

            self.loop = FlightLoop(
                estimator,
                self.tracker,
                detector,
                coast_s=config.coast_s,
                reacquire_on_loss=config.reacquire,
                track_alternatives=config.track_alternatives,
            )
        self._loop_seen = dict.fromkeys(LOOP_COUNTERS, 0)
        self._pool_seen, self._pool_lost = 0, False  # the start pool's starts counted, its loss raised
        self._rss_peak = 0
        self._open_sockets(config)

    def _open_sockets(self, config: ServiceConfig) -> None:
        """The frame SUB and the output PUB sockets (CURVE and the ZAP allow-list where configured),
        bound or connected, with their monitors and the receiver thread's watch of them."""
        self.curve = None
        self.authenticator = None
        if config.curve_key is not None:
            from flightpose.wire.auth import load_curve_keys, start_authenticator

            self.curve = load_curve_keys(config.curve_key, config.curve_clients)  # AuthError names the file
        frames = self.ctx.socket(zmq.SUB)
        frames.setsockopt(zmq.RCVHWM, config.rcvhwm)
        frames.setsockopt(zmq.MAXMSGSIZE, config.max_transport_bytes)
        frames.setsockopt(zmq.LINGER, 0)
        frames.setsockopt(zmq.SUBSCRIBE, b"")
        out = self.ctx.socket(zmq.PUB)
        out.setsockopt(zmq.SNDHWM, config.sndhwm)
        out.setsockopt(zmq.LINGER, 1000)
        monitors = [frames.get_monitor_socket(MONITORED), out.get_monitor_socket(MONITORED)]
        try:
            if self.curve is not None:
                from flightpose.wire.auth import curve_server

                self.authenticator = start_authenticator(self.ctx, self.curve)
                curve_server(frames, self.curve)
                curve_server(out, self.curve)
            self.frames_endpoint = attach(frames, config.frames)
            self.out_endpoint = attach(out, config.out)
        except zmq.ZMQError:
            for sock in (*monitors, frames, out):
                sock.close(linger=0)
            if self.authenticator is not None:
                self.authenticator.stop()
            raise
        self.pub = out
        watches = (
            LinkWatch("frame", monitors[0], self.frames_endpoint if config.frames.startswith(">") else None),
            LinkWatch("output", monitors[1]),
        )
        self.receiver = Receiver(frames, self.slot, self.counters, self.stop_event, watches)

    # -- publishing (estimator thread only) --
    def _publish(self, topic: bytes, message) -> None:
        """Send and advance the topic's seq (each message is built with ``seq=self.seq[topic]``). Never
        blocks: PUB drops a message for a subscriber more than SNDHWM behind, who sees the gap in seq."""
        self.pub.send_multipart([topic, P.pack(message)], zmq.NOBLOCK)
        self.seq[topic] += 1

    def event(self, name: str, /, **fields: Any) -> None:
        """Raise the declared event ``name`` with its named fields (telemetry.EVENTS): its text filled
        in, logged, and published on topic event unless it is stderr-only; subject to its throttle.
        EventError for an undeclared name or fields that do not match its format."""
        ev = T.event_def(name)
        text = ev.text(fields)  # before the throttle: a wrong call fails every time, not when admitted
        send, suppressed = self.throttle.admit(name)
        if not send:
            self.counters.inc("events_throttled")
            return
        log_event_line(ev, text, fields, throttled=suppressed)
        if not ev.published:
            return
        self._publish(P.EVENT_TOPIC, event_message(self.seq[P.EVENT_TOPIC], ev, text, suppressed))
        self.counters.inc("event_messages")

    def health(self, final: bool = False) -> H.HealthMessage:
        """Publish the health report (``final``: the last one, as the service stops) and return it."""
        rss, peak = resident_bytes()
        self._rss_peak = max(self._rss_peak, peak)
        counters = self.counters.snapshot()
        msg = H.HealthMessage(
            seq=self.seq[P.HEALTH_TOPIC],
            stamp=P.Stamp.from_ns(time.time_ns()),
            uptime_s=(time.monotonic_ns() - self.started_ns) / 1e9,
            final=final,
            state=self.state,
            counters=counters,
            rejections=dict(self.rejections),
            latency_ms=latency_stats(self.latencies),
            deadline_misses=counters["deadline_misses"],
            stage_max_ms=dict(self.stage_max),
            stage_budget_ms=dict(self.stage_budget),
            stage_misses=dict(self.stage_misses),
            budget_ms=self.config.budget_ms,
            threads=self.config.threads,
            rss_bytes=rss,
            rss_peak_bytes=self._rss_peak,
            model_sha256=self.sha256,
            model_name=self.model_name,
        )
        self._publish(P.HEALTH_TOPIC, msg)
        self.counters.inc("health_messages")
        return msg

    # -- one frame --
    def _answer(self, msg: P.PoseMessage) -> None:
        self._publish(P.POSE_TOPIC, msg)
        self.counters.inc("pose_messages")

    def _reject(
        self, err: P.ProtocolError, header: P.FrameHeader | None, times: dict[str, float], t_recv: int
    ) -> None:
        self.counters.inc("frames_rejected")
        self.rejections[err.reason.value] = self.rejections.get(err.reason.value, 0) + 1
        frame_id = header.frame_id if header is not None else err.frame_id
        times["total"] = (time.monotonic_ns() - t_recv) / NS_PER_MS
        self._answer(
            rejection_message(err, header, seq=self.seq[P.POSE_TOPIC], times=times, sha256=self.sha256)
        )
        self.event("FRAME_REJECTED", frame_id=frame_id, reason=err.reason.value, detail=err.text)

    def handle(self, item) -> None:
        """Answer one frame taken from the slot (exactly one pose message, or a stale drop)."""
        t_recv, parts = item
        t0 = time.monotonic_ns()
        times = {"queue": (t0 - t_recv) / NS_PER_MS}
        framed = self._parse(parts, times, t0, t_recv)
        if framed is None:
            return
        header, pixels = framed
        deadline = float(header.deadline_ms or self.config.budget_ms)
        if times["queue"] > deadline:
            self.counters.inc("frames_stale")
            self.event("FRAME_STALE", frame_id=header.frame_id, age_ms=times["queue"], deadline_ms=deadline)
            return
        self.counters.inc("frames_accepted")
        t1 = time.monotonic_ns()
        times["parse"] = (t1 - t0) / NS_PER_MS
        # a JPEG/PNG frame the loop will track against black space is decoded to grey (the refinement reads
        # luminance there; the detector decodes the colour bytes in its own process); a frame through a
        # lens with distortion is decoded in colour and remapped here, as its bytes would reach the
        # detector unremapped
        grey = self.loop is not None and self.loop.wants_grey(header.encoding, header.lens)
        image = self._decode(header, pixels, times, t1, t_recv, grey)
        if image is None:
            return
        times["decode"] = (time.monotonic_ns() - t1) / NS_PER_MS
        estimated = self._estimate(header, image, deadline, times, t_recv, pixels if grey else None)
        if estimated is None:
            return
        estimate, record = estimated
        if record.fovea_skipped == "deadline":
            self.counters.inc("fovea_skipped_deadline")
        self.counters.inc(f"poses_from_{record.pose_from}")
        if record.refine_skipped:
            self.counters.inc(f"refine_skipped_{record.refine_skipped}")
        times["total"] = (time.monotonic_ns() - t_recv) / NS_PER_MS
        late = times["total"] > deadline
        self._answer(self._pose_message(header, estimate, record, times, deadline, late, t_recv))
        self.latencies.append((time.monotonic_ns() - t_recv) / NS_PER_MS)
        self.counters.inc(f"poses_{estimate.status}")
        self._account(header.frame_id, times, deadline, late)

    def _parse(self, parts, times: dict[str, float], t0: int, t_recv: int):
        """(header, pixels) of a frame's parts; None when the frame was rejected (and answered)."""
        try:
            head, pixels = split_frame(parts)
            header = decode_header(head)
            largest = max(len(p) for p in parts)
            if largest > self.config.max_message_bytes:
                raise P.ProtocolError(
                    P.RejectReason.message_too_large,
                    f"message: expected parts of at most {self.config.max_message_bytes} bytes, found one of "
                    f"{largest}",
                    header.frame_id,
                    header.stamp,
                )
        except P.ProtocolError as err:
            self.counters.inc("frames_accepted")
            times["parse"] = (time.monotonic_ns() - t0) / NS_PER_MS
            self._reject(err, None, times, t_recv)
            return None
        return header, pixels

    def _decode(
        self, header: P.FrameHeader, pixels, times: dict[str, float], t1: int, t_recv: int, grey: bool = False
    ):
        """The frame's image (``grey``: a colour JPEG/PNG decoded to grey), remapped to the pinhole camera
        with its K where its lens has distortion; None when its payload was rejected (and answered)."""
        try:
            image = decode_pixels(
                header,
                pixels,
                self.input_modes,
                lambda text: self._decoder_message(header.frame_id, text),
                grey=grey,
                response_gamma=self.response_gamma,
            )
            return undistort_image(image, header.intrinsics, header.lens)
        except P.ProtocolError as err:
            times["decode"] = (time.monotonic_ns() - t1) / NS_PER_MS
            self._reject(err, header, times, t_recv)
        except Exception as exc:  # a decoder that raises (cv2.error) is a payload it cannot read
            times["decode"] = (time.monotonic_ns() - t1) / NS_PER_MS
            err = P.ProtocolError(
                P.RejectReason.decode_failed, f"{type(exc).__name__}: {exc}", header.frame_id
            )
            self._reject(err, header, times, t_recv)
        return None

    def _estimate(
        self,
        header: P.FrameHeader,
        image,
        deadline: float,
        times: dict[str, float],
        t_recv: int,
        encoded=None,
    ) -> tuple[Any, FrameRecord] | None:
        """(estimate, the frame's record) with the estimator's stages in ``times`` (ms); None when the
        estimator raised (the frame is answered internal_error). ``encoded``: the colour bytes of a frame decoded
        to grey for the loop."""
        try:
            left_s = (deadline - (time.monotonic_ns() - t_recv) / NS_PER_MS) / 1e3
            if self.loop is not None:
                stamp = self._track_seconds(header, t_recv)
                estimate, record = self.loop.step(
                    image, header.intrinsics, stamp, budget_s=left_s, encoded=encoded
                )
                self._count_loop()
            else:
                estimate, record = self.estimator.estimate(image, header.intrinsics, budget_s=left_s)
        except Exception as exc:  # one bad frame must not stop the service; it is answered and logged
            self.counters.inc("estimator_errors")
            self.event("ESTIMATOR_ERROR", frame_id=header.frame_id, error=type(exc).__name__, detail=str(exc))
            err = P.ProtocolError(
                P.RejectReason.internal_error, f"{type(exc).__name__}: {exc}", header.frame_id
            )
            self._reject(err, header, times, t_recv)
            return None
        times.update(record.times_ms())
        self._watch_pool(header.frame_id)
        return estimate, record

    def _watch_pool(self, frame_id: int) -> None:
        """The start pool's starts since the last frame as a counter; its worker's loss as an event."""
        refiner = getattr(self.estimator, "refiner", None)
        pool = getattr(refiner, "pool", None)
        if pool is None:
            return
        if pool.submitted > self._pool_seen:
            self.counters.inc("refine_pool_starts", pool.submitted - self._pool_seen)
        self._pool_seen = pool.submitted
        if not pool.alive and not self._pool_lost:
            self._pool_lost = True
            self.event("REFINE_POOL_LOST", frame_id=frame_id)

    def _pose_message(
        self,
        header: P.FrameHeader,
        estimate,
        record: FrameRecord,
        times: dict[str, float],
        deadline: float,
        late: bool,
        t_recv: int,
    ) -> P.PoseMessage:
        """The answer to an estimated frame (``flightpose.service.messages.answer_message``) with the
        pose filter's fields."""
        seq = self.seq[P.POSE_TOPIC]
        track = self._track_fields(header, record)
        return answer_message(
            header,
            estimate,
            record,
            seq=seq,
            times=times,
            deadline=deadline,
            late=late,
            sha256=self.sha256,
            track_fields=track,
        )

    def _count_loop(self) -> None:
        """The tracking loop's detector counts since the last frame, as the service's counters."""
        now = self.loop.stats.snapshot()
        for key, counter in LOOP_COUNTERS.items():
            if now[key] > self._loop_seen[key]:
                self.counters.inc(counter, now[key] - self._loop_seen[key])
            self._loop_seen[key] = now[key]

    @staticmethod
    def _track_seconds(header: P.FrameHeader, t_recv_ns: int) -> float:
        # A stamp on no meaningful clock cannot time the filter's steps; the receipt time can.
        stamp = header.stamp
        return t_recv_ns * 1e-9 if stamp.base == P.TimeBase.none else stamp.sec + stamp.nanosec * 1e-9

    def _track_fields(self, header: P.FrameHeader, record: FrameRecord) -> dict[str, Any]:
        """The pose filter's fields of a pose message: the loop's step on the frame (``record.track_result``);
        none without ``--track``, and none where the filter raised (``record.track_error``: the loop reset
        the track; the pose goes out unfiltered and TRACKER_ERROR says why)."""
        if self.loop is None:
            return {}
        error = record.track_error
        if error is not None:
            self.event(
                "TRACKER_ERROR", frame_id=header.frame_id, error=type(error).__name__, detail=str(error)
            )
            return {}
        result = record.track_result
        return {} if result is None else filter_fields(result)

    def _decoder_message(self, frame_id: int, text: str) -> None:
        self.counters.inc("decoder_messages")
        self.event("DECODER_MESSAGE", frame_id=frame_id, lines=text.splitlines())

    def _raise_link_notes(self) -> None:
        """Events for what the receiver saw on the socket monitors (it must not publish itself)."""
        notes = self.receiver.notes
        while notes:
            name, fields = notes.popleft()
            self.event(name, **fields)

    def _account(self, frame_id: int, times: dict[str, float], deadline: float, late: bool) -> None:
        over = []
        for name, value in times.items():
            self.stage_max[name] = max(self.stage_max[name], value)
            budget = deadline if name == "total" else self.stage_budget[name]
            if value > budget:
                self.stage_misses[name] += 1
                if name != "total":
                    over.append({"stage": name, "took_ms": value, "budget_ms": budget})
        if over:
            self.counters.inc("stage_overruns", len(over))
            self.event("STAGE_OVERRUN", frame_id=frame_id, stages=over)
        if late:
            self.counters.inc("deadline_misses")
            self.event(
                "DEADLINE_MISS",
                frame_id=frame_id,
                total_ms=times["total"],
                deadline_ms=deadline,
                session_ms=times.get("session", 0),
            )
        superseded = self.counters["frames_superseded"]
        if superseded > self._superseded_seen:
            self.event("FRAMES_SUPERSEDED", replaced=superseded - self._superseded_seen, total=superseded)
            self._superseded_seen = superseded

    # -- lifecycle --
    def request_stop(self) -> None:
        self.stop_event.set()

    def run(self, max_seconds: float | None = None) -> None:
        """Serve until :meth:`request_stop` (or ``max_seconds``); then drain and send the final health."""
        self.event(
            "SERVICE_STARTED",
            model=self.model_name,
            sha256=self.sha256,
            frames=self.frames_endpoint,
            out=self.out_endpoint,
            budget_ms=self.config.budget_ms,
            threads=self.config.threads,
            modes=self.input_modes,
            **({"curve_clients": len(self.curve.clients)} if self.curve else {}),
        )
        self.receiver.start()
        period_ns = int(self.config.health_period_s * 1e9)
        next_health = time.monotonic_ns() + period_ns
        end = None if max_seconds is None else time.monotonic_ns() + int(max_seconds * 1e9)
        try:
            while not self.stop_event.is_set():
                if self.receiver.error is not None:
                    raise RuntimeError(f"receiver thread failed: {self.receiver.error!r}")
                now = time.monotonic_ns()
                item = self.slot.take(timeout=min(0.05, max(0.0, (next_health - now) / 1e9)))
                if item is not None:
                    self.handle(item)
                if self.receiver.notes:
                    self._raise_link_notes()
                now = time.monotonic_ns()
                if now >= next_health:
                    self.health()
                    next_health = max(next_health + period_ns, now)
                if end is not None and now >= end:
                    self.stop_event.set()
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        self.stop_event.set()
        self.state = "draining"
        self.event("SERVICE_STOPPING")
        self.receiver.join(timeout=2.0)
        item = self.slot.take(timeout=0)
        if item is not None:
            self.handle(item)
        self._raise_link_notes()
        self.health(final=True)
        self.event("SERVICE_STOPPED", counters=self.counters.snapshot())
        self.pub.close(linger=1000)
        if self.detector is not None:
            self.detector.close()
        self.estimator.close()
        if self.authenticator is not None:
            self.authenticator.stop()
