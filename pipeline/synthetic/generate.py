"""Synthesise a complete headset capture of a synthetic patient, with ground truth (SIMULATION).

``synthesize`` draws a subject, poses them on their support (the bed, a chair
or the floor), furnishes the room, flies the headset along its arc (or sets up a
tripod), renders the RGB views, simulates and fuses the depth frames, and
simulates the per-view mesh-recovery priors. ``write_case`` stores the capture
in the standard format with the ground truth under ``gt/`` — which the
registration never reads. docs/simulator.md describes the options.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from pipeline.anatomy import ThoracicSkeleton, fit_thoracic_skeleton
from pipeline.body import JOINT_NAMES
from pipeline.capture import CameraView, Capture, PointCloud, PriorMesh, save_capture
from pipeline.errors import PipgError
from pipeline.guidance import ProbeTarget, place_probes, targets_to_json
from pipeline.postures import SUPPORTS, support_frame
from pipeline.progress import ProgressCallback, StagedProgress
from pipeline.synthetic.depth_sensor import (
    DepthSensorConfig,
    accumulate,
    depth_camera_pose,
    drift_walk,
    simulate_frame,
    tripod_sensor,
)
from pipeline.synthetic.headset import (
    Intrinsics,
    TrajectoryConfig,
    calibration_error,
    capture_poses,
    tripod_pose,
    view_direction,
)
from pipeline.synthetic.hmr import HMRConfig, simulate_priors
from pipeline.synthetic.postures import posture_params
from pipeline.synthetic.render import burn_label, render_rgb
from pipeline.synthetic.scene import OBJECT_NAMES, BedConfig, Scene, SceneConfig, build_scene
from pipeline.synthetic.subjects import Subject, sample_subject, synthetic_body

SIMULATION_NOTICE = "SIMULATION: synthetic patient and simulated headset capture (pipg synth)"


@dataclass(frozen=True)
class SynthConfig:
    """Everything that defines a synthetic capture; the same config gives the same capture."""

    posture: str = "supine"
    seed: int = 0
    rgb: Intrinsics = Intrinsics()
    trajectory: TrajectoryConfig = TrajectoryConfig()
    depth: DepthSensorConfig = DepthSensorConfig()
    hmr: HMRConfig = HMRConfig()
    bed: BedConfig = BedConfig()
    with_priors: bool = True
    posture_hint: bool = True
    scene: SceneConfig = SceneConfig()

    def to_json(self) -> dict:
        return asdict(self)

    @property
    def depth_sensor(self) -> DepthSensorConfig:
        """The depth sensor actually simulated (a tripod's differs from the headset's)."""
        return tripod_sensor(self.depth) if self.trajectory.mode == "tripod" else self.depth

    def scene_summary(self) -> dict:
        """The scene options in a few words (capture metadata, ``gt/subject.json``)."""
        return {
            "views": self.trajectory.mode,
            "view_side": self.trajectory.side,
            "clutter": list(self.scene.clutter),
            "bed": self.scene.bed or SUPPORTS[self.posture] == "bed",
        }


#: Named configurations: "default" (paper-like) and "small" (fast, for tests and quick looks).
PRESETS: dict[str, SynthConfig] = {
    "default": SynthConfig(),
    "small": SynthConfig(
        rgb=Intrinsics(320, 240, 65.0),
        depth=DepthSensorConfig(intrinsics=Intrinsics(192, 160, 75.0), voxel=0.008, max_points=40_000),
    ),
}


def preset(name: str, **overrides: object) -> SynthConfig:
    """A preset with some fields replaced (e.g. ``posture``, ``seed``)."""
    if name not in PRESETS:
        raise PipgError(f"unknown simulator preset {name!r}; choose one of {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)  # type: ignore[arg-type]


@dataclass(frozen=True, eq=False)
class SyntheticCase:
    """A synthetic capture with everything needed to score a registration of it.

    Attributes:
        capture: The capture, as a headset would send it.
        config: The configuration it was made with.
        subject: The patient.
        scene: The room, with the ground-truth body.
        true_poses: True ``T_world_camera`` of each view (the capture holds the drifted ones).
        point_labels: (N,) ground-truth body part of each capture point (-1 off the body).
        depth_bias: (n_views,) the priors' simulated depth biases (m).
        sensor_origins: (S,3) each depth frame's reported origin in W (the capture's, when its format has the field).
        sensor_index: (N,) the depth frame each capture point is attributed to (the first to see its voxel).
        true_sensor_origins: (S,3) each depth frame's true origin in W.
        point_objects: (N,) index into :data:`~pipeline.synthetic.scene.OBJECT_NAMES` of what each
            point lies on (-1: a flying pixel between surfaces).
    """

    capture: Capture
    config: SynthConfig
    subject: Subject
    scene: Scene
    true_poses: tuple[np.ndarray, ...]
    point_labels: np.ndarray
    depth_bias: np.ndarray
    sensor_origins: np.ndarray | None = None
    sensor_index: np.ndarray | None = None
    true_sensor_origins: np.ndarray | None = None
    point_objects: np.ndarray | None = None

    def ground_truth_guidance(self, preset: str = "all") -> tuple[ThoracicSkeleton, tuple[ProbeTarget, ...]]:
        """Skeleton and probe targets of the ground-truth body, by the same rules the registration uses."""
        skeleton = fit_thoracic_skeleton(self.scene.body)
        return skeleton, place_probes(self.scene.body, skeleton, self.config.posture, preset=preset)

    def ground_truth_files(self) -> dict[str, bytes]:
        """The ``gt/`` files: subject and parameters, body mesh and labels, point labels, landmarks, targets."""
        body = self.scene.body
        subject = {
            "notice": SIMULATION_NOTICE,
            "subject": self.subject.to_json(),
            "posture": self.config.posture,
            "support": self.scene.support,
            "scene": {
                **self.config.scene_summary(),
                "items": list(self.scene.items),
                "boxes": [b.to_json() for b in self.scene.boxes],
                "up": self.scene.up.tolist(),
            },
            "true_sensor_origins": [] if self.true_sensor_origins is None else self.true_sensor_origins.tolist(),
            "body_model": "anny (with the simulator's local changes)",
            "body_params": self.scene.body_params.to_json(),
            "true_T_world_camera": [T.tolist() for T in self.true_poses],
            "prior_depth_bias_m": self.depth_bias.tolist(),
            "config": self.config.to_json(),
        }
        ply = io.BytesIO()
        body.trimesh().export(ply, file_type="ply")
        # PLY headers allow comment lines after the format line; trimesh offers no hook for one.
        magic, fmt, rest = ply.getvalue().split(b"\n", 2)
        mesh_ply = b"\n".join([magic, fmt, f"comment {SIMULATION_NOTICE}".encode(), rest])
        arrays = io.BytesIO()
        objects: dict[str, np.ndarray] = (
            {}
            if self.point_objects is None
            else {"point_objects": self.point_objects.astype(np.int16), "object_names": np.array(OBJECT_NAMES)}
        )
        np.savez_compressed(
            arrays,
            vertices=body.vertices.astype(np.float32),
            faces=body.faces.astype(np.int32),
            part_labels=body.part_labels,
            joints=body.joints.astype(np.float32),
            joint_names=np.array(JOINT_NAMES),
            point_labels=self.point_labels,
            # numpy's stub: mypy assumes an unpacked dict may fill `allow_pickle: bool` (numpy >= 2.1) as well.
            **objects,  # type: ignore[arg-type]
        )
        skeleton, targets = self.ground_truth_guidance()
        return {
            "gt/landmarks.json": json.dumps(skeleton.to_json()).encode(),
            "gt/targets.json": json.dumps(targets_to_json(targets), indent=1).encode(),
            "gt/subject.json": json.dumps(subject, indent=1).encode(),
            "gt/mesh.ply": mesh_ply,
            "gt/body.npz": arrays.getvalue(),
        }


def simulate_patient(config: SynthConfig, rng: np.random.Generator) -> tuple[Subject, Scene]:
    """The patient of ``config`` on their support, in the furnished room: the first draws of
    :func:`synthesize` from ``rng``.

    Cheap next to the rendering and the depth frames, for work that needs only the true body.
    """
    subject = sample_subject(int(rng.integers(2**31)))
    body = synthetic_body()
    params = body.default_params()
    params.shape, params.local_shape = subject.shape_tensor(body), subject.local_tensor(body)
    support = SUPPORTS[config.posture]
    angle = float(rng.uniform(*config.scene.trunk_elevation_deg)) if config.posture == "semi_recumbent" else None
    # On the bed S is W (bed along +x); off it the patient faces away from the bed's −y side.
    R_ws = None if support == "bed" else support_frame(np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    params = posture_params(body, params, config.posture, rng, R_world_support=R_ws, trunk_elevation_deg=angle)
    R = params.R_world_body()[0].double().numpy()
    toward = view_direction(R, support == "bed", config.trajectory.side)
    scene = build_scene(
        body,
        params,
        subject,
        config.bed,
        posture=config.posture,
        scene=config.scene,
        trunk_elevation_deg=angle,
        toward_camera=toward,
        rng=rng,
    )
    return subject, scene


def synthesize(config: SynthConfig = SynthConfig(), progress: ProgressCallback | None = None) -> SyntheticCase:
    """Simulate one capture (deterministic given ``config``)."""
    steps = StagedProgress(progress, {"scene": 2, "rgb": 4, "depth": 3, "priors": 1})
    rng = np.random.default_rng(config.seed)
    steps("scene")
    subject, scene = simulate_patient(config, rng)
    R = scene.body_params.R_world_body()[0].double().numpy()
    tr, sensor = config.trajectory, config.depth_sensor
    direction = view_direction(R, SUPPORTS[config.posture] == "bed", tr.side)
    if tr.mode == "tripod":
        # One fixed pose: one RGB view, every depth frame from it, a constant calibration error.
        T = tripod_pose(scene.torso_center, direction, tr, rng)
        calib = calibration_error(tr, rng)
        poses, reported = [T], [calib @ T]
        depth_poses = [(depth_camera_pose(T, sensor), depth_camera_pose(calib @ T, sensor))] * tr.tripod_frames
    else:
        poses = capture_poses(scene.torso_center, -R[:, 1], -R[:, 0], tr, rng, direction=direction)
        drift = drift_walk(len(poses), sensor, rng)
        reported = [d @ T for d, T in zip(drift, poses)]
        depth_poses = [(depth_camera_pose(T, sensor), depth_camera_pose(Tr, sensor)) for T, Tr in zip(poses, reported)]

    n = len(poses)
    views = []
    for i, T in enumerate(poses):
        steps("rgb", i / n)
        image = burn_label(render_rgb(scene, config.rgb.K, T, config.rgb.width, config.rgb.height))
        views.append(CameraView(f"{i:03d}", image, config.rgb.K, reported[i], timestamp=i * tr.interval_s))

    face_colors = (scene.albedo() * 255).astype(np.uint8)
    frames = []
    for i, (T, Tr) in enumerate(depth_poses):
        steps("depth", i / len(depth_poses))
        frames.append(simulate_frame(scene, T, Tr, face_colors, sensor, rng))
    cloud = accumulate(frames, sensor, rng)

    steps("priors")
    priors: tuple[PriorMesh, ...] = ()
    bias = np.zeros(0)
    if config.with_priors:
        sim = simulate_priors(scene.body_params, [v.id for v in views], poses, config.hmr, rng)
        priors, bias = sim.priors, sim.depth_bias
    capture = Capture(
        views=tuple(views),
        pointcloud=_pointcloud(cloud.points, cloud.colors, cloud.sensor_origins, cloud.sensor_index),
        priors=priors,
        posture_hint=config.posture if config.posture_hint else None,
        metadata={
            "simulation": {
                "notice": SIMULATION_NOTICE,
                "seed": config.seed,
                "posture": config.posture,
                "support": scene.support["type"],
                "scene": config.scene_summary(),
            }
        },
    )
    steps.done()
    assert scene.face_object is not None  # build_scene labels every face
    return SyntheticCase(
        capture=capture,
        config=config,
        subject=subject,
        scene=scene,
        true_poses=tuple(poses),
        point_labels=cloud.labels,
        depth_bias=bias,
        sensor_origins=cloud.sensor_origins,
        sensor_index=cloud.sensor_index,
        true_sensor_origins=np.array([T[:3, 3] for T, _ in depth_poses]),
        point_objects=np.where(cloud.faces >= 0, scene.face_object[np.maximum(cloud.faces, 0)], -1),
    )


def _pointcloud(points: np.ndarray, colors: np.ndarray, origins: np.ndarray, index: np.ndarray) -> PointCloud:
    """The capture's point cloud, with the sensor origins where the capture format has them."""
    names = {f.name for f in fields(PointCloud)}
    if {"sensor_origins", "sensor_index"} <= names:
        return PointCloud(
            points, colors=colors, sensor_origins=origins.astype(np.float32), sensor_index=index.astype(np.int32)
        )
    return PointCloud(points, colors=colors)


def write_case(case: SyntheticCase, path: str | os.PathLike[str], overwrite: bool = False) -> Path:
    """Store the capture (directory or .zip) with its ground truth under ``gt/``."""
    return save_capture(case.capture, path, extras=case.ground_truth_files(), overwrite=overwrite)
