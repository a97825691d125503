"""A second process for the refinement's further starts (``StartPool``): acquisition on two cores.

A single frame's refinement is its first start and, when that converges with a middling score, up to
three alternative starts (``flightpose.refine.starts``) — four fits one after another on the frames
that make the acquisition's latency tail. Every alternative start is a fit from the network's pose,
independent of the first start's result: only the decision to use it waits for that. Python threads
cannot share the fits (the many small numpy calls hold the GIL: two threads ran 0.8× as fast as one),
so the pool is one worker *process* holding a copy of the refiner:

- the frame is copied once into one of two shared-memory slots (alternating frame by frame, so the
  worker may still finish the last frame's job on its slot while this frame is written to the other);
- the first alternative is submitted *before* the first start runs (speculatively: dropped when the
  first start scores above the bar or does not converge), the others shared between this process and
  the worker (the worker's even-numbered ones submitted at once, this process's odd ones fitted when the
  rule reaches them, so an alternative of the worker's that ends the search spares it a fit); a first start that does not converge has its restarts fitted in waves of two, one here and
  one there; the starts' rule is then applied to their results in their order, so a frame's answer is
  the sequential search's, bit for bit, wherever the deadline leaves every start its time;
- a job carries the frame's deadline: the worker's fit stops at it as this process's would; the jobs a
  frame's search ended without (its speculative start, when the first start settles the frame) are
  dropped (``StartPool.drop``): the worker stops them at their next iteration rather than spend the
  core on them while this process goes on to the next frame;
- a worker that has died, or does not answer by the deadline, is not waited for: its starts count as
  out of time (``RefineResult.out_of_time``); a dead worker's pool, or one whose job without a deadline
  took over ``STALL_S``, or that ``LATE_IN_A_ROW`` deadlines in a row found unanswered, answers ``alive``
  False (the worker stopped), after which the refiner fits every start itself.

The worker runs with one thread (OpenCV's and numpy's pools) and is a daemon: it ends with its parent.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import time
from multiprocessing import shared_memory

import numpy as np

from flightpose.core.threads import limit_threads
from flightpose.core.workers import as_worker, end_process
from flightpose.refine import edge_search

__all__ = ["StartPool"]

#: How long ``StartPool`` waits for the worker to come up (s): it imports numpy and OpenCV.
START_TIMEOUT_S = 60.0
#: How long a job without a deadline may take (s) before its worker is taken for hung and stopped: a
#: start takes tens of milliseconds.
STALL_S = 10.0
#: Waits in a row that a deadline ended without an answer after which the worker is taken for hung.
LATE_IN_A_ROW = 3


def _work(refiner, conn, dropped) -> None:  # pragma: no cover - runs in the worker process
    """The worker's loop: (job, slot name, shape, dtype, K, R, t, info, prior_t, deadline) → (job, result);
    a job numbered at most ``dropped.value`` (shared with the parent) stops at its next iteration."""
    as_worker()
    limit_threads(1)
    edge_search.warm()  # an unpickled refiner did not run its constructor: its kernels loaded here
    slots: dict[str, shared_memory.SharedMemory] = {}
    conn.send("ready")
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if msg is None:
            break
        job, name, shape, dtype, K, R, t, info, prior_t, deadline = msg
        if name not in slots:
            slots[name] = shared_memory.SharedMemory(name=name)  # the parent's resource tracker: shared
        image = np.ndarray(shape, dtype, buffer=slots[name].buf)
        try:
            res = refiner._refine_one(
                image,
                K,
                R,
                t,
                info,
                prior_t=prior_t,
                deadline=deadline,
                stop=lambda job=job: dropped.value >= job,
            )
        except Exception as exc:  # a fit that raises answers as one that failed, the reason kept
            res = exc
        conn.send((job, res))
    for shm in slots.values():
        shm.close()


class StartPool:
    """One worker process that fits further starts of a ``Refiner`` (module docstring)."""

    def __init__(self, refiner):
        # the settings the worker's copy fits with: a refiner whose config is replaced later does not
        # share its starts (``Refiner._shares``)
        self.config = refiner.config
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        # the jobs numbered up to this one are no longer wanted (``drop``): the worker stops fitting them
        self._dropped = ctx.RawValue("q", -1)
        self._proc = ctx.Process(
            target=_work, args=(refiner, child, self._dropped), daemon=True, name="flightpose-refine"
        )
        self._proc.start()
        child.close()
        self._slots: list[shared_memory.SharedMemory | None] = [None, None]
        self._turn = 0
        self._frame: tuple[str, tuple, str] | None = None
        self._jobs = itertools.count()
        self._done: dict[int, object] = {}
        self._pending: set[int] = set()
        self.submitted = 0  # the starts sent to the worker
        self._late = 0  # waits in a row the deadline ended unanswered
        self.alive = self._conn.poll(START_TIMEOUT_S) and self._recv() == "ready"

    def _recv(self):
        try:
            return self._conn.recv()
        except (EOFError, OSError):
            self.alive = False
            return None

    def load(self, image: np.ndarray) -> None:
        """Copy ``image`` (the frame the next jobs fit) into the next slot; the answers of jobs no one
        waited for (the last frames' unused speculative starts) are read off the pipe first."""
        while self.alive and self._pending and self._conn.poll(0):
            got = self._recv()
            if got is not None:
                self._pending.discard(got[0])
        self._done.clear()
        self._turn = 1 - self._turn
        shm = self._slots[self._turn]
        if shm is None or shm.size < image.nbytes:
            if shm is not None:
                shm.close()
                shm.unlink()
            shm = shared_memory.SharedMemory(create=True, size=max(int(image.nbytes), 1))
            self._slots[self._turn] = shm
        np.ndarray(image.shape, image.dtype, buffer=shm.buf)[...] = image
        self._frame = (shm.name, image.shape, image.dtype.str)

    def drop(self) -> None:
        """The jobs submitted so far are no longer wanted (a frame's search ended without them: its
        speculative start): the worker stops each at its next iteration, so it does not spend the
        core on them while this process goes on to the next frame. Their answers are read off the pipe
        and dropped as ever; no later job is touched."""
        if self._pending:  # never lowered: a job once dropped stays dropped
            self._dropped.value = max(self._dropped.value, max(self._pending))

    def submit(self, K, R, t, info, prior_t, deadline) -> int | None:
        """Queue one start on the loaded frame; its job number, or None when the worker is gone."""
        if not self.alive or self._frame is None:
            return None
        job = next(self._jobs)
        name, shape, dtype = self._frame
        try:
            self._conn.send((job, name, shape, dtype, K, R, t, info, prior_t, deadline))
        except (BrokenPipeError, OSError):
            self.alive = False
            return None
        self._pending.add(job)
        self.submitted += 1
        return job

    def result(self, job: int | None, deadline: float | None):
        """The ``RefineResult`` of ``job``, waiting no later than ``deadline`` (``time.perf_counter``
        seconds; a little after it, for the worker's fit stops there too); None when it has none."""
        if job is None:
            return None
        while job in self._pending:
            wait = STALL_S if deadline is None else max(deadline - time.perf_counter(), 0.0) + 0.05
            if not self.alive or not self._conn.poll(wait):
                self._late += 1
                hung = deadline is None or self._late >= LATE_IN_A_ROW
                if hung or not self._proc.is_alive():  # hung or gone: every start fitted here from now on
                    self._stop(polite=False)
                return None
            self._late = 0
            got = self._recv()
            if got is None:
                return None
            done, res = got
            self._pending.discard(done)
            self._done[done] = res
        res = self._done.pop(job, None)
        # answers for jobs no one asked for again (a frame's speculative start it did not use) are dropped
        self._done = {k: v for k, v in self._done.items() if k > job}
        return None if isinstance(res, Exception) else res

    def _stop(self, polite: bool = True) -> None:
        """The worker ended (``core.workers.end_process``; ``polite`` False: killed at once, a hung
        worker); the pool no longer alive."""
        end_process(self._proc, self._conn, None, polite=polite)
        self.alive = False

    def close(self) -> None:
        """Stop the worker and free the slots."""
        self._stop()
        self._conn.close()
        for shm in self._slots:
            if shm is not None:
                shm.close()
                shm.unlink()
        self._slots = [None, None]
