"""The estimator's outcome for one frame: a pose (``ok``) or why there is none, and the path that gave it.

A leaf: the estimator (:mod:`flightpose.estimate.fusion`) returns these and the wire's pose message
(:mod:`flightpose.wire.protocol`) carries them, so a wire client reads the list without loading the estimator.
"""

from __future__ import annotations

from typing import Literal

#: ``ok``: this frame supports this pose (the network's, or the refinement's that converged on the frame);
#: ``predicted``: a held track's prediction at the frame's stamp, the frame itself not supporting a pose
#: (the refinement from the prediction lost the target), with the filter's grown covariance, for at
#: most the loop's coast time after the last supported frame; ``lost``: a held track past its coast
#: time, no pose; the rest: no pose, and why
Status = Literal["ok", "predicted", "lost", "no_target", "too_few_inliers", "pnp_failed", "passes_disagree"]

#: the path that gave a frame's pose: the wide pass, the fovea pass, the model-based refinement, or the pose
#: filter's prediction (the refinement from it lost the target)
PoseFrom = Literal["wide", "fovea", "refined", "tracked"]
