"""Synthetic RGB-D recordings for the importer tests, ray-cast analytically with numpy.

The scene is a closed room (floor z=0, ceiling z=2.5, walls at x, y = ±2) with a
sphere standing in for the patient; a camera circles the sphere looking at it. Every
surface is known exactly, so a fused cloud can be checked against the truth, and
every pose and intrinsic is known, so the importer's bookkeeping can be too.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.geometry import look_at

SPHERE_CENTRE = np.array([0.0, 0.0, 0.8])
SPHERE_RADIUS = 0.3
ROOM_HALF = 2.0
CEILING = 2.5
SPHERE_RGB = (200, 40, 40)
_PLANE_RGB = {"floor": (40, 200, 40), "ceiling": (220, 220, 220), "wall": (40, 40, 200)}


@dataclass
class Recording:
    """What a synthetic sequence holds: the truth the importer should recover."""

    K: np.ndarray
    width: int
    height: int
    poses: list[np.ndarray]  # T_world_camera per frame
    depths: list[np.ndarray]  # (H,W) float64 metres (z in the camera frame)
    colors: list[np.ndarray]  # (H,W,3) uint8 RGB


def ring_poses(n: int, radius: float = 1.2, height: float = 1.5) -> list[np.ndarray]:
    """Cameras evenly spaced on a circle around the sphere, looking at its centre."""
    angles = 2 * np.pi * np.arange(n) / n
    return [look_at(np.array([radius * np.cos(a), radius * np.sin(a), height]), SPHERE_CENTRE) for a in angles]


def render(T_world_camera: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Depth (z in C, metres) and RGB colour of the scene seen from one camera."""
    v, u = np.mgrid[0:height, 0:width]
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=-1)
    rays_c = rays_c.reshape(-1, 3)
    d = rays_c @ T_world_camera[:3, :3].T  # ray parameter t along d is the camera-frame depth
    c = T_world_camera[:3, 3]
    best = np.full(len(d), np.inf)
    rgb = np.zeros((len(d), 3), np.uint8)
    # The sphere: |c + t d - s|^2 = r^2, nearest positive root.
    oc = c - SPHERE_CENTRE
    a, b, cc = np.sum(d * d, 1), 2 * d @ oc, oc @ oc - SPHERE_RADIUS**2
    disc = b * b - 4 * a * cc
    t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    t = np.where(t > 0, t, np.inf)
    hit = t < best
    best[hit], rgb[hit] = t[hit], SPHERE_RGB
    for axis, level, name in (
        (2, 0.0, "floor"),
        (2, CEILING, "ceiling"),
        (0, ROOM_HALF, "wall"),
        (0, -ROOM_HALF, "wall"),
        (1, ROOM_HALF, "wall"),
        (1, -ROOM_HALF, "wall"),
    ):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (level - c[axis]) / d[:, axis]
        t = np.where(t > 0, t, np.inf)
        hit = t < best
        best[hit], rgb[hit] = t[hit], _PLANE_RGB[name]
    return best.reshape(height, width), rgb.reshape(height, width, 3)


def record(n_frames: int = 12, width: int = 64, height: int = 48, f: float = 50.0) -> Recording:
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    poses = ring_poses(n_frames)
    depths, colors = zip(*(render(T, K, width, height) for T in poses))
    return Recording(K, width, height, poses, list(depths), list(colors))


def surface_distance(points: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest true surface of the scene."""
    p = np.asarray(points, np.float64)
    planes = [np.abs(p[:, 2]), np.abs(p[:, 2] - CEILING)] + [np.abs(np.abs(p[:, k]) - ROOM_HALF) for k in (0, 1)]
    sphere = np.abs(np.linalg.norm(p - SPHERE_CENTRE, axis=1) - SPHERE_RADIUS)
    return np.min(np.stack(planes + [sphere]), axis=0)


def _png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image)
    assert ok
    path.write_bytes(data.tobytes())


def write_plain(rec: Recording, root: Path, *, depth_scale: float | None = None) -> Path:
    """The plain layout: color/, depth/ (uint16), intrinsics.json, poses.txt."""
    scale = 1000.0 if depth_scale is None else depth_scale
    for i, (depth, color) in enumerate(zip(rec.depths, rec.colors)):
        _png(root / "color" / f"{i:06d}.png", color)
        _png(root / "depth" / f"{i:06d}.png", np.round(depth * scale).astype(np.uint16))
    doc = {
        "fx": rec.K[0, 0],
        "fy": rec.K[1, 1],
        "cx": rec.K[0, 2],
        "cy": rec.K[1, 2],
        "width": rec.width,
        "height": rec.height,
    }
    if depth_scale is not None:
        doc["depth_scale"] = depth_scale
    (root / "intrinsics.json").write_text(json.dumps(doc))
    (root / "poses.txt").write_text("".join(" ".join(f"{x:.17g}" for x in T.reshape(-1)) + "\n" for T in rec.poses))
    return root


TUM_T0 = 1305031102.0


def tum_times(i: int) -> tuple[float, float]:
    """(depth, colour) timestamps of frame i: colour 5 ms after depth, as Kinect streams drift."""
    t = TUM_T0 + 0.1 * i
    return t, t + 0.005


def write_tum(rec: Recording, root: Path, *, intrinsics_json: bool = True, orphan_depth: bool = True) -> Path:
    """The TUM RGB-D layout; with ``orphan_depth`` one extra depth frame has no pose within 20 ms."""
    rgb_lines = ["# color images", "# timestamp filename"]
    depth_lines = ["# depth maps"]
    gt_lines = ["# timestamp tx ty tz qx qy qz qw"]
    for i, (depth, color, T) in enumerate(zip(rec.depths, rec.colors, rec.poses)):
        t_depth, t_rgb = tum_times(i)
        _png(root / "rgb" / f"{t_rgb:.6f}.png", color)
        _png(root / "depth" / f"{t_depth:.6f}.png", np.round(depth * 5000).astype(np.uint16))
        rgb_lines.append(f"{t_rgb:.6f} rgb/{t_rgb:.6f}.png")
        depth_lines.append(f"{t_depth:.6f} depth/{t_depth:.6f}.png")
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        for dt in (-0.003, 0.006):  # groundtruth runs faster than the cameras
            gt_lines.append(f"{t_depth + dt:.6f} " + " ".join(f"{x:.12f}" for x in (*T[:3, 3], *q)))
    if orphan_depth:
        t_depth = TUM_T0 + 0.1 * len(rec.poses) + 0.5
        _png(root / "depth" / f"{t_depth:.6f}.png", np.round(rec.depths[0] * 5000).astype(np.uint16))
        depth_lines.append(f"{t_depth:.6f} depth/{t_depth:.6f}.png")
        rgb_lines.append(f"{t_depth:.6f} rgb/{tum_times(0)[1]:.6f}.png")
    for name, lines in (("rgb.txt", rgb_lines), ("depth.txt", depth_lines), ("groundtruth.txt", gt_lines)):
        (root / name).write_text("\n".join(lines) + "\n")
    if intrinsics_json:
        doc = {"fx": rec.K[0, 0], "fy": rec.K[1, 1], "cx": rec.K[0, 2], "cy": rec.K[1, 2]}
        (root / "intrinsics.json").write_text(json.dumps(doc))
    return root
