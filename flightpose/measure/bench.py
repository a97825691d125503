"""``flightpose bench``: does the flight pipeline fit the compute budget? The path that flies, timed.

With no ``--data`` it plays the flight scene shipped in the package (``bench_frames.SCENE``: 40 JPEG
frames of the 1024² SwissCube camera at 10 Hz, an approach from 10 to 2 diameters with its ground
truth, ``python -m sim_link.bench_scene``), forwards then backwards as one continuous stream (one
acquisition a run, as in flight: ``bench_frames.forth_and_back``), through serve's default path: the
stream loop (``flightpose.loop.flight_loop``: the first frame of a stream acquires, the rest are refined
from the pose filter's prediction, decoded to grey) with the network beside it in its detector process
(``flightpose.loop.detector``). ``--data DIR`` plays a BOP split's first ``--images`` frames in time
order instead, a new stream at each sequence, at the rate the set records (``flightpose synth
--frame-rate``: a 60 Hz set is a 60 Hz camera).

**Paced, open loop** (the stream loop's default): frame k is released at t0 + its offset in the stream
(``replay --rate 1``: its capture stamp less the first; a cycled stream's next pass one frame period
after the last), its latency measured from that scheduled capture (a frame that waits for an earlier one
counts its wait; one a newer frame has followed by the time the loop is free is superseded, as serve's
queue keeps the newest, and the budget is not met with any), the loop given the stream's own stamps:
the detector's poses arrive as many frames late as in flight. ``--vs``: each model plays it in turn.
``--closed-loop`` sends the next frame as soon as the last pose is out, stamped on the wall clock: the
stream's time compressed to the loop's own rate (its figures say by how much), another path than the
one that flies.

**Single frames** (``--no-track``, and an artifact without a refinement mesh by default): MLPerf
SingleStream, one frame at a time, the next when the last pose is out — decode (the service's own
``decode_pixels``: cv2.imdecode for JPEG, a zero-copy view for raw ``--encoding bgr8`` / ``mono8`` (``mono16``: a
table read a pixel); a
lens's frame then remapped to its pinhole camera, ``flightpose.core.undistort``) → warp to the internal
camera → ONNX session → fusion (→ sensor camera) → the pose filter's update.

The model loads and runs ``--warmup`` frames outside the clock (the very first frame's latency is
reported on its own). Reported per stage (those of ``telemetry.STAGES`` a frame from memory goes
through) and end to end (``total``, the wire's name: from the scheduled capture in a paced run):
p50 / p90 / p95 / p99 / max, mean and std, FPS, the peak RSS, the CPU model, cores and thread settings,
library versions; the paths the frames took (``pose_from`` and status counts, the loop's stats) and,
where the frames have ground truth (the flight scene, a BOP split), the answers' ADD-0.1d as ``flightpose
eval`` scores it. The network's session is timed alone between frames (``session_reference_ms``) and
the result judged against the flight budget (``bench_report.budget_verdict``). ``--vs M2`` loads a
second model in the same process and prints M2 / M ratios.

The measurement is this module's, its clocks (closed, paced, lock-step) ``flightpose.measure.bench_clock``'s;
the frames, their stamps and ground truth ``flightpose.measure.bench_frames``'; the document's statistics,
budget verdict and printed report ``flightpose.measure.bench_report``'s. Never imports torch, export/, sim_link/.

    flightpose bench                                   # serve's default path on the flight scene
    flightpose bench --model models/cube.onnx --vs models/cube_int8.onnx --json out.json
    flightpose bench --model models/cube.onnx --data data/stream60 --images 900 --frames 900
    flightpose bench --model models/cube.onnx --data data/cube1024 --no-track --images 16
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from flightpose.estimate.record import FrameRecord
from flightpose.measure.bench_clock import closed_run, paced_run
from flightpose.measure.bench_frames import (
    ENCODINGS,
    SCENE,
    SCENE_SPLIT,
    Frame,
    Stream,
    add_accuracy,
    encode_frames,
    forth_and_back,
    frame_image,
    scene_description,
    spread,
    stream,
)
from flightpose.measure.bench_report import FOVEA_STAGES, STAGES, TOTAL, format_bench, path_words, stats
from flightpose.measure.scoring import starts_distribution
from flightpose.measure.system import system_info
from flightpose.service.config import ServiceConfig
from flightpose.track.filter import Tracker
from flightpose.track.inputs import measurement_from_estimate

BUDGET_S = ServiceConfig().budget_ms / 1e3  # each frame's time from its release, as serve's default gives it
# ---- measurement --------------------------------------------------------------------------------


class Runner:
    """One model through the flight pipeline; ``step(frame, K)`` times one frame, stage by stage (ms)."""

    def __init__(
        self,
        path: str,
        threads: int,
        stream_loop: bool = False,
        fovea_rotations: int | None = None,
        refine: bool | None = None,
    ):
        from flightpose.estimate.fovea import FoveaConfig
        from flightpose.estimate.model import load_model
        from flightpose.estimate.pipeline import Estimator

        t0 = time.perf_counter()
        self.model = load_model(path, threads=threads)  # includes the session's own blank warm-up runs
        self.load_s = time.perf_counter() - t0
        fovea = FoveaConfig(rotations=fovea_rotations)  # as serve builds it: the start pool at ≥ 2 threads
        self.estimator = Estimator(self.model, fovea_config=fovea, refine=refine, refine_pool=threads >= 2)
        self.pooled = getattr(self.estimator.refiner, "pool", None) is not None  # its worker came up
        self.path = path
        self.samples: dict[str, list[float]] = {s: [] for s in STAGES}
        self.service: list[float] = []  # decode → answer (ms): ``total`` less a paced frame's wait
        self.waits: list[float] = []  # paced: release → the loop takes the frame (ms)
        self.queued = 0  # paced: frames released while the loop was still on an earlier one
        self.budgeted = True  # serve's default budget per frame (False: lock-step, simulated time, as eval)
        self.first_ms: float | None = None
        self.statuses: dict[str, int] = {}
        self.pose_from: dict[str, int] = {}
        self.answers: list[tuple[int, Any]] = []  # (frame index in the stream, PoseEstimate)
        self.frame_log: list[dict[str, Any]] = []
        # without stream_loop the frames are independent poses through the single-frame path and the
        # filter's update; with it (``--track``: a stream in time order) they run serve's stream loop
        self.stream_loop = bool(stream_loop)
        self.tracker = Tracker()
        self.track_stamp = 0.0
        # the stream's camera rate: the stamps of a closed run's frames where no detector runs beside
        self.frame_period_s = 0.2
        self.loop = self.detector = None
        self._loop_base: dict[str, int] = {}  # the loop's and detector's counts when the timing began
        self._detector_base = 0
        self._loop_options = {"fovea_config": FoveaConfig(rotations=fovea_rotations), "refine": refine}
        self.input_modes = tuple(self.model.metadata.input_modes)
        # the network's session alone, timed between frames (outside their clock) in the same run: the
        # reference the flight budget's ratio divides by, for the loop, whose frames rarely run it
        self.session_reference: list[float] = []
        w, h = self.model.input_size
        self._reference_input = np.full((h, w, 3), 128, np.uint8)

    def start_loop(self) -> None:
        """The loop of serve --track (flightpose.loop.flight_loop), as the service runs it: with a
        refinement mesh, acquisition then tracking with the network beside it in its own process
        (flightpose.loop.detector); without one, the track placing each frame's fovea pass."""
        if not self.stream_loop:
            return
        from flightpose.loop.flight_loop import FlightLoop

        if self.estimator.refiner is not None:
            from flightpose.loop.detector import ProcessDetector

            self.detector = ProcessDetector(self.path, threads=1, estimator_kwargs=self._loop_options)
            if not self.detector.wait_ready(120.0):
                raise RuntimeError(f"the detector process did not start: {self.detector.stats.last_error}")
        self.loop = FlightLoop(self.estimator, self.tracker, self.detector)

    @property
    def path_name(self) -> str:
        """The path the frames take, in words (``bench_report.path_words``)."""
        return path_words(self.loop is not None, self.detector is not None, self.pooled)

    def new_stream(self) -> None:
        """The frames start over (a cycle of ``--images``, a new sequence): the last stream's track ends."""
        if self.loop is not None:
            self.loop.reset()
        else:
            self.tracker.reset()

    def settle(self, timeout_s: float = 60.0) -> None:
        """Wait until the detector has finished the frame it holds (a warm-up frame's): the timed
        stream starts as the SUT signals readiness, with its detector free."""
        if self.detector is None:
            return
        end = time.monotonic() + timeout_s
        while not self.detector.idle() and self.detector.alive() and time.monotonic() < end:
            time.sleep(0.005)

    def begin_timing(self) -> None:
        """The timed frames start: the loop's and the detector's counts from here on are theirs."""
        if self.loop is not None:
            self._loop_base = self.loop.stats.snapshot()
        if self.detector is not None:
            self._detector_base = self.detector.stats.finished

    def _stamp(self, wall_s: float) -> float:
        """A closed run's capture stamp (s): the wall clock where a detector runs beside the loop (the
        stream's time compressed to the loop's rate); else the stream's rate (``frame_period_s``)."""
        if self.detector is not None:
            return wall_s
        self.track_stamp += self.frame_period_s
        return self.track_stamp

    def close(self) -> None:
        if self.detector is not None:
            self.detector.close()
        self.estimator.close()

    def step(
        self,
        frame: Frame,
        K: np.ndarray,
        record: bool = True,
        stamp: float | None = None,
        released: float | None = None,
        index: int = 0,
    ) -> float:
        """One frame through the path (serve's default budget left it, where ``budgeted``); returns its
        service time (ms, decode → answer). ``stamp``: its capture stamp (None: ``_stamp``'s);
        ``released``: the ``perf_counter`` time it was due (a paced run: its ``total`` counts from there,
        a wait for an earlier frame with it); ``index``: the frame's place in the stream (its truth)."""
        t0 = time.perf_counter()
        # as the service decodes: a JPEG frame the loop will track straight to grey (a lens's in colour:
        # its bytes would reach the detector unremapped), a lens's frame remapped to its pinhole camera
        grey = self.loop is not None and self.loop.wants_grey(frame.header.encoding, frame.header.lens)
        image = frame_image(frame, self.input_modes, grey=grey)
        t1 = time.perf_counter()
        stamp = self._stamp(t0) if stamp is None else stamp
        left = BUDGET_S - (t1 - (t0 if released is None else released)) if self.budgeted else None
        if self.loop is not None:  # the loop steps the filter itself (its time is in the frame's total)
            encoded = frame.payload if grey else None
            estimate, frame_record = self.loop.step(image, K, stamp, budget_s=left, encoded=encoded)
            t2 = t3 = time.perf_counter()
        else:
            estimate, frame_record = self.estimator.estimate(image, K, budget_s=left, answer=False)
            t2 = time.perf_counter()
            self.tracker.update(stamp, measurement_from_estimate(estimate))  # the fit's own covariance
            estimate = self.estimator.answered(estimate, frame_record)
            t3 = time.perf_counter()
        service = (t3 - t0) * 1e3
        total = service if released is None else (t3 - released) * 1e3
        if self.first_ms is None:
            self.first_ms = total
        if record:
            self.samples["decode"].append((t1 - t0) * 1e3)
            self.samples["track"].append((t3 - t2) * 1e3)
            self._record(estimate, frame_record, service, total, index, stamp)
        return service

    def _record(self, estimate, frame_record: FrameRecord, service, total, index, stamp) -> None:
        """One timed frame's estimator stages, end to end, status, path and answer."""
        # the fovea and refinement stages over the frames that ran them, the wide pass's over the frames
        # the track did not place
        for name, v in frame_record.times_ms().items():
            ran = v > 0.0 if name in (*FOVEA_STAGES, "refine") else frame_record.placed_by != "track"
            if ran:
                self.samples[name].append(v)
        self.samples[TOTAL].append(total)
        self.service.append(service)
        self.statuses[estimate.status] = self.statuses.get(estimate.status, 0) + 1
        path = self._count_path(frame_record)
        self.answers.append((index, estimate))
        self.frame_log.append(
            {"index": index, "stamp": stamp, "status": estimate.status, "pose_from": frame_record.pose_from}
            | {
                "path": path,
                "total_ms": total,
                "service_ms": service,
                "refine_starts": frame_record.refine_starts,
            }
        )

    def _count_path(self, frame_record: FrameRecord) -> str:
        """One more frame answered by ``frame_record``'s path (its pass, the skips, what placed the
        fovea); returns the path's key."""
        fovea, refine = frame_record.fovea_skipped, frame_record.refine_skipped
        key = frame_record.pose_from + (f" (fovea skipped: {fovea})" if fovea else "")
        key += " (placed by the track)" if frame_record.placed_by == "track" else ""
        key += f" (refine: {refine})" if refine else ""
        self.pose_from[key] = self.pose_from.get(key, 0) + 1
        return key

    def time_session(self) -> None:
        """One run of the network's session on a blank internal image, outside any frame's clock."""
        t0 = time.perf_counter()
        self.model.run(self._reference_input)
        self.session_reference.append((time.perf_counter() - t0) * 1e3)

    def summary(self, wall_s: float, pacing: dict[str, Any] | None = None, truth=None) -> dict[str, Any]:
        m = self.model
        n = len(self.samples[TOTAL])
        return {
            "model": {
                "path": str(self.path),
                "sha256": m.sha256,
                "object": m.metadata.object_name,
                "backbone": m.metadata.backbone,
                "input_size": list(m.input_size),
                "levels": list(m.metadata.levels),
                "file_bytes": Path(self.path).stat().st_size,
            },
            "path": self.path_name,
            "load_s": self.load_s,
            "first_frame_ms": self.first_ms,
            "frames": n,
            "fps": n / wall_s if wall_s > 0 else None,
            # the rate the path could answer at back to back: 1000 / its mean service time
            "fps_from_mean_latency": 1000.0 / float(np.mean(self.service)) if n else None,
            "latency_ms": {s: stats(v) for s, v in self.samples.items()},
            "service_ms": stats(self.service),
            "session_reference_ms": stats(self.session_reference),
            "pacing": pacing,
            "statuses": self.statuses,
            "passes": self.estimator.passes,
            # the fovea settings the frames ran at (passes per frame, fill, final-pass views)
            "fovea": {k: getattr(self.estimator.fovea_config, k) for k in ("iterations", "fill", "rotations")}
            if self.estimator.passes != "wide"
            else None,
            "pose_from": self.pose_from,
            "refine_starts": starts_distribution(self.frame_log),  # frames per number of refinement starts
            "loop": self._loop_summary(),
            "accuracy": add_accuracy(self.answers, truth) if truth is not None else None,
        }

    def _loop_summary(self) -> dict[str, Any] | None:
        """The stream loop's frames per path and the detector beside it (its runs' seconds) where one
        ran; None without the loop."""
        if self.loop is None:
            return None
        base = self._loop_base
        out: dict[str, Any] = {k: v - base.get(k, 0) for k, v in self.loop.stats.snapshot().items()}
        if self.detector is not None:
            runs = self.detector.stats.finished - self._detector_base
            out.update(
                detector_runs=runs,
                detector_s=stats(list(self.detector.stats.seconds)[-runs:] if runs else []),
            )
        return out


def bench(
    model: str,
    threads: int = 2,
    frames: int | None = 200,
    duration_s: float | None = None,
    warmup: int = 10,
    vs: str | None = None,
    n_images: int = 8,
    data: str | None = None,
    split: str = "testing",
    track: bool | None = False,
    fovea_rotations: int | None = None,
    encoding: str = "jpeg",
    refine: bool | None = None,
    closed_loop: bool = False,
    per_frame: bool = False,
    lockstep: bool = False,
) -> dict[str, Any]:
    """The benchmark's JSON document (see ``main``). ``data`` None: the flight scene. ``track`` None:
    serve's default, the stream loop where every artifact carries a refinement mesh, paced at the
    camera's rate unless ``closed_loop``; ``lockstep``: in simulated time (``bench_clock.paced_run``),
    its paths only. ``fovea_rotations``: the final fovea pass's views (both models with ``vs``);
    ``per_frame``: each timed frame's path and latency (``frames_log``)."""
    from flightpose.core.threads import limit_threads

    root, split = (str(SCENE), SCENE_SPLIT) if data is None else (data, split)
    thread_info = limit_threads(threads)
    runners = [Runner(m, threads, track is not False, fovea_rotations, refine) for m in (model, vs) if m]
    track = all(r.estimator.refiner is not None for r in runners) if track is None else bool(track)
    paced = track and not closed_loop
    try:
        for r in runners:
            r.stream_loop = r.stream_loop and track
            r.start_loop()
        got, source = _timed_frames(runners, track, root, split, n_images, encoding, data is None)
        source += _timing_sentence(runners[0], track, paced, got.rate_hz, lockstep)
        walls, pacing, i, elapsed = _run(runners, got, track, paced, (frames, duration_s, warmup), lockstep)
    finally:
        for r in runners:
            r.close()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    results = [
        r.summary(w, p, got.truth) | ({"frames_log": r.frame_log} if per_frame else {})
        for r, w, p in zip(runners, walls, pacing, strict=True)
    ]
    doc: dict[str, Any] = {
        "scenario": ("lock-step stream" if lockstep else "paced stream") if paced else "SingleStream",
        "warmup_frames": warmup,
        "timed_frames": i,
        "wall_s": elapsed,
        "frames_source": source,
        "data": data,
        "encoding": encoding,
        "rss_peak_bytes": peak,
        "system": system_info(threads, thread_info),
        "results": results,
    }
    if vs:
        doc["ratios"] = _ratios(*results)
    return doc


def _run(runners: list[Runner], got: Stream, track: bool, paced: bool, counts: tuple, lockstep: bool):
    """The timed frames through the runners (``counts``: frames, duration_s, warmup): (each runner's
    wall seconds, its pacing figures, the timed frame count, the elapsed seconds). Paced: each runner
    plays the stream on its own, one after the other; closed: interleaved frame by frame."""
    frames, duration_s, warmup = counts
    if paced:
        runs = [paced_run(r, got, frames, duration_s, warmup, lockstep) for r in runners]
        pacing = [p for _, p in runs]
        return [w for w, _ in runs], pacing, pacing[0]["frames"], sum(p["wall_s"] for p in pacing)
    walls, i, elapsed = closed_run(runners, got, frames, duration_s, warmup)
    pacing = [_compression(r, w, got.rate_hz, track) for r, w in zip(runners, walls, strict=True)]
    return walls, pacing, i, elapsed


def _timed_frames(
    runners: list[Runner], track: bool, root: str, split: str, n_images: int, encoding: str, scene: bool
) -> tuple[Stream, str]:
    """The frames ``bench`` cycles through, encoded as ``encoding`` (a ``Stream``: with their stamps,
    rate and ground truth; the flight scene's, ``scene``, played forth and back as one stream), and the
    sentence that says where they come from."""
    got = stream(root, split, n_images) if track else spread(root, split, n_images)
    if track and scene and len(got.frames) >= 3:
        got = forth_and_back(got)
    for r in runners:
        r.frame_period_s = 1.0 / got.rate_hz
    order = "consecutive JPEG frames" if track else "JPEG frames"
    where = "in time order" if track else "evenly spread"
    n = len(got.frames)
    if got.periodic:
        n, where = n // 2 + 1, f"played forwards then backwards ({n} frames a pass, one continuous stream)"
    label = scene_description(root) if scene else f"{root}/{split}.txt"
    source = f"{n} {order} of {label} {where}"
    if len(got.starts) > 1:
        source += f"; {len(got.starts)} streams, the loop starting over at each sequence"
    frames_list = encode_frames(got.frames, encoding)
    if encoding != "jpeg":
        source = source.replace("JPEG frames", f"frames (JPEG files sent as raw {encoding})", 1)
    return got._replace(frames=frames_list), source


def _timing_sentence(runner: Runner, track: bool, paced: bool, rate_hz: float, lockstep: bool) -> str:
    """How the frames are sent and stamped, for ``frames_source``."""
    if not track:
        return "; one frame at a time, the next when the last pose is out (SingleStream)"
    if paced and lockstep:
        return (
            f"; lock-step at simulated {rate_hz:g} Hz (each frame with its own stamp once the detector is "
            "free): the paths only, no timing"
        )
    if paced:
        return (
            f"; paced at the camera's {rate_hz:g} Hz, open loop (frame k released at t0 + its stamp, its "
            "latency from that scheduled capture; the loop given the stream's own capture stamps)"
        )
    clock = "on the wall clock" if runner.detector is not None else f"at {rate_hz:g} Hz"
    return (
        f"; closed loop, TIME-COMPRESSED (the next frame when the last pose is out, stamped {clock}): "
        "not the path that flies"
    )


def _compression(runner: Runner, wall_s: float, rate_hz: float, track: bool) -> dict[str, Any] | None:
    """A closed stream run's time compression: the loop's frames per second over the camera's rate."""
    if not track or wall_s <= 0:
        return None
    fps = len(runner.samples[TOTAL]) / wall_s
    return {"paced": False, "rate_hz": rate_hz, "time_compression": fps / rate_hz}


def _ratios(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """The ``--vs`` model's figures over the ``--model``'s: latency quantiles of the main stages, FPS."""
    return {
        "vs_over_model": {
            **{
                f"{s}_{q}": _ratio(b["latency_ms"][s][q], a["latency_ms"][s][q])
                for s in (TOTAL, "session", "fovea_session")
                for q in ("p50", "p90", "p99", "mean")
            },
            "fps": _ratio(b["fps"], a["fps"]),
        }
    }


def _ratio(x, y):
    return None if x is None or not y else float(x) / float(y)


# ---- command line -------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """``flightpose bench``'s options."""
    from flightpose.estimate.fovea import ROTATION_VIEWS

    p = argparse.ArgumentParser(prog="flightpose bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="models/cube.onnx", help="the ONNX artifact (default: %(default)s)")
    p.add_argument(
        "--threads", type=int, default=2, help="compute threads (ORT, OpenCV, BLAS) (default: %(default)s)"
    )
    n = p.add_mutually_exclusive_group()
    n.add_argument("--frames", type=int, help="timed frames (default: 200)")
    n.add_argument("--duration", type=float, help="timed seconds instead of a frame count")
    p.add_argument("--warmup", type=int, default=10, help="untimed frames first (default: %(default)s)")
    p.add_argument(
        "--vs",
        metavar="M2",
        help="a second model in the same run (single frames: interleaved frame by frame; a paced stream: "
        "each model plays it in turn); prints M2/M ratios",
    )
    p.add_argument(
        "--data",
        metavar="DIR",
        help="a BOP split's JPEG frames (e.g. a set flightpose synth wrote, at the rate it records) instead "
        "of the flight scene the package ships (40 frames of a 10 Hz approach, 10 -> 2 diameters)",
    )
    p.add_argument("--split", default="testing", help="split of --data (default: %(default)s)")
    p.add_argument(
        "--images",
        type=int,
        help="distinct frames cycled through (default: 100 in a stream, 8 with --no-track)",
    )
    _add_path_options(p)
    p.add_argument(
        "--fovea-rotations",
        type=int,
        choices=ROTATION_VIEWS,
        help="quarter-turn views of the final fovea pass (one session each; default: the artifact's)",
    )
    p.add_argument(
        "--refine",
        choices=("on", "off"),
        help="model-based refinement against the full frame (default: what the artifact says)",
    )
    p.add_argument(
        "--encoding",
        choices=ENCODINGS,
        default="jpeg",
        help="how the frames arrive: the JPEG files as they are, or their raw pixels (bgr8, mono8; mono16: a "
        "12-bit raw sensor's linear counts), as a camera link sends them; decode is then the service's "
        "zero-copy view (mono16: its tone table) (default: %(default)s)",
    )
    p.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    return p


def _add_path_options(p: argparse.ArgumentParser) -> None:
    """The options that choose the path and the clock: ``--track`` / ``--no-track``, ``--closed-loop``."""
    p.add_argument(
        "--track",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="serve's stream loop (its default where the artifact carries a refinement mesh): the frames "
        "as a stream in time order, the first acquired, the rest refined from the pose filter's prediction "
        "with the network beside them in a detector process, paced at the camera's rate; --no-track: each "
        "frame through the single-frame path, one after the other",
    )
    p.add_argument(
        "--closed-loop",
        action="store_true",
        help="send a stream's next frame as soon as the last pose is out, stamped on the wall clock: the "
        "stream's time compressed to the loop's own rate (the figures say by how much), not the path "
        "that flies (default: paced at the camera's rate)",
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads < 1 or (args.frames is not None and args.frames < 1) or args.warmup < 0:
        print("flightpose bench: error: --threads and --frames must be ≥ 1, --warmup ≥ 0", file=sys.stderr)
        return 2
    from flightpose.bop.layout import BopFormatError
    from flightpose.estimate.artifact import MetadataError
    from flightpose.estimate.model import ModelError

    frames = args.frames if args.frames is not None or args.duration is not None else 200
    track = args.track  # None: serve's default
    try:
        doc = bench(
            args.model,
            args.threads,
            frames,
            args.duration,
            args.warmup,
            args.vs,
            n_images=args.images or (8 if track is False else 100),  # a stream is a sequence's frames
            data=args.data,
            split=args.split,
            track=track,
            fovea_rotations=args.fovea_rotations,
            refine={"on": True, "off": False}.get(args.refine),
            encoding=args.encoding,
            closed_loop=args.closed_loop,
            per_frame=bool(args.json),
        )
    except (ModelError, MetadataError, BopFormatError, ValueError) as exc:
        print(f"flightpose bench: error: {exc}", file=sys.stderr)
        return 2
    print(format_bench(doc))
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1))
        print(f"json: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
