"""The network's path beside the tracking loop: a detector that does not hold up the frame.

In tracking mode (``flightpose.loop.flight_loop``) each frame is answered by the refinement started from
the pose filter's prediction — decode, ~10–20 ms of edges, the filter — while the network's whole
single-frame path (wide pass → fovea views → refinement, ~40–60 ms on 2 cores) runs here, on the
newest frame it is free to take. Its pose comes back a few frames later and is fused at its own
frame's stamp (``Tracker.update_late``): it anchors what the edges leave free (a box's silhouette
constrains some rotations weakly) and restarts a track the edges lost, without ever being on the
frame's critical path. This is how rendezvous navigation is flown: a detector at its own rate for
acquisition and integrity, a model-based tracker at frame rate for precision.

Two detectors with one interface (``submit`` when ``idle``, ``poll`` for finished results). A frame
goes in as its pixels, or — where the loop decoded it to grey for the refinement — as the colour
JPEG/PNG the camera sent (``encoded``), which the detector decodes itself, off the frame's path.



- :class:`ProcessDetector`: the flight one. A worker process (its own ONNX session and thread pools,
  by default one thread at a lower priority, so the frame's thread keeps its core and the GIL is never
  shared), fed through one shared-memory frame buffer and a pipe.
- :class:`InlineDetector`: runs a submitted frame at once and hands its result over at the next poll:
  the loop of a detector that finishes within one frame period, deterministic, for evaluation.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections import deque
from dataclasses import dataclass, field
from multiprocessing import shared_memory
from typing import Any, NamedTuple

import numpy as np

from flightpose.core.workers import as_worker, end_process
from flightpose.estimate.record import FrameRecord


class Detection(NamedTuple):
    """A finished detector run: the frame's key (its stamp), the single-frame path's pose and record,
    and the seconds it took in the detector."""

    key: float
    estimate: Any  # flightpose.estimate.fusion.PoseEstimate
    record: FrameRecord
    seconds: float


@dataclass
class DetectorStats:
    submitted: int = 0
    finished: int = 0
    errors: int = 0
    last_error: str = ""
    seconds: deque[float] = field(default_factory=lambda: deque(maxlen=64), repr=False)  # the last 64 runs

    def add(self, seconds: float) -> None:
        self.finished += 1
        self.seconds.append(seconds)


class InlineDetector:
    """The detector of a frame period that covers its run: ``submit`` runs the estimator now, the
    result is ``poll``'s at the next frame (a lag of exactly one frame, whatever the machine)."""

    def __init__(self, estimator):
        self.estimator = estimator
        self.stats = DetectorStats()
        self._done: list[Detection] = []

    def idle(self) -> bool:
        return not self._done

    def submit(self, key: float, image: np.ndarray, K: np.ndarray, encoded=None) -> bool:
        if self._done:
            return False
        t0 = time.perf_counter()
        estimate, record = self.estimator.estimate(
            image if encoded is None else decode_colour(encoded), K, answer=False
        )  # fused by the loop's filter: the fit's own covariance
        seconds = time.perf_counter() - t0
        self.stats.submitted += 1
        self.stats.add(seconds)
        self._done.append(Detection(float(key), estimate, record, seconds))
        return True

    def poll(self) -> list[Detection]:
        out, self._done = self._done, []
        return out

    def clear(self) -> None:
        self._done = []

    def close(self) -> None:
        self._done = []


class ProcessDetector:
    """The single-frame path in a worker process. ``model_path`` and ``estimator_kwargs`` (those of
    ``flightpose.estimate.pipeline.Estimator``: fovea_config, refine, refine_config, …) build the worker's own
    estimator; ``threads`` bounds its ORT, OpenCV and BLAS pools; ``nice`` lowers its priority so the
    frame's thread wins a contended core. The worker starts at once and takes frames once loaded
    (``ready``); until then, and while it runs a frame, ``submit`` declines (returns False)."""

    def __init__(
        self,
        model_path: str | os.PathLike,
        threads: int = 1,
        nice: int = 5,
        estimator_kwargs: dict[str, Any] | None = None,
    ):
        ctx = mp.get_context("spawn")  # a fork would copy the parent's ORT session and thread pools
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_worker,
            args=(child, str(model_path), int(threads), int(nice), dict(estimator_kwargs or {})),
            name="flightpose-detector",
            daemon=True,
        )
        self._proc.start()
        child.close()
        self.stats = DetectorStats()
        self.ready = False
        self._busy = False
        self._shm: shared_memory.SharedMemory | None = None
        self._pending: list[Detection] = []
        self._stale = 0  # results of frames submitted before the last clear() still to come

    def _pump(self) -> None:
        while self._conn.poll():
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                self.stats.last_error = "the detector process ended"
                self._busy = False
                return
            kind = msg[0]
            if kind == "ready":
                self.ready = True
                continue
            self._busy = False
            if kind == "error":
                self.stats.errors += 1
                self.stats.last_error = msg[2]
                continue
            _, key, estimate, record, seconds = msg
            self.stats.add(seconds)
            if self._stale:
                self._stale -= 1
                continue
            self._pending.append(Detection(key, estimate, record, seconds))

    def alive(self) -> bool:
        return self._proc.is_alive()

    def idle(self) -> bool:
        self._pump()
        return self.ready and not self._busy and self._proc.is_alive()

    def submit(self, key: float, image: np.ndarray, K: np.ndarray, encoded=None) -> bool:
        """Offer a frame (False: busy or not ready). ``encoded``: the frame's colour JPEG/PNG bytes,
        sent instead of ``image`` and decoded in the worker."""
        if not self.idle():
            return False
        compressed = encoded is not None
        image = np.frombuffer(encoded, np.uint8) if compressed else np.ascontiguousarray(image)
        if self._shm is None or self._shm.size < image.nbytes:
            self._release()
            self._shm = shared_memory.SharedMemory(create=True, size=max(image.nbytes, 1))
        np.ndarray(image.shape, image.dtype, buffer=self._shm.buf)[...] = image
        K = np.asarray(K, np.float64).reshape(3, 3)
        self._conn.send(("frame", float(key), self._shm.name, image.shape, image.dtype.str, K, compressed))
        self._busy = True
        self.stats.submitted += 1
        return True

    def poll(self) -> list[Detection]:
        self._pump()
        out, self._pending = self._pending, []
        return out

    def clear(self) -> None:
        """Forget finished results and the one in flight (a new stream: they belong to the old one)."""
        self._pump()
        self._pending = []
        self._stale = 1 if self._busy else 0

    def wait_ready(self, timeout_s: float = 60.0) -> bool:
        """Block until the worker has loaded its model (or died, or ``timeout_s`` passed)."""
        end = time.monotonic() + timeout_s
        while not self.ready and self._proc.is_alive() and time.monotonic() < end:
            if self._conn.poll(0.05):
                self._pump()
        return self.ready

    def _release(self) -> None:
        if self._shm is not None:
            self._shm.close()
            self._shm.unlink()
            self._shm = None

    def close(self) -> None:
        """Stop the worker: asked to when it is serving (it ends after its frame), ended when it is
        still loading (it reads no message until loaded). Closing twice is closing once."""
        if self._conn.closed:
            return
        self._pump()
        end_process(self._proc, self._conn, ("stop",), asked_s=5.0, polite=self.ready)
        self._conn.close()
        self._release()


def decode_colour(encoded) -> np.ndarray:
    """A colour JPEG/PNG's BGR pixels (its header was checked when the frame was received)."""
    import cv2

    image = cv2.imdecode(np.frombuffer(encoded, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"encoded: cv2.imdecode could not read {len(encoded)} bytes as a colour image")
    return image


def _worker(conn, model_path: str, threads: int, nice: int, estimator_kwargs: dict[str, Any]) -> None:
    """The detector process: load, announce, then one frame at a time until told to stop."""
    from flightpose.core.threads import limit_threads
    from flightpose.estimate.model import load_model
    from flightpose.estimate.pipeline import Estimator

    as_worker()
    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass
    limit_threads(threads)
    estimator = Estimator(load_model(model_path, threads=threads), **estimator_kwargs)
    conn.send(("ready",))
    shm, name = None, ""
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if msg[0] == "stop":
            break
        _, key, shm_name, shape, dtype, K, compressed = msg
        if shm_name != name:
            if shm is not None:
                shm.close()
            # the parent owns and unlinks the segment (this process shares its resource tracker,
            # where attaching registers the same name again: one entry, the parent's unlink clears it)
            shm, name = shared_memory.SharedMemory(name=shm_name), shm_name
        image = np.ndarray(shape, np.dtype(dtype), buffer=shm.buf)
        t0 = time.perf_counter()
        try:
            estimate, record = estimator.estimate(
                decode_colour(image) if compressed else image, K, answer=False
            )
            conn.send(("result", key, estimate, record, time.perf_counter() - t0))
        except Exception as exc:  # one bad frame must not end the detector
            conn.send(("error", key, f"{type(exc).__name__}: {exc}"))
        del image
    if shm is not None:
        shm.close()
    conn.close()
