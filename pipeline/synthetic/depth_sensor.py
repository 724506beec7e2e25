"""A time-of-flight depth camera model and the headset's point-cloud accumulation (SIMULATION).

Each depth frame is ray cast from the depth camera's true pose, corrupted the
way such sensors are — noise growing with range, dropout at grazing incidence
and at silhouette edges, flying (mixed) pixels across depth edges, a limited
range — then back-projected into W through the pose the headset *reports*,
which drifts slowly from frame to frame. The frames are fused on a voxel grid.

Each frame remembers where it was taken from (its origin: the depth camera's centre as the
headset reports it, the pose its points were back-projected through), and every fused point
the frame of the *first* point that fell into its voxel (frames in capture order, so the
earliest frame that saw that voxel): the capture's ``sensor_origins`` and ``sensor_index``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.geometry import make_transform
from pipeline.synthetic.headset import Intrinsics
from pipeline.synthetic.render import cast
from pipeline.synthetic.scene import Scene


@dataclass(frozen=True)
class DepthSensorConfig:
    """Depth camera and accumulation parameters (defaults: a headset ToF camera)."""

    intrinsics: Intrinsics = Intrinsics(320, 288, 75.0)
    min_range: float = 0.25
    max_range: float = 2.5
    noise_base: float = 0.001  # σ(z) = noise_base + noise_quadratic · z²  (metres)
    noise_quadratic: float = 0.0025
    grazing_start_deg: float = 65.0  # dropout probability rises from 0 here ...
    grazing_end_deg: float = 85.0  # ... to 1 here
    edge_jump: float = 0.04  # a depth step larger than this marks a silhouette edge
    edge_dropout: float = 0.5
    flying_pixels: float = 0.3  # fraction of the remaining edge pixels that mix both depths
    drift_translation: float = 0.0015  # random-walk step per frame (m)
    drift_rotation_deg: float = 0.08  # random-walk step per frame
    rgb_to_depth: tuple[float, float, float] = (0.025, 0.0, 0.0)  # depth camera offset in the RGB frame
    voxel: float = 0.006  # fusion voxel size
    max_points: int = 150_000


def tripod_sensor(config: DepthSensorConfig) -> DepthSensorConfig:
    """The sensor on a tripod 2–3 m away (a Kinect-like camera): the same image size, a longer
    range, less range noise than a headset's short-throw ToF, and no tracking drift."""
    return replace(
        config,
        min_range=0.5,
        max_range=max(config.max_range, 4.5),
        noise_base=0.0015,
        noise_quadratic=0.0012,
        drift_translation=0.0,
        drift_rotation_deg=0.0,
    )


@dataclass(frozen=True, eq=False)
class DepthFrame:
    """One depth frame's points in W (through the reported pose) and their ground truth.

    Attributes:
        points: (N,3) float32 points in W.
        labels: (N,) int16 true body part (-1 off the patient's body, and for flying pixels).
        colors: (N,3) uint8 colour of the surface hit.
        origin: (3,) the depth camera's centre in W as reported (the pose the points went through).
        faces: (N,) scene face each point's pixel ray hit (-1 for a flying pixel).
        flying: (N,) whether the point is a mixed (flying) pixel between two surfaces.
    """

    points: np.ndarray
    labels: np.ndarray
    colors: np.ndarray
    origin: np.ndarray | None = None
    faces: np.ndarray | None = None
    flying: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class FusedCloud:
    """The frames fused on the voxel grid.

    Attributes:
        points: (N,3) float32 voxel means in W.
        labels: (N,) int16 true body part of each voxel's first point (-1 off the body).
        colors: (N,3) uint8 colour of each voxel's first point.
        sensor_origins: (S,3) each frame's origin (reported depth-camera centre in W).
        sensor_index: (N,) the frame of each voxel's first point, into ``sensor_origins``.
        faces: (N,) scene face of each voxel's first point (-1: a flying pixel).
    """

    points: np.ndarray
    labels: np.ndarray
    colors: np.ndarray
    sensor_origins: np.ndarray
    sensor_index: np.ndarray
    faces: np.ndarray


def drift_walk(n: int, config: DepthSensorConfig, rng: np.random.Generator) -> list[np.ndarray]:
    """(4,4) pose errors of ``n`` consecutive frames: a random walk starting at identity."""
    out, T = [], np.eye(4)
    for _ in range(n):
        out.append(T.copy())
        step = make_transform(
            Rotation.from_rotvec(rng.normal(0, math.radians(config.drift_rotation_deg), 3)).as_matrix(),
            rng.normal(0, config.drift_translation, 3),
        )
        T = step @ T
    return out


def depth_camera_pose(T_world_rgb: np.ndarray, config: DepthSensorConfig) -> np.ndarray:
    return T_world_rgb @ make_transform(np.eye(3), np.asarray(config.rgb_to_depth))


def simulate_frame(
    scene: Scene,
    T_world_depth: np.ndarray,
    T_world_depth_reported: np.ndarray,
    colors: np.ndarray,
    config: DepthSensorConfig,
    rng: np.random.Generator,
) -> DepthFrame:
    """One noisy depth frame, back-projected through the reported pose.

    Args:
        scene: The room.
        T_world_depth: True depth-camera pose.
        T_world_depth_reported: The pose the headset's tracking reports (with drift).
        colors: (F,3) uint8 colour per scene face, given to the points.
        config: Sensor model.
        rng: Random source.
    """
    cam = config.intrinsics
    hits = cast(scene, cam.K, T_world_depth, cam.width, cam.height)
    z = hits.depth.copy()
    ok = hits.hit & (z > config.min_range) & (z < config.max_range)

    # Grazing incidence.
    cos_inc = np.clip(-np.einsum("hwk,hwk->hw", hits.normal, hits.directions), 0.0, 1.0)
    inc = np.degrees(np.arccos(cos_inc))
    p_drop = np.clip((inc - config.grazing_start_deg) / (config.grazing_end_deg - config.grazing_start_deg), 0.0, 1.0)
    ok &= rng.random(z.shape) >= p_drop

    # Silhouette edges: the largest depth step to a 4-neighbour.
    zf = np.where(hits.hit, z, config.max_range * 2)
    pad = np.pad(zf, 1, mode="edge")
    neigh = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
    step = neigh - zf[None]
    far = np.take_along_axis(neigh, np.abs(step).argmax(0)[None], 0)[0]
    edge = ok & (np.abs(step).max(0) > config.edge_jump)
    ok &= ~(edge & (rng.random(z.shape) < config.edge_dropout))
    flying = ok & edge & (rng.random(z.shape) < config.flying_pixels)
    mix = rng.uniform(0.2, 0.8, z.shape)
    z = np.where(flying, (1 - mix) * z + mix * np.minimum(far, config.max_range), z)

    z = np.where(ok, z, 0.0)
    z = z + rng.normal(size=z.shape) * (config.noise_base + config.noise_quadratic * z**2)
    ok &= (z > config.min_range) & (z < config.max_range)

    # Back-project along each pixel's ray (depth is along the optical axis).
    d_cam = hits.directions @ T_world_depth[:3, :3]  # W -> camera frame
    p_cam = d_cam[ok] / d_cam[ok][:, 2:3] * z[ok][:, None]
    points = p_cam @ T_world_depth_reported[:3, :3].T + T_world_depth_reported[:3, 3]
    labels = np.where(flying[ok], -1, scene.face_part[np.maximum(hits.face[ok], 0)])
    return DepthFrame(
        points=points.astype(np.float32),
        labels=labels.astype(np.int16),
        colors=colors[hits.face[ok]],
        origin=T_world_depth_reported[:3, 3].copy(),
        faces=np.where(flying[ok], -1, hits.face[ok]),
        flying=flying[ok].copy(),
    )


def accumulate(frames: list[DepthFrame], config: DepthSensorConfig, rng: np.random.Generator) -> FusedCloud:
    """Fuse frames on a voxel grid (mean position per voxel), then cap the count at ``max_points``.

    Labels, colours, faces and the sensor index come from each voxel's first point, i.e. from
    the earliest frame that saw the voxel.
    """
    pts = np.concatenate([f.points for f in frames]).astype(np.float64)
    labels = np.concatenate([f.labels for f in frames])
    colors = np.concatenate([f.colors for f in frames])
    frame_of = np.concatenate([np.full(len(f.points), i, np.int32) for i, f in enumerate(frames)])
    faces = np.concatenate([f.faces if f.faces is not None else np.full(len(f.points), -1) for f in frames])
    origins = np.array([f.origin if f.origin is not None else np.full(3, np.nan) for f in frames], np.float64)
    keys = np.floor(pts / config.voxel).astype(np.int64)
    _, first, inverse, counts = np.unique(keys, axis=0, return_index=True, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    fused = np.zeros((len(first), 3))
    np.add.at(fused, inverse, pts)
    fused /= counts[:, None]
    keep = np.arange(len(first))
    if len(keep) > config.max_points:
        keep = np.sort(rng.choice(len(keep), config.max_points, replace=False))
    return FusedCloud(
        points=fused[keep].astype(np.float32),
        labels=labels[first][keep],
        colors=colors[first][keep],
        sensor_origins=origins,
        sensor_index=frame_of[first][keep],
        faces=faces[first][keep],
    )
