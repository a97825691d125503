"""What the estimator records of one frame: the path that gave its pose, and the seconds its stages took.

Every value a path field takes is in its type: the service counts by them (``poses_from_*``,
``refine_skipped_*``, ``fovea_skipped_deadline`` in ``flightpose.wire.telemetry.COUNTERS``) and the pose
message carries them (``pose_from``, ``fovea_placed_by``, ``fovea_skipped``, ``refine_start``,
``refine_skipped``). The stages are telemetry's (``ESTIMATOR_STAGES``), by their wire names.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from flightpose.core.status import PoseFrom, Status
from flightpose.wire.telemetry import ESTIMATOR_STAGES

if TYPE_CHECKING:
    import numpy as np

#: what placed the fovea pass: this frame's wide pass, or a track's prediction (also the mark of a frame
#: refined from the track's prediction, with no fovea pass); empty: neither
PlacedBy = Literal["", "wide", "track"]
#: why the fovea pass did not run: the budget left after the wide pass could not afford it, or the wide
#: pass gave no pose and no cell confident enough to place it; empty: it ran, or was not asked for
FoveaSkipped = Literal["", "deadline", "no_wide_pose"]
#: the wide pass's own outcome (fusion's status); empty: no wide pass ran (a track placed the fovea)
WideStatus = Literal["", Status]
#: the pose the refinement started from: a pass's, or a track's prediction; empty: it did not run
RefineStart = Literal["", "wide", "fovea", "track"]
#: why the refinement's pose was not taken: the budget could not afford it (or stopped it), it did not
#: converge, or the target was smaller than it was calibrated for; empty: taken, or nothing refined
RefineSkipped = Literal["", "deadline", "not_converged", "too_small"]
#: the fovea pass's stages, in the order ``Estimator.estimate_fovea`` returns their seconds
FOVEA_STAGES = tuple(name for name in ESTIMATOR_STAGES if name.startswith("fovea_"))


def _no_times() -> dict[str, float]:
    return dict.fromkeys(ESTIMATOR_STAGES, 0.0)


@dataclass
class FrameRecord:
    """One frame's path through the estimator (and the stream loop), and its ``times``: seconds per
    stage of ``telemetry.ESTIMATOR_STAGES`` (0 for a stage that did not run)."""

    pose_from: PoseFrom = "wide"
    fovea_skipped: FoveaSkipped = ""
    placed_by: PlacedBy = ""
    # a wide_status other than "ok" with placed_by "wide": the fovea was placed by the wide pass's most
    # confident cell (FoveaConfig.cell_fallback; or the faint-cell search, faint_cell)
    wide_status: WideStatus = ""
    # the fovea was placed by the faint-cell search (no wide cell reached the objectness threshold:
    # FoveaConfig.faint_cell_min_score); its pose stands only where the refinement converged on it
    faint_cell: bool = False
    # the refined pose came from one of the refinement's alternative starts (RefineConfig.alternative_starts)
    refine_alternative: bool = False
    # ... or from a turned start, none nearer having converged (RefineConfig.rotation_hypotheses)
    refine_turned: bool = False
    refine_start: RefineStart = ""
    refine_skipped: RefineSkipped = ""
    # the refinement's convergence score: the inlier fraction of the silhouette (NaN: it did not run)
    refine_score: float = float("nan")
    refine_points: int = 0  # the silhouette samples it scored (0: it sampled none: no evidence either way)
    # the starts it fitted: the first, then its restarts or alternatives (RefineResult.starts); 0: none ran
    refine_starts: int = 0
    # the network's pose (R, t mm) the refinement started from (None when it did not run): what
    # evaluation compares the refined pose with ("made worse")
    refine_from: tuple[np.ndarray, np.ndarray] | None = None
    # the pose filter's step on this frame (a flightpose.track.filter.TrackResult) when the stream loop
    # (flightpose.loop.flight_loop) ran it
    track_result: object | None = None
    # what the pose filter raised on this frame instead (the loop reset the track; the single-frame
    # path's pose goes out unfiltered)
    track_error: Exception | None = None
    times: dict[str, float] = field(default_factory=_no_times)

    def times_ms(self) -> dict[str, float]:
        """``times`` in milliseconds, by stage."""
        return {name: seconds * 1e3 for name, seconds in self.times.items()}

    @property
    def edge_score(self) -> float:
        """The refinement's score as evidence about the pose (what ``NoTargetRule.confirm`` judges): NaN
        where it did not run (no refinement, skipped for the deadline or a target too small) or sampled
        none of the silhouette the pose predicts (the target's outline beyond the frame)."""
        if (
            not self.refine_start
            or self.refine_skipped in ("deadline", "too_small")
            or not self.refine_points
        ):
            return float("nan")
        return float(self.refine_score)
