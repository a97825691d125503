"""``flightpose bench``: does the flight pipeline fit the compute budget? (MLPerf SingleStream spirit)

One camera, one frame at a time: the next frame goes in when the last pose is out. The model loads
and runs ``--warmup`` frames outside the clock (the first one's latency is reported on its own), then
every timed frame goes through the real path: decode (the service's own ``protocol.decode_pixels``:
cv2.imdecode for JPEG, a zero-copy view for raw ``--encoding bgr8`` / ``mono8`` frames — what a flight
camera link delivers) → warp to the internal camera → ONNX session → fusion (→ sensor camera) → the
pose filter's update (``track``). Reported per stage (the stages of ``telemetry.STAGES`` a frame from
memory goes through) and end to end (``total``, as the wire names it): p50 / p90 (the MLPerf
SingleStream headline) / p95 / p99 / max, mean and std, FPS, the peak RSS, the CPU model, cores and
thread settings, library versions. ``--vs M2`` loads a second model in the same process and
interleaves the two frame by frame (same frames, same machine state), then prints M2 / M ratios.

Frames: synthetic SwissCube-camera images (1024², the known camera ``swisscube``), the model's own
keypoint box drawn at ranges from 1.5 to 9 diameters and encoded as JPEG, made here with OpenCV, so
bench needs nothing but the artifact. Never imports torch, export/ or sim_link/.

``--data DIR`` (``--track``, the default there): the frames are a split's first ``--images`` frames in
time order, a camera's stream at the rate the set records (``flightpose synth --frame-rate``: a 60 Hz
set is a 60 Hz camera; the project's 5 Hz sets played at full rate are a time-lapse, 12× the motion per
frame), a new stream at each sequence, through ``serve``'s loop (``flightpose.loop.flight_loop``): the first
frame of a stream acquires, the rest are refined from the pose filter's prediction (decoded to grey)
with the network beside them in a detector process; stamps on the wall clock. The network's session is
timed alone between frames (``session_reference_ms``, outside the frames' clock), and the result is
judged against the flight budget (``budget_verdict``: ≥ 60 FPS and p99 ≤ 30 ms, or p99 ≤ 5× that
session's p50). An artifact without a refinement mesh runs the same loop with nothing to track with:
every frame runs the single-frame path, the track placing its fovea pass, stamped at the set's rate.

The measurement is this module's; the document's columns, statistics, budget verdict and printed report
are ``flightpose.measure.bench_report``'s, its machine description ``flightpose.measure.system``'s.

    flightpose bench --model models/cube.onnx --threads 2 --json out.json
    flightpose bench --model models/cube.onnx --vs models/cube_int8.onnx --frames 300
    flightpose bench --model models/cube.onnx --data data/stream60 --images 900 --frames 900
    flightpose bench --model models/cube.onnx --data data/stream60 --encoding bgr8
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
from flightpose.measure.bench_frames import (
    CAMERA_ID,
    ENCODINGS,
    Frame,
    dataset_frames,
    encode_frames,
    stream_frames,
    synthetic_frames,
)
from flightpose.measure.bench_report import FOVEA_STAGES, STAGES, TOTAL, format_bench, stats
from flightpose.measure.system import system_info
from flightpose.track.filter import Tracker
from flightpose.track.inputs import measurement_from_estimate
from flightpose.wire.pixels import decode_pixels
from flightpose.wire.protocol import KNOWN_CAMERAS

#: Every this many timed frames of the stream loop, the network's session runs once alone between two
#: frames (outside both clocks): ``session_reference_ms``, the in-run reference of the flight budget's
#: ratio (the loop's frames rarely run the session; the other paths' frames run it every frame).
SESSION_REFERENCE_EVERY = 4


# ---- measurement --------------------------------------------------------------------------------


class Runner:
    """One model through the flight pipeline; ``step(jpeg)`` times one frame, stage by stage (ms)."""

    def __init__(
        self,
        path: str,
        threads: int,
        closed_loop: bool = False,
        fovea_rotations: int | None = None,
        refine: bool | None = None,
    ):
        from flightpose.estimate.fovea import FoveaConfig
        from flightpose.estimate.model import load_model
        from flightpose.estimate.pipeline import Estimator

        t0 = time.perf_counter()
        self.model = load_model(path, threads=threads)  # includes the session's own blank warm-up runs
        self.load_s = time.perf_counter() - t0
        self.estimator = Estimator(
            self.model, fovea_config=FoveaConfig(rotations=fovea_rotations), refine=refine
        )
        self.path = path
        self.samples: dict[str, list[float]] = {s: [] for s in STAGES}
        self.first_ms: float | None = None
        self.statuses: dict[str, int] = {}
        self.pose_from: dict[str, int] = {}
        # Without closed_loop the frames are independent poses through the single-frame path and the
        # filter's update, most of which take the gate's rejection path; with it (``--track``: a stream
        # in time order) the frames run serve's stream loop (start_loop).
        self.closed_loop = bool(closed_loop)
        self.tracker = Tracker()
        self.track_stamp = 0.0
        # the stream's camera rate (5 Hz): the stamps of the frames no detector runs beside
        self.frame_period_s = 0.2
        self.loop = self.detector = None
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
        if not self.closed_loop:
            return
        from flightpose.loop.flight_loop import FlightLoop

        if self.estimator.refiner is not None:
            from flightpose.loop.detector import ProcessDetector

            self.detector = ProcessDetector(self.path, threads=1, estimator_kwargs=self._loop_options)
            if not self.detector.wait_ready(120.0):
                raise RuntimeError(f"the detector process did not start: {self.detector.stats.last_error}")
        self.loop = FlightLoop(self.estimator, self.tracker, self.detector)

    def new_stream(self) -> None:
        """The frames start over (a cycle of ``--images``): the track of the last stream ends."""
        if self.loop is not None:
            self.loop.reset()
        else:
            self.tracker.reset()

    def _stamp(self, wall_s: float) -> float:
        """A frame's capture stamp (s): the wall clock where a detector runs beside the loop, as a
        camera streaming at the loop's own rate stamps them (the detector's lag is then the frames that
        really pass while it runs); else the stream's rate (``frame_period_s``), the recorded motion
        per frame."""
        if self.detector is not None:
            return wall_s
        self.track_stamp += self.frame_period_s
        return self.track_stamp

    def close(self) -> None:
        if self.detector is not None:
            self.detector.close()

    def step(self, frame: Frame, K: np.ndarray, record: bool = True) -> float:
        t0 = time.perf_counter()
        # as the service decodes: a JPEG frame the loop will track straight to grey
        grey = self.loop is not None and self.loop.wants_grey(frame.header.encoding)
        image = decode_pixels(frame.header, frame.payload, self.input_modes, grey=grey)
        t1 = time.perf_counter()
        if self.loop is not None:  # the loop steps the filter itself (its time is in the frame's total)
            estimate, frame_record = self.loop.step(
                image, K, self._stamp(t0), encoded=frame.payload if grey else None
            )
            t2 = t3 = time.perf_counter()
        else:
            estimate, frame_record = self.estimator.estimate(image, K)
            t2 = time.perf_counter()
            self.tracker.update(self._stamp(t0), measurement_from_estimate(estimate))
            t3 = time.perf_counter()
        total = (t3 - t0) * 1e3
        if self.first_ms is None:
            self.first_ms = total
        if record:
            self.samples["decode"].append((t1 - t0) * 1e3)
            # the estimator's stages: the fovea and refinement stages over the frames that ran them, the
            # wide pass's over the frames the track did not place
            for name, v in frame_record.times_ms().items():
                ran = v > 0.0 if name in (*FOVEA_STAGES, "refine") else frame_record.placed_by != "track"
                if ran:
                    self.samples[name].append(v)
            self.samples["track"].append((t3 - t2) * 1e3)
            self.samples[TOTAL].append(total)
            self.statuses[estimate.status] = self.statuses.get(estimate.status, 0) + 1
            self._count_path(frame_record)
        return total

    def _count_path(self, frame_record: FrameRecord) -> None:
        """One more frame answered by ``frame_record``'s path: its pass, the skips, what placed the fovea."""
        fovea, refine = frame_record.fovea_skipped, frame_record.refine_skipped
        key = frame_record.pose_from + (f" (fovea skipped: {fovea})" if fovea else "")
        key += " (placed by the track)" if frame_record.placed_by == "track" else ""
        key += f" (refine: {refine})" if refine else ""
        self.pose_from[key] = self.pose_from.get(key, 0) + 1

    def time_session(self) -> None:
        """One run of the network's session on a blank internal image, outside any frame's clock."""
        t0 = time.perf_counter()
        self.model.run(self._reference_input)
        self.session_reference.append((time.perf_counter() - t0) * 1e3)

    def summary(self, wall_s: float) -> dict[str, Any]:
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
            "load_s": self.load_s,
            "first_frame_ms": self.first_ms,
            "frames": n,
            "fps": n / wall_s if wall_s > 0 else None,
            "fps_from_mean_latency": 1000.0 / float(np.mean(self.samples[TOTAL])) if n else None,
            "latency_ms": {s: stats(v) for s, v in self.samples.items()},
            "session_reference_ms": stats(self.session_reference),
            "statuses": self.statuses,
            "passes": self.estimator.passes,
            # the fovea settings the frames ran at (passes per frame, fill, final-pass views)
            "fovea": {k: getattr(self.estimator.fovea_config, k) for k in ("iterations", "fill", "rotations")}
            if self.estimator.passes != "wide"
            else None,
            "pose_from": self.pose_from,
            "loop": self._loop_summary(),
        }

    def _loop_summary(self) -> dict[str, Any] | None:
        """The stream loop's frames per path and the detector beside it (its runs' seconds) where one
        ran; None without the loop."""
        if self.loop is None:
            return None
        out: dict[str, Any] = self.loop.stats.snapshot()
        if self.detector is not None:
            out.update(
                detector_runs=self.detector.stats.finished, detector_s=stats(self.detector.stats.seconds)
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
    seed: int = 0,
    data: str | None = None,
    split: str = "testing",
    track: bool | None = False,
    fovea_rotations: int | None = None,
    encoding: str = "jpeg",
    refine: bool | None = None,
) -> dict[str, Any]:
    """Run the benchmark and return the JSON document (see ``main``); ``fovea_rotations`` overrides
    the artifacts' quarter-turn views of the final fovea pass (both models with ``vs``)."""
    from flightpose.core.threads import limit_threads

    if track and not data:
        raise ValueError("track: expected --data (a BOP split's frames in time order), found none")
    thread_info = limit_threads(threads)
    # None: serve's default, the stream loop where the frames form sequences (--data) and the artifact
    # carries a refinement mesh
    runners = [Runner(m, threads, track is not False, fovea_rotations, refine) for m in (model, vs) if m]
    if track is None:
        track = bool(data) and all(r.estimator.refiner is not None for r in runners)
    for r in runners:
        r.closed_loop = r.closed_loop and bool(track)
        r.start_loop()
    # a stream starts over where the frames do, and where the data's next sequence begins
    frames_list, source, starts = _timed_frames(runners, track, data, split, n_images, seed, encoding)
    walls, i, elapsed = _timed_run(runners, frames_list, frames, duration_s, warmup, starts)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    results = [r.summary(w) for r, w in zip(runners, walls, strict=True)]
    doc: dict[str, Any] = {
        "scenario": "SingleStream",
        "warmup_frames": warmup,
        "timed_frames": i,
        "wall_s": elapsed,
        "frames_source": source,
        "encoding": encoding,
        "rss_peak_bytes": peak,
        "system": system_info(threads, thread_info),
        "results": results,
    }
    if vs:
        doc["ratios"] = _ratios(*results)
    return doc


def _timed_frames(
    runners: list[Runner], track: bool, data: str | None, split: str, n_images: int, seed: int, encoding: str
) -> tuple[list, str, set[int]]:
    """The frames ``bench`` cycles through, encoded as ``encoding``, the sentence that says where they
    come from, and the indices where a new stream begins (each sequence of a ``track`` stream)."""
    starts = {0}
    if track:
        from flightpose.bop.layout import recorded_frame_rate_hz

        frames_list, first = stream_frames(data, split, n_images)
        starts = set(first)
        hz = recorded_frame_rate_hz(data)
        for r in runners:
            r.frame_period_s = 1.0 / hz
        rate = f"{hz:g} Hz"
        source = (
            f"{len(frames_list)} consecutive JPEG frames of {data}/{split}.txt ({rate}) in time order, "
            + (
                "stamped on the wall clock, closed loop (acquisition, then tracking: each frame refined from "
                "the filter's prediction, the network beside it in a detector process)"
                if runners[0].detector is not None
                else f"stamped at {rate}, closed loop (the track places the fovea pass)"
            )
        )
    elif data:
        frames_list = dataset_frames(data, split, n_images)
        source = f"{len(frames_list)} JPEG frames of {data}/{split}.txt, evenly spread"
    else:
        images, K = synthetic_frames(runners[0].model.metadata.keypoints, n_images, seed)
        frames_list = [(jpeg, K) for jpeg in images]
        source = (
            f"synthetic: {n_images} JPEG frames of camera '{CAMERA_ID}' "
            f"({KNOWN_CAMERAS[CAMERA_ID][1]}x{KNOWN_CAMERAS[CAMERA_ID][2]}), seed {seed}"
        )
    if len(starts) > 1:
        source += f"; {len(starts)} streams, the loop starting over at each sequence"
    frames_list = encode_frames(frames_list, encoding)
    if encoding != "jpeg":
        source = source.replace("JPEG frames", f"frames (JPEG files sent as raw {encoding})", 1)
    return frames_list, source, starts


def _timed_run(
    runners: list[Runner],
    frames_list: list,
    frames: int | None,
    duration_s: float | None,
    warmup: int,
    starts: set[int] = frozenset({0}),
) -> tuple[list[float], int, float]:
    """Warm up, then time the runners frame by frame until ``frames`` or ``duration_s``; closes them.
    A new stream begins at each index of ``starts`` in the cycle of ``frames_list``. Returns each
    runner's wall seconds, the timed frame count and the elapsed seconds."""
    for k in range(warmup):  # outside the clock (MLPerf: the SUT signals readiness after warm-up)
        for r in runners:
            r.step(*frames_list[k % len(frames_list)], record=False)
    walls = [0.0] * len(runners)
    start = time.perf_counter()
    i = 0
    while True:
        if frames is not None and i >= frames:
            break
        if duration_s is not None and time.perf_counter() - start >= duration_s and i > 0:
            break
        for j, r in enumerate(runners):  # interleaved frame by frame: both see the same machine state
            if i % len(frames_list) in starts:
                r.new_stream()
            walls[j] += r.step(*frames_list[i % len(frames_list)]) / 1e3
        if i % SESSION_REFERENCE_EVERY == 0:  # outside the frames' clock and their wall time
            for r in runners:  # the tracking loop's; the other paths run the session in every frame
                if r.detector is not None:
                    r.time_session()
        i += 1
    elapsed = time.perf_counter() - start
    for r in runners:
        r.close()
    return walls, i, elapsed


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
        "--vs", metavar="M2", help="a second model, interleaved frame by frame; prints M2/M ratios"
    )
    p.add_argument(
        "--data",
        metavar="DIR",
        help="time real frames: JPEGs of a BOP split (e.g. one flightpose synth wrote) instead of the "
        "synthetic box frames; needed to exercise the fovea pass, which runs only on a detected target",
    )
    p.add_argument("--split", default="testing", help="split of --data (default: %(default)s)")
    p.add_argument("--images", type=int, help="distinct frames cycled through (default: 8; 100 with --track)")
    p.add_argument(
        "--track",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="serve's stream loop (its default): --data's frames as a stream in time order, the first "
        "acquired, the rest refined from the pose filter's prediction with the network beside them in a "
        "detector process; --no-track: each frame through the single-frame path (default: --track with "
        "--data, whose frames form sequences; without --data the synthetic frames are independent)",
    )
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
        help="how the frames arrive: the JPEG files as they are, or their raw pixels (bgr8, mono8), as a "
        "camera link sends them; decode is then the service's zero-copy view (default: %(default)s)",
    )
    p.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads < 1 or (args.frames is not None and args.frames < 1) or args.warmup < 0:
        print("flightpose bench: error: --threads and --frames must be ≥ 1, --warmup ≥ 0", file=sys.stderr)
        return 2
    from flightpose.bop.layout import BopFormatError
    from flightpose.estimate.artifact import MetadataError
    from flightpose.estimate.model import ModelError

    frames = args.frames if args.frames is not None or args.duration is not None else 200
    track = (None if args.data else False) if args.track is None else args.track  # None: serve's default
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
