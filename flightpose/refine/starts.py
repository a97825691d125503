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
refiner's one start from a pose, the prior's translation about the first start's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from flightpose.refine.config import RefineConfig, RefineResult
from flightpose.refine.solver import exp_so3

__all__ = ["alternatives", "restart", "restart_starts"]

#: one further start: the fit from rotation R and translation t
Fit = Callable[[np.ndarray, np.ndarray], RefineResult]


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
    fit: Fit, c: RefineConfig, R0: np.ndarray, t0: np.ndarray, best: RefineResult, one: float, deadline
) -> RefineResult:
    """A fit ``best`` from (R0, t0) that did not converge (``one`` the seconds it took) tried again from
    the restarts (``restart_starts``): the first that converges, else the best-scoring."""
    for R, factor, turned in restart_starts(R0, c):
        if _no_time_for(one, deadline):
            return replace(best, out_of_time=True)
        res = replace(fit(R, t0 * factor), hypothesis=factor)
        if res.converged:
            return replace(res, turned=turned)
        if res.score > best.score:
            best = res
    return best


def alternatives(
    fit: Fit, c: RefineConfig, R0: np.ndarray, t0: np.ndarray, best: RefineResult, one: float, deadline
) -> RefineResult:
    """A converged fit ``best`` (from (R0, t0); ``one`` the seconds it took) tried again from the
    alternative starts while its score is under ``alternatives_below`` (``RefineConfig``): the
    best-scoring converged fit, by ``alternative_margin``."""
    for rx, ry, rz, factor in c.alternative_starts:
        if best.score >= c.alternatives_below:
            break
        if _no_time_for(one, deadline):
            return replace(best, out_of_time=True)
        R = exp_so3(np.radians([rx, ry, rz])) @ R0
        res = fit(R, t0 * factor)
        if res.converged and res.score >= best.score + c.alternative_margin:
            best = replace(res, hypothesis=factor, alternative=True)
    return best
