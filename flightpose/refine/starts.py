"""The start strategy of the refinement: which further starts a fit from the first start leads to.

The fit's basin is a few degrees and a few percent of range wide; the network's pose is not always in
it, and a box's silhouette does not always single out one fit.

- **Restarts** — a first start that does not converge is tried again along range (the network's largest
  error; ``RefineConfig.range_hypotheses``, the prior about the start), then turned 15° and 30° about each
  camera axis through the target (``RefineConfig.rotation_hypotheses``, the prior about the turned start:
  a network pose 15–35° off lies outside the basin); the first that converges wins, and the network's
  pose is kept when none does.
- **Alternative starts** — a fit that converged with a middling score may still be the wrong one of
  several self-consistent fits: a box seen nearly face-on with unlit sides shows the outline of its lit
  side, which a fit matches either with the dark sides where they are (their creases sampled) or with the
  box turned a few degrees so other sides show, at a longer range (which sides show flips with a few
  degrees of tilt, less than the network's error at far). Such a fit is tried again from the start tilted
  about the image axes, nearer in range (``RefineConfig.alternative_starts``), and the best-scoring
  converged fit is kept: its score, not the prior, tells them apart (measured on validation: of 98 frames
  the fit lost from the network's pose but held from the true one, the true basin scored higher in 79,
  the prior favoured it in 15).

Each further start runs only while the deadline leaves the time the first start took; ``fit`` is the
refiner's one start from a pose, the prior's translation about the first start's. Given a worker's
``submit`` / ``fetch`` (``flightpose.refine.pool``), the same rules read starts fitted there too: the
answer, and the starts counted, are the search's in one process.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from flightpose.refine.config import RefineConfig, RefineResult
from flightpose.refine.solver import exp_so3

__all__ = ["alternative_poses", "alternatives", "restart", "restart_starts"]

#: one further start: the fit from rotation R and translation t
Fit = Callable[[np.ndarray, np.ndarray], RefineResult]
#: a further start sent to a worker (``flightpose.refine.pool``): its job number, or None
Submit = Callable[[np.ndarray, np.ndarray], int | None]
#: that job's result (its start's pose given, to fit here if the worker is gone), or None: out of time
Fetch = Callable[[int | None, np.ndarray, np.ndarray], RefineResult | None]


def _no_time_for(one: float, deadline: float | None) -> bool:
    """Whether ``deadline`` (``time.perf_counter`` seconds) leaves less than ``one`` second."""
    return deadline is not None and time.perf_counter() + one > deadline


def restart_starts(R0: np.ndarray, c: RefineConfig) -> list[tuple[np.ndarray, float, bool]]:
    """The restarts in turn, as (rotation, range factor, turned): along range (the prior about the
    start), then turned (the prior about the turned start)."""
    starts = [(R0, factor, False) for factor in c.range_hypotheses]
    starts += [(exp_so3(np.radians(angles)) @ R0, 1.0, True) for angles in c.rotation_hypotheses]
    return starts


def restart(
    fit: Fit,
    c: RefineConfig,
    R0: np.ndarray,
    t0: np.ndarray,
    best: RefineResult,
    one: float,
    deadline,
    submit: Submit | None = None,
    fetch: Fetch | None = None,
) -> tuple[RefineResult, int]:
    """A fit ``best`` from (R0, t0) that did not converge (``one`` the seconds it took) tried again from
    the restarts (``restart_starts``): the first that converges, else the best-scoring; and the restarts
    fitted. With a worker (``submit``, ``fetch``: ``flightpose.refine.pool``) in waves of two, the first of
    each there and the second here, the rule read over each wave in order: the same answer, one start's
    time a wave."""
    order = [(R, t0 * factor, factor, turned) for R, factor, turned in restart_starts(R0, c)]
    width = 1 if submit is None else 2
    fitted = 0
    for w in range(0, len(order), width):
        if _no_time_for(one, deadline):
            return replace(best, out_of_time=True), fitted
        wave = order[w : w + width]
        if submit is None:
            results = [fit(wave[0][0], wave[0][1])]
        else:
            job = submit(wave[0][0], wave[0][1])
            mine = fit(wave[1][0], wave[1][1]) if len(wave) > 1 and not _no_time_for(one, deadline) else None
            results = [fetch(job, wave[0][0], wave[0][1]), mine][: len(wave)]
        for (_, _, factor, turned), res in zip(wave, results, strict=True):
            if res is None:
                return replace(best, out_of_time=True), fitted
            fitted += 1
            res = replace(res, hypothesis=factor)
            if res.converged:
                return replace(res, turned=turned), fitted
            if res.score > best.score:
                best = res
    return best, fitted


def alternative_poses(R0: np.ndarray, t0: np.ndarray, c: RefineConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """The alternative starts from the network's pose (R0, t0), in their order (``alternative_starts``)."""
    return [
        (exp_so3(np.radians([rx, ry, rz])) @ R0, t0 * factor) for rx, ry, rz, factor in c.alternative_starts
    ]


def alternatives(
    fit: Fit,
    c: RefineConfig,
    R0: np.ndarray,
    t0: np.ndarray,
    best: RefineResult,
    one: float,
    deadline,
    jobs: dict[int, int | None] | None = None,
    fetch: Fetch | None = None,
) -> tuple[RefineResult, int]:
    """A converged fit ``best`` (from (R0, t0); ``one`` the seconds it took) tried again from the
    alternative starts while its score is under ``alternatives_below`` (``RefineConfig``): the
    best-scoring converged fit, by ``alternative_margin``; and the starts the rule examined. ``jobs``: the
    alternatives (by number) already fitting in a worker, ``fetch``-ed when the rule reaches them; the
    others are fitted here then, each while ``deadline`` leaves the time the first start took — so a
    worker's alternative that ends the search spares this process its next fit, and a worker's start
    fitted on speculation that the search ended before is not counted."""
    jobs = jobs or {}
    examined = 0
    for k, (R, t) in enumerate(alternative_poses(R0, t0, c)):
        if best.score >= c.alternatives_below:
            break
        if k in jobs:
            res = fetch(jobs[k], R, t)
        else:
            res = None if _no_time_for(one, deadline) else fit(R, t)
        if res is None:
            return replace(best, out_of_time=True), examined
        examined += 1
        if res.converged and res.score >= best.score + c.alternative_margin:
            best = replace(res, hypothesis=c.alternative_starts[k][3], alternative=True)
    return best, examined
