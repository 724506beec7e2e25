"""Smoothing the probe's pose over time: a constant-velocity alpha-beta filter on SE(3).

Per frame the detector gives a noisy ``T_world_probe`` (or nothing: the rig turned away, a hand over
it). The filter predicts the pose from its velocity, corrects it by a fraction ``alpha`` of the
measurement's residual (the rotation's as a rotation vector in W, the position's in metres) and the
velocity by ``beta / dt`` of it: the steady-state Kalman filter of a constant-velocity model, with two
numbers to tune instead of covariances. A measurement far from the prediction (beyond ``gate_m`` or
``gate_deg``) is set aside once, as a detector's glitch; three in a row mean the probe did move, and
the filter starts again from the measurement. Without measurements the pose coasts on its velocity
and reads ``coasting``, then ``lost`` after ``lost_after_s``.

Hand-written: SciPy has rotations (used here) but no filter on SE(3), and filterpy's Kalman filters
are vector-valued (an orientation is not a vector).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.geometry import make_transform
from pipeline.tracking.rig import TrackingError

TrackState = Literal["tracking", "coasting", "lost"]


@dataclass(frozen=True)
class TrackedPose:
    """The filter's estimate at one time.

    Attributes:
        t: Time (s) of the estimate.
        T_world_probe: (4,4) P to W; None before the first measurement.
        linear_velocity: (3,) m/s in W.
        angular_velocity: (3,) rad/s in W (a rotation vector per second).
        confidence: In [0, 1]: the last measurement's, decaying while coasting, 0 when lost.
        state: ``tracking`` (measured this frame), ``coasting`` (predicted), ``lost``.
    """

    t: float
    T_world_probe: np.ndarray | None
    linear_velocity: np.ndarray
    angular_velocity: np.ndarray
    confidence: float
    state: TrackState


class PoseFilter:
    """A constant-velocity alpha-beta filter of the probe's pose.

    Args:
        alpha: Share of a measurement's residual taken into the pose, in (0, 1].
        beta: Share taken into the velocity (per frame interval), in [0, alpha).
        lost_after_s: Seconds without a measurement after which the probe is lost.
        gate_m, gate_deg: A measurement further than this from the prediction is a glitch (set aside
            once; a third in a row restarts the filter on it).
    """

    def __init__(
        self,
        alpha: float = 0.8,
        beta: float = 0.3,
        lost_after_s: float = 0.5,
        gate_m: float = 0.05,
        gate_deg: float = 30.0,
    ):
        if not (0 < alpha <= 1 and 0 <= beta < alpha):
            raise TrackingError(f"need 0 < alpha <= 1 and 0 <= beta < alpha, got alpha {alpha}, beta {beta}")
        if lost_after_s <= 0:
            raise TrackingError("lost_after_s must be positive")
        self.alpha, self.beta, self.lost_after_s = alpha, beta, lost_after_s
        self.gate_m, self.gate_rad = gate_m, np.deg2rad(gate_deg)
        self.reset()

    def reset(self) -> None:
        """Forget the track (the next measurement starts a new one)."""
        self._R: Rotation | None = None
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._w = np.zeros(3)
        self._t: float | None = None
        self._t_measured: float | None = None
        self._confidence = 0.0
        self._rejected = 0

    def predict(self, t: float) -> np.ndarray | None:
        """(4,4) the pose the track predicts at time ``t`` (None without a track)."""
        if self._R is None or self._t is None:
            return None
        dt = t - self._t
        R = Rotation.from_rotvec(self._w * dt) * self._R
        return make_transform(R.as_matrix(), self._p + self._v * dt)

    def update(self, t: float, T_world_probe: np.ndarray | None = None, confidence: float = 1.0) -> TrackedPose:
        """Advance to time ``t`` with this frame's measurement (None: nothing seen).

        Raises:
            TrackingError: time went backwards.
        """
        if self._t is not None and t < self._t:
            raise TrackingError(f"time went backwards: {t} after {self._t}")
        if T_world_probe is not None:
            self._measure(t, np.asarray(T_world_probe, float), float(np.clip(confidence, 0.0, 1.0)))
        elif self._R is not None and self._t is not None:
            dt = t - self._t
            self._R = Rotation.from_rotvec(self._w * dt) * self._R
            self._p = self._p + self._v * dt
            self._t = t
        return self.estimate(t)

    def _measure(self, t: float, T: np.ndarray, confidence: float) -> None:
        R_m = Rotation.from_matrix(T[:3, :3])
        p_m = T[:3, 3]
        lost = self._t_measured is None or t - self._t_measured > self.lost_after_s
        if self._R is None or self._t is None or lost:
            self._start(t, R_m, p_m, confidence)
            return
        dt = max(t - self._t, 1e-6)
        R_p = Rotation.from_rotvec(self._w * dt) * self._R
        p_p = self._p + self._v * dt
        r_rot = (R_m * R_p.inv()).as_rotvec()
        r_pos = p_m - p_p
        if np.linalg.norm(r_pos) > self.gate_m or np.linalg.norm(r_rot) > self.gate_rad:
            self._rejected += 1
            if self._rejected >= 3:  # not a glitch: the probe is somewhere else now
                self._start(t, R_m, p_m, confidence)
            else:
                self._R, self._p, self._t = R_p, p_p, t
            return
        self._rejected = 0
        self._R = Rotation.from_rotvec(self.alpha * r_rot) * R_p
        self._p = p_p + self.alpha * r_pos
        self._w = self._w + (self.beta / dt) * r_rot
        self._v = self._v + (self.beta / dt) * r_pos
        self._t = self._t_measured = t
        self._confidence = confidence

    def _start(self, t: float, R: Rotation, p: np.ndarray, confidence: float) -> None:
        self._R, self._p = R, p.copy()
        self._v, self._w = np.zeros(3), np.zeros(3)
        self._t = self._t_measured = t
        self._confidence = confidence
        self._rejected = 0

    def estimate(self, t: float) -> TrackedPose:
        """The track at time ``t`` (its last update's state, without advancing it)."""
        if self._R is None or self._t_measured is None:
            return TrackedPose(t, None, np.zeros(3), np.zeros(3), 0.0, "lost")
        since = t - self._t_measured
        if since > self.lost_after_s:
            state: TrackState = "lost"
            confidence = 0.0
        elif since > 1e-9:
            state = "coasting"
            confidence = self._confidence * (1.0 - since / self.lost_after_s)
        else:
            state = "tracking"
            confidence = self._confidence
        T = self.predict(t)
        return TrackedPose(t, T, self._v.copy(), self._w.copy(), float(confidence), state)
