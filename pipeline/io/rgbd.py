"""Recorded RGB-D sequences turned into captures: fused cloud, sensor origins, views.

Every depth frame (or, for a long recording, an evenly spaced subset of at
most ``max_frames``) is back-projected with its pose and fused on a voxel
grid (pipeline.io.fusion). Each fused point keeps the index of the first
frame that saw its voxel, and that frame's camera centre is its sensor
origin: the line from one to the other crossed free space. About ``n_views``
colour frames spread around the scene (farthest-point sampling on camera
centre and viewing direction) become the capture's views, so that
mesh-recovery priors can be predicted from them later.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np

from pipeline.capture import CameraView, Capture, CaptureLimits, PointCloud, validate_capture
from pipeline.errors import CaptureError
from pipeline.io.axes import apply, world_from_file
from pipeline.io.fusion import VoxelFusion, backproject
from pipeline.io.sequences import RGBDSequence, read_color, read_depth, read_sequence
from pipeline.progress import ProgressCallback, StagedProgress

#: Default voxel edge of the fused cloud (metres): finer than the registration needs,
#: coarse enough that a bedside scene stays well under a million points.
DEFAULT_VOXEL_M = 0.006
#: Default bound on the depth frames fused; longer recordings are subsampled evenly.
DEFAULT_MAX_FRAMES = 300
#: How many metres of camera travel one radian of viewing-direction change is worth
#: when spreading the views.
_DIRECTION_WEIGHT_M = 0.5


def import_rgbd(
    root: str | os.PathLike[str],
    *,
    n_views: int = 8,
    voxel: float = DEFAULT_VOXEL_M,
    max_depth: float | None = None,
    max_frames: int = DEFAULT_MAX_FRAMES,
    up: str = "+z",
    intrinsics: Sequence[float] | None = None,
    posture_hint: str | None = None,
    limits: CaptureLimits = CaptureLimits(),
    progress: ProgressCallback | None = None,
) -> Capture:
    """Make a capture from a recorded RGB-D sequence (TUM RGB-D or plain layout).

    Args:
        root: The sequence directory (docs/import.md).
        n_views: Colour frames to keep as views (fewer if the sequence has fewer).
        voxel: Voxel edge of the fused cloud, metres.
        max_depth: Ignore depth beyond this many metres (e.g. the far wall).
        max_frames: Fuse at most this many depth frames, evenly spaced.
        up: The sequence's world axis that points up; it becomes W's +z.
        intrinsics: ``(fx, fy, cx, cy)`` overriding the sequence's own.
        posture_hint: The patient's posture, if known.
        limits: Limits the capture must respect.
        progress: ``progress(stage, fraction)`` callback.

    Returns:
        The validated capture: the fused cloud with colours, ``sensor_origins``
        (one per fused frame) and ``sensor_index``; the views; metadata with
        ``import``, ``layout``, ``source_dir``, ``up``, ``T_world_file``, the
        voxel size and frame counts.

    Raises:
        CaptureError: bad arguments, a sequence :func:`read_sequence` refuses, an
            unreadable image, no valid depth, or a fused cloud over the limits.
    """
    if isinstance(n_views, bool) or not isinstance(n_views, int) or not 1 <= n_views <= limits.max_views:
        raise CaptureError(f"views: expected 1 to {limits.max_views}, got {n_views!r}")
    if not (isinstance(voxel, (int, float)) and math.isfinite(voxel) and voxel > 0):
        raise CaptureError(f"voxel: expected a positive size in metres, got {voxel!r}")
    if max_depth is not None and not (
        isinstance(max_depth, (int, float)) and math.isfinite(max_depth) and max_depth > 0
    ):
        raise CaptureError(f"max depth: expected a positive distance in metres, got {max_depth!r}")
    if (
        isinstance(max_frames, bool)
        or not isinstance(max_frames, int)
        or not 1 <= max_frames <= limits.max_sensor_origins
    ):
        raise CaptureError(f"max frames: expected 1 to {limits.max_sensor_origins}, got {max_frames!r}")
    T_wf = world_from_file(up, "m")
    stages = StagedProgress(progress, {"reading": 1.0, "fusing": 20.0, "views": 1.0})
    stages("reading")
    seq = read_sequence(root, intrinsics=intrinsics)
    fused = _evenly_spaced(len(seq.frames), max_frames)

    fusion = VoxelFusion(voxel)
    origins = np.empty((len(fused), 3))
    for k, i in enumerate(fused):
        stages("fusing", k / len(fused))
        frame = seq.frames[i]
        T = T_wf @ frame.T_file_depth
        origins[k] = T[:3, 3]
        depth = read_depth(frame.depth, seq.width, seq.height)
        pixels, points_c = backproject(depth, seq.K, seq.depth_scale, max_depth)
        if len(pixels):
            color = read_color(frame.color, seq.width, seq.height).reshape(-1, 3)
            fusion.add(apply(T, points_c), color[pixels], k)
        if fusion.size > limits.max_points:
            raise _too_many(fusion.size, limits, voxel)
    points, colors, first = fusion.result()
    if len(points) == 0:
        raise CaptureError(
            f"{seq.root}: no valid depth in the {len(fused)} fused frames "
            f"(depth scale {seq.depth_scale:g} units per metre{f', max depth {max_depth:g} m' if max_depth else ''})"
        )
    if len(points) > limits.max_points:
        raise _too_many(len(points), limits, voxel)

    stages("views")
    views = _views(seq, T_wf, n_views)
    capture = Capture(
        views=views,
        pointcloud=PointCloud(points, colors=colors, sensor_origins=origins, sensor_index=first),
        posture_hint=posture_hint,
        metadata={
            "import": "rgbd",
            "layout": seq.layout,
            "source_dir": seq.root.resolve().name,
            "up": up,
            "T_world_file": T_wf.tolist(),
            "voxel_m": float(voxel),
            "max_depth_m": None if max_depth is None else float(max_depth),
            "depth_scale": seq.depth_scale,
            "intrinsics": seq.intrinsics_source,
            "frames": len(seq.frames),
            "frames_fused": len(fused),
            "frames_skipped": seq.skipped,
        },
    )
    validate_capture(capture, limits)
    stages.done()
    return capture


def select_views(T_world_cameras: Sequence[np.ndarray], n: int) -> list[int]:
    """Indices (in time order) of ``n`` poses spread out in camera centre and viewing direction.

    Greedy farthest-point sampling on (centre, 0.5 m × optical axis), starting from
    the pose farthest from the average: each pick is the pose least like those
    already picked, so the views surround the patient if the recording did. Greedy
    picks can bunch (on a circle, gaps of 40° and 90° for six views); a few rounds
    then move each pick to the pose farthest from all the other picks.
    """
    T = np.asarray(T_world_cameras, np.float64)
    if n >= len(T):
        return list(range(len(T)))
    features = np.concatenate([T[:, :3, 3], _DIRECTION_WEIGHT_M * T[:, :3, 2]], axis=1)

    def distances(i: int) -> np.ndarray:
        return np.linalg.norm(features - features[i], axis=1)

    picked = [int(np.argmax(np.linalg.norm(features - features.mean(axis=0), axis=1)))]
    gap = distances(picked[0])
    while len(picked) < n:
        picked.append(int(np.argmax(gap)))
        gap = np.minimum(gap, distances(picked[-1]))
    for _ in range(10 if n > 1 else 0):
        moved = False
        for j in range(n):
            clearance = np.min([distances(i) for k, i in enumerate(picked) if k != j], axis=0)
            best = int(np.argmax(clearance))
            if clearance[best] > clearance[picked[j]] + 1e-9:
                picked[j], moved = best, True
        if not moved:
            break
    return sorted(picked)


def _views(seq: RGBDSequence, T_wf: np.ndarray, n: int) -> tuple[CameraView, ...]:
    poses = [T_wf @ f.T_file_color for f in seq.frames]
    views = []
    for k, i in enumerate(select_views(poses, n)):
        frame = seq.frames[i]
        views.append(
            CameraView(
                id=f"{k:03d}",
                image=read_color(frame.color, seq.width, seq.height),
                K=seq.K.copy(),
                T_world_camera=poses[i],
                timestamp=frame.color_timestamp,
            )
        )
    return tuple(views)


def _evenly_spaced(n: int, at_most: int) -> list[int]:
    if n <= at_most:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, at_most)})


def _too_many(n: int, limits: CaptureLimits, voxel: float) -> CaptureError:
    return CaptureError(
        f"the fused cloud has more than {limits.max_points} points ({n}); use a larger voxel "
        f"(now {voxel:g} m) or a smaller max depth"
    )
