"""Importing recorded RGB-D sequences: both layouts, against an analytically rendered scene."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipeline.capture import CaptureLimits, load_capture, save_capture
from pipeline.errors import CaptureError
from pipeline.io import import_rgbd, read_sequence, select_views, up_rotation
from pipeline.io.fusion import VoxelFusion, backproject
from pipeline.io.sequences import TUM_FR1_INTRINSICS
from tests.pipeline.io import scenes


@pytest.fixture(scope="module")
def rec() -> scenes.Recording:
    return scenes.record(n_frames=12)


@pytest.fixture(params=["plain", "tum"])
def sequence(request, rec, tmp_path):
    write = scenes.write_plain if request.param == "plain" else scenes.write_tum
    return request.param, write(rec, tmp_path / request.param)


def _azimuth(T):
    c = T[:3, 3] - scenes.SPHERE_CENTRE
    return np.arctan2(c[1], c[0])


def test_fused_cloud_lies_on_the_true_surfaces(rec, sequence):
    layout, root = sequence
    cap = import_rgbd(root, n_views=4, voxel=0.006)
    pc = cap.pointcloud
    assert len(pc) > 5000 and pc.points.dtype == np.float32
    err = scenes.surface_distance(pc.points)
    assert err.max() < 0.01, f"{layout}: worst point {1000 * err.max():.1f} mm off the surfaces"
    on_sphere = np.abs(np.linalg.norm(pc.points - scenes.SPHERE_CENTRE, axis=1) - scenes.SPHERE_RADIUS) < 0.003
    assert on_sphere.sum() > 500 and np.all(
        np.abs(pc.colors[on_sphere].astype(int) - scenes.SPHERE_RGB).max(axis=1) <= 1
    )
    m = cap.metadata
    assert (m["import"], m["layout"], m["frames"], m["frames_fused"], m["voxel_m"]) == ("rgbd", layout, 12, 12, 0.006)
    assert m["frames_skipped"] == (1 if layout == "tum" else 0), "TUM's extra depth frame has no pose within 20 ms"
    assert np.array_equal(m["T_world_file"], np.eye(4))


def test_sensor_origins_are_the_camera_centres_and_each_point_was_seen_from_its_own(rec, sequence):
    _, root = sequence
    cap = import_rgbd(root, n_views=4)
    pc = cap.pointcloud
    assert np.allclose(pc.sensor_origins, [T[:3, 3] for T in rec.poses], atol=1e-6)
    assert pc.sensor_index.shape == (len(pc),) and set(np.unique(pc.sensor_index)) == set(range(12))
    # Reproject every point into the frame it is indexed to: it lies in that image, at that depth.
    for k, T in enumerate(rec.poses):
        p = pc.points[pc.sensor_index == k].astype(np.float64)
        pc_cam = (p - T[:3, 3]) @ T[:3, :3]
        u = np.round(rec.K[0, 0] * pc_cam[:, 0] / pc_cam[:, 2] + rec.K[0, 2]).astype(int)
        v = np.round(rec.K[1, 1] * pc_cam[:, 1] / pc_cam[:, 2] + rec.K[1, 2]).astype(int)
        inside = (u >= -1) & (u <= rec.width) & (v >= -1) & (v <= rec.height)
        assert inside.mean() > 0.99 and np.all(pc_cam[:, 2] > 0)
        u, v = np.clip(u, 0, rec.width - 1), np.clip(v, 0, rec.height - 1)
        assert np.median(np.abs(rec.depths[k][v, u] - pc_cam[:, 2])) < 0.01
    assert np.allclose(cap.ray_origins(), pc.sensor_origins[pc.sensor_index])


def test_views_are_spread_and_keep_intrinsics_poses_and_images(rec, sequence):
    layout, root = sequence
    cap = import_rgbd(root, n_views=4)
    assert [v.id for v in cap.views] == ["000", "001", "002", "003"]
    azimuths = np.sort([_azimuth(v.T_world_camera) for v in cap.views])
    gaps = np.diff(np.concatenate([azimuths, azimuths[:1] + 2 * np.pi]))
    assert gaps.min() >= np.radians(60), f"views bunched: gaps {np.degrees(gaps).round()}"
    for v in cap.views:
        (i,) = [i for i, T in enumerate(rec.poses) if np.allclose(T, v.T_world_camera, atol=1e-6)]
        assert np.array_equal(v.K, rec.K) and np.array_equal(v.image, rec.colors[i])
        expected = scenes.tum_times(i)[1] if layout == "tum" else float(i)
        assert v.timestamp == pytest.approx(expected)
    assert [v.timestamp for v in cap.views] == sorted(v.timestamp for v in cap.views), "views in time order"


@pytest.mark.parametrize("suffix", ["", ".zip"])
def test_an_imported_sequence_round_trips(rec, tmp_path, suffix):
    cap = import_rgbd(scenes.write_plain(rec, tmp_path / "seq"), n_views=3, posture_hint="supine")
    back = load_capture(save_capture(cap, tmp_path / f"cap{suffix}"))
    assert np.array_equal(back.pointcloud.points, cap.pointcloud.points)
    assert np.array_equal(back.pointcloud.sensor_index, cap.pointcloud.sensor_index)
    assert np.allclose(back.pointcloud.sensor_origins, cap.pointcloud.sensor_origins, atol=1e-6)
    assert (
        len(back.views) == 3 and back.posture_hint == "supine" and back.metadata == json.loads(json.dumps(cap.metadata))
    )


def test_up_axis_rotates_cloud_poses_and_origins(rec, tmp_path):
    root = scenes.write_plain(rec, tmp_path / "seq")
    plain = import_rgbd(root, n_views=2)
    tilted = import_rgbd(root, n_views=2, up="+y")
    T = np.asarray(tilted.metadata["T_world_file"])
    R = up_rotation("+y")
    assert np.allclose(T[:3, :3], R) and np.allclose(T[:3, 3], 0)
    # The voxel grid is aligned with W, so the fused points differ; each lies on the rotated surfaces.
    assert scenes.surface_distance(tilted.pointcloud.points.astype(float) @ R).max() < 0.01
    assert np.allclose(tilted.pointcloud.sensor_origins, plain.pointcloud.sensor_origins @ R.T, atol=1e-6)
    for a, b in zip(tilted.views, plain.views):
        assert np.allclose(a.T_world_camera, T @ b.T_world_camera)


def test_depth_scale_max_depth_and_voxel(rec, tmp_path):
    fine = import_rgbd(scenes.write_plain(rec, tmp_path / "s", depth_scale=4000.0), n_views=1, voxel=0.004)
    coarse = import_rgbd(tmp_path / "s", n_views=1, voxel=0.02)
    cells = np.floor(coarse.pointcloud.points / 0.02)
    assert len(np.unique(cells, axis=0)) == len(coarse.pointcloud) < 0.9 * len(fine.pointcloud), "one point per voxel"
    assert scenes.surface_distance(fine.pointcloud.points).max() < 0.01
    near = import_rgbd(tmp_path / "s", n_views=1, max_depth=1.3)
    pc = near.pointcloud
    assert 0 < len(pc) < len(fine.pointcloud) / 2
    assert np.all(np.linalg.norm(pc.points - pc.sensor_origins[pc.sensor_index], axis=1) < 1.3 * 1.5)
    assert np.all(scenes.surface_distance(pc.points) < 0.01)
    sparse = import_rgbd(tmp_path / "s", n_views=2, max_frames=5)
    assert len(sparse.pointcloud.sensor_origins) == 5 and sparse.metadata["frames_fused"] == 5


def test_tum_intrinsics_default_to_fr1_and_can_be_overridden(tmp_path):
    rec = scenes.Recording(
        np.eye(3), 640, 480, scenes.ring_poses(2), [np.ones((480, 640))] * 2, [np.zeros((480, 640, 3), np.uint8)] * 2
    )
    root = scenes.write_tum(rec, tmp_path / "tum", intrinsics_json=False, orphan_depth=False)
    seq = read_sequence(root)
    fx, fy, cx, cy = TUM_FR1_INTRINSICS
    assert np.array_equal(seq.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]) and seq.depth_scale == 5000
    assert (seq.width, seq.height, seq.intrinsics_source) == (640, 480, "tum_fr1_default")
    seq = read_sequence(root, intrinsics=(500, 501, 320, 240))
    assert seq.K[0, 0] == 500 and seq.K[1, 2] == 240 and seq.intrinsics_source == "argument"


def test_select_views_spreads_and_keeps_time_order():
    poses = scenes.ring_poses(36)
    picked = select_views(poses, 6)
    assert picked == sorted(picked) and len(set(picked)) == 6
    az = np.sort([_azimuth(poses[i]) for i in picked])
    assert np.diff(np.concatenate([az, az[:1] + 2 * np.pi])).min() >= np.radians(50)
    assert select_views(poses[:3], 8) == [0, 1, 2]


def test_voxel_fusion_averages_and_keeps_the_first_frame():
    f = VoxelFusion(0.1)
    f.add(
        np.array([[0.01, 0.01, 0.01], [0.05, 0.05, 0.05], [0.55, 0, 0]]),
        np.array([[0, 0, 0], [100, 100, 100], [9, 9, 9]], np.uint8),
        3,
    )
    f.add(np.array([[0.03, 0.03, 0.03], [-0.05, 0, 0]]), np.array([[200, 200, 200], [1, 2, 3]], np.uint8), 4)
    f._merge()
    f.add(np.array([[0.55, 0.01, 0.0]]), np.array([[11, 11, 11]], np.uint8), 5)
    points, colors, first = f.result()
    order = np.lexsort(points.T[::-1])
    points, colors, first = points[order], colors[order], first[order]
    assert np.allclose(points, [[-0.05, 0, 0], [0.03, 0.03, 0.03], [0.55, 0.005, 0]])
    assert colors.tolist() == [[1, 2, 3], [100, 100, 100], [10, 10, 10]] and first.tolist() == [4, 3, 3]


def test_backproject_inverts_the_pinhole():
    K = np.array([[100.0, 0, 10], [0, 120.0, 5], [0, 0, 1]])
    depth = np.zeros((10, 20), np.uint16)
    depth[7, 13] = 2500
    depth[2, 4] = 9000
    idx, p = backproject(depth, K, 1000.0, max_depth=5.0)
    assert idx.tolist() == [7 * 20 + 13] and np.allclose(p, [[(13 - 10) * 2.5 / 100, (7 - 5) * 2.5 / 120, 2.5]])


# --------------------------------------------------------------------------- bad input


def _png(path, image):
    ok, data = cv2.imencode(".png", image)
    path.write_bytes(data.tobytes())


def _plain(rec, tmp_path):
    return scenes.write_plain(rec, tmp_path / "seq")


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda r: (r / "depth" / "000003.png").unlink(), r"color/000003: has no matching depth image"),
        (
            lambda r: (r / "poses.txt").write_text("\n".join((r / "poses.txt").read_text().splitlines()[:-1])),
            "has 11 poses but there are 12 frames",
        ),
        (
            lambda r: _png(r / "depth" / "000002.png", np.zeros((48, 64), np.uint8)),
            r"depth/000002.png: a depth image must be a 16-bit single-channel PNG",
        ),
        (
            lambda r: (r / "depth" / "000005.png").write_bytes(b"garbage"),
            r"depth/000005.png: not a readable depth image",
        ),
        (
            lambda r: _png(r / "depth" / "000004.png", np.zeros((10, 10), np.uint16)),
            r"depth/000004.png: is 10x10, expected 64x48",
        ),
        (
            lambda r: _png(r / "color" / "000001.png", np.zeros((24, 32, 3), np.uint8)),
            "colour must be registered to depth",
        ),
        (
            lambda r: (r / "intrinsics.json").write_text('{"fx": 50, "fy": 50, "cx": 31.5}'),
            r"intrinsics.json: missing required key 'cy'",
        ),
        (
            lambda r: (r / "intrinsics.json").write_text('{"fx": -5, "fy": 50, "cx": 1, "cy": 1}'),
            r"'fx' must be positive",
        ),
        (
            lambda r: (r / "intrinsics.json").write_text('{"fx": 50, "fy": 50, "cx": 1, "cy": 1, "width": 640}'),
            r"says 640x",
        ),
        (lambda r: (r / "intrinsics.json").write_text("[1, 2]"), "expected a JSON object"),
        (lambda r: (r / "intrinsics.json").unlink(), "needs the file intrinsics.json"),
        (lambda r: (r / "poses.txt").write_text("1 2 3\n" * 12), r"poses.txt:1: expected 16 numbers"),
        (
            lambda r: (r / "poses.txt").write_text(" ".join(["2"] * 12 + ["0", "0", "0", "1"]) + "\n" * 12),
            "not orthonormal",
        ),
        (lambda r: (r / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 x\n"), r"'x' is not a number"),
        (
            lambda r: [
                p.write_bytes(cv2.imencode(".png", np.zeros((48, 64), np.uint16))[1].tobytes())
                for p in (r / "depth").iterdir()
            ],
            "no valid depth",
        ),
        (lambda r: (r / "timestamps.txt").write_text("0\n1\n"), "has 2 timestamps but there are 12 frames"),
    ],
)
def test_bad_plain_sequences_are_named(rec, tmp_path, damage, message):
    root = _plain(rec, tmp_path)
    damage(root)
    with pytest.raises(CaptureError, match=message):
        import_rgbd(root)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda r: (r / "groundtruth.txt").unlink(), "needs groundtruth.txt"),
        (
            lambda r: (r / "groundtruth.txt").write_text("1 2 3\n"),
            r"groundtruth.txt:1: expected 'timestamp tx ty tz qx qy qz qw'",
        ),
        (lambda r: (r / "groundtruth.txt").write_text("1305031102.0 0 0 0 0 0 0 3\n"), "norm 3.000"),
        (
            lambda r: (r / "groundtruth.txt").write_text("5.0 0 0 0 0 0 0 1\n"),
            "none of the 13 depth frames has a colour image and a groundtruth pose within 20 ms",
        ),
        (lambda r: (r / "rgb.txt").write_text("1305031102.0\n"), r"rgb.txt:1: expected 'timestamp filename'"),
        (lambda r: (r / "depth.txt").write_text("# nothing\n"), "depth.txt: lists no images"),
        (lambda r: (r / "rgb.txt").write_text("1305031102.005 rgb/missing.png\n"), r"rgb/missing.png: file is missing"),
    ],
)
def test_bad_tum_sequences_are_named(rec, tmp_path, damage, message):
    root = scenes.write_tum(rec, tmp_path / "tum")
    damage(root)
    with pytest.raises(CaptureError, match=message):
        import_rgbd(root)


def test_bad_arguments_and_directories(rec, tmp_path):
    with pytest.raises(CaptureError, match="no such directory"):
        import_rgbd(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaptureError, match="not an RGB-D sequence"):
        import_rgbd(tmp_path / "empty")
    root = _plain(rec, tmp_path)
    for kwargs, message in (
        ({"n_views": 0}, "views: expected 1 to 64"),
        ({"voxel": -0.01}, "voxel: expected a positive size"),
        ({"max_depth": float("nan")}, "max depth"),
        ({"max_frames": 0}, "max frames"),
        ({"up": "up"}, "up axis must be one of"),
        ({"intrinsics": (0, 1, 2, 3)}, "intrinsics: expected fx,fy,cx,cy"),
        ({"posture_hint": "sitting"}, "posture_hint"),
    ):
        with pytest.raises(CaptureError, match=message):
            import_rgbd(root, **kwargs)
    with pytest.raises(CaptureError, match="the fused cloud has more than 1000 points"):
        import_rgbd(root, limits=CaptureLimits(max_points=1000))
