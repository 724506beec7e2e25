"""Stage 3, fusion: multi-view fusion of the (depth-corrected) priors' joints.

Each prior is already in W (through its view's ``T_world_camera``). The joint
estimates of the views are fused in capture order by a Kalman filter — the
paper's temporal consistency: the patient lies still, so each joint is a
constant position observed once per view with independent noise. One body
shape shared by all views is enforced later, when a single body model is fitted
to all priors at once (:mod:`pipeline.registration.prior_fit`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.registration.errors import RegistrationError
from pipeline.registration.priors import ViewPrior


@dataclass(frozen=True, eq=False)
class FusedJoints:
    """Kalman-fused joint positions.

    Attributes:
        positions: (J,3) fused positions in W (NaN for joints no view estimated).
        covariance: (J,3,3) posterior covariances (m²).
        innovations: (n_views, J) distance of each view's estimate from the prediction (m).
    """

    positions: np.ndarray
    covariance: np.ndarray
    innovations: np.ndarray


def kalman_fuse(
    observations: np.ndarray, timestamps: np.ndarray, process_sd: float = 0.005, measurement_sd: float = 0.03
) -> FusedJoints:
    """Fuse per-view joint estimates with a constant-position Kalman filter, one per joint.

    Hand-written because it is 3-D and a few lines; no filtering library is a dependency.

    Args:
        observations: (n_views, J, 3) joint estimates in capture order (NaN = not observed).
        timestamps: (n_views,) capture times in seconds (process noise grows with elapsed time).
        process_sd: Patient motion, m per √s.
        measurement_sd: Per-view estimate noise, m (isotropic).
    """
    n, J, _ = observations.shape
    x = np.full((J, 3), np.nan)
    P = np.zeros((J, 3, 3))  # set at each joint's first observation
    R = np.eye(3) * measurement_sd**2
    innovations = np.full((n, J), np.nan)
    t_prev = None
    for k in range(n):
        dt = 0.0 if t_prev is None else max(float(timestamps[k] - t_prev), 0.0)
        t_prev = timestamps[k]
        for j in range(J):
            z = observations[k, j]
            if not np.all(np.isfinite(z)):
                continue
            if not np.all(np.isfinite(x[j])):
                x[j], P[j] = z, R.copy()
                continue
            P_pred = P[j] + np.eye(3) * process_sd**2 * dt
            innovations[k, j] = float(np.linalg.norm(z - x[j]))
            K = P_pred @ np.linalg.inv(P_pred + R)
            x[j] = x[j] + K @ (z - x[j])
            P[j] = (np.eye(3) - K) @ P_pred
    return FusedJoints(positions=x, covariance=P, innovations=innovations)


def fuse_joints(priors: list[ViewPrior], timestamps: dict[str, float]) -> FusedJoints:
    """Kalman-fuse the joints of the priors in capture (timestamp) order."""
    if not priors:
        raise RegistrationError("no priors to fuse")
    order = sorted(range(len(priors)), key=lambda i: timestamps.get(priors[i].view or "", 0.0))
    obs = np.stack([priors[i].joints for i in order])
    ts = np.array([timestamps.get(priors[i].view or "", 0.0) for i in order])
    return kalman_fuse(obs, ts)
