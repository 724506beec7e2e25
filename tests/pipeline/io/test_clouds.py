"""Reading point-cloud files (PLY, PCD, XYZ, NPZ) and importing them as depth-only captures."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.capture import CaptureLimits, load_capture, save_capture
from pipeline.errors import CaptureError
from pipeline.io import import_cloud, read_cloud
from pipeline.io.clouds import colors_to_uint8


@pytest.fixture
def cloud(rng):
    points = (rng.normal(size=(200, 3)) * [0.4, 0.3, 0.2] + [0.1, -0.2, 0.9]).astype(np.float32)
    colors = rng.integers(0, 256, (200, 3), dtype=np.uint8)
    return points, colors


# --------------------------------------------------------------------------- writers


def write_ply(path, points, colors=None, *, binary=False, extra=True):
    """A PLY with an integer instance label between the coordinates and the colour, as ScanNet writes."""
    n = len(points)
    fields = [("x", "<f4", "float"), ("y", "<f4", "float"), ("z", "<f4", "float")]
    fields += [("inst_label", "<i4", "int")] if extra else []
    fields += [(c, "u1", "uchar") for c in ("red", "green", "blue")] if colors is not None else []
    rec = np.zeros(n, dtype=[(name, dt) for name, dt, _ in fields])
    for k, axis in enumerate("xyz"):
        rec[axis] = points[:, k]
    if extra:
        rec["inst_label"] = np.arange(n) % 5 - 1
    if colors is not None:
        for k, c in enumerate(("red", "green", "blue")):
            rec[c] = colors[:, k]
    header = "ply\nformat {} 1.0\ncomment made by a test\nelement vertex {}\n".format(
        "binary_little_endian" if binary else "ascii", n
    )
    header += "".join(f"property {ply} {name}\n" for name, _, ply in fields) + "end_header\n"
    if binary:
        path.write_bytes(header.encode() + rec.tobytes())
    else:
        rows = "".join(
            " ".join(repr(float(v)) if rec.dtype[k].kind == "f" else str(int(v)) for k, v in enumerate(r)) + "\n"
            for r in rec
        )
        path.write_text(header + rows)
    return path


def _packed(colors):
    c = colors.astype(np.uint32)
    return (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]


def write_pcd(path, points, colors=None, *, binary=False, rgb_as_float_text=False):
    """A PCL-style PCD: x y z, a padding field, and PCL's packed rgb typed as float."""
    n = len(points)
    names, sizes, types = ["x", "y", "z", "_"], ["4", "4", "4", "4"], ["F", "F", "F", "U"]
    if colors is not None:
        names, sizes, types = names + ["rgb"], sizes + ["4"], types + ["F"]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(names)}\nSIZE {' '.join(sizes)}\nTYPE {' '.join(types)}\n"
        f"COUNT {' '.join('1' for _ in names)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {'binary' if binary else 'ascii'}\n"
    )
    if binary:
        rec = np.zeros(
            n,
            dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "<u4")]
            + ([("rgb", "<u4")] if colors is not None else []),
        )
        rec["x"], rec["y"], rec["z"] = points.T
        if colors is not None:
            rec["rgb"] = _packed(colors)  # the float field's bits
        path.write_bytes(header.encode() + rec.tobytes())
        return path
    lines = []
    for k, p in enumerate(points):
        row = [repr(float(v)) for v in p] + ["0"]
        if colors is not None:
            bits = _packed(colors[k : k + 1])
            row.append(repr(float(bits.view(np.float32)[0])) if rgb_as_float_text else str(int(bits[0])))
        lines.append(" ".join(row))
    path.write_text(header + "\n".join(lines) + "\n")
    return path


def write_xyz(path, points, colors=None):
    table = points.astype(np.float64) if colors is None else np.hstack([points, colors])
    fmt = ["%.9g"] * 3 + (["%d"] * 3 if colors is not None else [])
    np.savetxt(path, table, fmt=fmt, header="x y z r g b")
    return path


WRITERS = {
    "ply-ascii": lambda p, pts, c: write_ply(p / "a.ply", pts, c),
    "ply-binary": lambda p, pts, c: write_ply(p / "b.ply", pts, c, binary=True),
    "pcd-ascii": lambda p, pts, c: write_pcd(p / "a.pcd", pts, c),
    "pcd-ascii-float-rgb": lambda p, pts, c: write_pcd(p / "f.pcd", pts, c, rgb_as_float_text=True),
    "pcd-binary": lambda p, pts, c: write_pcd(p / "b.pcd", pts, c, binary=True),
    "xyz": lambda p, pts, c: write_xyz(p / "a.xyz", pts, c),
    "npz": lambda p, pts, c: _savez(p / "a.npz", points=pts, **({} if c is None else {"colors": c})),
}


def _savez(path, **arrays):
    np.savez(path, **arrays)
    return path


# --------------------------------------------------------------------------- reading


@pytest.mark.parametrize("kind", WRITERS)
@pytest.mark.parametrize("with_colors", [True, False])
def test_every_format_round_trips(tmp_path, cloud, kind, with_colors):
    points, colors = cloud
    path = WRITERS[kind](tmp_path, points, colors if with_colors else None)
    got = read_cloud(path)
    assert got.format == path.suffix[1:] and len(got) == len(points)
    assert np.allclose(got.points, points, atol=1e-6, rtol=0)
    if with_colors:
        assert got.colors is not None and got.colors.dtype == np.uint8 and np.array_equal(got.colors, colors)
    else:
        assert got.colors is None


def test_colours_from_fractions_and_with_alpha():
    assert colors_to_uint8("c", np.array([[0.0, 0.5, 1.0]]), 1).tolist() == [[0, 128, 255]]
    assert colors_to_uint8("c", np.array([[10, 20, 30, 255]], np.uint16), 1).tolist() == [[10, 20, 30]]
    assert colors_to_uint8("c", np.array([[10.0, 200.0, 255.0]]), 1).tolist() == [[10, 200, 255]]
    for bad in (
        np.array([[300, 0, 0]]),
        np.array([[-1.0, 0, 0]]),
        np.array([[1.5, 2.0, 3.0]]),
        np.zeros((1, 2)),
        np.zeros((2, 3)),
    ):
        with pytest.raises(CaptureError, match="c: colours"):
            colors_to_uint8("c", bad, 1)


# --------------------------------------------------------------------------- importing


@pytest.mark.parametrize("up", ["+z", "-y", "+x"])
@pytest.mark.parametrize("units", ["m", "mm"])
def test_import_maps_the_file_frame_exactly_as_recorded(tmp_path, cloud, up, units):
    points, colors = cloud
    in_file = points * (1000 if units == "mm" else 1)
    path = write_ply(tmp_path / "scan.ply", in_file, colors, binary=True)
    cap = import_cloud(path, up=up, units=units, posture_hint="supine")
    T = np.asarray(cap.metadata["T_world_file"])
    assert T.shape == (4, 4) and np.array_equal(T[3], [0, 0, 0, 1])
    mapped = in_file.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(cap.pointcloud.points, mapped, atol=1e-6, rtol=0)
    assert np.allclose(np.linalg.norm(cap.pointcloud.points, axis=1), np.linalg.norm(points, axis=1), atol=1e-5)
    assert np.array_equal(cap.pointcloud.colors, colors)
    assert cap.views == () and cap.priors == () and cap.posture_hint == "supine"
    assert cap.pointcloud.sensor_origins is None and cap.ray_origins() is None
    m = cap.metadata
    assert (m["import"], m["source_file"], m["format"], m["up"], m["units"]) == ("cloud", "scan.ply", "ply", up, units)


def test_sensor_origin_is_given_in_the_file_frame_and_units(tmp_path, cloud):
    points, _ = cloud
    path = write_xyz(tmp_path / "scan.xyz", points * 1000)
    cap = import_cloud(path, up="-y", units="mm", sensor_origin=(0, -1500, 0))
    assert np.allclose(cap.pointcloud.sensor_origins, [[0, 0, 1.5]])
    assert np.allclose(cap.ray_origins(), np.tile([0, 0, 1.5], (len(points), 1)))
    camera = import_cloud(path, units="mm", sensor_origin=(0, 0, 0))
    assert np.array_equal(camera.pointcloud.sensor_origins, [[0, 0, 0]])


@pytest.mark.parametrize("suffix", ["", ".zip"])
def test_an_imported_cloud_round_trips_through_the_capture_format(tmp_path, cloud, suffix):
    points, colors = cloud
    cap = import_cloud(write_pcd(tmp_path / "s.pcd", points, colors, binary=True), up="+y", sensor_origin=(0.5, 1, 2))
    back = load_capture(save_capture(cap, tmp_path / f"cap{suffix}"))
    assert back.views == () and np.array_equal(back.pointcloud.points, cap.pointcloud.points)
    assert np.array_equal(back.pointcloud.colors, colors)
    assert np.allclose(back.pointcloud.sensor_origins, cap.pointcloud.sensor_origins)
    assert back.metadata["T_world_file"] == cap.metadata["T_world_file"] and back.metadata["import"] == "cloud"


# --------------------------------------------------------------------------- bad input


def _ply_header(n, fmt="ascii"):
    return (
        f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("scan.obj", b"v 0 0 0\n", r"unknown point-cloud format '.obj'; PIPG reads .ply, .pcd, .xyz, .npz"),
        ("scan", b"", r"unknown point-cloud format '\(no suffix\)'"),
        ("e.ply", _ply_header(0).encode(), "e.ply: holds no points"),
        ("g.ply", b"hello world", "not a PLY file"),
        (
            "h.ply",
            b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n3 0 1 2\n",
            "declares no 'element vertex N'",
        ),
        (
            "t.ply",
            _ply_header(3, "binary_little_endian").encode() + np.zeros(7, np.float32).tobytes(),
            "t.ply: not a readable PLY",
        ),
        ("nan.ply", (_ply_header(2) + "0 0 0\nnan 1 1\n").encode(), "1 of 2 points have non-finite coordinates"),
        (
            "c.pcd",
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
            b"WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary_compressed\n",
            "binary_compressed PCD is not supported",
        ),
        (
            "t.pcd",
            b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 5\nDATA binary\n" + bytes(12),
            "truncated: 5 points need 60 bytes",
        ),
        (
            "r.pcd",
            b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 3\nDATA ascii\n0 0 0\n1 1 1\n",
            "header says 3 points but the data has 2 rows",
        ),
        ("f.pcd", b"FIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n0 0\n", "has no 'z' field"),
        ("p.pcd", b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n0 0 0\n", "as many entries"),
        ("n.pcd", b"just text\n", "no DATA line"),
        (
            "nan.pcd",
            b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\nnan nan nan\n1 1 1\n",
            "1 of 2 points have non-finite",
        ),
        ("e.xyz", b"# only a comment\n", "e.xyz: holds no points"),
        ("four.xyz", b"0 0 0 1\n", "lines have 4 values"),
        ("ragged.xyz", b"0 0 0\n1 1\n", "malformed XYZ text"),
        ("neg.xyz", b"0 0 0 -0.5 0.2 0.1\n", "colours must be whole numbers 0..255 or fractions 0..1"),
        ("bad.npz", b"not a zip", "not a readable .npz"),
    ],
)
def test_bad_files_are_refused_by_name(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(CaptureError, match=message):
        import_cloud(path)


def test_npz_problems_and_missing_files(tmp_path):
    np.savez(tmp_path / "nopoints.npz", xyz=np.zeros((3, 3)))
    with pytest.raises(CaptureError, match="has no 'points' array"):
        read_cloud(tmp_path / "nopoints.npz")
    np.savez(tmp_path / "flat.npz", points=np.zeros(9))
    with pytest.raises(CaptureError, match=r"'points' must be an \(N,3\) array"):
        read_cloud(tmp_path / "flat.npz")
    np.savez(tmp_path / "c.npz", points=np.zeros((3, 3)), colors=np.zeros((2, 3), np.uint8))
    with pytest.raises(CaptureError, match="c.npz: colors: colours must be an"):
        read_cloud(tmp_path / "c.npz")
    with pytest.raises(CaptureError, match="no such file"):
        read_cloud(tmp_path / "missing.ply")
    (tmp_path / "dir.ply").mkdir()
    with pytest.raises(CaptureError, match="not a file"):
        read_cloud(tmp_path / "dir.ply")


@pytest.mark.parametrize("kind", ["ply-binary", "pcd-binary", "xyz", "npz"])
def test_too_many_points_is_refused_not_subsampled(tmp_path, cloud, kind):
    path = WRITERS[kind](tmp_path, *cloud)
    with pytest.raises(CaptureError, match="200 points; the limit is 100|more than 100 points"):
        import_cloud(path, limits=CaptureLimits(max_points=100))


def test_a_cloud_in_millimetres_is_named_and_bad_arguments_refused(tmp_path, cloud):
    path = write_xyz(tmp_path / "mm.xyz", cloud[0] * 1000)
    with pytest.raises(CaptureError, match=r"mm.xyz: the cloud spans .* m across in m.*--units mm"):
        import_cloud(path)
    for kwargs, message in (
        ({"up": "y"}, "up axis must be one of"),
        ({"units": "in"}, "units must be one of"),
        ({"sensor_origin": (0, 0)}, "sensor origin: expected three finite numbers"),
        ({"sensor_origin": (0, 0, float("inf"))}, "sensor origin"),
        ({"units": "mm", "posture_hint": "sitting"}, "posture_hint"),
    ):
        with pytest.raises(CaptureError, match=message):
            import_cloud(path, **kwargs)
