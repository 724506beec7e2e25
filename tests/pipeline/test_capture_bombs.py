"""Decompression bombs and hostile manifests in a capture: each refused in under 1 s and 100 MB.

The bombs are the issue's own (a 1.5 GB zip member, an npz declaring 3 GiB, a
20000x20000 PNG), built honestly in milliseconds by tests.pipeline.bombs, inside an
otherwise valid capture.
"""

import io
import json
import zipfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.capture import load_capture, save_capture
from tests.pipeline.bombs import (
    Member,
    many_entries,
    npy_header,
    npz_bomb,
    png_bomb,
    refusal,
    stored,
    zeros_member,
    zip_archive,
)
from tests.pipeline.test_capture import small_capture

GIB = 1024**3
MAX_SECONDS = 1.0
MAX_PEAK_BYTES = 100 * 1024**2


@pytest.fixture
def files(tmp_path, rng) -> dict[str, bytes]:
    """The files of a small valid capture (3 views, 500 points, one prior), by name."""
    path = save_capture(small_capture(rng), tmp_path / "valid.zip")
    with zipfile.ZipFile(path) as zf:
        return {name: zf.read(name) for name in zf.namelist()}


def _zip(tmp_path: Path, files: dict[str, bytes | Member], *extra: Member) -> Path:
    members = [f if isinstance(f, Member) else stored(name, f) for name, f in files.items()]
    path = tmp_path / "upload.zip"
    path.write_bytes(zip_archive([*members, *extra]))
    return path


def _manifest(files: dict[str, bytes], edit: Callable[[dict], None]) -> bytes:
    manifest = json.loads(files["manifest.json"])
    edit(manifest)
    return json.dumps(manifest).encode()


def _npz_replacing(npz: bytes, key: str, member: Member) -> bytes:
    """``npz`` with its array ``key`` replaced by ``member``."""
    with zipfile.ZipFile(io.BytesIO(npz)) as zf:
        kept = [stored(n, zf.read(n)) for n in zf.namelist() if n != f"{key}.npy"]
    return zip_archive([*kept, member])


def _assert_refused_cheaply(path: Path, message: str) -> None:
    r = refusal(lambda: load_capture(path))
    assert message in r.message, r.message
    assert r.seconds < MAX_SECONDS, f"refused after {r.seconds:.2f} s"
    assert r.peak_bytes < MAX_PEAK_BYTES, f"refused at a peak of {r.peak_bytes / 2**20:.0f} MiB"


def test_the_valid_capture_loads(tmp_path, files):
    assert len(load_capture(_zip(tmp_path, files)).views) == 3


def test_a_zip_member_of_1_5_gb_is_refused_from_its_entry(tmp_path, files):
    path = _zip(tmp_path, {**files, "pointcloud.npz": zeros_member("pointcloud.npz", 1_500_000_000)})
    assert path.stat().st_size < 5_000_000
    _assert_refused_cheaply(path, "'pointcloud.npz' inflates")


def test_a_zip_of_200000_entries_is_refused_before_they_are_parsed(tmp_path, files):
    """11 MB of directory entries: parsing them alone took 4.6 s and 100 MB."""
    path = tmp_path / "entries.zip"
    path.write_bytes(many_entries(200_000, _zip(tmp_path, files).read_bytes()))
    _assert_refused_cheaply(path, "its zip directory is 10")


def test_an_npz_declaring_3_gib_of_points_is_refused_from_its_header(tmp_path, files):
    path = _zip(tmp_path, {**files, "pointcloud.npz": npz_bomb("points", (268_435_456, 3))})
    _assert_refused_cheaply(path, "pointcloud.npz: 'points' has 268435456 points; the limit is 2000000")


def test_an_npz_unpacking_past_the_limit_is_refused_before_any_array_is_read(tmp_path, files):
    """3 GiB in a prior's free-form parameters: no row limit applies, the byte budget does."""
    (prior,) = (name for name in files if name.startswith("priors/"))
    n = 805_306_368  # float32 values: 3 GiB
    betas = zeros_member("betas.npy", 4 * n, npy_header((n,)))
    path = _zip(tmp_path, {**files, prior: _npz_replacing(files[prior], "betas", betas)})
    _assert_refused_cheaply(path, "which takes the capture past its limit of 2147483648 unpacked bytes")


def test_a_png_of_20000_by_20000_pixels_is_refused_from_its_header(tmp_path, files):
    bomb = png_bomb(20000, 20000)
    assert len(bomb) < 3_500_000
    path = _zip(tmp_path, {**files, "views/000.png": bomb})
    _assert_refused_cheaply(path, "views/000.png: image of 20000x20000 exceeds 16777216 pixels")


def test_black_views_that_inflate_a_thousand_times_are_refused(tmp_path, files):
    """Each view within the pixel limit, but 50 MB decoded from 50 kB: refused before the first decode."""

    def drop_sizes(m):
        for v in m["views"]:
            del v["width"], v["height"]

    black = {f"views/{i:03d}.png": png_bomb(4096, 4096) for i in range(3)}
    path = _zip(tmp_path, {**files, **black, "manifest.json": _manifest(files, drop_sizes)})
    _assert_refused_cheaply(path, "views/000.png (decoded): the capture would inflate to")


def test_a_small_flat_capture_is_not_a_bomb(tmp_path, rng):
    """Under 32 MiB unpacked any ratio is fine: a black 64x48 view compresses 100 times."""
    cap = small_capture(rng)
    flat = tuple(type(v)(v.id, np.zeros_like(v.image), v.K, v.T_world_camera, v.timestamp) for v in cap.views)
    path = save_capture(
        type(cap)(flat, cap.pointcloud, cap.priors, cap.posture_hint, cap.metadata), tmp_path / "flat.zip"
    )
    assert len(load_capture(path).views) == 3


def test_a_jpeg_view_is_read_by_its_header_too(tmp_path, files):
    image = np.full((48, 64, 3), 128, np.uint8)
    ok, jpeg = cv2.imencode(".jpg", image)
    manifest = _manifest(files, lambda m: m["views"][0].update(image="views/000.jpg"))
    path = _zip(tmp_path, {**files, "manifest.json": manifest, "views/000.jpg": jpeg.tobytes()})
    assert ok and load_capture(path).views[0].image.shape == (48, 64, 3)


def test_float16_points_are_refused_with_the_reason(tmp_path, files):
    points = np.zeros((500, 3), np.float16)
    buf = io.BytesIO()
    np.savez(buf, points=points)
    path = _zip(tmp_path, {**files, "pointcloud.npz": buf.getvalue()})
    _assert_refused_cheaply(path, "pointcloud.npz: 'points' is float16, which resolves only 1 mm at 1 m")


def test_float16_in_a_capture_directory_is_refused_too(tmp_path, rng):
    d = save_capture(small_capture(rng), tmp_path / "cap")
    with np.load(d / "pointcloud.npz") as z:
        arrays = dict(z)
    np.savez(d / "pointcloud.npz", **{**arrays, "normals": arrays["normals"].astype(np.float16)})
    _assert_refused_cheaply(d, "'normals' is float16")


def test_a_png_bomb_in_a_capture_directory_is_refused(tmp_path, rng):
    d = save_capture(small_capture(rng), tmp_path / "cap")
    (d / "views" / "001.png").write_bytes(png_bomb(20000, 20000))
    _assert_refused_cheaply(d, "views/001.png: image of 20000x20000 exceeds")


def test_two_manifests_are_refused(tmp_path, files):
    second = stored("manifest.json", _manifest(files, lambda m: m.update(posture_hint="left_lateral")))
    _assert_refused_cheaply(_zip(tmp_path, files, second), "zip entry 'manifest.json' appears twice")


@pytest.mark.parametrize(
    "manifest, message",
    [
        (b"[" * 100_000 + b"]" * 100_000, "manifest.json: nested too deeply (at most 32 levels)"),
        (b'{"format": "pipg-capture", "version": ' + b"1" * 5000 + b"}", "an integer of 5000 digits"),
        (b'{"metadata": "' + b"x" * 2_000_000 + b'"}', "manifest.json: 2000016 bytes; the limit is 1048576"),
        (b'{"format": "pipg-capture\xff"}', "manifest.json: not valid JSON"),
    ],
)
def test_hostile_manifests_are_capture_errors(tmp_path, files, manifest, message):
    _assert_refused_cheaply(_zip(tmp_path, {**files, "manifest.json": manifest}), message)
