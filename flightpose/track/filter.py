"""Pose tracking: an error-state Kalman filter over the stream of fused poses.

State: the target's attitude ``R`` (model → camera), its position ``t`` (mm, camera optical frame),
its angular velocity ``ω`` (rad/s, camera axes) and its linear velocity ``v`` (mm/s). Constant-velocity
motion model::

    R(s + dt) = exp([ω dt]×) · R(s)        t(s + dt) = t(s) + v dt

driven by white angular and linear acceleration (spectral densities in :class:`TrackConfig`). The
state lives on SO(3) × R³ × R³ × R³ rather than on SE(3) with a coupled twist: the model origin is the
target's centre, so a tumbling target spins about ``t`` and the two motions are independent.

Errors follow :class:`flightpose.estimate.fusion.PoseEstimate`'s covariance: a *left* rotation perturbation
about the camera axes, ``R = exp([δθ]×) · R̄``, ordered (rotation, translation), so the fused pose's
6×6 covariance is the measurement noise as it is: no reordering, and no change of unit (fusion, the
refinement and the filter all work in mm). The error state is (δθ, δt, δω, δv).

Every measurement is gated by its Mahalanobis distance to the prediction (χ² with 6 dof). A gated-out
measurement is counted and reported with its distance; after ``max_consecutive_rejections`` of them,
or a gap longer than ``max_gap_s`` without an accepted one, the track is dropped and the filter
re-acquires from the next measurement. A new track is *tentative* (mode ``acquisition``) until
``confirm_updates`` consecutive measurements agree with it (mode ``tracking``): a single flipped pose
can start a track but cannot confirm one. Time steps come from the capture stamps, so irregular rates
and dropped frames are handled by ``dt``, not by frame counts.

numpy only: this is the runtime wing (no torch, no export/, no sim_link/).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from flightpose.core.so3 import left_jacobian, so3_exp, so3_log
from flightpose.track.config import TrackConfig
from flightpose.track.inputs import EdgeInformation, Measurement, TrackError

Mode = Literal["acquisition", "tracking"]

_I3 = np.eye(3)


@dataclass(frozen=True)
class Prediction:
    """The track's pose at a stamp, without a measurement: the window the foveated pass can use."""

    stamp: float
    mode: Mode
    R: np.ndarray
    t: np.ndarray  # mm
    covariance: np.ndarray  # 6×6 over (δθ rad, δt mm), left perturbation as fusion's
    angular_velocity: np.ndarray  # rad/s, camera axes
    velocity: np.ndarray  # mm/s


@dataclass(frozen=True)
class TrackResult:
    """What one :meth:`Tracker.update` did. Pose fields are NaN when there is no track; the frame whose
    rejection dropped the track keeps the prediction as its pose (mode already ``acquisition``)."""

    stamp: float
    mode: Mode
    R: np.ndarray
    t: np.ndarray  # mm
    covariance: np.ndarray  # 6×6 over (δθ rad, δt mm)
    angular_velocity: np.ndarray  # rad/s
    velocity: np.ndarray  # mm/s
    measured: bool  # a measurement came with this step
    accepted: bool  # it was fused (or started a track)
    gated_out: bool  # it was rejected by the gate (the pose is the prediction)
    reacquired: bool  # a new track started from this measurement
    mahalanobis: float  # √(yᵀ S⁻¹ y) of the measurement against the prediction; NaN when not gated
    nis: float  # yᵀ S⁻¹ y, the normalised innovation squared (χ², 6 dof, when consistent)
    dt: float  # s since the last accepted measurement; NaN when there was no track
    # the measurement this step was given (None: none): what eval --track scores the raw stream's NEES by
    measurement: Measurement | EdgeInformation | None = None

    @property
    def has_track(self) -> bool:
        return bool(np.isfinite(self.R[0, 0]))


@dataclass
class TrackStats:
    """Counters over the tracker's lifetime."""

    measurements: int = 0
    accepted: int = 0
    gated_out: int = 0
    reacquisitions: int = 0  # tracks started (the first one included)
    dropped_rejections: int = 0  # tracks dropped after N consecutive rejections
    dropped_gaps: int = 0  # tracks dropped after a gap longer than T
    confirmed: int = 0  # tentative tracks that reached "tracking"
    max_gated_mahalanobis: float = 0.0
    late_fused: int = 0  # measurements fused at an earlier frame's stamp (update_late)
    late_restarts: int = 0  # ... that restarted the track from themselves (restart_if_gated)
    restarts: int = 0  # measurements in time that restarted the track from themselves (restart_if_gated)
    late_too_old: int = 0  # ... that came for a stamp older than the history: not fused
    gated_mahalanobis: deque[float] = field(
        default_factory=lambda: deque(maxlen=64), repr=False
    )  # the last 64

    def snapshot(self) -> dict[str, float | int]:
        return {k: v for k, v in self.__dict__.items() if k != "gated_mahalanobis"}

    def copy(self) -> TrackStats:
        return replace(self, gated_mahalanobis=deque(self.gated_mahalanobis, maxlen=64))


@dataclass(frozen=True)
class _Entry:
    """One logged update: its stamp, the filter's state before it, its measurement, whether a
    gated-out measurement there restarts the track, and whether it may restart a tentative one
    (``Tracker.update_late``)."""

    stamp: float
    state: tuple
    measurement: Measurement | EdgeInformation | None
    restart_if_gated: bool = False
    may_restart: bool = True
    late: bool = False  # fused by update_late (its restart counted as a late one)
    keep_rates: bool = False  # its restart keeps the old track's rates (update_late)


# ----------------------------------------------------------------------------------- the filter

_NAN3 = np.full(3, np.nan)
_NAN33 = np.full((3, 3), np.nan)
_NAN66 = np.full((6, 6), np.nan)


class Tracker:
    """The filter with its lifetime (one target, one camera stream). Not thread-safe."""

    def __init__(self, config: TrackConfig | None = None):
        self.config = config = config if config is not None else TrackConfig()
        self.stats = TrackStats()
        q_w, q_v = config.angular_accel_psd, config.linear_accel_psd_mm2
        # Q(dt) = dt³/3 · _q3 + dt²/2 · _q2 + dt · _q1 over (δθ, δt, δω, δv)
        self._q3 = np.zeros((12, 12))
        self._q2 = np.zeros((12, 12))
        self._q1 = np.zeros((12, 12))
        for pos, vel, q in ((0, 6, q_w), (3, 9, q_v)):
            for a in range(3):
                self._q3[pos + a, pos + a] = q
                self._q2[pos + a, vel + a] = self._q2[vel + a, pos + a] = q
                self._q1[vel + a, vel + a] = q
        self._P0_rates = np.diag(
            [config.initial_angular_rate_sigma**2] * 3 + [config.initial_velocity_sigma_mm**2] * 3
        )
        self.reset()

    # -- state --
    def reset(self) -> None:
        """Forget the track and its history (the counters stay): a new stream."""
        self._drop()
        self._log: deque[_Entry] = deque(maxlen=self.config.history)

    def _drop(self) -> None:
        """Forget the track (a gap, N rejections): the history stays, a late measurement may replay it."""
        self._stamp: float | None = None  # stamp of the last accepted measurement
        self._R = _NAN33
        self._t = _NAN3
        self._w = _NAN3
        self._v = _NAN3
        self._P = np.full((12, 12), np.nan)
        self._mode: Mode = "acquisition"
        self._hits = 0  # consecutive accepted measurements of the current track
        self._misses = 0  # consecutive gated-out measurements
        self._edge_stamp: float | None = None  # stamp of the last edges fused (edge_correlation_s)

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def has_track(self) -> bool:
        return self._stamp is not None

    @property
    def last_stamp(self) -> float | None:
        """The stamp of the last accepted measurement (None without a track)."""
        return self._stamp

    def _propagate(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Predicted (R, t, P) after ``dt`` from the last accepted state; ω and v are unchanged."""
        phi = self._w * dt
        Phi = so3_exp(phi)
        F = np.eye(12)
        F[0:3, 0:3] = Phi  # a left perturbation is carried by the rotation applied after it
        F[0:3, 6:9] = left_jacobian(phi) * dt
        F[3:6, 9:12] = _I3 * dt
        Q = (dt**3 / 3.0) * self._q3 + (dt**2 / 2.0) * self._q2 + dt * self._q1
        P = F @ self._P @ F.T + Q
        return Phi @ self._R, self._t + self._v * dt, 0.5 * (P + P.T)

    def predict(self, stamp: float) -> Prediction | None:
        """The track's pose and covariance at ``stamp`` (no update, no state change); None without a track."""
        if self._stamp is None:
            return None
        stamp = _check_stamp(stamp)
        R, t, P = self._propagate(max(stamp - self._stamp, 0.0))
        return Prediction(stamp, self._mode, R, t, P[:6, :6].copy(), self._w.copy(), self._v.copy())

    def fovea_prior_mm(self, stamp: float) -> np.ndarray | None:
        """Where the track predicts the target at ``stamp``: its position in mm, sensor frame, to place
        the fovea pass without a wide pass (``Estimator.estimate(..., prior_t_mm=...)``, the loop of an
        artifact without a refinement mesh); None without a track, and for a tentative one unless
        ``TrackConfig.place_fovea_when_tentative``."""
        if self._mode != "tracking" and not self.config.place_fovea_when_tentative:
            return None
        pred = self.predict(stamp)
        return None if pred is None else pred.t

    def _start(self, stamp: float, m: Measurement, rates: tuple | None = None) -> None:
        """A new track from ``m``, at rest (its rates' covariance the initial one), or moving at ``rates``
        (ω, v and their 6×6 covariance: the old track's, where a restart keeps them)."""
        self._stamp = stamp
        self._edge_stamp = None
        self._R, self._t = m.R.copy(), m.t.copy()
        self._w, self._v = np.zeros(3), np.zeros(3)
        P = np.zeros((12, 12))
        P[:6, :6] = m.covariance
        P[6:, 6:] = self._P0_rates
        if rates is not None and np.all(np.isfinite(rates[0])) and np.all(np.isfinite(rates[1])):
            self._w, self._v = rates[0], rates[1]
            P[6:, 6:] = rates[2] if np.all(np.isfinite(rates[2])) else self._P0_rates
        self._P = P
        self._mode = "acquisition"
        self._hits, self._misses = 1, 0
        self.stats.accepted += 1
        self.stats.reacquisitions += 1
        if self.config.confirm_updates <= 1:
            self._confirm()

    def _confirm(self) -> None:
        self._mode = "tracking"
        self.stats.confirmed += 1

    def _result(
        self,
        stamp: float,
        pose: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
        *,
        measured: bool,
        accepted: bool = False,
        gated_out: bool = False,
        reacquired: bool = False,
        nis: float = float("nan"),
        dt: float = float("nan"),
        rates: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> TrackResult:
        """The result of a step: ``pose`` = (R, t, P) or None (no track); the mode is the tracker's now."""
        d = math.sqrt(nis) if nis >= 0.0 else float("nan")  # NaN ≥ 0 is False
        if pose is None:
            return TrackResult(
                stamp, "acquisition", _NAN33, _NAN3, _NAN66, _NAN3, _NAN3,
                measured, accepted, gated_out, reacquired, d, nis, dt,
            )  # fmt: skip
        R, t, P = pose
        w, v = rates if rates is not None else (self._w, self._v)
        return TrackResult(
            stamp, self._mode, R, t, P[:6, :6].copy(), w.copy(), v.copy(),
            measured, accepted, gated_out, reacquired, d, nis, dt,
        )  # fmt: skip

    def update(
        self,
        stamp: float,
        measurement: Measurement | EdgeInformation | None,
        restart_if_gated: bool = False,
    ) -> TrackResult:
        """One frame: predict to ``stamp`` (s, the frame's capture time) and fuse ``measurement``
        (None: the frame gave no pose; the result is the prediction). An ``EdgeInformation`` (a
        refinement that started from this filter's prediction at ``stamp``) is fused in information
        form: ``P⁺ = P̄ − P̄Hᵀ(I + IₑP̄ₚₚ)⁻¹IₑHP̄``, ``δx = P⁺Hᵀ(Iₑ + P̄ₚₚ⁻¹)(x̂ ⊖ x̄)``, whose pose part is
        the refined pose itself; it is gated by how far that pose lies from the prediction.

        ``restart_if_gated``: a measurement the gate rejects starts a new track from itself instead (the
        caller trusts it over the track: a pose the frame's own refinement confirmed where the track's lost
        the target), as in :meth:`update_late`.

        A stamp earlier than the last accepted measurement's is an input error (the past is fused
        into the present by :meth:`update_late`, not here): :class:`TrackError`.
        """
        stamp = _check_stamp(stamp)
        if self._stamp is not None and stamp < self._stamp:
            raise TrackError("stamp", f"≥ {self._stamp!r} (the last accepted measurement's)", stamp)
        if self._log and stamp < self._log[-1].stamp:  # out of order: nothing before it can be replayed
            self._log.clear()
        entry = _Entry(stamp, self._state(), measurement, restart_if_gated)
        self._log.append(entry)
        return replace(self._apply(entry), measurement=measurement)

    def update_late(
        self,
        stamp: float,
        measurement: Measurement | EdgeInformation,
        restart_if_gated: bool = False,
        may_restart: bool = True,
        keep_rates: bool = False,
    ) -> TrackResult | None:
        """Fuse a measurement of an earlier frame (``stamp`` at or before the last update's) as if it
        had come in time: the filter goes back to its state before the first update at or after
        ``stamp`` (kept for the last ``TrackConfig.history`` updates), fuses it, and replays the later
        updates with their own measurements — exact retrodiction by re-filtering, which costs one
        update per replayed frame. ``restart_if_gated``: a measurement the gate rejects there starts a
        new track from itself instead (the caller trusts it over the track: a refined network pose
        where the track's own refinement scored lower or lost the target), and the updates the old
        track made from that stamp on are not replayed (they were refined from its predictions).
        ``may_restart`` False: a pose nothing confirmed (a network pose its refinement did not converge
        on) — where the gate rejects it, even a tentative track keeps its prediction and counts the miss
        instead of restarting from it. ``keep_rates``: a restart starts the new track with the old one's
        rates (ω, v and their covariance) instead of none: the caller judged that the track lost the
        target's pose, not its motion (a fit in another basin the frame's appearance rejects; a zero-rate
        start on an approach predicts the next frame a few percent too far, where the fit meets that basin
        again). Returns the late measurement's own result, or
        None when ``stamp`` is older than the history (counted in ``stats.late_too_old``). A stamp
        newer than every update is an ordinary :meth:`update`."""
        stamp = _check_stamp(stamp)
        entries, j, too_old = self._replay_point(stamp)
        if j is None:
            return self.update(stamp, measurement)
        if too_old:
            self.stats.late_too_old += 1
            return None
        self._restore(entries[j].state)
        self._log = deque(entries[:j], maxlen=self.config.history)
        late = _Entry(
            stamp, self._state(), measurement, restart_if_gated and may_restart, may_restart, True, keep_rates
        )
        self._log.append(late)
        result = replace(self._apply(late), measurement=measurement)
        self.stats.late_fused += 1
        restarted = result.reacquired and restart_if_gated
        if restarted:  # the later updates were refinements from the old track's predictions
            return result
        for e in entries[j:]:
            self._log.append(replace(e, state=self._state()))
            self._apply(e)
        return result

    def gates_out(self, stamp: float, measurement: Measurement | EdgeInformation) -> bool:
        """Whether the gate rejects ``measurement`` of the frame at ``stamp`` (at or before the last update's:
        against the state :meth:`update_late` would fuse it into), without changing anything: where the
        caller's trust then matters (``restart_if_gated``, ``keep_rates``; a tentative track restarts from a
        pose its gate rejects either way, the trust deciding only whether the rates go with it). False without a
        track there and where the stamp is older than the history (nothing to reject it)."""
        stamp = _check_stamp(stamp)
        entries, j, too_old = self._replay_point(stamp)
        if j is None:
            return self._contested(stamp, measurement)
        if too_old:
            return False
        now = self._state()
        try:
            self._restore(entries[j].state)
            return self._contested(stamp, measurement)
        finally:
            self._restore(now)

    def _replay_point(self, stamp: float) -> tuple[list[_Entry], int | None, bool]:
        """Where a measurement of ``stamp`` goes in the log: (its entries, the first at or after ``stamp`` —
        None where the stamp is newer than every update — and whether it is older than the history)."""
        entries = list(self._log)
        j = next((k for k, e in enumerate(entries) if e.stamp >= stamp), None)
        return entries, j, j == 0 and entries[0].stamp > stamp

    def _contested(self, stamp: float, m: Measurement | EdgeInformation) -> bool:
        """Whether the present state is a track whose gate rejects ``m`` at ``stamp``."""
        return self._stamp is not None and self._gated(stamp, m)

    def _apply(self, entry: _Entry) -> TrackResult:
        m = entry.measurement
        rates = None
        if (
            entry.restart_if_gated
            and m is not None
            and self._stamp is not None
            and self._gated(entry.stamp, m)
        ):
            if entry.late:
                self.stats.late_restarts += 1
            else:
                self.stats.restarts += 1
            rates = (self._w.copy(), self._v.copy(), self._P[6:, 6:].copy()) if entry.keep_rates else None
            self._drop()
        return self._update(entry.stamp, m, entry.may_restart, rates)

    def _gated(self, stamp: float, m: Measurement | EdgeInformation) -> bool:
        """Whether the gate would reject ``m`` at ``stamp`` (no state change)."""
        R_bar, t_bar, P_bar = self._propagate(max(stamp - self._stamp, 0.0))
        _, _, nis = self._innovation(m, R_bar, t_bar, P_bar)  # the update's own gate
        return not nis <= self.config.gate_chi2

    def _state(self) -> tuple:
        return (self._stamp, self._R, self._t, self._w, self._v, self._P, self._mode, self._hits,
                self._misses, self._edge_stamp, self.stats.copy())  # fmt: skip

    def _restore(self, state: tuple) -> None:
        (self._stamp, self._R, self._t, self._w, self._v, self._P, self._mode, self._hits,
         self._misses, self._edge_stamp, stats) = state  # fmt: skip
        self.stats.__dict__.update(stats.copy().__dict__)  # the same object: holders keep seeing it

    def _update(
        self,
        stamp: float,
        measurement: Measurement | EdgeInformation | None,
        may_restart: bool = True,
        rates: tuple | None = None,
    ) -> TrackResult:
        """One update; ``rates``: what a track started here moves at (``_start``; a restart that keeps them)."""
        cfg = self.config
        if self._stamp is not None:
            dt = stamp - self._stamp
            if dt > cfg.max_gap_s:  # coasting this long on a constant-rate guess is not a track
                self.stats.dropped_gaps += 1
                self._drop()
        if measurement is None:
            if self._stamp is None:
                return self._result(stamp, None, measured=False)
            dt = stamp - self._stamp
            return self._result(stamp, self._propagate(dt), measured=False, dt=dt)

        self.stats.measurements += 1
        if isinstance(measurement, EdgeInformation) and self._stamp is None:
            measurement = Measurement(measurement.R, measurement.t, measurement.covariance)
        if self._stamp is None:
            self._start(stamp, measurement, rates)
            return self._result(
                stamp, (self._R, self._t, self._P), measured=True, accepted=True, reacquired=True
            )

        dt = stamp - self._stamp
        R_bar, t_bar, P_bar = self._propagate(dt)
        y, S_inv, nis = self._innovation(measurement, R_bar, t_bar, P_bar)
        if not nis <= cfg.gate_chi2:  # NaN is out too
            return self._reject(stamp, measurement, (R_bar, t_bar, P_bar), nis, dt, may_restart)
        if isinstance(measurement, EdgeInformation):
            # correlated frames: information per τ since the last edges fused (a detector's pose in
            # between is independent of them and does not count)
            since = dt if self._edge_stamp is None else stamp - self._edge_stamp
            share = min(1.0, since / cfg.edge_correlation_s)
            P, dx = self._fuse_edges(measurement, P_bar, y, share)
            self._edge_stamp = stamp
        else:
            P, dx = self._fuse_pose(measurement, P_bar, S_inv, y)
        return self._accept(stamp, R_bar, t_bar, P, dx, nis, dt)

    @staticmethod
    def _innovation(
        measurement: Measurement | EdgeInformation, R_bar: np.ndarray, t_bar: np.ndarray, P_bar: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None, float]:
        """The innovation ``y = x̂ ⊖ x̄`` against the prediction (R̄, t̄, P̄), ``S⁻¹`` and the NIS
        ``yᵀ S⁻¹ y``, with ``S = P̄ₚₚ`` (+ the measurement's covariance for a pose; the edges' pose is
        gated by the prediction's alone); (y, None, ∞) when S is singular."""
        y = np.concatenate([so3_log(measurement.R @ R_bar.T), measurement.t - t_bar])
        edges = isinstance(measurement, EdgeInformation)
        try:
            S_inv = np.linalg.inv(P_bar[:6, :6] + (0.0 if edges else measurement.covariance))
            nis = float(y @ S_inv @ y)
        except np.linalg.LinAlgError:
            S_inv, nis = None, float("inf")
        return y, S_inv, nis

    def _reject(
        self,
        stamp: float,
        measurement: Measurement | EdgeInformation,
        predicted: tuple[np.ndarray, np.ndarray, np.ndarray],
        nis: float,
        dt: float,
        may_restart: bool = True,
    ) -> TrackResult:
        """A measurement the gate rejects: a tentative track restarts from it (unless ``may_restart`` is
        False: an unconfirmed pose); a confirmed one counts the miss, keeps the prediction
        (``predicted``: R̄, t̄, P̄) as this frame's pose, and is dropped after
        ``max_consecutive_rejections`` misses in a row."""
        if self._mode == "acquisition" and may_restart:
            # A tentative track that disagrees with a new pose has no claim to be the right
            # one: restart from the newest.
            if isinstance(measurement, EdgeInformation):
                measurement = Measurement(measurement.R, measurement.t, measurement.covariance)
            self._start(stamp, measurement)
            pose = (self._R, self._t, self._P)
            return self._result(stamp, pose, measured=True, accepted=True, reacquired=True, nis=nis, dt=dt)
        self._misses += 1
        self._hits = 0
        st = self.stats
        st.gated_out += 1
        st.max_gated_mahalanobis = max(st.max_gated_mahalanobis, math.sqrt(nis))
        st.gated_mahalanobis.append(math.sqrt(nis))
        rates = (self._w, self._v)
        if self._misses >= self.config.max_consecutive_rejections:
            st.dropped_rejections += 1
            self._drop()  # the next measurement starts a new track; this frame keeps the prediction
        return self._result(stamp, predicted, measured=True, gated_out=True, nis=nis, dt=dt, rates=rates)

    @staticmethod
    def _fuse_edges(
        measurement: EdgeInformation, P_bar: np.ndarray, y: np.ndarray, share: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """The update in information form (see ``update``'s docstring): (P⁺, δx), no inverse of the
        edges' information needed. The edges' information vector is ``Iₑ(ẑ − x̄) = (Iₑ + P₀⁻¹) y``
        (the refined pose is the MAP of the prediction and the edges, weighed against the prior ``P₀`` the
        refinement used: ``EdgeInformation.prior_covariance``, at least as wide as P̄ₚₚ); ``share`` < 1 fuses that
        fraction of the edges' information matrix and vector (``TrackConfig.edge_correlation_s``)."""
        Ie, Ppp = measurement.information, P_bar[:6, :6]
        b = (Ie + np.linalg.inv(measurement.prior_covariance)) @ y
        if share < 1.0:
            Ie, b = Ie * share, b * share
        P = P_bar - P_bar[:, :6] @ np.linalg.solve(np.eye(6) + Ie @ Ppp, Ie @ P_bar[:6, :])
        dx = P[:, :6] @ b
        return P, dx

    @staticmethod
    def _fuse_pose(
        measurement: Measurement, P_bar: np.ndarray, S_inv: np.ndarray, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The Kalman update with H = [I₆ 0]: K = P̄ Hᵀ S⁻¹; the Joseph form keeps P symmetric
        positive. Returns (P⁺, δx)."""
        K = P_bar[:, :6] @ S_inv
        dx = K @ y
        IKH = np.eye(12)
        IKH[:, :6] -= K
        P = IKH @ P_bar @ IKH.T + K @ measurement.covariance @ K.T
        return P, dx

    def _accept(
        self, stamp: float, R_bar: np.ndarray, t_bar: np.ndarray, P: np.ndarray, dx: np.ndarray, nis, dt
    ) -> TrackResult:
        """Apply the error state ``dx`` to the prediction (R̄, t̄) with the updated covariance ``P``; a
        tentative track is confirmed after ``confirm_updates`` accepted measurements in a row."""
        # The reset of the error state to zero after exp(δθ) R̄ would transport P by
        # (I − ½[δθ]×); δθ is a fraction of the noise, so that term is dropped (standard ESKF).
        self._R = so3_exp(dx[0:3]) @ R_bar
        self._t = t_bar + dx[3:6]
        self._w = self._w + dx[6:9]
        self._v = self._v + dx[9:12]
        self._P = 0.5 * (P + P.T)
        self._stamp = stamp
        self._misses = 0
        self._hits += 1
        self.stats.accepted += 1
        if self._mode == "acquisition" and self._hits >= self.config.confirm_updates:
            self._confirm()
        return self._result(stamp, (self._R, self._t, self._P), measured=True, accepted=True, nis=nis, dt=dt)


def _check_stamp(stamp: float) -> float:
    try:
        s = float(stamp)
    except (TypeError, ValueError):
        raise TrackError("stamp", "a finite number of seconds", stamp) from None
    if not math.isfinite(s):
        raise TrackError("stamp", "a finite number of seconds", stamp)
    return s
