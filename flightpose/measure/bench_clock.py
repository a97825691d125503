"""The bench's clocks: how ``flightpose bench`` sends a stream's frames to its runners
(``flightpose.measure.bench.Runner``) and times them.

- ``closed_run``: the next frame as soon as the last pose is out (MLPerf SingleStream), two runners
  interleaved frame by frame so both see the same machine state; a stream loop run so is the stream's
  time compressed to the loop's own rate.
- ``paced_run``: open loop at the camera's rate (``replay --rate 1``): frame k released at t0 + its
  offset in the stream (``bench_frames.release_offsets``), given its own capture stamp, its latency
  counted from its release, so a frame that waits for an earlier one counts its wait (no coordinated
  omission) and the detector's poses arrive as many frames late as in flight.

Both take the network's session alone between frames (``session_reference_ms``), outside the frames'
clock: a paced run only in the camera's idle time, topped up after the frames where the rate left none.
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import numpy as np

from flightpose.measure.bench_frames import Stream, release_offsets
from flightpose.measure.bench_report import stats


class Runner(Protocol):
    """What a clock drives (``flightpose.measure.bench.Runner``): one model through its path."""

    detector: Any  # the stream loop's detector process, or None
    session_reference: list[float]
    queued: int
    waits: list[float]

    budgeted: bool  # serve's default budget per frame (False in lock-step: simulated time)

    def step(self, frame, K, record: bool = True, stamp=None, released=None, index: int = 0) -> float: ...

    def new_stream(self) -> None: ...

    def settle(self) -> None: ...

    def begin_timing(self) -> None: ...

    def time_session(self) -> None: ...


#: Every this many timed frames of the stream loop, the network's session runs once alone between two
#: frames (outside both clocks): ``session_reference_ms``, the in-run reference of the flight budget's
#: ratio (the loop's frames rarely run the session; the other paths' frames run it every frame).
SESSION_REFERENCE_EVERY = 4
#: A paced run times the session only where the next frame is due later than this many of its runs
#: (or 25 ms before the first), and tops the reference up to ``SESSION_REFERENCE_MIN`` runs after the
#: frames where the camera's rate left no such slack.
SESSION_SLACK_RUNS, SESSION_REFERENCE_MIN = 3.0, 8


def _warm_up(runners: list[Runner], frames_list: list, warmup: int) -> None:
    """``warmup`` frames through each runner outside the clock (MLPerf: the SUT signals readiness
    after warm-up), then each one's detector left free."""
    for k in range(warmup):
        for r in runners:
            r.step(*frames_list[k % len(frames_list)], record=False)
    for r in runners:
        r.settle()
        r.begin_timing()


def closed_run(
    runners: list[Runner], got: Stream, frames: int | None, duration_s: float | None, warmup: int
) -> tuple[list[float], int, float]:
    """Warm up, then time the runners frame by frame, interleaved (both see the same machine state),
    until ``frames`` or ``duration_s``: the next frame as soon as the last pose is out. A new stream
    begins at each of ``got.starts`` in the cycle of its frames (a periodic stream's only at its start). Returns each runner's wall seconds
    (the sum of its frames' service times), the timed frame count and the elapsed seconds."""
    frames_list, starts = got.frames, set(got.starts)
    _warm_up(runners, frames_list, warmup)
    walls = [0.0] * len(runners)
    start = time.perf_counter()
    i = 0
    while True:
        if frames is not None and i >= frames:
            break
        if duration_s is not None and time.perf_counter() - start >= duration_s and i > 0:
            break
        cycle, k = divmod(i, len(frames_list))
        for j, r in enumerate(runners):
            if k in starts and not (got.periodic and cycle):
                r.new_stream()
            walls[j] += r.step(*frames_list[k], index=k) / 1e3
        if i % SESSION_REFERENCE_EVERY == 0:  # outside the frames' clock and their wall time
            for r in runners:  # the tracking loop's; the other paths run the session in every frame
                if r.detector is not None:
                    r.time_session()
        i += 1
    return walls, i, time.perf_counter() - start


def paced_run(
    runner: Runner,
    got: Stream,
    frames: int | None,
    duration_s: float | None,
    warmup: int,
    lockstep: bool = False,
) -> tuple[float, dict[str, Any]]:
    """Warm up, then play the stream at the camera's rate, open loop, until ``frames`` or
    ``duration_s``: each frame released at t0 + its offset (``release_offsets``), given its own
    capture stamp (a periodic stream's shifted by a pass's span each pass), its latency counted from
    its release; a frame that a later one has followed by the time the loop is free is superseded (not
    run), as serve's frame queue keeps the newest. Returns the run's wall seconds — from t0 to
    the last answer, at least the frames' scheduled span (n frame periods for a loop that keeps up) —
    and the pacing figures. ``lockstep``: simulated time instead — each frame, with its own stamp, as
    soon as the detector is free (its pose of a frame fused at the next one: the lag of a detector that
    finishes within a frame period, ``flightpose eval --track``'s), no timing: the paths only."""
    _warm_up([runner], got.frames, warmup)
    runner.budgeted = not lockstep  # simulated time: no wall-clock budget, as flightpose eval --track
    n, period = len(got.frames), 1.0 / got.rate_hz
    offsets, span = release_offsets(got.stamps, got.starts, period)
    starts = set(got.starts)
    start = time.perf_counter()
    i, free_at, due, superseded = 0, start, start, 0

    def release_of(j: int) -> float:  # frame j's release (a cycled stream's pass j // n)
        return start + (j // n) * span + offsets[j % n]

    def begins_stream(j: int) -> bool:
        return j % n in starts and not (got.periodic and j // n)

    def within(j: int) -> bool:  # frame j is one of the run's
        return (frames is None or j < frames) and (
            duration_s is None or j == 0 or release_of(j) - start < duration_s
        )

    while within(i):
        if lockstep:
            runner.settle()
        elif (delay := release_of(i) - time.perf_counter()) > 0:
            time.sleep(delay)
        # newest wins, as serve's frame queue: a frame a later one has already followed is superseded
        new_stream = begins_stream(i)
        while not lockstep and within(i + 1) and release_of(i + 1) <= time.perf_counter():
            superseded += 1
            i += 1
            new_stream = new_stream or begins_stream(i)
        cycle, k = divmod(i, n)
        release = release_of(i)
        if new_stream:
            runner.new_stream()
        runner.queued += free_at > release
        runner.waits.append(max(0.0, time.perf_counter() - release) * 1e3)
        stamp = got.stamps[k] + (cycle * span if got.periodic else 0.0)
        runner.step(*got.frames[k], stamp=stamp, released=None if lockstep else release, index=k)
        free_at, due = time.perf_counter(), release
        _reference_in_slack(runner, i, release_of(i + 1))
        i += 1
    wall = max(free_at - start, due - start + period)
    _top_up_reference(runner)
    if lockstep:
        return 0.0, {"paced": False, "lockstep": True, "rate_hz": got.rate_hz, "frames": i, "wall_s": 0.0}
    pacing = {"paced": True, "rate_hz": got.rate_hz, "frames": i, "wall_s": wall}
    pacing |= {
        "queued_frames": runner.queued,
        "superseded_frames": superseded,
        "wait_ms": stats(runner.waits),
    }
    return wall, pacing


def _reference_in_slack(runner: Runner, i: int, next_release: float) -> None:
    """Time the session alone after frame ``i`` where the next frame is due late enough not to wait
    for it (a paced run's reference is taken in the camera's idle time)."""
    if runner.detector is None or i % SESSION_REFERENCE_EVERY:
        return
    ref = runner.session_reference
    need = SESSION_SLACK_RUNS * float(np.median(ref)) / 1e3 if ref else 0.025
    if next_release - time.perf_counter() > need:
        runner.time_session()


def _top_up_reference(runner: Runner) -> None:
    """After the frames: the session reference topped up to ``SESSION_REFERENCE_MIN`` runs, the
    detector free (where the camera's rate left too little slack between frames)."""
    if runner.detector is None:
        return
    runner.settle()
    while len(runner.session_reference) < SESSION_REFERENCE_MIN:
        runner.time_session()
