"""Acquisition and tracking: the loop that answers a camera stream frame by frame.

The classical modes of model-based rendezvous navigation, with the network as the detector:

- **Acquisition** (no track): the frame runs the single-frame path (``Estimator.estimate``: wide pass
  → fovea views → refinement) and its pose starts the pose filter's track.
- **Tracking** (a track, tentative or confirmed): the frame is answered by the refinement started from
  the filter's prediction at its stamp (predict → refine → update, ``Estimator.refine_from_prior``):
  no network on the frame's path. A refinement that does not hold the target (not converged, or
  scoring under ``hold_score``) fuses nothing; the frame then runs the single-frame path itself
  (``reacquire_on_loss``; where the frame's budget and the camera's frame period leave it the time), and a
  pose that path's refinement confirms answers it and is fused — the
  track restarted from it where the gate rejects it (a jump: the frame shows the target elsewhere).
  Measured on validation (``eval --track``, the loop's answers, ADD-0.1d all): three short sets 80.6 /
  80.9 / 94.2 → 83.1 / 85.0 / 95.4, the long streams ``trackval`` 84.5 → 89.2 and ``valearth10`` 89.8 →
  91.9 (filtered 88.0 → 90.0 and 92.5 → 92.5). Only a frame that supports no pose through either path is answered
  ``predicted`` (the filter's prediction, its grown covariance, ``pose_from`` "tracked") for at most
  ``coast_s`` after the last frame that supported the track, ``lost`` (no pose) after it. Without a detector, after
  ``max_lost`` (10) such frames in a row the next frame acquires again on the frame's path (a prediction
  coasts on a constant-rate guess: a few frames, not a track); with one, the detector's next pose
  restarts the track (the filter trusts it over a track that lost the target), and only a track the
  filter itself dropped (its gap rule) makes a frame acquire on the frame's path.
- **The detector beside** (``flightpose.loop.detector``): each tracked frame is offered to the detector,
  which takes it when free and runs the single-frame path on it off the frame's thread. Its pose comes
  back at a later frame and is fused at the stamp of the frame it saw (``Tracker.update_late``: the
  filter re-filters the frames since). Where the gate rejects a pose the detector's refinement
  converged on (``pose_from`` "refined"), the frame it saw decides between it and the track's own fit
  of that frame: the pixels their silhouettes dispute (``region.silhouette_vote``; the edges' scores
  alone are blind to a fit in another basin that scores as well, and a track that follows it runs away in
  range frame after frame: the integrity approach at 5–7 d, +2 → +12 % in ten frames), with the scores
  deciding where the silhouettes dispute too few pixels or the track's fit scored much higher; the
  track the frame favours the detection over restarts from it with the old track's rates (it lost the
  pose, not the motion), one the scores favour it over without them (``FlightLoop._trusts``). A
  network pose the refinement did not confirm is fused only where the gate accepts it: it restarts no
  track, not even a tentative one (a dark target's fovea poses flipped 100–150° frame after frame, each
  restarting the tentative track). The network so keeps anchoring what the
  silhouette leaves free and re-acquires a lost target, at its own rate, while every frame costs
  decode + refinement + filter.

**Without a refinement mesh** (an artifact without ``refine``, or the refinement off) there is nothing
to track with: every frame runs the single-frame path on the frame's thread (counted as acquisition),
the filter's prediction placing its fovea pass (``Tracker.fovea_prior_mm``: the predicted position, no
wide pass; a fovea pass that finds no pose falls back to the wide pass), and its pose updates the
filter. No detector runs beside it: the network is on every frame's path already.

**Grey frames in tracking.** Against black space the refinement reads luminance only, so a frame that will be
tracked (:meth:`FlightLoop.wants_grey`) can be decoded straight to grey — for a JPEG about half the decode, the
largest cost of a tracked frame — and handed over with its ``encoded`` colour bytes: the detector
decodes those itself, in its process, and a frame that turns out to acquire is decoded in colour here. Where the
last frame's background around the target was as bright as the Earth's (``Refiner.wants_colour``) the next is
decoded in colour: the refinement reads the silhouette along the band's colour contrast there.

Every answer says its path (``FrameRecord.pose_from``: "wide", "fovea" or "refined" in acquisition,
"refined" with ``refine_start`` "track" or "tracked" in tracking) and carries the filter's step
(``FrameRecord.track_result``). Poses, the prediction and the filter are all in mm (t) and rad: nothing
converts between them. numpy only: this is the runtime wing.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from flightpose.core.distortion import Distortion
from flightpose.estimate.fusion import PoseEstimate
from flightpose.estimate.pipeline import Estimator, RunningCost
from flightpose.estimate.record import FrameRecord
from flightpose.loop.detector import decode_colour
from flightpose.refine.region import silhouette_vote
from flightpose.track.filter import Prediction, Tracker
from flightpose.track.inputs import EdgeInformation, TrackError, edge_information, measurement_from_estimate
from flightpose.wire.protocol import RAW_CHANNELS

#: a lost tracked frame runs the single-frame path only where its time left is this many times that
#: path's running cost (the fovea pass's and the refinement's own deadline margin)
REACQUIRE_MARGIN = 1.2
#: a tracked frame's alternative starts end within this share of the camera's frame period from its
#: refinement's start (the frame's decode, the detector beside it and the rest need the remainder: at 60
#: Hz the loop runs near the period, and a frame over it starts a backlog that ends in acquisitions under
#: deadline; on one core at 10 Hz half the period cost the p50 2.3x and answered more frames predicted)
ALTERNATIVES_SHARE = 0.25
#: frames further apart than this (s) are not a stream's period (a gap)
MAX_PERIOD_S = 1.0
#: a confirmed detection the track's gate rejects is trusted over the track's own fit of its frame
#: where the frame's appearance favours its silhouette by more than this mean log-odds per disputed pixel
#: (``region.silhouette_vote``, over at least ``VOTE_MIN_PX`` disputed pixels; fewer: the scores decide)
#: and its refinement scored no more than ``VOTE_SCORE_SLACK`` under the track's; where the pixels are
#: enough and either falls short, a confirmed track is kept, however the scores compare (a tentative one
#: restarts from it either way, its rates kept only where the vote trusted it). Chosen on validation (eval --track, the loop's
#: answers, ADD-0.1d): trackval 91.7 -> 92.5, valearth10 99.6 -> 99.6; a margin of 1.5: 91.8 / 99.6; without
#: the slack 92.5 / 99.2 (a far frame's wrong detection voted in at 1.1); a margin of 0.5 with zero-rate
#: restarts: 91.5 / 99.0 (docs/results.md, "A detection against the track's own fit")
VOTE_MARGIN = 1.0
VOTE_SCORE_SLACK = 0.15
VOTE_MIN_PX = 16
#: the frames the detector took that are kept for its answer's vote: it takes a frame only when idle, so
#: one is in flight at a time (one more kept for a detector that answers out of turn)
VOTE_FRAMES = 2


@dataclass
class LoopStats:
    """Frames per path and what the detector gave, over the loop's lifetime."""

    frames: int = 0
    acquisition: int = 0  # frames that ran the single-frame path on the frame's thread
    refined: int = 0  # frames answered by the refinement from the prediction
    reacquired: int = 0  # tracked frames the refinement lost the target on, answered by the single-frame path
    tracked: int = 0  # frames the refinement did not hold the target on (answered predicted or lost)
    predicted: int = 0  # ... answered with the prediction (status predicted: within the coast time)
    lost: int = 0  # ... answered lost (past the coast time, the track held for the detector)
    offered: int = 0  # tracked frames the detector took
    detections: int = 0  # detector results fused (or used to restart)
    detections_without_pose: int = 0
    restarts: int = 0  # tracks restarted from a detection the gate rejected
    voted_in: int = 0  # gated confirmed detections the frame's appearance favoured over the track's fit
    voted_out: int = (
        0  # ... and those it did not (a confirmed track kept; too few disputed pixels: uncounted)
    )

    def snapshot(self) -> dict[str, int]:
        return dict(self.__dict__)


class FlightLoop:
    """One camera stream through acquisition and tracking (one target). Not thread-safe: one caller.

    ``detector``: ``flightpose.loop.detector.ProcessDetector`` in flight, ``InlineDetector`` in evaluation,
    None for tracking without it (the network then runs only to acquire); an estimator without a
    refiner (no mesh: every frame runs the network) takes none. ``hold_score``: the refinement's score
    from which a tracked frame's refinement holds the target (default: the refinement's convergence
    bar, ``RefineConfig.min_score``). ``max_lost``: without a detector, the consecutive frames the
    prediction may answer before the loop acquires again. ``coast_s``: how long after the last frame
    that supported the track's pose (an acquisition, a refinement that held the target, a detection
    fused) a frame the refinement lost is answered ``predicted`` (the filter's prediction and its grown
    covariance); past it such a frame is answered ``lost`` (no pose) while the track waits for the
    detector or the gap rule. Never ``ok``: an ``ok`` pose is one the frame itself supports.
    ``reacquire_on_loss``: a tracked frame whose refinement does not hold the target first runs the
    single-frame path on itself; a pose that path's refinement confirms answers the frame and is fused
    (restarting the track where the gate rejects it: the track had lost the target, the frame shows it
    elsewhere), so only a frame that supports no pose at all is answered from the prediction.
    ``track_alternatives``: a tracked frame's refinement that holds the target with a middling score is
    tried again from the alternative starts (``RefineConfig.alternative_starts``, as a single frame's is,
    while the frame's time allows): a box seen nearly face-on fits its outline equally turned a few
    degrees at a longer range, and a track that follows that fit lets the filter learn a range rate
    from it and run away. Where the frame has a budget, they run only within ``ALTERNATIVES_SHARE`` of
    the camera's frame period from the refinement's start (at 60 Hz none)."""

    def __init__(
        self,
        estimator: Estimator,
        tracker: Tracker | None = None,
        detector=None,
        hold_score: float | None = None,
        max_lost: int = 10,
        coast_s: float = 0.5,
        reacquire_on_loss: bool = True,
        track_alternatives: bool = True,
    ):
        self.estimator = estimator
        # whether a tracked frame is refined from the prediction; False (no mesh): the prediction
        # places the single-frame path's fovea pass
        self.refines = estimator.refiner is not None
        if detector is not None and not self.refines:
            raise ValueError(
                "detector: expected None for an estimator without a refiner (its network runs on every "
                "frame), found a detector"
            )
        self.tracker = tracker or Tracker()
        self.detector = detector
        if hold_score is None and self.refines:
            hold_score = estimator.refiner.config.min_score
        self.hold_score = None if hold_score is None else float(hold_score)
        if isinstance(max_lost, bool) or not isinstance(max_lost, int) or max_lost < 0:
            raise ValueError(f"max_lost: expected an integer ≥ 0, found {max_lost!r}")
        self.max_lost = max_lost
        coast_s = float(coast_s)
        if not math.isfinite(coast_s) or coast_s < 0:
            raise ValueError(f"coast_s: expected a finite number of seconds ≥ 0, found {coast_s!r}")
        self.coast_s = coast_s
        self.reacquire_on_loss = bool(reacquire_on_loss)
        self.track_alternatives = bool(track_alternatives)
        self._single_cost = RunningCost()  # the single-frame path's running cost on this loop's frames
        self._frame_stamp: float | None = None  # the last frame's stamp, and the stream's frame period
        self._period_s: float | None = None
        self._supported_at = -math.inf  # the stamp of the last frame that supported the track's pose
        self._lost = 0  # frames in a row the refinement did not hold the target
        self._colour_next = False  # whether the next frame is read in colour (Refiner.wants_colour)
        self.stats = LoopStats()
        if detector is not None:
            detector.clear()  # whatever it holds belongs to another stream
        # the refinement score of each recent tracked frame (NaN: lost), by stamp: what a late
        # detection is weighed against
        self._scores: OrderedDict[float, float] = OrderedDict()
        # the frames the detector took, by stamp, with the track's own fit of them: what its answer is
        # voted against (image, K, R, t)
        self._offered: OrderedDict[float, tuple] = OrderedDict()

    def reset(self) -> None:
        """A new stream: the track, its history and the detector's results of the old one go."""
        self.tracker.reset()
        self._scores.clear()
        self._offered.clear()
        self._lost = 0
        self._colour_next = False
        self._supported_at = -math.inf
        self._frame_stamp = self._period_s = None
        if self.detector is not None:
            self.detector.clear()

    def wants_grey(self, encoding=None, lens: Distortion | None = None) -> bool:
        """Whether the next frame, of wire ``encoding`` (None: an image file) through ``lens`` (None:
        pinhole), may be decoded to grey with its colour bytes passed as ``step``'s ``encoded``: a
        JPEG/PNG (a raw frame is a view, its decode costs nothing) that will most likely be tracked — a
        track is held and the loop will not drop it for lost frames first (never without a refiner: the
        network reads colour; never through a lens with distortion: its bytes would reach the detector
        unremapped, so it is decoded in colour and remapped before the loop)."""
        if not self.refines or encoding in RAW_CHANNELS or not self.tracker.has_track:
            return False
        if lens is not None and not lens.is_pinhole:
            return False
        if self._colour_next:  # the last frame's background as bright as the Earth's: read in colour
            return False
        return self.detector is not None or self._lost < self.max_lost

    def step(
        self,
        image: np.ndarray,
        K: np.ndarray,
        stamp: float,
        budget_s: float | None = None,
        encoded=None,
    ) -> tuple[PoseEstimate, FrameRecord]:
        """The answer to one frame captured at ``stamp`` (s, non-decreasing within a stream; a stamp
        before the track's is a new stream: :meth:`reset`). ``encoded``: the frame's colour JPEG/PNG
        bytes where ``image`` is its grey decode (see :meth:`wants_grey`); the detector gets those, and
        a frame that acquires is decoded from them in colour."""
        stamp = self._begin(stamp)
        if not self.refines:  # nothing to track with: the prediction places the fovea pass
            estimate, record = self._acquire(image, K, stamp, budget_s, encoded, self._fovea_prior(stamp))
            return self.estimator.answered(estimate, record), record
        prediction = self.tracker.predict(stamp)  # None without a track
        if prediction is not None and self.detector is None and self._lost >= self.max_lost:
            self.tracker.reset()  # lost: the track's guess is not evidence against a new acquisition
            self._scores.clear()
            prediction = None
        if prediction is None:
            estimate, record = self._acquire(image, K, stamp, budget_s, encoded)
        else:
            estimate, record = self._track(image, K, stamp, prediction, budget_s, encoded)
        # the answer's covariance (Estimator.answered); the filter fused the fit's own
        return self.estimator.answered(estimate, record), record

    def _begin(self, stamp) -> float:
        """A frame's ``stamp`` (s) checked: one before the track's starts a new stream; the detector's
        results that came in since the last frame are fused first."""
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise TrackError("stamp", "a finite number of seconds", stamp)
        last = self.tracker.last_stamp
        if last is not None and stamp < last:  # the camera's clock went back: a new stream
            self.reset()
        previous, self._frame_stamp = self._frame_stamp, stamp
        if previous is not None and 0.0 < stamp - previous <= MAX_PERIOD_S:  # the camera's period, smoothed
            dt = stamp - previous
            self._period_s = dt if self._period_s is None else 0.8 * self._period_s + 0.2 * dt
        self._fuse_detections(stamp)
        self.stats.frames += 1
        return stamp

    def _fovea_prior(self, stamp: float):
        """Where the track places the fovea pass at ``stamp`` (mm; ``Tracker.fovea_prior_mm``), for an
        artifact trained for one; None otherwise."""
        return self.tracker.fovea_prior_mm(stamp) if self.estimator.trained_for_fovea else None

    # -- the modes --
    def _acquire(self, image, K, stamp, budget_s, encoded=None, prior_t_mm=None):
        """The single-frame path on the frame's thread (``prior_t_mm``: where the track places its
        fovea pass), its pose fused by the filter."""
        self.stats.acquisition += 1
        self._lost = 0
        estimate, record = self._single_frame(image, K, budget_s, encoded, prior_t_mm)
        if estimate.ok:
            self._supported_at = stamp
            if self.refines:
                self._colour_next = self.estimator.refiner.wants_colour(image, K, estimate.R, estimate.t)
        try:
            record.track_result = self.tracker.update(stamp, measurement_from_estimate(estimate))
        except Exception as exc:  # the pose does not need the filter: it goes out unfiltered
            self.reset()
            record.track_error = exc
        return estimate, record

    def _single_frame(self, image, K, budget_s, encoded=None, prior_t_mm=None):
        """The single-frame path on a frame (decoded in colour from ``encoded`` where ``image`` is its
        grey decode: the network reads colour), its time kept as that path's running cost."""
        if encoded is not None and image.ndim == 2:
            image = decode_colour(encoded)
        started = time.perf_counter()
        got = self.estimator.estimate(image, K, budget_s=budget_s, prior_t_mm=prior_t_mm, answer=False)
        self._single_cost.add(time.perf_counter() - started)
        return got

    def _track(self, image, K, stamp, prediction: Prediction, budget_s, encoded=None):
        """A frame with a track: refined from the prediction, or answered by it where the refinement
        does not hold the target (an acquisition where that gap dropped the track); offered to the
        detector."""
        started = time.perf_counter()
        estimate, record, edges = self._refine(image, K, prediction, budget_s)
        if edges is None and self.reacquire_on_loss:
            got = self._reacquire(image, K, stamp, self._reacquire_time(budget_s, started), encoded)
            if got is not None:
                return got
        if edges is not None:
            self._colour_next = self.estimator.refiner.wants_colour(image, K, estimate.R, estimate.t)
            self.stats.refined += 1
            self._lost = 0
            self._supported_at = stamp
            score = float(record.refine_score)
            record.track_result = self.tracker.update(stamp, edges)
        else:
            score = float("nan")
            r = self.tracker.update(stamp, None)
            record.track_result = r
            if not r.has_track:  # the gap dropped the track: this frame acquires
                self.stats.frames -= 1
                return self._acquire(image, K, stamp, budget_s, encoded)
            self._lost += 1
            # the frame's background where the track put the target: a grey frame the refinement lost
            # against the Earth is read in colour next
            self._colour_next = self.estimator.refiner.wants_colour(image, K, prediction.R, prediction.t)
            estimate = self._unsupported(stamp, r, record)
        self._remember(stamp, score)
        colour = encoded if image.ndim == 2 else None  # the detector decodes it in its process
        if self.detector is not None and self.detector.submit(stamp, image, K, encoded=colour):
            self.stats.offered += 1
            if edges is not None:  # the track's fit of the frame, for the detector's answer's vote
                self._offered[stamp] = (image, K, estimate.R, estimate.t)
                while len(self._offered) > VOTE_FRAMES:
                    self._offered.popitem(last=False)
        return estimate, record

    def _refine(
        self, image, K, prediction: Prediction, budget_s
    ) -> tuple[PoseEstimate | None, FrameRecord, EdgeInformation | None]:
        """(estimate, record, the edges the filter fuses) of the refinement started from ``prediction``
        (one start, its covariance the prior, as ``Refiner.track_prior`` weighs it); (None, the attempt's
        record, None) where it did not hold the target (not converged, a score under ``hold_score``, or
        edges that are not numbers)."""
        failed = FrameRecord(placed_by="track")
        # the prior the fit is weighed against, once: the filter recovers the edges against the same one
        prior = self.estimator.refiner.track_prior(prediction.t, prediction.covariance)
        got = self.estimator.refine_from_prior(
            image,
            K,
            (prediction.R, prediction.t, prior),
            budget_s,
            min_score=self.hold_score,
            failed=failed,
            alternatives=self.track_alternatives,
            alternatives_s=self._alternatives_time(budget_s),
        )
        if got is not None:
            estimate, record, result = got
            edges = edge_information(result.R, result.t, result.information, prior)
            if edges is not None:
                return estimate, record, edges
        return None, failed, None

    def _alternatives_time(self, budget_s) -> float | None:
        """The time (s) from a tracked refinement's start its alternative starts must end in:
        ``ALTERNATIVES_SHARE`` of the camera's frame period (a longer frame delays every frame after
        it); None without a budget (an offline caller) or before the period is known: no limit."""
        if budget_s is None or self._period_s is None:
            return None
        return ALTERNATIVES_SHARE * self._period_s

    def _reacquire_time(self, budget_s, started: float) -> float | None:
        """The time (s) a lost frame's single-frame path may take: the frame's budget left, and no more
        than the camera's frame period left (a path longer than the period delays every frame after it:
        at 60 Hz, or on one core at 10 Hz, the detector beside re-acquires instead); None without a
        budget (an offline caller: no time limit)."""
        if budget_s is None:
            return None
        spent = time.perf_counter() - started
        left = budget_s - spent
        if self._period_s is not None:
            left = min(left, self._period_s - spent)
        return left

    def _reacquire(self, image, K, stamp, budget_s, encoded=None):
        """A tracked frame the refinement lost the target on, through the single-frame path: (estimate,
        record) where that path's refinement confirmed a pose (``pose_from`` "refined"), fused by the
        filter — the track restarted from it where the gate rejects it; None otherwise (nothing fused,
        the frame is then answered from the prediction) — and without running it where the frame's time
        left (``budget_s``) is under ``REACQUIRE_MARGIN`` × the single-frame path's running cost."""
        if not self._single_cost.affordable(budget_s, REACQUIRE_MARGIN):
            return None
        estimate, record = self._single_frame(image, K, budget_s, encoded)
        m = measurement_from_estimate(estimate) if estimate.ok and record.pose_from == "refined" else None
        if m is None:
            return None
        self.stats.reacquired += 1
        self._colour_next = self.estimator.refiner.wants_colour(image, K, estimate.R, estimate.t)
        self._lost = 0
        self._supported_at = stamp
        try:  # the track had lost the target: where the frame shows it elsewhere, a new track from it
            record.track_result = self.tracker.update(stamp, m, restart_if_gated=True)
        except Exception as exc:  # the pose does not need the filter: it goes out unfiltered
            self.reset()
            record.track_error = exc
        self._remember(stamp, float(record.refine_score))
        return estimate, record

    def _unsupported(self, stamp: float, r, record: FrameRecord) -> PoseEstimate:
        """The answer to a tracked frame that supports no pose: the filter's step ``r`` as
        ``predicted`` within the coast time, ``lost`` (no pose) past it."""
        self.stats.tracked += 1
        record.pose_from = "tracked"
        if stamp - self._supported_at <= self.coast_s:
            self.stats.predicted += 1
            return PoseEstimate("predicted", r.R, r.t, covariance=r.covariance)
        self.stats.lost += 1
        return PoseEstimate("lost")

    # -- the detector's results --
    def _remember(self, stamp: float, score: float) -> None:
        self._scores[stamp] = score
        while len(self._scores) > self.tracker.config.history:
            self._scores.popitem(last=False)

    def _trusts(self, det, m, seen, own: float, theirs: float, confirmed: bool) -> tuple[bool, bool]:
        """Whether a detection (its measurement ``m``) is trusted over the track where the gate rejects
        it, and whether the vote decided it (the restart then keeps the track's rates: it lost the pose,
        not the motion). ``seen``: the frame the detector saw and the track's own fit of it (image, K, R,
        t), None where the track did not fit it. Where the gate accepts it nothing is to decide; by the
        frame's appearance where the track fitted that frame (``region.silhouette_vote`` between the two
        poses: ``VOTE_MARGIN``, ``VOTE_MIN_PX``, ``VOTE_SCORE_SLACK``), by the refinement scores otherwise
        (NaN on either side: the track has nothing better to offer). Two fits of one frame can score
        alike in two basins: a box near face-on with its dark side against the Earth fits its edges as well
        turned a few degrees at a longer range, and a track that follows that fit runs away in range frame
        after frame."""
        if confirmed and seen is not None and self.tracker.gates_out(det.key, m):
            image, K, R, t = seen
            vote = silhouette_vote(
                self.estimator.refiner.features, image, K, (R, t), (det.estimate.R, det.estimate.t)
            )
            if vote is not None and vote[1] >= VOTE_MIN_PX:
                trusted = vote[0] > VOTE_MARGIN and not (own - theirs > VOTE_SCORE_SLACK)
                if trusted:
                    self.stats.voted_in += 1
                else:
                    self.stats.voted_out += 1
                return trusted, True
        return not (own >= theirs), False

    def _fuse_detections(self, now: float) -> None:
        if self.detector is None:
            return
        for det in self.detector.poll():
            if det.key > now:  # a frame of another stream (the clock went back since it was taken)
                continue
            seen = self._offered.pop(det.key, None)  # the frame it saw and the track's fit of it
            m = measurement_from_estimate(det.estimate)
            if m is None:
                self.stats.detections_without_pose += 1
                continue
            own = self._scores.get(det.key, float("nan"))
            theirs = float(det.record.refine_score)
            confirmed = det.record.pose_from == "refined"  # its refinement converged on it
            trust, voted = self._trusts(det, m, seen, own, theirs, confirmed)
            before = self.tracker.stats.late_restarts
            got = self.tracker.update_late(
                det.key, m, restart_if_gated=trust, may_restart=confirmed, keep_rates=voted and trust
            )
            if got is not None:
                self.stats.detections += 1
                self._supported_at = max(self._supported_at, det.key)
                self.stats.restarts += self.tracker.stats.late_restarts - before
