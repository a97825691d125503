"""Acquisition and tracking: the loop that answers a camera stream frame by frame.

The classical modes of model-based rendezvous navigation, with the network as the detector:

- **Acquisition** (no track): the frame runs the single-frame path (``Estimator.estimate``: wide pass
  → fovea views → refinement) and its pose starts the pose filter's track.
- **Tracking** (a track, tentative or confirmed): the frame is answered by the refinement started from
  the filter's prediction at its stamp (predict → refine → update, ``Estimator.refine_from_prior``):
  no network on the frame's path. A refinement that does not hold the target (not converged, or
  scoring under ``hold_score``) answers the frame with the filter's prediction (``pose_from``
  "tracked", its covariance: the filter's own) and fuses nothing. Without a detector, after
  ``max_lost`` (10) such frames in a row the next frame acquires again on the frame's path (a prediction
  coasts on a constant-rate guess: a few frames, not a track); with one, the detector's next pose
  restarts the track (the filter trusts it over a track that lost the target), and only a track the
  filter itself dropped (its gap rule) makes a frame acquire on the frame's path.
- **The detector beside** (``flightpose.loop.detector``): each tracked frame is offered to the detector,
  which takes it when free and runs the single-frame path on it off the frame's thread. Its pose comes
  back at a later frame and is fused at the stamp of the frame it saw (``Tracker.update_late``: the
  filter re-filters the frames since). Where the gate rejects it and the track's own refinement of
  that frame scored lower than the detector's (or lost the target), the detector is trusted and the
  track restarts from its pose — if its own refinement converged on that pose (``pose_from``
  "refined"). A network pose the refinement did not confirm is fused only where the gate accepts it:
  it restarts no track, not even a tentative one (a dark target's fovea poses flipped 100–150° frame
  after frame, each restarting the tentative track). The network so keeps anchoring what the
  silhouette leaves free and re-acquires a lost target, at its own rate, while every frame costs
  decode + refinement + filter.

**Grey frames in tracking.** The refinement reads luminance only, so a frame that will be tracked
(:meth:`FlightLoop.wants_grey`) can be decoded straight to grey — for a JPEG about half the decode, the
largest cost of a tracked frame — and handed over with its ``encoded`` colour bytes: the detector
decodes those itself, in its process, and a frame that turns out to acquire is decoded in colour here.

Every answer says its path (``StageTimes.pose_from``: "wide", "fovea" or "refined" in acquisition,
"refined" with ``refine_start`` "track" or "tracked" in tracking) and carries the filter's step
(``StageTimes.track_result``). numpy only: this is the runtime wing.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from flightpose.estimate.fusion import PoseEstimate
from flightpose.estimate.pipeline import Estimator, StageTimes
from flightpose.loop.detector import decode_colour
from flightpose.track.filter import Tracker, TrackError, filter_measurement, measurement_from_estimate
from flightpose.track.inputs import MM_TO_M
from flightpose.wire.protocol import RAW_CHANNELS

#: a 6×6 covariance over (rad, m) → over (rad, mm): divide by this
_TO_MM = np.outer(MM_TO_M, MM_TO_M)


@dataclass
class LoopStats:
    """Frames per path and what the detector gave, over the loop's lifetime."""

    frames: int = 0
    acquisition: int = 0  # frames that ran the single-frame path on the frame's thread
    refined: int = 0  # frames answered by the refinement from the prediction
    tracked: int = 0  # frames answered by the prediction (the refinement did not hold the target)
    offered: int = 0  # tracked frames the detector took
    detections: int = 0  # detector results fused (or used to restart)
    detections_without_pose: int = 0
    restarts: int = 0  # tracks restarted from a detection the gate rejected

    def snapshot(self) -> dict[str, int]:
        return dict(self.__dict__)


class FlightLoop:
    """One camera stream through acquisition and tracking (one target). Not thread-safe: one caller.

    ``detector``: ``flightpose.loop.detector.ProcessDetector`` in flight, ``InlineDetector`` in evaluation,
    None for tracking without it (the network then runs only to acquire). ``hold_score``: the
    refinement's score from which a tracked frame's refinement holds the target (default: the
    refinement's convergence bar, ``RefineConfig.min_score``). ``max_lost``: without a detector, the
    consecutive frames the prediction may answer before the loop acquires again."""

    def __init__(
        self,
        estimator: Estimator,
        tracker: Tracker | None = None,
        detector=None,
        hold_score: float | None = None,
        max_lost: int = 10,
    ):
        if estimator.refiner is None:
            raise ValueError("estimator: the tracking loop needs an artifact with a refinement mesh")
        self.estimator = estimator
        self.tracker = tracker or Tracker()
        self.detector = detector
        self.hold_score = estimator.refiner.config.min_score if hold_score is None else float(hold_score)
        if isinstance(max_lost, bool) or not isinstance(max_lost, int) or max_lost < 0:
            raise ValueError(f"max_lost: expected an integer ≥ 0, found {max_lost!r}")
        self.max_lost = max_lost
        self._lost = 0  # frames in a row the refinement did not hold the target
        self.stats = LoopStats()
        if detector is not None:
            detector.clear()  # whatever it holds belongs to another stream
        # the refinement score of each recent tracked frame (NaN: lost), by stamp: what a late
        # detection is weighed against
        self._scores: OrderedDict[float, float] = OrderedDict()

    def reset(self) -> None:
        """A new stream: the track, its history and the detector's results of the old one go."""
        self.tracker.reset()
        self._scores.clear()
        self._lost = 0
        if self.detector is not None:
            self.detector.clear()

    def wants_grey(self, encoding=None) -> bool:
        """Whether the next frame, of wire ``encoding`` (None: an image file), may be decoded to grey
        with its colour bytes passed as ``step``'s ``encoded``: a JPEG/PNG (a raw frame is a view, its
        decode costs nothing) that will most likely be tracked — a track is held and the loop will not
        drop it for lost frames first."""
        if encoding in RAW_CHANNELS or not self.tracker.has_track:
            return False
        return self.detector is not None or self._lost < self.max_lost

    def step(
        self,
        image: np.ndarray,
        K: np.ndarray,
        stamp: float,
        budget_s: float | None = None,
        encoded=None,
    ) -> tuple[PoseEstimate, StageTimes]:
        """The answer to one frame captured at ``stamp`` (s, non-decreasing within a stream; a stamp
        before the track's is a new stream: :meth:`reset`). ``encoded``: the frame's colour JPEG/PNG
        bytes where ``image`` is its grey decode (see :meth:`wants_grey`); the detector gets those, and
        a frame that acquires is decoded from them in colour."""
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise TrackError("stamp", "a finite number of seconds", stamp)
        last = self.tracker.last_stamp
        if last is not None and stamp < last:  # the camera's clock went back: a new stream
            self.reset()
        self._fuse_detections(stamp)
        self.stats.frames += 1
        prediction = self.tracker.predict(stamp)  # None without a track
        if prediction is not None and self.detector is None and self._lost >= self.max_lost:
            self.tracker.reset()  # lost: the track's guess is not evidence against a new acquisition
            self._scores.clear()
            prediction = None
        if prediction is None:
            return self._acquire(image, K, stamp, budget_s, encoded)
        return self._track(image, K, stamp, prediction, budget_s, encoded)

    # -- the modes --
    def _acquire(self, image, K, stamp, budget_s, encoded=None):
        if encoded is not None and image.ndim == 2:  # the network reads colour
            image = decode_colour(encoded)
        self.stats.acquisition += 1
        self._lost = 0
        estimate, times = self.estimator.estimate(image, K, budget_s=budget_s)
        times.track_result = self.tracker.update(stamp, measurement_from_estimate(estimate))
        return estimate, times

    def _track(self, image, K, stamp, prediction, budget_s, encoded=None):
        prior = (prediction.R, prediction.t * 1e3, prediction.covariance / _TO_MM)
        failed = StageTimes(placed_by="track")
        got = self.estimator.refine_from_prior(
            image, K, prior, budget_s, min_score=self.hold_score, failed=failed
        )
        if got is not None:
            estimate, times = got
            self.stats.refined += 1
            self._lost = 0
            score = float(times.refine_score)
            times.track_result = self.tracker.update(stamp, filter_measurement(estimate, times))
        else:
            times, score = failed, float("nan")
            r = self.tracker.update(stamp, None)
            times.track_result = r
            if not r.has_track:  # the gap dropped the track: this frame acquires
                self.stats.frames -= 1
                return self._acquire(image, K, stamp, budget_s, encoded)
            self.stats.tracked += 1
            self._lost += 1
            times.pose_from = "tracked"
            estimate = PoseEstimate("ok", r.R, r.t * 1e3, covariance=r.covariance / _TO_MM)
        self._remember(stamp, score)
        colour = encoded if image.ndim == 2 else None  # the detector decodes it in its process
        if self.detector is not None and self.detector.submit(stamp, image, K, encoded=colour):
            self.stats.offered += 1
        return estimate, times

    # -- the detector's results --
    def _remember(self, stamp: float, score: float) -> None:
        self._scores[stamp] = score
        while len(self._scores) > self.tracker.config.history:
            self._scores.popitem(last=False)

    def _fuse_detections(self, now: float) -> None:
        if self.detector is None:
            return
        for det in self.detector.poll():
            if det.key > now:  # a frame of another stream (the clock went back since it was taken)
                continue
            m = measurement_from_estimate(det.estimate)
            if m is None:
                self.stats.detections_without_pose += 1
                continue
            own = self._scores.get(det.key, float("nan"))
            theirs = float(getattr(det.times, "refine_score", float("nan")))
            trust = not (own >= theirs)  # NaN on either side: the track has nothing better to offer
            confirmed = getattr(det.times, "pose_from", "") == "refined"  # its refinement converged on it
            before = self.tracker.stats.late_restarts
            got = self.tracker.update_late(det.key, m, restart_if_gated=trust, may_restart=confirmed)
            if got is not None:
                self.stats.detections += 1
                self.stats.restarts += self.tracker.stats.late_restarts - before
