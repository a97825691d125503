"""One tracked scorer (flightpose.measure.scoring.TrackedScores) behind both tracked reports: `flightpose eval
--track` (score_tracked, its own filter over the measurements) and a replay of ``serve --track``
(sim_link.replay.tracked_report, the poses the service published) give identical scores when the
filter's poses are the same. The filter here is a stand-in that returns fixed poses, and the pose
messages carry exactly those poses (quaternions the rotations were made from; translations in m and
covariances in the wire's order and units, from which the runtime's mm values are what the wire's reader
gives), so any difference is a difference of scoring."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from flightpose.core.geometry import quaternion_to_matrix
from flightpose.estimate.fusion import PoseEstimate
from flightpose.measure import metrics
from flightpose.measure.scoring import TrackedScores, score_tracked
from flightpose.track import filter as track
from sim_link.recording import Frame, Target, Truth
from sim_link.replay import ReplayRun, Send, tracked_report

RATE_HZ = 10.0
N = 12  # frames per sequence
K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def _quaternion(rng, axis_angle_deg) -> list[float]:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    half = np.deg2rad(axis_angle_deg) / 2
    return [float(np.cos(half)), *(float(v) for v in np.sin(half) * axis)]


def _spd(rng, scale: np.ndarray) -> np.ndarray:
    a = rng.normal(size=(6, 6)) * 0.3 + np.eye(6)
    return (a @ a.T) * np.outer(scale, scale)


def _wire(cov_m: np.ndarray) -> list[float]:
    """The wire's row-major (trans, rot) order of a (rot, trans) covariance in m: a permutation only."""
    from flightpose.wire.pose import _WIRE_ORDER as order

    return np.asarray(cov_m, np.float64)[np.ix_(order, order)].ravel().tolist()


def _on_the_wire(rng, t_true_mm: np.ndarray, noise_mm: float, scale_m: np.ndarray):
    """A pose's translation and covariance as a message carries them (t in m, the wire's covariance over
    (m, rad)), and in the runtime's units (mm) exactly as the wire's reader gives them back."""
    from flightpose.wire.pose import covariance_from_wire

    t_m = ((t_true_mm + rng.normal(scale=noise_mm, size=3)) * 1e-3).tolist()
    cov = _spd(rng, scale_m)
    wire = _wire(0.5 * (cov + cov.T))
    return (t_m, wire), np.asarray(t_m, np.float64) * 1e3, covariance_from_wire(wire)


def _world(seed: int = 3):
    """Two sequences of a tumbling, approaching target: truth, raw estimates, the filter's poses."""
    rng = np.random.default_rng(seed)
    frames = []  # (sequence, k, truth R, truth t mm, estimate, q raw, the filter's result, q filtered, wire)
    for seq in range(2):
        for k in range(N):
            R_true = quaternion_to_matrix(np.asarray(_quaternion(rng, 3.0 * k + 40 * seq), np.float64))
            t_true = np.array([20.0 * seq, -10.0, 600.0 + 90.0 * k + 30.0 * seq])
            q_raw = _quaternion(rng, 2.0 * k + 40 * seq + 1.5)
            raw_wire = None
            if k == 4 and seq == 0:
                est = PoseEstimate(status="no_pose")
            else:
                raw_wire, t_mm, cov_mm = _on_the_wire(
                    rng, t_true, 5.0, np.array([0.02] * 3 + [4e-3, 4e-3, 12e-3])
                )
                est = PoseEstimate(
                    status="ok",
                    R=quaternion_to_matrix(np.asarray(q_raw, np.float64)),
                    t=t_mm,
                    covariance=cov_mm,
                )
            q_trk = _quaternion(rng, 3.0 * k + 40 * seq + 0.5)
            has = not (k == 0 and seq == 1)
            trk_wire, t_mm, cov_mm = _on_the_wire(rng, t_true, 2.0, np.array([0.01] * 3 + [2e-3, 2e-3, 6e-3]))
            result = track.TrackResult(
                stamp=0.0,
                mode="tracking" if k >= 3 else "acquisition",
                R=quaternion_to_matrix(np.asarray(q_trk, np.float64)) if has else np.full((3, 3), np.nan),
                t=t_mm if has else np.full(3, np.nan),
                covariance=cov_mm,
                angular_velocity=np.zeros(3),
                velocity=np.zeros(3),
                measured=est.ok,
                accepted=est.ok and k != 7,
                gated_out=k == 7,
                reacquired=k == 0,
                mahalanobis=4.5 if k == 7 else float(k),
                nis=float("nan"),
                dt=0.1,
            )
            wire = (raw_wire, trk_wire if has else None)
            frames.append((seq, k, R_true, t_true, est, q_raw, result, q_trk if has else None, wire))
    return frames


def _messages(frames) -> list[dict]:
    out = []
    for _, _, _, _, est, q_raw, r, q_trk, (raw, trk) in frames:
        out.append(
            {
                "status": est.status,
                "mode": r.mode,
                "gated_out": r.gated_out,
                "mahalanobis": float(r.mahalanobis) if np.isfinite(r.mahalanobis) else None,
                "quaternion": q_raw if est.ok else None,
                "translation_m": raw[0] if raw is not None else None,
                "covariance": raw[1] if raw is not None else None,
                "filtered_quaternion": q_trk,
                "filtered_translation_m": trk[0] if trk is not None else None,
                "filtered_covariance": trk[1] if trk is not None else None,
            }
        )
    return out


def test_eval_track_and_replay_score_the_same_tracked_poses_identically(monkeypatch):
    world = _world()
    vertices = np.random.default_rng(0).uniform(-50.0, 50.0, (200, 3))
    target = Target("box", 1, 173.2, vertices)
    pts = metrics.sample_vertices(vertices, 1000, 0)
    results = {}  # stamp -> the filter's result, for the stand-in filter of score_tracked
    records, estimates, run = [], [], ReplayRun(mode="lockstep", rate=1.0)
    for i, ((seq, k, R_true, t_true, est, *_), msg) in enumerate(zip(world, _messages(world), strict=True)):
        source = f"seq_00000{seq}/000000/rgb/{k:06d}.png"
        stamp = 100.0 * seq + k / RATE_HZ
        results[stamp] = world[i][6]
        records.append(
            SimpleNamespace(
                scene_id=f"seq_00000{seq}/000000",
                gt_index=0,
                image_id=k,
                stamp=stamp,
                R=R_true,
                t_mm=t_true,
                K=K,
                depth_mm=float(t_true[2]),
                image_path=source,
            )
        )
        estimates.append(est)
        run.frames.append(
            Frame(int(stamp * 1e9), {"K": K.tolist()}, b"", Truth(R_true, t_true, 1, source, 0))
        )
        run.sends.append(Send(i, i, int(stamp * 1e9), int(stamp * 1e9)))
        run.answers[i] = (int(stamp * 1e9) + 1000, msg)

    class StandIn:
        """The pose filter of score_tracked, returning the poses the service published."""

        def __init__(self, config):
            pass

        def update(self, stamp, measurement):
            return results[stamp]

    monkeypatch.setattr(track, "Tracker", StandIn)
    raw_eval, table_eval, frames_eval = score_tracked(records, estimates, pts, 173.2, rate_hz=RATE_HZ)
    table_replay, rows = tracked_report(run, target, pts)

    shared = [k for k in table_eval if k in table_replay]
    for key in ("add_0.1d", "rep_5px", "speed", "detected", "depth_edges_mm", "jitter_deg", "nees_mean"):
        assert key in shared, key
    for key in (*shared, "gated_out", "tracking_pct", "n_sequences"):
        assert table_replay[key] == table_eval[key], key
    for key, value in raw_eval.items():
        assert table_replay["raw"][key] == value, key
    assert table_eval["n_sequences"] == 2 and table_eval["gated_out"] == 2
    assert table_eval["jitter_deg"] is not None and raw_eval["nees_mean"] is not None
    assert sum(f["add_mm"] is None for f in frames_eval) == 1  # the frame without a track
    for mine, theirs in zip(rows, frames_eval, strict=True):
        for key in ("status", "mode", "gated_out", "mahalanobis", "add_mm", "rep_px", "rot_deg", "e_t"):
            assert mine[key] == theirs[key], key


def test_a_sequence_break_keeps_jitter_pairs_within_sequences():
    """TrackedScores: pairs never straddle ``end_sequence``, a frame without a pose pairs with neither
    neighbour, and only what the filter measured counts for the raw stream's NEES."""
    R, t = np.eye(3), np.array([0.0, 0.0, 1.0])
    pose = SimpleNamespace(R=R, t=t, covariance=np.eye(6) * 1e-4)
    scores = TrackedScores()
    assert [scores.add(R, t, pose, pose if k != 1 else None, pose) for k in range(3)] == [0.0, None, 0.0]
    scores.end_sequence()
    for _ in range(2):
        scores.add(R, t, pose, pose, None)
    scores.end_sequence()
    scores.end_sequence()  # nothing open: nothing changes
    assert scores.raw_sums.pairs == 2 + 1 and scores.tracked_sums.pairs == 0 + 1
    assert len(scores.raw_nees) == 3 and len(scores.tracked_nees) == 4
    assert scores.tracked()["jitter_deg"] == 0.0 and scores.raw()["nees_mean"] == 0.0
