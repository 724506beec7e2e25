"""The simulated headset: camera intrinsics and the novice's capture trajectory (SIMULATION).

Three ways of looking (:attr:`TrajectoryConfig.mode`): ``headset`` — the novice walks a 140°
arc at standing eye height around the side the patient's chest faces; ``one-sided`` — the
same walk confined to a narrower arc (``one_sided_arc_deg``, 100° by default), so the far
side of the body is never seen; ``tripod`` — a depth camera with its RGB camera on a tripod
2–3 m away, every frame from the one pose (a Kinect-like capture).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import PipgError
from pipeline.geometry import look_at, make_transform, normalize


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera: image size in pixels and horizontal field of view."""

    width: int = 640
    height: int = 480
    hfov_deg: float = 65.0

    @property
    def K(self) -> np.ndarray:
        """(3,3) pinhole matrix with square pixels and the principal point at the centre."""
        f = self.width / 2 / math.tan(math.radians(self.hfov_deg) / 2)
        return np.array([[f, 0.0, (self.width - 1) / 2], [0.0, f, (self.height - 1) / 2], [0.0, 0.0, 1.0]])


#: How the capture looks at the patient (see the module docstring).
VIEW_MODES: tuple[str, ...] = ("headset", "one-sided", "tripod")
#: Which side of the patient the cameras stand on: ``front`` — the side of the bed the chest faces
#: (the patient's right when supine or prone, toward the feet from there when semi-recumbent), or
#: in front of a seated or standing patient; ``back`` — the opposite side.
VIEW_SIDES: tuple[str, ...] = ("front", "back")


@dataclass(frozen=True)
class TrajectoryConfig:
    """Where the novice (or the tripod) stands and looks while capturing.

    Attributes:
        n_views: Number of RGB views (headset modes; a tripod has one).
        eye_height: Range of standing eye heights above the floor (m).
        radius: Range of horizontal distances from the torso centre (m).
        arc_deg: Angular span of the arc around the bed (``headset`` mode).
        look_jitter: Standard deviation (m) of the aim point around the torso centre.
        roll_deg: Standard deviation of the head roll.
        interval_s: Time between views.
        mode: One of :data:`VIEW_MODES`.
        side: One of :data:`VIEW_SIDES`.
        one_sided_arc_deg: Angular span of the arc in ``one-sided`` mode.
        tripod_distance: Range of horizontal distances (m) of the tripod from the torso centre.
        tripod_height: Range of the tripod camera's height (m).
        tripod_azimuth_deg: Largest angle of the tripod off the side's direction.
        tripod_frames: Depth frames the tripod records (all from its one pose).
        tripod_calibration: Standard deviations (m, degrees) of the tripod's extrinsic calibration error.
    """

    n_views: int = 8
    eye_height: tuple[float, float] = (1.5, 1.8)
    radius: tuple[float, float] = (0.85, 1.2)
    arc_deg: float = 140.0
    look_jitter: float = 0.05
    roll_deg: float = 3.0
    interval_s: float = 0.8
    mode: str = "headset"
    side: str = "front"
    one_sided_arc_deg: float = 100.0
    tripod_distance: tuple[float, float] = (2.0, 3.0)
    tripod_height: tuple[float, float] = (1.0, 1.6)
    tripod_azimuth_deg: float = 25.0
    tripod_frames: int = 8
    tripod_calibration: tuple[float, float] = (0.003, 0.2)

    def __post_init__(self) -> None:
        if self.mode not in VIEW_MODES:
            raise PipgError(f"unknown view mode {self.mode!r}; choose one of {', '.join(VIEW_MODES)}")
        if self.side not in VIEW_SIDES:
            raise PipgError(f"unknown view side {self.side!r}; choose one of {', '.join(VIEW_SIDES)}")
        if self.n_views < 1 or self.tripod_frames < 1:
            raise PipgError("a capture needs at least one view and one depth frame")

    @property
    def arc(self) -> float:
        """Angular span (degrees) the views are spread over."""
        return self.one_sided_arc_deg if self.mode == "one-sided" else self.arc_deg


def view_direction(R_world_body: np.ndarray, on_bed: bool, side: str = "front") -> np.ndarray:
    """(3,) horizontal direction from the patient toward where the cameras stand (not normalised).

    On the bed, the side of the bed the chest faces — the patient's right when the chest faces
    up or down (supine, prone), the right turned 30° toward the feet when it faces along the bed
    (semi-recumbent); off the bed, the patient's front.
    ``side="back"`` is the opposite direction.
    """
    anterior, right = -R_world_body[:, 1], -R_world_body[:, 0]
    d = np.array([anterior[0], anterior[1], 0.0])
    if np.linalg.norm(d) < 0.5:  # the chest faces up or down (supine, prone)
        d = np.array([right[0], right[1], 0.0])
    elif (
        on_bed and abs(anterior[1]) < 0.5
    ):  # the chest faces along the bed (semi-recumbent): beside it, toward the feet
        r = normalize(np.array([right[0], right[1], 0.0]))
        d = math.cos(math.radians(30.0)) * r + math.sin(math.radians(30.0)) * normalize(d)
    return d if side == "front" else -d


def capture_poses(
    torso_center: np.ndarray,
    anterior: np.ndarray,
    patient_right: np.ndarray,
    config: TrajectoryConfig,
    rng: np.random.Generator,
    direction: np.ndarray | None = None,
) -> list[np.ndarray]:
    """``T_world_camera`` of each view, on an arc at standing eye height, looking at the torso.

    The novice stands on the side the chest faces (the patient's right when supine), or
    around ``direction`` when given; the arc spans :attr:`TrajectoryConfig.arc`.

    Args:
        torso_center: (3,) torso centre in W.
        anterior: (3,) the patient's anterior direction in W.
        patient_right: (3,) the patient's right in W.
        config: Trajectory parameters.
        rng: Random source.
        direction: (3,) horizontal direction from the patient to the arc's middle (see :func:`view_direction`).
    """
    if direction is not None:
        side = np.array([direction[0], direction[1], 0.0])
    else:
        side = np.array([anterior[0], anterior[1], 0.0])
        if np.linalg.norm(side) < 0.5:
            side = np.array([patient_right[0], patient_right[1], 0.0])
    side = normalize(side)
    base = math.atan2(side[1], side[0])
    angles = base + np.radians(np.linspace(-config.arc / 2, config.arc / 2, config.n_views))
    poses = []
    for a in angles + rng.normal(0, math.radians(3), config.n_views):
        r = rng.uniform(*config.radius)
        eye = np.array(
            [torso_center[0] + r * math.cos(a), torso_center[1] + r * math.sin(a), rng.uniform(*config.eye_height)]
        )
        T = look_at(eye, torso_center + rng.normal(0, config.look_jitter, 3))
        roll = Rotation.from_rotvec([0, 0, math.radians(rng.normal(0, config.roll_deg))]).as_matrix()
        poses.append(make_transform(T[:3, :3] @ roll, eye))
    return poses


def tripod_pose(
    torso_center: np.ndarray, direction: np.ndarray, config: TrajectoryConfig, rng: np.random.Generator
) -> np.ndarray:
    """``T_world_camera`` of a camera on a tripod 2–3 m away on the ``direction`` side, aimed at the torso."""
    side = normalize(np.array([direction[0], direction[1], 0.0]))
    a = math.atan2(side[1], side[0]) + math.radians(rng.uniform(-config.tripod_azimuth_deg, config.tripod_azimuth_deg))
    r = rng.uniform(*config.tripod_distance)
    eye = np.array(
        [torso_center[0] + r * math.cos(a), torso_center[1] + r * math.sin(a), rng.uniform(*config.tripod_height)]
    )
    return look_at(eye, torso_center + rng.normal(0, config.look_jitter, 3))


def calibration_error(config: TrajectoryConfig, rng: np.random.Generator) -> np.ndarray:
    """(4,4) a fixed extrinsic calibration error of a tripod camera (what it reports = error @ true)."""
    t_sd, r_sd = config.tripod_calibration
    return make_transform(
        Rotation.from_rotvec(rng.normal(0, math.radians(r_sd), 3)).as_matrix(), rng.normal(0, t_sd, 3)
    )
