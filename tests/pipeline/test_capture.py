import dataclasses
import json
import zipfile

import numpy as np
import pytest

from pipeline.capture import (
    CameraView,
    Capture,
    CaptureLimits,
    PointCloud,
    PriorMesh,
    load_capture,
    read_ground_truth,
    save_capture,
    validate_capture,
)
from pipeline.errors import CaptureError
from pipeline.geometry import look_at


def small_capture(rng, n_views=3, n_points=500) -> Capture:
    K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])
    views = tuple(
        CameraView(
            id=f"{i:03d}",
            image=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
            K=K,
            T_world_camera=look_at(np.array([np.cos(i), np.sin(i), 1.6]), np.zeros(3)),
            timestamp=0.5 * i,
        )
        for i in range(n_views)
    )
    pts = rng.normal(size=(n_points, 3)).astype(np.float32)
    normals = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    prior = PriorMesh(
        view="001",
        vertices=rng.normal(size=(10, 3)).astype(np.float32),
        faces=np.array([[0, 1, 2], [2, 3, 4]], np.int32),
        part_labels=np.arange(10) % 3,
        part_names=("head", "upper_torso", "lower_torso"),
        joints=np.zeros((2, 3), np.float32),
        joint_names=("pelvis", "head"),
        source="test",
        params={"betas": np.ones(4, np.float32)},
    )
    return Capture(
        views=views,
        pointcloud=PointCloud(
            pts,
            normals=normals.astype(np.float32),
            colors=rng.integers(0, 255, (n_points, 3), dtype=np.uint8),
            confidence=rng.random(n_points).astype(np.float32),
        ),
        priors=(prior,),
        posture_hint="supine",
        metadata={"simulation": {"seed": 1}},
    )


@pytest.mark.parametrize("suffix", ["", ".zip"])
def test_round_trip(tmp_path, rng, suffix):
    cap = small_capture(rng)
    path = save_capture(cap, tmp_path / f"cap{suffix}", extras={"gt/subject.json": b'{"a": 1}'})
    back = load_capture(path)
    assert [v.id for v in back.views] == [v.id for v in cap.views]
    for a, b in zip(back.views, cap.views):
        assert np.array_equal(a.image, b.image), "PNG is lossless"
        assert np.allclose(a.K, b.K) and np.allclose(a.T_world_camera, b.T_world_camera)
        assert a.timestamp == b.timestamp
    assert np.array_equal(back.pointcloud.points, cap.pointcloud.points)
    assert np.allclose(back.pointcloud.normals, cap.pointcloud.normals)
    assert np.array_equal(back.pointcloud.colors, cap.pointcloud.colors)
    assert np.array_equal(back.pointcloud.confidence, cap.pointcloud.confidence)
    (p,) = back.priors
    assert p.view == "001" and p.part_names == cap.priors[0].part_names and p.source == "test"
    assert np.array_equal(p.part_labels, cap.priors[0].part_labels)
    assert np.array_equal(p.params["betas"], np.ones(4))
    assert back.posture_hint == "supine" and back.is_simulation
    assert json.loads(read_ground_truth(path, "subject.json")) == {"a": 1}


def test_zip_of_a_folder_is_accepted(tmp_path, rng):
    d = save_capture(small_capture(rng), tmp_path / "cap")
    z = tmp_path / "wrapped.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for f in d.rglob("*"):
            zf.write(f, "cap/" + f.relative_to(d).as_posix())
    assert len(load_capture(z).views) == 3


def test_save_refuses_to_overwrite_and_replaces_atomically(tmp_path, rng):
    cap = small_capture(rng)
    path = save_capture(cap, tmp_path / "cap")
    with pytest.raises(CaptureError, match="already exists"):
        save_capture(cap, path)
    bad = dataclasses.replace(cap, posture_hint="sitting")
    with pytest.raises(CaptureError, match="posture_hint"):
        save_capture(bad, path, overwrite=True)
    assert load_capture(path).posture_hint == "supine", "a failed save leaves the old capture intact"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap"], "no temporary left behind"


def test_only_a_capture_is_ever_overwritten(tmp_path, rng):
    cap = small_capture(rng)
    (tmp_path / "notes.txt").write_text("precious")
    (tmp_path / "photos").mkdir()
    for other in (tmp_path / "notes.txt", tmp_path / "photos"):
        with pytest.raises(CaptureError, match="is not a PIPG capture; refusing to replace it"):
            save_capture(cap, other, overwrite=True)
    assert (tmp_path / "notes.txt").read_text() == "precious" and (tmp_path / "photos").is_dir()
    with pytest.raises(CaptureError, match="not a directory"):
        save_capture(cap, tmp_path / "notes.txt" / "cap")
    zipped = save_capture(cap, tmp_path / "cap.zip")
    assert save_capture(cap, zipped, overwrite=True) == zipped, "a capture .zip may be replaced"


def test_failed_write_leaves_nothing(tmp_path, rng):
    cap = small_capture(rng)
    with pytest.raises(CaptureError, match="escapes"):
        save_capture(cap, tmp_path / "cap", extras={"../evil": b"x"})
    assert list(tmp_path.iterdir()) == []


def _with_view(cap, **changes):
    return dataclasses.replace(cap, views=(dataclasses.replace(cap.views[0], **changes),) + cap.views[1:])


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda c: dataclasses.replace(c, pointcloud=PointCloud(np.full((5, 3), np.nan, np.float32))), "non-finite"),
        (lambda c: _with_view(c, K=np.array([[500.0, 0, 32], [0, np.inf, 24], [0, 0, 1]])), "non-finite"),
        (lambda c: _with_view(c, T_world_camera=np.diag([1.0, 2.0, 1.0, 1.0])), "not orthonormal"),
        (lambda c: _with_view(c, T_world_camera=np.diag([1.0, 1.0, -1.0, 1.0])), "determinant"),
        (lambda c: _with_view(c, K=np.eye(4)), r"expected shape \(3,3\)"),
        (
            lambda c: dataclasses.replace(c, pointcloud=PointCloud(np.zeros((5, 2), np.float32))),
            r"expected shape \(N,3\)",
        ),
        (
            lambda c: dataclasses.replace(c, pointcloud=PointCloud(c.pointcloud.points, normals=np.zeros((3, 3)))),
            "normals",
        ),
        (lambda c: dataclasses.replace(c, pointcloud=PointCloud(c.pointcloud.points * 1000)), "millimetres"),
        (
            lambda c: dataclasses.replace(c, pointcloud=PointCloud(c.pointcloud.points.astype(np.complex64))),
            "real numbers",
        ),
        (lambda c: dataclasses.replace(c, pointcloud=PointCloud(np.zeros((0, 3), np.float32))), "empty"),
        (
            lambda c: dataclasses.replace(c, views=()),
            r"prior 0 \(view '001'\): refers to a view that is not in the capture",
        ),
        (lambda c: _with_view(c, image=np.zeros((4, 4), np.uint8)), "uint8 RGB"),
        (
            lambda c: dataclasses.replace(c, priors=(dataclasses.replace(c.priors[0], view="999"),)),
            "not in the capture",
        ),
        (
            lambda c: dataclasses.replace(c, priors=(dataclasses.replace(c.priors[0], faces=np.array([[0, 1, 99]])),)),
            "faces index",
        ),
        (
            lambda c: dataclasses.replace(c, priors=(dataclasses.replace(c.priors[0], part_labels=np.full(10, 7)),)),
            "part_labels",
        ),
        (lambda c: dataclasses.replace(c, posture_hint="sitting"), "posture_hint"),
    ],
)
def test_validation_errors(rng, mutate, message):
    with pytest.raises(CaptureError, match=message):
        validate_capture(mutate(small_capture(rng)))


def test_limits_on_points_and_views(rng):
    cap = small_capture(rng, n_views=3, n_points=500)
    with pytest.raises(CaptureError, match="500 points; the limit is 100"):
        validate_capture(cap, CaptureLimits(max_points=100))
    with pytest.raises(CaptureError, match="3 views; the limit is 2"):
        validate_capture(cap, CaptureLimits(max_views=2))


def _saved(tmp_path, rng):
    return save_capture(small_capture(rng), tmp_path / "cap")


def test_missing_file_is_named(tmp_path, rng):
    d = _saved(tmp_path, rng)
    (d / "views" / "001.png").unlink()
    with pytest.raises(CaptureError, match=r"views/001\.png: file is missing"):
        load_capture(d)


def test_unreadable_files_are_named(tmp_path, rng):
    d = _saved(tmp_path, rng)
    (d / "views" / "002.png").write_bytes(b"garbage")
    with pytest.raises(CaptureError, match=r"views/002\.png: not a readable image"):
        load_capture(d)
    d2 = save_capture(small_capture(rng), tmp_path / "cap2")
    (d2 / "pointcloud.npz").write_bytes(b"garbage")
    with pytest.raises(CaptureError, match=r"pointcloud\.npz: not a readable \.npz"):
        load_capture(d2)
    d3 = save_capture(small_capture(rng), tmp_path / "cap3")
    (d3 / "manifest.json").write_text("{not json")
    with pytest.raises(CaptureError, match="not valid JSON"):
        load_capture(d3)


def test_nonexistent_and_non_capture_paths(tmp_path):
    with pytest.raises(CaptureError, match="no such capture"):
        load_capture(tmp_path / "nope")
    (tmp_path / "x.zip").write_bytes(b"not a zip")
    with pytest.raises(CaptureError, match="not a readable capture"):
        load_capture(tmp_path / "x.zip")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaptureError, match="manifest.json: file is missing"):
        load_capture(tmp_path / "empty")


def test_manifest_checks(tmp_path, rng):
    d = _saved(tmp_path, rng)
    m = json.loads((d / "manifest.json").read_text())
    m["views"][0]["width"] = 999
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CaptureError, match="manifest says 999x48"):
        load_capture(d)
    m["views"][0]["width"] = 64
    m["views"][0]["image"] = "../outside.png"
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CaptureError, match="escapes the capture directory"):
        load_capture(d)
    m["format"] = "something-else"
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CaptureError, match="'format' must be"):
        load_capture(d)


def _edit_manifest(d, edit):
    m = json.loads((d / "manifest.json").read_text())
    edit(m)
    (d / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: m["views"][0].update(timestamp="noon"), r"views\[0\]: timestamp: expected a number"),
        (lambda m: m["views"][0].update(timestamp=None), r"timestamp: expected a number"),
        (lambda m: m["views"][0].update(width="64"), r"'width' must be an integer number of pixels"),
        (lambda m: m.update(metadata=["a", "list"]), r"'metadata' must be a JSON object"),
        (lambda m: m.update(posture_hint=3), r"'posture_hint' must be a string or null"),
        (lambda m: m.update(views={}), r"'views' must be a list"),
    ],
)
def test_manifest_values_of_the_wrong_type(tmp_path, rng, edit, message):
    d = _saved(tmp_path, rng)
    _edit_manifest(d, edit)
    with pytest.raises(CaptureError, match=message):
        load_capture(d)


def test_prior_names_must_be_string_arrays(tmp_path, rng):
    d = _saved(tmp_path, rng)
    (prior_file,) = (d / "priors").glob("*.npz")
    with np.load(prior_file) as z:
        arrays = dict(z)
    arrays["part_names"] = np.array("head")
    np.savez(prior_file, **arrays)
    with pytest.raises(CaptureError, match=r"part_names: expected a 1-D array of strings"):
        load_capture(d)


def test_load_enforces_the_limits(tmp_path, rng):
    d = _saved(tmp_path, rng)
    with pytest.raises(CaptureError, match="3 views; the limit is 2"):
        load_capture(d, CaptureLimits(max_views=2))
    with pytest.raises(CaptureError, match="500 points; the limit is 100"):
        load_capture(d, CaptureLimits(max_points=100))


@pytest.mark.parametrize("entry", ["../evil.txt", "/abs/evil.txt", "a/../../evil.txt"])
def test_zip_entries_escaping_the_directory_are_refused(tmp_path, rng, entry):
    d = _saved(tmp_path, rng)
    z = tmp_path / "evil.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for f in d.rglob("*"):
            zf.write(f, f.relative_to(d).as_posix())
        zf.writestr(entry, "x")
    with pytest.raises(CaptureError, match="escapes the capture directory"):
        load_capture(z)


def _value_paths(value, path=()):
    """Every key/index path into a JSON value."""
    if path:
        yield path
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for k, v in items:
        yield from _value_paths(v, (*path, k))


#: Replacements the sweep must see refused: a sweep that lets these load proves nothing about the others.
MUST_REFUSE = [
    (("format",), "x"),
    (("version",), None),
    (("views", 0, "width"), -1),
    (("views", 0, "image"), "../../outside"),
    (("views", 0, "K", 0, 0), "x"),
    (("views", 0, "T_world_camera"), [[1, 2], [3]]),
    (("views", 0, "timestamp"), None),
]


def _sweep_manifest(d, load) -> None:
    """Replace each value of ``d``'s manifest by each of a set of wrong values and ``load`` it: a CaptureError
    or a valid load, and at least the :data:`MUST_REFUSE` replacements refused."""
    original = json.loads((d / "manifest.json").read_text())
    wrong_values = [None, "x", -1, 1.5, [], {}, [[1, 2], [3]], True, "../../outside", 1e300]
    refused = []
    for path in list(_value_paths(original)):
        for wrong in wrong_values:
            manifest = json.loads(json.dumps(original))
            parent = manifest
            for key in path[:-1]:
                parent = parent[key]
            parent[path[-1]] = wrong
            (d / "manifest.json").write_text(json.dumps(manifest))
            try:
                load(d)
            except CaptureError:  # anything else escapes and fails the test, naming the exception
                refused.append((path, wrong))
    accepted = [case for case in MUST_REFUSE if case not in refused]
    assert not accepted, f"the loader accepted manifests it must refuse: {accepted}"


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # 1e300 in a pose
def test_every_malformed_manifest_value_is_a_capture_error(tmp_path, rng):
    _sweep_manifest(_saved(tmp_path, rng), load_capture)


def test_the_manifest_sweep_fails_a_loader_that_accepts_everything(tmp_path, rng):
    d = save_capture(small_capture(rng, n_views=2), tmp_path / "cap")  # two views: a shorter sweep, same checks
    with pytest.raises(AssertionError, match="accepted manifests it must refuse"):
        _sweep_manifest(d, lambda d: None)


# --------------------------------------------------------------------------- depth-only captures, sensor origins


def _depth_only(rng, n_points=400, **pointcloud) -> Capture:
    pts = rng.normal(size=(n_points, 3)).astype(np.float32)
    return Capture(
        views=(),
        pointcloud=PointCloud(pts, **pointcloud),
        metadata={"import": "cloud", "T_world_file": np.diag([1.0, 1.0, 1.0, 1.0]).tolist(), "source_file": "scan.ply"},
    )


@pytest.mark.parametrize("suffix", ["", ".zip"])
def test_a_capture_without_views_round_trips_with_sensor_origins(tmp_path, rng, suffix):
    origins = np.array([[0.0, 0.0, 2.0], [1.0, -1.0, 1.5], [-1.0, 1.0, 1.5]])
    index = rng.integers(0, 3, 400)
    cap = _depth_only(rng, sensor_origins=origins, sensor_index=index)
    path = save_capture(cap, tmp_path / f"cap{suffix}")
    if not suffix:
        assert json.loads((path / "manifest.json").read_text())["views"] == []
        with np.load(path / "pointcloud.npz") as z:
            assert z["sensor_origins"].dtype == np.float32 and z["sensor_index"].dtype == np.int32
    back = load_capture(path)
    assert back.views == () and back.priors == ()
    assert np.allclose(back.pointcloud.sensor_origins, origins) and np.array_equal(back.pointcloud.sensor_index, index)
    assert back.metadata == cap.metadata, "metadata stays free-form"
    assert np.allclose(back.ray_origins(), origins[index])


def test_ray_origins_use_the_best_evidence(rng):
    origins = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, -5.0]])
    index = rng.integers(0, 2, 400)
    cap = _depth_only(rng, sensor_origins=origins, sensor_index=index)
    rays = cap.ray_origins()
    assert rays.shape == (400, 3) and rays.dtype == np.float64 and np.array_equal(rays, origins[index])
    one = _depth_only(rng, sensor_origins=origins[:1])
    assert np.array_equal(one.ray_origins(), np.tile(origins[0], (400, 1)))
    several = _depth_only(rng, sensor_origins=origins)
    expected = np.where(several.pointcloud.points[:, 2:3] >= 0, origins[0], origins[1])
    assert np.array_equal(several.ray_origins(), expected), "the nearest origin"
    assert _depth_only(rng).ray_origins() is None
    views = small_capture(rng)
    centres = np.array([v.T_world_camera[:3, 3] for v in views.views])
    nearest = np.argmin(np.linalg.norm(views.pointcloud.points[:, None] - centres[None], axis=2), axis=1)
    assert np.allclose(views.ray_origins(), centres[nearest]), "without origins, the nearest camera centre"


@pytest.mark.parametrize(
    "pointcloud, message",
    [
        ({"sensor_origins": np.zeros((0, 3))}, r"sensor_origins has 0 origins; expected 1 to 10000"),
        ({"sensor_origins": np.zeros((2, 2))}, r"pointcloud.sensor_origins: expected shape \(N,3\)"),
        ({"sensor_origins": np.array([[0.0, np.nan, 0.0]])}, r"pointcloud.sensor_origins: 1 non-finite"),
        ({"sensor_origins": np.array([["a", "b", "c"]])}, r"pointcloud.sensor_origins: expected real numbers"),
        ({"sensor_origins": np.array([[0.0, 0.0, 1500.0]])}, r"sensor_origins: an origin lies 1500.0 m from the cloud"),
        ({"sensor_index": np.zeros(400, np.int32)}, "sensor_index is given without pointcloud.sensor_origins"),
        (
            {"sensor_origins": np.zeros((2, 3)), "sensor_index": np.zeros(400)},
            r"pointcloud.sensor_index: expected integers",
        ),
        (
            {"sensor_origins": np.zeros((2, 3)), "sensor_index": np.zeros(399, np.int64)},
            r"pointcloud.sensor_index: expected shape \(400\)",
        ),
        (
            {"sensor_origins": np.zeros((2, 3)), "sensor_index": np.full(400, 2)},
            r"sensor_index must index sensor_origins \(0..1\)",
        ),
        ({"sensor_origins": np.zeros((2, 3)), "sensor_index": np.full(400, -1)}, "sensor_index must index"),
        ({"sensor_origins": np.zeros((2, 3)), "sensor_index": np.zeros(400, bool)}, "expected integers"),
    ],
)
def test_sensor_origin_validation(rng, pointcloud, message):
    with pytest.raises(CaptureError, match=message):
        validate_capture(_depth_only(rng, **pointcloud))


def test_sensor_origin_limit_and_priors_need_views(rng):
    cap = _depth_only(rng, sensor_origins=np.zeros((5, 3)))
    validate_capture(cap)
    with pytest.raises(CaptureError, match="sensor_origins has 5 origins; expected 1 to 4"):
        validate_capture(cap, CaptureLimits(max_sensor_origins=4))
    prior = small_capture(rng).priors[0]
    with pytest.raises(CaptureError, match="refers to a view that is not in the capture"):
        validate_capture(dataclasses.replace(cap, priors=(prior,)))


def test_bad_sensor_arrays_on_disk_are_capture_errors(tmp_path, rng):
    d = save_capture(
        _depth_only(rng, sensor_origins=np.zeros((2, 3)), sensor_index=np.zeros(400, np.int32)), tmp_path / "cap"
    )
    with np.load(d / "pointcloud.npz") as z:
        arrays = dict(z)
    arrays["sensor_index"] = np.full(400, 7, np.int32)
    np.savez(d / "pointcloud.npz", **arrays)
    with pytest.raises(CaptureError, match="sensor_index must index sensor_origins"):
        load_capture(d)
    del arrays["sensor_origins"]
    np.savez(d / "pointcloud.npz", **arrays)
    with pytest.raises(CaptureError, match="without pointcloud.sensor_origins"):
        load_capture(d)
