"""The refinement's settings and result: ``RefineConfig`` (defaults measured on validation) and
``RefineResult``, what one refinement answers.

Plain values only, so that what reads them (the pipeline, the evaluation) loads no image code; the
artifact's refinement key, ``RefineSpec``, lives with the edge model it describes
(``flightpose.refine.edge_model``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["RefineConfig", "RefineResult"]


def _axis_turns(degrees: tuple[float, ...]) -> tuple[tuple[float, float, float], ...]:
    """Turns about the camera's x, y, z axes, (angle, 0, 0), (−angle, 0, 0), (0, angle, 0), … for each angle
    in ``degrees`` in turn (``RefineConfig.rotation_hypotheses``)."""
    return tuple(
        tuple(sign * a if k == axis else 0.0 for k in range(3))
        for a in degrees
        for axis in range(3)
        for sign in (1.0, -1.0)
    )


@dataclass(frozen=True)
class RefineConfig:
    """Refinement settings (defaults measured on validation; see models/cube.md)."""

    search_px: int = 6  # half-length of each search line, pixels of the level
    sample_px: float = 1.0  # spacing of the samples along each search line, pixels of the level
    step_px: float = 2.0  # sample spacing along the contour, pixels of the level (at most max_points)
    max_points: int = 320
    coarse_px: float = 80.0  # the coarsest level shows the target about this wide
    fine_px: float = 400.0  # the finest level used shows it at most this wide (a near target: level 1+)
    iterations: int = 8  # per level
    resample_px: float = 1.0  # the silhouette is re-sampled once the pose has moved this far
    stop_px: float = 0.05  # a step that moves no contour point more than this ends the level
    outer_px: float = 1.5  # visibility test: mask probed this far outside / inside the point
    min_width_px: float = 4.0  # a part narrower than this on the image gives no contour points
    tukey_c: float = 4.685
    min_sigma_px: float = 0.35
    damping: float = 1e-3
    noise_k: float = 3.0  # an edge is found when |g| exceeds this many noise deviations
    # Shading: a flat region (a box side) whose contrast to the background (unseen_percentile) is less
    # than this fraction of the most contrasted seen region's is *unseen* (an unlit side against black
    # space): its outer edges give no image edge, so they are not sampled; its creases with seen regions
    # are, as the outline of what the image shows. None: geometry alone.
    # Measured on validation (valwide, 200 frames from the network's poses): from the true pose, the
    # frames beyond 4 d that the fit loses fall from 10 to 2 of 134; from the network's pose 107 → 109
    # of 134 within ADD-0.1d at 5 → 8 iterations, on a second valwide subset 160 → 165 of 193 and on
    # trackval 122 → 124 of 150.
    unseen_contrast: float | None = 0.15
    # ... a region's contrast: this percentile of its interior pixels' contrast to the background (None,
    # or fewer interior pixels than region_min_px: its mean colour's). A side whose panels are the colour
    # of the Earth behind it has the background's mean while its rails outline it: judged by its mean it
    # was unseen, its outer edges left out and the fit pulled 4-7 % nearer. Measured on validation (single
    # frames from cached network poses, ADD-0.1d all), mean -> 85th percentile: seeds 7103 95.4 -> 95.0,
    # 7101 79.7 -> 81.6, 7105 88.1 -> 89.7, the Earth in every sequence (7109) 82.9 -> 91.9 (its
    # Earth-behind frames 45 -> 100); the 80th / 90th / 95th percentile and the larger of mean and
    # percentile each lower on the four sets together.
    unseen_percentile: float | None = 85.0
    # A colour frame whose background around the target is at least this bright (linear luminance; the
    # ocean ~0.03, black space ~0) is read along the colour direction from the background to the target's
    # band (``roi_pyramid.band_contrast``) instead of luminance: a grey rail on a blue ocean has no
    # luminance step, its inner edge takes the silhouette's place and the range comes out long (the demo's
    # approach at 6.6-7.1 d, from the true pose: +1.8 to +4.4 % -> +0.2 to +0.8 %). None: luminance always.
    # Measured on validation (ADD-0.1d; black-space frames unchanged on every set): the loop (eval
    # --track, the served answers) 7109 92.1 -> 92.9 (its Earth-behind frames 91.7 -> 95.8), 7105 94.2
    # -> 94.2, 7101 87.9 -> 87.5; single frames 90.0 -> 90.4, 92.9 -> 92.5, 86.7 -> 86.7. The
    # distance from the background's colour instead (every edge a step up: the panel's inner edge then
    # captures the search) 91.7 / 91.2 / 87.5 single frames; the band's colour from the second inner
    # ring (the blur mixes the panel in at far) 90.8 / 92.5 / 85.8 (docs/results.md).
    colour_background_min: float | None = 0.01
    region_min_px: int = 6  # a region covering fewer pixels of the level is not judged
    crease_min_cos: float = 0.1  # ... and a crease is sampled only where both faces are seen this well
    # The region term (flightpose.refine.region): each candidate edge along a search line weighted by how
    # well the frame's appearance agrees that the target lies inside it and the background outside it
    # (colour histograms of the target and a ring region_ring_px wide around it, per level), tempered by
    # region_temperature (None: the edges alone), × region_coarse_factor for each level above the finest
    # (a coarse level's lines reach across faces: at the finest level's temperature the region pulled a
    # fit from the true pose off by 0.02 d in a black-space frame); log-odds clipped at ±region_clip.
    # Measured on validation, single frames from cached network poses, ADD-0.1d all: three fresh sets
    # (40 approaches each, two with the Earth in view in every sequence) 76.9 / 85.9 / 93.8 (edges
    # alone) → 80.0 / 88.1 / 95.4; the Earth-behind frames 80.6 → 83.3 and 66.1 → 76.8; temperature 2:
    # −0.3 / — / −0.4, 4: +0.0 / — / −0.4; the coarse factor 1: +0.3 / +0.3 / 0.0 (and the black-space
    # fit above lost), the region at the finest level only: −0.6 / +0.3 / 0.0 (and a face-on box's
    # true basin lost). Held out (80 approaches each, seeds nothing had used): 85.6 → 88.8 with the Earth in
    # every sequence (its Earth-behind frames 72.0 → 87.9), 88.8 → 89.6 with the scenes' own sky
    # (docs/method.md, "Region term").
    region_temperature: float | None = 3.0
    region_coarse_factor: float = 2.0
    region_ring_px: int = 10
    region_clip: float = 3.0
    inlier_px: float = 1.0  # a final point within this many full-resolution pixels is an inlier
    min_score: float = 0.55  # converged: at least this inlier fraction ...
    # The edge bias is measured on validation for the apparent sizes validation holds; a target smaller
    # than this fraction of the smallest (one table step: 7 %) is not refined. Measured on the demo's
    # 512² camera, whose far and medium targets lie below the table: ADD-0.1d 46.7 (network) → 35.0
    # refined without this rule (medium 50 → 10, far ADD-0.5d 80 → 45).
    min_size_ratio: float = 0.93
    min_points: int = 24  # ... of at least this many silhouette points
    max_rotation_deg: float = 20.0  # ... and the pose moved at most this far from its start
    max_range_change: float = 0.2  # ... (fraction of range)
    # tried in turn when not converged (measured on validation, 550 frames of valwide and trackval:
    # these 4 hold 3 frames more than (0.94, 1.06), at 5 starts instead of 3 in the worst case)
    range_hypotheses: tuple[float, ...] = (0.94, 1.06, 0.88, 1.12)
    # ... then, when none converges either, the start turned about the camera's x, y, z axes through
    # the target (degrees; the prior about the turned start), the first that converges winning: a
    # network pose 15–35° off (a backlit box near face-on, the antenna face seen square-on at 1 d)
    # lies outside the fit's basin. Measured on validation from cached network poses, ADD-0.1d near /
    # medium / far / all: valwide 95.7 / 94.6 / 72.2 / 88.9 → 96.7 / 94.6 / 73.7 / 89.6 (21 of the 31
    # frames no start held now converge), trackval 94.7 / 83.3 / 73.6 / 86.5 → 95.8 / 84.6 / 73.6 / 87.5;
    # the best-scoring of all twelve instead of the first: 89.8 / 87.7 at 1.6× the starts; 10 / 20 / 30°:
    # 89.9; 20 / 40°: 89.4.
    rotation_hypotheses: tuple[tuple[float, float, float], ...] = _axis_turns((15.0, 30.0))
    restarts: bool = True
    # A converged fit scoring under ``alternatives_below`` is tried again from each alternative start
    # (rotation about the camera's x, y, z axes through the target, degrees; range factor) in turn, with
    # the prior still about the first start; an alternative replaces it when it converges with a score
    # ``alternative_margin`` higher, and the search ends once one scores ``alternatives_below``
    # (``flightpose.refine.starts``). Only with restarts (not from a track's prediction), and only while the deadline
    # leaves the time the first start took.
    # Measured on validation, ADD-0.1d: valwide single frames 84.4 → 86.7 (made worse 1.9 → 1.3 %),
    # trackval the loop 84.0 → 85.8; tilts of 6° instead of 4°, or no early end, no better. Three starts
    # (nearer; tilted about the image x axis) and the end at 0.93 rather than five and 0.95: 786 converged
    # frames of three validation sets, ADD-0.1d 714 → 713, starts per frame 3.68 → 2.35 on average and at
    # most 4 instead of 6 (the acquisition's latency tail); of the wins, the five starts took 106 / 65 /
    # 40 / 25 / 14 in their order.
    alternatives_below: float = 0.93
    alternative_margin: float = 0.03
    alternative_starts: tuple[tuple[float, float, float, float], ...] = (
        (0.0, 0.0, 0.0, 0.96),
        (4.0, 0.0, 0.0, 0.98),
        (-4.0, 0.0, 0.0, 0.98),
    )
    # The start's covariance as a Gaussian prior (maximum a posteriori): a box's silhouette leaves some
    # rotations nearly free (measured on validation: silhouette-only fits 8–18° off with good scores
    # where the network was 2–4° off), and the prior holds those while the edges fix range and bearing.
    # Neighbouring samples share blur and noise: each counts as 1/correlation of an independent one.
    prior: bool = True
    correlation: float = 4.0
    # ... its rotation block's information scaled by this (σ × 1/√scale) where a network pose starts the
    # fit: the network's covariance is calibrated for the filter (its NEES consistent on average), but
    # its rotation errors are heavy-tailed and follow its range error, and at that weight the prior held
    # the fit where the network turned the box, the range then trading against the rotation (far: the
    # refined range within a point of the network's, however wrong). Measured on validation, single
    # frames, ADD-0.1d near / medium / far / all: valwide 94.4 / 92.5 / 69.3 / 86.8 (scale 1) →
    # 95.7 / 94.6 / 72.2 / 88.9 (0.1; made worse 12 → 3 of 1,000); 0.05: 87.9, 0.18: 88.9, 0.25: 87.8;
    # trackval 84.0 → 86.5 (far 65.5 → 73.6). The translation block as it is (× 0.5: 88.9, × 2: 87.0).
    prior_rotation_scale: float = 0.1
    # ... and where a pose filter's prediction starts it (its covariance is the filter's own). Measured on
    # validation, eval --track: valwide 85.6 (before) → 91.0 at 1 (the network's starts at 0.1), 87.8 at 0.1;
    # trackval, whose far bin is one sequence: 84.8 and 87.8; stream60val 99.1 and 99.9.
    track_prior_rotation_scale: float = 1.0
    # ... its range σ at least this fraction of the range (None: the filter's own). A filter that has
    # tracked for a while is surer of the range (~0.5 %) than the edges' shared errors allow, and at ~100 px
    # a fit holds the prior's range wherever the prior is that tight: refined from frames at 9.6–10.1 d
    # started 3 % and 5 % too far, a 0.5 % prior ends 2.6–4.7 % too far, 2 % ends 0.6–2.0 %, 5 % within 0.4 %.
    # The filter fuses the edges alone (flightpose.track.inputs.EdgeInformation), weighed against this
    # prior. Measured on validation, eval --track (the loop's answers, ADD-0.1d): trackval 91.2 → 91.7 (far
    # 67.9 → 70.5), valearth10 98.8 → 99.6 at 0.01; 90.3 and 99.2 at 0.02; held out (seeds 7711 at 10 Hz,
    # 7712 at 5 Hz) 97.5 → 98.1 and 92.5 → 92.8 at 0.01. The answers beyond the χ²(6) 99.99 % bound: 25 → 22,
    # 9 → 12, held out 20 → 25 and 36 → 40. Flooring the filter's own predicted range σ instead (the
    # prediction itself less sure): 91.0 and 99.0 at 0.01, 91.3 and 98.8 at 0.02 (docs/results.md).
    track_prior_range_floor: float | None = 0.01
    # ... its rotation σ at least this on every axis (degrees; None: the filter's own). A filter that has
    # tracked a turning target for seconds grows surer of the rotation (σ 5° → 1°) than its rate model
    # earns (the error 2–9° on the demo's approach), and a fit from its prediction holds the prior's wrong
    # rotation. Measured on validation, eval --track (the loop's answers, ADD-0.1d | NEES inside the 95 %
    # bound, beyond 99.99 %): trackval 92.7 → 93.3 (far 81.2 → 82.1) | 94.9 → 97.3 %, 16 → 9 of 588;
    # valearth10 98.3 → 98.8 | 99.2 → 100 %, 4 → 0; at 1°: 92.5 and 99.0, 2°: 92.7 and 98.8. The demo's
    # approach replayed offline 76.7 → 83.3 at 1–3°, 80.0 at 4° (docs/results.md).
    track_prior_rotation_floor_deg: float | None = 3.0
    # The edges' systematic error: what no number of samples averages away (the mesh against the real
    # outline, the edge bias left after its correction, a self-consistent neighbouring fit). The edges'
    # information is bounded by a floor covariance added to their own: per axis ``floor_deg`` (degrees)
    # of rotation, ``floor_lateral`` and ``floor_range`` (fractions of the range) across and along the
    # line of sight, so that a large, sharp target (thousands of samples) claims no more than that, and a
    # pose filter fusing frame after frame does not learn a velocity from errors the frames share.
    # None: no floor. Chosen on validation (three sets, 880 frames, eval --track): the loop's filtered
    # poses NEES inside the χ²(6) 95 % bound 57.0 → 82.0 %, beyond 99.99 % 26.5 → 11.6 %, ADD-0.1d 86.7 →
    # 87.1 %; single frames inside 62.6 → 84.3 %, beyond 26 → 10 % (their poses unchanged). 0.25° / 0.05 % /
    # 0.25 %: 80.5 % inside, ADD 86.9; 1° / 0.1 % / 1 %: 83.5 % inside (two sets), the body then 10× over.
    # The long validation streams: trackval 51.8 → 88.3 % inside, ADD 87.7 → 89.0; valearth10 51.2 →
    # 86.5 %, ADD 90.6 → 90.6 (docs/method.md, "The covariance floor").
    floor_deg: float | None = 0.5
    floor_lateral: float | None = 0.001
    floor_range: float | None = 0.005
    # The answered pose's covariance: a refined pose scoring under ``answer_inflation_below`` is answered with
    # its covariance × ((1 − score) / (1 − answer_inflation_below)) ** answer_inflation_power (None: as
    # fitted). A fit that meets fewer of its edges is more often one of two self-consistent fits, or one
    # held by edges that are not the silhouette's, than its residuals say: on validation the loop's answers
    # scoring under 0.9 held 22 of the 27 beyond the χ²(6) 99.99 % bound (trackval) and 7 of 11 (valearth10).
    # Only the answer: what the pose filter fuses and gates keeps the fit's own covariance (the loop's poses
    # unchanged). Chosen on validation (eval --track, the loop's answers inside the χ²(6) 95 % bound / beyond
    # 99.99 %): trackval 92.3 % / 27 -> 94.8 % / 14, valearth10 97.7 % / 11 -> 99.2 % / 4; power 1: 94.0 / 19,
    # 98.8 / 4; power 3: 95.9 / 11, 99.2 / 4; from 0.85 (power 2): 94.2 / 19, 99.0 / 4. Held out (seeds 7711,
    # 7712): 96.0 % / 25 -> 96.4 % / 19, 90.6 % / 43 -> 93.1 % / 28; ADD-0.1d unchanged on all four.
    answer_inflation_below: float | None = 0.9
    answer_inflation_power: float = 2.0
    # ... and a fit from a filter's prediction that landed further from it than the prediction's covariance
    # allows (its normalised innovation yᵀ P̄⁻¹ y, the gate's, over ``answer_inflation_nis`` degrees of
    # freedom) with its covariance × NIS / answer_inflation_nis (None: as fitted): the answer fuses that
    # prediction, and an innovation it did not expect says one of the two is wrong by more than either
    # claims. On validation the loop's answers beyond the χ²(6) 99.99 % bound came 9 of 11 with a NIS over 6
    # (trackval). Only the answer, as above. Measured (eval --track, inside the 95 % bound / beyond
    # 99.99 %): trackval 97.2 % / 11 → 98.2 % / 7, valearth10 100 % / 0 → 100 % / 0 (docs/results.md).
    answer_inflation_nis: float | None = 6.0
    # the prior when the start has no finite covariance: rotation (deg) and translation (fraction of range)
    default_prior_deg: float = 4.0
    default_prior_range: float = 0.02


@dataclass(frozen=True)
class RefineResult:
    """What one refinement answers: the pose, its score and posterior covariance, and how it got there."""

    R: np.ndarray
    t: np.ndarray
    score: float  # inlier fraction of the final silhouette samples
    points: int  # silhouette samples at the finest level
    converged: bool
    covariance: np.ndarray  # 6×6 (δθ rad, δt mm), fusion's convention
    rms_px: float  # weighted RMS of the inliers' residuals, full-resolution pixels
    iterations: int
    hypothesis: float = 1.0  # the range factor of the start that won
    alternative: bool = False  # won by an alternative start (RefineConfig.alternative_starts)
    turned: bool = False  # won by a turned start (RefineConfig.rotation_hypotheses)
    # the starts fitted: the first, then its restarts or alternatives (RefineConfig); 0 when it did not run
    starts: int = 1
    out_of_time: bool = False  # the deadline stopped the fit or its restarts before they were done
    # why it did not run: "too_small" (the target smaller on the image than the edge bias was measured
    # for: RefineConfig.min_size_ratio); empty when it ran
    skipped: str = ""
    # the edges' own information about the pose (6×6, the covariance's convention and calibration),
    # without the start's prior: what a filter whose prediction was the prior fuses (flightpose.track.filter)
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    levels: tuple[int, ...] = field(default=())

    def same_answer(self, other: RefineResult) -> bool:
        """Whether ``other`` answers the same to the bit: pose, score, covariance, the starts fitted and
        the start that won (what a start pool must not change: ``flightpose.refine.pool``)."""
        return (
            np.array_equal(self.R, other.R)
            and np.array_equal(self.t, other.t)
            and self.score == other.score
            and self.starts == other.starts
            and (self.alternative, self.turned, self.hypothesis)
            == (other.alternative, other.turned, other.hypothesis)
            and np.array_equal(self.covariance, other.covariance)
        )
