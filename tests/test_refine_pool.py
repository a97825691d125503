"""The refinement's start pool (flightpose.refine.pool): a network start's alternative starts fitted in a
worker process answer exactly what the sequential search answers, and a worker that dies costs nothing
but the time."""

from __future__ import annotations

import os
import signal
from dataclasses import replace
from multiprocessing import shared_memory

import numpy as np
import pytest

from flightpose.measure.metrics import add
from flightpose.refine.config import RefineConfig
from flightpose.refine.pool import StartPool
from flightpose.refine.refiner import Refiner
from flightpose.refine.solver import exp_so3 as _exp_so3
from sim_link.scene import render_frame
from sim_link.target import PLY_SUBDIVISIONS, build_swisscube
from tests.test_refine import BAND_MM, D, _face_on_with_dark_sides, _perturbed, _state
from tests.test_refine import refiner as refiner  # noqa: F401 - the module's fixture

FULL = RefineConfig(prior_rotation_scale=1.0, region_temperature=None)


@pytest.fixture
def pooled(refiner):  # noqa: F811
    """A refiner (the alternatives' scenario's settings) with a live start pool; closed after."""
    r = Refiner(refiner.model, FULL, band_mm=BAND_MM)
    r.pool = StartPool(r)
    assert r.pool.alive
    yield r
    r.pool.close()


def test_the_pool_answers_what_the_sequential_search_answers(pooled):
    """The face-on box whose alternative start wins (tests/test_refine.py): with the pool the same
    pose, score, covariance and start count to the bit; so too with every alternative tried (the bar
    above any score), and on a frame whose first start clears the bar (the speculative start dropped)."""
    frame, R0, t0 = _face_on_with_dark_sides()
    sequential = Refiner(pooled.model, FULL, band_mm=BAND_MM)
    res = pooled.refine(frame.image, frame.K, R0, t0)
    assert res.converged and res.alternative and res.starts > 1 and pooled.pool.submitted >= 1
    assert res.same_answer(sequential.refine(frame.image, frame.K, R0, t0))
    assert add(res.R, res.t, frame.R, frame.t_mm, build_swisscube(PLY_SUBDIVISIONS).vertices) / D < 0.05
    every = replace(FULL, alternatives_below=1.01)
    pooled.config = pooled.features.config = every  # settings the worker's copy does not have: not shared
    assert not pooled._shares(None, None, None)
    pooled.pool.close()
    pooled.pool = StartPool(pooled)
    sequential.config = sequential.features.config = every
    res = pooled.refine(frame.image, frame.K, R0, t0)
    assert res.starts == 1 + len(every.alternative_starts) and pooled.pool.submitted == 2
    assert res.same_answer(sequential.refine(frame.image, frame.K, R0, t0))
    pooled.config = pooled.features.config = sequential.config = sequential.features.config = FULL
    pooled.pool.close()
    pooled.pool = StartPool(pooled)
    plain = render_frame(_state(False, 3.0))
    R1, t1 = _perturbed(plain.R, plain.t_mm)
    a, b = pooled.refine(plain.image, plain.K, R1, t1), sequential.refine(plain.image, plain.K, R1, t1)
    assert (
        a.converged and a.starts == 1 and a.same_answer(b) and pooled.pool.submitted == 1
    )  # the speculative one
    # a track's prediction (restarts off, or the loop's bounded alternatives) does not use the pool
    assert not pooled._shares(False, None, None) and not pooled._shares(None, True, 1.0)


def test_the_restarts_shared_in_waves_answer_what_the_sequential_search_answers(refiner):  # noqa: F811
    """A start 28° off (tests/test_refine.py): no range hypothesis converges, a turned start does; in
    waves of two (the worker's and this process's) the same turned fit and the same restart count."""
    frame = render_frame(_state(False, 2.0))
    R0 = _exp_so3(np.radians([0.0, 0.0, 28.0])) @ frame.R
    t0 = frame.t_mm * 1.01
    sequential = refiner.refine(frame.image, frame.K, R0, t0)
    pooled = Refiner(refiner.model, refiner.config, band_mm=BAND_MM)
    pooled.pool = StartPool(pooled)
    try:
        res = pooled.refine(frame.image, frame.K, R0, t0)
        assert pooled.pool.alive and pooled.pool.submitted >= 1 + (sequential.starts - 1) // 2
    finally:
        pooled.pool.close()
    assert sequential.converged and sequential.turned and sequential.starts > 3
    assert res.same_answer(sequential) and res.turned and res.hypothesis == sequential.hypothesis


def test_a_dead_worker_leaves_the_answer_to_this_process(pooled):
    """The worker killed between frames: the refinement fits its starts itself, the same answer."""
    frame, R0, t0 = _face_on_with_dark_sides()
    before = pooled.refine(frame.image, frame.K, R0, t0)
    pooled.pool._proc.kill()
    pooled.pool._proc.join(timeout=5.0)
    after = pooled.refine(frame.image, frame.K, R0, t0)
    assert before.same_answer(after)
    assert not pooled.pool.alive and not pooled._shares(None, None, None)


def test_a_hung_worker_is_stopped_and_its_starts_fitted_here(pooled, monkeypatch):
    """A job without a deadline that the worker does not answer within ``STALL_S``: the worker is
    stopped, the pool no longer alive, the start fitted in this process — the same answer."""
    import flightpose.refine.pool as pool_module

    frame, R0, t0 = _face_on_with_dark_sides()
    before = pooled.refine(frame.image, frame.K, R0, t0)
    monkeypatch.setattr(pool_module, "STALL_S", 0.0)
    os.kill(pooled.pool._proc.pid, signal.SIGSTOP)  # alive, answering nothing
    try:
        after = pooled.refine(frame.image, frame.K, R0, t0)
    finally:
        if pooled.pool._proc.is_alive():
            os.kill(pooled.pool._proc.pid, signal.SIGCONT)
    assert before.same_answer(after) and not pooled.pool.alive and not pooled.pool._proc.is_alive()


def test_a_worker_that_misses_its_deadlines_is_stopped_after_a_few(pooled):
    """Within a deadline a worker's unanswered start counts as out of time; the ``LATE_IN_A_ROW``-th
    such wait in a row takes the worker for hung: killed at once, and every later frame's starts fitted
    here."""
    import time

    from flightpose.refine.pool import LATE_IN_A_ROW

    frame, R0, t0 = _face_on_with_dark_sides()
    os.kill(pooled.pool._proc.pid, signal.SIGSTOP)
    try:
        for k in range(LATE_IN_A_ROW):
            assert pooled.pool.alive
            started = time.perf_counter()
            res = pooled.refine(frame.image, frame.K, R0, t0, deadline=started + 0.5)
            assert res.out_of_time and time.perf_counter() - started < 1.5, k
        assert not pooled.pool.alive
        res = pooled.refine(frame.image, frame.K, R0, t0, deadline=time.perf_counter() + 5.0)
        assert res.converged and res.alternative and not res.out_of_time
    finally:
        if pooled.pool._proc.is_alive():
            os.kill(pooled.pool._proc.pid, signal.SIGCONT)
    assert not pooled.pool._proc.is_alive()


def test_close_stops_the_worker_and_frees_the_frame_slots(pooled):
    frame, R0, t0 = _face_on_with_dark_sides()
    pooled.refine(frame.image, frame.K, R0, t0)
    pool = pooled.pool
    names = [s.name for s in pool._slots if s is not None]
    assert names
    pool.close()
    assert not pool.alive and not pool._proc.is_alive()
    for name in names:
        with pytest.raises(FileNotFoundError):
            shared_memory.SharedMemory(name=name)
    pool.close()  # twice is harmless


def test_a_search_ended_by_its_first_start_drops_the_speculative_one(pooled):
    """A first start that clears the bar ends the search: the alternative submitted on speculation is
    dropped (``StartPool.drop``), so the worker does not go on fitting it."""
    plain = render_frame(_state(False, 3.0))
    R1, t1 = _perturbed(plain.R, plain.t_mm)
    res = pooled.refine(plain.image, plain.K, R1, t1)
    assert res.converged and res.starts == 1 and pooled.pool.submitted == 1
    assert pooled.pool._dropped.value == 0  # job 0, the speculative start


def test_a_dropped_start_stops_in_the_worker_and_no_later_one_does(pooled):
    """A frame's search that ended without its worker's starts drops them (``StartPool.drop``): the
    worker stops each at its next iteration (out of time, no iteration run when dropped before it
    began), and the next frame's start runs in full."""
    frame, R0, t0 = _face_on_with_dark_sides()
    pool = pooled.pool
    pool.load(frame.image)
    os.kill(pool._proc.pid, signal.SIGSTOP)  # the job queued, not yet begun
    try:
        dropped = pool.submit(frame.K, R0, t0, None, t0, None)
        pool.drop()
    finally:
        os.kill(pool._proc.pid, signal.SIGCONT)
    res = pool.result(dropped, None)
    assert res.out_of_time and res.iterations == 0
    pool.load(frame.image)
    kept = pool.result(pool.submit(frame.K, R0, t0, None, t0, None), None)
    alone = Refiner(pooled.model, FULL, band_mm=BAND_MM)._refine_one(frame.image, frame.K, R0, t0, prior_t=t0)
    assert not kept.out_of_time and kept.iterations > 0 and kept.same_answer(alone)
