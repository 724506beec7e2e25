"""``pipg bench tracking``: the probe's tracking in first-person frames against the simulator's truth
(SIMULATION).

Frames are drawn by :func:`pipeline.tracking.render_probe` (the rig with perspective, shading, blur and
sensor noise on a textured background) with a headset-like pinhole camera at 640 x 480; the probe stands
0.4-0.8 m from it, its beam pointing away within ``max_tilt_deg`` of the optical axis (a probe on a
patient seen by the person holding it), spun at random about the beam. Scored:

- **per frame**: how often the rig is found, and the error of one frame's pose, at the probe's face
  (its origin: where it touches the skin) and in rotation;
- **tracked**: the filter's pose along a moving probe (sliding 4 cm and turning 15° back and forth at
  30 frames per second, as a novice does), each frame's detection fed to :class:`~pipeline.tracking.PoseFilter`
  with the previous estimate as the prior;
- **time**: the detector's time per 640 x 480 frame on one thread (median; frames per second).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.geometry import make_transform, rotation_angle
from pipeline.tracking import DEFAULT_RIG, MarkerRig, PoseFilter, RigDetector, render_probe

#: The issue's targets at 0.5 m, and the frame rate.
TARGET_POSITION_MM = 3.0
TARGET_ROTATION_DEG = 2.0
TARGET_HZ = 15.0


@dataclass(frozen=True)
class TrackingBenchConfig:
    """What the tracking benchmark draws and scores."""

    distances: tuple[float, ...] = (0.4, 0.5, 0.6, 0.7, 0.8)
    frames_per_distance: int = 40
    track_frames: int = 90
    fps: float = 30.0
    width: int = 640
    height: int = 480
    focal_px: float = 520.0
    max_tilt_deg: float = 60.0
    seed: int = 0


@dataclass(frozen=True)
class DistanceRow:
    distance_m: float
    detected: float
    position_mm: float
    rotation_deg: float
    position_p90_mm: float
    tracked_position_mm: float
    tracked_rotation_deg: float


@dataclass(frozen=True)
class TrackingReport:
    config: TrackingBenchConfig
    rows: tuple[DistanceRow, ...]
    detect_ms: float
    frames: int
    label: str = "SIMULATION"
    targets: dict = field(
        default_factory=lambda: {
            "position_mm_at_0.5m": TARGET_POSITION_MM,
            "rotation_deg_at_0.5m": TARGET_ROTATION_DEG,
            "hz": TARGET_HZ,
        }
    )

    @property
    def hz(self) -> float:
        return 1000.0 / self.detect_ms if self.detect_ms > 0 else float("inf")

    def row(self, distance_m: float) -> DistanceRow:
        return min(self.rows, key=lambda r: abs(r.distance_m - distance_m))


def camera_matrix(config: TrackingBenchConfig) -> np.ndarray:
    return np.array(
        [[config.focal_px, 0, (config.width - 1) / 2], [0, config.focal_px, (config.height - 1) / 2], [0, 0, 1.0]]
    )


def background(config: TrackingBenchConfig, rng: np.random.Generator) -> np.ndarray:
    """A textured, unevenly lit background (a room's clutter, blurred): (H,W,3) uint8."""
    noise = rng.random((config.height // 8, config.width // 8, 3)) * 120 + 60
    img = cv2.resize(noise, (config.width, config.height), interpolation=cv2.INTER_CUBIC)
    ramp = np.linspace(0.7, 1.1, config.width)[None, :, None]
    return np.clip(img * ramp, 0, 255).astype(np.uint8)


def random_pose(distance: float, config: TrackingBenchConfig, rng: np.random.Generator) -> np.ndarray:
    """``T_camera_probe``: the probe's face ``distance`` m away, inside the central part of the view, the
    beam pointing away from the camera within ``max_tilt_deg``, spun at random about the beam."""
    axis = rng.normal(size=3)
    axis[2] = 0.0
    axis /= np.linalg.norm(axis)
    tilt = Rotation.from_rotvec(axis * np.deg2rad(rng.uniform(0.0, config.max_tilt_deg)))
    spin = Rotation.from_rotvec([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    half_w = 0.3 * distance * config.width / config.focal_px
    half_h = 0.3 * distance * config.height / config.focal_px
    p = np.array([rng.uniform(-half_w, half_w), rng.uniform(-half_h, half_h), distance])
    return make_transform((tilt * spin).as_matrix(), p)


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(position error in mm at the probe's face, rotation error in degrees)."""
    angle = np.degrees(rotation_angle(T_est[:3, :3].T @ T_true[:3, :3]))
    return float(1000 * np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])), float(angle)


def run_tracking_bench(
    config: TrackingBenchConfig = TrackingBenchConfig(),
    rig: MarkerRig = DEFAULT_RIG,
    progress: Callable[[str, float], None] | None = None,
) -> TrackingReport:
    """Draw, detect and track; see the module's docstring. One OpenCV thread."""
    cv2.setNumThreads(1)
    rng = np.random.default_rng(config.seed)
    K = camera_matrix(config)
    detector = RigDetector(rig)
    rows, times = [], []
    for k, d in enumerate(config.distances):
        if progress is not None:
            progress(f"{d:.1f} m", k / len(config.distances))
        found, pos, rot = 0, [], []
        for _ in range(config.frames_per_distance):
            T = random_pose(d, config, rng)
            img = render_probe(background(config, rng), K, T, rig, rng=rng)
            t0 = time.perf_counter()
            obs = detector.detect(img, K)
            times.append(time.perf_counter() - t0)
            if obs is not None:
                found += 1
                e_p, e_r = pose_errors(obs.T_camera_probe, T)
                pos.append(e_p)
                rot.append(e_r)
        tracked_pos, tracked_rot = _track(d, config, K, detector, rng)
        rows.append(
            DistanceRow(
                distance_m=d,
                detected=found / config.frames_per_distance,
                position_mm=float(np.median(pos)) if pos else float("nan"),
                rotation_deg=float(np.median(rot)) if rot else float("nan"),
                position_p90_mm=float(np.percentile(pos, 90)) if pos else float("nan"),
                tracked_position_mm=tracked_pos,
                tracked_rotation_deg=tracked_rot,
            )
        )
    if progress is not None:
        progress("done", 1.0)
    return TrackingReport(config, tuple(rows), float(1000 * np.median(times)), len(times))


def _track(
    d: float, config: TrackingBenchConfig, K: np.ndarray, detector: RigDetector, rng: np.random.Generator
) -> tuple[float, float]:
    """Median error of the filtered pose along a probe sliding and turning back and forth at ``d`` m."""
    start = random_pose(d, config, rng)
    filt = PoseFilter()
    pos, rot = [], []
    bg = background(config, rng)
    for i in range(config.track_frames):
        t = i / config.fps
        phase = np.sin(2 * np.pi * t / 2.0)  # a 2 s period
        slide = make_transform(np.eye(3), np.array([0.04 * phase, 0.0, 0.0]))
        turn = make_transform(Rotation.from_rotvec([0.0, 0.0, np.deg2rad(15) * phase]).as_matrix(), np.zeros(3))
        T = slide @ start @ turn
        img = render_probe(bg, K, T, detector.rig, rng=rng)
        obs = detector.detect(img, K, prior=filt.predict(t))
        est = filt.update(t, None if obs is None else obs.T_camera_probe, 0.0 if obs is None else obs.confidence)
        if est.T_world_probe is not None and i >= 5:  # after the filter has settled on the track
            e_p, e_r = pose_errors(est.T_world_probe, T)
            pos.append(e_p)
            rot.append(e_r)
    return (float(np.median(pos)), float(np.median(rot))) if pos else (float("nan"), float("nan"))


def write_tracking_report(report: TrackingReport, out: Path) -> Path:
    """report.md and report.json in ``out``; returns the Markdown file."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(
        json.dumps({**asdict(report), "hz": report.hz}, indent=1, default=float), encoding="utf-8"
    )
    at = report.row(0.5)
    ok = at.position_mm <= TARGET_POSITION_MM and at.rotation_deg <= TARGET_ROTATION_DEG
    lines = [
        "# Probe tracking — SIMULATION",
        "",
        f"The rig drawn into {report.config.width}×{report.config.height} frames (focal length "
        f"{report.config.focal_px:g} px), beam within {report.config.max_tilt_deg:g}° of the optical axis; "
        f"{report.config.frames_per_distance} frames per distance, seed {report.config.seed}.",
        "",
        "| distance m | found | position mm (median) | p90 mm | rotation ° | tracked position mm "
        "| tracked rotation ° |",
        "|---|---|---|---|---|---|---|",
        *(
            f"| {r.distance_m:.1f} | {100 * r.detected:.0f} % | {r.position_mm:.2f} | {r.position_p90_mm:.2f} | "
            f"{r.rotation_deg:.2f} | {r.tracked_position_mm:.2f} | {r.tracked_rotation_deg:.2f} |"
            for r in report.rows
        ),
        "",
        f"Detection: {report.detect_ms:.1f} ms per frame (median of {report.frames}, one thread): "
        f"{report.hz:.0f} Hz (target ≥ {TARGET_HZ:g}).",
        f"At 0.5 m: {at.position_mm:.2f} mm, {at.rotation_deg:.2f}° per frame (targets ≤ {TARGET_POSITION_MM:g} mm, "
        f"≤ {TARGET_ROTATION_DEG:g}°): {'met' if ok else 'NOT met'}.",
        "",
    ]
    md = out / "report.md"
    md.write_text("\n".join(lines), encoding="utf-8")
    return md
