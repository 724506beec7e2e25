"""``pipg import cloud|rgbd``: once end to end in a subprocess, then in-process (the CLI starts slowly)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from backend.cli import main
from pipeline.capture import load_capture
from tests.pipeline.io import scenes
from tests.pipeline.io.test_clouds import write_pcd, write_ply


def pipg(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "backend.cli", *args], capture_output=True, text=True)


def cli(capsys, *argv: str) -> subprocess.CompletedProcess:
    """``pipg ARGV`` in this process; argparse's usage errors exit 2 like the command's own."""
    try:
        rc = main(list(argv))
    except SystemExit as e:
        rc = e.code
    out = capsys.readouterr()
    return subprocess.CompletedProcess(argv, rc, out.out, out.err)


def _points(n=300):
    rng = np.random.default_rng(1)
    return (rng.normal(size=(n, 3)) * 0.3 + [0, 0, 1]).astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8)


def test_import_cloud_writes_a_depth_only_capture(tmp_path):
    points, colors = _points()
    ply = write_ply(tmp_path / "scan.ply", points * 1000, colors, binary=True)
    out = tmp_path / "cap.zip"
    r = pipg(
        "import",
        "cloud",
        str(ply),
        "--out",
        str(out),
        "--up=-y",
        "--units",
        "mm",
        "--sensor-origin=0,-2000,0",
        "--posture-hint",
        "supine",
    )
    assert r.returncode == 0, r.stderr
    assert "imported 300 points from scan.ply" in r.stdout and "no views" in r.stdout
    cap = load_capture(out)
    T = np.asarray(cap.metadata["T_world_file"])
    assert np.allclose(cap.pointcloud.points, (points.astype(float) * 1000) @ T[:3, :3].T, atol=1e-6)
    assert np.allclose(cap.pointcloud.sensor_origins, [[0, 0, 2]]) and np.array_equal(cap.pointcloud.colors, colors)
    assert (
        cap.posture_hint == "supine" and cap.metadata["source_file"] == "scan.ply" and cap.metadata["import"] == "cloud"
    )
    check = pipg("check", str(out))
    assert check.returncode == 0 and "0 views, 300 points" in check.stdout


def test_import_cloud_never_clobbers_and_reports_bad_input(tmp_path, capsys):
    points, colors = _points()
    pcd = write_pcd(tmp_path / "scan.pcd", points, colors)
    out = tmp_path / "cap"
    assert cli(capsys, "import", "cloud", str(pcd), "--out", str(out)).returncode == 0
    again = cli(capsys, "import", "cloud", str(pcd), "--out", str(out))
    assert again.returncode == 2 and "already exists" in again.stderr and "--overwrite" in again.stderr
    assert cli(capsys, "import", "cloud", str(pcd), "--out", str(out), "--overwrite", "--up", "+x").returncode == 0
    assert load_capture(out).metadata["up"] == "+x"
    (tmp_path / "notes.txt").write_text("precious")
    r = cli(capsys, "import", "cloud", str(pcd), "--out", str(tmp_path / "notes.txt"), "--overwrite")
    assert r.returncode == 2 and "not a PIPG capture" in r.stderr and (tmp_path / "notes.txt").read_text() == "precious"
    (tmp_path / "scan.obj").write_text("v 0 0 0\n")
    for argv, message in (
        (["import", "cloud", str(tmp_path / "scan.obj")], "error: scan.obj: unknown point-cloud format '.obj'"),
        (["import", "cloud", str(tmp_path / "nope.ply")], "no such file"),
        (["import", "cloud", str(pcd), "--up", "y"], "argument --up: invalid choice"),
        (["import", "cloud", str(pcd), "--sensor-origin", "1,2"], "expected X,Y,Z"),
        (["import", "cloud", str(pcd), "--units", "km"], "argument --units: invalid choice"),
    ):
        r = cli(capsys, *argv, "--out", str(tmp_path / "new"))
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "new").exists()


def test_import_rgbd_fuses_a_plain_sequence(tmp_path, capsys):
    root = scenes.write_plain(scenes.record(n_frames=8), tmp_path / "seq")
    out = tmp_path / "cap"
    r = cli(
        capsys, "import", "rgbd", str(root), "--out", str(out), "--views", "3", "--voxel", "0.01", "--max-depth", "4"
    )
    assert r.returncode == 0, r.stderr
    assert "8 of 8 frames fused" in r.stdout and "3 views" in r.stdout and "10 mm voxels" in r.stdout
    cap = load_capture(out)
    assert len(cap.views) == 3 and len(cap.pointcloud.sensor_origins) == 8 and cap.metadata["layout"] == "plain"
    assert scenes.surface_distance(cap.pointcloud.points).max() < 0.01


def test_import_rgbd_reports_bad_sequences(tmp_path, capsys):
    root = scenes.write_tum(scenes.record(n_frames=3), tmp_path / "tum")
    (root / "groundtruth.txt").unlink()
    for argv, message in (
        ([str(root)], "error: "),
        ([str(tmp_path / "missing")], "no such directory"),
        ([str(tmp_path)], "not an RGB-D sequence"),
        ([str(root), "--views", "0"], "expected an integer >= 1"),
        ([str(root), "--voxel", "-1"], "expected a positive number"),
        ([str(root), "--intrinsics", "1,2,3"], "expected fx,fy,cx,cy"),
    ):
        r = cli(capsys, "import", "rgbd", *argv, "--out", str(tmp_path / "cap"))
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert "needs groundtruth.txt" in cli(capsys, "import", "rgbd", str(root), "--out", str(tmp_path / "cap")).stderr
    assert not (tmp_path / "cap").exists()
