"""The pose message of each estimator outcome: a pose where the frame supports one (`ok`) or where a held
track's prediction answers a frame that supports none (`predicted`), none for `lost` and the rest."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from flightpose.estimate.fusion import PoseEstimate
from flightpose.estimate.record import FrameRecord
from flightpose.service.messages import answer_message
from flightpose.wire.codec import decode_header
from tests.test_protocol import hdr


def _answer(estimate: PoseEstimate, pose_from="refined"):
    header = decode_header(msgpack.packb(hdr()))
    return answer_message(
        header,
        estimate,
        FrameRecord(pose_from=pose_from),
        seq=0,
        times={},
        deadline=200.0,
        late=False,
        sha256="",
        track_fields={},
    )


@pytest.mark.parametrize("status", ["ok", "predicted"])
def test_ok_and_predicted_carry_their_pose_and_covariance(status):
    cov = np.diag([1e-4] * 3 + [4.0] * 3)
    msg = _answer(PoseEstimate(status, np.eye(3), np.array([1.0, 2.0, 900.0]), covariance=cov), "tracked")
    assert msg.status == status and msg.quaternion is not None and msg.covariance is not None
    np.testing.assert_allclose(msg.translation_m, [1e-3, 2e-3, 0.9])


@pytest.mark.parametrize("status", ["lost", "no_target"])
def test_lost_and_no_target_carry_no_pose(status):
    msg = _answer(PoseEstimate(status), "tracked")
    assert msg.status == status and msg.quaternion is None and msg.translation_m is None
